"""Prometheus metrics of the service (and, optionally, the in-process wrappers).

Names follow ``uaq_<what>_<unit>``; labels are bounded (outcome, endpoint, model). With
``PROMETHEUS_MULTIPROC_DIR`` set, prometheus-client's multiprocess mode merges the values of
all worker processes at scrape time.
"""

from __future__ import annotations

import hashlib
import math
import os

import numpy as np
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
    multiprocess,
)

# The *_created series (one per counter and histogram child) say when a series began; no
# dashboard or rule here reads them, and they double the exposition's size.
disable_created_metrics()

OUTCOMES = ("in_distribution", "ood", "error")
#: POST routes counted by name (V2 infer as "infer", anything else as "other").
ENDPOINTS = ("/v1/act", "/v1/score", "/admin/reload")
#: Guard reasons -> decision outcome.
OUTCOME_OF = {
    "in_distribution": "in_distribution",
    "below_threshold": "ood",
    "non_finite_observation": "ood",
    "float32_overflow": "ood",
    "out_of_bounds": "ood",
    "non_finite_output": "error",
    "inference_error": "error",
}
#: Transition score edges: nominal transitions score near 0 to -2, changed dynamics below.
TRANSITION_BUCKETS = (-50.0, -20.0, -10.0, -5.0, -3.0, -2.0, -1.0, -0.5, -0.25, 0.0)
LATENCY_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
)  # fmt: skip


def energy_buckets(id_quantiles: dict[str, float] | None, threshold: float) -> tuple[float, ...]:
    """Histogram edges from the calibration's ID score quantiles, with the threshold as an edge,
    plus a few edges below (where OOD states fall)."""
    edges = {round(float(threshold), 6)}
    if id_quantiles:
        edges |= {round(float(v), 6) for v in id_quantiles.values()}
    lo = min(edges)
    spread = max(abs(lo), 1.0)
    edges |= {round(lo - spread * m, 6) for m in (0.5, 1, 2, 4, 8)}
    return tuple(sorted(edges))


