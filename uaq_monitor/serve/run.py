"""Running the app under uvicorn, with a drain on SIGTERM.

On SIGTERM a single-process server first reports not-ready (/readyz 503) for
``drain_seconds`` while it keeps serving, so load balancers stop sending traffic, then lets
uvicorn stop accepting and finish the in-flight requests. With several workers uvicorn's
supervisor handles the signals (and the metrics use prometheus-client's multiprocess mode).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import threading

import uvicorn

from uaq_monitor.serve.settings import Settings

APP_FACTORY = "uaq_monitor.serve.run:app_from_env"


def app_from_env():
    """Factory for uvicorn workers: settings from the environment ``run_server`` set."""
    from uaq_monitor.serve.app import create_app

    return create_app(Settings(**json.loads(os.environ["UAQ_SETTINGS_JSON"])))


class _DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, app, drain_seconds: float) -> None:
        super().__init__(config)
        self._app = app
        self._drain = drain_seconds
        self._draining = False

    def handle_exit(self, sig, frame) -> None:
        if sig == signal.SIGTERM and not self._draining and self._drain > 0:
            self._draining = True
            self._app.state.uaq.draining = True
            threading.Timer(self._drain, super().handle_exit, (sig, frame)).start()
            return
        super().handle_exit(sig, frame)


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


def run_server(settings: Settings, announce=None) -> None:
    """Serve until stopped; ``announce(line)`` is told the address once the model loaded (a
    bad model or calibration raises before anything listens)."""
    fresh_multiprocess_dir()
    say = announce or (lambda line: None)
    where = (f"uaq-monitor serving {settings.model} on http://{settings.host}:{settings.port} "
             f"({settings.workers} worker{'s' if settings.workers > 1 else ''})")  # fmt: skip
    common = dict(host=settings.host, port=settings.port, log_level="warning",
                  timeout_graceful_shutdown=graceful_timeout(settings),
                  timeout_keep_alive=settings.keep_alive_seconds)  # fmt: skip
    if settings.workers > 1:
        from uaq_monitor.serve.app import load_guard

        load_guard(settings)  # fail here, with one error, not in every worker
        say(where)
        os.environ["UAQ_SETTINGS_JSON"] = settings.model_dump_json()
        if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="uaq-prom-")
        uvicorn.run(APP_FACTORY, factory=True, workers=settings.workers, **common)
        return
    from uaq_monitor.serve.app import create_app

    app = create_app(settings)
    say(where)
    server = _DrainingServer(uvicorn.Config(app, **common), app, settings.drain_seconds)
    server.run()
