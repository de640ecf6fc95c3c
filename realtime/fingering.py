"""Fingering that sounds the note: string, position and finger decoded jointly (DESIGN.md §8b).

For the pitch that sounds there are only a few playable (string, position, finger) placements
(:mod:`models.fingering`: an open string, or a stopped note on the strings that reach it, in a
position or two each). The decoder chooses among them, frame by frame and causally, the way a
violinist or a fingering HMM would:

- **what the network hears**: the log posteriors of the placement's string, position and finger
  (the bowing/fingering network's, which carry the timbre cue for the string and the hand's place);
- **what the hand costs**: a small prior against high positions and strained hand shapes, and for a
  change from the previous placement a cost per hand shift (plus per semitone of travel) and per
  string crossed — an online max-product (Viterbi) recursion over the placements of successive notes;
- **hysteresis**: the heard note changes only when the pitch leaves it by more than half a semitone
  plus :attr:`DecoderConfig.note_hysteresis_st` (vibrato does not change the note) and stays on the new
  note for :attr:`DecoderConfig.min_note_s` (a glide's passing pitches and an attack's scratch are not
  notes: each would force a string that can play it), or :attr:`DecoderConfig.harmonic_min_note_s` for a
  leap of an octave, a twelfth or two octaves (where a tracker locks on a harmonic for a moment); within
  a note another placement takes over only when its score is :attr:`DecoderConfig.hysteresis` better;
- **harmonic relatives** (when :attr:`DecoderConfig.harmonic_cost` is finite): a tracker in a reverberant
  room, or on a strong second harmonic, hears a note an octave, a twelfth or two octaves below what
  sounds, or an octave above; the placements of those notes are candidates too, at that extra cost, so
  that where the network clearly hears another register it is believed. A frame the tracker is sure of
  (:attr:`DecoderConfig.harmonic_sure_confidence`) makes them dearer still
  (:attr:`DecoderConfig.harmonic_sure_extra`): on real violin the tracker's sure notes are mostly right,
  and its octave slips in reverberant tails come with a lower confidence — except a note entered by a
  harmonic leap straight from the note before, which is what a slip sounds like: its relatives keep
  their plain cost however sure the tracker is (a real B5 on the D string whose tail the tracker hears
  an octave up stays on the D string).

So the emitted fingering always plays the heard note (or, with harmonic relatives, one of those), and
it changes with the notes, not with every flicker of the posteriors. A pitch is *heard* when the
tracker is confident and the pitch lies on the violin (open G to the top of the E string, and up to a
semitone below the open G, heard as the open G: mains hum, room tone and most noise are not heard).
Where none is heard:

- *silence* (the network's "none" for the string is the likeliest): "none" on every head, after the
  last note's fingering is held for :attr:`DecoderConfig.release_s` (a bow change's gap is no rest);
- *playing but unheard* (an attack before the tracker locks, a noisy bow change): the last decoded
  fingering is held for :attr:`DecoderConfig.hold_s`, then the network's own answer per head (string and
  position from the averaged posteriors, :attr:`DecoderConfig.smoothing_s`, the string among the four
  played; the finger from the frame's own);
- *a double stop*: the tracker hears one pitch (usually the upper or louder note), and the
  decoder places that one.

A frame's recursion is one compiled pass (:func:`_viterbi_step`, numba); `syncviolin bench` prints
the decoder's cost a frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from models import fingering as FG
from models import labels as L
from models.modelfile import FINGERING_DIM, FINGERING_HEADS

#: a pitch from here (MIDI; F#3 − 40 cents, 181 Hz, above the 180 Hz of 60 Hz mains' third harmonic) up to
#: the open G is heard as the open G, the only placement within a semitone of it: a violin tuned low (at
#: baroque pitch, or with a slack G string) plays its open G there
LOW_G_FROM = L.VIOLIN_LOWEST_MIDI - 1.4
#: leaps a pitch tracker makes when it locks on a harmonic or a subharmonic (2nd, 3rd, 4th): octave, twelfth,
#: two octaves, in semitones
HARMONIC_LEAPS = frozenset((12, 19, 24))
#: the heads whose posteriors smoothing_s averages: where the hand is changes slowly, the finger each note
SMOOTHED_HEADS = ("string", "position")
#: transition matrices kept, one per (previous note, note) pair (each at most ~60 × 60 float64)
TRANSITION_CACHE = 256
N_STATES = FG.N_STRINGS * L.N_POSITIONS * FG.N_FINGERS  # every (string, position, finger)
_OFFSET = {h: sum(L.N_CLASSES[g] for g in FINGERING_HEADS[:i]) for i, h in enumerate(FINGERING_HEADS)}


def state_index(string: int, position: int, finger: int) -> int:
    return (string * L.N_POSITIONS + position) * FG.N_FINGERS + finger


_S = np.repeat(np.arange(FG.N_STRINGS), L.N_POSITIONS * FG.N_FINGERS)
_P = np.tile(np.repeat(np.arange(L.N_POSITIONS), FG.N_FINGERS), FG.N_STRINGS)
_F = np.tile(np.arange(FG.N_FINGERS), FG.N_STRINGS * L.N_POSITIONS)
_HAND_ST = FG.INDEX_NOMINAL_ST[_P].astype(np.float64)  # where the hand is, semitones above the nut


def _codes(state: int) -> tuple[int, int, int]:
    """A placement's (string, position, finger) codes."""
    return int(_S[state]), int(_P[state]), int(_F[state])


