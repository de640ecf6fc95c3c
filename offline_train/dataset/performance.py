"""Interpretation: a complete Piece (beats) → a Performance (seconds), and frame labels.

A player decides tempo, rubato, dynamics, articulation, bow strokes and
vibrato; :func:`interpret` draws those from a seeded generator so each take
of a piece sounds and moves a little differently. :func:`frame_labels` turns
a Performance into the per-frame (T, 4) codes of DESIGN.md §4, on the same
frame clock as the features (frame ``t`` = the instant ``(t + 1) / fps``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models import labels as L
from models.features import frame_times

from .score import Performance, Piece, PieceError, PlayedNote


@dataclass(frozen=True)
class Interpretation:
    """Ranges the interpretation is drawn from; units in the names."""

    tempo_bpm_default: tuple[float, float] = (66.0, 112.0)  # when the source gives none
    tempo_scale: tuple[float, float] = (0.85, 1.15)  # augmentation of any tempo
    rubato_depth: float = 0.06  # ± fraction of tempo, slow curve
    rubato_period_beats: tuple[float, float] = (6.0, 16.0)
    final_ritardando: float = 0.25  # tempo drop over the last 2 beats
    lead_in_s: tuple[float, float] = (0.4, 1.0)
    tail_s: tuple[float, float] = (0.8, 1.4)
    level: tuple[float, float] = (0.45, 0.8)  # base dynamic of the take
    phrase_swell: float = 0.18  # ± velocity of the phrase arch
    phrase_beats: tuple[float, float] = (8.0, 16.0)
    note_jitter: float = 0.05
    detache_gap_s: tuple[float, float] = (0.015, 0.05)  # bow change silence between strokes
    legato_overlap_s: float = 0.0
    vibrato_min_s: float = 0.28  # notes at least this long get vibrato
    vibrato_rate_hz: tuple[float, float] = (5.0, 7.0)
    vibrato_depth_st: tuple[float, float] = (0.12, 0.35)
    label_bridge_s: float = 0.12  # gaps shorter than this keep the previous note's labels


DEFAULT = Interpretation()


def _beat_clock(total_beats: float, bpm: float, rng: np.random.Generator, cfg: Interpretation):
    """Return a function beats → seconds with rubato and a final ritardando."""
    step = 1.0 / 48.0
    grid = np.arange(0.0, total_beats + 4.0 + step, step)
    period = rng.uniform(*cfg.rubato_period_beats)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    wobble = 0.6 * np.sin(2 * np.pi * grid / period + phase[0]) + 0.4 * np.sin(
        2 * np.pi * grid / (period * 2.7) + phase[1]
    )
    local = bpm * (1.0 + cfg.rubato_depth * wobble)
    rit = np.clip((grid - (total_beats - 2.0)) / 2.0, 0.0, 1.0)
    local = local * (1.0 - cfg.final_ritardando * rit)
    sec_per_step = 60.0 / local * step
    t = np.concatenate([[0.0], np.cumsum(sec_per_step[:-1])])
    return lambda b: np.interp(b, grid, t)


def interpret(piece: Piece, seed: int = 0, cfg: Interpretation = DEFAULT) -> Performance:
    """Play a complete Piece (every note fingered and bowed) as one seeded take."""
    if not piece.notes:
        raise PieceError(f"{piece.name}: the piece has no notes")
    if not piece.complete():
        raise PieceError(f"{piece.name}: plan the piece first (some notes lack string/position/finger/bow)")
    rng = np.random.default_rng(seed)
    bpm = piece.tempo_bpm or rng.uniform(*cfg.tempo_bpm_default)
    bpm *= rng.uniform(*cfg.tempo_scale)
    notes = sorted(piece.notes, key=lambda n: (n.onset, -n.pitch))
    total = max(n.end for n in notes)
    clock = _beat_clock(total, bpm, rng, cfg)
    lead = rng.uniform(*cfg.lead_in_s)

    onsets = np.array([n.onset for n in notes])
    ends = np.array([n.end for n in notes])
    t_on = lead + clock(onsets)
    t_end = lead + clock(ends)

    # dynamics: base level + phrase arches + note jitter
    level = rng.uniform(*cfg.level)
    pb = rng.uniform(*cfg.phrase_beats)
    arch = np.sin(np.pi * ((onsets / pb) % 1.0)) - 0.5
    vel = level + cfg.phrase_swell * arch + rng.normal(0, cfg.note_jitter, len(notes))
    vel = np.clip(vel, 0.15, 1.0)

    vib_rate = rng.uniform(*cfg.vibrato_rate_hz)
    played: list[PlayedNote] = []
    n_chords = 0  # notes sharing an onset form a chord with an id > 0
    prev_group_end = -1.0  # seconds: end of the previous onset group
    prev_bow: int | None = None
    i = 0
    while i < len(notes):
        j = i
        while j + 1 < len(notes) and notes[j + 1].onset == notes[i].onset:
            j += 1
        group = range(i, j + 1)
        chord = 0
        if j > i:
            n_chords += 1
            chord = n_chords
        head = notes[i]
        start = float(t_on[i])
        contiguous = abs(start - prev_group_end) < 1e-6
        bow = None if head.pizz else head.bow
        new_stroke = not (head.slurred and contiguous and bow is not None and bow == prev_bow)
        # articulation: the note ends where the next group starts if the next is slurred to it,
        # else a short bow-change gap before the next note (or the written end before a rest)
        nxt = j + 1
        end = float(max(t_end[k] for k in group))
        if nxt < len(notes) and abs(notes[nxt].onset - max(notes[k].end for k in group)) < 1e-9:
            nxt_slurred = notes[nxt].slurred and not notes[nxt].pizz and notes[nxt].bow == bow
            gap = 0.0 if nxt_slurred else rng.uniform(*cfg.detache_gap_s)
            end = float(t_on[nxt]) - gap
        end = max(end, start + 0.03)
        for k in group:
            n = notes[k]
            assert n.string is not None and n.position is not None and n.finger is not None  # complete()
            dur = end - start
            vibrato = dur >= cfg.vibrato_min_s and n.finger != L.OPEN and not n.pizz and n.harmonic != 1
            played.append(
                PlayedNote(
                    pitch=n.pitch, start=start, end=end, string=n.string, position=n.position,
                    finger=n.finger, bow=None if n.pizz else n.bow, velocity=float(vel[k]),
                    new_stroke=new_stroke, pizz=n.pizz, harmonic=n.harmonic, chord=chord,
                    vibrato_rate=float(vib_rate + rng.normal(0, 0.25)) if vibrato else 0.0,
                    vibrato_depth=float(rng.uniform(*cfg.vibrato_depth_st)) if vibrato else 0.0,
                    vibrato_onset=float(min(0.15, 0.3 * dur)),
                )
            )
        prev_group_end = float(max(t_end[k] for k in group))
        prev_bow = bow
        i = j + 1

    duration = float(max(p.end for p in played) + rng.uniform(*cfg.tail_s))
    perf = Performance(
        name=piece.name, source=piece.source, notes=played, duration=duration, tempo_bpm=float(bpm),
        seed=seed, meta={"lead_in_s": float(lead), "level": float(level)},
    )
    perf.check()
    return perf


def frame_labels(perf: Performance, n_frames: int, fps: int, cfg: Interpretation = DEFAULT) -> np.ndarray:
    """Per-frame codes (T, 4) int8 in order bow, string, finger, position.

    Frame ``t`` carries the note sounding at ``(t + 1) / fps``; in a double stop
    the highest note; pizzicato frames have bow "none"; rests are "none" on every
    head. Gaps shorter than ``cfg.label_bridge_s`` between notes (bow changes)
    keep the previous note's labels: the player is still playing there.
    """
    out = np.tile(L.NONE_ROW, (n_frames, 1))
    times = frame_times(n_frames, fps)
    notes = sorted(perf.notes, key=lambda n: (n.start, n.pitch))
    starts = np.array([n.start for n in notes])
    for _k, n in enumerate(notes):
        later = starts[starts > n.start + 1e-9]
        end = n.end
        if later.size and 0.0 <= later[0] - n.end < cfg.label_bridge_s:
            end = later[0]
        t0 = int(np.searchsorted(times, n.start, side="left"))
        t1 = int(np.searchsorted(times, end, side="left"))
        bow = L.NONE["bow"] if n.pizz or n.bow is None else n.bow
        out[t0:t1] = (bow, n.string, n.finger, n.position)
    return out
