"""A dependency-free violin synth (numpy + scipy): additive bowed string through a body filter.

Model, per stroke (see :func:`offline_train.dataset.render.strokes`):

* **bowed tone** — Helmholtz motion: harmonic partials ``k = 1, 2, …`` with
  amplitudes ``w_k / k · exp(−k·f0/fc)``. Partials of a bowed string are exactly
  harmonic (stick-slip locks the modes to one period), so the sum is computed
  with the Chebyshev recurrence ``sin((k+1)φ) = 2cos φ · sin kφ − sin((k−1)φ)``
  from one phase track: continuous across slurred notes, cheap, and band-limited
  (partials fade out below :data:`PARTIAL_LIMIT_FRACTION` of the rate). ``fc`` (Hz)
  sets the colour: per string (G dark … E bright, with a weaker fundamental on
  E: thin), per sound, from the velocity (louder = brighter), and rising during
  the attack so that high partials build up later (per-partial envelopes);
* **pitch** — the shared tracks: quick glides between slurred notes, vibrato
  exactly as each note's fields say, plus (per sound) intonation error and a
  slow pitch wander;
* **level** — :func:`~offline_train.dataset.render.dynamics_db` (velocity, swells, the
  bow slowing before a bow change) × an attack at each stroke × an exponential
  release after it (−60 dB in ``7 τ``);
* **bow noise** — band-passed noise throughout bowed notes, pulsed at the
  string's period (the slip phase), and a short scratch burst at each stroke's
  start;
* **pizzicato** — a plucked string: slightly inharmonic partials of a
  triangular initial shape, each decaying exponentially (high ones faster),
  damped when the note ends; no sustain;
* **harmonics** — purer: a much lower ``fc`` and less bow noise;
* **body** — radiation that rises by 6 dB/octave between :data:`RADIATION_TILT_HZ`
  (the bridge/body admittance turning the string's 1/k force spectrum into the
  violin's bright sound), then a cascade of biquads per sound (air mode A0 ≈
  280 Hz, body modes ≈ 450–550 Hz, the 2–3 kHz bridge hill, roll-off above).

Deterministic: all randomness comes from ``perf.seed`` and the sound name.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from scipy import signal

from models import labels as L
from models.features import SAMPLE_RATE
from offline_train.dataset.render import (
    LEVEL_GLIDE_S,
    RenderError,
    Stroke,
    check_performance,
    dynamics_db,
    midi_to_hz,
    nominal_track,
    normalise_peak,
    note_spans,
    stepped,
    strokes,
    vibrato_track,
)
from offline_train.dataset.render.augment import MAX_FREQ_FRACTION, design_biquad
from offline_train.dataset.score import Performance

# ---------------------------------------------------------------------------
# constants (units in the names or comments)
# ---------------------------------------------------------------------------
BLOCK = 8192  # samples per vectorised block of the partial sum (fits in cache)
PARTIAL_LIMIT_FRACTION = 0.46  # partials fade out below this fraction of the sample rate …
PARTIAL_FADE_HZ = 500.0  # … over this band (no aliasing, no clicks while the pitch moves)
PARTIAL_FLOOR = 1e-4  # partials whose amplitude stays below this (−80 dB) are not computed
STRING_CUTOFF_HZ = {L.E: 5200.0, L.A: 3600.0, L.D: 2600.0, L.G: 1900.0}  # fc of the exp roll-off
STRING_FUNDAMENTAL = {L.E: 0.5, L.A: 0.75, L.D: 0.9, L.G: 1.0}  # weight of partial 1 (E: thin)
VELOCITY_BRIGHTNESS = (0.6, 0.8)  # fc factor = a + b · velocity
HARMONIC_BRIGHTNESS = 0.3  # fc factor of a harmonic (flageolet) note
HARMONIC_NOISE = 0.4  # bow-noise factor of a harmonic note
ATTACK_VELOCITY = (1.4, 0.7)  # attack time factor at velocity 0 and at velocity 1
ATTACK_BRIGHTNESS_START = 0.4  # fc factor at the first sample of a stroke …
ATTACK_BRIGHTNESS_TIME = 1.5  # … reaching 1 after this many attack times
RELEASE_TAU_S = 0.04  # s, decay time constant once the bow stops (stopped string)
OPEN_RELEASE_TAU_S = 0.05  # s, an open string rings a little longer
RELEASE_TAUS = 7.0  # a release lasts this many time constants (−61 dB)
BOW_NOISE_BAND = (3000.0, 0.7)  # Hz, Q of the bow-noise band-pass
BOW_NOISE_HIGHPASS_HZ = 500.0
BOW_NOISE_PULSE = 0.6  # depth of the noise's modulation by the string's period (0..1)
SCRATCH_BAND = (2500.0, 0.5)  # Hz, Q of the scratch band-pass
SCRATCH_TAU_S = 0.012  # s, decay of the scratch burst at a stroke's start
SCRATCH_RISE_S = 0.002  # s
SCRATCH_TAUS = 5.0  # burst length in time constants
PIZZ_TAU_S = 0.35  # s, decay of the fundamental of a stopped pizzicato …
OPEN_PIZZ_TAU_S = 0.7  # … and of an open string
PIZZ_HF_DAMP_HZ = 2000.0  # partial k decays ``1 + (k·f0 / this)²`` times faster
PIZZ_DAMP_TAU_S = 0.03  # s, decay once the note ends (the finger damps the string)
PIZZ_POSITION = 0.18  # plucking point, fraction of the vibrating length
PIZZ_INHARMONICITY = 2e-4  # B in f_k = k·f0·sqrt(1 + B·k²)
PIZZ_BRIGHTNESS_HZ = 3000.0  # fc of the pluck's spectrum at velocity 1 (scaled like bowed)
PIZZ_ATTACK_S = 0.002  # s, rise of a pluck
PIZZ_CLICK_DB = -20.0  # dB, finger click relative to the pluck's peak …
PIZZ_PEAK_WINDOW_S = 0.01  # s, … over its first this many seconds
PIZZ_MAX_PARTIALS = 40
PITCH_WANDER_RATE_HZ = 20.0  # knots per second of the slow pitch wander
LEVEL_WANDER_RATE_HZ = 3.0  # knots per second of the slow level wander
MAX_INTONATION_CENTS = 12.0  # intonation errors are clipped to this
RADIATION_TILT_HZ = (250.0, 2500.0)  # Hz, +6 dB/octave between these (first-order shelf, +20 dB)


@dataclass(frozen=True)
class BuiltinSound:
    """One timbre of the built-in synth.

    ``body``: biquads ``(kind, freq Hz, gain dB, Q)`` (see
    :func:`~offline_train.dataset.render.augment.design_biquad`); ``brightness``: factor on
    every ``fc``; levels in dB relative to the tone; times in s; pitch errors in cents.
    """

    name: str
    body: tuple[tuple[str, float, float, float], ...]
    brightness: float
    bow_noise_db: float
    scratch_db: float
    attack_s: float
    intonation_cents: float
    pitch_wander_cents: float
    level_wander_db: float


BUILTIN_SOUNDS: dict[str, BuiltinSound] = {
    s.name: s
    for s in (
        BuiltinSound(
            "builtin:warm",
            body=(
                ("highpass", 150.0, 0.0, 0.7), ("peaking", 280.0, 8.0, 6.0), ("peaking", 460.0, 6.0, 5.0),
                ("peaking", 540.0, 5.0, 5.0), ("peaking", 2200.0, 4.0, 0.9), ("highshelf", 4500.0, -8.0, 0.7),
                ("lowpass", 9000.0, 0.0, 0.7),
            ),
            brightness=0.85, bow_noise_db=-34.0, scratch_db=-12.0, attack_s=0.05,
            intonation_cents=0.0, pitch_wander_cents=1.0, level_wander_db=0.3,
        ),
        BuiltinSound(
            "builtin:bright",
            body=(
                ("highpass", 150.0, 0.0, 0.7), ("peaking", 280.0, 6.0, 6.0), ("peaking", 450.0, 5.0, 5.0),
                ("peaking", 550.0, 4.0, 5.0), ("peaking", 2700.0, 8.0, 0.8), ("highshelf", 5000.0, 2.0, 0.7),
                ("lowpass", 10000.0, 0.0, 0.7),
            ),
            brightness=1.25, bow_noise_db=-30.0, scratch_db=-10.0, attack_s=0.035,
            intonation_cents=0.0, pitch_wander_cents=1.0, level_wander_db=0.3,
        ),
        BuiltinSound(
            "builtin:student",
            body=(
                ("highpass", 200.0, 0.0, 0.7), ("peaking", 300.0, 4.0, 4.0), ("peaking", 480.0, 3.0, 4.0),
                ("peaking", 1100.0, 7.0, 1.5), ("peaking", 2500.0, 2.0, 1.0),  # nasal, weak bridge hill
                ("highshelf", 4000.0, -4.0, 0.7), ("lowpass", 8000.0, 0.0, 0.7),
            ),
            brightness=1.0, bow_noise_db=-24.0, scratch_db=-4.0, attack_s=0.07,
            intonation_cents=8.0, pitch_wander_cents=4.0, level_wander_db=1.0,
        ),
    )
}


def _db(x: float) -> float:
    return 10.0 ** (x / 20.0)


def _tilt_sos(lo_hz: float, hi_hz: float, sr: int) -> np.ndarray:
    """First-order shelf (s + ω_lo)/(s + ω_hi)·(ω_hi/ω_lo): 0 dB at DC, +6 dB/oct between, (1, 6)."""
    k = 2.0 * sr  # bilinear transform without pre-warping (both corners far below Nyquist)
    w_lo, w_hi = 2.0 * math.pi * lo_hz, 2.0 * math.pi * hi_hz
    g = w_hi / w_lo
    b = np.array([g * (k + w_lo), g * (w_lo - k), 0.0])
    a = np.array([k + w_hi, w_hi - k, 0.0])
    return np.concatenate([b / a[0], a / a[0]])[None, :]


def _body_sos(bands: tuple[tuple[str, float, float, float], ...], sr: int) -> np.ndarray:
    cap = MAX_FREQ_FRACTION * sr
    biquads = [design_biquad(k, min(f, cap), sr, gain_db=g, q=q) for k, f, g, q in bands]
    return np.concatenate([_tilt_sos(*RADIATION_TILT_HZ, sr), *biquads])


def _slow_noise(rng: np.random.Generator, n: int, sr: int, rate_hz: float, sigma: float) -> np.ndarray:
    """Gaussian knots every ``1/rate_hz`` s, linearly interpolated: float64 (n,), std ≈ sigma."""
    if sigma == 0.0 or n == 0:
        return np.zeros(n)
    step = max(1, int(sr / rate_hz))
    knots = rng.standard_normal(n // step + 2) * sigma
    return np.interp(np.arange(n) / step, np.arange(len(knots)), knots)


def _partial_sum(phi: np.ndarray, f_hz: np.ndarray, r: np.ndarray, w1: np.ndarray, sr: int) -> np.ndarray:
    """Σ_k a_k sin(kφ), a_1 = w1, a_k = r^(k−1)/k, band-limited; inputs (n,), float32 (n,) out."""
    f_top = PARTIAL_LIMIT_FRACTION * sr
    s_cur = np.sin(phi).astype(np.float32)
    c2 = (2.0 * np.cos(phi)).astype(np.float32)
    s_prev = np.zeros_like(s_cur)
    acc = (w1 * s_cur).astype(np.float32)
    f32 = f_hz.astype(np.float32)
    k_max = int(f_top / float(f_hz.min()))
    k_safe = int((f_top - PARTIAL_FADE_HZ) / float(f_hz.max()))
    r32 = r.astype(np.float32)
    r_max = float(r32.max())
    q = np.ones_like(s_cur)
    tmp = np.empty_like(s_cur)
    term = np.empty_like(s_cur)
    q_max = 1.0
    for k in range(2, k_max + 1):
        q_max *= r_max
        if q_max / k < PARTIAL_FLOOR:
            break
        np.multiply(c2, s_cur, out=tmp)
        tmp -= s_prev
        s_prev, s_cur, tmp = s_cur, tmp, s_prev
        q *= r32
        np.multiply(q, s_cur, out=term)
        if k > k_safe:
            term *= np.clip((f_top - k * f32) / np.float32(PARTIAL_FADE_HZ), 0.0, 1.0)
        term *= np.float32(1.0 / k)
        acc += term
    return acc


class _Mix:
    """Output buffers of one render: tone, bow-noise envelope, scratch envelope (float32 (N,))."""

    def __init__(self, n: int):
        self.tone = np.zeros(n, dtype=np.float32)
        self.noise_env = np.zeros(n, dtype=np.float32)
        self.scratch_env = np.zeros(n, dtype=np.float32)

    def add_scratch(self, n0: int, level: float, sr: int) -> None:
        length = min(int(SCRATCH_TAUS * SCRATCH_TAU_S * sr), len(self.scratch_env) - n0)
        if length <= 0:
            return
        t = np.arange(length) / sr
        env = level * np.exp(-t / SCRATCH_TAU_S) * (1.0 - np.exp(-t / SCRATCH_RISE_S))
        self.scratch_env[n0 : n0 + length] += env.astype(np.float32)


def _bowed(
    perf: Performance, st: Stroke, sound: BuiltinSound, mix: _Mix, rng: np.random.Generator, sr: int,
) -> None:
    notes = [perf.notes[i] for i in st.notes]
    last = notes[-1]
    tau = OPEN_RELEASE_TAU_S if last.finger == L.OPEN else RELEASE_TAU_S
    n0 = int(round(st.start * sr))
    n_end = int(round(st.end * sr))
    n1 = min(len(mix.tone), n_end + int(RELEASE_TAUS * tau * sr))
    if n1 <= n0:
        return
    t = (n0 + np.arange(n1 - n0)) / sr
    detune = None
    if sound.intonation_cents > 0:
        cents = np.clip(rng.normal(0.0, sound.intonation_cents, len(notes)), -MAX_INTONATION_CENTS,
                        MAX_INTONATION_CENTS)
        detune = cents / 100.0
    semis = nominal_track(perf, st, t, detune_st=detune) + vibrato_track(perf, st, t)
    semis += _slow_noise(rng, len(t), sr, PITCH_WANDER_RATE_HZ, sound.pitch_wander_cents / 100.0)
    f_hz = midi_to_hz(semis)
    phi = rng.uniform(0.0, 2.0 * np.pi) + 2.0 * np.pi * np.cumsum(f_hz) / sr

    starts, _ = note_spans(perf, st)
    vel = np.array([n.velocity for n in notes])
    attack = sound.attack_s * (ATTACK_VELOCITY[0] + (ATTACK_VELOCITY[1] - ATTACK_VELOCITY[0]) * vel[0])
    u = (t - st.start) / attack
    # colour: log fc per note (string, harmonic), glided like the level; velocity; attack build-up
    log_fc = np.log([
        STRING_CUTOFF_HZ[n.string] * sound.brightness * (HARMONIC_BRIGHTNESS if n.harmonic else 1.0)
        * (VELOCITY_BRIGHTNESS[0] + VELOCITY_BRIGHTNESS[1] * n.velocity)
        for n in notes
    ])
    fc = np.exp(stepped(t, starts, log_fc, LEVEL_GLIDE_S))
    build_up = np.clip(u / ATTACK_BRIGHTNESS_TIME, 0.0, 1.0)
    fc *= ATTACK_BRIGHTNESS_START + (1.0 - ATTACK_BRIGHTNESS_START) * build_up
    r = np.exp(-f_hz / fc)
    w1 = np.array([1.0 if n.harmonic else STRING_FUNDAMENTAL[n.string] for n in notes])
    w1 = stepped(t, starts, w1, LEVEL_GLIDE_S)
    noise_w = np.array([HARMONIC_NOISE if n.harmonic else 1.0 for n in notes])
    noise_w = stepped(t, starts, noise_w, LEVEL_GLIDE_S)

    level_db = dynamics_db(perf, st, t)
    level_db += _slow_noise(rng, len(t), sr, LEVEL_WANDER_RATE_HZ, sound.level_wander_db)
    amp = 10.0 ** (level_db / 20.0)
    amp *= 0.5 - 0.5 * np.cos(np.pi * np.clip(u, 0.0, 1.0))  # attack
    after = t > st.end
    amp[after] *= np.exp(-(t[after] - st.end) / tau)  # release

    tone = np.empty(len(t), dtype=np.float32)
    for b in range(0, len(t), BLOCK):
        sl = slice(b, b + BLOCK)
        tone[sl] = _partial_sum(phi[sl], f_hz[sl], r[sl], w1[sl], sr)
    mix.tone[n0:n1] += tone * amp.astype(np.float32)
    pulse = (1.0 + BOW_NOISE_PULSE * np.cos(phi)) / (1.0 + BOW_NOISE_PULSE)
    mix.noise_env[n0:n1] += (_db(sound.bow_noise_db) * amp * noise_w * pulse).astype(np.float32)
    mix.add_scratch(n0, _db(sound.scratch_db) * _db(float(level_db[0])), sr)


def _pizz(
    perf: Performance, st: Stroke, sound: BuiltinSound, mix: _Mix, rng: np.random.Generator, sr: int,
) -> None:
    n = perf.notes[st.notes[0]]
    tau1 = OPEN_PIZZ_TAU_S if n.finger == L.OPEN else PIZZ_TAU_S
    n0 = int(round(st.start * sr))
    ring_end = min(st.start + RELEASE_TAUS * tau1, st.end + RELEASE_TAUS * PIZZ_DAMP_TAU_S)
    n1 = min(len(mix.tone), int(round(ring_end * sr)))
    if n1 <= n0:
        return
    t = (n0 + np.arange(n1 - n0)) / sr
    f_hz = midi_to_hz(nominal_track(perf, st, t) + vibrato_track(perf, st, t))
    phi = 2.0 * np.pi * np.cumsum(f_hz) / sr
    f0 = float(midi_to_hz(n.pitch))
    fc = PIZZ_BRIGHTNESS_HZ * sound.brightness
    fc *= VELOCITY_BRIGHTNESS[0] + VELOCITY_BRIGHTNESS[1] * n.velocity
    tt = t - st.start
    damp = np.where(t > st.end, (t - st.end) / PIZZ_DAMP_TAU_S, 0.0)
    tone = np.zeros(len(t))
    f_top = PARTIAL_LIMIT_FRACTION * sr
    for k in range(1, PIZZ_MAX_PARTIALS + 1):
        stretch = math.sqrt(1.0 + PIZZ_INHARMONICITY * k * k)
        if k * f0 * stretch >= f_top - PARTIAL_FADE_HZ:
            break
        a_k = abs(math.sin(k * math.pi * PIZZ_POSITION)) / k**2 * math.exp(-k * f0 / fc)
        tau_k = tau1 / (1.0 + (k * f0 / PIZZ_HF_DAMP_HZ) ** 2)
        tone += a_k * np.exp(-tt / tau_k - damp) * np.sin(k * stretch * phi)
    tone *= np.clip(tt / PIZZ_ATTACK_S, 0.0, 1.0) * 10.0 ** (dynamics_db(perf, st, t) / 20.0)
    mix.tone[n0:n1] += tone.astype(np.float32)
    peak = float(np.max(np.abs(tone[: int(PIZZ_PEAK_WINDOW_S * sr) + 1])))
    mix.add_scratch(n0, _db(PIZZ_CLICK_DB) * peak, sr)


def _seed(perf: Performance, sound_name: str) -> np.random.Generator:
    return np.random.default_rng([int(perf.seed) & 0xFFFFFFFF, zlib.crc32(sound_name.encode())])


def render_builtin(perf: Performance, sound: str = "builtin:warm", *, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Render ``perf`` with a built-in sound: float32 mono (N,), ``N = round(perf.duration * sr)``.

    ``sound``: a key of :data:`BUILTIN_SOUNDS`. Peak-normalised to
    :data:`~offline_train.dataset.render.PEAK_DBFS` (all zeros if there are no notes);
    release tails past the end are cut. The same performance and sound give the
    same samples.
    """
    if sound not in BUILTIN_SOUNDS:
        raise RenderError(f"unknown built-in sound {sound!r}: expected one of {sorted(BUILTIN_SOUNDS)}")
    spec = BUILTIN_SOUNDS[sound]
    n = check_performance(perf, sr)
    rng = _seed(perf, sound)
    mix = _Mix(n)
    for st in strokes(perf):
        (_pizz if st.pizz else _bowed)(perf, st, spec, mix, rng, sr)
    white = rng.standard_normal((2, n)).astype(np.float32)
    bow_sos = np.concatenate([
        design_biquad("bandpass", BOW_NOISE_BAND[0], sr, q=BOW_NOISE_BAND[1]),
        design_biquad("highpass", BOW_NOISE_HIGHPASS_HZ, sr),
    ])
    scratch_sos = design_biquad("bandpass", SCRATCH_BAND[0], sr, q=SCRATCH_BAND[1])
    out = mix.tone.astype(np.float64)
    out += signal.sosfilt(bow_sos, white[0]) * mix.noise_env
    out += signal.sosfilt(scratch_sos, white[1]) * mix.scratch_env
    out = signal.sosfilt(_body_sos(spec.body, sr), out)
    return normalise_peak(out)
