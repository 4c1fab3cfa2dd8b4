"""The exception tree of uaq-monitor.

Every error the package raises on bad input derives from :class:`UAQError`, so a control loop
can catch one class and keep running.
"""

from __future__ import annotations


class UAQError(Exception):
    """Base class of every error raised by uaq-monitor."""


class ArtifactError(UAQError):
    """A model artifact or checkpoint is missing, corrupt, truncated or of another kind."""


class ObservationError(UAQError, ValueError):
    """An observation has the wrong shape or dtype for the model."""


class CalibrationError(UAQError):
    """A calibration is missing, malformed, or belongs to another model."""


class ConfigError(UAQError, ValueError):
    """A configuration value is out of its allowed range or names an unknown option."""


class DependencyNotInstalled(UAQError, ImportError):
    """An optional dependency is missing; the message names the pip extra that installs it."""

    def __init__(self, module: str, extra: str, *, package: str = "uaq-monitor") -> None:
        super().__init__(
            f"{module!r} is not installed; it comes with {package}'s {extra!r} extra: "
            f"pip install '{package}[{extra}]'"
        )
        self.module = module
        self.extra = extra


def require(module: str, extra: str):
    """Import ``module`` or raise :class:`DependencyNotInstalled` naming ``extra``."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise DependencyNotInstalled(module, extra) from exc
