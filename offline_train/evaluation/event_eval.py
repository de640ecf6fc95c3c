"""How well the engine's bow and string events match the labels' changes in built takes.

    python -m offline_train.evaluation.event_eval --data data/full --split test \
        [--model FILE.onnx] [--out FILE.json]
    python -m offline_train.evaluation.event_eval --data data/full --split validation --tune

Streams the model file (default: the shipped model) over each take, as the
engine does, and scores its events (:mod:`realtime.events`: a change of the
bow direction or string once the new value has held, for less long just after
a heard note onset) against the frames where the take's labels change to a
direction or a string. An event matches an unmatched labelled change within
±:data:`realtime.events.TOLERANCE_S` (frame end times on both sides);
precision, recall and F1 over all takes and the median delay, for the default
holds (``held``) beside the raw frame codes (``raw``, no hold) and a plain hold
that ignores the onsets (``plain``: 17 ms bow, 33 ms string). ``--tune``
scores every setting of :data:`TUNE_GRID` per head and prints the best by F1
(tune on validation, report test). ``--plot FILE.png`` draws a few seconds of
one take (the first YTVF one, if any): the labels, the frame codes, the held
codes, the events and the heard onsets.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np

from models import labels as L
from realtime.events import EVENT_HEADS, TOLERANCE_S, HoldConfig, change_times, changes, held
from realtime.onsets import onsets, score

from . import split_scoring as SS

# per head: hold (ms, at most 117: an event never later than that), hold after an onset, onset window
TUNE_GRID = {"hold_ms": (0.0, 17.0, 33.0, 50.0, 67.0, 100.0, 117.0), "onset_ms": (0.0, 17.0, 33.0),
             "window_ms": (50.0, 100.0)}
PLAIN_MS = {"bow": 17.0, "string": 33.0}  # the plain holds (no onset path), the best such on validation
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "pretrained" / "default.onnx"


def load_takes(data: Path, split: str, source: str = "") -> list[SimpleNamespace]:
    """The split's takes as (name, source, fps, mel, labels, onsets: the engine's detector on the mel)."""
    def read(z) -> dict:
        return {"mel": z["mel"], "labels": z["labels"].astype(np.int64),
                "onsets": onsets(z["mel"], int(z["fps"]))}

    return SS.load_takes("event_eval", data, split, source, read)


def head_config(head: str, hold_ms: float, onset_ms: float, window_ms: float) -> HoldConfig:
    """``head``'s holds as given, the other head's off."""
    other = next(h for h in EVENT_HEADS if h != head)
    return HoldConfig(**{f"{head}_ms": hold_ms, f"{head}_onset_ms": onset_ms, "onset_window_ms": window_ms,
                         f"{other}_ms": 0.0, f"{other}_onset_ms": 0.0})


def score_head(takes: list, codes: list[np.ndarray], truths: list[np.ndarray], head: str,
               cfg: HoldConfig) -> dict:
    """The events of ``head`` from per-take (T, 4) frame codes under ``cfg``, against the times of the
    labels' changes (``truths``, per take)."""
    fps = takes[0].fps
    holds, fast, window = cfg.frames(fps)
    events = [changes(held(c, holds, fast, window, t.onsets), head)
              for c, t in zip(codes, takes, strict=True)]
    s = score(events, truths, fps, tol=TOLERANCE_S)
    s["true_changes"] = s.pop("true_onsets")
    return {"hold_ms": getattr(cfg, f"{head}_ms"), "onset_ms": getattr(cfg, f"{head}_onset_ms"),
            "window_ms": cfg.onset_window_ms, **s}


