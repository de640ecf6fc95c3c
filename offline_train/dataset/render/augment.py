"""Audio augmentation for rendered training audio: room, microphone, noise, gain, lossy codec.

All random ranges live in the blocks below. :func:`augment` applies, in this
order, room → EQ → microphone → noise → gain → codec (the soft limiter comes
last, so nothing leaves ±1), and can return the parameters it drew so a dataset
can store them. Each stage is also a public function taking explicit parameters
(``None`` = draw).

Rooms are real when :func:`augment` gets a pool of :class:`RoomIR` (measured
impulse responses, :class:`RoomLibrary` over a folder such as ``DATA/real/rooms``),
else synthetic (:func:`room_impulse_response`). A real response is trimmed to its
first arrival (the direct sound), so the dry and the reverberant paths start
together and every label stays on its frame; a stereo response gives its left,
right or mid channel, drawn per take; the dry/wet mix is drawn per take.

=============================  ===================  ======================================
constant                       value                meaning
=============================  ===================  ======================================
``RT60_RANGE_S``               0.2 … 1.2 s          room reverberation time (−60 dB)
``WET_RANGE``                  0.1 … 0.6            reverberant / direct amplitude ratio
``N_REFLECTIONS_RANGE``        4 … 12               early reflections
``REFLECTION_DELAY_RANGE_S``   3 … 40 ms            their delays after the direct sound
``TAIL_START_S``               10 ms                the diffuse tail fades in from here
``TAIL_LOWPASS_RANGE_HZ``      3 … 9 kHz            air/wall absorption of the tail
``SNR_RANGE_DB``               20 … 50 dB           signal (active RMS) to noise
``NOISE_COLOURS``              white, pink, brown   1/f^0, 1/f^1, 1/f^2 power spectra
``HUM_PROBABILITY``            0.5                  chance that mains hum is part of the noise
``MAINS_HZ``                   50, 60 Hz            hum fundamental
``HUM_HARMONICS``              8                    hum partials (fundamental included)
``HUM_SHARE_RANGE``            0.1 … 0.9            hum's share of the noise power
``GAIN_RANGE_DB``              −18 … +3 dB          overall gain
``LIMIT_KNEE``                 0.9                  soft limiter: linear below, tanh above
``N_EQ_RANGE``                 2 … 3                EQ biquads
``EQ_GAIN_RANGE_DB``           −6 … +6 dB           per biquad
``LOW_SHELF_RANGE_HZ``         80 … 400 Hz          corner of a low shelf
``HIGH_SHELF_RANGE_HZ``        2 … 8 kHz            corner of a high shelf
``PEAK_RANGE_HZ``              200 … 6 000 Hz       centre of a peaking filter (log-uniform)
``Q_RANGE``                    0.5 … 2              quality factor of a peak
=============================  ===================  ======================================

Real rooms, microphone and codec:

=============================  ===================  ======================================
``REAL_WET_RANGE``             0.25 … 1.0           share of the room path (1 − it: the dry, close path)
``IR_ONSET_DB``                −30 dB               first arrival: first sample this far below the peak
``MIC_HIGHPASS_RANGE_HZ``      30 … 150 Hz          the microphone's (or preamp's) high-pass, 2nd order
``MIC_BUMP_RANGE_HZ``          2 … 10 kHz           a resonant presence bump (log-uniform) …
``MIC_BUMP_GAIN_RANGE_DB``     1 … 6 dB             … this high …
``MIC_BUMP_Q_RANGE``           1 … 4                … and this narrow
``MIC_TILT_RANGE_DB``          −4 … +4 dB           spectral tilt: low shelf −t/2, high shelf +t/2
``CODEC_PROBABILITY``          0.3                  chance of a lossy round trip per take in a build
``CODECS``                     mp3, opus            through ffmpeg (libmp3lame, libopus) at 48 kHz
``CODEC_BITRATE_RANGE_KBPS``   64 … 192 kbit/s      mp3: the nearest standard rate; opus: any
``MAX_CODEC_DELAY_S``          0.2 s                the codec delay searched (cross-correlation)
=============================  ===================  ======================================

Signals are float32 mono ``(N,)`` in [-1, 1]; frequencies in Hz, times in s.
Biquads follow R. Bristow-Johnson's "Audio EQ Cookbook" and come as
second-order sections ``(n, 6)`` for :func:`scipy.signal.sosfilt`.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal, overload

import numpy as np
from scipy import signal

from offline_train.dataset.render.holdout import HoldoutError, resolve_holdout

RT60_RANGE_S = (0.2, 1.2)
WET_RANGE = (0.1, 0.6)
N_REFLECTIONS_RANGE = (4, 12)
REFLECTION_DELAY_RANGE_S = (0.003, 0.040)
REFLECTION_GAIN_RANGE = (0.2, 0.8)  # relative amplitude of an early reflection (before its decay)
TAIL_START_S = 0.010
TAIL_FADE_IN_S = 0.010
TAIL_LOWPASS_RANGE_HZ = (3_000.0, 9_000.0)
RIR_LENGTH_RT60 = 1.2  # impulse response length in units of RT60 (−72 dB at the end)
TAIL_ENERGY_SHARE = 0.5  # share of the impulse response's energy in the diffuse tail
SNR_RANGE_DB = (20.0, 50.0)
NOISE_COLOURS = ("white", "pink", "brown")
NOISE_LOW_CUT_HZ = 20.0  # pink/brown spectra stop rising below this (no DC drift)
HUM_PROBABILITY = 0.5
MAINS_HZ = (50.0, 60.0)
HUM_HARMONICS = 8
HUM_SHARE_RANGE = (0.1, 0.9)
HUM_AMPLITUDE_RANGE = (0.3, 1.0)  # random factor on partial h's amplitude 1/h …
HUM_EVEN_FACTOR = 0.5  # … halved for even h
GAIN_RANGE_DB = (-18.0, 3.0)
LIMIT_KNEE = 0.9
N_EQ_RANGE = (2, 3)
EQ_KINDS = ("lowshelf", "highshelf", "peaking")
EQ_GAIN_RANGE_DB = (-6.0, 6.0)
LOW_SHELF_RANGE_HZ = (80.0, 400.0)
HIGH_SHELF_RANGE_HZ = (2_000.0, 8_000.0)
PEAK_RANGE_HZ = (200.0, 6_000.0)
Q_RANGE = (0.5, 2.0)
SHELF_Q = 1.0 / math.sqrt(2.0)  # shelf slope S = 1 (no overshoot)
MAX_FREQ_FRACTION = 0.45  # filter frequencies are kept below this fraction of the sample rate
ACTIVE_FRAME_S = 0.02  # s, frames for the active RMS
ACTIVE_REL_DB = -35.0  # dB, frames this far below the loudest frame are not "active"
SILENT_REF_DBFS = -50.0  # dBFS, noise reference level for an all-silent input


REAL_WET_RANGE = (0.25, 1.0)
IR_ONSET_DB = -30.0
IR_NOISE_FACTOR = 10.0  # the first arrival must also stand this far above the response's leading noise
IR_DIRECT_S = 0.0025  # s after the first arrival holding the direct sound (scaled to a peak of 1)
IR_CHANNELS = ("left", "right", "mid")
DEFAULT_ROOM_HOLDOUT = "every-5"  # of the rooms sorted by name, the 3rd, 8th, 13th … never train
MIC_HIGHPASS_RANGE_HZ = (30.0, 150.0)
MIC_BUMP_RANGE_HZ = (2_000.0, 10_000.0)
MIC_BUMP_GAIN_RANGE_DB = (1.0, 6.0)
MIC_BUMP_Q_RANGE = (1.0, 4.0)
MIC_TILT_RANGE_DB = (-4.0, 4.0)
MIC_TILT_CORNERS_HZ = (400.0, 2_500.0)
CODEC_PROBABILITY = 0.3
CODECS = ("mp3", "opus")
CODEC_BITRATE_RANGE_KBPS = (64, 192)
MP3_BITRATES_KBPS = (64, 80, 96, 112, 128, 160, 192)  # MPEG-1 layer III rates in the range
CODEC_SR = 48_000  # Hz, the rate the codecs run at (ffmpeg resamples to and from it)
MAX_CODEC_DELAY_S = 0.2
CODEC_TIMEOUT_S = 600.0

_BELOW_ONE = np.nextafter(np.float32(1.0), np.float32(0.0))  # largest float32 below 1


class AugmentError(ValueError):
    """Audio or parameters that augmentation cannot use."""


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------
def _check_audio(audio: np.ndarray, sr: int) -> np.ndarray:
    x = np.asarray(audio)
    if x.ndim != 1:
        raise AugmentError(f"expected mono audio of shape (N,), got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.floating):
        raise AugmentError(f"expected floating-point audio in [-1, 1], got dtype {x.dtype}")
    if not (isinstance(sr, int | np.integer) and sr > 0):
        raise AugmentError(f"sample rate must be a positive integer (Hz), got {sr!r}")
    if not np.all(np.isfinite(x)):
        raise AugmentError("audio contains non-finite samples")
    return x.astype(np.float32, copy=False)


def _check_rng(rng: np.random.Generator) -> None:
    if not isinstance(rng, np.random.Generator):
        raise AugmentError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _cap_freq(freq_hz: float, sr: int) -> float:
    return min(float(freq_hz), MAX_FREQ_FRACTION * sr)


def design_biquad(
    kind: str, freq_hz: float, sr: int, *, gain_db: float = 0.0, q: float = SHELF_Q
) -> np.ndarray:
    """One RBJ-cookbook biquad as a second-order section, float64 (1, 6).

    ``kind``: ``"peaking"``, ``"lowshelf"``, ``"highshelf"``, ``"lowpass"``,
    ``"highpass"`` or ``"bandpass"`` (0 dB peak gain). ``freq_hz``: centre or corner
    frequency (< sr/2); ``gain_db``: for peaking and shelves; ``q``: quality factor.
    """
    if not 0.0 < freq_hz < sr / 2:
        raise AugmentError(f"{kind} filter frequency must be in (0, {sr / 2}) Hz, got {freq_hz}")
    if q <= 0:
        raise AugmentError(f"filter Q must be positive, got {q}")
    a_lin = 10.0 ** (gain_db / 40.0)
    w0 = 2.0 * math.pi * freq_hz / sr
    cw, alpha = math.cos(w0), math.sin(w0) / (2.0 * q)
    if kind == "peaking":
        b = (1 + alpha * a_lin, -2 * cw, 1 - alpha * a_lin)
        a = (1 + alpha / a_lin, -2 * cw, 1 - alpha / a_lin)
    elif kind in ("lowshelf", "highshelf"):
        sq = 2.0 * math.sqrt(a_lin) * alpha
        s = 1.0 if kind == "lowshelf" else -1.0  # the high shelf is the low shelf with cos(w0) negated
        b = (
            a_lin * ((a_lin + 1) - s * (a_lin - 1) * cw + sq),
            s * 2 * a_lin * ((a_lin - 1) - s * (a_lin + 1) * cw),
            a_lin * ((a_lin + 1) - s * (a_lin - 1) * cw - sq),
        )
        a = (
            (a_lin + 1) + s * (a_lin - 1) * cw + sq,
            -s * 2 * ((a_lin - 1) + s * (a_lin + 1) * cw),
            (a_lin + 1) + s * (a_lin - 1) * cw - sq,
        )
    elif kind == "lowpass":
        b = ((1 - cw) / 2, 1 - cw, (1 - cw) / 2)
        a = (1 + alpha, -2 * cw, 1 - alpha)
    elif kind == "highpass":
        b = ((1 + cw) / 2, -(1 + cw), (1 + cw) / 2)
        a = (1 + alpha, -2 * cw, 1 - alpha)
    elif kind == "bandpass":
        b = (alpha, 0.0, -alpha)
        a = (1 + alpha, -2 * cw, 1 - alpha)
    else:
        raise AugmentError(
            f"unknown filter kind {kind!r}: expected peaking, lowshelf, highshelf, lowpass, highpass "
            "or bandpass"
        )
    b_arr, a_arr = np.asarray(b) / a[0], np.asarray(a) / a[0]
    return np.concatenate([b_arr, a_arr])[None, :]


def active_rms(audio: np.ndarray, sr: int) -> float:
    """RMS over the frames (:data:`ACTIVE_FRAME_S`) within :data:`ACTIVE_REL_DB` of the loudest one.

    Rests and tails do not dilute it, so an SNR against it means the same for a
    dense passage and for a sparse one. 0.0 for silence.
    """
    x = np.asarray(audio, dtype=np.float64)
    hop = max(1, int(round(ACTIVE_FRAME_S * sr)))
    n = len(x) // hop
    if n == 0:
        return float(np.sqrt(np.mean(x**2))) if len(x) else 0.0
    power = np.mean(x[: n * hop].reshape(n, hop) ** 2, axis=1)
    top = power.max()
    if top == 0.0:
        return 0.0
    active = power >= top * 10.0 ** (ACTIVE_REL_DB / 10.0)
    return float(np.sqrt(power[active].mean()))


# ---------------------------------------------------------------------------
# room
# ---------------------------------------------------------------------------
def room_impulse_response(
    sr: int, rng: np.random.Generator, *, rt60: float, n_reflections: int | None = None,
    tail_lowpass_hz: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Synthetic room impulse response, float32 (L,) with unit energy, and its parameters.

    No direct sound (the dry path is mixed in by :func:`add_room`): early reflections
    (random delays in :data:`REFLECTION_DELAY_RANGE_S`, random signs and gains) and
    a diffuse tail of low-passed Gaussian noise whose energy decays by 60 dB in
    ``rt60`` seconds, fading in from :data:`TAIL_START_S`. ``L = RIR_LENGTH_RT60 · rt60 · sr``.
    """
    _check_rng(rng)
    if not rt60 > 0:
        raise AugmentError(f"rt60 must be positive (s), got {rt60}")
    n_refl = int(rng.integers(N_REFLECTIONS_RANGE[0], N_REFLECTIONS_RANGE[1] + 1)) if n_reflections is None \
        else int(n_reflections)
    lp_hz = _log_uniform(rng, *TAIL_LOWPASS_RANGE_HZ) if tail_lowpass_hz is None else float(tail_lowpass_hz)
    length = max(int(RIR_LENGTH_RT60 * rt60 * sr), int(2 * REFLECTION_DELAY_RANGE_S[1] * sr))
    t = np.arange(length) / sr
    decay = np.exp(-3.0 * math.log(10.0) * t / rt60)  # amplitude: −60 dB of energy at rt60
    fade = np.clip((t - TAIL_START_S) / TAIL_FADE_IN_S, 0.0, 1.0)
    tail = rng.standard_normal(length) * decay * fade
    tail = signal.sosfilt(design_biquad("lowpass", _cap_freq(lp_hz, sr), sr), tail)
    delays = rng.uniform(*REFLECTION_DELAY_RANGE_S, size=n_refl)
    gains = rng.uniform(*REFLECTION_GAIN_RANGE, size=n_refl) * rng.choice([-1.0, 1.0], size=n_refl)
    gains *= np.exp(-3.0 * math.log(10.0) * delays / rt60)  # later reflections are weaker, as the tail
    rir = tail / (np.sqrt(np.sum(tail**2)) + 1e-12) * math.sqrt(TAIL_ENERGY_SHARE)
    refl = np.zeros(length)
    np.add.at(refl, np.round(delays * sr).astype(np.int64), gains)
    rir = rir + refl / (np.sqrt(np.sum(refl**2)) + 1e-12) * math.sqrt(1.0 - TAIL_ENERGY_SHARE)
    rir /= np.sqrt(np.sum(rir**2))
    params = {"rt60_s": float(rt60), "n_reflections": n_refl, "tail_lowpass_hz": float(lp_hz)}
    return rir.astype(np.float32), params


