"""offline_train.evaluation.held_out_timbre: its counting on known codes, and the whole measurement (the
engine streamed over a held-out-timbre build, beside the pitch rule) on a tiny synthetic build."""

import json

import numpy as np
import pytest
from conftest import FIXTURES, REPO

from models import labels as L
from offline_train.dataset import build as B
from offline_train.evaluation import held_out_timbre as HT

MODEL = REPO / "models" / "pretrained" / "default.onnx"
N = L.NONE_ROW.tolist()  # bow, string, finger, position "none"


def rows(*codes):
    return np.array(codes, dtype=np.int8)


def test_changes_count_every_code_change_and_those_while_playing():
    c = rows([1, L.A, 1, 0], [1, L.A, 1, 0], N, [0, L.D, 1, 0], [0, L.D, 2, 1], [0, L.D, 2, 1])
    every, playing = HT.changes(c)
    # bow 1→none→0; string A→none→D; finger 1→none→1→2; position 0→none→0→1
    assert dict(zip(L.HEADS, every.tolist(), strict=True)) == {"bow": 2, "string": 2, "finger": 3,
                                                               "position": 3}
    assert dict(zip(L.HEADS, playing.tolist(), strict=True)) == {"bow": 0, "string": 0, "finger": 1,
                                                                 "position": 1}
    assert HT.changes(c[:1])[0].tolist() == [0, 0, 0, 0]


def test_scores_count_labelled_frames_notes_and_change_ratios():
    fps = 10
    lab = rows(*([[1, L.A, 1, 0]] * 10 + [N] * 5 + [[0, L.D, 2, 1]] * 5))
    notes = np.zeros((2, len(B.NOTE_COLUMNS)))
    notes[0, :6] = [0.0, 0.95, 71, L.A, 0, 1]  # start, end, pitch, string, position, finger
    notes[1, :6] = [1.5, 1.95, 67, L.D, 1, 2]
    notes[:, B.NOTE_COLUMNS.index("bow")] = [1, 0]
    flicker = lab.copy()
    flicker[2:4, 1] = L.E  # two frames on the wrong string: two more changes, 2 of 15 frames wrong
    rule = np.tile(np.int8(N), (20, 1))  # the rule hears nothing
    rec = HT.score_codes(lab, notes, fps, {"engine": flicker, "network": lab, "rule": rule})
    assert rec["counted"]["string"] == 15 and rec["seconds"] == 2.0
    assert rec["correct"]["engine"]["string"] == 13 and rec["correct"]["network"]["string"] == 15
    assert rec["correct"]["rule"]["string"] == 0
    assert rec["notes"]["string"] == 2 and rec["note_correct"]["engine"]["string"] == 2  # majority still A
    assert rec["changes"]["labels"]["string"] == 2 and rec["changes"]["engine"]["string"] == 4
    rec["source"] = "ytvf"
    p = HT.pool([rec, rec])
    assert p["frame_acc"]["engine"]["string"] == pytest.approx(13 / 15, abs=1e-4)
    assert p["frame_acc"]["network"]["string"] == 1.0 and p["frame_acc"]["rule"]["string"] == 0.0
    assert p["change_rate"]["labels"]["string"] == 1.0  # 4 changes in 4 s
    assert p["change_ratio"]["engine"]["string"] == 2.0 and p["change_ratio"]["network"]["string"] == 1.0
    assert p["playing_change_ratio"]["engine"]["string"] is None  # the labels never change while playing
    g = HT.goals(p)
    assert g["accuracy"]["string"]["target"] == 0.1 and g["accuracy"]["string"]["met"]
    assert not g["change"]["string"]["met"] and not g["all_met"]
    assert g["change"]["finger"]["met"] and g["change"]["finger"]["ratio"] == 1.0


@pytest.fixture(scope="module")
def held_out_build(tmp_path_factory):
    """A held-out-timbre build of the three fixture pieces (its test split: one piece, three takes), from a
    synthetic sample library and synthetic rooms."""
    from test_augment import write_rooms
    from test_render_sampler import write_library

    real = tmp_path_factory.mktemp("real")
    write_library(real / "iowa_violin")
    write_rooms(real / "rooms")
    out = tmp_path_factory.mktemp("held_out_timbre")
    assert B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--held-out-timbre", "--real",
                   str(real), "--room-holdout", "room_00,room_01", "--seed", "7", "--jobs", "1"]) == 0
    return out