def main(argv=None) -> int:
    ap = SS.parser("event_eval", __doc__, "score every hold in HOLDS_MS (prints the best)")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="streaming model file (.onnx)")
    ap.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                    help="draw a few seconds of one take's events (the first YTVF take, if any)")
    a = ap.parse_args(argv)
    takes = load_takes(a.data, a.split, a.source)
    if not takes:
        return SS.no_takes("event_eval", a)
    from .evaluate import open_model_file, stream_model_file, take_audio

    fps = takes[0].fps
    st = open_model_file(a.model, fps)
    codes = [stream_model_file(st, cast(Any, t), *take_audio(a.data, a.split, t.name)).codes()
             .astype(np.int64) for t in takes]
    default = HoldConfig()
    res: dict = {"split": a.split, "source": a.source or "all", "takes": len(takes), "model": str(a.model),
                 "tolerance_s": TOLERANCE_S}
    for head in EVENT_HEADS:
        plain = PLAIN_MS[head]
        truths = [change_times(t.labels, head, fps) for t in takes]
        r: dict[str, Any] = {
            "raw": score_head(takes, codes, truths, head, head_config(head, 0.0, 0.0, 0.0)),
            "plain": score_head(takes, codes, truths, head, head_config(head, plain, plain, 0.0)),
            "held": score_head(takes, codes, truths, head, head_config(
                head, getattr(default, f"{head}_ms"), getattr(default, f"{head}_onset_ms"),
                default.onset_window_ms))}
        if a.tune:
            r["tuned"] = sorted((score_head(takes, codes, truths, head, head_config(head, *v))
                                 for v in itertools.product(*TUNE_GRID.values())), key=lambda s: -s["f1"])
        res[head] = r
        for name in ("raw", "plain", "held"):
            s = r[name]
            print(f"event_eval: {a.split} ({len(takes)} takes) {head} {name} ({_holds(s)}): "
                  f"{SS.figures(s, 'true_changes', 'changes')}")
        for s in r.get("tuned", [])[:3]:
            print(f"event_eval: tune {head} {_holds(s)}: {SS.figures(s)}, {s['events']} events")
    if a.plot:
        k = next((i for i, t in enumerate(takes) if t.source == "ytvf"), 0)
        a.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_excerpt(takes[k], codes[k], a.plot)
    SS.write(a.out, res)
    return 0


PLOT_SECONDS = 6.0


def plot_excerpt(take: SimpleNamespace, codes: np.ndarray, path: Path, cfg: HoldConfig | None = None) -> None:
    """The :data:`PLOT_SECONDS` of ``take`` with the most labelled changes: per event head, the labels, the
    frame codes and the held codes (their steps), the labelled changes and the events (marks), the heard
    onsets (lines)."""
    from .evaluate import _plt

    plt = _plt()
    cfg = cfg or HoldConfig()
    fps = take.fps
    hd = held(codes, *cfg.frames(fps), onsets=take.onsets)
    n = min(len(codes), int(PLOT_SECONDS * fps))
    busy = np.sum([changes(take.labels, h) for h in EVENT_HEADS], axis=0)  # the window with most changes
    s0 = int(np.argmax(np.convolve(busy, np.ones(n), "valid"))) if len(codes) > n else 0
    t = (np.arange(s0, s0 + n) + 1.0) / fps
    fig, axes = plt.subplots(len(EVENT_HEADS), 1, figsize=(11, 5.5), sharex=True)
    for ax, head in zip(axes, EVENT_HEADS, strict=True):
        i = L.HEADS.index(head)
        names = list(L.CLASSES[head])
        for on in t[take.onsets[s0:s0 + n]]:
            ax.axvline(on, color="0.85", lw=0.8, zorder=0)
        ax.step(t, take.labels[s0:s0 + n, i], where="post", color="black", lw=2.2, label="labels")
        ax.step(t, codes[s0:s0 + n, i] + 0.12, where="post", color="tab:orange", lw=0.9, alpha=0.8,
                label="frame codes (/playing)")
        ax.step(t, np.where(hd[s0:s0 + n, i] >= 0, hd[s0:s0 + n, i], np.nan) - 0.12, where="post",
                color="tab:blue", lw=1.6, label="held codes")
        for rows, y, mark, color, what in (
                (changes(take.labels, head), len(names) - 0.35, "v", "black", "labelled change"),
                (changes(codes, head), len(names) - 0.6, "|", "tab:orange", "event on every change (before)"),
                (changes(hd, head), len(names) - 0.85, "o", "tab:blue", "event now")):
            e = t[rows[s0:s0 + n]]
            ax.plot(e, np.full(len(e), y), mark, color=color, ms=5, ls="none", label=what)
        ax.set_yticks(range(len(names)), names)
        ax.set_ylim(-0.5, len(names) - 0.2)
        ax.set_ylabel(head)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_title(f"bow and string events, {take.name} (grey lines: heard note onsets)")
    axes[-1].set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _holds(s: dict) -> str:
    return f"hold {s['hold_ms']:g} ms, {s['onset_ms']:g} ms within {s['window_ms']:g} ms of an onset"


if __name__ == "__main__":
    raise SystemExit(main())
