"""Time signals for the procedural violinist: the note table, keyframed transitions, slow noise.

Every planned quantity (hand position, string level, finger pressure, bow lift …)
is a piecewise-constant value that changes through smooth minimum-jerk
transitions that *end* at given instants (a finger is down when its note
starts, a shift arrives on the new note). :func:`keyframes` evaluates such a
signal at any times, exactly and vectorised. Times are seconds, from the start
of the audio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from offline_train.dataset.score import Performance, PieceError

CHORD_ONSET_TOL_S = 1e-4  # s: notes of one chord id starting this close form one event
MIN_TRANSITION_S = 1e-3  # s: shortest transition a keyframe may ask for


class ViolinistError(ValueError):
    """A Performance or argument the procedural violinist cannot play; the message says why."""


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk step 0 → 1 for u in [0, 1] (clipped outside): zero speed and acceleration at both ends."""
    x = np.clip(u, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def keyframes(
    t: np.ndarray, key_times: np.ndarray, values: np.ndarray, durations: np.ndarray,
    initial: np.ndarray | float,
) -> np.ndarray:
    """A piecewise-constant signal with smooth transitions, evaluated at times ``t``.

    t: (N,) s. key_times: (K,) s, non-decreasing: transition k *ends* there.
    values: (K,) or (K, C): the value reached at key k. durations: (K,) s, length
    of transition k (it runs over [key_time − duration, key_time], min-jerk).
    initial: () or (C,), the value before the first key. Overlapping
    transitions add up, so the result is always continuous and smooth. Returns
    (N,) or (N, C) float64.
    """
    kt = np.asarray(key_times, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    init = np.asarray(initial, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    scalar = vals.ndim == 1
    if scalar:
        vals = vals[:, None]
        init = init.reshape(1)
    if kt.size == 0:
        out = np.broadcast_to(init, (tt.size, init.size)).copy()
        return out[:, 0] if scalar else out
    if np.any(np.diff(kt) < 0):
        raise ViolinistError("keyframe times must be non-decreasing")
    dur = np.maximum(np.asarray(durations, dtype=np.float64), MIN_TRANSITION_S)
    steps = np.diff(np.vstack([init[None, :], vals]), axis=0)  # (K, C) change of each transition
    csum = np.vstack([np.zeros((1, vals.shape[1])), np.cumsum(steps, axis=0)])  # (K+1, C)
    n_done = np.searchsorted(kt, tt, side="right")  # transitions complete at t
    out = init[None, :] + csum[n_done]
    # transitions still running at t: those with key time in (t, t + max duration]
    starts = kt - dur
    depth = int(np.max(np.searchsorted(kt, kt + dur.max(), side="right") - np.arange(kt.size)))
    for j in range(depth + 1):
        k = n_done + j
        ok = k < kt.size
        kk = np.where(ok, k, 0)
        u = (tt - starts[kk]) / dur[kk]
        w = np.where(ok, min_jerk(u), 0.0)
        out += w[:, None] * steps[kk]
    return out[:, 0] if scalar else out


def smooth_noise(t: np.ndarray, rng: np.random.Generator, f_lo: float, f_hi: float, n: int = 5) -> np.ndarray:
    """Smooth zero-mean noise ≈ unit RMS: a sum of ``n`` sinusoids with random frequencies in [f_lo, f_hi] Hz.

    t: (N,) s → (N,) float64. Deterministic for a given generator state.
    """
    f = rng.uniform(f_lo, f_hi, n)
    ph = rng.uniform(0.0, 2.0 * np.pi, n)
    a = rng.uniform(0.5, 1.0, n)
    a *= np.sqrt(2.0 / np.sum(a * a))
    phase = 2.0 * np.pi * np.asarray(t)[:, None] * f[None, :] + ph[None, :]
    return np.sum(a[None, :] * np.sin(phase), axis=1)


@dataclass
class NoteTable:
    """The notes of a Performance as arrays (length N, sorted by start); codes as in models.labels.

    ``event``: index of the note's event — the notes of one double stop share an
    event, every other note is its own. ``n_events`` events, sorted by start.
    """

    start: np.ndarray  # (N,) s
    end: np.ndarray  # (N,) s
    pitch: np.ndarray  # (N,) MIDI
    string: np.ndarray  # (N,) 0..3 (E, A, D, G)
    position: np.ndarray  # (N,) 0..11
    finger: np.ndarray  # (N,) 0..4
    bow: np.ndarray  # (N,) 0 up, 1 down, -1 pizzicato
    velocity: np.ndarray  # (N,) 0..1
    new_stroke: np.ndarray  # (N,) bool
    pizz: np.ndarray  # (N,) bool
    harmonic: np.ndarray  # (N,) 0 none, 1 natural, 2 artificial
    vib_rate: np.ndarray  # (N,) Hz
    vib_depth: np.ndarray  # (N,) semitones
    vib_onset: np.ndarray  # (N,) s
    event: np.ndarray  # (N,) int
    n_events: int

    @property
    def n(self) -> int:
        return int(self.start.size)

    def event_first(self) -> np.ndarray:
        """(n_events,) index of the first note of each event."""
        first = np.full(self.n_events, -1, dtype=np.int64)
        for i in range(self.n - 1, -1, -1):
            first[self.event[i]] = i
        return first

    def event_mean(self, values: np.ndarray) -> np.ndarray:
        """(n_events,) mean of a per-note quantity over each event's notes."""
        s = np.bincount(self.event, weights=np.asarray(values, dtype=np.float64), minlength=self.n_events)
        c = np.bincount(self.event, minlength=self.n_events)
        return s / np.maximum(c, 1)


def note_table(perf: Performance) -> NoteTable:
    """Validate a Performance and lay its notes out as arrays.

    Raises :class:`ViolinistError` (naming the performance and note) for codes out
    of range, times running backwards, or a bowed note without a direction.
    """
    try:
        perf.check()
    except PieceError as e:
        raise ViolinistError(str(e)) from e
    notes = sorted(perf.notes, key=lambda n: (n.start, n.string))
    for i, n in enumerate(notes):
        if not (np.isfinite(n.start) and np.isfinite(n.end)):
            raise ViolinistError(f"{perf.name}: played note {i} has non-finite times {n.start}, {n.end}")
        if n.vibrato_rate < 0 or n.vibrato_depth < 0 or n.vibrato_onset < 0:
            raise ViolinistError(f"{perf.name}: played note {i} has negative vibrato parameters: {n}")
        if not 0.0 <= n.velocity <= 1.5:
            raise ViolinistError(f"{perf.name}: played note {i} has velocity {n.velocity}, expected 0..1")
    N = len(notes)
    f = np.array
    tab = NoteTable(
        start=f([n.start for n in notes], dtype=np.float64).reshape(N),
        end=f([n.end for n in notes], dtype=np.float64).reshape(N),
        pitch=f([n.pitch for n in notes], dtype=np.int64).reshape(N),
        string=f([n.string for n in notes], dtype=np.int64).reshape(N),
        position=f([n.position for n in notes], dtype=np.int64).reshape(N),
        finger=f([n.finger for n in notes], dtype=np.int64).reshape(N),
        bow=f([-1 if (n.pizz or n.bow is None) else int(n.bow) for n in notes], dtype=np.int64).reshape(N),
        velocity=np.clip(f([n.velocity for n in notes], dtype=np.float64).reshape(N), 0.0, 1.0),
        new_stroke=f([bool(n.new_stroke) for n in notes], dtype=bool).reshape(N),
        pizz=f([bool(n.pizz) for n in notes], dtype=bool).reshape(N),
        harmonic=f([n.harmonic for n in notes], dtype=np.int64).reshape(N),
        vib_rate=f([n.vibrato_rate for n in notes], dtype=np.float64).reshape(N),
        vib_depth=f([n.vibrato_depth for n in notes], dtype=np.float64).reshape(N),
        vib_onset=f([n.vibrato_onset for n in notes], dtype=np.float64).reshape(N),
        event=np.zeros(N, dtype=np.int64),
        n_events=0,
    )
    chords = f([n.chord for n in notes], dtype=np.int64).reshape(N)
    ev = -1
    for i in range(N):
        same = (i > 0 and chords[i] > 0 and chords[i] == chords[i - 1]
                and abs(tab.start[i] - tab.start[i - 1]) < CHORD_ONSET_TOL_S)
        if not same:
            ev += 1
        tab.event[i] = ev
    tab.n_events = ev + 1
    return tab
