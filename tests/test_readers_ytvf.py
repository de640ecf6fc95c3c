"""YTVF reader: every real file, the known quirks, the hand-written fixture files, and synthetic files
for each rule and error."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES

from models import labels as L
from offline_train.dataset.readers import list_ytvf, read_ytvf
from offline_train.dataset.readers.ytvf import COLUMNS, STANDARD_METERS_BEATS, TIME_TOL_BEATS
from offline_train.dataset.score import Note, Piece, PieceError

FIXTURE_DIR = FIXTURES / "ytvf"  # hand-written files in the YTVF layout (tests/fixtures/README.md)
HEADER = ",".join(COLUMNS)


# ----------------------------------------------------------------------------- real files
@pytest.fixture(scope="module")
def real(ytvf_dir) -> dict[str, Piece]:
    files = list_ytvf(ytvf_dir)
    return {p.stem: read_ytvf(p) for p in files}


def test_lists_the_24_pieces_sorted_csv_only(ytvf_dir):
    files = list_ytvf(ytvf_dir)
    assert len(files) == 24
    assert files == sorted(files)
    assert all(p.suffix == ".csv" for p in files)


def _check_piece(pc: Piece) -> None:
    notes = pc.notes
    onsets = np.array([n.onset for n in notes])
    assert onsets[0] == 0.0
    assert np.all(np.diff(onsets) >= 0)
    assert all(n.duration > 0 for n in notes)
    for n in notes:
        assert n.string is None or 0 <= n.string <= 3
        assert n.position is None or 0 <= n.position < L.N_POSITIONS
        assert n.finger is None or 0 <= n.finger <= 4
        assert n.bow in (None, L.UP, L.DOWN)
        assert not (n.pizz and n.bow is not None)
        assert n.harmonic in (0, 1, 2)
        top = L.VIOLIN_HIGHEST_MIDI + (24 if n.harmonic else 0)
        assert L.VIOLIN_LOWEST_MIDI <= n.pitch <= top
        if n.string is not None:
            assert n.pitch >= L.OPEN_STRING_MIDI[n.string]
        assert re.fullmatch(rf"{re.escape(pc.name)}\.csv row \d+", n.where)
    # one string sounds one note at a time (notes sharing an onset aside)
    for s in range(4):
        on = [n for n in notes if n.string == s]
        for a, b in zip(on, on[1:], strict=False):
            if b.onset > a.onset + TIME_TOL_BEATS:
                assert a.end <= b.onset + TIME_TOL_BEATS, (a.where, b.where)


def test_every_real_file_is_sane(real):
    assert len(real) == 24
    for name, pc in real.items():
        assert pc.name == name and pc.source == "ytvf"
        _check_piece(pc)
        m = pc.meta
        assert m["rows"] == len(pc.notes)
        lengths = set(m["bar_lengths"].values())
        assert lengths <= set(STANDARD_METERS_BEATS) | {m["common_bar_beats"]}, (name, lengths)
        assert m["common_bar_beats"] in (2.0, 3.0, 4.0, 6.0)
        # the piece spans its bars: total beats within a bar of the sum of the bar lengths
        span = sum(m["bar_lengths"].values())
        assert span - 2 * max(lengths) <= m["total_beats"] <= span + 3 * max(lengths), name
        assert 100 <= m["total_beats"] <= 600, name
        assert 0 < sum(n.slurred for n in pc.notes) < len(pc.notes)


def test_known_quirks_are_repaired_and_recorded(real):
    rep = real["La Capricieuse"].meta["repairs"]
    bowing0 = [r for r in rep if "bowing 0" in r]
    assert len(bowing0) == 8 and all(r.startswith("La Capricieuse.csv row ") for r in bowing0)
    assert any("row 895" in r and "position 14" in r for r in rep)
    assert sum("harmonic 3" in r for r in rep) == 2
    cap = {n.where: n for n in real["La Capricieuse"].notes}
    assert cap["La Capricieuse.csv row 895"].position == L.N_POSITIONS - 1
    assert cap["La Capricieuse.csv row 924"].bow is None
    assert cap["La Capricieuse.csv row 239"].harmonic == 2
    assert any("row 52" in r and "bowing 11" in r for r in real["Nocturne No20"].meta["repairs"])
    assert sum("harmonic 3" in r for r in real["Polonaise Brilliante"].meta["repairs"]) == 4
    # artificial harmonics sound above the fingerboard's top and are kept
    assert max(n.pitch for n in real["Polonaise Brilliante"].notes if n.harmonic == 2) == 107
    # Polonaise bars 57-60: E string written for a G-string passage (66 in 5th position, finger 2)
    pol = {n.where: n for n in real["Polonaise Brilliante"].notes}
    row375 = pol["Polonaise Brilliante.csv row 375"]
    assert (row375.string, row375.position, row375.finger) == (L.G, 4, 2)


def test_tied_notes_labelled_with_the_next_bar_are_moved_back(real):
    ros = real["Beautiful Rosmarin"]
    assert sum("tied over the barline" in r for r in ros.meta["repairs"]) == 24
    by = {n.where: n for n in ros.notes}
    # bar 1 starts at beat 1 (pickup) of 3/4; row 8 is bar 2 beat 2 (written bar 3), row 9 bar 3 beat 0.5
    assert by["Beautiful Rosmarin.csv row 8"].onset == pytest.approx(3 + 2 - 1)
    assert by["Beautiful Rosmarin.csv row 9"].onset == pytest.approx(6 + 0.5 - 1)
    assert by["Beautiful Rosmarin.csv row 8"].end == pytest.approx(by["Beautiful Rosmarin.csv row 9"].onset)
    assert set(ros.meta["bar_lengths"].values()) == {3.0}


def test_meter_sections_of_praeludium_and_allegro(real):
    bl = real["Praeludium and Allegro"].meta["bar_lengths"]
    assert all(bl[b] == 4.0 for b in range(1, 23))
    assert all(bl[b] == 3.0 for b in range(23, 37))
    assert all(bl[b] == 4.0 for b in range(38, 60))
    assert all(bl[b] == 3.0 for b in range(62, 166))


def test_double_stops_counted(real):
    ds = {k: v.meta["double_stops"] for k, v in real.items()}
    for name in ("Four seasons winter mvt1", "Polonaise Brilliante", "Praeludium and Allegro",
                 "La Capricieuse", "Estrellita", "Schubert Serenade"):
        assert ds[name] > 0, name
    assert ds["Ave Maria"] == 0 and ds["Beautiful Rosmarin"] == 0
    assert ds["Four seasons winter mvt1"] == 289


# ----------------------------------------------------------------------------- fixture files
@pytest.fixture(scope="module")
def fixture_pieces() -> dict[str, Piece]:
    return {p.stem: read_ytvf(p) for p in list_ytvf(FIXTURE_DIR)}


def _by_row(pc: Piece) -> dict[int, Note]:
    return {int(n.where.rsplit(" ", 1)[1]): n for n in pc.notes}


def test_fixture_folder_lists_three_pieces():
    names = [p.name for p in list_ytvf(FIXTURE_DIR)]
    assert names == ["Dance in D.csv", "Nocturne in G.csv", "Waltz in A.csv"]


def test_every_fixture_file_is_sane(fixture_pieces):
    assert len(fixture_pieces) == 3
    for name, pc in fixture_pieces.items():
        assert pc.name == name and pc.source == "ytvf"
        _check_piece(pc)
        m = pc.meta
        assert m["rows"] == len(pc.notes)
        bars = dict(m["bar_lengths"])
        if m["pickup_bar_beats"] is not None:
            assert bars.pop(min(bars)) == m["pickup_bar_beats"] < m["common_bar_beats"]
        assert set(bars.values()) <= set(STANDARD_METERS_BEATS), name
        assert 0 < sum(n.slurred for n in pc.notes) < len(pc.notes), name
        assert m["bar_onsets"] == sorted(m["bar_onsets"]) and m["bar_onsets"][-1] <= m["total_beats"]


def test_fixture_bar_lengths(fixture_pieces):
    waltz, dance, noct = (fixture_pieces[k].meta for k in ("Waltz in A", "Dance in D", "Nocturne in G"))
    # 3/4 with a one-beat pickup written at beat 2 of bar 1: bar 1 is a full bar, its downbeat left out
    assert waltz["bar_lengths"] == dict.fromkeys(range(1, 10), 3.0)
    assert waltz["pickup_bar_beats"] is None and waltz["bar_onsets"][:3] == [1.0, 4.0, 7.0]
    assert waltz["total_beats"] == 25.0
    # 3/4, a four-bar 4/4 passage (bars 4-7), 3/4 again
    assert dance["common_bar_beats"] == 3.0 and dance["meter_runs"] == []
    assert [dance["bar_lengths"][b] for b in range(1, 11)] == [3] * 3 + [4] * 4 + [3] * 3
    assert dance["bar_onsets"][3:5] == [9.0, 13.0] and dance["total_beats"] == 33.0
    # 4/4 with a pickup of two eighths written as a short first bar
    assert noct["pickup_bar_beats"] == 1.0 and noct["bar_lengths"][1] == 1.0
    assert set(noct["bar_lengths"].values()) == {1.0, 4.0} and noct["common_bar_beats"] == 4.0
    assert noct["bar_onsets"][:3] == [0.0, 1.0, 5.0]


def test_fixture_repairs_are_recorded_with_file_and_row(fixture_pieces):
    noct = fixture_pieces["Nocturne in G"]
    rep = noct.meta["repairs"]
    assert len(rep) == 3
    assert rep[0].startswith("Nocturne in G.csv row 6: bowing 0 (undocumented)")
    assert rep[1].startswith("Nocturne in G.csv row 11: harmonic 3 (undocumented)")
    assert rep[2].startswith("Nocturne in G.csv row 14: position 14 is above")
    by = _by_row(noct)
    assert by[6].bow is None and not by[6].slurred
    assert by[11].harmonic == 2 and by[11].pitch > L.VIOLIN_HIGHEST_MIDI  # artificial: above the fingerboard
    assert by[14].position == L.N_POSITIONS - 1
    # a G-string passage (5th position) with one note written on the E string
    dance = fixture_pieces["Dance in D"]
    assert dance.meta["repairs"] == ["Dance in D.csv row 6: pitch 66 on the E string with position 5 "
                                     "finger 2 → G string"]
    assert {(n.string, n.position) for r, n in _by_row(dance).items() if r in (5, 6, 7)} == {(L.G, 4)}


def test_fixture_tied_note_is_moved_back(fixture_pieces):
    waltz = fixture_pieces["Waltz in A"]
    (rep,) = waltz.meta["repairs"]
    assert rep.startswith("Waltz in A.csv row 11: bar 5 beat 2 lies after bar 5 beat 0.5 (row 12)")
    assert rep.endswith("tied over the barline → bar 4")
    by = _by_row(waltz)
    bar4 = waltz.meta["bar_onsets"][2]
    assert by[11].onset == pytest.approx(bar4 + 2)  # beat 2 of bar 4, held 1.5 beats over the barline
    assert by[11].end == pytest.approx(by[12].onset) == pytest.approx(bar4 + 3.5)
    assert by[10].onset < by[11].onset < by[12].onset


def test_fixture_double_stops_pizz_harmonics_and_slurs(fixture_pieces):
    ds = {k: v.meta["double_stops"] for k, v in fixture_pieces.items()}
    assert ds == {"Dance in D": 4, "Nocturne in G": 1, "Waltz in A": 0}
    dance = _by_row(fixture_pieces["Dance in D"])
    assert [r for r, n in sorted(dance.items()) if n.pizz] == [31, 32, 33]
    assert all(dance[r].bow is None and not dance[r].slurred for r in (31, 32, 33))
    assert dance[34].onset == dance[35].onset == dance[36].onset  # the closing triple stop
    assert {dance[r].string for r in (34, 35, 36)} == {L.D, L.A, L.E}
    assert [dance[r].slurred for r in (15, 16, 17)] == [False, True, False]
    waltz, noct = _by_row(fixture_pieces["Waltz in A"]), _by_row(fixture_pieces["Nocturne in G"])
    assert waltz[23].harmonic == 1 and noct[16].harmonic == 1
    assert [r for r, n in sorted(waltz.items()) if n.slurred] == [4, 5, 13, 19, 20, 21]
    assert [r for r, n in sorted(noct.items()) if n.slurred] == [3, 8, 18, 19, 22, 23, 24]


def test_fixture_crlf_file_reads_as_its_lf_copy(fixture_pieces, tmp_path):
    src = FIXTURE_DIR / "Waltz in A.csv"
    raw = src.read_bytes()
    assert raw.count(b"\r\n") == raw.count(b"\n") == 26
    assert b"\r" not in (FIXTURE_DIR / "Dance in D.csv").read_bytes()
    lf = tmp_path / src.name
    lf.write_bytes(raw.replace(b"\r\n", b"\n"))
    a, b = fixture_pieces["Waltz in A"], read_ytvf(lf)
    assert a.notes == b.notes and a.meta["repairs"] == b.meta["repairs"]


# ----------------------------------------------------------------------------- synthetic files
def _row(pitch=69, bar=1, start=0.0, dur=1.0, string=3, pos=1, finger=0, bowing=1, harmonic=""):
    return f"{pitch},{bar},{start:g},{dur:g},{string},{pos},{finger},{bowing},{harmonic}"


# A-string first-position stops: (pitch, finger)
A_STOPS = [(69, 0), (71, 1), (73, 2), (74, 3)]


@pytest.fixture
def write(tmp_path):
    def _write(rows: list[str], name: str = "piece.csv", header: str | None = HEADER) -> Path:
        p = tmp_path / name
        lines = ([header] if header is not None else []) + rows
        p.write_text("\r\n".join(lines) + ("\r\n" if lines else ""))
        return p

    return _write


def _bar_rows(bar: int, beats: list[float], durs: list[float] | None = None, bowing: int = 1) -> list[str]:
    durs = durs or [1.0] * len(beats)
    return [_row(A_STOPS[i % 4][0], bar, b, d, finger=A_STOPS[i % 4][1], bowing=bowing)
            for i, (b, d) in enumerate(zip(beats, durs, strict=True))]


def test_codes_are_mapped(write):
    p = write([
        _row(55, 1, 0, 1, string=1, finger=0, bowing=1),
        _row(62, 1, 1, 1, string=2, finger=0, bowing=2),
        _row(69, 1, 2, 1, string=3, finger=0, bowing=3),
        _row(76, 2, 0, 1, string=4, finger=0, bowing=4),
        _row(78, 2, 1, 1, string=4, pos=1, finger=1, bowing=1, harmonic=1),
        _row(88, 2, 2, 1, string=4, pos=3, finger=4, bowing=2, harmonic=2),
    ])
    pc = read_ytvf(p)
    assert [n.string for n in pc.notes] == [L.G, L.D, L.A, L.E, L.E, L.E]
    assert [n.bow for n in pc.notes] == [L.DOWN, L.UP, None, None, L.DOWN, L.UP]
    assert [n.pizz for n in pc.notes] == [False, False, True, True, False, False]
    assert [n.harmonic for n in pc.notes] == [0, 0, 0, 0, 1, 2]
    assert pc.notes[5].position == 2 and pc.notes[5].finger == 4
    assert pc.notes[0].where == "piece.csv row 2"
    assert pc.name == "piece" and pc.source == "ytvf" and pc.meta["repairs"] == []


def test_undocumented_values_become_repairs(write):
    p = write([
        _row(69, 1, 0, 1, bowing=0),
        _row(69, 1, 1, 1, bowing=11),
        _row(88, 1, 2, 1, string=4, pos=14, finger=4, bowing=1),
        _row(93, 2, 0, 1, string=4, pos=5, finger=4, bowing=2, harmonic=3),
    ])
    pc = read_ytvf(p)
    assert [n.bow for n in pc.notes[:2]] == [None, None]
    assert pc.notes[2].position == L.N_POSITIONS - 1
    assert pc.notes[3].harmonic == 2
    rep = pc.meta["repairs"]
    assert any(r.startswith("piece.csv row 2: bowing 0") for r in rep)
    assert any(r.startswith("piece.csv row 3: bowing 11") for r in rep)
    assert any(r.startswith("piece.csv row 4: position 14") for r in rep)
    assert any(r.startswith("piece.csv row 5: harmonic 3") for r in rep)


@pytest.mark.parametrize("bad,what", [
    ("69,1,0,1,3,1,0,1", "expected 9 columns"),
    ("69,1,0,1,3,1,0,1,,", "expected 9 columns"),
    ("69,1,x,1,3,1,0,1,", "start must be a number"),
    ("69,1,0,0,3,1,0,1,", "duration must be > 0"),
    ("69,1,0,-1,3,1,0,1,", "duration must be > 0"),
    ("69.5,1,0,1,3,1,0,1,", "pitch must be a whole number"),
    ("69,1,0,1,5,1,0,1,", "string must be 1..4"),
    ("69,1,0,1,3,0,0,1,", "position must be"),
    ("69,1,0,1,3,1,5,1,", "finger must be"),
    ("69,1,0,1,3,1,0,7,", "bowing must be"),
    ("69,1,0,1,3,1,0,1,9", "harmonic must be"),
    ("69,1,-1,1,3,1,0,1,", "start must be ≥ 0"),
])
def test_malformed_row_names_file_and_row(write, bad, what):
    p = write([_row(69, 1, 0, 1), _row(71, 1, 1, 1, finger=1), bad], name="broken.csv")
    with pytest.raises(PieceError) as e:
        read_ytvf(p)
    assert "broken.csv" in str(e.value) and "row 4" in str(e.value) and what in str(e.value)


@pytest.mark.parametrize("pitch", [40, 54, 104, 130])
def test_pitch_outside_the_violin_range(write, pitch):
    p = write([_row(69, 1, 0, 1), _row(pitch, 1, 1, 1, string=4, pos=12, finger=4)])
    with pytest.raises(PieceError, match=r"piece\.csv row 3: pitch .* outside the violin range"):
        read_ytvf(p)


def test_harmonics_may_sound_above_the_fingerboard(write):
    pc = read_ytvf(write([_row(105, 1, 0, 1, string=4, pos=3, finger=4, harmonic=2)]))
    assert pc.notes[0].pitch == 105 and pc.notes[0].harmonic == 2
    with pytest.raises(PieceError, match="outside the violin range"):
        read_ytvf(write([_row(105, 1, 0, 1, string=4, pos=3, finger=4)]))


def test_pitch_below_its_string(write):
    # 66 written on the E string, 5th position finger 2: the G string fits → repaired
    p = write([_row(69, 1, 0, 1), _row(66, 1, 1, 1, string=4, pos=5, finger=2)])
    pc = read_ytvf(p)
    assert pc.notes[1].string == L.G and pc.notes[1].position == 4
    assert any("row 3" in r and "→ G string" in r for r in pc.meta["repairs"])
    with pytest.raises(PieceError, match=r"piece\.csv row 3: pitch 66 on the E string .*cannot be played"):
        read_ytvf(p, strict=True)
    # 66 on the A string as an open string: no string fits → left to the planner, or an error when strict
    p = write([_row(69, 1, 0, 1), _row(66, 1, 1, 1, string=3, pos=1, finger=0)])
    pc = read_ytvf(p)
    n = pc.notes[1]
    assert (n.string, n.position, n.finger) == (None, None, None)
    assert any("row 3" in r and "planner" in r for r in pc.meta["repairs"])
    with pytest.raises(PieceError, match=r"piece\.csv row 3: .*cannot be played"):
        read_ytvf(p, strict=True)


def test_open_string_on_the_wrong_string_is_moved(write):
    pc = read_ytvf(write([_row(62, 1, 0, 1, string=1, finger=0)]))
    assert pc.notes[0].string == L.D


def test_empty_and_header_only_files(write, tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    with pytest.raises(PieceError, match="empty.csv has no notes"):
        read_ytvf(empty)
    with pytest.raises(PieceError, match="header.csv has no notes"):
        read_ytvf(write([], name="header.csv"))
    with pytest.raises(PieceError, match="expected the header"):
        read_ytvf(write([_row()], header="pitch,bar,start,duration,string,position,finger,bowing,harmonic"))
    with pytest.raises(PieceError, match="cannot read"):
        read_ytvf(tmp_path / "missing.csv")


def test_pickup_within_a_full_bar(write):
    # 3/4: a one-beat pickup at beat 2 of bar 1, then full bars
    rows = _bar_rows(1, [2.0]) + _bar_rows(2, [0, 1, 2]) + _bar_rows(3, [0, 1, 2])
    pc = read_ytvf(write(rows))
    assert [n.onset for n in pc.notes] == [0, 1, 2, 3, 4, 5, 6]
    assert pc.meta["common_bar_beats"] == 3.0 and pc.meta["pickup_bar_beats"] is None


def test_pickup_written_as_a_short_first_bar(write):
    rows = _bar_rows(1, [0, 0.5], [0.5, 0.5]) + _bar_rows(2, [0, 1, 2]) + _bar_rows(3, [0, 1, 2])
    pc = read_ytvf(write(rows))
    assert [n.onset for n in pc.notes] == [0, 0.5, 1, 2, 3, 4, 5, 6]
    assert pc.meta["pickup_bar_beats"] == 1.0 and pc.meta["bar_lengths"][1] == 1.0


def test_meter_change_to_a_longer_bar(write):
    # 3/4 bars, a 4/4 passage (notes on beat 3), 3/4 again
    rows = []
    for b in range(1, 7):
        rows += _bar_rows(b, [0, 1, 2])
    for b in range(7, 12):
        rows += _bar_rows(b, [0, 1, 2, 3])
    rows += _bar_rows(12, [0, 2])  # a 4/4 bar whose notes need only 3 beats: it keeps its section's meter
    rows += _bar_rows(13, [0, 1, 2, 3])
    for b in range(14, 20):
        rows += _bar_rows(b, [0, 1, 2])
    pc = read_ytvf(write(rows))
    bl = pc.meta["bar_lengths"]
    assert pc.meta["common_bar_beats"] == 3.0
    assert [bl[b] for b in range(1, 20)] == [3] * 6 + [4] * 7 + [3] * 6
    first = {n.where: n.onset for n in pc.notes}
    assert first["piece.csv row 20"] == 18  # bar 7's downbeat
    assert first["piece.csv row 46"] == 18 + 7 * 4  # bar 14's downbeat


def test_meter_change_to_a_shorter_run(write):
    rows = []
    for b in range(1, 12):
        rows += _bar_rows(b, [0, 1, 2, 3])
    for b in range(12, 20):  # 8 full 2/4 bars
        rows += _bar_rows(b, [0, 1])
    rows += _bar_rows(20, [0, 1, 2, 3])
    pc = read_ytvf(write(rows))
    assert pc.meta["meter_runs"] == [(12, 19, 2.0)]
    assert pc.meta["total_beats"] == pytest.approx(11 * 4 + 8 * 2 + 4)


def test_a_few_short_bars_are_rests_not_a_meter_change(write):
    rows = []
    for b in range(1, 9):
        rows += _bar_rows(b, [0, 1, 2, 3] if b % 3 else [0, 1, 2])  # bars 3 and 6: a rest on beat 4
    pc = read_ytvf(write(rows))
    assert set(pc.meta["bar_lengths"].values()) == {4.0}
    assert pc.meta["total_beats"] == pytest.approx(32)


def test_missing_bar_gets_the_common_length(write):
    rows = _bar_rows(1, [0, 1, 2]) + _bar_rows(2, [0, 1, 2]) + _bar_rows(4, [0, 1, 2])
    pc = read_ytvf(write(rows))
    assert pc.meta["bar_lengths"][3] == 3.0
    assert pc.notes[6].onset == 9.0


def test_tied_note_written_in_the_next_bar(write):
    # 3/4: bar 1 beat 2 holds 1.5 beats into bar 2, but the file writes it as bar 2 beat 2
    rows = _bar_rows(1, [0, 1]) + [_row(73, 2, 2.0, 1.5, finger=2)] + _bar_rows(2, [0.5, 1, 2], [0.5, 1, 1])
    rows += _bar_rows(3, [0, 1, 2]) + _bar_rows(4, [0, 1, 2])
    pc = read_ytvf(write(rows))
    assert [n.onset for n in pc.notes][:6] == [0, 1, 2, 3.5, 4, 5]
    assert any("row 4" in r and "tied over the barline → bar 1" in r for r in pc.meta["repairs"])
    assert pc.meta["bar_lengths"] == {1: 3.0, 2: 3.0, 3: 3.0, 4: 3.0}


def test_held_note_on_another_string_does_not_lengthen_the_bar(write):
    rows = [_row(62, 1, 0, 3.5, string=2, finger=0)] + _bar_rows(1, [0.5, 1, 2], [0.5, 1, 1])
    rows += _bar_rows(2, [0, 1, 2]) + _bar_rows(3, [0, 1, 2])
    pc = read_ytvf(write(rows))
    assert pc.meta["bar_lengths"][1] == 3.0


def test_double_stop_shares_an_onset(write):
    rows = [_row(69, 1, 0, 1, string=3, finger=0), _row(76, 1, 0, 1, string=4, finger=0)]
    rows += _bar_rows(1, [1, 2])
    pc = read_ytvf(write(rows))
    assert pc.notes[0].onset == pc.notes[1].onset == 0
    assert {pc.notes[0].string, pc.notes[1].string} == {L.A, L.E}
    assert pc.meta["double_stops"] == 1


def test_slurs_and_retakes(write):
    rows = [
        _row(69, 1, 0, 1, bowing=1),                      # down
        _row(71, 1, 1, 1, finger=1, bowing=1),            # down, no gap → slurred
        _row(73, 1, 2, 0.5, finger=2, bowing=2),          # up → new stroke
        _row(74, 1, 3, 1, finger=3, bowing=2),            # up after a half-beat rest → retake
        _row(69, 2, 0, 1, bowing=2),                      # up, contiguous → slurred
        _row(69, 2, 1, 1, bowing=3),                      # pizz
        _row(71, 2, 2, 1, finger=1, bowing=1),            # down after pizz → new stroke
        _row(73, 2, 3, 1, finger=2, bowing=0),            # unknown bow → not slurred
    ]
    pc = read_ytvf(write(rows))
    assert [n.slurred for n in pc.notes] == [False, True, False, False, True, False, False, False]


def test_chord_notes_share_the_slur(write):
    rows = [_row(69, 1, 0, 1, bowing=1), _row(62, 1, 1, 1, string=2, bowing=1), _row(69, 1, 1, 1, bowing=1)]
    pc = read_ytvf(write(rows))
    assert [n.slurred for n in pc.notes] == [False, True, True]


def test_note_sounding_into_the_next_on_its_string_is_cut(write):
    rows = [_row(69, 1, 0, 3, bowing=1), _row(71, 1, 1, 1, finger=1, bowing=2), _row(73, 1, 2, 1, finger=2)]
    pc = read_ytvf(write(rows))
    assert pc.notes[0].duration == 1.0
    assert any("row 2" in r and "sound into the next note" in r for r in pc.meta["repairs"])


def test_rows_out_of_time_order_are_refused(write):
    rows = _bar_rows(2, [0, 1]) + _bar_rows(1, [0])
    with pytest.raises(PieceError, match=r"row 4: .*expected rows in time order"):
        read_ytvf(write(rows))


def test_list_ytvf_skips_other_files(tmp_path):
    for n in ("b.csv", "a.csv", "COLUMNS.md", "notes.txt"):
        (tmp_path / n).write_text(HEADER)
    assert [p.name for p in list_ytvf(tmp_path)] == ["a.csv", "b.csv"]
    with pytest.raises(FileNotFoundError, match="expected a directory"):
        list_ytvf(tmp_path / "nope")


def test_bar_onsets_give_the_downbeats(real):
    mozart = real["Mozart Minuet"].meta
    assert mozart["bar_onsets"][:3] == [1.0, 4.0, 7.0]  # one-beat pickup in 3/4, left out
    for pc in real.values():
        b = pc.meta["bar_onsets"]
        assert b == sorted(b) and b[0] >= 0 and len(b) >= 8
        assert b[-1] <= pc.meta["total_beats"]
