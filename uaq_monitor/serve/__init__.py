"""The REST score-and-act service (extra: ``serve``). Imports no torch."""

from uaq_monitor.serve.app import create_app
from uaq_monitor.serve.settings import Settings

__all__ = ["Settings", "create_app"]
