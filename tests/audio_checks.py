"""Shared helpers of the renderer tests: tiny performances and level / pitch measurements."""

from __future__ import annotations

import librosa
import numpy as np

from models import labels as L
from offline_train.dataset.score import Performance, PlayedNote

SR = 24_000
STRING_OF = {55: L.G, 62: L.D, 67: L.G, 69: L.A, 71: L.A, 74: L.A, 76: L.E, 81: L.E}


def note(pitch: int, start: float, end: float, **kw) -> PlayedNote:
    """A played note with plausible defaults (1st position, index finger, down bow unless pizz)."""
    kw.setdefault("string", STRING_OF.get(pitch, L.A))
    kw.setdefault("position", 0)
    kw.setdefault("finger", 1)
    kw.setdefault("bow", L.DOWN if not kw.get("pizz") else None)
    return PlayedNote(pitch=pitch, start=start, end=end, **kw)


def perf(notes: list[PlayedNote], duration: float, seed: int = 0) -> Performance:
    return Performance("test", "synthetic", notes, duration, 120.0, seed=seed)


def seg(x: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """Samples between t0 and t1 seconds."""
    return x[int(t0 * SR) : int(t1 * SR)]


def power_db(x: np.ndarray) -> float:
    return float(10 * np.log10(np.mean(x.astype(np.float64) ** 2) + 1e-20))


def frame_db(x: np.ndarray, hop: int = 240) -> np.ndarray:
    """RMS level in dB per 10-ms frame."""
    n = len(x) // hop
    return 10 * np.log10(np.mean(x[: n * hop].reshape(n, hop).astype(np.float64) ** 2, axis=1) + 1e-20)


def f0_track(x: np.ndarray) -> np.ndarray:
    """YIN f0 (Hz), 10-ms hop, no prior on the pitch beyond the violin's range."""
    return librosa.yin(x.astype(np.float64), fmin=150, fmax=2500, sr=SR, frame_length=1024, hop_length=240)