class Metrics:
    """The service's metrics on ``registry`` (a fresh one per app, so tests can read them)."""

    def __init__(self, registry: CollectorRegistry, buckets: tuple[float, ...]) -> None:
        self.registry = registry
        self.decisions = Counter(
            "uaq_decisions_total", "Guard decisions by outcome.", ["outcome"], registry=registry
        )
        self.fallbacks = Counter(
            "uaq_fallbacks_total", "OOD decisions that executed the fallback.", registry=registry
        )
        self.buckets = tuple(buckets)
        self.energy_edges = Gauge(
            "uaq_energy_edges_info", "The uaq_energy bucket edges each edges label stands for.",
            ["edges", "buckets"], registry=registry, multiprocess_mode="max",
        )  # fmt: skip
        self.energy = self._energy_histogram(self.buckets)
        self.threshold = Gauge(
            "uaq_threshold", "Calibrated OOD threshold.", registry=registry,
            multiprocess_mode="mostrecent",
        )  # fmt: skip
        self.tpr_target = Gauge(
            "uaq_calibration_tpr_target", "Calibrated TPR on ID states (1 - false-alarm rate).",
            registry=registry, multiprocess_mode="mostrecent",
        )  # fmt: skip
        self.request_seconds = Histogram(
            "uaq_request_duration_seconds", "POST request latency, whatever the status.",
            ["endpoint"],
            buckets=LATENCY_BUCKETS, registry=registry,
        )  # fmt: skip
        self.inference_seconds = Histogram(
            "uaq_inference_duration_seconds", "Guard call latency.", buckets=LATENCY_BUCKETS,
            registry=registry,
        )  # fmt: skip
        # One row per live worker (label pid in multiprocess mode): during a rollout or
        # after a reload each worker says what it serves; a model it stopped serving is 0.
        self.model_info = Gauge(
            "uaq_model_info", "The served model (value 1; 0 = served before a reload).",
            ["name", "sha256", "algorithm"], registry=registry, multiprocess_mode="liveall",
        )  # fmt: skip
        self._model_labels: tuple[str, str, str] | None = None
        self.transition = Histogram(
            "uaq_transition_score",
            "Transition score of observed transitions (dynamics model); higher = nominal.",
            buckets=TRANSITION_BUCKETS, registry=registry,
        )  # fmt: skip
        self.observer = Histogram(
            "uaq_observer_score",
            "Observer score of observed transitions (dynamics model); higher = nominal.",
            buckets=TRANSITION_BUCKETS, registry=registry,
        )  # fmt: skip
        self.shift_alarms = Counter(
            "uaq_shift_alarms_total", "Episode-level shift alarms raised (CUSUM, latched).",
            registry=registry,
        )  # fmt: skip
        self.shed_requests = Counter(
            "uaq_requests_shed_total",
            "Requests answered 503: max_in_flight busy, or queued longer than max_queue_ms.",
            ["endpoint"], registry=registry,
        )  # fmt: skip
        self.requests = Counter(
            "uaq_requests_total", "POST requests answered, by endpoint and status code.",
            ["endpoint", "code"], registry=registry,
        )  # fmt: skip
        # Children bound once: labels() takes a lock and a dict lookup on every call.
        self._decision = {o: self.decisions.labels(o) for o in OUTCOMES}
        self._shed: dict[str, Counter] = {}  # endpoint -> its shed counter (bounded)
        # (endpoint, status) -> (latency child, count child): both bounded
        self._request: dict[tuple[str, int], tuple] = {}

    def _energy_histogram(self, buckets: tuple[float, ...]) -> Histogram:
        """The ``uaq_energy`` series of one bucket layout (label ``edges``: a short hash of
        the edges). A reload to other edges starts a new series instead of mixing two layouts
        in one: in multiprocess mode prometheus-client keeps summing the files of workers that
        served the old model, and their counts stay under the old label."""
        self._energy_parent = Histogram(
            "uaq_energy", "OOD score (energy) of scored observations; higher = ID.", ["edges"],
            buckets=buckets, registry=self.registry,
        )  # fmt: skip
        label = edges_label(buckets)
        # what the edges label stands for: the bucket edges themselves (value 1)
        self.energy_edges.labels(label, ",".join(f"{b:g}" for b in buckets)).set(1)
        return self._energy_parent.labels(label)

    def rebucket(self, buckets: tuple[float, ...]) -> None:
        """After a reload to a model with other energy quantiles: ``uaq_energy`` goes on under
        the new edges' label, with the new buckets, from 0."""
        buckets = tuple(buckets)
        if buckets == self.buckets:
            return
        self.registry.unregister(self._energy_parent)
        self.buckets, self.energy = buckets, self._energy_histogram(buckets)

    def shed(self, path: str) -> None:
        """Count one shed request; the label is the route, never the raw path (unbounded)."""
        endpoint = endpoint_of(path)
        child = self._shed.get(endpoint)
        if child is None:
            child = self._shed[endpoint] = self.shed_requests.labels(endpoint)
        child.inc()

    def request(self, path: str, status: int, seconds: float) -> None:
        """One POST request answered (any status: a 422, a 401, a shed 503 alike; 0 where the
        client went away first): its latency and its count by status."""
        endpoint = endpoint_of(path)
        key = (endpoint, status)
        children = self._request.get(key)
        if children is None:
            children = self._request[key] = (
                self.request_seconds.labels(endpoint),
                self.requests.labels(endpoint, str(status) if status else "disconnected"),
            )  # fmt: skip
        children[0].observe(seconds)
        children[1].inc()

    @classmethod
    def for_guard(cls, guard, registry: CollectorRegistry | None = None) -> Metrics:
        """Metrics for an in-process Guard (wrappers): the service's names, on ``registry``
        (default: a fresh one; pass prometheus_client.REGISTRY to expose them with
        ``prometheus_client.start_http_server``)."""
        cal = guard.calibration
        m = cls(registry or CollectorRegistry(),
                energy_buckets(cal.id_quantiles if cal else None, guard.threshold))  # fmt: skip
        m.set_model(guard.artifact.summary(), guard.threshold, cal.tpr_target if cal else None)
        return m

    def set_model(self, summary: dict, threshold: float, tpr_target: float | None) -> None:
        labels = (summary["name"], summary["sha256"], summary["algorithm"])
        if self._model_labels is not None and self._model_labels != labels:
            # multiprocess mode cannot remove a label set: the old row stays, at 0
            self.model_info.labels(*self._model_labels).set(0)
        self._model_labels = labels
        self.model_info.labels(*labels).set(1)
        self.threshold.set(threshold)
        if tpr_target is not None:
            self.tpr_target.set(tpr_target)

    def observe_one(self, reason: str, energy: float, fallback_used: bool) -> None:
        self._decision[OUTCOME_OF.get(reason, "error")].inc()
        if fallback_used:
            self.fallbacks.inc()
        if math.isfinite(energy):
            self.energy.observe(energy)

    def observe_transition(
        self, score: float | None, new_alarm: bool = False, observer: float | None = None
    ) -> None:
        """One transition's one-step and observer scores (None: no transition, e.g. the
        first step, or no observer) and whether the shift alarm has just fired."""
        for hist, value in ((self.transition, score), (self.observer, observer)):
            if value is not None and math.isfinite(value):
                hist.observe(value)
        if new_alarm:
            self.shift_alarms.inc()

    def observe(self, reasons, energies, fallback_used) -> None:
        outcomes = [OUTCOME_OF.get(str(r), "error") for r in reasons]
        for outcome in OUTCOMES:
            n = outcomes.count(outcome)
            if n:
                self._decision[outcome].inc(n)
        n_fb = int(np.count_nonzero(fallback_used))
        if n_fb:
            self.fallbacks.inc(n_fb)
        self.observe_energies(energies)

    def observe_energies(self, energies) -> None:
        """The energy histogram alone (scores that were not decisions: /v1/score)."""
        e = np.asarray(energies, dtype=np.float64)
        observe_many(self.energy, e[np.isfinite(e)])


