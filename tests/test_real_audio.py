"""offline_train.evaluation.real_audio: its scoring on known cases; the shipped model on real recordings."""

import json

import numpy as np
from conftest import data_dir

from models import labels as L
from offline_train.evaluation import real_audio as RA

NONE_S = L.NONE["string"]


def codes(string, position, finger, n=1):
    return np.tile([0, string, finger, position], (n, 1))


def test_a_note_is_on_the_string_heard_most_over_its_pitched_frames():
    c = np.concatenate([codes(L.A, 0, 1, 3), codes(L.D, 4, 3, 5), codes(NONE_S, 12, 5, 4)])
    pitch = np.r_[np.full(3, 494.0), np.full(5, 494.0), np.zeros(4)]
    assert RA.note_string(c, pitch) == L.D
    # frames without a heard pitch do not count while there are some with one
    pitch[:3], pitch[3:8] = 494.0, 0.0
    assert RA.note_string(c, pitch) == L.A
    assert RA.note_string(codes(NONE_S, 12, 5, 6), np.zeros(6)) == NONE_S
    assert RA.rule_string(np.full(10, 196.0)) == L.G and RA.rule_string(np.full(4, 880.0)) == L.E
    assert RA.rule_string(np.zeros(4)) == NONE_S


def test_the_reference_is_put_on_the_engine_grid_and_consistency_allows_a_semitone():
    ref = np.array([[0.100, 440.0], [0.1058, 440.0], [0.1116, 466.2], [0.500, 220.0]])
    times = np.array([0.05, 0.1, 0.11, 0.3, 0.5])
    on = RA.reference_on_grid(ref, times)
    assert on[0] == 0 and on[3] == 0 and on[4] == 220.0 and 440 <= on[2] <= 466.2 and on[1] == 440.0
    c = np.concatenate([codes(L.A, 0, 0), codes(L.A, 0, 3), codes(L.E, 0, 0), codes(NONE_S, 12, 5)])
    f = np.array([440.0, 440.0, 440.0, 440.0])  # A4: open A plays it; the A string's ring finger (C#5–D5)
    # does not, nor open E, nor "none"
    assert RA.consistent(c, f).tolist() == [True, False, False, False]
    assert RA.consistent(codes(L.A, 0, 1), np.array([466.2])).tolist() == [True]  # B♭4 ± 1 ∋ B4
    assert RA.consistent(codes(L.A, 0, 1), np.array([0.0])).tolist() == [False]
    # a frame is playable when its nearest semitone ± 1 reaches open G (G3) … G7
    f = 440.0 * 2 ** ((np.array([54.0, 53.4, 52.0, 55.0, 104.0, 105.0]) - 69) / 12)
    assert RA.playable(np.r_[f, 0.0]).tolist() == [True, False, False, True, True, False, False]


def test_the_shipped_model_on_real_notes_and_a_real_phrase(tmp_path):
    real = data_dir("real/iowa_violin").parent
    data_dir("real/coler2011_violin")
    out = tmp_path / "real"
    assert RA.main(["--model", "models/pretrained/default.onnx", "--real", str(real), "--out", str(out),
                    "--plot", str(out)]) == 0
    res = json.loads((out / "real_audio.json").read_text())
    rn, rp = res["real_notes"], res["real_phrases"]
    assert rn["n"] == 58 and rn["n_held_out"] == 19 and len(rn["notes"]) == 58
    assert sum(sum(row.values()) for row in rn["confusion"].values()) == 58
    # the tracker hears the real phrases (measured 0.951 pooled); the decoded fingering plays the note on
    # most voiced frames (0.91 pooled); a third of violin_4 (E3) lies over a semitone below the violin's
    # open G, where no fingering can: the ceiling; on the playable frames 0.97 (0.95–0.99 per phrase)
    assert rp["raw_pitch_acc"] > 0.88 and rp["consistency"] > 0.85
    assert 0.93 < rp["ceiling"] < 0.95 and rp["phrases"]["violin_4"]["ceiling"] < 0.7
    assert all(p["ceiling"] == 1.0 for name, p in rp["phrases"].items() if name != "violin_4")
    assert rp["playable_frames"] == round(rp["ceiling"] * rp["voiced_frames"])
    assert rp["consistency_playable"] > 0.9
    assert all(p["consistency_playable"] > 0.85 for p in rp["phrases"].values())
    assert (out / "real_notes_confusion.png").stat().st_size > 10_000 and (out / "real_phrase.png").is_file()


def test_a_bad_decoder_setting_is_refused_before_any_streaming(tmp_path, capsys):
    real = data_dir("real/iowa_violin").parent
    assert RA.main(["--model", "models/pretrained/default.onnx", "--real", str(real), "--out", str(tmp_path),
                    "--decoder", "crossing=lots"]) == 2
    assert "decoder setting crossing='lots': not a number" in capsys.readouterr().err
    assert not (tmp_path / "real_audio.json").exists()
