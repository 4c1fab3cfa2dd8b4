"""Running the app under uvicorn, with a drain on SIGTERM.

On SIGTERM every worker first reports not-ready (/readyz 503) for ``drain_seconds`` while
it keeps serving, with ``Connection: close`` on each answer so that clients leave their
keep-alive connections before the server closes them, so load balancers stop sending
traffic; then uvicorn stops accepting and finishes the in-flight requests. With several
workers uvicorn's supervisor passes SIGTERM on to each worker, which drains the same way
(``_DrainingProcess``); the metrics use prometheus-client's multiprocess mode.
"""

from __future__ import annotations

import asyncio
import copy
import json
import os
import signal
import tempfile
import threading

import uvicorn
import uvicorn.config
from uvicorn.supervisors.multiprocess import Multiprocess, Process

from uaq_monitor.serve.protocol import protocol_for, server_parts
from uaq_monitor.serve.settings import Settings

APP_FACTORY = "uaq_monitor.serve.run:app_from_env"


#: the app this process serves (a worker's, built by its factory), for the drain
_APP = None
#: After a drain, how long connections accepted before the listener closed may take to
#: deliver their request (:meth:`_DrainingServer.shutdown`).
LINGER_SECONDS = 1.0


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
