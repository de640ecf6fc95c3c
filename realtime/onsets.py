"""Note onsets from the log-mel stream: causal spectral flux with an adaptive threshold.

The engine's ``/syncviolin/event/note`` comes from here. Per frame, the flux
is the mean over bands of the rise of the log-mel since the previous frame
(half-wave rectified: only energy that appears counts, a new note's partials
or a re-attack, not a decay). A frame is an onset when its flux crosses above

    threshold = (1 + ratio) · mean(flux of the previous ``history`` frames) + delta

after being below it (the rising edge, so the event is not held back a frame
to find the peak), at least ``wait_s`` after the previous onset, and with a
whole ``history`` behind it since the stream started (or frames went
missing). The adaptive part follows the level of steady noise or tremolo;
``delta`` keeps digital silence and tiny changes quiet.

The defaults were chosen on the validation takes of the built dataset
(``python -m offline_train.evaluation.onset_eval --data data/full --split validation
--tune``); ``--split test --model FILE.onnx`` scores them against the test takes' true note
starts, beside the old rule (an onset whenever the model's played string,
finger, position or bow changed), which fired five times too often.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass

import numba
import numpy as np

SAME_ONSET_S = 0.03  # s, true note starts closer than this count as one onset (scoring)
TOLERANCE_S = 0.05  # s, an event this close to a true onset matches it (scoring; the MIREX onset task's)


@dataclass(frozen=True)
class OnsetConfig:
    delta: float = 0.156  # log-mel units per band (natural log), above the adaptive level
    ratio: float = 0.5  # the adaptive level is (1 + ratio) × the recent mean flux
    history: int = 4  # frames of recent flux in that mean
    wait_s: float = 0.05  # s, the shortest time between two onsets

    def __post_init__(self) -> None:
        for name in ("delta", "ratio", "wait_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"expected onset {name} to be a finite number >= 0, got {v!r}")
        if int(self.history) != self.history or self.history < 1:
            raise ValueError(f"expected onset history to be a whole number of frames >= 1, "
                             f"got {self.history!r}")


class OnsetDetector:
    """Feed log-mel frames in order with :meth:`push` (one (n_mels,) frame) → True at a note onset.

    ``reset()`` starts a new stream; :meth:`gap` says frames are missing (after a skip), so the next
    frame is not compared with an old one. The history a frame needs before it can fire also keeps
    quiet the first frames of a stream, whose analysis windows fill from the features' zero padding
    (sound appearing out of it is no note).
    """

    def __init__(self, fps: float, cfg: OnsetConfig | None = None) -> None:
        self.cfg = cfg or OnsetConfig()
        self.wait = max(1, int(round(self.cfg.wait_s * fps)))
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None
        self._hist = array("d", [0.0]) * self.cfg.history  # the recent flux, a ring
        self._i = 0  # frames pushed
        self._n = 0  # frames pushed since the stream started, or since the last gap
        self._above = False
        self._last = -(10**9)  # frame of the last onset

    def gap(self) -> None:
        """Frames were skipped: the next frame starts the comparison afresh (no onset from the jump)."""
        self._prev = None

    def push(self, mel: np.ndarray) -> bool:
        prev, cfg, i = self._prev, self.cfg, self._i
        self._i = i + 1
        if prev is None:
            self._prev = np.array(mel, np.float32)
            self._above = False
            self._n = 0
            return False
        n_seen = self._n  # flux values since the (re)start, before this one
        self._n = n_seen + 1
        flux = _rise(np.asarray(mel, np.float32), prev)
        hist = self._hist
        n = min(n_seen, cfg.history)  # the recent flux values (the first frame after a start has none)
        level = sum(hist[:n]) / n if n else 0.0
        hist[n_seen % cfg.history] = flux
        above = flux > (1.0 + cfg.ratio) * level + cfg.delta
        onset = above and not self._above and i - self._last >= self.wait and n_seen >= cfg.history
        self._above = above
        if onset:
            self._last = i
        return onset


def flux(mel: np.ndarray) -> np.ndarray:
    """(T,) spectral flux of a whole (T, n_mels) log-mel, as :class:`OnsetDetector` computes it (0 first)."""
    m = np.asarray(mel, np.float32)  # float32 as the frames come
    out = np.zeros(len(m))
    if len(m) > 1:
        prev = m[0].copy()
        for t in range(1, len(m)):
            out[t] = _rise(m[t], prev)
    return out


@numba.njit(numba.float64(numba.float32[:], numba.float32[:]), cache=True, nogil=True)
def _rise(mel, prev):  # pragma: no cover - compiled
    """The flux of frame ``mel`` after ``prev``: the mean over bands of max(mel - prev, 0), summed in
    float64; then ``prev`` becomes ``mel`` (one pass, one call per frame)."""
    s = 0.0
    for b in range(mel.shape[0]):
        d = mel[b] - prev[b]
        if d > 0.0:
            s += d
        prev[b] = mel[b]
    return s / mel.shape[0]


def pick(fx: np.ndarray, fps: float, cfg: OnsetConfig | None = None) -> np.ndarray:
    """(T,) bool onsets from a whole flux curve (:func:`flux`): :class:`OnsetDetector`'s decisions at once."""
    cfg = cfg or OnsetConfig()
    T, h = len(fx), cfg.history
    out = np.zeros(T, bool)
    if T < 2:
        return out
    c = np.concatenate([[0.0], np.cumsum(fx)])  # c[i] = fx[0] + … + fx[i-1]
    i = np.arange(T)
    lo = np.maximum(1, i - h)  # the level of frame i: the mean flux of frames lo … i-1 (frame 0 has none)
    n = i - lo
    level = np.where(n > 0, (c[i] - c[lo]) / np.maximum(n, 1), 0.0)
    above = fx > (1.0 + cfg.ratio) * level + cfg.delta
    above[0] = False
    rising = np.nonzero(above[1:] & ~above[:-1])[0] + 1
    rising = rising[rising > h]  # a frame needs a whole history of flux before it (the level) to fire
    wait, last = max(1, int(round(cfg.wait_s * fps))), -(10**9)
    for t in rising.tolist():
        if t - last >= wait:
            out[t] = True
            last = t
    return out


