"""Sampled violins through FluidSynth (``libfluidsynth3`` via ``pyfluidsynth``), rendered offline.

No audio driver: one ``fluidsynth.Synth`` per render call, fed MIDI events at
their sample times and read out in blocks, deleted afterwards. Reverb and
chorus are off (rooms are :mod:`offline_train.dataset.render.augment`'s job) and the
synth has no other randomness, so the same input gives the same samples.

Rate: the synth runs at :data:`RENDER_SR` = 48 kHz and soxr resamples to the
model rate. FluidSynth pitches each soundfont sample (mostly 44.1 kHz) by
polynomial interpolation without an anti-aliasing filter, so at a 24 kHz output
rate whatever a sample holds above 12 kHz folds back into the band; at 48 kHz
nothing folds and soxr's low-pass band-limits properly. With the Debian fonts
the difference is small (TimGM violin, E6–A6: 0.3–2.5 dB less energy between
the harmonics at 48 kHz; the other fonts hold little above 12 kHz), and so is
the cost (a 3-minute piece: 0.55–0.9 s at 48 kHz against 0.55 s at 24 kHz on
one core), so the rate that is right for any soundfont wins.

The FluidR3 and MuseScore violin samples carry their recording's own vibrato
(about 6 Hz, ±0.17 semitone; TimGM's about 5 Hz, ±0.07): it is in the sample
data, not a soundfont LFO, so it cannot be switched off. The vibrato asked for
by the notes is added on top.

Readout: float32 through the library's ``fluid_synth_write_float`` (the same
library handle pyfluidsynth opened), so there is no 16-bit quantisation,
dither or saturation before peak normalisation; when that handle is not
available, ``Synth.get_samples`` (int16) is used instead.

Playing, per stroke (:func:`offline_train.dataset.render.strokes`):

* a stroke is one note-on held until the stroke ends; each new stroke of a voice
  goes to the next of :data:`BOW_ROTATION` channels, so a bow change re-attacks
  on a fresh channel while the previous note's release keeps its own pitch bend
  and expression;
* slurred notes within :data:`LEGATO_BEND_MAX_ST` of the held key are reached by
  pitch bend (the sample keeps playing: true legato, with a quick glide); for
  larger intervals the new key's note-on comes before the old key's note-off on
  the same channel with the legato switch CC68 on and legato mode
  "multi-retrigger", which FluidSynth ≥ 2.1 turns into a legato transition
  (it keeps the voice where both keys share an instrument zone and re-triggers
  otherwise); such a note-on gets a near-instant volume-envelope attack
  (generator offset :data:`LEGATO_ATTACK_OFFSET_TC`), so slow-attack presets
  do not swell in again after every large slurred interval;
* velocity from the note's dynamics, CC11 expression following
  :func:`~offline_train.dataset.render.dynamics_db` (swells on long notes, the dip before
  a bow change, level changes inside a slur), pitch bend (range set by RPN 0 to
  :data:`BEND_RANGE_ST`) following the vibrato fields, updated at
  :data:`CONTROL_RATE_HZ`;
* double stops: one voice per channel group; pizzicato notes use preset
  :data:`PIZZ_PRESET` (Pizzicato Strings) of the same soundfont.

FluidSynth applies events at its 64-sample block boundaries (1.3 ms at 48 kHz).
"""

from __future__ import annotations

import ctypes
import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from models.features import SAMPLE_RATE
from offline_train.dataset.render import (
    RenderError,
    Stroke,
    check_performance,
    dynamics_db,
    nominal_track,
    normalise_peak,
    strokes,
    velocity_db,
    vibrato_track,
)
from offline_train.dataset.score import Performance

