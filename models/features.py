"""Causal log-mel features: the audio contract shared by training and the engine.

Every constant of the audio path lives in this block (DESIGN.md §3):

=================  ===========  =============================================
constant           value        meaning
=================  ===========  =============================================
``SAMPLE_RATE``    24 000 Hz    model rate, mono
``N_FFT``          1 024        analysis window, samples (42.7 ms)
``N_MELS``         128          mel bins (librosa's Slaney filterbank)
``FMIN``/``FMAX``  30/12 000 Hz mel band edges
``LOG_FLOOR``      1e-6         added to mel power before ``log``
``FPS``            60 (or 30)   frames per second; hop = SAMPLE_RATE / fps
=================  ===========  =============================================

Causal framing: frame ``t`` is computed from the ``n_fft`` samples that end at
sample ``(t + 1) * hop`` (zeros before the stream starts). A file of ``N``
samples therefore has ``N // hop`` complete frames, and frame ``t`` is ready the
instant sample ``(t + 1) * hop`` arrives. :func:`frame_times` gives that instant.

:func:`logmel` (whole signal) and :class:`StreamingLogMel` (chunks of any size)
share one per-frame kernel, so streaming equals offline to float rounding.
numpy, numba and librosa only: the engine imports this without torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numba
import numpy as np

SAMPLE_RATE = 24_000
N_FFT = 1024
N_MELS = 128
FMIN = 30.0
FMAX = 12_000.0
LOG_FLOOR = 1e-6
FPS = 60
SUPPORTED_FPS = (60, 30)
BLOCK_FRAMES = 2048  # frames per kernel call in logmel(): bounds memory on long files


class FeatureError(ValueError):
    """Audio or settings that the feature contract does not accept."""


@dataclass(frozen=True)
class FeatureConfig:
    """Settings of the log-mel front end; stored in every model file."""

    sample_rate: int = SAMPLE_RATE
    fps: int = FPS
    n_fft: int = N_FFT
    n_mels: int = N_MELS
    fmin: float = FMIN
    fmax: float = FMAX
    log_floor: float = LOG_FLOOR

    def __post_init__(self) -> None:
        if self.fps <= 0 or self.sample_rate % self.fps:
            raise FeatureError(
                f"fps must divide the sample rate {self.sample_rate} Hz exactly "
                f"(e.g. {SUPPORTED_FPS}), got {self.fps}"
            )
        if self.n_fft < self.hop:
            raise FeatureError(f"n_fft ({self.n_fft}) must be at least the hop ({self.hop})")
        if not 0 <= self.fmin < self.fmax <= self.sample_rate / 2:
            raise FeatureError(f"need 0 <= fmin < fmax <= Nyquist, got {self.fmin}, {self.fmax}")

    @property
    def hop(self) -> int:
        """Samples between frames (400 at 60 fps, 800 at 30 fps)."""
        return self.sample_rate // self.fps

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FeatureConfig:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def frame_times(n_frames: int, fps: int = FPS) -> np.ndarray:
    """Time in seconds of each frame's last sample: ``(t + 1) / fps``, shape (T,) float64."""
    return (np.arange(n_frames, dtype=np.float64) + 1.0) / fps


def n_frames_for(n_samples: int, cfg: FeatureConfig) -> int:
    """Number of complete causal frames in ``n_samples`` samples."""
    return n_samples // cfg.hop


