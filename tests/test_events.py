"""Bow and string change events (realtime.events), through the OSC output, and their scoring
(offline_train.event_eval)."""

import numpy as np
import pytest
from test_evaluate import score_tiny_split

from models import labels as L
from offline_train import event_eval as EE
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


def test_streaming_equals_the_whole_array_form_and_reset_starts_again():
    rng = np.random.default_rng(3)
    codes = np.stack([rng.integers(0, 3, 400), rng.integers(0, 5, 400), rng.integers(0, 5, 400),
                      rng.integers(0, 13, 400)], axis=1)
    holds = HoldConfig().frames(60)
    whole = held(codes, holds)
    hs = HeldState(holds)
    assert np.array_equal(np.array([hs.push(c) for c in codes]), whole)
    hs.reset()
    assert hs.push(codes[0])[0] == (codes[0, 0] if holds[0] == 1 else -1)


def test_hold_settings_in_ms_become_frames_and_are_checked():
    assert HoldConfig().frames(60) == (2, 3, 1, 1)  # 17 ms: one frame more, 33 ms: two
    assert HoldConfig(0, 0).frames(60) == (1, 1, 1, 1)
    assert HoldConfig(100, 50).frames(30) == (4, 3, 1, 1)
    for bad in (-1.0, float("nan"), 5000.0):
        with pytest.raises(ValueError, match="event hold in ms"):
            HoldConfig(bow_ms=bad)
    with pytest.raises(ValueError, match="hold lengths"):
        HeldState((0, 1, 1, 1))


def test_the_command_on_a_tiny_dataset(tmp_path, test_models, capsys):
    res = score_tiny_split(EE.main, tmp_path, test_models[0])
    assert res["takes"] == 2
    for head in EV.EVENT_HEADS:
        r = res[head]
        assert r["raw"]["hold_ms"] == 0 and r["held"]["hold_ms"] == getattr(HoldConfig(), f"{head}_ms")
        assert r["raw"]["true_changes"] == r["held"]["true_changes"] > 0
        assert r["held"]["events"] <= r["raw"]["events"]  # holding never adds events
        assert len(r["tuned"]) == len(EE.HOLDS_MS) and r["tuned"][0]["f1"] >= r["tuned"][-1]["f1"]
    assert "bow held (hold 17 ms): F1" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no .npz files"):
        EE.main(["--data", str(tmp_path), "--split", "test"])