# ---------------------------------------------------------------------------
# constants (units in the names or comments)
# ---------------------------------------------------------------------------
FLUIDR3 = "/usr/share/sounds/sf2/FluidR3_GM.sf2"  # Debian fluid-soundfont-gm
TIMGM = "/usr/share/sounds/sf2/TimGM6mb.sf2"  # Debian timgm6mb-soundfont
# Debian musescore-general-soundfont-small
MUSESCORE_LITE = "/usr/share/sounds/sf3/MuseScore_General_Lite.sf3"
RENDER_SR = 48_000  # Hz, the synth's rate (see the module notes)
SYNTH_GAIN = 0.2  # FluidSynth master gain (its default); headroom for four voices
CONTROL_RATE_HZ = 375.0  # Hz, pitch-bend and expression updates (every 128 samples at 48 kHz)
BEND_RANGE_ST = 6  # semitones, pitch-bend range set by RPN 0
BEND_MAX = 8191  # pitch-bend value at +BEND_RANGE_ST (pyfluidsynth's signed scale)
LEGATO_BEND_MAX_ST = 3  # semitones, slurred intervals up to this are played by pitch bend
LEGATO_OVERLAP_S = 0.01  # s, the old key's note-off follows the new key's note-on by this
GEN_VOLENVATTACK = 34  # SoundFont generator: volume-envelope attack time (timecents)
LEGATO_ATTACK_OFFSET_TC = -12000.0  # timecents added to it for a legato note-on (÷ 1024: ~instant)
EXPRESSION_REF_DB = -4.0  # dB, CC11 level of a stroke's first note (headroom for swells)
MIN_EXPRESSION_DB = -40.0  # dB, CC11 floor
VOLUME_CC7 = 100  # channel volume
PIZZ_BANK, PIZZ_PRESET = 0, 45  # GM Pizzicato Strings
BOW_ROTATION = 3  # channels per bowed voice
PIZZ_ROTATION = 2  # channels per pizzicato voice
DRUM_CHANNEL = 9  # GM percussion channel: never used
N_CHANNELS = 32
MAX_BLOCK = 1 << 16  # samples per synth readout call
CC_VOLUME, CC_EXPRESSION, CC_LEGATO = 7, 11, 68
CC_RPN_MSB, CC_RPN_LSB, CC_DATA_MSB, CC_DATA_LSB = 101, 100, 6, 38
RPN_NULL = 127
LEGATO_MODE_MULTI_RETRIGGER = 1  # fluid_channel_legato_mode
MIDI_MAX = 127


class FluidSound(NamedTuple):
    """A sound: soundfont file, MIDI bank and preset (program) number."""

    soundfont: str
    bank: int
    preset: int


FLUID_SOUNDS: dict[str, FluidSound] = {
    "fluid:violin": FluidSound(FLUIDR3, 0, 40),
    "fluid:slow-violin": FluidSound(FLUIDR3, 8, 40),
    "fluid:fiddle": FluidSound(FLUIDR3, 0, 110),
    "fluid:timgm-violin": FluidSound(TIMGM, 0, 40),
    "fluid:musescore-violin": FluidSound(MUSESCORE_LITE, 0, 40),
    "fluid:musescore-slow-violin": FluidSound(MUSESCORE_LITE, 8, 40),
}

_INSTALL_HINT = (
    "FluidSynth rendering needs the system library libfluidsynth3 (Debian/Ubuntu: "
    "apt install libfluidsynth3 fluid-soundfont-gm) and the Python package pyfluidsynth "
    "(pip install pyfluidsynth)"
)

_BOWED_CHANNELS = [c for c in range(N_CHANNELS) if c != DRUM_CHANNEL][: 4 * BOW_ROTATION]
_PIZZ_CHANNELS = [c for c in range(N_CHANNELS) if c != DRUM_CHANNEL][4 * BOW_ROTATION:][: 4 * PIZZ_ROTATION]

# event kinds, in the order they apply at one sample
_NOTE_OFF, _CONTROL, _BEND, _GEN, _NOTE_ON = 0, 1, 2, 3, 4


