"""One Euro smoothing of the streamed joints (DESIGN.md §2: model → smoothing → coordinate preset → OSC).

The One Euro filter (Casiez, Roussel, Vogel, "1€ Filter: A Simple Speed-based Low-pass Filter for Noisy
Input in Interactive Systems", CHI 2012) is a first-order low-pass filter whose cutoff rises with the
signal's speed: still joints are smoothed hard (jitter removed), fast joints are followed closely (little
lag). Per sample, for every array element independently::

    dx      = (x - x̂_prev) · rate                 speed estimate (paper's Algorithm 1)
    dx̂      = lowpass(dx, d_cutoff)              smoothed speed
    cutoff  = min_cutoff + beta · |dx̂|           Hz
    x̂       = lowpass(x, cutoff)
    lowpass(x, fc): x̂ = α·x + (1-α)·x̂_prev,  α = 1 / (1 + τ/dt),  τ = 1 / (2π·fc)

Defaults for joints in metres (:data:`JOINT_MIN_CUTOFF_HZ`, :data:`JOINT_BETA`, :func:`frame_defaults`).
A first-order filter following a ramp lags by τ = 1/(2π·fc) seconds, i.e. ``fps / (2π·fc)`` frames; a lag
under one frame at 60 fps needs fc ≥ 60/(2π) ≈ 9.5 Hz. On a ramp of speed v the speed estimate above is
v·(1 + lag in frames) (it is measured against the lagging output), so with min_cutoff 1.5 Hz a hand moving
1 m/s along an axis reaches fc ≈ 1.5 + beta·1.9 Hz: beta = 5 s/m gives fc ≈ 11 Hz, a steady lag of 0.9 frame
(15 ms, 15 mm). A smaller beta such as 0.5 would leave fc ≈ 3.4 Hz and a lag of 2.8 frames (47 ms): on
its own as much as a viewer notices between sound and picture (~45 ms, DESIGN.md §10). A still joint
jittering by a few millimetres per frame has |dx̂| of a few cm/s, so its cutoff stays near min_cutoff
(≈ 1.7 Hz): the jitter's standard deviation drops about threefold. The same defaults serve 30 fps (the
same lag in seconds, half of it in frames). Smoothing runs in the native frame (metres), before the
coordinate preset.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from models.features import all_finite

# defaults for (75, 3) joints in metres; derivation in the module docstring
JOINT_MIN_CUTOFF_HZ = 1.5  # cutoff of a still joint, Hz
JOINT_BETA = 5.0  # cutoff increase per m/s of speed, Hz·s/m
JOINT_D_CUTOFF_HZ = 1.0  # cutoff of the speed estimate, Hz (the paper's recommendation)


def frame_defaults() -> dict[str, float]:
    """The engine's One Euro parameters for joints in metres: keyword arguments for :class:`OneEuro`."""
    return {"min_cutoff": JOINT_MIN_CUTOFF_HZ, "beta": JOINT_BETA, "d_cutoff": JOINT_D_CUTOFF_HZ}


def joint_filter(fps: float, *, min_cutoff: float | None = None, beta: float | None = None) -> OneEuro:
    """The engine's One Euro filter for joints at ``fps``: :func:`frame_defaults`, with overrides."""
    d = frame_defaults()
    return OneEuro(fps, min_cutoff=d["min_cutoff"] if min_cutoff is None else min_cutoff,
                   beta=d["beta"] if beta is None else beta, d_cutoff=d["d_cutoff"])


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"expected {name} to be a positive finite number, got {value!r}")
    return v


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray | float:
    """Smoothing factor of a first-order low-pass with ``cutoff`` Hz at a sample interval ``dt`` s."""
    r = (2.0 * np.pi * dt) * cutoff  # = dt / tau; alpha = 1 / (1 + tau / dt)
    return r / (r + 1.0)