_NO_FRAME = np.zeros(0)  # no previous frame of placements …
_NO_TRANS = np.zeros((0, 0))  # … and so no transitions


@dataclass(frozen=True)
class DecoderConfig:
    """The decoder's costs (in nats, against log posteriors) and timings.

    The defaults were chosen on validation data: the validation takes of ``make data`` (their first 2
    minutes each, ``offline_train.evaluation.decoder_tuning``, the shipped default model) for string,
    position and finger accuracy with each head's code changes at most 1.25 × the labels', and among those
    the real phrases' fingering–pitch consistency (the Coler2011 phrases, validation only; README,
    *Hearing a real violin*).
    """

    shift: float = 6.0  # a change of hand position
    shift_per_st: float = 0.25  # and per semitone the hand travels
    crossing: float = 1.0  # per string crossed
    hysteresis: float = 1.5  # how much better another placement of the same note must score to take over
    note_hysteresis_st: float = 0.2  # the heard note changes beyond ±(0.5 + this) semitones of it
    hold_s: float = 0.15  # playing but no pitch heard: the last fingering is held this long
    release_s: float = 0.3  # silence after a note: its fingering is held this long before "none"
    min_note_s: float = 0.05  # a new pitch replaces the heard note once heard this long (0: at once)
    harmonic_min_note_s: float = 0.05  # … this long when it lies an octave, a twelfth or two octaves away
    harmonic_cost: float = 2.0  # placements of notes a tracker hears as this one cost this (inf: none)
    harmonic_sure_confidence: float = 0.97  # … and from this tracker confidence on (1: never) …
    harmonic_sure_extra: float = 2.0  # … this much more a frame: a sure tracker seldom hears a relative
    smoothing_s: float = 0.4  # string and position posteriors averaged over about this long (0: the frame's)
    min_confidence: float = 0.5  # a frame's pitch counts as heard from this tracker confidence on
    position_cost: float = 0.05  # per position above the first (the prior when the network is unsure)
    strain_cost: float = 0.5  # per semitone the index sits off its place, and for a contracted/extended hand
    posterior_floor: float = 1e-4  # log posteriors are floored here: one head cannot veto a placement
    a4_hz: float = 440.0

    def __post_init__(self) -> None:
        for name in ("shift", "shift_per_st", "crossing", "hysteresis", "note_hysteresis_st", "hold_s",
                     "release_s", "min_note_s", "harmonic_min_note_s", "smoothing_s", "position_cost",
                     "strain_cost"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"decoder {name} must be a finite number >= 0, got {v!r}")
        if math.isnan(self.harmonic_cost) or self.harmonic_cost < 0:
            raise ValueError(f"decoder harmonic_cost must be a number >= 0 (inf: off), "
                             f"got {self.harmonic_cost!r}")
        for name in ("min_confidence", "harmonic_sure_confidence"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"decoder {name} must be in [0, 1], got {getattr(self, name)!r}")
        if not (math.isfinite(self.harmonic_sure_extra) and self.harmonic_sure_extra >= 0):
            raise ValueError(f"decoder harmonic_sure_extra must be a finite number >= 0, "
                             f"got {self.harmonic_sure_extra!r}")
        if not 0 < self.posterior_floor < 1:
            raise ValueError(f"decoder posterior_floor must be in (0, 1), got {self.posterior_floor!r}")
        if not 380.0 <= self.a4_hz <= 480.0:
            raise ValueError(f"the tuning a4_hz must be within 380–480 Hz, got {self.a4_hz!r}")


