"""The engine's real-time factor of two source trees, side by side (the README's before/after figures).

    git worktree add /tmp/before COMMIT
    .venv/bin/python docs/rtf_side_by_side.py /tmp/before . [--rounds 3] [--model FILE.onnx]

Each round measures every tree in turn, in a process of its own that imports
that tree's ``realtime`` package: the unpaced engine over the shipped demo,
pinned to the first CPU, OSC to a local receiver that sleeps between
datagrams (on the other CPUs) and, in a second measurement, without OSC; one
untimed warm-up pass, then the median of 5 timed passes. The same model file
serves every tree (default: this tree's shipped one), so only the code
differs. Works for trees from commit 58decdf on (it uses ``realtime.bench``'s
receiver and engine helpers, present since then).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent
PASSES = 5

_MEASURE = """
import os, sys, time, pathlib
import numpy as np
from realtime import bench
from realtime.sources import FileSource

model, osc = pathlib.Path(sys.argv[1]), sys.argv[2] == "osc"
cpus = os.sched_getaffinity(0)
os.sched_setaffinity(0, {min(cpus)})
drain = bench.Drain()
os.sched_setaffinity(drain.proc.pid, (cpus - {min(cpus)}) or cpus)
out, sink = bench._osc_sink(drain.port)
eng = bench._engine(model, [sink] if osc else [], threads=1, max_lag_s=None)
rtf = []
for i in range(1 + PASSES):
    eng.reset()
    src = FileSource(bench.DEMO_AUDIO, paced=False)
    t0 = time.perf_counter()
    eng.run(src.chunks(), flush=True)
    took = time.perf_counter() - t0
    src.close()
    if i:  # the first pass warms up
        rtf.append(took / (eng.stats.frames / eng.fps))
out.close()
drain.close()
print(float(np.median(rtf)))
""".replace("PASSES", str(PASSES))


def measure(tree: Path, model: Path, osc: bool) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run([sys.executable, "-c", _MEASURE, str(model), "osc" if osc else "none"], cwd=tree,
                         env=env, capture_output=True, text=True, check=False)
    if res.returncode:
        raise SystemExit(f"{tree}: the measurement failed:\n{res.stderr[-2000:]}")
    return float(res.stdout.split()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path, help="source trees (e.g. a git worktree and .)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--model", type=Path, default=HERE / "models" / "pretrained" / "default.onnx")
    a = ap.parse_args(argv)
    trees = [t.resolve() for t in a.trees]
    got: dict[tuple[Path, bool], list[float]] = {(t, o): [] for t in trees for o in (True, False)}
    for r in range(a.rounds):
        for osc in (True, False):
            for t in trees:
                v = measure(t, a.model.resolve(), osc)
                got[(t, osc)].append(v)
                print(f"round {r + 1}: {t} {'OSC to a sleeping receiver' if osc else 'no OSC':26s} {v:.4f}",
                      flush=True)
    for (t, osc), v in got.items():
        runs = " ".join(f"{x:.4f}" for x in v)
        print(f"{t}: {'OSC' if osc else 'no OSC'}: median {np.median(v):.4f} of {runs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