def reap_dead_workers() -> None:
    """In multiprocess mode, drop the live gauges of worker processes that are gone (uvicorn's
    supervisor replaces every worker on SIGHUP), so that ``uaq_model_info`` lists the live
    workers only; run at each scrape. prometheus-client leaves this to the server
    (``mark_process_dead``)."""
    path = multiprocess_dir()
    if not path or not os.path.isdir(path):
        return
    for name in os.listdir(path):
        if not (name.startswith("gauge_live") and name.endswith(".db")):
            continue
        pid = name.removesuffix(".db").rsplit("_", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            multiprocess.mark_process_dead(int(pid), path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def observe_many(hist: Histogram, values: np.ndarray) -> None:
    """``hist.observe(v)`` for every (finite) ``v``, in one pass: numpy counts the values per
    bucket, then each bucket is incremented once. prometheus-client stores a histogram as
    per-bucket (non-cumulative) counts and a sum; where those attributes are missing, this
    falls back to one ``observe`` per value.

    Why prometheus-client's internals and not its public API: it has no bulk observe, and one
    ``observe`` per value (a lock each) costs more than the model call on a large batch.
    ``tests/serve/test_hot_path.py`` pins the result to one ``observe`` per value, so an
    upgrade that changes the internals fails there, not in production."""
    if not values.size:
        return
    bounds = getattr(hist, "_upper_bounds", None)
    buckets = getattr(hist, "_buckets", None)
    total = getattr(hist, "_sum", None)
    if bounds is None or buckets is None or total is None:
        for v in values.tolist():
            hist.observe(v)
        return
    # The first bucket whose upper bound is >= v, as Histogram.observe picks it.
    counts = np.bincount(np.searchsorted(bounds, values, side="left"), minlength=len(bounds))
    for bucket, n in zip(buckets, counts.tolist(), strict=True):
        if n:
            bucket.inc(n)
    total.inc(float(values.sum()))


def endpoint_of(path: str) -> str:
    """The endpoint label of a POST path: a route name, never the raw path (unbounded)."""
    return path if path in ENDPOINTS else "infer" if path.endswith("/infer") else "other"


def edges_label(buckets: tuple[float, ...]) -> str:
    """The ``edges`` label of an energy bucket layout: 8 hex digits of its SHA-256."""
    return hashlib.sha256(",".join(repr(float(b)) for b in buckets).encode()).hexdigest()[:8]


def multiprocess_dir() -> str | None:
    return os.environ.get("PROMETHEUS_MULTIPROC_DIR") or None


def render(registry: CollectorRegistry) -> bytes:
    """The exposition text: this registry, or every worker's values in multiprocess mode."""
    if multiprocess_dir():
        reap_dead_workers()  # uvicorn replaces workers (SIGHUP) without telling anyone
        merged = CollectorRegistry()
        multiprocess.MultiProcessCollector(merged)
        return generate_latest(merged)
    return generate_latest(registry)
