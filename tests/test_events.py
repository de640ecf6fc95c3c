"""Bow and string change events (realtime.events), through the OSC output, and their scoring
(offline_train.evaluation.event_eval)."""

import numpy as np
import pytest
from test_evaluate import score_tiny_split

from models import labels as L
from offline_train.evaluation import event_eval as EE
from realtime import events as EV
from realtime.events import HeldState, HoldConfig, changes, held

UP, DOWN, NO_BOW = 0, 1, L.NONE["bow"]
E, A, NO_STRING = 0, 1, L.NONE["string"]


def _codes(bow, string):
    return np.array([[b, s, 0, 0] for b, s in zip(bow, string, strict=True)])


def test_a_change_counts_once_it_has_held():
    holds = (3, 2, 1, 1)
    bow = [UP, UP, UP, DOWN, UP, UP, DOWN, DOWN, DOWN, DOWN, NO_BOW, NO_BOW, NO_BOW]
    string = [A, A, E, A, A, E, E, E, E, E, NO_STRING, NO_STRING, NO_STRING]
    h = held(_codes(bow, string), holds)
    # nothing is held before a code has held (-1); the one-frame DOWN at 3 never takes over
    assert h[:, 0].tolist() == [-1, -1, UP, UP, UP, UP, UP, UP, DOWN, DOWN, DOWN, DOWN, NO_BOW]
    assert h[:, 1].tolist() == [-1, A, A, A, A, A, E, E, E, E, E, NO_STRING, NO_STRING]
    assert h[:, 2].tolist() == [0] * 13  # hold 1: the frame codes themselves
    # the events: the first held value, then each change to a direction or string (none sends nothing)
    assert np.nonzero(changes(h, "bow"))[0].tolist() == [2, 8]
    assert np.nonzero(changes(h, "string"))[0].tolist() == [1, 6]
    # without a hold every flicker is an event
    raw = held(_codes(bow, string), (1, 1, 1, 1))
    assert np.nonzero(changes(raw, "bow"))[0].tolist() == [0, 3, 4, 6]


def test_a_heard_onset_shortens_the_hold_for_its_window():
    holds, fast, window = (4, 3, 1, 1), (1, 2, 1, 1), 3  # an onset: the bow at once, the string after 2
    bow = [UP, UP, UP, UP, DOWN, UP, UP, DOWN, DOWN, UP, UP, UP, UP]
    string = [A] * 7 + [E, E, E, A, A, A]
    on = np.zeros(13, bool)
    on[7] = True  # frames 7, 8, 9 are within the onset's window
    h = held(_codes(bow, string), holds, fast, window, on)
    # the one-frame DOWN at 4 (no onset) never takes over; DOWN at 7 comes with the onset: at once;
    # UP from 9 is still in the window: at once too; the string: E after 2 frames (8), A, away from the
    # onset, after 3 (12)
    assert h[:, 0].tolist() == [-1, -1, -1, UP, UP, UP, UP, DOWN, DOWN, UP, UP, UP, UP]
    assert h[:, 1].tolist() == [-1, -1, A, A, A, A, A, A, E, E, E, E, A]
    assert np.array_equal(held(_codes(bow, string), holds, fast, window, np.zeros(13, bool)),
                          held(_codes(bow, string), holds))  # no onset: the plain hold
    # a fast hold is never longer than the hold
    assert HeldState((2, 1, 1, 1), (5, 5, 1, 1), 3).fast == (2, 1, 1, 1)


def test_streaming_equals_the_whole_array_form_and_reset_starts_again():
    rng = np.random.default_rng(3)
    codes = np.stack([rng.integers(0, 3, 400), rng.integers(0, 5, 400), rng.integers(0, 5, 400),
                      rng.integers(0, 13, 400)], axis=1)
    on = rng.random(400) < 0.05
    holds, fast, window = HoldConfig().frames(60)
    whole = held(codes, holds, fast, window, on)
    hs = HeldState(holds, fast, window)
    assert np.array_equal(np.array([hs.push(c, o) for c, o in zip(codes, on, strict=True)]), whole)
    hs.reset()
    assert hs.push(codes[0])[0] == -1  # nothing has held yet


def test_hold_settings_in_ms_become_frames_and_are_checked():
    # 117 ms: 7 frames more; near an onset the bow at once, the string after 2 more; the window 6 frames
    assert HoldConfig().frames(60) == ((8, 8, 1, 1), (1, 3, 1, 1), 6)
    assert HoldConfig(0, 0).frames(60) == ((1, 1, 1, 1), (1, 1, 1, 1), 6)  # 0: the raw codes
    assert HoldConfig(100, 50, 0, 0, 200).frames(30) == ((4, 3, 1, 1), (1, 1, 1, 1), 6)
    for bad in (-1.0, float("nan"), 5000.0):
        with pytest.raises(ValueError, match="event hold bow_ms in ms"):
            HoldConfig(bow_ms=bad)
    with pytest.raises(ValueError, match="onset_window_ms"):
        HoldConfig(onset_window_ms=-5)
    with pytest.raises(ValueError, match="hold lengths"):
        HeldState((0, 1, 1, 1))
    with pytest.raises(ValueError, match="onset window"):
        HeldState((1, 1, 1, 1), window=-1)


def test_the_command_on_a_tiny_dataset(tmp_path, test_models, capsys):
    res = score_tiny_split(EE.main, tmp_path, test_models[0], ["--plot", str(tmp_path / "events.png")])
    assert (tmp_path / "events.png").stat().st_size > 10_000
    assert res["takes"] == 2
    default = HoldConfig()
    for head in EV.EVENT_HEADS:
        r = res[head]
        assert r["raw"]["hold_ms"] == 0 and r["held"]["hold_ms"] == getattr(default, f"{head}_ms")
        assert r["held"]["onset_ms"] == getattr(default, f"{head}_onset_ms") and r["plain"]["window_ms"] == 0
        assert r["raw"]["true_changes"] == r["plain"]["true_changes"] == r["held"]["true_changes"] > 0
        assert r["held"]["events"] <= r["raw"]["events"] and r["plain"]["events"] <= r["raw"]["events"]
        n_grid = len(EE.TUNE_GRID["hold_ms"]) * len(EE.TUNE_GRID["onset_ms"]) * len(EE.TUNE_GRID["window_ms"])
        assert len(r["tuned"]) == n_grid and r["tuned"][0]["f1"] >= r["tuned"][-1]["f1"]
    assert "bow held (hold 117 ms, 0 ms within 100 ms of an onset): F1" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no .npz files"):
        EE.main(["--data", str(tmp_path), "--split", "test"])
