"""How well the engine's bow and string events match the labels' changes in built takes.

    python -m offline_train.event_eval --data data/full --split test [--model FILE.onnx] [--out FILE.json]
    python -m offline_train.event_eval --data data/full --split validation --tune

Streams the model file (default: the shipped model) over each take, as the
engine does, and scores its events (:mod:`realtime.events`: a change of the
bow direction or string once the new value has held) against the frames
where the take's labels change to a direction or a string. An event matches
an unmatched labelled change within ±:data:`realtime.events.TOLERANCE_S`
(frame end times on both sides); precision, recall and F1 over all takes and
the median delay, for the default holds beside the raw frame codes (hold 0).
``--tune`` scores every hold of :data:`HOLDS_MS` per head and prints the best
by F1 (tune on validation, report test).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from realtime.events import EVENT_HEADS, TOLERANCE_S, HoldConfig, changes, held
from realtime.onsets import score

from . import split_scoring as SS

HOLDS_MS = (0.0, 17.0, 33.0, 50.0, 67.0, 100.0, 133.0)
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "pretrained" / "default.onnx"


def load_takes(data: Path, split: str, source: str = "") -> list[SimpleNamespace]:
    """The split's takes as (name, source, fps, mel, labels)."""
    return SS.load_takes("event_eval", data, split, source,
                         lambda z: {"mel": z["mel"], "labels": z["labels"].astype(np.int64)})


def score_head(codes: list[np.ndarray], labels: list[np.ndarray], head: str, hold_ms: float,
               fps: int) -> dict:
    """The events of ``head`` from per-take (T, 4) frame codes at one hold, against the labels' changes."""
    cfg = HoldConfig(**{f"{h}_ms": (hold_ms if h == head else 0.0) for h in EVENT_HEADS})
    holds = cfg.frames(fps)
    events = [changes(held(c, holds), head) for c in codes]
    truths = [(np.nonzero(changes(lab, head))[0] + 1) / fps for lab in labels]
    s = score(events, truths, fps, tol=TOLERANCE_S)
    s["true_changes"] = s.pop("true_onsets")
    return {"hold_ms": hold_ms, **s}


def main(argv=None) -> int:
    ap = SS.parser("event_eval", __doc__, "score every hold in HOLDS_MS (prints the best)")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="streaming model file (.onnx)")
    a = ap.parse_args(argv)
    takes = load_takes(a.data, a.split, a.source)
    if not takes:
        return SS.no_takes("event_eval", a)
    from .evaluate import open_model_file, stream_model_file

    fps = takes[0].fps
    st = open_model_file(a.model, fps)
    codes = [stream_model_file(st, cast(Any, t)).codes().astype(np.int64) for t in takes]
    labels = [t.labels for t in takes]
    default = HoldConfig()
    res: dict = {"split": a.split, "source": a.source or "all", "takes": len(takes), "model": str(a.model),
                 "tolerance_s": TOLERANCE_S}
    for head in EVENT_HEADS:
        hold = getattr(default, f"{head}_ms")
        r: dict[str, Any] = {"raw": score_head(codes, labels, head, 0.0, fps),
                             "held": score_head(codes, labels, head, hold, fps)}
        if a.tune:
            r["tuned"] = sorted((score_head(codes, labels, head, h, fps) for h in HOLDS_MS),
                                key=lambda s: -s["f1"])
        res[head] = r
        for name in ("raw", "held"):
            s = r[name]
            print(f"event_eval: {a.split} ({len(takes)} takes) {head} {name} (hold {s['hold_ms']:g} ms): "
                  f"{SS.figures(s, 'true_changes', 'changes')}")
        for s in r.get("tuned", [])[:3]:
            print(f"event_eval: tune {head} hold {s['hold_ms']:g} ms: {SS.figures(s)}, {s['events']} events")
    SS.write(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
