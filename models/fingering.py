"""Where a pitch can be played: the left hand's frame on the fingerboard (numpy only).

Shared by the offline planner (which chooses among these placements for a score) and the engine's
fingering decoder (which chooses among them for the pitch it hears, DESIGN.md §8b), so that both
know the same violin.

Position *n* (code ``n - 1``) puts the index finger about *n* diatonic steps above the open string:
the major-scale degrees of :data:`INDEX_NOMINAL_ST` (1st: 2, 2nd: 4, 3rd: 5, 4th: 7 … semitones).
The index may sit one semitone lower (a "low 1") and, where the next degree is a whole tone away,
one semitone higher; the other fingers stand :data:`FINGER_SPANS_ST` semitones above the index
(middle +1/+2, ring +2…+4, pinky +4…+6; the outer values are contractions and extensions). A stopped
note on string *s*, *o* semitones above the open string, is playable as (*s*, *n*, *f*) when some
index placement *b* and span *d* give ``b + d = o``. An open string (finger 0) plays only its own
pitch, from any hand position.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from . import labels as L

N_STRINGS = 4
N_FINGERS = 5  # open, index, middle, ring, pinky
OPEN_MIDI = np.array([L.OPEN_STRING_MIDI[s] for s in range(N_STRINGS)])  # by string code E, A, D, G

# index finger in positions 1st..12th, semitones above the open string (major-scale degrees)
INDEX_NOMINAL_ST = np.array([2, 4, 5, 7, 9, 11, 12, 14, 16, 17, 19, 21])
_NEXT_DEGREE_ST = 23  # the degree after the 12th position's
# lowest / highest index placement per position: one semitone low, one high where a whole tone follows
INDEX_LOW_ST = INDEX_NOMINAL_ST - 1
INDEX_HIGH_ST = INDEX_NOMINAL_ST + (np.diff(np.append(INDEX_NOMINAL_ST, _NEXT_DEGREE_ST)) == 2)
# semitones from the index finger to finger f (1..4) → kind of hand shape: 0 normal, 1 contracted, 2 extended
FINGER_SPANS_ST: dict[int, dict[int, int]] = {
    1: {0: 0},
    2: {1: 0, 2: 0},
    3: {2: 1, 3: 0, 4: 0},
    4: {4: 1, 5: 0, 6: 2},
}
NORMAL, CONTRACTED, EXTENDED = 0, 1, 2


def check_pitch(pitch) -> int:
    if isinstance(pitch, bool) or not isinstance(pitch, (int, np.integer)):
        raise ValueError(f"expected a MIDI pitch as an integer, got {pitch!r}")
    return int(pitch)


@lru_cache(maxsize=256)
def stopped_placements(pitch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every stopped (string, position, finger) that plays ``pitch``: rows (K, 3) int64 as §4 codes,
    the index finger's offset from its nominal place (K,) and the hand shape (K,), of the placement of
    least strain (offset + contraction/extension) among those that reach the pitch."""
    rows: list[tuple[int, int, int]] = []
    offs: list[int] = []
    shapes: list[int] = []
    for s in range(N_STRINGS):
        o = pitch - int(OPEN_MIDI[s])
        if o < 1:
            continue
        for p in range(L.N_POSITIONS):
            for f, spans in FINGER_SPANS_ST.items():
                best: tuple[int, int, int] | None = None  # (strain, index offset, shape)
                for d, shape in spans.items():
                    b = o - d
                    if INDEX_LOW_ST[p] <= b <= INDEX_HIGH_ST[p]:
                        off = abs(b - int(INDEX_NOMINAL_ST[p]))
                        cand = (off + (shape != NORMAL), off, shape)
                        best = cand if best is None or cand < best else best
                if best is not None:
                    rows.append((s, p, f))
                    offs.append(best[1])
                    shapes.append(best[2])
    return (np.array(rows, dtype=np.int64).reshape(-1, 3), np.array(offs, dtype=np.int64),
            np.array(shapes, dtype=np.int64))


def fingering_candidates(pitch: int) -> list[tuple[int, int, int]]:
    """Every (string, position, finger) that can play ``pitch`` (MIDI), as §4 codes.

    An open string (finger 0) is listed once per hand position (0..11) when ``pitch`` is exactly that
    open string. Sorted by string, position, finger; empty outside the violin (below open G or above
    the top of the E string).
    """
    pitch = check_pitch(pitch)
    stopped, _, _ = stopped_placements(pitch)
    out: list[tuple[int, int, int]] = [(int(s), int(p), int(f)) for s, p, f in stopped]
    for s in range(N_STRINGS):
        if pitch == OPEN_MIDI[s]:
            out.extend((s, p, L.OPEN) for p in range(L.N_POSITIONS))
    return sorted(out)


@lru_cache(maxsize=1)
def _pitches_table() -> dict[tuple[int, int, int], frozenset[int]]:
    table: dict[tuple[int, int, int], set[int]] = {}
    for pitch in range(L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI + 1):
        for c in fingering_candidates(pitch):
            table.setdefault(c, set()).add(pitch)
    return {k: frozenset(v) for k, v in table.items()}


def pitches_of(string: int, position: int, finger: int) -> frozenset[int]:
    """The MIDI pitches the placement (string, position, finger) can sound (empty for none or unplayable)."""
    return _pitches_table().get((int(string), int(position), int(finger)), frozenset())
