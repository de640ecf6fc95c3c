"""The stroke-parity analysis: its boundaries, its filter, and the command on a tiny dataset."""
import json

import numpy as np
from test_evaluate import make_take

from models import labels as L
from offline_train.evaluation import bow_parity as BP

U, D, N = L.UP, L.DOWN, L.NONE["bow"]


def test_stroke_changes_skip_unbowed_frames():
    bow = np.array([D, D, N, U, U, D, N, N, D, U])
    assert np.flatnonzero(BP.stroke_changes(bow)).tolist() == [3, 5, 9]  # the rests do not reset the stroke


def test_the_filter_carries_weak_evidence_across_strokes():
    rng = np.random.default_rng(0)
    truth = np.concatenate([np.full(12, (D, U)[i % 2]) for i in range(40)])
    flips = BP.stroke_changes(truth)
    p_right = np.clip(rng.normal(0.56, 0.15, len(truth)), 0.01, 0.99)  # barely better than a coin, per frame
    post = np.zeros((len(truth), 3))
    post[np.arange(len(truth)), truth] = p_right
    post[np.arange(len(truth)), np.where(truth == D, U, D)] = 1 - p_right
    argmax = np.mean(post.argmax(1) == truth)
    tracked = np.mean(BP.parity_filter(post, flips, 0.95, 0.3) == truth)
    assert argmax < 0.75 and tracked > 0.9  # 40 strokes of evidence pooled through the alternation
    exact = np.eye(3)[truth]
    assert (BP.parity_filter(exact, flips, 0.95, 1.0) == truth).all()
    rest = exact.copy()
    rest[:5] = np.eye(3)[N]
    assert (BP.parity_filter(rest, flips, 0.95, 1.0)[:5] == N).all()


def test_the_command_on_a_tiny_dataset(tmp_path, test_models, capsys):
    rng = np.random.default_rng(3)
    (tmp_path / "test").mkdir()
    for i in range(2):
        np.savez(tmp_path / "test" / f"t{i}.npz", **make_take(rng), performer=np.str_("p"),
                 sound=np.str_("s"), piece=np.str_(f"piece{i}"), source=np.str_("synthetic"))
    out = tmp_path / "bp.json"
    assert BP.main(["--model", str(test_models[0]), "--data", str(tmp_path), "--source", "", "--out",
                    str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["takes"] == 2 and 0 <= res["argmax"] <= 1 and 0 < res["onsets_changing_the_bow"] <= 1
    assert set(res["oracle"]) == set(res["onsets"]) == {str(v) for v in BP.LAMBDAS}
    assert all(0 <= v <= 1 for v in [*res["oracle"].values(), *res["onsets"].values()])
    assert "true stroke changes" in capsys.readouterr().out
    assert BP.main(["--model", str(test_models[0]), "--data", str(tmp_path)]) == 2  # no YTVF takes there
    assert "no test takes with notes from ytvf" in capsys.readouterr().err
