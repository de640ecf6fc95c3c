"""The heard pitch, frame by frame and causally: f0 and a voicing confidence (DESIGN.md §8b).

:class:`PitchStream` is the engine's tracker: YIN (de Cheveigné and Kawahara, "YIN, a fundamental
frequency estimator for speech and music", JASA 2002) on the engine's own framing — for frame
``t`` (its last sample ``T = (t + 1) · hop`` at 24 kHz, DESIGN.md §3) the difference function is
taken over the :data:`WINDOW` samples that end ``lookahead`` samples after ``T`` against the same
samples one lag earlier, so nothing later than ``T + lookahead`` is read (default look-ahead 0:
the pitch is as causal as the features). Per frame:

1. the squared difference ``d(τ)`` for every lag from :data:`FMAX_HZ` down to :data:`FMIN_HZ`
   (a violin's range with room for tuning and vibrato), its cumulative-mean normalisation ``d'(τ)``;
2. the first dip of ``d'`` below :attr:`PitchConfig.threshold` (the smallest lag that is a local
   minimum there: the fundamental, not a sub-octave; a strict threshold keeps a strong second
   harmonic from passing for the note an octave up), else the global minimum; a parabola through
   the raw difference at the minimum and its neighbours gives the lag between samples;
3. f0 = sample rate / lag and a confidence of ``1 - d'(lag)`` (0 when the window's peak is below
   :attr:`PitchConfig.silence_peak`); f0 is reported as 0 where the confidence is under
   :attr:`PitchConfig.voiced`.

Which tracker runs here was chosen by measurement on real violin recordings
(``python -m offline_train.evaluation.pitch_trackers``; README, *Pitch in the loop*). The per-frame
kernel is compiled by numba at import (a few µs a frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from models.features import FeatureConfig

FMIN_HZ = 150.0  # below open G (196 Hz) with room for a low tuning
FMAX_HZ = 3400.0  # above the top of the E string (G7, 3136 Hz)
WINDOW_S = 0.020  # the integration window: two periods of the lowest note and a little more


@dataclass(frozen=True)
class PitchConfig:
    """The tracker's settings."""

    lookahead_ms: float = 0.0  # how far past the frame's last sample the window may reach (≤ 50 ms)
    threshold: float = 0.1  # YIN's absolute threshold on the normalised difference (the period's dip)
    voiced: float = 0.7  # confidence from which a frame's f0 is reported (else 0): d' at most 0.3
    silence_peak: float = 1e-3  # a window peaking below this is silence (confidence 0)

    def __post_init__(self) -> None:
        if not (0.0 <= self.lookahead_ms <= 50.0):
            raise ValueError(f"pitch look-ahead must be within 0..50 ms, got {self.lookahead_ms!r}")
        for name in ("threshold", "voiced"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"pitch {name} must be in (0, 1), got {v!r}")
        if not self.silence_peak >= 0.0:
            raise ValueError(f"pitch silence_peak must be >= 0, got {self.silence_peak!r}")


_SIGNATURE = numba.types.UniTuple(numba.float64, 2)(numba.float32[::1], numba.int64, numba.int64, numba.int64,
                                                    numba.float64, numba.float64)


@numba.njit(_SIGNATURE, cache=True, nogil=True, fastmath=True)
def _yin(x, window, tau_min, tau_max, threshold, silence_peak):
    """(lag in samples, normalised difference at it) of the last ``window`` samples of ``x`` against the
    same span ``τ`` samples earlier (``x`` holds ``window + tau_max`` samples); lag 0 for silence."""
    n = x.shape[0]
    start = n - window
    peak = 0.0
    for j in range(start, n):
        a = abs(x[j])
        if a > peak:
            peak = a
    if peak < silence_peak:
        return 0.0, 1.0
    d = np.ones(tau_max + 2)
    raw = np.zeros(tau_max + 2)
    running = 0.0
    best = -1
    now = x[start:]
    for tau in range(1, tau_max + 2):
        # the same span ``tau`` earlier, as a view: indices from 0 up let the loop vectorise (``x[j - tau]``
        # needs numba's negative-index check, which kept it scalar, about 20× slower)
        then = x[start - tau: n - tau]
        acc = np.float32(0.0)
        for j in range(window):
            e = now[j] - then[j]
            acc += e * e
        running += acc
        raw[tau] = acc
        d[tau] = acc * tau / running if running > 0.0 else 1.0
        # the first dip below the threshold, once it stops falling (its right neighbour is in)
        if tau > tau_min and d[tau - 1] < threshold and d[tau] >= d[tau - 1]:
            best = tau - 1
            break
    if best < 0:
        best = tau_min
        for tau in range(tau_min, tau_max + 1):
            if d[tau] < d[best]:
                best = tau
    lag = float(best)
    # between samples: a parabola through the raw difference around the dip (less biased than through d')
    den = raw[best - 1] - 2.0 * raw[best] + raw[best + 1]
    if den > 0.0:
        shift = 0.5 * (raw[best - 1] - raw[best + 1]) / den
        if -1.0 < shift < 1.0:
            lag += shift
    return lag, d[best]


