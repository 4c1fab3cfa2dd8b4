"""Running the app under uvicorn, with a drain on SIGTERM.

On SIGTERM every worker first reports not-ready (/readyz 503) for ``drain_seconds`` while
it keeps serving, with ``Connection: close`` on each answer so that clients leave their
keep-alive connections before the server closes them, so load balancers stop sending
traffic; then uvicorn stops accepting and finishes the in-flight requests. With several
workers uvicorn's supervisor passes SIGTERM on to each worker, which drains the same way
(``_DrainingProcess``); the metrics use prometheus-client's multiprocess mode.

Each worker accepts its connections in batches (:class:`_Listener`): libuv, under uvloop,
accepts one connection per turn of the event loop, and under overload a turn lasts tens of
milliseconds, so a burst of new connections waited seconds in the kernel's accept queue,
where no shedding sees them; their clients gave up, reconnected, and the worker spent its
time on connections already abandoned (``benchmarks/service_overload.py`` at twice the
capacity, shedding on: 93.6% of the requests timed out; with batches none).
"""

from __future__ import annotations

import asyncio
import copy
import functools
import json
import logging
import os
import signal
import socket
import sys
import tempfile
import threading

import uvicorn
import uvicorn.config
import uvicorn.server
from uvicorn.supervisors.multiprocess import Multiprocess, Process

from uaq_monitor.serve.protocol import protocol_for, server_parts
from uaq_monitor.serve.settings import Settings

APP_FACTORY = "uaq_monitor.serve.run:app_from_env"


#: the app this process serves (a worker's, built by its factory), for the drain
_APP = None
#: After a drain, how long connections accepted before the listener closed may take to
#: deliver their request (:meth:`_DrainingServer.shutdown`).
LINGER_SECONDS = 1.0
#: The most connections a worker accepts in one turn of its event loop (asyncio's own loop
#: takes up to its backlog, 100, a turn; libuv one): with several workers on one socket each
#: takes a batch, not all of them.
ACCEPT_BATCH = 64
#: After the process runs out of file descriptors, accepting pauses this long (seconds), as
#: asyncio does (else the ready listening socket would spin the loop).
ACCEPT_RETRY_SECONDS = 1.0

log = logging.getLogger("uaq_monitor.serve")