@lru_cache(maxsize=8)
def _analysis(cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The periodic Hann window and the mel filterbank as its nonzero weights.

    The filterbank (n_mels, n_fft//2 + 1) is ~98 % zeros; kept sparse, a frame's
    mel energies cost ~1 000 multiply-adds instead of a 0.5 MB matrix product
    (which also evicted the model's weights from the cache on every frame).
    Returns the window and the nonzero entries in band order (compressed
    rows): ``bins`` and ``weights`` of each, and ``starts`` (n_mels + 1,),
    band ``b``'s entries being ``starts[b]:starts[b + 1]`` (none for a band
    too narrow to hold a bin: its energy is 0).
    """
    import librosa  # deferred: the import costs ~1 s and only this needs it

    window = np.hanning(cfg.n_fft + 1)[:-1]  # periodic Hann, as librosa/scipy 'hann'
    fb = librosa.filters.mel(
        sr=cfg.sample_rate, n_fft=cfg.n_fft, n_mels=cfg.n_mels, fmin=cfg.fmin, fmax=cfg.fmax
    ).astype(np.float64)
    rows, bins = np.nonzero(fb)  # row-major: sorted by band
    starts = np.searchsorted(rows, np.arange(cfg.n_mels + 1))
    return window, bins.astype(np.int64), fb[rows, bins], starts.astype(np.int64)


@numba.njit(numba.void(numba.complex128[:, :], numba.int64[:], numba.float64[:], numba.int64[:],
                       numba.float64, numba.float32[:, :]), cache=True, nogil=True)
def _mel_log(spec, bins, weights, starts, floor, out):  # pragma: no cover - compiled
    """out[f, b] = log(floor + Σ weights[j]·|spec[f, bins[j]]|²) over band b's entries (float64 sums)."""
    for f in range(out.shape[0]):
        for b in range(out.shape[1]):
            s = 0.0
            for j in range(starts[b], starts[b + 1]):
                z = spec[f, bins[j]]
                s += weights[j] * (z.real * z.real + z.imag * z.imag)
            out[f, b] = math.log(s + floor)


@lru_cache(maxsize=8)
def _fft_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tables of a real FFT of ``n`` = 2^k samples done as a complex FFT of m = n/2 points
    (:func:`_logmel_frames`): the bit-reversed order of m points, the twiddles e^(−2πik/m) (k < m/2)
    and e^(−2πik/n) (k ≤ m) that unfold the m-point transform into the n-point one."""
    m = n // 2
    bits = m.bit_length() - 1
    rev = np.array([int(f"{i:0{bits}b}"[::-1], 2) if bits else 0 for i in range(m)], np.int64)
    return (rev, np.exp(-2j * np.pi * np.arange(m // 2) / m), np.exp(-2j * np.pi * np.arange(m + 1) / n))


_FRAMES = numba.types.Array(numba.float64, 2, "A", readonly=True)  # also takes writable and strided views


@numba.njit(numba.void(_FRAMES, numba.float64[:], numba.int64[:], numba.complex128[:], numba.complex128[:],
                       numba.int64[:], numba.float64[:], numba.int64[:], numba.float64, numba.float32[:, :]),
            cache=True, nogil=True)
def _logmel_frames(frames, window, rev, tw, tw_n, bins, weights, starts, floor, out):  # pragma: no cover
    """out[f, b] = log(floor + Σ weights[j]·|X_f[bins[j]]|²), X_f the real FFT of ``frames[f]·window``:
    an iterative radix-2 complex FFT of the even/odd samples as real/imaginary parts, unfolded
    (:func:`_fft_tables`). One compiled pass per call: a frame costs a few µs, where numpy's FFT
    alone costs ~20 µs a call (its per-call overhead; a batch of rows is ~2.5 µs a row)."""
    m = rev.shape[0]
    a = np.empty(m, np.complex128)
    power = np.empty(m + 1)
    for f in range(out.shape[0]):
        for i in range(m):
            r = rev[i]
            a[r] = complex(frames[f, 2 * i] * window[2 * i], frames[f, 2 * i + 1] * window[2 * i + 1])
        size = 2
        while size <= m:
            half, step = size // 2, m // size
            for start in range(0, m, size):
                for k in range(half):
                    t = tw[k * step] * a[start + k + half]
                    u = a[start + k]
                    a[start + k] = u + t
                    a[start + k + half] = u - t
            size *= 2
        for k in range(m + 1):
            zk = a[k % m]
            zc = a[(m - k) % m].conjugate()
            x = 0.5 * (zk + zc) - 0.5j * tw_n[k] * (zk - zc)
            power[k] = x.real * x.real + x.imag * x.imag
        for b in range(out.shape[1]):
            s = 0.0
            for j in range(starts[b], starts[b + 1]):
                s += weights[j] * power[bins[j]]
            out[f, b] = math.log(s + floor)


def _kernel(windows: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """(F, n_fft) float64 analysis windows → (F, n_mels) float32 log-mel.

    For an ``n_fft`` that is a power of two (the contract's 1024), window, FFT, power, mel bands and log are
    one compiled pass (:func:`_logmel_frames`); otherwise the FFT is numpy's and the rest compiled
    (:func:`_mel_log`). Either way streaming and offline features go through the same code.
    """
    window, bins, weights, starts = _analysis(cfg)
    out = np.empty((len(windows), cfg.n_mels), np.float32)
    n = cfg.n_fft
    if n >= 4 and n & (n - 1) == 0:
        rev, tw, tw_n = _fft_tables(n)
        if windows.dtype != np.float64:  # the compiled pass takes float64 (every caller here gives it)
            windows = windows.astype(np.float64)
        _logmel_frames(windows, window, rev, tw, tw_n, bins, weights, starts, float(cfg.log_floor), out)
        return out
    spec = np.fft.rfft(windows * window, axis=-1)  # (F, n_fft//2 + 1) complex128
    _mel_log(spec, bins, weights, starts, float(cfg.log_floor), out)
    return out


FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))  # the dtypes the compiled kernels take as is


@numba.njit([numba.boolean(numba.types.Array(t, 1, "A", readonly=True))
             for t in (numba.float32, numba.float64)], cache=True, nogil=True)
def _finite_nb(a):  # pragma: no cover - compiled
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


def all_finite(a: np.ndarray) -> bool:
    """No NaN or inf in ``a``. A float vector (an audio chunk) is one compiled pass (numpy's ``sum`` costs
    ~7 µs a call on a chunk); anything else one sum in the common case (a NaN or inf makes it
    non-finite), the exact element check only when the sum is not finite (it may also have overflowed)."""
    if a.ndim == 1 and a.dtype in FLOAT_DTYPES:
        return _finite_nb(a)
    return math.isfinite(a.sum()) or bool(np.isfinite(a).all())


def check_mono(a: np.ndarray, what: str = "audio") -> np.ndarray:
    """``a`` itself if it is one channel of samples (N,); :class:`FeatureError` if not."""
    if a.ndim != 1:
        raise FeatureError(f"{what}: expected mono audio of shape (N,), got shape {a.shape}")
    return a


def check_audio(audio: np.ndarray, what: str = "audio") -> np.ndarray:
    """Validate a mono signal and return it as float64 (N,).

    Raises :class:`FeatureError` for anything but a finite 1-D float signal.
    """
    a = check_mono(audio if isinstance(audio, np.ndarray) else np.asarray(audio), what)
    if a.dtype.kind != "f":
        raise FeatureError(f"{what}: expected float samples in [-1, 1], got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if not all_finite(a):
        raise FeatureError(f"{what}: contains NaN or infinite samples")
    return a


def logmel(audio: np.ndarray, cfg: FeatureConfig | None = None) -> np.ndarray:
    """Causal log-mel of a whole mono signal at ``cfg.sample_rate``.

    audio: (N,) float, model rate. Returns (N // hop, n_mels) float32.
    """
    cfg = cfg or FeatureConfig()
    a = check_audio(audio)
    n = n_frames_for(len(a), cfg)
    out = np.empty((n, cfg.n_mels), dtype=np.float32)
    padded = np.concatenate([np.zeros(cfg.n_fft - cfg.hop), a[: n * cfg.hop]])
    views = np.lib.stride_tricks.sliding_window_view(padded, cfg.n_fft)[:: cfg.hop]
    for s in range(0, n, BLOCK_FRAMES):
        out[s : s + BLOCK_FRAMES] = _kernel(views[s : s + BLOCK_FRAMES], cfg)
    return out


class StreamingLogMel:
    """The same features as :func:`logmel`, fed chunk by chunk.

    ``push(chunk)`` takes (n,) float samples at the model rate (any n, also 0)
    and returns the (k, n_mels) float32 frames completed by them. ``reset()``
    starts a new stream (zeros before the first sample).
    """

    def __init__(self, cfg: FeatureConfig | None = None) -> None:
        self.cfg = cfg or FeatureConfig()
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros(self.cfg.n_fft - self.cfg.hop)
        self.frames_out = 0

    @property
    def pending_samples(self) -> int:
        """Samples pushed after the last complete frame's last sample (they wait for the next frame)."""
        return len(self._buf) - (self.cfg.n_fft - self.cfg.hop)

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """(n,) float samples → the (k, n_mels) frames they complete; :class:`FeatureError` for samples
        that are not a finite mono float signal."""
        return self.push_finite(check_audio(chunk, "chunk"))

    def push_finite(self, chunk: np.ndarray) -> np.ndarray:
        """:meth:`push` for (n,) float samples the caller has already checked to be finite (the engine
        checks and repairs each chunk once)."""
        buf = np.concatenate([self._buf, chunk])
        hop, n_fft = self.cfg.hop, self.cfg.n_fft
        k = (len(buf) - (n_fft - hop)) // hop
        if k <= 0:
            self._buf = buf
            return np.empty((0, self.cfg.n_mels), dtype=np.float32)
        if k == 1:  # the live case (a block of at most one hop): no strided view to build
            views = buf[None, :n_fft]
        else:
            views = np.lib.stride_tricks.sliding_window_view(buf[: (k - 1) * hop + n_fft], n_fft)[::hop]
        frames = _kernel(views, self.cfg)
        self._buf = buf[k * hop :]
        self.frames_out += k
        return frames