class PitchStream:
    """Streaming pitch on the engine's frames: :meth:`push` 24 kHz samples → ``(f0_hz, confidence)`` for
    every frame that became ready (frame ``t`` once sample ``(t + 1) · hop + lookahead`` is in), in order.
    """

    def __init__(self, features: FeatureConfig | None = None, config: PitchConfig | None = None) -> None:
        feat = features or FeatureConfig()
        self.cfg = config or PitchConfig()
        self.sample_rate, self.hop = feat.sample_rate, feat.hop
        self.lookahead = int(round(self.cfg.lookahead_ms * self.sample_rate / 1000.0))
        self.window = int(round(WINDOW_S * self.sample_rate))
        self.tau_min = max(2, int(math.floor(self.sample_rate / FMAX_HZ)))
        self.tau_max = int(math.ceil(self.sample_rate / FMIN_HZ))
        self.span = self.window + self.tau_max + 1  # samples one frame's estimate reads
        self.reset()

    @property
    def lookahead_frames(self) -> int:
        """Frames by which the pitch comes after the features (the look-ahead, rounded up to frames)."""
        return -(-self.lookahead // self.hop)

    def reset(self) -> None:
        self._buf = np.zeros(self.span + self.hop, np.float32)  # zeros before the stream starts
        self._fill = self.span  # samples in _buf (its head is the zero history)
        self._received = 0
        self._next = 0  # the next frame to estimate

    def warm_up(self) -> None:
        """Run the kernel once (it is compiled at import; this touches its code and buffers)."""
        self.estimate(np.zeros(self.span, np.float32))

    def estimate(self, x: np.ndarray) -> tuple[float, float]:
        """(f0 Hz or 0, confidence) of the last :attr:`window` samples of ``x`` (at least :attr:`span`)."""
        f0, conf = self.estimate_raw(x)
        return (f0 if conf >= self.cfg.voiced else 0.0), conf

    def estimate_raw(self, x: np.ndarray) -> tuple[float, float]:
        """(the period's f0 Hz, confidence) whatever the voicing (0 Hz only for silence): for evaluation."""
        lag, dmin = _yin(np.ascontiguousarray(x[-self.span:], dtype=np.float32), self.window, self.tau_min,
                         self.tau_max, self.cfg.threshold, self.cfg.silence_peak)
        if lag <= 0.0:
            return 0.0, 0.0
        return self.sample_rate / lag, max(0.0, 1.0 - dmin)

    def push(self, samples: np.ndarray) -> list[tuple[float, float]]:
        x = np.asarray(samples, dtype=np.float32).ravel()
        if self._fill + len(x) > len(self._buf):  # keep the last span samples at the head, and room for x
            keep = self._buf[self._fill - self.span: self._fill].copy()
            size = max(len(self._buf), self.span + len(x) + self.hop, 4 * self.span)
            if size > len(self._buf):  # grows only for a chunk longer than any before: bounded memory
                self._buf = np.zeros(size, np.float32)
            self._buf[: self.span] = keep
            self._fill = self.span
        self._buf[self._fill: self._fill + len(x)] = x
        self._fill += len(x)
        self._received += len(x)
        out = []
        while (self._next + 1) * self.hop + self.lookahead <= self._received:
            end = (self._next + 1) * self.hop + self.lookahead  # stream sample after the window
            stop = self._fill - (self._received - end)  # its place in _buf
            out.append(self.estimate(self._buf[stop - self.span: stop]))
            self._next += 1
        return out

    def flush(self) -> list[tuple[float, float]]:
        """The end of a stream: the frames still waiting for their look-ahead, with silence after the end."""
        return self.push(np.zeros(self.lookahead, np.float32)) if self.lookahead else []
