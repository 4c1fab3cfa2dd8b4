"""uaq-monitor: a runtime OOD monitor for deep Q-learning agents (imports no torch).

Scores are the negative free energy ``logsumexp_a Q(s, a)``: higher = in-distribution.
"""

from importlib.metadata import PackageNotFoundError, version

from uaq_monitor.errors import (
    ArtifactError,
    CalibrationError,
    ConfigError,
    DependencyNotInstalled,
    ObservationError,
    UAQError,
)

try:
    __version__ = version("uaq-monitor")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"


def __getattr__(name: str):
    # Guard and friends load onnxruntime: import them on first use, not with the package.
    if name in ("Guard", "Decision", "BatchDecision"):
        from uaq_monitor.runtime import guard

        return getattr(guard, name)
    if name == "Calibration":
        from uaq_monitor.runtime.calibration import Calibration

        return Calibration
    if name == "load_artifact":
        from uaq_monitor.artifact import load_artifact

        return load_artifact
    raise AttributeError(f"module 'uaq_monitor' has no attribute {name!r}")


__all__ = [
    "ArtifactError",
    "BatchDecision",
    "Calibration",
    "CalibrationError",
    "ConfigError",
    "Decision",
    "DependencyNotInstalled",
    "Guard",
    "ObservationError",
    "UAQError",
    "__version__",
    "load_artifact",
]
