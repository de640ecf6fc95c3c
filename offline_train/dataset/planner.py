"""Fingering and bowing planner: complete a Piece so every note is playable.

A reader gives notes with whatever the source annotated (YTVF: everything;
TNUA: string, position, finger; music21: pitches, slurs, a few bow marks).
:func:`plan` fills every missing string, position, finger and bow direction
and keeps every value the source gave.

Left hand: the hand-frame model
-------------------------------
Position *n* (code ``n - 1``) puts the index finger about *n* diatonic steps
above the open string. The nominal index offsets (semitones above the open
string) are the major-scale degrees of :data:`INDEX_NOMINAL_ST`
(1st: 2, 2nd: 4, 3rd: 5, 4th: 7, 5th: 9, 6th: 11, 7th: 12 …). The index may
sit one semitone lower (a "low 1", e.g. B♭ on the A string in 1st position)
and, where the next degree is a whole tone away, one semitone higher; the
other fingers stand :data:`FINGER_SPANS_ST` semitones above the index
(middle +1/+2, ring +2…+4, pinky +4…+6, the outer values being contractions
and extensions, which cost). A stopped note on string *s* with offset
*o* semitones above the open string is playable as (*s*, *n*, *f*) when some
index placement *b* and span *d* give ``b + d = o``. An open string
(finger 0) is played only at its own pitch, and from any hand position: the
position label of an open note is where the hand is, as in TNUA.

Checked against the annotations (``tests/test_planner.py``): 98.8 % of the
YTVF and 98.0 % of the TNUA notes that are not harmonics have their annotated
(string, position, finger) among :func:`fingering_candidates` of their pitch;
the rest are mostly annotation slips (a finger or string off by one) and a
few stretches wider than the model's.

Fingering is a Viterbi search over the candidates of every note (a double
stop is one step whose candidates are pairs on adjacent strings in one
hand position; a chord no such placement holds is planned as a rolled
chord, note by note). The cost is a weighted sum of features
(:data:`UNARY_FEATURES`, :data:`TRANSITION_FEATURES`, weights in
:class:`FingeringCosts`): higher positions, stretches
away from the hand frame, open strings (more so on long notes, which a
player vibrates), the pinky; shifts (a fixed part plus a part per semitone
of hand travel, cheaper on an open string or across a rest, dearer against
the direction of the melody), string crossings (dearer over two strings),
and finger orders inconsistent with the pitches inside one position.

Bowing
------
Notes are grouped into strokes: a note marked ``slurred`` continues the
previous note's stroke; chord notes share one. Pieces without any slur
marking get slurs from a seeded heuristic (:func:`plan_slurs`): runs of 2–4
short notes inside one beat are slurred with probability ``slur_prob`` in
one of the usual patterns; long notes, notes after rests and repeated
pitches start strokes of their own. Stroke directions come from a
two-state Viterbi: strokes alternate, a retake (two strokes in one
direction) costs, less after a rest; a bar's downbeat prefers a down-bow,
a pickup an up-bow; annotated bow directions are fixed.

Bars come from ``piece.meta``: ``"bar_onsets"`` (list of bar starts in
beats, the pickup bar excluded) or ``"beats_per_bar"`` (quarter notes per
bar) with ``"pickup_beats"`` (length of an incomplete first bar, default 0).
Without either the first stroke prefers a down-bow and no downbeat rule
applies.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from models import labels as L
from models.fingering import (  # the hand-frame model (the module docstring's), shared with the engine
    CONTRACTED,
    EXTENDED,
    INDEX_NOMINAL_ST,
    N_FINGERS,
    N_STRINGS,
    NORMAL,
    OPEN_MIDI,
    stopped_placements,
)
from models.fingering import fingering_candidates as _fingering_candidates

from .score import Note, Piece, PieceError

# ---------------------------------------------------------------- constants ---
HARMONIC_NATURAL, HARMONIC_ARTIFICIAL = 1, 2  # Note.harmonic
# natural harmonic sounding k semitones above the open string → semitones above it where a finger touches
NATURAL_HARMONIC_TOUCH_ST = {12: (12,), 19: (7, 19), 24: (5, 24), 28: (4,), 31: (3,)}
ARTIFICIAL_HARMONIC_ST = 24  # an artificial harmonic sounds two octaves above the stopped note
ARTIFICIAL_TOUCH_ST = 5  # the pinky touches a fourth above the stop
MAX_CHORD_NOTES = 4  # a quadruple stop covers every string
ONSET_TOL_BEATS = 1e-6  # notes whose onsets differ by less form one chord
REST_MIN_BEATS = 1e-6  # a silence at least this long between notes is a rest
DEFAULT_TEMPO_BPM = 100.0  # to judge note length in seconds when the piece gives no tempo
LONG_NOTE_S = 0.6  # notes at least this long are vibrated: open strings avoided
FAST_NOTE_S = 0.25  # a shift out of a note shorter than this is hurried
LEGATO_CAP_S = 1.0  # the crossing cost grows with the time between onsets up to this
BEAT_BEATS = 1.0  # the slur heuristic's beat: a quarter note
SHORT_NOTE_BEATS = 0.5  # notes up to an eighth are candidates for planned slurs
SLUR_MAX_NOTES = 4
LONG_STROKE_BEATS = 2.0  # a stroke this long ends with the bow at its tip or frog: a retake is natural

PLANNED_FIELDS = ("string", "position", "finger", "bow", "slurred")


UNARY_FEATURES = (
    "position",  # position code (0 = 1st): higher positions cost more
    "even_position",  # 1 in the 2nd, 4th, … positions, which players use less than the odd ones
    "index_off",  # semitones the index finger sits off its nominal place (a low or high 1)
    "contraction",  # ring 2 or pinky 4 semitones above the index
    "extension",  # pinky 6 semitones above the index
    "open_string",
    "open_long",  # an open string on a long note (players vibrate long notes)
    "pinky",
    "position_long",  # position code on a long note
    "e_string_long",  # the E string on a long note (its brilliance)
    "string_e", "string_d", "string_g",  # the colour of a string, against the A string
)
TRANSITION_FEATURES = (
    "shift",  # any change of hand position
    "shift_travel",  # semitones of hand travel
    "shift_free",  # a shift next to an open string (the hand is free)
    "shift_rest",  # a shift across a rest
    "shift_fast",  # a shift out of a note shorter than FAST_NOTE_S
    "shift_contrary",  # a shift against the direction of the melody
    "crossing",  # to another string
    "crossing_legato",  # seconds between the onsets of a crossing (up to LEGATO_CAP_S)
    "crossing_skip",  # strings skipped beyond the adjacent one
    "finger_order",  # same string, one position: pitch up, finger down (or the reverse)
    "finger_order_cross",  # the same across strings, by semitones above the nut
    "finger_slide",  # the same finger on a new pitch, same string and position
    "finger_hop",  # the same finger on another semitone of another string
    "substitution",  # a repeated pitch with another finger
)


@dataclass(frozen=True)
class FingeringCosts:
    """Weights of the fingering search: cost = weights · features (lower is preferred).

    One field per name of :data:`UNARY_FEATURES` and :data:`TRANSITION_FEATURES`;
    a negative weight is a preference. The defaults were set by hand and refined
    by a coordinate search on the TNUA annotations of violinists 1, 4 and 7
    (12 pieces each), keeping every shift cost positive (``shift`` plus
    ``shift_free`` or ``shift_rest`` > 0); YTVF is kept apart to measure them
    (``tests/test_planner.py``).
    """

    position: float = 0.35
    even_position: float = 0.25
    index_off: float = 0.35
    contraction: float = 0.7
    extension: float = 1.3
    open_string: float = 0.0
    open_long: float = 2.25
    pinky: float = 0.3
    position_long: float = -0.3
    e_string_long: float = 0.0
    string_e: float = 0.0
    string_d: float = -0.3
    string_g: float = 0.3
    shift: float = 0.9
    shift_travel: float = 0.45
    shift_free: float = -0.275
    shift_rest: float = -0.55
    shift_fast: float = 0.9
    shift_contrary: float = 1.0
    crossing: float = 0.2
    crossing_legato: float = 0.425
    crossing_skip: float = 0.8
    finger_order: float = 3.0
    finger_order_cross: float = 1.0
    finger_slide: float = 0.9
    finger_hop: float = 0.3
    substitution: float = 0.4

    def unary_weights(self) -> np.ndarray:
        """(len(UNARY_FEATURES),) float64."""
        return np.array([getattr(self, n) for n in UNARY_FEATURES], dtype=np.float64)

    def transition_weights(self) -> np.ndarray:
        """(len(TRANSITION_FEATURES),) float64."""
        return np.array([getattr(self, n) for n in TRANSITION_FEATURES], dtype=np.float64)

    @classmethod
    def from_weights(cls, unary: np.ndarray, transition: np.ndarray) -> FingeringCosts:
        """Build from weight vectors in the order of the feature name tuples."""
        if len(unary) != len(UNARY_FEATURES) or len(transition) != len(TRANSITION_FEATURES):
            raise PieceError(
                f"expected {len(UNARY_FEATURES)} unary and {len(TRANSITION_FEATURES)} transition weights, "
                f"got {len(unary)} and {len(transition)}"
            )
        vals = dict(zip(UNARY_FEATURES, (float(v) for v in unary), strict=True))
        vals.update(zip(TRANSITION_FEATURES, (float(v) for v in transition), strict=True))
        return cls(**vals)


@dataclass(frozen=True)
class BowingCosts:
    """Weights of the bow-direction search (lower is preferred)."""

    retake: float = 2.0  # two strokes in a row in one direction
    retake_after_rest: float = 0.3  # … when a rest or a long stroke lies between them
    downbeat_up: float = 1.0  # a stroke starting on a bar's downbeat with an up-bow
    pickup_down: float = 1.0  # a pickup stroke with a down-bow
    first_up: float = 0.5  # the first stroke up (pieces without bar information)


DEFAULT_FINGERING = FingeringCosts()
DEFAULT_BOWING = BowingCosts()

#: *sul* fingerings (:func:`plan`'s ``sul``): the search with one string preferred and higher positions
#: cheaper, so that notes from about an octave above the lower strings' open notes are played on them, as a
#: violinist plays a passage *sul G* for its colour. The annotations rarely go there (YTVF's first eight
#: pieces, planned with the defaults, put 8 notes 7 or more semitones up the G string and 85 up the D; with
#: these, 735 up the G sul G, 1380 up the D sul D, 1779 up the A sul A), so a model trained on them alone
#: hears every such real note on the next string up. The weights move a fifth to a half of the notes onto
#: another string (sul G 19 %, sul D 32 %, sul A 54 % of those pieces' 4957 notes), not all of them. The
#: *sul A* weights push notes off the E string hardest (``string_e`` 2.0; 1.2 moved 31 % and put 1441 up
#: the A), as the real A-string notes from D♭6 up were heard on the E string.
SUL_COSTS: dict[int, FingeringCosts] = {
    L.G: replace(DEFAULT_FINGERING, string_g=-1.5, string_d=-0.3, position=0.2),
    L.D: replace(DEFAULT_FINGERING, string_d=-1.2, string_g=0.3, position=0.2),
    L.A: replace(DEFAULT_FINGERING, string_e=2.0, position=0.2),
}


# ------------------------------------------------------------ candidates ---
def _check_pitch(pitch) -> int:
    if isinstance(pitch, bool) or not isinstance(pitch, (int, np.integer)):
        raise PieceError(f"expected a MIDI pitch as an integer, got {pitch!r}")
    return int(pitch)


_U = {n: i for i, n in enumerate(UNARY_FEATURES)}
_T = {n: i for i, n in enumerate(TRANSITION_FEATURES)}
_STRING_FEATURE = {L.E: _U["string_e"], L.D: _U["string_d"], L.G: _U["string_g"]}


def _base_features(s: int, p: int, f: int, index_off: int, shape: int) -> np.ndarray:
    """Unary features of one placement that do not depend on the note's length."""
    u = np.zeros(len(UNARY_FEATURES))
    u[_U["position"]] = p
    u[_U["even_position"]] = p % 2 == 1
    u[_U["index_off"]] = index_off
    u[_U["contraction"]] = shape == CONTRACTED
    u[_U["extension"]] = shape == EXTENDED
    u[_U["open_string"]] = f == L.OPEN
    u[_U["pinky"]] = f == 4
    if s in _STRING_FEATURE:
        u[_STRING_FEATURE[s]] = 1.0
    return u


