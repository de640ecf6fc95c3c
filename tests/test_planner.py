"""Fingering/bowing planner: physical consistency, kept annotations, bowing rules, agreement with the real
annotations and with the hand-written fixture files."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES

from models import fingering as FG
from models import labels as L
from offline_train.dataset import planner as P
from offline_train.dataset.readers import list_tnua, list_ytvf, read_tnua, read_ytvf
from offline_train.dataset.score import Note, Piece, PieceError

# ------------------------------------------------------------------ helpers ---
A_MAJOR_UP_A_STRING = [69, 71, 73, 74, 76, 78, 80, 81, 83, 85, 86, 88]  # A4 .. E6


def melody(pitches, dur=0.5, **meta) -> Piece:
    notes = [
        Note(pitch=p, onset=i * dur, duration=dur, where=f"synthetic note {i}") for i, p in enumerate(pitches)
    ]
    return Piece(name="synthetic", source="test", notes=notes, meta=dict(meta))


def stopped_reach(s: int, p: int, f: int) -> tuple[int, int]:
    """Semitones above the open string that finger f reaches in position p (model's extremes)."""
    spans = FG.FINGER_SPANS_ST[f]
    return int(FG.INDEX_LOW_ST[p]) + min(spans), int(FG.INDEX_HIGH_ST[p]) + max(spans)


# ---------------------------------------------------------------- candidates ---
@pytest.mark.parametrize("pitch", range(L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI + 1))
def test_candidates_are_physically_consistent(pitch):
    cands = P.fingering_candidates(pitch)
    assert cands, f"pitch {pitch} inside the violin's range has no fingering"
    for s, p, f in cands:
        o = pitch - L.OPEN_STRING_MIDI[s]
        if f == L.OPEN:
            assert o == 0
        else:
            lo, hi = stopped_reach(s, p, f)
            assert o >= 1 and lo <= o <= hi, (pitch, s, p, f)


def test_candidates_known_placements():
    assert (L.A, 0, L.OPEN) in P.fingering_candidates(69)  # A4: open A
    assert (L.D, 0, 4) in P.fingering_candidates(69)  # … or D string pinky
    assert (L.A, 0, 1) in P.fingering_candidates(71)  # B4: A string index, 1st position
    assert (L.A, 2, 1) in P.fingering_candidates(74)  # D5: A string index, 3rd position
    assert (L.E, 2, 4) in P.fingering_candidates(88)  # E6: E string pinky, 3rd position
    assert {s for s, _, _ in P.fingering_candidates(55)} == {L.G}  # open G only on G
    assert all(f == L.OPEN for _, _, f in P.fingering_candidates(55))
    assert P.fingering_candidates(54) == [] and P.fingering_candidates(L.VIOLIN_HIGHEST_MIDI + 2) == []


def test_lowest_position_rule():
    assert P.lowest_position_fingering(55) == (L.G, 0, L.OPEN)
    assert P.lowest_position_fingering(57) == (L.G, 0, 1)
    assert P.lowest_position_fingering(62) == (L.G, 0, 4)  # the lowest string that reaches D4
    assert P.lowest_position_fingering(63) == (L.D, 0, 1)
    assert P.lowest_position_fingering(76) == (L.A, 0, 4)  # E5: pinky on A before the E string
    assert P.lowest_position_fingering(83) == (L.E, 0, 4)
    s, p, f = P.lowest_position_fingering(93)  # A6: only the E string, higher up
    assert s == L.E and p > 0 and (s, p, f) in P.fingering_candidates(93)
    with pytest.raises(PieceError):
        P.lowest_position_fingering(50)


# ----------------------------------------------------------------- fingering ---
def test_open_string_notes_get_finger_0_on_their_string():
    # a quick G major scale in 1st position: D4 and A4 fall on open strings
    pc = P.plan(melody([55, 57, 59, 60, 62, 64, 66, 67, 69, 71], dur=0.25))
    by_pitch = {n.pitch: n for n in pc.notes}
    assert (by_pitch[55].string, by_pitch[55].finger) == (L.G, L.OPEN)
    assert (by_pitch[62].string, by_pitch[62].finger) == (L.D, L.OPEN)
    assert (by_pitch[69].string, by_pitch[69].finger) == (L.A, L.OPEN)
    assert all(n.position == 0 for n in pc.notes)


def test_scale_up_one_string_shifts_upwards():
    pitches = A_MAJOR_UP_A_STRING
    src = melody(pitches)
    for n in src.notes:
        n.string = L.A  # the player asked for one string
    out = P.plan(src)
    pos = [n.position for n in out.notes]
    assert all(n.string == L.A for n in out.notes)
    assert pos[0] == 0 and pos[-1] >= 5
    assert all(b >= a for a, b in zip(pos, pos[1:], strict=False)), pos  # never back down on the way up
    assert len(set(pos)) <= 5, pos  # shifts, not a new position for every note
    for a, b in zip(out.notes, out.notes[1:], strict=False):  # inside one position the fingers rise
        if a.position == b.position:
            assert b.finger > a.finger


def test_every_planned_fingering_is_a_candidate():
    rng = np.random.default_rng(3)
    pitches = rng.integers(55, 96, size=300)
    out = P.plan(melody([int(p) for p in pitches], dur=0.25))
    for n in out.notes:
        assert (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch), n


def test_double_stops_on_adjacent_strings_in_one_position():
    notes = []
    for k, (lo, hi) in enumerate([(62, 69), (64, 71), (66, 74), (67, 76), (60, 67)]):
        notes += [Note(pitch=lo, onset=k, duration=1.0), Note(pitch=hi, onset=k, duration=1.0)]
    out = P.plan(Piece("dbl", "test", notes))
    for k in range(0, len(out.notes), 2):
        a, b = sorted(out.notes[k : k + 2], key=lambda n: n.pitch)
        assert a.string - b.string == 1, (a, b)  # the higher note on the next higher string
        stopped = [n for n in (a, b) if n.finger != L.OPEN]
        assert len({n.position for n in stopped}) <= 1
        for n in (a, b):
            assert (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch)
    assert P.double_stop_playable([62, 69]) and not P.double_stop_playable([55, 57])


def test_annotated_values_are_kept():
    src = melody(A_MAJOR_UP_A_STRING + A_MAJOR_UP_A_STRING[::-1], dur=0.5)
    src.notes[1].string = L.D  # B4 on the D string (a colour choice)
    src.notes[3].position, src.notes[3].finger = 2, 1  # TNUA-like: position and finger, no string
    src.notes[5].string, src.notes[5].position, src.notes[5].finger = L.E, 0, 1  # impossible: kept anyway
    src.notes[7].bow = L.UP
    out = P.plan(src)
    assert out.notes[1].string == L.D
    assert (out.notes[3].position, out.notes[3].finger) == (2, 1) and out.notes[3].string == L.A
    assert (out.notes[5].string, out.notes[5].position, out.notes[5].finger) == (L.E, 0, 1)
    assert out.notes[7].bow == L.UP
    assert out.complete()
    planned = out.meta["planned"]
    assert planned["string"] == len(src.notes) - 2
    assert planned["position"] == planned["finger"] == len(src.notes) - 2
    assert planned["bow"] == len(src.notes) - 1
    assert src.notes[0].string is None  # the input is not changed


def test_plan_rejects_unplayable_and_bad_codes():
    bad = melody([69, 71, 50, 72])
    with pytest.raises(PieceError, match="synthetic note 2"):
        P.plan(bad)
    wrong = melody([69, 71])
    wrong.notes[1].finger = 7
    with pytest.raises(PieceError, match="finger"):
        P.plan(wrong)


def test_planning_2000_notes_is_fast():
    rng = np.random.default_rng(0)
    steps = rng.choice([-2, -1, 1, 2, 3, -3, 5, -4], size=2000)
    pitches = np.clip(69 + np.cumsum(steps), 55, 96)
    pc = melody([int(p) for p in pitches], dur=0.25, beats_per_bar=4)
    P.plan(pc)  # warm the candidate caches
    t0 = time.process_time()  # CPU time, not wall: a guard against a quadratic search, not a benchmark
    out = P.plan(pc, seed=1)
    elapsed = time.process_time() - t0
    assert out.complete()
    assert elapsed < 2.0, f"planning 2000 notes took {elapsed:.2f} s of CPU"


# ------------------------------------------------------------------- bowing ---
def test_detache_alternates():
    out = P.plan(melody([69, 71, 73, 74, 76, 74, 73, 71], dur=1.0), slur_prob=0.0)
    bows = [n.bow for n in out.notes]
    assert bows[0] == L.DOWN
    assert all(a != b for a, b in zip(bows, bows[1:], strict=False)), bows


def test_slurred_notes_share_the_bow():
    src = melody([69, 71, 73, 74, 76, 78, 80, 81], dur=0.5)
    for i in (1, 2, 3, 5):
        src.notes[i].slurred = True  # slurs 0-3 and 4-5
    out = P.plan(src)
    b = [n.bow for n in out.notes]
    assert b[0] == b[1] == b[2] == b[3] and b[4] == b[5]
    assert b[3] != b[4] and b[5] != b[6] and b[6] != b[7]
    assert out.meta["planned"]["slurred"] == 0  # a marked piece gets no extra slurs


def test_downbeats_down_and_pickup_up():
    # 4/4 with a one-beat pickup; bar 2 has a quarter rest on beat 4, so parity flips without a retake
    onsets = [0.0] + [1.0 + k for k in range(4)] + [5.0, 6.0, 7.0] + [9.0 + k for k in range(8)]
    notes = [Note(pitch=69 + (k % 5), onset=o, duration=1.0, where=f"n{k}") for k, o in enumerate(onsets)]
    pc = Piece("bars", "test", notes, meta={"beats_per_bar": 4.0, "pickup_beats": 1.0})
    out = P.plan(pc, slur_prob=0.0)
    assert out.notes[0].bow == L.UP  # the pickup
    downbeats = [n for n in out.notes if (n.onset - 1.0) % 4.0 == 0.0]
    assert len(downbeats) == 4 and all(n.bow == L.DOWN for n in downbeats)


def test_bar_onsets_meta_is_used():
    notes = [Note(pitch=69, onset=k * 1.0, duration=1.0) for k in range(7)]
    pc = Piece("3/4", "test", notes, meta={"bar_onsets": [0.5, 3.5, 6.5]})  # downbeats between notes
    out = P.plan(pc, slur_prob=0.0)
    assert out.notes[0].bow == L.UP  # before the first downbeat: a pickup


def test_pizzicato_gets_no_bow_and_breaks_the_stroke():
    src = melody([69, 71, 73, 74, 76])
    src.notes[2].pizz = True
    src.notes[3].slurred = True  # a slur cannot run through a pizzicato
    out = P.plan(src)
    assert out.notes[2].bow is None and out.complete()
    assert all(n.bow is not None for i, n in enumerate(out.notes) if i != 2)


def test_planned_slurs_follow_the_rules_and_the_seed():
    rng = np.random.default_rng(5)
    pitches = [int(p) for p in np.clip(72 + np.cumsum(rng.choice([-2, -1, 1, 2], size=64)), 58, 90)]
    durs = [0.25] * 32 + [1.0] * 8 + [0.5] * 24
    notes, t = [], 0.0
    for p, d in zip(pitches, durs, strict=True):
        notes.append(Note(pitch=p, onset=t, duration=d))
        t += d
    notes[10].pitch = notes[9].pitch  # a repeated note is never slurred to its neighbour
    pc = Piece("slurs", "test", notes, meta={"beats_per_bar": 4.0})
    a, b = P.plan(pc, seed=7, slur_prob=0.6), P.plan(pc, seed=7, slur_prob=0.6)
    assert [(n.bow, n.slurred) for n in a.notes] == [(n.bow, n.slurred) for n in b.notes]
    plans = {tuple(n.slurred for n in P.plan(pc, seed=s, slur_prob=0.6).notes) for s in range(5)}
    assert len(plans) > 1  # the seed matters
    assert a.meta["planned"]["slurred"] > 0
    for k, n in enumerate(a.notes):
        if n.slurred:
            prev = a.notes[k - 1]
            assert n.duration <= P.SHORT_NOTE_BEATS and prev.duration <= P.SHORT_NOTE_BEATS
            assert np.floor(prev.onset) == np.floor(n.onset)  # inside one beat
            assert prev.pitch != n.pitch
            assert n.bow == prev.bow
    assert not a.notes[10].slurred
    assert P.plan(pc, slur_prob=0.0).meta["planned"]["slurred"] == 0


# ------------------------------------------------------------ real annotations ---
def _string_code(v: str) -> int | None:
    return 4 - int(v) if v in ("1", "2", "3", "4") else None  # 1..4 = G, D, A, E


def _read_ytvf(path: Path) -> list[Note]:
    """Notes of one YTVF CSV. Bars are laid end to end, each as long as the most common bar
    (or longer when its notes run past that); onsets are beats from the first bar."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    ends: dict[int, float] = {}
    for r in rows:
        b = int(r["bars"])
        ends[b] = max(ends.get(b, 0.0), float(r["start"]) + float(r["duration"]))
    values, counts = np.unique(np.round(list(ends.values()), 3), return_counts=True)
    common = float(values[np.argmax(counts)])
    starts, t = {}, 0.0
    for b in range(min(ends), max(ends) + 1):
        starts[b] = t
        t += max(common, ends.get(b, 0.0))
    notes = []
    for k, r in enumerate(rows):
        pos, fin = int(r["position"]), int(r["finger"])
        notes.append(Note(
            pitch=int(r["pitch"]), onset=starts[int(r["bars"])] + float(r["start"]),
            duration=max(float(r["duration"]), 1e-3), string=_string_code(r["string"]),
            position=pos - 1 if 1 <= pos <= L.N_POSITIONS else None, finger=fin if 0 <= fin <= 4 else None,
            harmonic=int(r["harmonic"]) if r["harmonic"] in ("1", "2") else 0,
            where=f"{path.name} row {k + 2}",
        ))
    return notes


def _read_tnua(path: Path) -> list[Note]:
    """Placements of one TNUA CSV; ``start`` counts within a bar, so onsets are not in order here."""
    notes = []
    with open(path, newline="") as fh:
        for k, r in enumerate(csv.DictReader(fh)):
            pos, fin = int(r["position"]), int(r["finger"])
            notes.append(Note(
                pitch=int(r["pitch"]), onset=float(r["start"]), duration=max(float(r["duration"]), 1e-3),
                string=_string_code(r["string"]), position=pos - 1 if 1 <= pos <= L.N_POSITIONS else None,
                finger=fin if 0 <= fin <= 4 else None, where=f"{path.name} row {k + 2}",
            ))
    return notes


def _coverage(notes: list[Note]) -> tuple[int, int]:
    ok = total = 0
    for n in notes:
        if n.harmonic or None in (n.string, n.position, n.finger):
            continue
        total += 1
        ok += (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch)
    return ok, total


def test_candidate_model_covers_the_annotations(shared_data):
    ok = total = 0
    paths = sorted((shared_data / "ytvf").glob("*.csv")) + sorted((shared_data / "tnua").glob("vio1_*.csv"))
    for path in paths:
        read = _read_ytvf if path.parent.name == "ytvf" else _read_tnua
        o, t = _coverage(read(path))
        ok, total = ok + o, total + t
    assert total > 20000
    assert ok / total >= 0.97, f"candidate model covers {ok / total:.3f} of the annotated placements"


def test_agreement_with_ytvf_violinists(shared_data):
    """Plan YTVF with its fingering removed; compare note by note with the annotation.

    Measured: string 0.756, position 0.504, finger 0.554, all three 0.451; the
    lowest-position rule: 0.722, 0.437, 0.448, 0.358.
    """
    hits = np.zeros(4)
    base = np.zeros(4)
    n_total = 0
    for path in sorted((shared_data / "ytvf").glob("*.csv")):
        notes = sorted(_read_ytvf(path), key=lambda n: n.onset)
        ref = Piece(path.stem, "ytvf", notes)
        bare = Piece(path.stem, "ytvf", [n.copy(string=None, position=None, finger=None) for n in notes])
        a = P.fingering_agreement(P.plan(bare), ref)
        hits += np.array([a["string"], a["position"], a["finger"], a["all"]]) * a["n"]
        n_total += a["n"]
        for n in ref.notes:
            if None in (n.string, n.position, n.finger):
                continue
            try:
                s, p, f = P.lowest_position_fingering(n.pitch)
            except PieceError:
                continue
            ref_spf = (n.string, n.position, n.finger)
            base += (s == n.string, p == n.position, f == n.finger, (s, p, f) == ref_spf)
    acc, base_acc = hits / n_total, base / n_total
    print(f"YTVF, {n_total} notes: planner {np.round(acc, 4)}, lowest position {np.round(base_acc, 4)}")
    assert n_total > 14000
    assert acc[0] >= 0.74 and acc[1] >= 0.48 and acc[2] >= 0.53 and acc[3] >= 0.43, acc
    assert (acc > base_acc).all(), (acc, base_acc)


# ------------------------------------------------------------- fixture annotations ---
def _fixture_ytvf() -> list[Piece]:
    return [read_ytvf(p) for p in list_ytvf(FIXTURES / "ytvf")]


def _fixture_tnua() -> list[Piece]:
    return [read_tnua(p) for p in list_tnua(FIXTURES / "tnua")]


def test_sul_plans_the_fingering_anew_on_the_lower_strings():
    """sul G / D / A on the fixture pieces: the annotated fingering is set aside, notes an octave or so up a
    string move onto the lower strings (measured, of 192 notes, 7+ semitones up the G string: 7 → 130 sul G;
    up the D: 21 → 127 sul D; up the A: 20 → 14 sul A, which moves notes from the E string to the D)."""
    refs = _fixture_ytvf() + _fixture_tnua()
    bare = [P.plan(Piece(r.name, r.source, [n.copy(string=None, position=None, finger=None) for n in r.notes],
                         meta=r.meta)) for r in refs]

    def up_the_string(pieces, s):
        return sum(n.string == s and n.pitch - L.OPEN_STRING_MIDI[s] >= 7 for p in pieces for n in p.notes)

    for sul in (L.G, L.D, L.A):
        outs = [P.plan(r, sul=sul) for r in refs]
        for r, out in zip(refs, outs, strict=True):
            assert out.meta["sul"] == L.CLASSES["string"][sul] and out.complete()
            assert [n.pitch for n in out.notes] == [n.pitch for n in r.notes]
            assert out.meta["planned"]["finger"] == len(r.notes)  # every fingering planned anew
            for n in out.notes:
                if not n.harmonic:
                    assert (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch), n
        lower = [s for s in (L.G, L.D, L.A) if s >= sul]  # the sul string and those below it
        assert sum(up_the_string(outs, s) for s in lower) > 2 * sum(up_the_string(bare, s) for s in lower)
        assert up_the_string(outs, sul) >= (12 if sul == L.A else 60), sul  # the fixtures rarely go high
        on_sul = np.mean([n.string == sul for p in outs for n in p.notes])
        assert on_sul < 0.9, (sul, on_sul)  # a preference, not every playable note
    assert "sul" not in bare[0].meta and refs[0].notes[0].string is not None  # the input is not changed
    with pytest.raises(PieceError, match="string codes"):
        P.plan(refs[0], sul=L.E)


def test_candidate_model_covers_the_fixture_annotations():
    """Every placement of the hand-written fixtures, as the readers give it (repaired), is a candidate."""
    ok = total = 0
    for pc in _fixture_ytvf() + _fixture_tnua():
        o, t = _coverage(pc.notes)
        ok, total = ok + o, total + t
    assert total >= 150
    assert ok == total, f"candidate model covers {ok} of {total} fixture placements"
    # what the Dance's row 6 writes before the reader repairs it (66 on the E string) is not one
    assert (L.E, 4, 2) not in P.fingering_candidates(66) and (L.G, 4, 2) in P.fingering_candidates(66)


def test_agreement_with_the_fixture_ytvf_fingering():
    """Plan the fixture YTVF pieces with their fingering removed; compare note by note with the files.

    Measured: string 0.724, position 0.839, finger 0.713, all 0.667 on 87 notes.
    """
    hits = np.zeros(4)
    n_total = 0
    for ref in _fixture_ytvf():
        bare = Piece(ref.name, "ytvf", [n.copy(string=None, position=None, finger=None) for n in ref.notes],
                     meta=ref.meta)
        out = P.plan(bare)
        assert out.complete() and out.meta["planned"]["finger"] == len(ref.notes)
        for n, r in zip(out.notes, ref.notes, strict=True):
            assert (n.slurred, n.pizz) == (r.slurred, r.pizz) and r.bow in (None, n.bow), r.where  # bows kept
            if not n.harmonic:
                assert (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch), n
        a = P.fingering_agreement(out, ref)
        hits += np.array([a["string"], a["position"], a["finger"], a["all"]]) * a["n"]
        n_total += a["n"]
    acc = hits / n_total
    print(f"YTVF fixtures, {n_total} notes: planner {np.round(acc, 4)}")
    assert n_total >= 80
    assert acc[0] >= 0.70 and acc[1] >= 0.80 and acc[2] >= 0.68 and acc[3] >= 0.62, acc


def test_fixture_tnua_unknowns_are_planned_and_annotations_kept():
    """The TNUA fixtures leave some strings and positions open: the plan fills those and keeps the rest."""
    n_open = 0
    for ref in _fixture_tnua():
        out = P.plan(ref, seed=1)
        assert out.complete()
        missing = {f: sum(getattr(n, f) is None for n in ref.notes) for f in ("string", "position", "finger")}
        assert {f: out.meta["planned"][f] for f in missing} == missing, ref.name
        assert out.meta["planned"]["bow"] == len(ref.notes)  # TNUA has no bowing
        for n, r in zip(out.notes, ref.notes, strict=True):
            for f in ("string", "position", "finger"):
                if getattr(r, f) is not None:
                    assert getattr(n, f) == getattr(r, f), (r.where, f)
            assert (n.string, n.position, n.finger) in P.fingering_candidates(n.pitch), n
        n_open += missing["string"] + missing["position"]
    # vio3_minuet row 7 (position) and row 9 (string, position), vio3_gavotte row 3 (position)
    assert n_open == 4