def onsets(mel: np.ndarray, fps: float, cfg: OnsetConfig | None = None) -> np.ndarray:
    """The frames of a whole (T, n_mels) log-mel where :class:`OnsetDetector` fires, as a (T,) bool array."""
    return pick(flux(mel), fps, cfg)


# ---------------------------------------------------------------- scoring against true note starts
def true_onsets(starts_s: np.ndarray) -> np.ndarray:
    """Note start times (s) → sorted onsets, starts within SAME_ONSET_S of the previous kept one merged."""
    keep: list[float] = []
    for s in np.sort(np.asarray(starts_s, np.float64).ravel()):
        if not keep or s - keep[-1] > SAME_ONSET_S:
            keep.append(float(s))
    return np.array(keep)


def match(events_s: np.ndarray, true_s: np.ndarray, tol: float = TOLERANCE_S) -> list[float]:
    """Greedy in time order: each event takes the earliest unmatched true onset within ±tol; the delays
    (event − true, s) of the matched events."""
    used = np.zeros(len(true_s), bool)
    delays = []
    for e in events_s:
        i = int(np.searchsorted(true_s, e - tol))
        while i < len(true_s) and true_s[i] <= e + tol:
            if not used[i]:
                used[i] = True
                delays.append(float(e - true_s[i]))
                break
            i += 1
    return delays


def score(events: list[np.ndarray], truths: list[np.ndarray], fps: float, tol: float = TOLERANCE_S) -> dict:
    """Events as (T,) bool per take (frame t is sent at its end, (t + 1) / fps) against true times (s),
    matched one to one within ±``tol`` s."""
    delays: list[float] = []
    n_events = n_true = 0
    for ev, tr in zip(events, truths, strict=True):
        times = (np.nonzero(ev)[0] + 1) / fps
        delays += match(times, tr, tol)
        n_events += len(times)
        n_true += len(tr)
    tp = len(delays)
    p = tp / n_events if n_events else 0.0
    r = tp / n_true if n_true else 0.0
    f = 2 * p * r / (p + r) if p + r else 0.0
    ms = 1000 * np.array(delays) if delays else None
    return {"precision": round(p, 4), "recall": round(r, 4), "f1": round(f, 4), "events": n_events,
            "true_onsets": n_true, "matched": tp,
            "median_delay_ms": None if ms is None else round(float(np.median(ms)), 1),
            "p90_delay_ms": None if ms is None else round(float(np.percentile(ms, 90)), 1)}
