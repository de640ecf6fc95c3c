"""The engine under a CPU hog (the README's overload figures):

    .venv/bin/python docs/overload.py [--per-core 16] [--hog 5] [--before 5] [--after 5] [--json OUT]

A paced `syncviolin replay --loop` of the shipped demo runs in its own process to a local receiver;
after --before seconds, --per-core busy processes for every core run for --hog seconds; --after seconds
later it is stopped. Printed: what the engine dropped and answered late, how late frames arrived (before,
during, in the first second after and later), how long after the hog it was back to real time (every
frame less than 50 ms late), its resident memory, and whether every frame sent arrived.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from realtime.faults import measure_overload  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--per-core", type=int, default=16, help="busy processes per core (default 16)")
    p.add_argument("--hog", type=float, default=5.0, help="s of hog (default 5)")
    p.add_argument("--before", type=float, default=5.0, help="s before the hog (default 5)")
    p.add_argument("--after", type=float, default=5.0, help="s after the hog (default 5)")
    p.add_argument("--model", type=Path, default=None, help="model file (default: the shipped one)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = p.parse_args()
    r = measure_overload(a.model, before_s=a.before, hog_s=a.hog, after_s=a.after, per_core=a.per_core,
                         log=lambda m: print(m, file=sys.stderr, flush=True))
    text = json.dumps(r, indent=2)
    print(text)
    if a.json is not None:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