@lru_cache(maxsize=256)
def _candidates(pitch: int) -> tuple[np.ndarray, np.ndarray]:
    """Stopped placements of a pitch: (K, 3) int64 (string, position, finger), (K, NU) float64 features.

    Of the index placements and spans that reach the pitch, the one with the
    least strain (index offset + contraction/extension) describes the placement.
    """
    rows, offs, shapes = stopped_placements(pitch)
    feats = [_base_features(int(s), int(p), int(f), int(off), int(shape))
             for (s, p, f), off, shape in zip(rows, offs, shapes, strict=True)]
    return rows, np.array(feats, dtype=np.float64).reshape(-1, len(UNARY_FEATURES))


def fingering_candidates(pitch: int) -> list[tuple[int, int, int]]:
    """Every (string, position, finger) that can play ``pitch`` (MIDI), as §4 codes
    (:func:`models.fingering.fingering_candidates`; a non-integer pitch is a PieceError here)."""
    return _fingering_candidates(_check_pitch(pitch))


def lowest_position_fingering(pitch: int) -> tuple[int, int, int]:
    """The textbook baseline: (string, position, finger) codes for ``pitch`` (MIDI).

    Rule: play in 1st position on the lowest string that reaches the pitch —
    an open string when the pitch is one, else the finger at the nominal place
    (index +2, middle +3/+4, ring +5, pinky +7 semitones above the open string;
    +1 is a low index, +6 a high ring). Above the E string's pinky (B5) go up on
    the E string to the lowest position whose frame holds the pitch, taking the
    lowest-cost finger there. Raises PieceError outside the violin's range.
    """
    pitch = _check_pitch(pitch)
    first_pos = {1: 1, 2: 1, 3: 2, 4: 2, 5: 3, 6: 3, 7: 4}  # semitones above open → 1st-position finger
    for s in range(N_STRINGS - 1, -1, -1):  # G first
        o = pitch - int(OPEN_MIDI[s])
        if o == 0:
            return s, 0, L.OPEN
        if o in first_pos:
            return s, 0, first_pos[o]
    rows, feats = _candidates(pitch)
    cost = feats @ DEFAULT_FINGERING.unary_weights()
    on_e = rows[:, 0] == L.E
    if not on_e.any():
        raise PieceError(
            f"pitch {pitch} is outside the violin's range {L.VIOLIN_LOWEST_MIDI}..{L.VIOLIN_HIGHEST_MIDI}"
        )
    rows, cost = rows[on_e], cost[on_e]
    lowest = rows[:, 1] == rows[:, 1].min()
    k = int(np.flatnonzero(lowest)[np.argmin(cost[lowest])])
    return int(rows[k, 0]), int(rows[k, 1]), int(rows[k, 2])


