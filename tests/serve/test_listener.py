"""The worker's listening socket accepts its connections in batches (serve/run.py
``_Listener``): under overload one accept per turn of the event loop left new connections
waiting in the kernel until their clients gave up."""

import asyncio
import errno
import socket

import pytest

from uaq_monitor.serve import run


def _loop_params() -> list:
    params = [pytest.param(asyncio.new_event_loop, id="asyncio")]
    try:
        import uvloop
    except ImportError:
        return params
    return [*params, pytest.param(uvloop.new_event_loop, id="uvloop")]


class Recorded(asyncio.Protocol):
    made: list = []

    def connection_made(self, transport) -> None:
        Recorded.made.append(transport)


def _listening(cls=socket.socket) -> socket.socket:
    sock = cls(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    return sock


@pytest.mark.parametrize("loop_factory", _loop_params())
def test_one_turn_accepts_every_waiting_connection_up_to_the_batch(loop_factory):
    """70 connections wait in the kernel's queue: one call of the ready callback accepts 64
    (ACCEPT_BATCH), the next the other 6, and each becomes a connection of the protocol."""
    Recorded.made = []
    sock = _listening()
    port = sock.getsockname()[1]
    clients = [socket.create_connection(("127.0.0.1", port)) for _ in range(70)]

    async def main():
        listener = run._Listener(sock, Recorded, backlog=128)
        listener._accept()
        first = len(listener._tasks)
        listener._accept()
        second = len(listener._tasks) - first
        await asyncio.sleep(0.05)
        listener.close()
        await listener.wait_closed()
        return first, second

    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            assert runner.run(main()) == (run.ACCEPT_BATCH, 70 - run.ACCEPT_BATCH)
        assert len(Recorded.made) == 70
        assert sock.fileno() == -1  # closed: the port refuses new connections
    finally:
        for c in clients:
            c.close()


class OutOfFiles(socket.socket):
    calls = 0

    def accept(self):
        OutOfFiles.calls += 1
        raise OSError(errno.EMFILE, "Too many open files")


@pytest.mark.parametrize("loop_factory", _loop_params())
def test_running_out_of_file_descriptors_pauses_accepting_then_retries(
    loop_factory, monkeypatch, caplog
):
    """EMFILE with a connection waiting: a warning, the socket left out of the loop for
    ACCEPT_RETRY_SECONDS (a ready listener would spin it: thousands of calls), then watched
    again (it keeps trying); the loop never sees the error."""
    monkeypatch.setattr(run, "ACCEPT_RETRY_SECONDS", 0.02)
    OutOfFiles.calls = 0
    sock = _listening(OutOfFiles)
    client = socket.create_connection(sock.getsockname())

    async def main() -> float:
        loop = asyncio.get_running_loop()
        start = loop.time()
        listener = run._Listener(sock, Recorded, backlog=128)
        await asyncio.sleep(0.1)
        while OutOfFiles.calls < 2 and loop.time() - start < 2.0:  # a busy machine: later
            await asyncio.sleep(0.01)
        listener.close()
        return loop.time() - start

    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            elapsed = runner.run(main())
    finally:
        client.close()
    # one call per pause of 0.02 s at most, plus the first: about 6 in the 0.1 s of an idle run
    assert 2 <= OutOfFiles.calls <= elapsed / 0.02 + 2, (OutOfFiles.calls, elapsed)
    assert "accepting a connection failed" in caplog.text and "retrying in 0.02 s" in caplog.text
