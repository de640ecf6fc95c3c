"""Audio augmentation for rendered training audio: room, noise, microphone EQ, gain.

All random ranges live in the block below. :func:`augment` applies, in this
order, room → EQ → noise → gain (the soft limiter comes last, so nothing leaves
±1), and can return the parameters it drew so a dataset can store them. Each
stage is also a public function taking explicit parameters (``None`` = draw).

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

Signals are float32 mono ``(N,)`` in [-1, 1]; frequencies in Hz, times in s.
Biquads follow R. Bristow-Johnson's "Audio EQ Cookbook" and come as
second-order sections ``(n, 6)`` for :func:`scipy.signal.sosfilt`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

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
    noise *= ref * 10.0 ** (-snr_db / 20.0)
    params = {"snr_db": snr_db, "colour": colour, "hum_hz": hum_hz, "hum_share": hum_share}
    return (x + noise).astype(np.float32), params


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
# the chain
# ---------------------------------------------------------------------------
def augment(
    audio: np.ndarray, sr: int, rng: np.random.Generator, *, room: bool = True, noise: bool = True,
    gain: bool = True, eq: bool = True, return_params: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict]:
    """Room → EQ → noise → gain, each stage on when its flag is True.

    ``audio``: float mono (N,) in [-1, 1] at ``sr`` Hz; ``rng``: a numpy Generator
    (the only source of randomness: same seed, same output). Returns float32 (N,),
    finite, within [-1, 1] (the soft limiter always runs last); with
    ``return_params`` also ``{"room": …, "eq": […], "noise": …, "gain": …}``
    (None for a stage that is off), JSON-serialisable.
    """
    x = _check_audio(audio, sr)
    _check_rng(rng)
    params: dict = {"room": None, "eq": None, "noise": None, "gain": None}
    if room:
        x, params["room"] = add_room(x, sr, rng)
    if eq:
        params["eq"] = random_eq(sr, rng)
        x = apply_eq(x, sr, params["eq"])
    if noise:
        x, params["noise"] = add_noise(x, sr, rng)
    if gain:
        x, params["gain"] = apply_gain(x, sr, rng)
    else:
        x = soft_limit(x)
    return (x, params) if return_params else x
