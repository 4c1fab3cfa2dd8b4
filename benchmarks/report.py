"""The benchmarks' common parts: the arguments of a seeded CartPole study, and the ending
(print the Markdown table, and write it to ``--out`` if given)."""

from __future__ import annotations

import argparse
from pathlib import Path


def runs_parser(doc: str, cache: str) -> argparse.ArgumentParser:
    """--env, --steps, --seeds, --jobs, --runs-dir (``~/.cache/uaq-monitor/<cache>``) and
    --out, with the defaults of the CartPole studies (CartPole-v0, 100k steps, seeds 0..4)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--env", default="CartPole-v0")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs (one torch thread each)")
    ap.add_argument("--runs-dir", default=str(Path.home() / ".cache/uaq-monitor" / cache))
    ap.add_argument("--out", default=None, help="markdown output (default docs/results/...)")
    return ap


def emit(md: str, out: str | None) -> None:
    print(md)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(md)
        print(f"wrote {out}")


#: A shift is harmful when it lowers the agent's return by more than this share (of the
#: nominal return, or of the game's score range on Atari): the shifts the targets are about.
HARMFUL_DROP = 0.10


def calibration_notes(notes: list[str]) -> list[str]:
    """The calibration's warnings and notes as a Markdown list under a heading (none: [])."""
    kept = sorted({n for n in notes if n.startswith(("warning", "note"))})
    return ["", "Calibration notes:", "", *[f"- {n}" for n in kept]] if kept else []
