"""Service settings: ``UAQ_*`` environment variables, overridable by ``uaq serve`` flags."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Settings of one service process. Nothing is read from a request: no request can name a
    file to load."""

    model_config = SettingsConfigDict(env_prefix="UAQ_", extra="ignore")

    model: str = Field("cartpole-energy-dqn", description="ONNX file or bundled model name")
    model_name: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
        description="the name served on /v2 and in the metrics (default: the bundled name, the "
        "file's stem, or for a file named model.onnx the model's algorithm and env)",
    )
    calibration: Path | None = Field(None, description="calibration JSON (bundled: its own)")
    threshold: float | None = Field(None, description="explicit threshold, overrides calibration")
    on_ood: Literal["fallback", "abstain", "report"] = Field(
        "abstain",
        description="on an OOD decision: the fallback action, no action (abstain), or report "
        "only (shadow mode: the policy's action, the decision and its scores reported)",
    )
    on_alarm: Literal["report", "fallback", "abstain"] = Field(
        "report",
        description="once a stream's shift alarm fired ('previous' carries the stream): report "
        "it only, the fallback action, or no action",
    )
    fallback_action: int | None = Field(None, description="action taken on OOD states")
    max_batch: int = Field(1024, ge=1, description="observations per request at most")
    max_body_bytes: int | None = Field(
        None,
        ge=1024,
        description="request body limit (default: from the model, Settings.body_limit)",
    )
    api_key: str | None = Field(
        None, description="bearer token every path needs but open_paths and /metrics"
    )
    api_key_file: Path | None = Field(None, description="file holding the bearer token")
    open_paths: list[str] = Field(
        ["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"],
        description="with an API key, the paths that answer without it (the probes: kubelets "
        "and KServe send no token); every other path but /metrics (its own key) needs it, "
        "/docs and /openapi.json included. JSON list in UAQ_OPEN_PATHS; [] closes the probes "
        "too",
    )
    admin_reload: bool = Field(False, description="enable POST /admin/reload (needs api_key)")
    reload_new_shape: bool = Field(
        False,
        description="let a reload switch to a model with another observation shape or action "
        "count (clients of the old one then fail); off: such a reload is rejected",
    )
    metrics_api_key: str | None = Field(
        None,
        description="bearer token for /metrics (it shows the model hash, the threshold and "
        "the traffic); unset: /metrics is open, for the Prometheus scrape",
    )
    max_in_flight: int = Field(
        64, ge=1, description="POST requests inside the app at once; more get 503 + Retry-After"
    )
    max_queue_ms: float = Field(
        5.0,
        gt=0,
        description="shed (503) a request that would wait this many ms inside the server "
        "after its last byte came (pure-Python server: while the event loop runs this "
        "late); raise it for large batches",
    )
    max_turn_ms: float = Field(
        20.0,
        gt=0,
        description="shed (503) a request read this many ms into one turn of the server's "
        "event loop: it waited at least that long unread while the turn answered others "
        "(an open loop's queue; httptools server only); raise it where one worker has "
        "hundreds of busy connections",
    )
    body_timeout_seconds: float = Field(
        10.0,
        gt=0,
        description="a request head, then its body, must each arrive within this; else 408",
    )
    min_body_rate: float = Field(
        1_048_576.0,
        gt=0,
        description="bytes per second a client must sustain: a body of N declared bytes "
        "may take body_timeout_seconds + N / min_body_rate",
    )
    keep_alive_seconds: float = Field(5.0, gt=0, description="idle keep-alive connections close")
    intra_op_threads: int = Field(1, ge=1, description="onnxruntime threads per model call")
    host: str = Field("127.0.0.1", description="address to bind (0.0.0.0 in the image)")
    port: int = Field(8000, ge=0, le=65535, description="port to bind (0: any free port)")
    workers: int = Field(1, ge=1, description="uvicorn worker processes")
    drain_seconds: float = Field(5.0, ge=0, description="grace for in-flight requests")
    access_log: bool = Field(False, description="one line per request on stderr (uvicorn's)")

    def body_limit(self, obs_size: int) -> int:
        """``max_body_bytes``, or by default room for ``max_batch`` observations of
        ``obs_size`` numbers in JSON (24 bytes a number, the longest a float32 prints) plus
        64 KiB, at most 16 MiB. Bodies over 64 KiB are parsed off the event loop."""
        if self.max_body_bytes is not None:
            return self.max_body_bytes
        return min(self.max_batch * obs_size * 24 + 64 * 1024, 16 * 1024 * 1024)

    def resolved_api_key(self) -> str | None:
        if self.api_key:
            return self.api_key
        if self.api_key_file is not None:
            return self.api_key_file.read_text(encoding="utf-8").strip() or None
        return None