@lru_cache(maxsize=1024)
def _sounding_candidates(pitch: int, harmonic: int, long_note: bool) -> tuple[np.ndarray, np.ndarray]:
    """Every placement of a sounding pitch, open strings included: (K, 3) int64, (K, NU) float64.

    Harmonics are placed where the hand touches the string: a natural harmonic
    ``k`` semitones above an open string at one of :data:`NATURAL_HARMONIC_TOUCH_ST`
    (ring or pinky); an artificial one (index stops, pinky touches a fourth
    higher, sounding two octaves above the stop) as the pinky note a fourth
    above the stop.
    """
    rows: list[np.ndarray] = []
    feats: list[np.ndarray] = []
    if harmonic == HARMONIC_NATURAL:
        for s in range(N_STRINGS):
            for touch in NATURAL_HARMONIC_TOUCH_ST.get(pitch - int(OPEN_MIDI[s]), ()):
                c, u = _candidates(int(OPEN_MIDI[s]) + touch)
                m = (c[:, 0] == s) & (c[:, 2] >= 3)
                rows.append(c[m])
                feats.append(u[m])
    elif harmonic == HARMONIC_ARTIFICIAL:
        c, u = _candidates(pitch - ARTIFICIAL_HARMONIC_ST + ARTIFICIAL_TOUCH_ST)
        m = c[:, 2] == 4
        rows.append(c[m])
        feats.append(u[m])
    else:
        c, u = _candidates(pitch)
        rows.append(c)
        feats.append(u)
        for s in range(N_STRINGS):
            if pitch == OPEN_MIDI[s]:
                rows.append(np.array([(s, p, L.OPEN) for p in range(L.N_POSITIONS)]))
                feats.append(
                    np.stack([_base_features(s, p, L.OPEN, 0, NORMAL) for p in range(L.N_POSITIONS)])
                )
    if not rows:
        return np.zeros((0, 3), np.int64), np.zeros((0, len(UNARY_FEATURES)))
    cand = np.concatenate(rows).astype(np.int64).reshape(-1, 3)
    feat = np.concatenate(feats).reshape(-1, len(UNARY_FEATURES)).copy()
    if long_note:
        feat[:, _U["open_long"]] = cand[:, 2] == L.OPEN
        feat[:, _U["position_long"]] = cand[:, 1]
        feat[:, _U["e_string_long"]] = cand[:, 0] == L.E
    cand, idx = np.unique(cand, axis=0, return_index=True)
    return cand, feat[idx]