def test_the_engine_and_the_rule_scored_on_a_held_out_timbre_build(held_out_build, tmp_path, capsys):
    from offline_train.evaluation.evaluate import open_model_file, pitch_lowest_position, stream_model_file
    from offline_train.training.data import load_take

    out = tmp_path / "hot.json"
    assert HT.main(["--data", str(held_out_build), "--model", str(MODEL), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "frame accuracy" in printed and "code changes per second" in printed and "goals" in printed
    res = json.loads(out.read_text())
    files = sorted((held_out_build / "test").glob("*.npz"))
    assert res["build"] == {"held_out_timbre": True, "sampler_notes": "held-out", "rooms": "held-out",
                            "rooms_used": res["build"]["rooms_used"]}
    assert set(res["build"]["rooms_used"]) <= {"room_00", "room_01"}
    p = res["pooled"]
    assert p["takes"] == len(files) == 3 and len(res["per_take"]) == 3
    for who in HT.ANSWERS:
        for h in L.HEADS:
            assert 0.0 <= p["frame_acc"][who][h] <= 1.0 and 0.0 <= p["note_acc"][who][h] <= 1.0
    # one take recomputed by hand: the engine's codes as stream_model_file gives them, the rule's as
    # pitch_lowest_position does, on frames whose label is not none
    take = load_take(files[0])
    with np.load(files[0]) as z:
        audio, sr, mel = z["audio"], int(z["sr"]), z["mel"]
    streamed = stream_model_file(open_model_file(MODEL, 60), take, audio, sr)
    rule = pitch_lowest_position(audio, sr, len(take), 60, mel=mel)
    rec = next(r for r in res["per_take"] if r["name"] == files[0].stem)
    s = L.HEADS.index("string")
    lab = take.labels[:, s]
    on = lab != L.NONE["string"]
    assert rec["counted"]["string"] == int(on.sum()) > 0
    assert rec["correct"]["engine"]["string"] == int((streamed.codes()[on, s] == lab[on]).sum())
    assert rec["correct"]["rule"]["string"] == int((rule[on, s] == lab[on]).sum())
    raw = np.argmax(streamed.posteriors["string"], axis=1)
    assert rec["changes"]["network"]["string"] == int(np.count_nonzero(raw[1:] != raw[:-1]))
    assert rec["changes"]["labels"]["string"] == int(np.count_nonzero(lab[1:] != lab[:-1]))
    assert rec["room"] in ("room_00", "room_01") and rec["sound"].startswith("sampler:")


def test_a_build_without_takes_is_a_clear_error(tmp_path, capsys):
    assert HT.main(["--data", str(tmp_path), "--model", str(MODEL)]) == 2
    err = capsys.readouterr().err
    assert "does not mark a held-out-timbre build" in err and "no test takes" in err


def test_the_decoder_replayed_over_cached_takes_is_the_engines_decoding(held_out_build, tmp_path, capsys):
    """offline_train.evaluation.decoder_tuning: a take streamed once, the decoder replayed over its frames
    for other settings; the replay of the engine's settings is the engine's own codes, frame for frame."""
    from offline_train.evaluation import decoder_tuning as DT
    from realtime.fingering import DecoderConfig

    cache, out = tmp_path / "cache.npz", tmp_path / "grid.json"
    argv = ["--data", str(held_out_build), "--split", "test", "--model", str(MODEL), "--cache", str(cache),
            "--out", str(out), "--grid", "min_note_s=0,0.05", "crossing=0.6,3"]
    assert DT.main(argv) == 0
    captured = capsys.readouterr()
    assert "streamed 3/3" in captured.err and cache.is_file()
    rows = json.loads(out.read_text())["rows"]
    assert [r["settings"] for r in rows] == [{"min_note_s": "0", "crossing": "0.6"},
                                            {"min_note_s": "0", "crossing": "3"},
                                            {"min_note_s": "0.05", "crossing": "0.6"},
                                            {"min_note_s": "0.05", "crossing": "3"}]
    recs = DT.load_cache(cache, DT._cache_key(MODEL, sorted((held_out_build / "test").glob("*.npz")), None))
    assert recs is not None and len(recs) == 3
    for r in recs:
        np.testing.assert_array_equal(DT.replay(r), r["engine"])  # the engine streamed the default
        assert len(r["labels"]) == len(r["pitch_hz"]) == len(r["post_string"]) == len(r["rule"])
    # the default row scored from the replay equals held_out_timbre's scoring of the streamed engine
    hot = HT.main(["--data", str(held_out_build), "--model", str(MODEL), "--out", str(tmp_path / "h.json")])
    assert hot == 0
    p = json.loads((tmp_path / "h.json").read_text())["pooled"]
    row = DT.summary_row({}, DT.score_setting(recs, {k: repr(v) for k, v in vars(DecoderConfig()).items()}))
    for h in HT.GOAL_HEADS:
        assert row["frame_acc"][h] == p["frame_acc"]["engine"][h]
        assert row["change_ratio"][h] == p["change_ratio"]["engine"][h]
        assert row["rule_frame_acc"][h] == p["frame_acc"]["rule"][h]
    # a second run reads the cache; a bad setting is refused before any streaming
    capsys.readouterr()
    assert DT.main(argv[:-3]) == 0
    assert "3 takes from" in capsys.readouterr().err
    assert DT.main([*argv[:-3], "--grid", "shift=-1"]) == 2
    assert "shift must be a finite number >= 0" in capsys.readouterr().err
    assert DT.main([*argv[:-3], "--grid", "shift"]) == 2
    assert "expected NAME=V1,V2" in capsys.readouterr().err
    # without the rule (its pYIN is the slow part): a cache of its own, the same engine figures
    bare = tmp_path / "bare.json"
    assert DT.main(["--data", str(held_out_build), "--split", "test", "--model", str(MODEL), "--cache",
                    str(tmp_path / "bare.npz"), "--no-rule", "--out", str(bare)]) == 0
    (only,) = json.loads(bare.read_text())["rows"]
    assert only["rule_frame_acc"] is None and only["frame_acc"] == row["frame_acc"]