def import_fluidsynth() -> Any:
    """Import pyfluidsynth (which loads libfluidsynth); :class:`RenderError` saying what to install."""
    try:
        import fluidsynth
    except ModuleNotFoundError as e:
        if e.name == "fluidsynth" or "fluidsynth" in str(e):
            raise RenderError(f"{_INSTALL_HINT}: the Python module 'fluidsynth' is missing ({e})") from e
        raise
    except (ImportError, OSError) as e:  # pyfluidsynth raises ImportError when the library is absent
        raise RenderError(f"{_INSTALL_HINT}: the FluidSynth library could not be loaded ({e})") from e
    return fluidsynth


def available_sounds() -> list[str]:
    """Names in :data:`FLUID_SOUNDS` whose soundfont file exists here ([] without FluidSynth)."""
    try:
        import_fluidsynth()
    except RenderError:
        return []
    return [name for name, s in FLUID_SOUNDS.items() if os.path.isfile(s.soundfont)]


def _c_function(lib: Any, name: str, restype: Any, *argtypes: Any) -> Callable | None:
    """A typed ctypes binding of ``name`` in ``lib``, or None when the library lacks it."""
    if lib is None or not hasattr(lib, name):
        return None
    return ctypes.CFUNCTYPE(restype, *argtypes)((name, lib))


class _Synth:
    """One offline FluidSynth instance with its soundfont loaded; a context manager."""

    def __init__(self, fs: Any, sound: FluidSound):
        self.fs = fs
        self.synth = fs.Synth(
            gain=SYNTH_GAIN, samplerate=float(RENDER_SR), channels=N_CHANNELS,
            **{"synth.reverb.active": 0, "synth.chorus.active": 0, "synth.cpu-cores": 1,
               "synth.dynamic-sample-loading": 1},  # loads only the presets used: same samples, faster
        )
        lib = getattr(fs, "_fl", None)
        self._write_float = _c_function(
            lib, "fluid_synth_write_float", ctypes.c_int, ctypes.c_void_p, ctypes.c_int,
            ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_int, ctypes.c_int,
        )
        self._set_legato_mode = _c_function(
            lib, "fluid_synth_set_legato_mode", ctypes.c_int, ctypes.c_void_p, ctypes.c_int, ctypes.c_int
        )
        self._set_gen = _c_function(
            lib, "fluid_synth_set_gen", ctypes.c_int, ctypes.c_void_p, ctypes.c_int, ctypes.c_int,
            ctypes.c_float,
        )
        self.sfid = self.synth.sfload(sound.soundfont)
        if self.sfid < 0:
            self.synth.delete()
            raise RenderError(f"FluidSynth could not load the soundfont {sound.soundfont}")

    def __enter__(self) -> _Synth:
        return self

    def __exit__(self, *exc: object) -> None:
        self.synth.delete()

    def select(self, channel: int, bank: int, preset: int, *, legato: bool) -> None:
        s = self.synth
        if s.program_select(channel, self.sfid, bank, preset) != 0:
            raise RenderError(f"cannot select bank {bank} preset {preset} on channel {channel}")
        for cc, value in ((CC_RPN_MSB, 0), (CC_RPN_LSB, 0), (CC_DATA_MSB, BEND_RANGE_ST), (CC_DATA_LSB, 0),
                          (CC_RPN_MSB, RPN_NULL), (CC_RPN_LSB, RPN_NULL), (CC_VOLUME, VOLUME_CC7),
                          (CC_EXPRESSION, MIDI_MAX), (CC_LEGATO, MIDI_MAX if legato else 0)):
            s.cc(channel, cc, value)
        s.pitch_bend(channel, 0)
        if legato and self._set_legato_mode is not None:
            self._set_legato_mode(self.synth.synth, channel, LEGATO_MODE_MULTI_RETRIGGER)

    def set_gen(self, channel: int, gen: int, value: float) -> None:
        """Offset a SoundFont generator on a channel (skipped when the library lacks the call)."""
        if self._set_gen is not None:
            self._set_gen(self.synth.synth, channel, gen, value)

    def read(self, n: int) -> np.ndarray:
        """The next ``n`` samples, mono float32 (n,) in [-1, 1] at full scale."""
        if self._write_float is not None:
            left = np.zeros(n, dtype=np.float32)
            right = np.zeros(n, dtype=np.float32)
            self._write_float(self.synth.synth, n, left.ctypes.data, 0, 1, right.ctypes.data, 0, 1)
            return 0.5 * (left + right)
        stereo = self.synth.get_samples(n).astype(np.float32).reshape(-1, 2)
        return stereo.mean(axis=1) / 32768.0