class OneEuro:
    """One Euro filter over arrays of any fixed shape, each element filtered on its own.

    Parameters: ``freq`` the nominal sample rate (Hz; used when no timestamps are given), ``min_cutoff``
    (Hz), ``beta`` (Hz per unit/s of speed; for metres, Hz·s/m), ``d_cutoff`` (Hz), all positive except
    ``beta``, which may also be 0 (a plain low-pass at ``min_cutoff``). ``enabled=False`` makes the filter
    the identity.

    Call it once per sample with the array ``x`` and, optionally, its timestamp ``t`` in seconds; without
    ``t`` each call advances by ``1/freq``. A timestamp that does not advance (or is not finite) also falls
    back to ``1/freq``. The output has ``x``'s shape and, for floating input, its dtype (state is float64).

    A sample with any NaN or inf is not fed into the state: the last good output is returned (or, before
    the first good sample, the input itself) and :attr:`bad_frames` counts it. :meth:`reset` forgets the
    state (a new stream); ``bad_frames`` is kept as a running count.
    """

    def __init__(self, freq: float, min_cutoff: float = 1.0, beta: float = 0.007, d_cutoff: float = 1.0,
                 enabled: bool = True) -> None:
        self.freq = _positive("freq (Hz)", freq)
        self.min_cutoff = _positive("min_cutoff (Hz)", min_cutoff)
        b = float(beta)
        if not math.isfinite(b) or b < 0:
            raise ValueError(f"expected beta to be a finite number >= 0, got {beta!r}")
        self.beta = b
        self.d_cutoff = _positive("d_cutoff (Hz)", d_cutoff)
        self.enabled = bool(enabled)
        self.bad_frames = 0
        self.reset()

    def reset(self) -> None:
        """Forget the filter state; the next sample is passed through and starts a new stream."""
        self._x: np.ndarray | None = None  # last output, float64
        self._dx: np.ndarray | None = None  # last smoothed speed, units/s
        self._t: float | None = None  # last timestamp, s

    def __call__(self, x: np.ndarray, t: float | None = None) -> np.ndarray:
        """Filter one sample ``x`` (any shape, fixed across calls) taken at time ``t`` seconds."""
        if not self.enabled:
            return x
        a = x if isinstance(x, np.ndarray) else np.asarray(x)
        out_dtype = a.dtype if a.dtype.kind == "f" else np.dtype(np.float64)
        prev = self._x
        if prev is not None and a.shape != prev.shape:
            raise ValueError(f"expected samples of shape {prev.shape} (as before), got {a.shape}; "
                             "call reset() to start a stream of another shape")
        if prev is None and not all_finite(a):  # later samples: checked by the compiled update
            self.bad_frames += 1
            return a.astype(out_dtype, copy=True)

        dt = 1.0 / self.freq
        tf = math.nan if t is None else float(t)
        if self._t is not None and tf > self._t:  # False for NaN
            dt = tf - self._t
        dx = self._dx
        if prev is None or dx is None:
            self._x = np.array(a, np.float64, order="C")
            self._dx = np.zeros(a.shape)
            self._flat_x, self._flat_dx = self._x.reshape(-1), self._dx.reshape(-1)  # views the update writes
            if math.isfinite(tf):
                self._t = tf
            return self._x.astype(out_dtype)

        if a.dtype != np.float32:  # the compiled update takes float32 (the model's joints) or float64
            a = a.astype(np.float64)
        out = np.empty(a.size, a.dtype)
        r = (2.0 * math.pi * dt) * self.d_cutoff  # _alpha(d_cutoff, dt), in plain floats
        if not _update(a.reshape(-1), self._flat_x, self._flat_dx, dt, r / (r + 1.0), self.beta,
                       self.min_cutoff, out):
            self.bad_frames += 1  # a NaN or inf: the state is untouched, the last good output stands
            return prev.astype(out_dtype)
        if math.isfinite(tf):
            self._t = tf
        out = out.reshape(a.shape)
        return out if out.dtype == out_dtype else out.astype(out_dtype)


@numba.njit([numba.boolean(t[:], numba.float64[:], numba.float64[:], numba.float64, numba.float64,
                           numba.float64, numba.float64, t[:]) for t in (numba.float32, numba.float64)],
            cache=True, nogil=True)
def _update(x, prev, dx, dt, alpha_d, beta, min_cutoff, out):  # pragma: no cover - compiled
    """One step of the module docstring's update for every element, in place on the state (``prev``:
    x̂, ``dx``: dx̂, float64), the new x̂ also written to ``out`` (the sample's dtype). False, with
    nothing changed, if ``x`` has a NaN or inf."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    r_per_hz = 2.0 * math.pi * dt  # r = dt / τ = 2π·dt·cutoff
    for i in range(x.shape[0]):
        d = x[i] - prev[i]  # x - x̂_prev
        dxi = dx[i] + alpha_d * (d / dt - dx[i])  # dx̂ = dx̂_prev + α_d · (dx - dx̂_prev)
        dx[i] = dxi
        r = r_per_hz * (min_cutoff + beta * abs(dxi))
        p = prev[i] + (r / (r + 1.0)) * d  # x̂ = x̂_prev + α · (x - x̂_prev), α = r / (r + 1)
        prev[i] = p
        out[i] = p
    return True