def _candidates(pitch: int, cfg: DecoderConfig) -> tuple[np.ndarray, np.ndarray]:
    """State indices that play ``pitch`` and their prior costs."""
    rows, offs, shapes = FG.stopped_placements(pitch)
    idx = [state_index(int(s), int(p), int(f)) for s, p, f in rows]
    cost = [cfg.position_cost * int(p) + cfg.strain_cost * (int(o) + (int(sh) != FG.NORMAL))
            for (_, p, _), o, sh in zip(rows, offs, shapes, strict=True)]
    for s in range(FG.N_STRINGS):
        if pitch == FG.OPEN_MIDI[s]:
            for p in range(L.N_POSITIONS):
                idx.append(state_index(s, p, L.OPEN))
                cost.append(cfg.position_cost * p)
    return np.array(idx, dtype=np.int64), np.array(cost, dtype=np.float64)


_POST = (numba.float32[:], numba.float64[:])  # a head's posteriors: as the network gives them, or averaged
_CODES, _VEC = numba.int64[::1], numba.float64[::1]
_STEP_SIGNATURES = [numba.int64(ps, pp, pf, numba.float64, _CODES, _CODES, _CODES, _VEC, _VEC,
                                numba.float64[:, ::1], _VEC)
                    for ps in _POST for pp in _POST for pf in _POST]


@numba.njit([numba.void(numba.float64[::1], x, numba.float64) for x in (numba.float32[:], numba.float64[:])],
            cache=True, nogil=True)
def _ema(avg, x, keep):  # pragma: no cover - compiled
    """``avg`` ← keep·avg + (1 − keep)·x, in place (one frame of the posteriors' moving average)."""
    for c in range(avg.shape[0]):
        avg[c] = keep * avg[c] + (1.0 - keep) * x[c]


@numba.njit(cache=True, nogil=True)
def _floored_logs(post, floor, out, at):  # pragma: no cover - compiled
    for c in range(post.shape[0]):
        out[at + c] = max(math.log(max(float(post[c]), 1e-30)), floor)


@numba.njit(_STEP_SIGNATURES, cache=True, nogil=True)
def _viterbi_step(post_s, post_p, post_f, floor, s, p, f, prior, prev, trans, out):  # pragma: no cover
    """One frame of the max-product recursion over a note's placements (``s``, ``p``, ``f``: their codes):
    ``out[j]`` = the floored log posteriors of placement ``j`` − its ``prior`` + max over the previous
    frame's placements of ``prev[i] − trans[i, j]`` (no previous frame: ``prev`` empty), less the best;
    returns the best ``j``."""
    at_p, at_f = post_s.shape[0], post_s.shape[0] + post_p.shape[0]
    logs = np.empty(at_f + post_f.shape[0])
    _floored_logs(post_s, floor, logs, 0)
    _floored_logs(post_p, floor, logs, at_p)
    _floored_logs(post_f, floor, logs, at_f)
    best, top = 0, -math.inf
    for j in range(s.shape[0]):
        v = logs[s[j]] + logs[at_p + p[j]] + logs[at_f + f[j]] - prior[j]
        if prev.shape[0]:
            m = -math.inf
            for i in range(prev.shape[0]):
                w = prev[i] - trans[i, j]
                if w > m:
                    m = w
            v += m
        out[j] = v
        if v > top:
            best, top = j, v
    for j in range(s.shape[0]):
        out[j] -= top
    return best


#: the pitches a tracker that locks on a harmonic or a subharmonic hears instead of the note, as
#: (note − heard) semitones: it heard the 2nd, 3rd or 4th subharmonic, or the 2nd harmonic
RELATIVES = (12, 19, 24, -12)


