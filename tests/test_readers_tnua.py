"""TNUA reader: every real file, agreement between the ten annotators, the hand-written fixture files,
and synthetic files."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import FIXTURES

from models import labels as L
from offline_train.dataset.readers import list_tnua, read_tnua, tnua_piece_groups
from offline_train.dataset.readers.tnua import COLUMNS
from offline_train.dataset.readers.ytvf import STANDARD_METERS_BEATS, TIME_TOL_BEATS
from offline_train.dataset.score import Piece, PieceError

FIXTURE_DIR = FIXTURES / "tnua"  # hand-written files in the TNUA layout (tests/fixtures/README.md)
HEADER = ",".join(COLUMNS)
PIECES = ("bach2", "beeth1", "beeth2_1", "beeth2_2", "elgar", "flower", "mend1", "mend2", "mend3",
          "mozart1", "mozart2_1", "mozart2_2")


# ----------------------------------------------------------------------------- real files
@pytest.fixture(scope="module")
def real(tnua_dir) -> dict[str, list[Piece]]:
    return {k: [read_tnua(p) for p in v] for k, v in tnua_piece_groups(tnua_dir).items()}


def test_groups_are_twelve_pieces_by_ten_violinists(tnua_dir):
    groups = tnua_piece_groups(tnua_dir)
    assert tuple(groups) == PIECES
    for piece, files in groups.items():
        assert [p.name for p in files] == [f"vio{i}_{piece}.csv" for i in range(1, 11)]
    files = list_tnua(tnua_dir)
    assert len(files) == 120 and files == sorted(files)


def _check_piece(pc: Piece, piece: str, annotator: int) -> None:
    assert pc.name == f"vio{annotator}_{piece}" and pc.source == "tnua"
    assert pc.meta["piece"] == piece and pc.meta["annotator"] == annotator
    onsets = np.array([n.onset for n in pc.notes])
    assert onsets[0] == 0 and np.all(np.diff(onsets) >= 0)
    for n in pc.notes:
        assert n.duration > 0
        assert n.bow is None and not n.slurred and not n.pizz and n.harmonic == 0
        assert n.string is None or 0 <= n.string <= 3
        assert n.position is None or 0 <= n.position < L.N_POSITIONS
        assert n.finger is None or 0 <= n.finger <= 4
        assert L.VIOLIN_LOWEST_MIDI <= n.pitch <= L.VIOLIN_HIGHEST_MIDI
        if n.string is not None:
            assert n.pitch >= L.OPEN_STRING_MIDI[n.string]
        assert re.fullmatch(rf"{re.escape(pc.name)}\.csv row \d+", n.where)
    lengths = set(pc.meta["bar_lengths"].values())
    assert lengths <= set(STANDARD_METERS_BEATS), (pc.name, lengths)
    # one string sounds one note at a time (notes sharing an onset aside)
    for s in range(4):
        on = [n for n in pc.notes if n.string == s]
        for a, b in zip(on, on[1:], strict=False):
            if b.onset > a.onset + TIME_TOL_BEATS:
                assert a.end <= b.onset + TIME_TOL_BEATS, (a.where, b.where)


def test_every_real_file_is_sane(real):
    for piece, takes in real.items():
        for i, pc in enumerate(takes, start=1):
            _check_piece(pc, piece, i)
            assert 100 <= pc.meta["total_beats"] <= 1300, pc.name


def test_the_ten_annotators_agree_on_the_timeline(real):
    for piece, takes in real.items():
        beats = np.array([t.meta["total_beats"] for t in takes])
        notes = np.array([len(t.notes) for t in takes])
        med_b, med_n = np.median(beats), np.median(notes)
        assert np.all(np.abs(beats - med_b) <= 0.03 * med_b), (piece, beats)
        assert np.all(np.abs(notes - med_n) <= 0.05 * med_n), (piece, notes)
        common = {t.meta["common_bar_beats"] for t in takes}
        assert len(common) == 1, (piece, common)
    bach = real["bach2"]
    assert {len(t.notes) for t in bach} == {1629} and {t.meta["total_beats"] for t in bach} == {413.0}
    assert {t.meta["bars"] for t in bach} == {138}


def test_known_quirks(real):
    # string 0 (unknown) in mend2 (14 rows per annotator) and bach2 row 712
    mend2 = real["mend2"][0]
    unknown = [r for r in mend2.meta["repairs"] if "string unknown" in r or "string 0" in r]
    assert len(unknown) == 14
    bach = {n.where: n for n in real["bach2"][0].notes}
    n712 = bach["vio1_bach2.csv row 712"]
    # 73 in 1st position with finger 2 can only be the A string
    assert (n712.string, n712.position, n712.finger) == (L.A, 0, 2)
    # position 0 → None; below-open rows are repaired, never left on an impossible string
    flower = real["flower"][0]
    assert any("row 129" in r for r in flower.meta["repairs"])


def test_meter_sections_and_double_stops(real):
    b22 = real["beeth2_2"][0].meta["bar_lengths"]
    assert b22[0] == 4.0 and b22[max(b22)] == 3.0  # a 4/4 opening, then 3/4
    assert all(t.meta["double_stops"] > 0 for t in real["beeth2_2"])
    assert all(t.meta["double_stops"] == 0 for t in real["bach2"])


# ----------------------------------------------------------------------------- fixture files
@pytest.fixture(scope="module")
def fixture_takes() -> dict[str, list[Piece]]:
    return {k: [read_tnua(p) for p in v] for k, v in tnua_piece_groups(FIXTURE_DIR).items()}


def _placements(pc: Piece) -> dict[int, tuple]:
    return {int(n.where.rsplit(" ", 1)[1]): (n.string, n.position, n.finger) for n in pc.notes}


def test_fixture_groups_are_two_pieces_by_three_violinists():
    groups = tnua_piece_groups(FIXTURE_DIR)
    assert tuple(groups) == ("gavotte", "minuet")
    for piece, files in groups.items():
        assert [p.name for p in files] == [f"vio{i}_{piece}.csv" for i in range(1, 4)]
    files = list_tnua(FIXTURE_DIR)
    assert len(files) == 6 and files == sorted(files)


def test_every_fixture_file_is_sane(fixture_takes):
    for piece, takes in fixture_takes.items():
        assert len(takes) == 3
        for i, pc in enumerate(takes, start=1):
            _check_piece(pc, piece, i)
            assert pc.meta["rows"] == len(pc.notes)


def test_fixture_annotators_agree_on_the_timeline(fixture_takes):
    for piece, takes in fixture_takes.items():
        timelines = {tuple((n.pitch, n.onset, n.duration) for n in t.notes) for t in takes}
        assert len(timelines) == 1, piece
        assert len({(t.meta["bars"], t.meta["total_beats"], t.meta["common_bar_beats"]) for t in takes}) == 1
    minuet, gavotte = fixture_takes["minuet"][0].meta, fixture_takes["gavotte"][0].meta
    # minuet: 3/4, a one-beat pickup written with start -1; gavotte: 4/4, a half-bar pickup (start -2)
    assert minuet["bars"] == 5 and minuet["total_beats"] == 16.0
    assert set(minuet["bar_lengths"].values()) == {3.0} and minuet["bar_onsets"][:2] == [1.0, 4.0]
    assert gavotte["bars"] == 6 and gavotte["total_beats"] == 24.0
    assert set(gavotte["bar_lengths"].values()) == {4.0} and gavotte["bar_onsets"][:2] == [2.0, 6.0]


def test_fixture_bar_after_a_one_note_bar(fixture_takes):
    # gavotte bar 3 is one whole note (row 11), bar 4 opens on beat 0 with a double stop (rows 12, 13):
    # vio1/vio2 play the whole note on the A string (a repeated start on one string opens the bar),
    # vio3 on the D string (the other duration opens it)
    takes = fixture_takes["gavotte"]
    assert [_placements(t)[11][0] for t in takes] == [L.A, L.A, L.D]
    for t in takes:
        on = {n.where.rsplit(" ", 1)[1]: n.onset for n in t.notes}
        assert on["11"] == t.meta["bar_onsets"][2] and on["12"] == on["13"] == t.meta["bar_onsets"][3]
        assert t.meta["double_stops"] == 3
    assert all(t.meta["double_stops"] == 2 for t in fixture_takes["minuet"])


def test_fixture_quirks_are_repaired_and_recorded(fixture_takes):
    rep = {t.name: t.meta["repairs"] for takes in fixture_takes.values() for t in takes}
    assert rep["vio1_minuet"] == rep["vio1_gavotte"] == rep["vio2_minuet"] == []
    assert rep["vio2_gavotte"] == ["vio2_gavotte.csv row 2: pitch 67 on the A string with position 1 "
                                   "finger 3 → D string"]
    assert [r.split(":")[0] for r in rep["vio3_minuet"]] == ["vio3_minuet.csv row 8", "vio3_minuet.csv row 9"]
    assert "string unknown; A from pitch 73" in rep["vio3_minuet"][0]
    assert "string 0 (unknown) → string left to the planner" in rep["vio3_minuet"][1]
    assert [r.split(":")[0] for r in rep["vio3_gavotte"]] == ["vio3_gavotte.csv row 3",
                                                             "vio3_gavotte.csv row 12"]
    m3, g3 = _placements(fixture_takes["minuet"][2]), _placements(fixture_takes["gavotte"][2])
    assert m3[7] == (L.A, None, 0)  # position 0 → None
    assert m3[8] == (L.A, 0, 2)  # string 0, but only the A string has 73 under the 2nd finger in 1st position
    assert m3[9] == (None, None, 3)  # string and position 0: nothing to infer from
    assert g3[3] == (L.A, None, 0) and g3[12] == (L.A, 0, 1)
    assert _placements(fixture_takes["gavotte"][1])[2] == (L.D, 0, 3)


def test_fixture_annotators_differ_in_fingering(fixture_takes):
    def differ(a: Piece, b: Piece) -> list[int]:
        pa, pb = _placements(a), _placements(b)
        return sorted(r for r in pa if pa[r] != pb[r])

    v1, v2, v3 = fixture_takes["minuet"]
    assert differ(v1, v2) == [3, 9, 10, 11]  # vio2: the E open, then bar 3 in 3rd position on the A string
    assert {_placements(v2)[r][:2] for r in (9, 10, 11)} == {(L.A, 2)}
    assert differ(v1, v3) == [7, 9]  # vio3: the position or string not given
    g1, g2, g3 = fixture_takes["gavotte"]
    assert differ(g1, g2) == [8, 9, 10, 11] and differ(g1, g3) == [3, 11]


# ----------------------------------------------------------------------------- synthetic files
def _row(pitch=69, start=0.0, dur=1.0, beat_type=3, string=3, pos=1, finger=0):
    return f"{pitch},{start:f},{dur:f},{beat_type},{string},{pos},{finger}"


A_STOPS = [(69, 0), (71, 1), (73, 2), (74, 3)]


def _bar(beats, durs=None):
    durs = durs or [1.0] * len(beats)
    return [_row(A_STOPS[i % 4][0], b, d, finger=A_STOPS[i % 4][1])
            for i, (b, d) in enumerate(zip(beats, durs, strict=True))]


@pytest.fixture
def write(tmp_path):
    def _write(rows, name="vio3_test.csv", header=HEADER):
        p = tmp_path / name
        lines = ([header] if header is not None else []) + rows
        p.write_text("\n".join(lines) + ("\n" if lines else ""))
        return p

    return _write


def test_names_codes_and_no_bowing(write):
    p = write([_row(55, 0, 1, string=1), _row(62, 1, 1, string=2), _row(69, 2, 1, string=3),
               _row(78, 3, 1, string=4, pos=1, finger=1)])
    pc = read_tnua(p)
    assert pc.name == "vio3_test" and pc.meta["piece"] == "test" and pc.meta["annotator"] == 3
    assert [n.string for n in pc.notes] == [L.G, L.D, L.A, L.E]
    assert all(n.bow is None and not n.slurred for n in pc.notes)
    assert pc.notes[0].where == "vio3_test.csv row 2"


def test_new_bar_when_start_runs_backwards(write):
    pc = read_tnua(write(_bar([0, 1, 2]) + _bar([0, 1, 2]) + _bar([0, 1, 2])))
    assert [n.onset for n in pc.notes] == list(range(9))
    assert pc.meta["bars"] == 3 and pc.meta["common_bar_beats"] == 3.0


def test_repeated_start_same_string_is_a_new_bar_other_string_a_double_stop(write):
    rows = _bar([0, 1, 2]) + _bar([0, 1, 2])
    rows += [_row(71, 0, 3, finger=1)]  # a one-note bar on the A string
    rows += [_row(74, 0, 1, finger=3), _row(62, 0, 1, string=2, finger=0)]  # same start, same string: new bar
    rows += _bar([1, 2])
    rows += _bar([0, 1, 2]) + _bar([0, 1, 2])
    pc = read_tnua(write(rows))
    on = {n.where: n.onset for n in pc.notes}
    assert on["vio3_test.csv row 8"] == 6
    assert on["vio3_test.csv row 9"] == on["vio3_test.csv row 10"] == 9  # double stop A + D
    assert pc.meta["double_stops"] == 1 and pc.meta["bars"] == 6


def test_repeated_start_with_another_duration_is_a_new_bar(write):
    rows = _bar([0, 1, 2]) + _bar([0, 1, 2])
    rows += [_row(69, 0, 1, string=3)]  # phrase ends on beat 1 (a 3/4 bar: quarter + rests)
    rows += [_row(55, 0, 0.5, string=1), _row(57, 0.5, 0.5, string=1, finger=1)] + _bar([1, 2])
    rows += _bar([0, 1, 2])
    pc = read_tnua(write(rows))
    on = {n.where: n.onset for n in pc.notes}
    assert on["vio3_test.csv row 8"] == 6 and on["vio3_test.csv row 9"] == 9
    assert pc.meta["double_stops"] == 0


def test_negative_start_is_a_pickup(write):
    rows = [_row(69, -1, 1)] + _bar([0, 1, 2]) + _bar([0, 1, 2])
    pc = read_tnua(write(rows))
    assert [n.onset for n in pc.notes] == list(range(7))
    assert pc.meta["bar_lengths"][0] == 3.0


def test_unknown_string_and_position(write):
    rows = [_row(73, 0, 1, string=0, pos=1, finger=2),  # fits only the A string
            _row(69, 1, 1, string=0, pos=0, finger=4),  # 4th finger, position unknown: any string
            _row(69, 2, 1, string=3, pos=0, finger=0)]  # position 0 → None
    pc = read_tnua(write(rows))
    a, b, c = pc.notes
    assert (a.string, a.position, a.finger) == (L.A, 0, 2)
    assert b.string is None and b.finger == 4
    assert c.string == L.A and c.position is None
    rep = pc.meta["repairs"]
    assert any("row 2" in r and "string unknown" in r for r in rep)
    assert any("row 3" in r and "string 0 (unknown)" in r for r in rep)
    # an open string with the string unknown: the pitch names it
    pc = read_tnua(write([_row(62, 0, 1, string=0, pos=0, finger=0)]))
    assert pc.notes[0].string == L.D


@pytest.mark.parametrize("bad,what", [
    ("69,0.0,1.0,3,3,1", "expected 7 columns"),
    ("69,zero,1.0,3,3,1,0", "start must be a number"),
    ("69,0.0,0.0,3,3,1,0", "duration must be > 0"),
    ("69,0.0,1.0,9,3,1,0", "beat_type must be"),
    ("69,0.0,1.0,3,7,1,0", "string must be 0"),
    ("69,0.0,1.0,3,3,13,0", "position must be"),
    ("69,0.0,1.0,3,3,1,6", "finger must be"),
    ("50,0.0,1.0,3,3,1,0", "outside the violin range"),
])
def test_malformed_row_names_file_and_row(write, bad, what):
    p = write(_bar([0, 1]) + [bad], name="vio1_broken.csv")
    with pytest.raises(PieceError) as e:
        read_tnua(p)
    assert "vio1_broken.csv" in str(e.value) and "row 4" in str(e.value) and what in str(e.value)


def test_below_open_string_strict(write):
    p = write([_row(66, 0, 1, string=3, pos=3, finger=0)])
    assert read_tnua(p).notes[0].string is None
    with pytest.raises(PieceError, match=r"vio3_test\.csv row 2: .*cannot be played"):
        read_tnua(p, strict=True)


def test_empty_header_only_and_bad_names(write, tmp_path):
    empty = tmp_path / "vio1_empty.csv"
    empty.write_bytes(b"")
    with pytest.raises(PieceError, match="has no notes"):
        read_tnua(empty)
    with pytest.raises(PieceError, match="has no notes"):
        read_tnua(write([], name="vio2_hdr.csv"))
    with pytest.raises(PieceError, match="expected a TNUA file name"):
        read_tnua(write(_bar([0]), name="bach2.csv"))


def test_groups_in_violinist_order(tmp_path):
    for i in (10, 2, 1):
        (tmp_path / f"vio{i}_x.csv").write_text(HEADER)
    (tmp_path / "COLUMNS.md").write_text("")
    assert [p.name for p in tnua_piece_groups(tmp_path)["x"]] == ["vio1_x.csv", "vio2_x.csv", "vio10_x.csv"]
    (tmp_path / "stray.csv").write_text(HEADER)
    with pytest.raises(PieceError, match="stray.csv"):
        tnua_piece_groups(tmp_path)