def _midi_velocity(velocity: float) -> int:
    """Velocity 0..1 → MIDI 1..127 through FluidSynth's default curve (level = 40·log10(v/127) dB)."""
    return int(np.clip(round(MIDI_MAX * 10.0 ** (float(velocity_db(velocity)) / 40.0)), 1, MIDI_MAX))


def _cc_from_db(db: np.ndarray) -> np.ndarray:
    """CC7/CC11 values for levels in dB (same 40·log10 curve), int (n,) in 1..127."""
    db = np.clip(db, MIN_EXPRESSION_DB, 0.0)
    return np.clip(np.round(MIDI_MAX * 10.0 ** (db / 40.0)), 1, MIDI_MAX).astype(np.int64)


def _channel(st: Stroke) -> int:
    if st.pizz:
        return _PIZZ_CHANNELS[st.voice * PIZZ_ROTATION + st.serial % PIZZ_ROTATION]
    return _BOWED_CHANNELS[st.voice * BOW_ROTATION + st.serial % BOW_ROTATION]


def _stroke_events(perf: Performance, st: Stroke, channel: int, off_time: float) -> list[tuple]:
    """MIDI events ``(time s, kind, channel, a, b)`` of one stroke, note-off at ``off_time``."""
    notes = [perf.notes[i] for i in st.notes]
    # segments: a new key (legato note-on) wherever the pitch leaves the bend range of the held key
    heads = [0]
    for j in range(1, len(notes)):
        if abs(notes[j].pitch - notes[heads[-1]].pitch) > LEGATO_BEND_MAX_ST:
            heads.append(j)
    events: list[tuple] = []
    step = 1.0 / CONTROL_RATE_HZ
    for h, j0 in enumerate(heads):
        j1 = heads[h + 1] if h + 1 < len(heads) else len(notes)
        seg_start = notes[j0].start if h else st.start
        seg_end = notes[j1].start if j1 < len(notes) else off_time
        key, head = notes[j0].pitch, notes[j0]
        t = seg_start + step * np.arange(max(1, int(math.ceil((seg_end - seg_start) / step))))
        bend_st = nominal_track(perf, st, t, first=j0, last=j1) - key + vibrato_track(perf, st, t)
        bend = np.clip(np.round(bend_st / BEND_RANGE_ST * BEND_MAX), -BEND_MAX, BEND_MAX).astype(np.int64)
        expr = _cc_from_db(EXPRESSION_REF_DB + dynamics_db(perf, st, t) - float(velocity_db(head.velocity)))
        keep_b = np.flatnonzero(np.diff(bend, prepend=BEND_MAX + 1))
        keep_e = np.flatnonzero(np.diff(expr, prepend=-1))
        events += [(float(t[i]), _BEND, channel, int(bend[i]), 0) for i in keep_b]
        events += [(float(t[i]), _CONTROL, channel, CC_EXPRESSION, int(expr[i])) for i in keep_e]
        attack = LEGATO_ATTACK_OFFSET_TC if h else 0.0
        events.append((seg_start, _GEN, channel, GEN_VOLENVATTACK, attack))
        events.append((seg_start, _NOTE_ON, channel, key, _midi_velocity(head.velocity)))
        if h:
            prev_key = notes[heads[h - 1]].pitch
            events.append((min(seg_start + LEGATO_OVERLAP_S, off_time), _NOTE_OFF, channel, prev_key, 0))
    events.append((off_time, _NOTE_OFF, channel, notes[heads[-1]].pitch, 0))
    return events


