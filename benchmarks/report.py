"""The benchmarks' common ending: print the Markdown table, and write it to ``--out`` if given."""

from __future__ import annotations

from pathlib import Path


def emit(md: str, out: str | None) -> None:
    print(md)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(md)
        print(f"wrote {out}")
