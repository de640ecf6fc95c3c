"""How well the engine's note-onset events match the true note starts of built takes.

    python -m offline_train.evaluation.onset_eval --data data/full --split test \
        [--model FILE.onnx] [--out FILE.json]
    python -m offline_train.evaluation.onset_eval --data data/full --split validation --tune

Scores :mod:`realtime.onsets` (causal spectral flux on the takes' log-mel, the
features the engine computes) against each take's note starts (notes starting
within 30 ms of each other count once: a chord, a double stop). An event
matches an unmatched true start within ±50 ms of the event's frame end time
(the time it is sent, look-ahead aside), the tolerance of the MIREX onset task;
precision, recall and F1 over all takes, and the median and p90 delay of the
matched events. With ``--model``, the rule the engine used before is scored
beside it: an onset whenever the model's played (bow, string, finger,
position) changes while a string sounds. ``--tune`` searches the detector's
settings on the split and prints the best by F1 (tune on validation, report
test).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from models import labels as L
from realtime.onsets import TOLERANCE_S, OnsetConfig, flux, onsets, pick, score, true_onsets

from . import split_scoring as SS

TUNE_GRID = {"delta": (0.08, 0.156, 0.23, 0.31), "ratio": (0.0, 0.5, 1.0), "history": (2, 4, 8),
             "wait_s": (0.03, 0.05, 0.08)}


def label_rule(codes: np.ndarray) -> np.ndarray:
    """The old rule on (T, 4) codes: True where the played state changed while a string sounds."""
    s = L.HEADS.index("string")
    out = np.zeros(len(codes), bool)
    out[1:] = np.any(codes[1:] != codes[:-1], axis=1) & (codes[1:, s] != L.NONE["string"])
    return out


def _starts(z) -> np.ndarray:
    """A built take's note start times (s)."""
    cols = [str(c) for c in z["note_columns"]]
    return z["notes"][:, cols.index("start_s")] if len(z["notes"]) else np.zeros(0)


def load_takes(data: Path, split: str, source: str = "") -> list[SimpleNamespace]:
    """The split's takes as (name, source, fps, mel, onsets): only what scoring needs is read."""
    return SS.load_takes("onset_eval", data, split, source,
                         lambda z: {"mel": z["mel"], "onsets": true_onsets(_starts(z))})


def tune(takes: list, fps: float) -> list[tuple[dict, dict]]:
    """Every TUNE_GRID setting scored on ``takes``, best F1 first."""
    results = []
    fluxes = [flux(t.mel) for t in takes]
    for delta, ratio, history, wait_s in itertools.product(*TUNE_GRID.values()):
        cfg = OnsetConfig(delta=float(delta), ratio=float(ratio), history=int(history), wait_s=float(wait_s))
        s = score([pick(f, fps, cfg) for f in fluxes], [t.onsets for t in takes], fps)
        results.append(({"delta": delta, "ratio": ratio, "history": history, "wait_s": wait_s}, s))
    return sorted(results, key=lambda r: -r[1]["f1"])


def main(argv=None) -> int:
    ap = SS.parser("onset_eval", __doc__, "search the detector's settings (prints the best)")
    ap.add_argument("--model", type=Path, default=None, help="also score the old label-change rule of this "
                                                                 "streaming model file (.onnx)")
    a = ap.parse_args(argv)
    takes = load_takes(a.data, a.split, a.source)
    if not takes:
        return SS.no_takes("onset_eval", a)
    fps = takes[0].fps
    truths = [t.onsets for t in takes]
    res: dict = {"split": a.split, "source": a.source or "all", "takes": len(takes),
                 "tolerance_s": TOLERANCE_S,
                 "config": {k: getattr(OnsetConfig(), k) for k in TUNE_GRID}}
    res["spectral_flux"] = score([onsets(t.mel, fps) for t in takes], truths, fps)
    if a.model is not None:
        from .evaluate import open_model_file, stream_model_file, take_audio

        st = open_model_file(a.model, fps)
        codes = [stream_model_file(st, cast(Any, t), *take_audio(a.data, a.split, t.name)).codes()
                 for t in takes]
        res["label_rule"] = score([label_rule(c) for c in codes], truths, fps)
    for name in ("spectral_flux", "label_rule"):
        if name in res:
            s = res[name]
            print(f"onset_eval: {a.split} ({len(takes)} takes) {name}: "
                  f"{SS.figures(s, 'true_onsets', 'onsets')}")
    if a.tune:
        ranked = tune(takes, fps)
        res["tuned"] = [{"config": c, **s} for c, s in ranked[:10]]
        for c, s in ranked[:5]:
            print(f"onset_eval: tune {c}: {SS.figures(s)}")
    SS.write(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