def render_fluidsynth(perf: Performance, sound: str = "fluid:violin", *, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Render ``perf`` with a FluidSynth sound: float32 mono (N,), ``N = round(perf.duration * sr)``.

    ``sound``: a key of :data:`FLUID_SOUNDS`. Peak-normalised to
    :data:`~offline_train.dataset.render.PEAK_DBFS` (zeros if silent). Raises
    :class:`RenderError` when the soundfont file, its preset, the library or the
    Python module is missing.
    """
    if sound not in FLUID_SOUNDS:
        raise RenderError(f"unknown FluidSynth sound {sound!r}: expected one of {sorted(FLUID_SOUNDS)}")
    spec = FLUID_SOUNDS[sound]
    n_out = check_performance(perf, sr)
    if not os.path.isfile(spec.soundfont):
        raise RenderError(f"soundfont file not found: {spec.soundfont} (needed by {sound!r})")
    fs = import_fluidsynth()
    import soxr

    strokes_ = strokes(perf)
    channels = [_channel(st) for st in strokes_]
    # a channel's note-off comes no later than its next stroke's note-on
    next_on: dict[int, float] = {}
    off_times = [0.0] * len(strokes_)
    for k in range(len(strokes_) - 1, -1, -1):
        c = channels[k]
        off_times[k] = min(strokes_[k].end, next_on.get(c, math.inf))
        next_on[c] = strokes_[k].start
    events: list[tuple] = []
    for st, c, off in zip(strokes_, channels, off_times, strict=True):
        events += _stroke_events(perf, st, c, off)
    events.sort(key=lambda e: (int(round(e[0] * RENDER_SR)), e[1]))

    n_synth = int(round(perf.duration * RENDER_SR))
    out = np.zeros(n_synth, dtype=np.float32)
    with _Synth(fs, spec) as synth:
        for name, (bank, preset) in (("sound", spec[1:]), ("pizzicato", (PIZZ_BANK, PIZZ_PRESET))):
            if synth.synth.sfpreset_name(synth.sfid, bank, preset) is None:
                raise RenderError(f"{spec.soundfont} has no {name} preset at bank {bank} program {preset}")
        for c in _BOWED_CHANNELS:
            synth.select(c, spec.bank, spec.preset, legato=True)
        for c in _PIZZ_CHANNELS:
            synth.select(c, PIZZ_BANK, PIZZ_PRESET, legato=False)
        pos = 0
        for time_s, kind, c, a, b in events:
            at = min(int(round(time_s * RENDER_SR)), n_synth)
            while pos < at:
                k = min(MAX_BLOCK, at - pos)
                out[pos : pos + k] = synth.read(k)
                pos += k
            if kind == _NOTE_ON:
                synth.synth.noteon(c, a, b)
            elif kind == _NOTE_OFF:
                synth.synth.noteoff(c, a)
            elif kind == _BEND:
                synth.synth.pitch_bend(c, a)
            elif kind == _GEN:
                synth.set_gen(c, a, b)
            else:
                synth.synth.cc(c, a, b)
        while pos < n_synth:
            k = min(MAX_BLOCK, n_synth - pos)
            out[pos : pos + k] = synth.read(k)
            pos += k
    audio = soxr.resample(out, RENDER_SR, sr, quality="HQ") if sr != RENDER_SR else out
    audio = np.asarray(audio, dtype=np.float32)[:n_out]
    if len(audio) < n_out:
        audio = np.pad(audio, (0, n_out - len(audio)))
    return normalise_peak(audio)
