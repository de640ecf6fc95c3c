import numpy as np
import pytest

from models import labels as L
from offline_train.dataset.performance import frame_labels, interpret
from offline_train.dataset.score import Note, Piece, PieceError


def _piece():
    notes = []
    bows = [L.DOWN, L.UP, L.DOWN, L.DOWN, L.UP, L.DOWN]
    for i, b in enumerate(bows):
        notes.append(Note(69 + 2 * i, onset=float(i), duration=1.0, string=L.A, position=0,
                          finger=min(i, 4), bow=b, slurred=(i == 3)))
    # a double stop after a rest, then a pizz note
    notes.append(Note(62, 7.0, 2.0, string=L.D, position=0, finger=0, bow=L.UP))
    notes.append(Note(69, 7.0, 2.0, string=L.A, position=0, finger=0, bow=L.UP))
    notes.append(Note(76, 9.0, 1.0, string=L.E, position=0, finger=0, pizz=True))
    return Piece("unit", "test", notes, tempo_bpm=90.0)


def test_interpretation_is_seeded_and_consistent():
    a, b, c = interpret(_piece(), seed=3), interpret(_piece(), seed=3), interpret(_piece(), seed=4)
    assert [n.start for n in a.notes] == [n.start for n in b.notes]
    assert [n.start for n in a.notes] != [n.start for n in c.notes]
    starts = [n.start for n in a.notes]
    assert starts == sorted(starts) and a.duration > a.notes[-1].end
    # the slurred note continues the bow: no new stroke, previous note legato into it
    assert a.notes[3].new_stroke is False and a.notes[2].end == pytest.approx(a.notes[3].start)
    assert a.notes[2].new_stroke and a.notes[1].end < a.notes[2].start  # détaché gap
    chord = [n for n in a.notes if n.chord]
    assert len(chord) == 2 and chord[0].chord == chord[1].chord and chord[0].start == chord[1].start
    assert a.notes[-1].pizz and a.notes[-1].bow is None
    assert any(n.vibrato_rate > 0 for n in a.notes)
    assert all(n.vibrato_rate == 0 for n in a.notes if n.finger == L.OPEN)


def test_frame_labels_follow_the_notes():
    perf = interpret(_piece(), seed=1)
    fps = 60
    T = int(perf.duration * fps)
    lab = frame_labels(perf, T, fps)
    assert lab.shape == (T, 4) and lab.dtype == np.int8
    L.check_labels(lab)
    t = (np.arange(T) + 1) / fps
    lead = perf.notes[0].start
    assert np.all(lab[t < lead] == L.NONE_ROW)
    assert np.all(lab[t > perf.notes[-1].end + 0.2] == L.NONE_ROW)
    mid = lambda n: int(round((n.start + n.end) / 2 * fps)) - 1  # noqa: E731
    for n in perf.notes:
        row = lab[mid(n)]
        if n.chord:
            top = max((m for m in perf.notes if m.chord == n.chord), key=lambda m: m.pitch)
            assert row[1] == top.string
        else:
            assert tuple(row[1:]) == (n.string, n.finger, n.position)
        assert row[0] == (L.NONE["bow"] if n.pizz else n.bow)
    # short bow-change gaps are bridged: no "none" flicker inside the first phrase
    first_phrase = (t >= perf.notes[0].start) & (t < perf.notes[5].end)
    assert np.all(lab[first_phrase, 1] == L.A)


def test_incomplete_piece_refused():
    p = _piece()
    p.notes[0].string = None
    with pytest.raises(PieceError, match="plan"):
        interpret(p)
    with pytest.raises(PieceError, match="no notes"):
        interpret(Piece("empty", "test", []))
