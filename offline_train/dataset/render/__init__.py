"""Rendering a :class:`~offline_train.dataset.score.Performance` to violin audio.

Three renderers, chosen by the sound name's prefix:

* ``"builtin:…"`` — :mod:`offline_train.dataset.render.builtin`, an additive bowed-string
  synth in numpy/scipy that needs no system library;
* ``"fluid:…"`` — :mod:`offline_train.dataset.render.fluidsynth`, sampled violins from
  the Debian soundfonts through FluidSynth (``libfluidsynth3`` + ``pyfluidsynth``);
* ``"sampler:…"`` — :mod:`offline_train.dataset.render.sampler`, real violin notes
  recorded string by string (the Iowa MIS set under ``DATA/real/iowa_violin``): a note
  on the D string is played from D-string recordings. It needs that folder
  (``library=``); without it the sampler is unavailable.

All return float32 mono ``(N,)`` at ``sr`` (default 24 000 Hz) with
``N = round(perf.duration * sr)``, peak-normalised to :data:`PEAK_DBFS`, and all
follow the same reading of the performance, defined here once:

* :func:`strokes` groups the notes into *strokes*: the notes one voice plays in
  one bow without a re-attack (a slur chain), or one pizzicato note. Notes that
  share a chord id sound together, one voice each (voice 0 = the highest);
* :func:`nominal_track` and :func:`vibrato_track` give a stroke's pitch in
  semitones over time (quick glides between slurred notes, vibrato exactly as
  each note's ``vibrato_*`` fields say);
* :func:`dynamics_db` gives its level in dB (velocity, swells on long notes, the
  bow slowing before a bow change).

Audio augmentation (real or synthetic room, microphone, noise, EQ, gain, lossy codec) is
:mod:`offline_train.dataset.render.augment`; held-out subsets of the real recordings,
:mod:`offline_train.dataset.render.holdout`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import labels as L
from models.features import SAMPLE_RATE
from offline_train.dataset.score import Performance, PlayedNote

# ---------------------------------------------------------------------------
# constants (units in the names or comments)
# ---------------------------------------------------------------------------
PEAK_DBFS = -3.0  # dBFS, peak level of every rendered file (before augmentation)
MIN_SR, MAX_SR = 8_000, 192_000  # Hz, accepted output rates
MAX_VOICES = 4  # a violin has four strings: at most a quadruple stop
MIN_PITCH = L.VIOLIN_LOWEST_MIDI - 5  # MIDI: open G, with room for scordatura (D3 = 50)
MAX_PITCH = 108  # MIDI C8: the highest artificial harmonics
MAX_PARTIAL_FRACTION = 0.45  # highest note's fundamental as a fraction of the output rate
MAX_VIBRATO_DEPTH_ST = 1.0  # semitones, peak deviation accepted (players use 0.1-0.5)
MAX_VIBRATO_RATE_HZ = 12.0  # Hz (players use 5-7)
MAX_SLUR_GAP_S = 0.10  # s, a slurred note further than this after the previous one starts a new bow
BOW_CHANGE_GAP_S = 0.08  # s, a re-attack within this after a stroke ends is a bow change (dip)
BOW_CHANGE_RAMP_S = 0.04  # s, the bow slows over the last part of a stroke before a bow change
BOW_CHANGE_DIP_DB = 12.0  # dB, level lost at the very end of that ramp
LEGATO_GLIDE_S = 0.025  # s, pitch transition between slurred notes, centred on the new note's start
LEVEL_GLIDE_S = 0.03  # s, level transition between slurred notes of different dynamics
DYNAMIC_RANGE_DB = 24.0  # dB between velocity 0 and velocity 1 (pp ≈ -18 dB, ff = 0 dB)
SWELL_MIN_S = 0.6  # s, notes at least this long swell (messa di voce)
SWELL_DB = 2.5  # dB, peak of the swell in the middle of a long note
BOW_TILT_DB = 3.0  # dB over a whole-bow stroke: a down bow fades towards the tip, an up bow grows to the frog
BOW_TILT_FULL_S = 1.2  # s, a stroke this long uses the whole bow (shorter strokes tilt proportionally less)
DOWN_ACCENT_DB, DOWN_ACCENT_S = 2.0, 0.08  # the arm's weight at the frog: a down-bow attack is heavier
VIBRATO_FADE_IN_S = 0.15  # s, vibrato depth rises over this after the vibrato onset
VIBRATO_FADE_OUT_S = 0.03  # s, and falls to zero over this before the note ends
A4_MIDI, A4_HZ = 69, 440.0


class RenderError(RuntimeError):
    """A performance, a sound name or a system part that rendering cannot use."""


@dataclass(frozen=True)
class Stroke:
    """Notes one voice plays in one bow without re-attack, or one pizzicato note.

    ``notes`` are indices into ``perf.notes`` in time order; ``start``/``end`` in
    seconds (``end`` is cut where the same voice re-attacks earlier than the last
    note's end). ``voice``: 0 = highest note of a double stop. ``serial``: the
    stroke's number within its voice (renderers rotate resources with it).
    ``bow_change_after``: the same voice re-attacks with the bow within
    :data:`BOW_CHANGE_GAP_S` of ``end``.
    """

    notes: tuple[int, ...]
    voice: int
    serial: int
    start: float
    end: float
    pizz: bool
    bow_change_after: bool


def midi_to_hz(pitch: np.ndarray | float) -> np.ndarray:
    """MIDI pitch (float semitones allowed) → frequency in Hz (A4 = 69 = 440 Hz); float64, input's shape."""
    return A4_HZ * 2.0 ** ((np.asarray(pitch, dtype=np.float64) - A4_MIDI) / 12.0)


def check_performance(perf: Performance, sr: int) -> int:
    """Validate a performance for rendering at ``sr`` Hz; returns ``N = round(duration * sr)``.

    Raises :class:`~offline_train.dataset.score.PieceError` for codes or times out of range
    (``Performance.check``) and :class:`RenderError` for what cannot be rendered.
    """
    if not isinstance(perf, Performance):
        raise RenderError(f"expected a Performance, got {type(perf).__name__}")
    if not (isinstance(sr, int | np.integer) and MIN_SR <= sr <= MAX_SR):
        raise RenderError(f"sample rate must be an integer in {MIN_SR}..{MAX_SR} Hz, got {sr!r}")
    if not (math.isfinite(perf.duration) and perf.duration > 0):
        raise RenderError(f"{perf.name}: duration must be a positive number of seconds, got {perf.duration}")
    perf.check()
    top = MAX_PARTIAL_FRACTION * sr
    prev_start = -math.inf
    for i, n in enumerate(perf.notes):
        where = f"{perf.name}: played note {i}"
        if n.start < prev_start:
            raise RenderError(f"{where} starts at {n.start} s, before the previous note ({prev_start} s)")
        prev_start = n.start
        if n.start >= perf.duration:
            raise RenderError(
                f"{where} starts at {n.start} s, after the end of the audio ({perf.duration} s)"
            )
        if not (MIN_PITCH <= n.pitch <= MAX_PITCH and midi_to_hz(n.pitch) < top):
            raise RenderError(
                f"{where}: pitch must be MIDI {MIN_PITCH}..{MAX_PITCH} (the violin's range) and below "
                f"{top:.0f} Hz at {sr} Hz, got {n.pitch}"
            )
        if not 0.0 <= n.velocity <= 1.0:
            raise RenderError(f"{where}: velocity must be in 0..1, got {n.velocity}")
        if not 0.0 <= n.vibrato_rate <= MAX_VIBRATO_RATE_HZ:
            raise RenderError(
                f"{where}: vibrato_rate must be 0..{MAX_VIBRATO_RATE_HZ} Hz, got {n.vibrato_rate}"
            )
        if not 0.0 <= n.vibrato_depth <= MAX_VIBRATO_DEPTH_ST:
            raise RenderError(
                f"{where}: vibrato_depth must be 0..{MAX_VIBRATO_DEPTH_ST} semitones, got {n.vibrato_depth}"
            )
        if not n.vibrato_onset >= 0.0:
            raise RenderError(f"{where}: vibrato_onset must be >= 0 s, got {n.vibrato_onset}")
    return int(round(perf.duration * sr))


def _chord_groups(notes: list[PlayedNote]) -> list[list[int]]:
    """Consecutive notes with the same chord id > 0 form one group; any other note is its own."""
    groups: list[list[int]] = []
    for i, n in enumerate(notes):
        if n.chord > 0 and groups and notes[groups[-1][0]].chord == n.chord:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def strokes(perf: Performance) -> list[Stroke]:
    """Group ``perf.notes`` into strokes (see :class:`Stroke`), sorted by start.

    A bowed note with ``new_stroke=False`` continues the stroke of the same voice
    when that stroke is bowed and its last note ended at most
    :data:`MAX_SLUR_GAP_S` before; otherwise it starts a new stroke. Voices are
    ranked by pitch inside each chord group (highest = 0).
    """
    notes = perf.notes
    chains: list[dict] = []  # {"notes": [...], "voice": v, "pizz": bool}
    open_by_voice: dict[int, dict] = {}
    for group in _chord_groups(notes):
        if len(group) > MAX_VOICES:
            raise RenderError(
                f"{perf.name}: chord {notes[group[0]].chord} (played note {group[0]}) has "
                f"{len(group)} notes; a violin plays at most {MAX_VOICES}"
            )
        for voice, i in enumerate(sorted(group, key=lambda j: -notes[j].pitch)):
            n = notes[i]
            prev = open_by_voice.get(voice)
            if (
                prev is not None and not n.new_stroke and not n.pizz and not prev["pizz"]
                and n.start - notes[prev["notes"][-1]].end <= MAX_SLUR_GAP_S
            ):
                prev["notes"].append(i)
            else:
                chain = {"notes": [i], "voice": voice, "pizz": n.pizz}
                chains.append(chain)
                open_by_voice[voice] = chain

    by_voice: dict[int, list[dict]] = {}
    for c in chains:
        by_voice.setdefault(c["voice"], []).append(c)
    out: list[Stroke] = []
    for voice, seq in by_voice.items():
        for serial, c in enumerate(seq):
            start = notes[c["notes"][0]].start
            end = notes[c["notes"][-1]].end
            nxt = seq[serial + 1] if serial + 1 < len(seq) else None
            bow_change = False
            if nxt is not None and not c["pizz"] and not nxt["pizz"]:
                nxt_start = notes[nxt["notes"][0]].start
                end = max(min(end, nxt_start), start + 1e-3)  # the bow cannot play two strokes at once
                bow_change = nxt_start - end <= BOW_CHANGE_GAP_S
            out.append(Stroke(tuple(c["notes"]), voice, serial, start, end, c["pizz"], bow_change))
    out.sort(key=lambda s: (s.start, s.voice))
    return out


def note_spans(perf: Performance, stroke: Stroke) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (s, float64 (K,)) of each of a stroke's K notes as sounding: a slurred
    note lasts until the next one starts, the last one until the stroke's end."""
    starts = np.array([perf.notes[i].start for i in stroke.notes], dtype=np.float64)
    ends = np.append(starts[1:], stroke.end)
    return starts, ends


def _raised_cosine_step(x: np.ndarray) -> np.ndarray:
    """0 for x <= 0, 1 for x >= 1, a raised-cosine rise between (float64)."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def stepped(t: np.ndarray, starts: np.ndarray, values: np.ndarray, glide_s: float) -> np.ndarray:
    """Piecewise-constant ``values`` (K,) switching at sorted ``starts`` (K,) in s, sampled at
    sorted times ``t`` (s); each switch is a raised-cosine glide of up to ``glide_s`` centred on
    it (shortened to half of the shorter adjacent note). float64, shape of ``t``."""
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(values) - 1)
    out = values[k].astype(np.float64)
    if len(values) < 2 or glide_s <= 0:
        return out
    lengths = np.diff(np.append(starts, np.inf))
    for j in range(1, len(values)):
        g = min(glide_s, 0.5 * lengths[j - 1], 0.5 * lengths[j])
        lo, hi = np.searchsorted(t, [starts[j] - g / 2, starts[j] + g / 2])
        if hi > lo:
            w = _raised_cosine_step((t[lo:hi] - (starts[j] - g / 2)) / g)
            out[lo:hi] = values[j - 1] + (values[j] - values[j - 1]) * w
    return out


def nominal_track(
    perf: Performance, stroke: Stroke, t: np.ndarray, *, detune_st: np.ndarray | None = None,
    first: int = 0, last: int | None = None, glide_s: float = LEGATO_GLIDE_S,
) -> np.ndarray:
    """Written pitch of a stroke over time, in MIDI semitones (float64, shape of ``t``).

    ``t``: sorted times in s. Between slurred notes the pitch moves along a
    raised-cosine glide of ``glide_s`` centred on the new note's start.
    ``detune_st``: optional per-note offsets (semitones) for intonation.
    ``first``/``last``: use only the stroke's notes ``first..last-1`` (a segment).
    """
    idx = stroke.notes[first:last]
    starts = np.array([perf.notes[i].start for i in idx], dtype=np.float64)
    pitches = np.array([perf.notes[i].pitch for i in idx], dtype=np.float64)
    if detune_st is not None:
        pitches = pitches + np.asarray(detune_st, dtype=np.float64)[first:last]
    return stepped(t, starts, pitches, glide_s)


def vibrato_track(perf: Performance, stroke: Stroke, t: np.ndarray) -> np.ndarray:
    """Vibrato deviation of a stroke in semitones (float64, shape of ``t``).

    For each note with ``vibrato_rate > 0`` and ``vibrato_depth > 0``:
    ``depth · w(t) · sin(2π · rate · (t − t_on))`` with ``t_on = start + vibrato_onset``,
    ``w`` rising over :data:`VIBRATO_FADE_IN_S` from ``t_on`` and falling to 0 over
    the last :data:`VIBRATO_FADE_OUT_S` of the note; zero elsewhere.
    """
    out = np.zeros(t.shape, dtype=np.float64)
    starts, ends = note_spans(perf, stroke)
    for j, i in enumerate(stroke.notes):
        n = perf.notes[i]
        t_on = starts[j] + n.vibrato_onset
        if n.vibrato_rate <= 0 or n.vibrato_depth <= 0 or t_on >= ends[j]:
            continue
        lo, hi = np.searchsorted(t, [t_on, ends[j]])
        if hi <= lo:
            continue
        tt = t[lo:hi]
        w = _raised_cosine_step((tt - t_on) / VIBRATO_FADE_IN_S)
        w *= _raised_cosine_step((ends[j] - tt) / VIBRATO_FADE_OUT_S)
        out[lo:hi] += n.vibrato_depth * w * np.sin(2.0 * np.pi * n.vibrato_rate * (tt - t_on))
    return out


def velocity_db(velocity: float | np.ndarray) -> np.ndarray:
    """Level (dB) of velocities 0..1: ``DYNAMIC_RANGE_DB · (v − 1)``, 0 dB at v = 1; float64, input shape."""
    return DYNAMIC_RANGE_DB * (np.asarray(velocity, dtype=np.float64) - 1.0)


def dynamics_db(perf: Performance, stroke: Stroke, t: np.ndarray) -> np.ndarray:
    """Sustained level of a stroke in dB over time (float64, shape of ``t``).

    Each note's :func:`velocity_db` (glides of :data:`LEVEL_GLIDE_S` between slurred
    notes), plus (bowed notes only) a swell of up to :data:`SWELL_DB` in the middle of
    notes at least :data:`SWELL_MIN_S` long, minus up to :data:`BOW_CHANGE_DIP_DB`
    over the last :data:`BOW_CHANGE_RAMP_S` when a bow change follows, plus the
    bow direction's own colour, as on a real violin: a down bow starts heavier
    (:data:`DOWN_ACCENT_DB`) and fades towards the tip, an up bow grows towards the
    frog (:data:`BOW_TILT_DB` over a whole-bow stroke). No attack or release.
    """
    starts, ends = note_spans(perf, stroke)
    vel = np.array([perf.notes[i].velocity for i in stroke.notes], dtype=np.float64)
    out = stepped(t, starts, velocity_db(vel), LEVEL_GLIDE_S)
    for j in range(0 if not stroke.pizz else len(starts), len(starts)):
        dur = ends[j] - starts[j]
        if dur < SWELL_MIN_S:
            continue
        lo, hi = np.searchsorted(t, [starts[j], ends[j]])
        u = (t[lo:hi] - starts[j]) / dur
        out[lo:hi] += SWELL_DB * np.sin(np.pi * u) ** 2
    bow = perf.notes[stroke.notes[0]].bow
    if not stroke.pizz and bow is not None:
        span = max(stroke.end - stroke.start, 1e-6)
        lo, hi = np.searchsorted(t, stroke.start), np.searchsorted(t, stroke.end, side="right")
        u = np.clip((t[lo:hi] - stroke.start) / span, 0.0, 1.0)
        tilt = BOW_TILT_DB * min(1.0, span / BOW_TILT_FULL_S)
        out[lo:hi] += (-tilt if bow == L.DOWN else tilt) * (u - 0.5)
        if bow == L.DOWN:
            out[lo:hi] += DOWN_ACCENT_DB * np.exp(-(t[lo:hi] - stroke.start) / DOWN_ACCENT_S)
    if stroke.bow_change_after:
        ramp = min(BOW_CHANGE_RAMP_S, 0.5 * (stroke.end - stroke.start))
        lo = np.searchsorted(t, stroke.end - ramp)
        out[lo:] -= BOW_CHANGE_DIP_DB * _raised_cosine_step((t[lo:] - (stroke.end - ramp)) / ramp)
    return out


def normalise_peak(audio: np.ndarray, peak_dbfs: float = PEAK_DBFS) -> np.ndarray:
    """Scale ``audio`` so that its peak is ``peak_dbfs``; silence stays zeros. float32 (N,)."""
    x = np.asarray(audio, dtype=np.float32)
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak == 0.0 or not math.isfinite(peak):
        if not math.isfinite(peak):
            raise RenderError("rendered audio contains non-finite samples")
        return x.copy()
    return (x * np.float32(10.0 ** (peak_dbfs / 20.0) / peak)).astype(np.float32)


# the renderers import the helpers above from this package
from offline_train.dataset.render.builtin import BUILTIN_SOUNDS, render_builtin  # noqa: E402
from offline_train.dataset.render.fluidsynth import FLUID_SOUNDS, render_fluidsynth  # noqa: E402
from offline_train.dataset.render.fluidsynth import available_sounds as available_fluid_sounds  # noqa: E402
from offline_train.dataset.render.sampler import (  # noqa: E402
    NOTES_CSV,
    SAMPLER_SOUNDS,
    SampleLibrary,
    render_sampler,
)

BUILTIN_PREFIX = "builtin:"
FLUID_PREFIX = "fluid:"
SAMPLER_PREFIX = "sampler:"
RENDERERS = ("builtin", "fluidsynth", "sampler")


def render(
    perf: Performance, sound: str, *, sr: int = SAMPLE_RATE,
    library: SampleLibrary | Path | str | None = None, info: dict | None = None,
) -> np.ndarray:
    """Render ``perf`` with the named sound: float32 mono (N,), ``N = round(perf.duration * sr)``.

    ``sound``: a key of :data:`BUILTIN_SOUNDS` (``"builtin:…"``), :data:`FLUID_SOUNDS`
    (``"fluid:…"``) or :data:`SAMPLER_SOUNDS` (``"sampler:…"``, which needs ``library``: a
    :class:`~offline_train.dataset.render.sampler.SampleLibrary` or its folder; ``info``
    receives the samples used, see :func:`~offline_train.dataset.render.sampler.render_sampler`).
    Peak at :data:`PEAK_DBFS`; never clipped.
    """
    if not isinstance(sound, str):
        raise RenderError(f"sound must be a name such as 'builtin:warm', got {sound!r}")
    if sound.startswith(BUILTIN_PREFIX):
        return render_builtin(perf, sound, sr=sr)
    if sound.startswith(FLUID_PREFIX):
        return render_fluidsynth(perf, sound, sr=sr)
    if sound.startswith(SAMPLER_PREFIX):
        return render_sampler(perf, sound, sr=sr, library=library, info=info)
    raise RenderError(
        f"unknown sound {sound!r}: expected a name starting with {BUILTIN_PREFIX!r}, {FLUID_PREFIX!r} or "
        f"{SAMPLER_PREFIX!r}, one of {sorted(BUILTIN_SOUNDS) + sorted(FLUID_SOUNDS) + sorted(SAMPLER_SOUNDS)}"
    )


def available_sounds(renderer: str | None = None, *, real_notes: Path | str | None = None) -> list[str]:
    """Sound names usable on this machine: ``"builtin"``, ``"fluidsynth"``, ``"sampler"`` or None for all.

    The sampler's sounds need ``real_notes`` (the folder holding the real notes'
    ``notes.csv``): asked for by name without it, :class:`RenderError` says so; with
    ``renderer=None`` they are simply left out.
    """
    if renderer not in (None, *RENDERERS):
        names = ", ".join(map(repr, RENDERERS))
        raise RenderError(f"renderer must be one of {names} or None, got {renderer!r}")
    out: list[str] = []
    if renderer in (None, "builtin"):
        out += list(BUILTIN_SOUNDS)
    if renderer in (None, "fluidsynth"):
        out += available_fluid_sounds()
    if renderer in (None, "sampler"):
        if real_notes is not None and (Path(real_notes) / NOTES_CSV).is_file():
            out += list(SAMPLER_SOUNDS)
        elif renderer == "sampler":
            where = "no folder was given" if real_notes is None else \
                f"{Path(real_notes) / NOTES_CSV} not found"
            raise RenderError(
                f"the sampler plays real violin notes and needs their folder ({where}): pass the folder "
                f"holding {NOTES_CSV} and its audio (DATA/real/iowa_violin; the build: --real DATA/real)"
            )
    return out


__all__ = [
    "BUILTIN_SOUNDS", "FLUID_SOUNDS", "PEAK_DBFS", "RENDERERS", "SAMPLER_SOUNDS", "RenderError",
    "SampleLibrary", "Stroke", "available_sounds",
    "check_performance", "dynamics_db", "midi_to_hz", "nominal_track", "normalise_peak", "note_spans",
    "render", "stepped", "strokes", "velocity_db", "vibrato_track",
]
