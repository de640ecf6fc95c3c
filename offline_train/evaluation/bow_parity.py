"""Could tracking the alternation of bow strokes lift bow-direction accuracy? An upper-bound analysis.

    python -m offline_train.evaluation.bow_parity --model models/pretrained/default-fp32.onnx --data data/full

A model file's bow posteriors on the held-out test takes (YTVF by default),
streamed as the engine runs them, go through a two-state forward filter
(up / down) that flips its belief at candidate stroke boundaries and weighs
each frame's posterior with exponent ``lambda`` (frames within a stroke are
far from independent evidence). Two kinds of boundaries:

* ``oracle``: the true stroke changes, read off the frame labels — what a
  perfect causal bow-change detector would give (flip probability 0.95);
* ``onsets``: every true note start, flipping with the share of note starts
  that change the bow (a slur keeps it) — what a good onset detector gives.

Prints note-level bow accuracy (:func:`offline_train.evaluation.metrics.note_accuracy`)
for the shipped argmax and each filter setting, and writes them as JSON with
``--out``. Causal: the filter at frame t reads frames ≤ t only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from models import labels as L

from . import metrics as M

UP, DOWN, NONE = L.UP, L.DOWN, L.NONE["bow"]
LAMBDAS = (0.02, 0.05, 0.1, 0.3, 1.0)
ORACLE_FLIP = 0.95


def stroke_changes(true_bow: np.ndarray) -> np.ndarray:
    """(T,) bool: frames whose bowed direction differs from the previous bowed frame's."""
    out = np.zeros(len(true_bow), bool)
    last = -1
    for i, b in enumerate(np.asarray(true_bow)):
        if b in (UP, DOWN):
            out[i] = last in (UP, DOWN) and b != last
            last = int(b)
    return out


def note_starts(notes: np.ndarray, n_frames: int, fps: float) -> np.ndarray:
    """(T,) bool: the first frame of every note."""
    out = np.zeros(n_frames, bool)
    t0, _ = M.note_frames(notes, n_frames, fps)
    out[t0[t0 < n_frames]] = True
    return out


def parity_filter(post: np.ndarray, flip_at: np.ndarray, p_flip: float, lam: float,
                  prior_down: float = 0.5) -> np.ndarray:
    """Causal bow codes (T,) from bow posteriors (T, 3): a forward filter over direction with flips.

    At a frame of ``flip_at`` the belief swaps with probability ``p_flip``;
    every frame multiplies it by its (up, down) posteriors to the power
    ``lam``. A frame whose ``none`` posterior is over 0.5 is ``none``.
    """
    b = np.array([1.0 - prior_down, prior_down])  # (up, down)
    out = np.empty(len(post), np.int64)
    for i, p in enumerate(post):
        if flip_at[i]:
            b = p_flip * b[::-1] + (1.0 - p_flip) * b
        b = b * (np.array([p[UP], p[DOWN]]) + 1e-9) ** lam
        b /= b.sum()
        out[i] = NONE if p[NONE] > 0.5 else (UP, DOWN)[int(np.argmax(b))]
    return out


def note_bow_accuracy(takes: list, bow_codes: list[np.ndarray]) -> float:
    """Note-level bow accuracy over all ``takes`` pooled, with each take's bow codes (T,) replaced."""
    right = n = 0.0
    for t, b in zip(takes, bow_codes, strict=True):
        codes = t.labels.astype(np.int64)
        codes[:, L.HEADS.index("bow")] = b
        r = M.note_accuracy(codes, t.notes, t.fps)
        right += r["acc"]["bow"] * r["n"]["bow"]
        n += r["n"]["bow"]
    return right / n if n else float("nan")


def analyse(takes: list, posts: list[np.ndarray], lambdas=LAMBDAS, log=print) -> dict:
    """The figures of the module docstring for ``takes`` and their bow posteriors ``posts`` (T, 3)."""
    bow = L.HEADS.index("bow")
    changes = [stroke_changes(t.labels[:, bow]) for t in takes]
    starts = [note_starts(t.notes, len(t), t.fps) for t in takes]
    share = float(sum((c & s).sum() for c, s in zip(changes, starts, strict=True))
                  / max(1, sum(s.sum() for s in starts)))
    argmax = note_bow_accuracy(takes, [p.argmax(-1) for p in posts])
    log(f"bow_parity: {len(takes)} takes; argmax (as shipped) {argmax:.3f} of notes; "
        f"{100 * share:.0f} % of note starts change the bow")
    oracle: dict[str, float] = {}
    onsets: dict[str, float] = {}
    pairs = list(zip(posts, changes, starts, strict=True))
    for lam in lambdas:
        o = oracle[str(lam)] = note_bow_accuracy(
            takes, [parity_filter(p, c, ORACLE_FLIP, lam) for p, c, _ in pairs])
        n = onsets[str(lam)] = note_bow_accuracy(
            takes, [parity_filter(p, s, share, lam) for p, _, s in pairs])
        log(f"bow_parity: lambda {lam:<5}: true stroke changes {o:.3f}, note starts {n:.3f}")
    res = {"takes": len(takes), "argmax": argmax, "onsets_changing_the_bow": share, "oracle": oracle,
           "onsets": onsets}
    return res


def model_file_posteriors(model: Path, takes: list, data: Path, split: str) -> list[np.ndarray]:
    """Each take's bow posteriors (T, 3) from a streaming model file (streamed as the engine does),
    aligned with the frames."""
    from .evaluate import open_model_file, stream_model_file, take_audio

    st = open_model_file(model, takes[0].fps)
    return [stream_model_file(st, t, *take_audio(data, split, t.name)).posteriors["bow"] for t in takes]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.bow_parity",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="a streaming model file (.onnx)")
    ap.add_argument("--data", type=Path, required=True, help="a built dataset (make data)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", default="ytvf", help="only takes of this source ('' for all)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)
    from offline_train.training.data import load_split

    takes = [t for t in load_split(a.data, a.split)
             if t.notes is not None and (not a.source or t.source == a.source)]
    if not takes:
        where = f" from {a.source}" if a.source else ""
        print(f"bow_parity: no {a.split} takes with notes{where} in {a.data}",
              file=sys.stderr)
        return 2
    res = analyse(takes, model_file_posteriors(a.model, takes, a.data, a.split))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