def _note_candidates(note: Note, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Placements of one note with the annotated fields applied: (K, 3) int64, (K, NU) float64.

    Annotated fields filter the candidates; when no candidate agrees with all of
    them, those agreeing with the most are kept, with the annotated values put in.
    A fully annotated note has its annotation as its only candidate.
    """
    given = [(i, v) for i, v in enumerate((note.string, note.position, note.finger)) if v is not None]
    if len(given) == 3:  # fully annotated: that is the fingering, whatever the model says
        return (
            np.array([[note.string, note.position, note.finger]], dtype=np.int64),
            np.zeros((1, len(UNARY_FEATURES))),
        )
    cand, feat = _sounding_candidates(note.pitch, note.harmonic, duration_s >= LONG_NOTE_S)
    if not given or cand.size == 0:
        return cand, feat
    mismatch = np.zeros(len(cand), dtype=int)
    for i, v in given:
        mismatch += cand[:, i] != v
    keep = mismatch == mismatch.min()
    cand, feat = cand[keep].copy(), feat[keep]
    for i, v in given:
        cand[:, i] = v
    cand, idx = np.unique(cand, axis=0, return_index=True)
    return cand, feat[idx]


# ----------------------------------------------------------------- events ---
@dataclass
class _Event:
    """One DP step: a note or a chord (notes sorted by pitch, low to high)."""

    idx: list[int]  # indices into the piece's notes
    onset: float
    end: float
    top_pitch: int
    cands: np.ndarray  # (K, n_notes, 3) int64 (string, position, finger) per chord note
    feats: np.ndarray  # (K, NU) float64 unary features, summed over the chord's notes


def _group_onsets(notes: list[Note]) -> list[list[int]]:
    """Indices of notes grouped by onset, in onset order; each group sorted by pitch (low → high)."""
    order = sorted(range(len(notes)), key=lambda i: (notes[i].onset, notes[i].pitch))
    groups: list[list[int]] = []
    for i in order:
        if groups and abs(notes[i].onset - notes[groups[-1][0]].onset) < ONSET_TOL_BEATS:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _chord_candidates(
    per_note: list[tuple[np.ndarray, np.ndarray]], pitches: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Combine per-note candidates (notes low → high) into playable double/triple stops.

    Playable: the strings are adjacent, rising with pitch (codes falling by 1),
    all stopped notes in one hand position (open strings take that position),
    and stopped fingers ordered like their semitones above the nut (one finger
    may stop two strings at one place: a fifth). Returns (K, n, 3) int64
    (string, position, finger per note) and (K, NU) float64 summed unary
    features; K = 0 when no placement is playable.
    """
    n = len(per_note)
    out_c: list[np.ndarray] = []
    out_u: list[np.ndarray] = []
    for s_low in range(N_STRINGS - 1, n - 2, -1):  # string of the lowest note
        strings = [s_low - k for k in range(n)]
        per = []
        for (cand, u), s in zip(per_note, strings, strict=True):
            m = cand[:, 0] == s
            per.append((cand[m], u[m]))
        if any(len(c) == 0 for c, _ in per):
            continue
        for p in range(L.N_POSITIONS):  # one hand position for all keeps the products small
            sel = []
            for c, u in per:
                m = c[:, 1] == p  # open strings are listed at every hand position
                sel.append((c[m], u[m]))
            if any(len(c) == 0 for c, _ in sel):
                continue
            for combo_idx in np.ndindex(*[len(c) for c, _ in sel]):
                combo = np.stack([sel[k][0][j] for k, j in enumerate(combo_idx)])
                if not _fingers_consistent(combo, pitches):
                    continue
                out_c.append(combo)
                out_u.append(np.sum([sel[k][1][j] for k, j in enumerate(combo_idx)], axis=0))
    if not out_c:
        return np.zeros((0, n, 3), dtype=np.int64), np.zeros((0, len(UNARY_FEATURES)))
    return np.stack(out_c).astype(np.int64), np.stack(out_u)


def _fingers_consistent(combo: np.ndarray, pitches: list[int]) -> bool:
    """Stopped notes of one chord: distinct fingers ordered like their places on the neck."""
    stopped = [
        (p - int(OPEN_MIDI[c[0]]), int(c[2])) for c, p in zip(combo, pitches, strict=True) if c[2] != L.OPEN
    ]
    for a in range(len(stopped)):
        for b in range(a + 1, len(stopped)):
            (oa, fa), (ob, fb) = stopped[a], stopped[b]
            if (fa == fb and oa != ob) or (ob - oa) * (fb - fa) < 0:
                return False
    return True


def double_stop_playable(pitches: list[int]) -> bool:
    """True when the MIDI ``pitches`` (2–4, any order) can sound together on adjacent strings."""
    ps = sorted(_check_pitch(p) for p in pitches)
    if not 2 <= len(ps) <= MAX_CHORD_NOTES:
        return False
    per = []
    for p in ps:
        note = Note(pitch=p, onset=0.0, duration=1.0)
        per.append(_note_candidates(note, 0.0))
    if any(len(c) == 0 for c, _ in per):
        return False
    return len(_chord_candidates(per, ps)[0]) > 0


def _beats_to_s(piece: Piece) -> float:
    return 60.0 / (piece.tempo_bpm or DEFAULT_TEMPO_BPM)


def _events(piece: Piece) -> list[_Event]:
    """DP steps of a piece. A chord that no adjacent-string placement can hold (a
    rolled chord, or two voices on one onset) is planned as an arpeggio, one step
    per note from low to high."""
    notes = piece.notes
    spb = _beats_to_s(piece)
    events = []
    for g in _group_onsets(notes):
        per_note = []
        for i in g:
            n = notes[i]
            c, u = _note_candidates(n, n.duration * spb)
            if len(c) == 0:
                raise PieceError(
                    f"{piece.name}: {n.where or f'note {i}'}: pitch {n.pitch} cannot be played on a violin "
                    f"(range {L.VIOLIN_LOWEST_MIDI}..{L.VIOLIN_HIGHEST_MIDI})"
                )
            per_note.append((c, u))
        cands = np.zeros((0, len(g), 3), dtype=np.int64)
        if 2 <= len(g) <= MAX_CHORD_NOTES:
            cands, feats = _chord_candidates(per_note, [notes[i].pitch for i in g])
        if len(cands):
            steps = [(g, cands, feats)]
        else:
            steps = [([i], c[:, None, :], u) for i, (c, u) in zip(g, per_note, strict=True)]
        for idx, cands, feats in steps:
            events.append(
                _Event(
                    idx=idx, onset=notes[idx[0]].onset, end=max(notes[i].end for i in idx),
                    top_pitch=notes[idx[-1]].pitch, cands=cands, feats=feats,
                )
            )
    return events


# ------------------------------------------------------------- fingering ---
@dataclass
class _StateArrays:
    pos: np.ndarray  # (K,) hand position code
    nominal: np.ndarray  # (K,) index finger nominal semitones above the open string
    s_lo: np.ndarray  # (K,) lowest string code used (E = 0)
    s_hi: np.ndarray  # (K,) highest string code used
    top_s: np.ndarray  # (K,) string of the top note
    top_f: np.ndarray  # (K,) finger of the top note
    top_nut: np.ndarray  # (K,) top note's semitones above the open string
    all_open: np.ndarray  # (K,) bool: every note of the step is an open string


def _state_arrays(ev: _Event) -> _StateArrays:
    c = ev.cands  # (K, n, 3)
    pos = c[:, 0, 1]
    top = c[:, -1, :]
    return _StateArrays(
        pos=pos, nominal=INDEX_NOMINAL_ST[pos], s_lo=c[:, :, 0].min(axis=1), s_hi=c[:, :, 0].max(axis=1),
        top_s=top[:, 0], top_f=top[:, 2], top_nut=ev.top_pitch - OPEN_MIDI[top[:, 0]],
        all_open=(c[:, :, 2] == L.OPEN).all(axis=1),
    )


def _transition_features(
    a: _StateArrays, b: _StateArrays, dpitch: int, rest: bool, ioi_s: float
) -> np.ndarray:
    """(Ka, Kb, NT) float64 features of moving from each state of a step to each of the next.

    ``dpitch``: semitones between the top notes; ``rest``: a rest lies between
    the steps; ``ioi_s``: seconds between their onsets.
    """
    ka, kb = len(a.pos), len(b.pos)
    out = np.zeros((ka, kb, len(TRANSITION_FEATURES)))
    dpos = b.pos[None, :] - a.pos[:, None]
    shifting = dpos != 0
    out[..., _T["shift"]] = shifting
    out[..., _T["shift_travel"]] = shifting * np.abs(b.nominal[None, :] - a.nominal[:, None])
    out[..., _T["shift_free"]] = shifting & (a.all_open[:, None] | b.all_open[None, :])
    out[..., _T["shift_rest"]] = shifting & rest
    out[..., _T["shift_fast"]] = shifting & (ioi_s < FAST_NOTE_S)
    if dpitch != 0:
        out[..., _T["shift_contrary"]] = np.sign(dpos) * np.sign(dpitch) < 0
    # string crossing: distance between the string ranges of the two steps
    gap = np.maximum(0, np.maximum(b.s_lo[None, :] - a.s_hi[:, None], a.s_lo[:, None] - b.s_hi[None, :]))
    crossing = gap >= 1
    out[..., _T["crossing"]] = crossing
    out[..., _T["crossing_legato"]] = crossing * min(ioi_s, LEGATO_CAP_S)
    out[..., _T["crossing_skip"]] = np.maximum(gap - 1, 0)
    # finger logic inside one position, both steps stopped
    stopped = (a.top_f[:, None] != L.OPEN) & (b.top_f[None, :] != L.OPEN) & ~shifting
    same_s = stopped & (a.top_s[:, None] == b.top_s[None, :])
    other_s = stopped & ~same_s
    df = b.top_f[None, :] - a.top_f[:, None]
    dnut = b.top_nut[None, :] - a.top_nut[:, None]
    if dpitch != 0:
        out[..., _T["finger_order"]] = same_s & (np.sign(df) * np.sign(dpitch) < 0)
        out[..., _T["finger_slide"]] = same_s & (df == 0)
    else:
        out[..., _T["substitution"]] = same_s & (df != 0)
    out[..., _T["finger_order_cross"]] = other_s & (np.sign(dnut) * np.sign(df) < 0)
    out[..., _T["finger_hop"]] = other_s & (df == 0) & (dnut != 0)
    return out


def _viterbi(unaries: list[np.ndarray], transitions) -> list[int]:
    """Best path through steps with the given unary costs; ``transitions(k)`` gives (K_{k-1}, K_k)."""
    total = unaries[0].copy()
    back: list[np.ndarray] = []
    for k in range(1, len(unaries)):
        m = total[:, None] + transitions(k)
        arg = np.argmin(m, axis=0)
        total = m[arg, np.arange(m.shape[1])] + unaries[k]
        back.append(arg)
    path = [int(np.argmin(total))]
    for arg in reversed(back):
        path.append(int(arg[path[-1]]))
    return path[::-1]


class _Lattice:
    """The fingering search space of a piece: steps, their candidates and features."""

    def __init__(self, piece: Piece):
        self.events = _events(piece)
        self.states = [_state_arrays(ev) for ev in self.events]
        self.spb = _beats_to_s(piece)

    def transition_features(self, k: int) -> np.ndarray:
        """(K_{k-1}, K_k, NT) features into step k."""
        prev, cur = self.events[k - 1], self.events[k]
        rest = cur.onset - prev.end >= REST_MIN_BEATS
        ioi_s = (cur.onset - prev.onset) * self.spb
        return _transition_features(self.states[k - 1], self.states[k], cur.top_pitch - prev.top_pitch,
                                    rest, ioi_s)

    def decode(self, costs: FingeringCosts, lo: int = 0, hi: int | None = None) -> list[int]:
        """Cheapest candidate index per step of steps lo..hi-1."""
        hi = len(self.events) if hi is None else hi
        wu, wt = costs.unary_weights(), costs.transition_weights()
        unaries = [ev.feats @ wu for ev in self.events[lo:hi]]
        return _viterbi(unaries, lambda k: self.transition_features(lo + k) @ wt)


def _plan_fingering(piece: Piece, costs: FingeringCosts) -> list[tuple[int, int, int]]:
    """(string, position, finger) for every note of ``piece``, in note order."""
    lattice = _Lattice(piece)
    path = lattice.decode(costs)
    out: list[tuple[int, int, int]] = [(0, 0, 0)] * len(piece.notes)
    for ev, k in zip(lattice.events, path, strict=True):
        for j, i in enumerate(ev.idx):
            s, p, f = (int(v) for v in ev.cands[k, j])
            out[i] = (s, p, f)
    return out


# ---------------------------------------------------------------- bowing ---
def _bars(piece: Piece) -> np.ndarray | None:
    """Bar start onsets in beats (pickup bar excluded), or None when the piece gives no meter."""
    meta = piece.meta or {}
    if "bar_onsets" in meta:
        bars = np.asarray(meta["bar_onsets"], dtype=np.float64)
        if bars.ndim != 1:
            raise PieceError(
                f"{piece.name}: meta['bar_onsets'] must be a flat list of beats, got shape {bars.shape}"
            )
        return bars
    if "beats_per_bar" in meta:
        bpb = float(meta["beats_per_bar"])
        pickup = float(meta.get("pickup_beats", 0.0))
        if not bpb > 0 or pickup < 0:
            raise PieceError(
                f"{piece.name}: expected beats_per_bar > 0 and pickup_beats >= 0, got {bpb}, {pickup}"
            )
        end = max((n.end for n in piece.notes), default=0.0)
        return np.arange(pickup, end + bpb, bpb)
    return None


def plan_slurs(piece: Piece, rng: np.random.Generator, slur_prob: float) -> list[bool]:
    """Seeded slur plan for a piece without slur markings: ``slurred`` per note (note order).

    Runs of contiguous short notes (≤ an eighth) inside one beat, without
    repeated pitches, pizzicato, or bow annotations after their first note,
    are slurred with probability ``slur_prob`` as one of: all (2–4 notes),
    pairs, the first two, or the last ones after a separate first. Chord notes
    are slurred with the whole chord. Long notes are never slurred.
    """
    notes = piece.notes
    out = [n.slurred for n in notes]
    groups = _group_onsets(notes)
    eligible = []
    for g in groups:
        ns = [notes[i] for i in g]
        eligible.append(
            all(not n.pizz for n in ns) and max(n.duration for n in ns) <= SHORT_NOTE_BEATS + ONSET_TOL_BEATS
        )
    k = 0
    while k < len(groups):
        if not eligible[k]:
            k += 1
            continue
        beat = np.floor(notes[groups[k][0]].onset / BEAT_BEATS + ONSET_TOL_BEATS)
        run = [k]
        while k + len(run) < len(groups):
            j = k + len(run)
            a, b = groups[j - 1], groups[j]
            na, nb = notes[a[-1]], notes[b[-1]]
            if not eligible[j] or np.floor(nb.onset / BEAT_BEATS + ONSET_TOL_BEATS) != beat:
                break
            if nb.onset - max(notes[i].end for i in a) >= REST_MIN_BEATS or na.pitch == nb.pitch:
                break
            if any(notes[i].bow is not None for i in b):
                break
            run.append(j)
        k += len(run)
        if len(run) < 2 or rng.random() >= slur_prob:
            continue
        for seg in _slur_pattern(len(run), rng):
            for j in seg[1:]:
                for i in groups[run[j]]:
                    out[i] = True
    return out


def _slur_pattern(n: int, rng: np.random.Generator) -> list[list[int]]:
    """Segments (index lists) of a run of n notes to slur: one of the usual patterns."""
    idx = list(range(n))
    if n > SLUR_MAX_NOTES:  # split into runs of at most 4 first
        out = []
        for s in range(0, n, SLUR_MAX_NOTES):
            out.extend([[s + j for j in seg] for seg in _slur_pattern(min(SLUR_MAX_NOTES, n - s), rng)])
        return out
    if n == 2:
        return [idx]
    patterns = [[idx], [idx[:2]], [idx[1:]]]
    if n == 4:
        patterns.append([idx[:2], idx[2:]])
    return patterns[int(rng.integers(len(patterns)))]


def _plan_bows(piece: Piece, slurred: list[bool], costs: BowingCosts) -> list[int | None]:
    """Bow direction per note (note order); None for pizzicato notes."""
    notes = piece.notes
    groups = _group_onsets(notes)
    # strokes: lists of onset groups sharing one bow direction
    strokes: list[list[list[int]]] = []
    stroke_dir: list[int | None] = []  # the first annotated direction of each stroke
    prev_end: float | None = None
    for g in groups:
        bowed = [i for i in g if not notes[i].pizz]
        if not bowed:
            prev_end = None  # a pizzicato breaks the bow
            continue
        head = bowed[-1]  # the top note carries the chord's marking
        given = next((notes[i].bow for i in reversed(bowed) if notes[i].bow is not None), None)
        contiguous = prev_end is not None and notes[head].onset - prev_end < REST_MIN_BEATS
        cont = bool(strokes) and contiguous and slurred[head]
        if cont and given is not None and stroke_dir[-1] is not None and given != stroke_dir[-1]:
            cont = False  # an annotated direction that contradicts the slur wins
        if cont:
            strokes[-1].append(bowed)
            if stroke_dir[-1] is None:
                stroke_dir[-1] = given
        else:
            strokes.append([bowed])
            stroke_dir.append(given)
        prev_end = max(notes[i].end for i in bowed)
    if not strokes:
        return [None] * len(notes)

    bars = _bars(piece)
    unaries: list[np.ndarray] = []
    relaxed: list[bool] = []  # a retake before this stroke is natural (rest or long stroke before)
    last_end, last_len = 0.0, None
    for st, given in zip(strokes, stroke_dir, strict=True):
        first = notes[st[0][0]]
        end = max(notes[i].end for g in st for i in g)
        u = np.zeros(2)  # cost of [UP, DOWN]
        if given is not None:
            u[L.DOWN if given == L.UP else L.UP] = np.inf
        if bars is not None and bars.size:
            if np.min(np.abs(bars - first.onset)) < ONSET_TOL_BEATS:
                u[L.UP] += costs.downbeat_up
            elif first.onset < bars[0] - ONSET_TOL_BEATS:
                u[L.DOWN] += costs.pickup_down
        elif not unaries:
            u[L.UP] += costs.first_up
        relaxed.append(
            last_len is not None
            and (first.onset - last_end >= REST_MIN_BEATS or last_len >= LONG_STROKE_BEATS)
        )
        unaries.append(u)
        last_end, last_len = end, end - first.onset

    def trans(k: int) -> np.ndarray:
        r = costs.retake_after_rest if relaxed[k] else costs.retake
        return np.array([[r, 0.0], [0.0, r]])

    path = _viterbi(unaries, trans)
    out: list[int | None] = [None] * len(notes)
    for st, d in zip(strokes, path, strict=True):
        for g in st:
            for i in g:
                out[i] = notes[i].bow if notes[i].bow is not None else d
    return out


# ------------------------------------------------------------------ plan ---
def _validate(piece: Piece) -> None:
    if not isinstance(piece, Piece):
        raise PieceError(f"expected a Piece, got {type(piece).__name__}")
    ranges = {"string": N_STRINGS, "position": L.N_POSITIONS, "finger": N_FINGERS}
    for i, n in enumerate(piece.notes):
        where = n.where or f"note {i}"
        _check_pitch(n.pitch)
        if not (np.isfinite(n.onset) and np.isfinite(n.duration) and n.duration > 0):
            raise PieceError(f"{piece.name}: {where}: expected a finite onset and a duration > 0 beats, "
                             f"got onset {n.onset}, duration {n.duration}")
        for field_name, hi in ranges.items():
            v = getattr(n, field_name)
            if v is not None and not 0 <= v < hi:
                raise PieceError(f"{piece.name}: {where}: {field_name} code must be in 0..{hi - 1}, got {v}")
        if n.bow is not None and n.bow not in (L.UP, L.DOWN):
            raise PieceError(
                f"{piece.name}: {where}: bow must be UP ({L.UP}) or DOWN ({L.DOWN}), got {n.bow}"
            )


def plan(
    piece: Piece,
    seed: int = 0,
    slur_prob: float = 0.35,
    fingering_costs: FingeringCosts = DEFAULT_FINGERING,
    bowing_costs: BowingCosts = DEFAULT_BOWING,
    sul: int | None = None,
) -> Piece:
    """Return a new Piece whose every note has string, position, finger and (unless pizz) bow.

    Every value the source annotated is kept, except with ``sul`` (a string code in
    :data:`SUL_COSTS`): then the annotated string, position and finger are set aside and the
    fingering is planned anew with that string's costs (``meta["sul"]`` names it), for training
    audio that plays high notes on the lower strings. ``slurred`` is planned (seeded by
    ``seed``, probability ``slur_prob`` per eligible run) only when no note of
    the piece carries a slur marking. ``meta["planned"]`` holds, per field of
    :data:`PLANNED_FIELDS`, the number of notes whose value the planner chose
    (for ``slurred``: notes it slurred). Raises PieceError naming ``note.where``
    when a note cannot be fingered (e.g. a pitch below the G string) or an
    annotated code is outside §4.
    """
    _validate(piece)
    if not 0.0 <= slur_prob <= 1.0:
        raise PieceError(f"slur_prob must be in [0, 1], got {slur_prob}")
    if sul is not None:
        if sul not in SUL_COSTS:
            names = ", ".join(f"{k} = {L.CLASSES['string'][k]}" for k in sorted(SUL_COSTS))
            raise PieceError(f"sul must be one of the string codes {names}, got {sul!r}")
        fingering_costs = SUL_COSTS[sul]
        piece = Piece(name=piece.name, source=piece.source, tempo_bpm=piece.tempo_bpm,
                      notes=[n.copy(string=None, position=None, finger=None) for n in piece.notes],
                      meta={**copy.deepcopy(piece.meta), "sul": L.CLASSES["string"][sul]})
    notes = piece.notes
    fing = _plan_fingering(piece, fingering_costs) if notes else []
    if any(n.slurred for n in notes):
        slurred = [n.slurred for n in notes]
    else:
        slurred = plan_slurs(piece, np.random.default_rng(seed), slur_prob)
    bows = _plan_bows(piece, slurred, bowing_costs)

    planned = dict.fromkeys(PLANNED_FIELDS, 0)
    new_notes = []
    for n, (s, p, f), sl, b in zip(notes, fing, slurred, bows, strict=True):
        changes = {}
        for name, v in (("string", s), ("position", p), ("finger", f)):
            if getattr(n, name) is None:
                changes[name] = v
                planned[name] += 1
        if n.bow is None and b is not None:
            changes["bow"] = b
            planned["bow"] += 1
        if sl and not n.slurred:
            changes["slurred"] = True
            planned["slurred"] += 1
        new_notes.append(n.copy(**changes))
    meta = copy.deepcopy(piece.meta)
    meta["planned"] = planned
    return Piece(name=piece.name, source=piece.source, notes=new_notes, tempo_bpm=piece.tempo_bpm, meta=meta)


def fingering_agreement(planned: Piece, reference: Piece) -> dict[str, float]:
    """Note-level agreement of ``planned`` with ``reference`` (same notes, same order).

    Returns the fraction of notes whose string, position, finger, and all three,
    equal the reference's, over the notes where the reference gives all three;
    plus ``"n"``, the number of such notes.
    """
    if len(planned.notes) != len(reference.notes):
        raise PieceError(
            f"{reference.name}: expected the same notes, got {len(planned.notes)} and {len(reference.notes)}"
        )
    hits = np.zeros(4)
    n = 0
    for a, b in zip(planned.notes, reference.notes, strict=True):
        if b.string is None or b.position is None or b.finger is None:
            continue
        n += 1
        eq = (a.string == b.string, a.position == b.position, a.finger == b.finger)
        hits += (*eq, all(eq))
    frac = hits / max(n, 1)
    return {"string": frac[0], "position": frac[1], "finger": frac[2], "all": frac[3], "n": n}