def _with_relatives(pitch: int, base: dict, cost: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidates of ``pitch`` and, at ``cost`` more (none when inf), those of the notes a tracker hears
    as ``pitch`` (:data:`RELATIVES`); a state twice, at its lower cost. Returns the states, their prior
    costs and which of them are a relative's."""
    states, prior = base[pitch]
    if not math.isfinite(cost):
        return states, prior, np.zeros(len(states), bool)
    best: dict[int, tuple[float, bool]] = {}
    for q, extra in [(pitch, 0.0)] + [(pitch + d, cost) for d in RELATIVES]:
        if q in base:
            for st, c in zip(*base[q], strict=True):
                st, c = int(st), float(c) + extra
                if c < best.get(st, (math.inf, False))[0]:
                    best[st] = (c, q != pitch)
    return (np.array(list(best), np.int64), np.array([c for c, _ in best.values()], np.float64),
            np.array([r for _, r in best.values()], bool))


class FingeringDecoder:
    """Per frame: the heard pitch and the network's posteriors → the (string, position, finger) played.

    :meth:`push` takes the frame's f0 (Hz, 0 when unvoiced), the tracker's confidence and the
    network's posteriors per head, and returns the codes and the ``fingering`` row the step graph's
    motion network plays (:func:`models.modelfile.fingering_of` layout).
    """

    def __init__(self, fps: float, config: DecoderConfig | None = None) -> None:
        self.cfg = config or DecoderConfig()
        self.hold_frames = int(round(self.cfg.hold_s * fps))
        self.release_frames = int(round(self.cfg.release_s * fps))
        self.min_note_frames = max(1, int(round(self.cfg.min_note_s * fps)))
        self.harmonic_min_note_frames = max(1, int(round(self.cfg.harmonic_min_note_s * fps)))
        # an exponential moving average of the posteriors, time constant smoothing_s (keep: the old share)
        self._keep = math.exp(-1.0 / (self.cfg.smoothing_s * fps)) if self.cfg.smoothing_s > 0 else 0.0
        pitches = range(L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI + 1)
        base = {p: _candidates(p, self.cfg) for p in pitches}
        # per note: the candidate states, their prior costs, those costs on a frame the tracker is sure of,
        # the states' string, position and finger codes, and where each state stands among them
        self._cands = {}
        for p in pitches:
            states, prior, relative = _with_relatives(p, base, self.cfg.harmonic_cost)
            self._cands[p] = (states, prior, prior + self.cfg.harmonic_sure_extra * relative,
                              _S[states], _P[states], _F[states], {int(st): j for j, st in enumerate(states)})
        self._log_floor = math.log(self.cfg.posterior_floor)
        self.reset()

    def reset(self) -> None:
        self.note: int | None = None  # the heard note (MIDI)
        self._pending: int | None = None  # a new pitch heard for fewer than min_note_frames …
        self._pending_n = 0  # … this many frames so far
        self._leapt = False  # the note was entered by a harmonic leap straight from the one before
        self.chosen: int | None = None  # the state emitted last while a note was heard …
        self._chosen_for: int | None = None  # … for this note
        self._avg: dict[str, np.ndarray] | None = None  # the averaged posteriors (smoothing_s > 0)
        self._prev: np.ndarray | None = None  # the previous note frame's candidate states …
        self._delta: np.ndarray | None = None  # … and their scores
        self._prev_note = -1  # … and their note
        self._trans_cache: dict[tuple[int, int], np.ndarray] = {}
        self._unheard = 0
        self.decoded = 0  # frames placed among the heard note's fingerings
        self.held = 0  # frames that kept the last fingering through a gap in the pitch or a passing pitch
        self.fallback = 0  # frames answered by the network's own codes (playing, no pitch for long)

    # ------------------------------------------------------------------ per frame
    def push(self, f0_hz: float, confidence: float,
             posteriors: dict[str, np.ndarray]) -> tuple[int, int, int]:
        """One frame → its (string, position, finger) codes (§4; "none" codes in silence)."""
        ps, raw = posteriors["string"], posteriors
        if self._keep:
            if self._avg is None:
                self._avg = {h: np.array(posteriors[h], np.float64) for h in SMOOTHED_HEADS}
            else:
                for h, a in self._avg.items():
                    _ema(a, posteriors[h], self._keep)
            posteriors = {**posteriors, **self._avg}
        note = self._heard_note(f0_hz, confidence)
        if note is None:
            self._unheard += 1
            silent = int(np.argmax(ps)) == L.NONE["string"]
            limit = self.release_frames if silent else self.hold_frames
            if self.chosen is not None and self._unheard <= limit:
                self.held += 1
                return _codes(self.chosen)
            if silent:
                self.note, self.chosen = None, None
                return L.NONE["string"], L.NONE["position"], L.NONE["finger"]
            # the network's own answer, string and position from the averaged posteriors the placements are
            # scored on (where the hand is changes slowly), the string among those played ("none" is last)
            self.fallback += 1
            self.chosen = None
            return (int(np.argmax(posteriors["string"][:L.NONE["string"]])),
                    int(np.argmax(posteriors["position"])), int(np.argmax(raw["finger"])))
        self._unheard = 0
        if self._pending is not None and self.chosen is not None:  # a passing pitch: the note's fingering
            self.held += 1
            return _codes(self.chosen)
        self.decoded += 1
        # a note leapt into by an octave, twelfth or two octaves is what a tracker's slip sounds like: however
        # sure the tracker is of it, its relatives keep their plain cost
        sure = confidence >= self.cfg.harmonic_sure_confidence and not self._leapt
        j = self._decode(note, posteriors, sure)
        return _codes(j)

    def _heard_note(self, f0_hz: float, confidence: float) -> int | None:
        """The note the frame plays: the first pitch after a gap at once; a change of pitch once the new
        one has lasted :attr:`min_note_frames` (the old note is kept until then); None when unheard."""
        if not (f0_hz > 0 and confidence >= self.cfg.min_confidence and math.isfinite(f0_hz)):
            self.note, self._pending, self._leapt = None, None, False
            return None
        midi = 69.0 + 12.0 * math.log2(f0_hz / self.cfg.a4_hz)
        if LOW_G_FROM <= midi < L.VIOLIN_LOWEST_MIDI:  # a G string tuned low (or baroque pitch): the open G
            midi = float(L.VIOLIN_LOWEST_MIDI)
        if self.note is None:
            self.note, self._pending, self._leapt = int(round(midi)), None, False
        elif abs(midi - self.note) > 0.5 + self.cfg.note_hysteresis_st:
            new = int(round(midi))
            if new == self._pending:
                self._pending_n += 1
            else:
                self._pending, self._pending_n = new, 1
            leap = abs(new - self.note) in HARMONIC_LEAPS
            need = self.harmonic_min_note_frames if leap else self.min_note_frames
            if self._pending_n >= need:
                self.note, self._pending, self._leapt = new, None, leap
        else:
            self._pending = None
        return self.note if self.note in self._cands else None

    def _decode(self, note: int, post: dict[str, np.ndarray], sure: bool = False) -> int:
        states, unsure_prior, sure_prior, s, p, f, where = self._cands[note]
        prev = self._delta if self._prev is not None and self._delta is not None else _NO_FRAME
        trans = self._transitions(self._prev_note, note) if prev is not _NO_FRAME else _NO_TRANS
        delta = np.empty(len(states))
        j = _viterbi_step(post["string"], post["position"], post["finger"], self._log_floor, s, p, f,
                          sure_prior if sure else unsure_prior, prev, trans, delta)
        self._prev, self._delta, self._prev_note = states, delta, note
        best = int(states[j])
        if self.chosen is not None and self._chosen_for == note:  # the hysteresis holds within a note
            at = where.get(self.chosen)
            if at is not None and delta[at] >= -self.cfg.hysteresis:
                return self.chosen
        self.chosen, self._chosen_for = best, note
        return best

    def _transitions(self, prev_note: int, note: int) -> np.ndarray:
        """The transition costs from the candidates of ``prev_note`` to those of ``note``: they depend on
        the two notes only, so the last few pairs are kept (within a note every frame has the same)."""
        key = (prev_note, note)
        trans = self._trans_cache.get(key)
        if trans is None:
            cfg = self.cfg
            i, j = self._cands[prev_note][0], self._cands[note][0]
            trans = (cfg.shift * (_P[i][:, None] != _P[j][None, :])
                     + cfg.shift_per_st * np.abs(_HAND_ST[i][:, None] - _HAND_ST[j][None, :])
                     + cfg.crossing * np.abs(_S[i][:, None] - _S[j][None, :]))
            if len(self._trans_cache) >= TRANSITION_CACHE:
                self._trans_cache.pop(next(iter(self._trans_cache)))  # the oldest pair
            self._trans_cache[key] = trans
        return trans


def fingering_row(string: int, position: int, finger: int, out: np.ndarray | None = None) -> np.ndarray:
    """The one-hot ``fingering`` row (24,) of codes (string, position, finger) for the step graph."""
    row = np.zeros(FINGERING_DIM, np.float32) if out is None else out
    row.fill(0.0)
    row[_OFFSET["string"] + string] = 1.0
    row[_OFFSET["finger"] + finger] = 1.0
    row[_OFFSET["position"] + position] = 1.0
    return row