def add_room(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, rt60: float | None = None,
    wet: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Direct sound plus ``wet`` × (audio ⊛ room impulse response); float32, same length.

    ``rt60`` (s) and ``wet`` (amplitude ratio) are drawn from :data:`RT60_RANGE_S`
    and :data:`WET_RANGE` when None. The output keeps the input's peak level.
    """
    x = _check_audio(audio, sr)
    _check_rng(rng)
    rt60 = float(rng.uniform(*RT60_RANGE_S)) if rt60 is None else float(rt60)
    wet = float(rng.uniform(*WET_RANGE)) if wet is None else float(wet)
    if wet < 0:
        raise AugmentError(f"wet mix must be >= 0, got {wet}")
    rir, params = room_impulse_response(sr, rng, rt60=rt60)
    params["wet"] = wet
    if len(x) == 0:
        return x.copy(), params
    reverb = signal.oaconvolve(x.astype(np.float64), rir.astype(np.float64))[: len(x)]
    y = x + wet * reverb
    peak_in, peak_out = float(np.max(np.abs(x))), float(np.max(np.abs(y)))
    if peak_out > 0:
        y *= peak_in / peak_out
    return y.astype(np.float32), params


# ---------------------------------------------------------------------------
# real rooms
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RoomIR:
    """A measured room response at ``sr``: ``channels`` float32 (C, L), each trimmed to its own first
    arrival (sample 0) and scaled so that its direct sound's peak is 1; ``trimmed_s``: leading silence
    removed (the earliest channel's)."""

    name: str
    sr: int
    channels: np.ndarray
    trimmed_s: float


def ir_onset(ir: np.ndarray) -> int:
    """First arrival of an impulse response (L,): the first sample at :data:`IR_ONSET_DB` below its peak
    that also stands :data:`IR_NOISE_FACTOR` above the RMS of what precedes the first such sample (the
    measurement's leading noise)."""
    h = np.abs(np.asarray(ir, dtype=np.float64))
    if h.ndim != 1:
        raise AugmentError(f"expected one impulse-response channel (L,), got shape {h.shape}")
    if not len(h) or h.max() == 0:
        return 0
    above = np.flatnonzero(h >= h.max() * 10.0 ** (IR_ONSET_DB / 20.0))
    lead = h[: int(above[0])]
    if len(lead):
        floor = IR_NOISE_FACTOR * float(np.sqrt(np.mean(lead**2)))
        above = above[h[above] >= floor]
    return int(above[0])


def prepare_room(name: str, ir: np.ndarray, ir_sr: int, sr: int) -> RoomIR:
    """Resample a measured response (L,) or (L, C) to ``sr``, trim it to its first arrival, scale it."""
    h = np.asarray(ir, dtype=np.float64)
    h = h[:, None] if h.ndim == 1 else h
    if h.ndim != 2 or not len(h) or not np.all(np.isfinite(h)):
        raise AugmentError(f"room {name}: expected a finite impulse response (L,) or (L, C), got {h.shape}")
    if ir_sr != sr:
        import soxr

        h = np.asarray(soxr.resample(h, ir_sr, sr, quality="HQ"), dtype=np.float64).reshape(-1, h.shape[1])
    onsets = [ir_onset(c) for c in h.T]  # each channel from its own first arrival (spaced microphones)
    n = len(h) - min(onsets)
    chans = np.zeros((h.shape[1], n))
    for c, on in enumerate(onsets):
        seg = h[on:, c]
        direct = float(np.abs(seg[: max(1, int(round(IR_DIRECT_S * sr)))]).max())
        if direct == 0:
            raise AugmentError(f"room {name}: channel {c} of the impulse response is silent")
        chans[c, : len(seg)] = seg / direct
    return RoomIR(name, sr, chans.astype(np.float32), min(onsets) / sr)


class RoomLibrary:
    """The measured responses (``*.flac``, ``*.wav``) of a folder; names are the file stems, sorted.

    ``holdout``: a spec of :mod:`offline_train.dataset.render.holdout` (default
    :data:`DEFAULT_ROOM_HOLDOUT`) or a list of names: those rooms are kept out of
    training (:attr:`train` lists the others) for a held-out-room evaluation.
    """

    def __init__(self, root: Path | str, *, holdout: str | Sequence[str] = DEFAULT_ROOM_HOLDOUT):
        self.root = Path(root)
        if not self.root.is_dir():
            raise AugmentError(
                f"real rooms not found: {self.root} is not a folder (expected the impulse responses of "
                "DATA/real/rooms; the build: --real DATA/real)"
            )
        self.paths = {p.stem: p for p in sorted(self.root.iterdir()) if p.suffix.lower() in (".flac", ".wav")}
        if not self.paths:
            raise AugmentError(f"no impulse responses (*.flac, *.wav) in {self.root}")
        spec = holdout if isinstance(holdout, str) else (",".join(holdout) if holdout else "none")
        try:
            held = resolve_holdout(spec, {"rooms": sorted(self.paths)}, default_every=5)
        except HoldoutError as e:
            raise AugmentError(f"room hold-out: {e}") from e
        self.held_out: tuple[str, ...] = held
        self.train: tuple[str, ...] = tuple(n for n in sorted(self.paths) if n not in set(self.held_out))
        self._cache: dict[tuple[str, int], RoomIR] = {}

    @property
    def names(self) -> list[str]:
        return sorted(self.paths)

    def load(self, name: str, sr: int) -> RoomIR:
        """One room at ``sr`` (cached)."""
        if name not in self.paths:
            raise AugmentError(f"unknown room {name!r} in {self.root}; expected one of {self.names}")
        if (name, sr) not in self._cache:
            import soundfile as sf

            try:
                ir, ir_sr = sf.read(str(self.paths[name]), dtype="float64", always_2d=True)
            except (RuntimeError, OSError) as e:
                raise AugmentError(f"cannot read the impulse response {self.paths[name]}: {e}") from e
            self._cache[(name, sr)] = prepare_room(name, ir, int(ir_sr), sr)
        return self._cache[(name, sr)]


@lru_cache(maxsize=4)
def load_room_library(root: str, held_out: tuple[str, ...]) -> RoomLibrary:
    """One :class:`RoomLibrary` per folder and held-out set per process (build workers share it)."""
    return RoomLibrary(root, holdout=list(held_out))


def add_real_room(
    audio: np.ndarray, sr: int, rng: np.random.Generator, room: RoomIR, *, wet: float | None = None,
    channel: str | None = None,
) -> tuple[np.ndarray, dict]:
    """``(1 − wet)·audio + wet·(audio ⊛ room)``: the dry (close) path and the room path, whose direct sound
    starts at the same sample; float32, same length, the input's peak level.

    ``wet`` from :data:`REAL_WET_RANGE` and ``channel`` (left, right, mid; mono rooms: mono) drawn when None.
    """
    x = _check_audio(audio, sr)
    _check_rng(rng)
    if room.sr != sr:
        raise AugmentError(f"room {room.name} is prepared at {room.sr} Hz, the audio is at {sr} Hz")
    wet = float(rng.uniform(*REAL_WET_RANGE)) if wet is None else float(wet)
    if not 0.0 <= wet <= 1.0:
        raise AugmentError(f"wet mix must be in 0..1, got {wet}")
    n_ch = len(room.channels)
    if channel is None:
        channel = "mono" if n_ch == 1 else str(rng.choice(IR_CHANNELS))
    if channel == "mono" or n_ch == 1:
        h, channel = room.channels[0], "mono"
    elif channel == "left":
        h = room.channels[0]
    elif channel == "right":
        h = room.channels[1]
    elif channel == "mid":
        h = room.channels.mean(axis=0)
    else:
        raise AugmentError(f"room channel must be one of {IR_CHANNELS}, got {channel!r}")
    params = {"kind": "real", "name": room.name, "wet": wet, "channel": channel,
              "ir_s": round(room.channels.shape[1] / sr, 3), "trimmed_ms": round(1000 * room.trimmed_s, 2)}
    if len(x) == 0:
        return x.copy(), params
    reverb = signal.oaconvolve(x.astype(np.float64), h.astype(np.float64))[: len(x)]
    y = (1.0 - wet) * x + wet * reverb
    peak_in, peak_out = float(np.max(np.abs(x))), float(np.max(np.abs(y)))
    if peak_out > 0:
        y *= peak_in / peak_out
    return y.astype(np.float32), params


# ---------------------------------------------------------------------------
# noise
# ---------------------------------------------------------------------------
def coloured_noise(n: int, sr: int, rng: np.random.Generator, colour: str) -> np.ndarray:
    """Gaussian noise with a 1/f^k power spectrum (white k=0, pink 1, brown 2), unit RMS, float64 (n,).

    Shaped in the frequency domain; below :data:`NOISE_LOW_CUT_HZ` the spectrum is flat.
    """
    if colour not in NOISE_COLOURS:
        raise AugmentError(f"noise colour must be one of {NOISE_COLOURS}, got {colour!r}")
    if n == 0:
        return np.zeros(0)
    white = rng.standard_normal(n)
    if colour != "white":
        k = NOISE_COLOURS.index(colour)
        spec = np.fft.rfft(white)
        f = np.maximum(np.fft.rfftfreq(n, 1.0 / sr), NOISE_LOW_CUT_HZ)
        spec *= f ** (-k / 2.0)
        spec[0] = 0.0
        white = np.fft.irfft(spec, n)
    rms = np.sqrt(np.mean(white**2))
    return white / rms if rms > 0 else white


def mains_hum(n: int, sr: int, rng: np.random.Generator, mains_hz: float) -> np.ndarray:
    """Mains hum: :data:`HUM_HARMONICS` partials of ``mains_hz`` with random phases and
    falling random amplitudes (odd ones stronger, as from rectifiers); unit RMS, float64 (n,)."""
    t = np.arange(n) / sr
    out = np.zeros(n)
    for h in range(1, HUM_HARMONICS + 1):
        if h * mains_hz >= MAX_FREQ_FRACTION * sr:
            break
        amp = rng.uniform(*HUM_AMPLITUDE_RANGE) / h * (1.0 if h % 2 else HUM_EVEN_FACTOR)
        out += amp * np.sin(2.0 * np.pi * h * mains_hz * t + rng.uniform(0.0, 2.0 * np.pi))
    rms = np.sqrt(np.mean(out**2)) if n else 0.0
    return out / rms if rms > 0 else out


def add_noise(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, snr_db: float | None = None,
    colour: str | None = None, hum_hz: float | None = None, hum_share: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Add noise at ``snr_db`` below the signal's :func:`active_rms`; float32, same length.

    The noise is ``colour`` noise plus, with :data:`HUM_PROBABILITY` (or when
    ``hum_hz`` is given: 50 or 60 Hz), mains hum taking ``hum_share`` of the noise
    power. ``hum_hz=0`` forces no hum. Drawn from the ranges above when None.
    An all-silent input is treated as having an RMS of :data:`SILENT_REF_DBFS`.
    """
    x = _check_audio(audio, sr)
    _check_rng(rng)
    snr_db = float(rng.uniform(*SNR_RANGE_DB)) if snr_db is None else float(snr_db)
    colour = str(rng.choice(NOISE_COLOURS)) if colour is None else colour
    if hum_hz is None:
        hum_hz = float(rng.choice(MAINS_HZ)) if rng.uniform() < HUM_PROBABILITY else 0.0
    hum_hz = float(hum_hz)
    if hum_hz:
        hum_share = float(rng.uniform(*HUM_SHARE_RANGE)) if hum_share is None else float(hum_share)
        if not 0.0 <= hum_share <= 1.0:
            raise AugmentError(f"hum_share must be in 0..1, got {hum_share}")
    else:
        hum_share = 0.0
    noise = math.sqrt(1.0 - hum_share) * coloured_noise(len(x), sr, rng, colour)
    if hum_hz:
        noise += math.sqrt(hum_share) * mains_hum(len(x), sr, rng, hum_hz)
    ref = active_rms(x, sr) or 10.0 ** (SILENT_REF_DBFS / 20.0)
    level = ref * 10.0 ** (-snr_db / 20.0)
    noise *= level
    params = {"snr_db": snr_db, "colour": colour, "hum_hz": hum_hz, "hum_share": hum_share,
              "noise_dbfs": _dbfs(level * math.sqrt(1.0 - hum_share)),
              "hum_dbfs": _dbfs(level * math.sqrt(hum_share)) if hum_hz else None}
    return (x + noise).astype(np.float32), params


def _dbfs(rms: float) -> float:
    """RMS level in dBFS, rounded to 0.01 dB (−200 for silence)."""
    return round(20.0 * math.log10(rms), 2) if rms > 0 else -200.0


# ---------------------------------------------------------------------------
# EQ and gain
# ---------------------------------------------------------------------------
def random_eq(sr: int, rng: np.random.Generator) -> list[dict]:
    """Draw :data:`N_EQ_RANGE` biquads (shelves and peaks, ±6 dB) like a microphone's colour."""
    _check_rng(rng)
    bands = []
    for _ in range(int(rng.integers(N_EQ_RANGE[0], N_EQ_RANGE[1] + 1))):
        kind = str(rng.choice(EQ_KINDS))
        gain_db = float(rng.uniform(*EQ_GAIN_RANGE_DB))
        if kind == "lowshelf":
            freq, q = _log_uniform(rng, *LOW_SHELF_RANGE_HZ), SHELF_Q
        elif kind == "highshelf":
            freq, q = _log_uniform(rng, *HIGH_SHELF_RANGE_HZ), SHELF_Q
        else:
            freq, q = _log_uniform(rng, *PEAK_RANGE_HZ), float(rng.uniform(*Q_RANGE))
        bands.append({"kind": kind, "freq_hz": _cap_freq(freq, sr), "gain_db": gain_db, "q": q})
    return bands


def apply_eq(audio: np.ndarray, sr: int, bands: list[dict]) -> np.ndarray:
    """Filter through biquads ``[{"kind", "freq_hz", "gain_db", "q"}, …]``; float32, same length."""
    x = _check_audio(audio, sr)
    if not bands or len(x) == 0:
        return x.copy()
    try:
        sos = np.concatenate(
            [design_biquad(b["kind"], b["freq_hz"], sr, gain_db=b["gain_db"], q=b["q"]) for b in bands]
        )
    except KeyError as e:
        raise AugmentError(f"an EQ band needs kind, freq_hz, gain_db and q; missing {e}") from e
    return signal.sosfilt(sos, x.astype(np.float64)).astype(np.float32)


def random_mic(sr: int, rng: np.random.Generator) -> list[dict]:
    """A microphone's colour as biquads (:func:`apply_eq`): a high-pass, a resonant presence bump and a
    spectral tilt (low shelf −t/2, high shelf +t/2), from the ``MIC_*`` ranges."""
    _check_rng(rng)
    tilt = float(rng.uniform(*MIC_TILT_RANGE_DB))
    return [
        {"kind": "highpass", "freq_hz": _cap_freq(_log_uniform(rng, *MIC_HIGHPASS_RANGE_HZ), sr),
         "gain_db": 0.0, "q": SHELF_Q},
        {"kind": "peaking", "freq_hz": _cap_freq(_log_uniform(rng, *MIC_BUMP_RANGE_HZ), sr),
         "gain_db": float(rng.uniform(*MIC_BUMP_GAIN_RANGE_DB)), "q": float(rng.uniform(*MIC_BUMP_Q_RANGE))},
        {"kind": "lowshelf", "freq_hz": _cap_freq(MIC_TILT_CORNERS_HZ[0], sr), "gain_db": -tilt / 2,
         "q": SHELF_Q},
        {"kind": "highshelf", "freq_hz": _cap_freq(MIC_TILT_CORNERS_HZ[1], sr), "gain_db": tilt / 2,
         "q": SHELF_Q},
    ]


def soft_limit(audio: np.ndarray, knee: float = LIMIT_KNEE) -> np.ndarray:
    """Identity below ``knee``; above it ``knee + (1 − knee)·tanh((|x| − knee)/(1 − knee))``.

    Continuous with slope 1 at the knee and strictly inside (−1, 1). float32, same shape.
    """
    if not 0.0 < knee < 1.0:
        raise AugmentError(f"limiter knee must be in (0, 1), got {knee}")
    x = np.asarray(audio, dtype=np.float64)
    mag = np.abs(x)
    over = mag > knee
    y = x.copy()
    y[over] = np.sign(x[over]) * (knee + (1.0 - knee) * np.tanh((mag[over] - knee) / (1.0 - knee)))
    # tanh saturates to 1.0 in float32 far above the knee: stay one step below full scale
    return np.clip(y.astype(np.float32), -_BELOW_ONE, _BELOW_ONE)


def apply_gain(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, gain_db: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Scale by ``gain_db`` (drawn from :data:`GAIN_RANGE_DB` when None) and :func:`soft_limit`."""
    x = _check_audio(audio, sr)
    _check_rng(rng)
    gain_db = float(rng.uniform(*GAIN_RANGE_DB)) if gain_db is None else float(gain_db)
    y = x.astype(np.float64) * 10.0 ** (gain_db / 20.0)
    limited = int(np.count_nonzero(np.abs(y) > LIMIT_KNEE))
    return soft_limit(y), {"gain_db": gain_db, "limited_samples": limited}


# ---------------------------------------------------------------------------
# lossy codec
# ---------------------------------------------------------------------------
def ffmpeg_path() -> str:
    """The ffmpeg executable; :class:`AugmentError` saying what to install when there is none."""
    path = shutil.which("ffmpeg")
    if path is None:
        raise AugmentError(
            "the lossy-codec round trip needs ffmpeg, which is not on PATH (Debian/Ubuntu: apt install "
            "ffmpeg; `make test` installs it as root); build without it: --codec-probability 0"
        )
    return path


def _ffmpeg(args: list[str], data: bytes) -> bytes:
    cmd = [ffmpeg_path(), "-hide_banner", "-loglevel", "error", "-nostdin", *args]
    try:
        done = subprocess.run(cmd, input=data, capture_output=True, timeout=CODEC_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise AugmentError(f"ffmpeg failed ({' '.join(cmd)}): {e}") from e
    if done.returncode != 0:
        raise AugmentError(f"ffmpeg failed ({' '.join(cmd)}): {done.stderr.decode(errors='replace').strip()}")
    return done.stdout


def codec_delay(reference: np.ndarray, decoded: np.ndarray, max_lag: int, window: int = 1 << 17) -> int:
    """Lag (samples, −max_lag … max_lag) by which ``decoded`` runs late against ``reference``: the peak of
    their cross-correlation (FFT) over the loudest ``window`` samples of the reference (a codec's delay is
    constant, so a few seconds measure it)."""
    a = np.asarray(reference, dtype=np.float64)
    b = np.asarray(decoded, dtype=np.float64)
    if not np.any(a) or not np.any(b):
        return 0
    start = 0
    if len(a) > window:
        blocks = len(a) // window
        energy = np.sum(a[: blocks * window].reshape(blocks, window) ** 2, axis=1)
        start = int(np.argmax(energy)) * window
    ref = a[start : start + window]
    lo = max(0, start - max_lag)
    dec = b[lo : start + len(ref) + max_lag]
    n_fft = 1 << (len(ref) + len(dec) - 1).bit_length()
    xc = np.fft.irfft(np.fft.rfft(dec, n_fft) * np.conj(np.fft.rfft(ref, n_fft)), n_fft)
    # xc[k] pairs ref[i] with dec[i + k], i.e. decoded sample lo + i + k; the lag is lo + k - start
    ks = np.arange(-max_lag, max_lag + 1) + (start - lo)
    ks = ks[(ks >= -(len(ref) - 1)) & (ks < len(dec))]
    vals = xc[ks % n_fft]
    return int(ks[int(np.argmax(vals))] + lo - start)


def codec_round_trip(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, codec: str | None = None,
    bitrate_kbps: int | None = None,
) -> tuple[np.ndarray, dict]:
    """Encode to mp3 or opus and decode back through ffmpeg (at :data:`CODEC_SR`), then remove the codec's
    delay (measured by cross-correlation with the input) so every sample is where it was; float32, same
    length. ``codec`` from :data:`CODECS`, ``bitrate_kbps`` from :data:`CODEC_BITRATE_RANGE_KBPS` when None
    (mp3: the nearest of :data:`MP3_BITRATES_KBPS`)."""
    x = _check_audio(audio, sr)
    _check_rng(rng)
    codec = str(rng.choice(CODECS)) if codec is None else codec
    if codec not in CODECS:
        raise AugmentError(f"codec must be one of {CODECS}, got {codec!r}")
    lo, hi = CODEC_BITRATE_RANGE_KBPS
    kbps = int(rng.integers(lo, hi + 1)) if bitrate_kbps is None else int(bitrate_kbps)
    if codec == "mp3":
        kbps = min(MP3_BITRATES_KBPS, key=lambda b: abs(b - kbps))
    if len(x) == 0:
        return x.copy(), {"codec": codec, "bitrate_kbps": kbps, "delay_samples": 0, "delay_ms": 0.0}
    enc = {"mp3": ["-c:a", "libmp3lame", "-compression_level", "7", "-f", "mp3"],  # lame -q 7: fast
           "opus": ["-c:a", "libopus", "-f", "ogg"]}[codec]
    raw = ["-f", "f32le", "-ar", str(sr), "-ac", "1"]
    coded = _ffmpeg([*raw, "-i", "pipe:0", "-ar", str(CODEC_SR), "-b:a", f"{kbps}k", *enc, "pipe:1"],
                    x.astype("<f4").tobytes())
    back = _ffmpeg(["-f", enc[-1], "-i", "pipe:0", *raw, "pipe:1"], coded)
    y = np.frombuffer(back, dtype="<f4").astype(np.float64)
    lag = codec_delay(x, y, int(round(MAX_CODEC_DELAY_S * sr)))
    y = y[lag:] if lag >= 0 else np.concatenate([np.zeros(-lag), y])
    y = y[: len(x)]
    if len(y) < len(x):
        y = np.pad(y, (0, len(x) - len(y)))
    params = {"codec": codec, "bitrate_kbps": kbps, "delay_samples": lag,
              "delay_ms": round(1000 * lag / sr, 3)}
    return y.astype(np.float32), params


# ---------------------------------------------------------------------------
# the chain
# ---------------------------------------------------------------------------
@overload
def augment(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, room: bool = ..., noise: bool = ...,
    gain: bool = ..., eq: bool = ..., mic: bool = ..., codec: float = ...,
    rooms: Sequence[RoomIR] | None = ..., return_params: Literal[False] = ...,
) -> np.ndarray: ...


@overload
def augment(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, room: bool = ..., noise: bool = ...,
    gain: bool = ..., eq: bool = ..., mic: bool = ..., codec: float = ...,
    rooms: Sequence[RoomIR] | None = ..., return_params: Literal[True],
) -> tuple[np.ndarray, dict]: ...


def augment(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, room: bool = True, noise: bool = True,
    gain: bool = True, eq: bool = True, mic: bool = False, codec: float = 0.0,
    rooms: Sequence[RoomIR] | None = None, return_params: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict]:
    """Room → EQ → microphone → noise → gain → codec, each stage on when its flag is set.

    ``audio``: float mono (N,) in [-1, 1] at ``sr`` Hz; ``rng``: a numpy Generator
    (the only source of randomness: same seed, same output). ``rooms``: measured
    responses (prepared at ``sr``) to draw the room from (:func:`add_real_room`);
    None: a synthetic room (:func:`add_room`). ``mic``: a microphone's colour
    (:func:`random_mic`). ``codec``: the probability of a lossy round trip
    (:func:`codec_round_trip`; > 0 needs ffmpeg, checked whatever the draw). Returns
    float32 (N,), finite, within [-1, 1] (the soft limiter always runs last); with
    ``return_params`` also ``{"room": …, "eq": […], "mic": […], "noise": …, "gain": …,
    "codec": …}`` (None for a stage that is off or not drawn), JSON-serialisable.
    """
    x = _check_audio(audio, sr)
    _check_rng(rng)
    if not 0.0 <= float(codec) <= 1.0:
        raise AugmentError(f"codec probability must be in 0..1, got {codec}")
    if codec > 0:
        ffmpeg_path()
    if rooms is not None and not len(rooms):
        raise AugmentError("the pool of real rooms is empty")
    params: dict = {"room": None, "eq": None, "mic": None, "noise": None, "gain": None, "codec": None}
    if room:
        if rooms is not None:
            pick = rooms[int(rng.integers(len(rooms)))]
            x, params["room"] = add_real_room(x, sr, rng, pick)
        else:
            x, params["room"] = add_room(x, sr, rng)
    if eq:
        params["eq"] = random_eq(sr, rng)
        x = apply_eq(x, sr, params["eq"])
    if mic:
        params["mic"] = random_mic(sr, rng)
        x = apply_eq(x, sr, params["mic"])
    if noise:
        x, params["noise"] = add_noise(x, sr, rng)
    if gain:
        x, params["gain"] = apply_gain(x, sr, rng)
    else:
        x = soft_limit(x)
    if codec > 0 and rng.uniform() < codec:
        x, params["codec"] = codec_round_trip(x, sr, rng)
        x = soft_limit(x)
    return (x, params) if return_params else x
