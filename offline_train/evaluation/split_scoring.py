"""What the commands that score the engine's events on a built split share (``onset_eval``, ``event_eval``).

Each reads the split's takes (only what it scores), optionally of one source,
scores them, prints a line per figure and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np


def parser(prog: str, doc: str, tune_help: str) -> argparse.ArgumentParser:
    """The options every scoring command has: --data --split --source --tune --out (each adds ``--model``)."""
    ap = argparse.ArgumentParser(prog=f"python -m offline_train.{prog}", description=doc.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a built dataset (make data)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", default="", help="only takes of this source (default: all)")
    ap.add_argument("--tune", action="store_true", help=tune_help)
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    return ap


def load_takes(prog: str, data: Path, split: str, source: str,
               read: Callable[[Any], dict[str, Any]]) -> list[SimpleNamespace]:
    """The split's takes (of ``source`` only, if given) as namespaces of ``name``, ``source``, ``fps`` and
    what ``read`` takes from the open npz. SystemExit when the split has no npz files at all."""
    files = sorted((Path(data) / split).glob("*.npz"))
    if not files:
        raise SystemExit(f"{prog}: no .npz files in {Path(data) / split} (expected a built dataset)")
    out = []
    for f in files:
        with np.load(f) as z:
            if source and str(z["source"]) != source:
                continue
            out.append(SimpleNamespace(name=f.stem, source=str(z["source"]), fps=int(z["fps"]), **read(z)))
    return out


def no_takes(prog: str, a: argparse.Namespace) -> int:
    """Say that the split has no takes (of the source asked for); the exit status 2."""
    print(f"{prog}: no {a.split} takes{' from ' + a.source if a.source else ''} in {a.data}", file=sys.stderr)
    return 2


def figures(s: dict, truth_key: str = "", what: str = "") -> str:
    """A score's F1, precision and recall (:func:`realtime.onsets.score`); with ``truth_key``, also its
    events for the ``what`` it matched and the median delay."""
    out = f"F1 {s['f1']:.3f} precision {s['precision']:.3f} recall {s['recall']:.3f}"
    if truth_key:
        out += (f", {s['events']} events for {s[truth_key]} {what}, "
                f"median delay {s['median_delay_ms']} ms")
    return out


def write(path: Path | None, res: dict) -> None:
    """The figures as JSON at ``path`` (nothing when None)."""
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=2))
