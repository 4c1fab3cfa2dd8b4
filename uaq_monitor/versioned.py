"""The one reader of the package's versioned JSON documents: calibration files, checkpoint
configs and model metadata. Each is a JSON object naming its format and version; a reader
refuses another format or a version it does not read, with the file and both versions in
the message."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from uaq_monitor.errors import UAQError


def parse_versioned(
    text: str | bytes,
    where: str,
    *,
    version: int | tuple[int, ...],
    error: type[UAQError],
    format: str | None = None,
    version_key: str = "format_version",
) -> dict[str, Any]:
    """Parse ``text`` as a JSON object of ``format`` (its ``"format"`` key; None = no such key)
    whose ``version_key`` is ``version`` (or one of a tuple of versions); raise ``error``
    naming ``where`` otherwise."""
    try:
        data = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{where} is not valid JSON: {exc}") from exc
    if format is not None and (not isinstance(data, dict) or data.get("format") != format):
        raise error(f"{where} is not a {format} file")
    if not isinstance(data, dict):
        raise error(f"{where}: expected a JSON object, got {type(data).__name__}")
    versions = version if isinstance(version, tuple) else (version,)
    if data.get(version_key) not in versions:
        got, reads = data.get(version_key), " or ".join(map(str, versions))
        raise error(f"{where}: {version_key} {got!r}; this version reads {reads}")
    return data


def read_versioned(path: str | Path, **kwargs: Any) -> dict[str, Any]:
    """:func:`parse_versioned` on the contents of ``path`` (an unreadable file: ``error``)."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise kwargs["error"](f"cannot read {p}: {exc}") from exc
    return parse_versioned(text, str(p), **kwargs)