class _Listener:
    """A listening TCP socket whose ready connections are accepted in batches of up to
    :data:`ACCEPT_BATCH` a turn and handed to the event loop as accepted sockets, in the place
    of ``loop.create_server`` (what uvicorn calls ``server``: ``close``, ``wait_closed``)."""

    def __init__(self, sock: socket.socket, protocol_factory, backlog: int) -> None:
        self.sock = sock
        self.sockets = [sock]
        self._factory = protocol_factory
        self._loop = asyncio.get_running_loop()
        self._tasks: set[asyncio.Task] = set()
        sock.setblocking(False)
        sock.listen(backlog)
        self._fd = sock.fileno()
        self._loop.add_reader(self._fd, self._accept)

    def _accept(self) -> None:
        for _ in range(ACCEPT_BATCH):
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError, ConnectionAbortedError):
                return  # none left (or the client gave up before the accept)
            except OSError as exc:  # out of file descriptors, or buffers: pause, retry
                log.warning("accepting a connection failed (%s); retrying in %g s", exc,
                            ACCEPT_RETRY_SECONDS)  # fmt: skip
                self._loop.remove_reader(self._fd)
                self._loop.call_later(ACCEPT_RETRY_SECONDS, self._resume)
                return
            if conn.family in (socket.AF_INET, socket.AF_INET6):
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            task = self._loop.create_task(self._loop.connect_accepted_socket(self._factory,
                                                                            conn))  # fmt: skip
            self._tasks.add(task)
            task.add_done_callback(functools.partial(self._connected, conn))

    def _connected(self, conn: socket.socket, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.warning("a connection could not be set up: %s", task.exception())
            conn.close()

    def _resume(self) -> None:
        if self.sock.fileno() != -1:
            self._loop.add_reader(self._fd, self._accept)

    def close(self) -> None:
        """Stop accepting and close the listening socket (connections accepted stay)."""
        if self.sock.fileno() != -1:
            self._loop.remove_reader(self._fd)
            self.sock.close()

    async def wait_closed(self) -> None:
        if self._tasks:
            await asyncio.wait(list(self._tasks))


def app_from_env():
    """Factory for uvicorn workers: settings from the environment ``run_server`` set."""
    global _APP
    from uaq_monitor.serve.app import create_app

    _APP = create_app(Settings(**json.loads(os.environ["UAQ_SETTINGS_JSON"])))
    return _APP


class _DrainingServer(uvicorn.Server):
    """uvicorn's server whose first SIGTERM starts the drain: the app reports not-ready and
    closes connections after each answer for ``drain_seconds``, then uvicorn shuts down."""

    def __init__(self, config: uvicorn.Config, drain_seconds: float) -> None:
        super().__init__(config)
        self._drain = drain_seconds
        self._draining = False

    async def startup(self, sockets=None) -> None:
        """uvicorn's start-up with :class:`_Listener` for its TCP sockets (its own, for a Unix
        socket, a file descriptor or TLS)."""
        config = self.config
        if config.uds is not None or config.fd is not None or config.is_ssl:
            return await super().startup(sockets)
        await self.lifespan.startup()
        if self.lifespan.should_exit:
            sys.exit(uvicorn.server.STARTUP_FAILURE)

        def create_protocol(_loop=None):
            return config.http_protocol_class(
                config=config,
                server_state=self.server_state,
                app_state=self.lifespan.state,
                _loop=_loop,
            )

        listeners = sockets if sockets is not None else [config.bind_socket()]
        self.servers = [_Listener(sock, create_protocol, config.backlog) for sock in listeners]
        self.started = True

    def handle_exit(self, sig, frame) -> None:
        if sig == signal.SIGTERM and not self._draining and self._drain > 0 and _APP:
            self._draining = True
            _APP.state.uaq.draining = True
            threading.Timer(self._drain, super().handle_exit, (sig, frame)).start()
            return
        super().handle_exit(sig, frame)

    async def shutdown(self, sockets=None) -> None:
        """After a drain: stop accepting, then give the connections already accepted up to
        :data:`LINGER_SECONDS` to send their request and get it answered (each answer closes
        its connection while draining) before uvicorn's own shutdown, which closes every idle
        connection at once, one accepted a moment before with its request on the way too."""
        if self._draining:
            for server in self.servers:
                server.close()
            for sock in sockets or []:
                sock.close()
            loop = asyncio.get_running_loop()
            deadline = loop.time() + LINGER_SECONDS
            while self.server_state.connections and loop.time() < deadline:
                await asyncio.sleep(0.01)
        await super().shutdown(sockets)


class _DrainingProcess(Process):
    """A uvicorn worker process that serves with :class:`_DrainingServer`."""

    drain_seconds = 0.0

    @property
    def server(self) -> uvicorn.Server:
        if self._server is None:
            self._server = _DrainingServer(self.config, self.drain_seconds)
        return self._server


class _DrainingWorkers(Multiprocess):
    """uvicorn's supervisor with draining workers (it sends each one SIGTERM on its own)."""

    def __init__(self, config: uvicorn.Config, sockets, drain_seconds: float) -> None:
        super().__init__(config, sockets)
        self.drain_seconds = drain_seconds

    def terminate_all(self) -> None:
        """SIGTERM to every worker, then close the supervisor's own copy of the listening
        socket: once the workers close theirs after the drain the port refuses connections
        instead of queueing them where no one accepts them (reset at exit: requests lost)."""
        super().terminate_all()
        for sock in self.sockets:
            sock.close()

    def init_processes(self) -> None:
        for _ in range(self.processes_num):
            process = _DrainingProcess(self.config, self.sockets)
            process.drain_seconds = self.drain_seconds
            process.start()
            self.processes.append(process)


def graceful_timeout(settings: Settings) -> int:
    """Seconds uvicorn waits for in-flight requests after the drain (SIGTERM: the drain, then
    this; an orchestrator's grace period must be longer than both)."""
    return max(1, int(settings.drain_seconds) + 5)


def fresh_multiprocess_dir() -> None:
    """Empty ``PROMETHEUS_MULTIPROC_DIR`` of a previous run's files before any worker writes:
    prometheus-client requires it, and a restarted container keeps its emptyDir / volume. The
    directory belongs to this server alone."""
    path = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if path:
        os.makedirs(path, exist_ok=True)
        for name in os.listdir(path):
            if name.endswith(".db"):
                os.unlink(os.path.join(path, name))


def startup_line(guard, settings: Settings) -> str:
    """What ``uaq serve`` says once the model loaded: the name it is served under (``/v2``),
    the threshold, the shift alarm's parts, the per-state decision, the address."""
    alarm = guard.new_alarm()
    watches = "none" if alarm is None else " + ".join(alarm.part_names)
    n = settings.workers
    name = guard.artifact.name
    return (f"uaq-monitor serving {name} on http://{settings.host}:{settings.port} ({n} "
            f"worker{'s' if n > 1 else ''}): /v2/models/{name}, threshold "
            f"{guard.threshold:.4f}, on_ood {settings.on_ood}, shift alarm {watches}; "
            f"HTTP {server_parts()}"
            + (", access log on stderr" if settings.access_log else ""))  # fmt: skip


def log_config(access_log: bool) -> dict:
    """uvicorn's logging: its own messages at warning, the access log (one line per request,
    stderr) at info where asked."""
    config = copy.deepcopy(uvicorn.config.LOGGING_CONFIG)
    config["loggers"]["uvicorn.error"]["level"] = "WARNING"
    config["loggers"]["uvicorn.access"]["level"] = "INFO" if access_log else "WARNING"
    config["handlers"]["access"]["stream"] = "ext://sys.stderr"
    return config


def run_server(settings: Settings, announce=None) -> None:
    """Serve until stopped; ``announce(line)`` is told :func:`startup_line` once the model
    loaded (a bad model or calibration raises before anything listens)."""
    fresh_multiprocess_dir()
    say = announce or (lambda line: None)
    common = dict(host=settings.host, port=settings.port, log_level=None,
                  log_config=log_config(settings.access_log), access_log=settings.access_log,
                  timeout_graceful_shutdown=graceful_timeout(settings),
                  timeout_keep_alive=settings.keep_alive_seconds,
                  http=protocol_for(settings.body_timeout_seconds))  # fmt: skip
    if settings.workers > 1:
        from uaq_monitor.serve.app import load_guard

        # fail here, with one error, not in every worker
        say(startup_line(load_guard(settings), settings))
        os.environ["UAQ_SETTINGS_JSON"] = settings.model_dump_json()
        if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="uaq-prom-")
        config = uvicorn.Config(APP_FACTORY, factory=True, workers=settings.workers, **common)
        _DrainingWorkers(config, [config.bind_socket()], settings.drain_seconds).run()
        return
    global _APP
    from uaq_monitor.serve.app import create_app

    _APP = create_app(settings)
    say(startup_line(_APP.state.uaq.guard, settings))
    _DrainingServer(uvicorn.Config(_APP, **common), settings.drain_seconds).run()
