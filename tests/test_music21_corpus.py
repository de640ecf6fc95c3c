"""music21 corpus reader: listing from file heads, reading real corpus items into Pieces."""

from __future__ import annotations

import time

import numpy as np
import pytest

from models import labels as L
from offline_train.dataset import planner
from offline_train.dataset.readers import music21_corpus as M
from offline_train.dataset.score import PieceError

RYAN = "ryansMammoth/AfterTheHareReel.abc#1"  # slurs, up/down-bow marks, a mid-tune pickup, 2/4
ONEILL = "oneills1850/1476-1555.abc#1489"  # slurs around triplets that music21 leaves open
QUARTET = "mozart/k80/movement1.mxl#violin1"


@pytest.fixture(scope="module")
def catalogue() -> tuple[str, ...]:
    return M._catalogue()


def test_listing_is_fast_deterministic_and_complete(catalogue):
    M._catalogue.cache_clear()
    t0 = time.perf_counter()
    first = M.list_music21(50, seed=3)
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0, f"listing took {elapsed:.1f} s"
    assert first == M.list_music21(50, seed=3)
    assert first != M.list_music21(50, seed=4)
    assert M.list_music21(20, seed=3) == first[:20]
    assert len(set(first)) == 50
    collections = {i.split("/", 1)[0] for i in catalogue}
    assert {"ryansMammoth", "oneills1850", "haydn", "mozart", "beethoven"} <= collections
    assert sum(i.startswith("ryansMammoth/") for i in catalogue) > 1000
    assert sum(i.startswith("oneills1850/") for i in catalogue) > 1500
    quartets = [i for i in catalogue if i.endswith("#" + M.VIOLIN1)]
    assert len(quartets) >= 30
    assert not any("k545" in i for i in quartets)  # a piano sonata: no violin part
    assert not any(i.endswith(".krn#violin1") for i in quartets)  # MusicXML preferred where both exist
    numbers = [i.rsplit("#", 1)[1] for i in catalogue if i.startswith("oneills1850/")]
    assert len(numbers) == len(set(numbers))  # overlapping O'Neill files list each tune once
    assert M.list_music21(0) == [] and len(M.list_music21(10**6)) == len(catalogue)


def test_fiddle_tune_reads_with_slurs_bows_and_bars():
    pc = M.read_music21(RYAN)
    assert pc.source == "music21" and pc.name == RYAN
    assert len(pc.notes) >= M.MIN_NOTES
    on = np.array([n.onset for n in pc.notes])
    assert on[0] == 0.0 and np.all(np.diff(on) >= 0)
    assert all(n.duration > 0 for n in pc.notes)
    assert all(L.VIOLIN_LOWEST_MIDI <= n.pitch <= L.VIOLIN_HIGHEST_MIDI for n in pc.notes)
    # "vEAcA "4"eAcA | EAc"4"e (dB).B2 |": a down-bow E4 first, the B4 of "(dB)" slurred to the D5
    assert pc.notes[0].bow == L.DOWN and pc.notes[0].pitch == 64
    assert [n.pitch for n in pc.notes[12:14]] == [74, 71]
    assert pc.notes[13].slurred and not pc.notes[12].slurred
    assert sum(n.slurred for n in pc.notes) == 3  # (dB), (cA), (BA)
    assert pc.meta["time_signature"] == "2/4" and pc.tempo_bpm is None
    bars = np.array(pc.meta["bar_onsets"])
    assert bars[0] == 0.0 and np.allclose(np.diff(bars)[:7], 2.0)
    # "|:ue2|" starts the second half: an up-bow pickup that is no downbeat
    up = [n for n in pc.notes if n.bow == L.UP]
    assert up and not np.isclose(bars, up[0].onset).any()
    assert np.isclose(bars, up[0].onset + 0.5).any()
    assert all(n.where.startswith(RYAN + " bar ") for n in pc.notes)
    # no overlaps: a note ends at or before the next onset
    ends = np.array([n.end for n in pc.notes])
    later = [on[on > o + 1e-9] for o in on]
    assert all(e <= lt[0] + 1e-9 for e, lt in zip(ends, later, strict=True) if lt.size)


def test_runaway_slurs_are_dropped():
    pc = M.read_music21(ONEILL)
    assert pc.meta["dropped_slurs"] > 0
    assert sum(n.slurred for n in pc.notes) < 0.5 * len(pc.notes)


def test_quartet_first_violin_plans():
    pc = M.read_music21(QUARTET)
    assert pc.meta["time_signature"] == "3/4"
    assert len(pc.notes) > 200 and sum(n.slurred for n in pc.notes) > 20
    assert max(n.pitch for n in pc.notes) > 84  # the first violin, not the viola or cello
    planned = planner.plan(pc, seed=0)
    assert planned.complete()
    for n in planned.notes:
        assert (n.string, n.position, n.finger) in planner.fingering_candidates(n.pitch)


def test_chords_keep_two_playable_notes():
    assert M._chord_pitches([55, 62, 71]) == ([62, 71], 1)  # top two, playable on D and A
    kept, dropped = M._chord_pitches([60, 61, 88])  # E6 with C4 or C#4: no double stop
    assert kept == [88] and dropped == 2
    assert M._chord_pitches([69, 69]) == ([69], 1)


def test_range_fitting():
    low_tune = np.array([50, 52, 55, 57, 59, 62, 64, 66])  # a tune written an octave low
    out, shift, folded = M._fit_range(low_tune, "x")
    assert shift == 12 and folded == 0 and out.min() >= L.VIOLIN_LOWEST_MIDI
    out, shift, folded = M._fit_range(np.array([54] + [70] * 20), "x")
    assert shift == 12 and folded == 0  # an octave shift keeps the melody whole
    wide = np.array([54] + [95] * 20)  # no octave shift fits: the odd note moves alone
    out, shift, folded = M._fit_range(wide, "x")
    assert shift == 0 and folded == 1 and out[0] == 66
    with pytest.raises(PieceError, match="does not fit"):
        M._fit_range(np.array([40, 41, 43, 110, 112, 113, 60, 61]), "x")


def test_bad_identifiers_raise():
    with pytest.raises(PieceError, match="catalogue"):
        M.read_music21("ryansMammoth/NoSuchTune.abc#1")
    with pytest.raises(PieceError, match="identifier"):
        M.read_music21("ryansMammoth/AcaciaReel.abc")
    with pytest.raises(PieceError):
        M.list_music21(-1)


def test_twenty_listed_pieces_read_and_plan():
    t0 = time.perf_counter()
    ok = 0
    for ident in M.list_music21(20, seed=0):
        try:
            pc = M.read_music21(ident)
        except PieceError:
            continue
        ok += 1
        assert planner.plan(pc, seed=1).complete()
    assert ok >= 18
    assert time.perf_counter() - t0 < 15.0
