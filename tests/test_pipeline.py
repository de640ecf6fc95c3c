"""`python -m offline_train.pipeline` end to end on a tiny dataset: seven runs, two evaluations, two model
files, shipped (a few optimiser steps each)."""

import json

import numpy as np
import pytest
from conftest import SHARED_DATA
from test_evaluate import make_take
from test_held_out_timbre import held_out_build  # noqa: F401 (a fixture)

from offline_train import pipeline as PL
from realtime.stepper import Stepper


@pytest.fixture(scope="module")
def ytvf_tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipedata")
    rng = np.random.default_rng(1)
    plan = {"train": [("p1", "s1"), ("p2", "s1"), ("p1", "s1")], "validation": [("p1", "s1")],
            "test": [("p1", "s1"), ("p3", "s2")]}
    for split, takes in plan.items():
        (root / split).mkdir()
        for i, (perf, sound) in enumerate(takes):
            np.savez(root / split / f"{split}{i}.npz", **make_take(rng), performer=np.str_(perf),
                     sound=np.str_(sound), piece=np.str_(f"piece{i}"), source=np.str_("ytvf"))
    return root


def test_pipeline_trains_evaluates_exports_and_ships(ytvf_tiny, held_out_build, tmp_path):  # noqa: F811
    runs, ship = tmp_path / "runs", tmp_path / "ship"
    real = SHARED_DATA / "real"
    has_real = (real / "iowa_violin").is_dir() and (real / "coler2011_violin").is_dir()
    assert PL.main(["--data", str(ytvf_tiny), "--runs", str(runs), "--steps", "4", "--bf-steps", "6",
                    "--val-every", "4", "--jobs", "2", "--ship", str(ship),
                    "--real", str(real if has_real else tmp_path / "no-real"),
                    "--held-out-timbre", str(held_out_build)]) == 0
    for name, _ in PL.RUNS:
        assert (runs / name / "motion.pt").exists(), name
    args = json.loads((runs / "causal" / "config.json").read_text())["args"]
    assert args["bow_weight"] == str(PL.BOW_WEIGHT) and args["bf_lr_schedule"] == "cosine"
    assert args["bf_steps"] == "6" and args["steps"] == "4"
    # the shipped files: an int8 default and its float32 twin, both evaluated as model files
    assert Stepper(ship / "default.onnx").info.weights == "int8"
    assert Stepper(ship / "default-fp32.onnx").info.weights == "float32"
    for f in ("default.eval.json", "default.eval-all.json"):
        res = json.loads((ship / f).read_text())
        assert {"causal", "bidirectional", "baselines", "model_files"} <= set(res)
        assert set(res["model_files"]) == set(PL.MODEL_FILES)
        # the file as the engine runs it: the same bow network; the motion plays the decoded fingering
        fp32 = res["model_files"]["default-fp32.onnx"]
        assert fp32["acc_frame"]["bow"] == pytest.approx(res["causal"]["acc_frame"]["bow"], abs=0.02)
        assert fp32["L1"] < 1.5 * res["causal"]["L1"]
    shipped = json.loads((ship / "default.eval.json").read_text())
    assert "latency_sweep" in shipped
    md = (ship / "default.eval.md").read_text()
    # measured on the real recordings as the engine streams them, when they are there (CI has them)
    assert ("real_audio" in shipped) == has_real and ("## Real recordings" in md) == has_real
    if has_real:
        rn, rp = shipped["real_audio"]["real_notes"], shipped["real_audio"]["real_phrases"]
        assert rn["n"] == 58 and rn["n_held_out"] == 19 and 0 <= rn["string_acc"] <= 1
        assert rp["voiced_frames"] > 2000 and rp["raw_pitch_acc"] > 0.85  # the tracker needs no training
    # and on the held-out timbre, as the engine streams it
    hot = shipped["held_out_timbre"]
    assert hot["pooled"]["takes"] == 3 and "per_take" not in hot and set(hot["goals"]["accuracy"]) == {
        "string", "position", "finger"}
    assert "## The held-out timbre" in md and "| string |" in md
    assert "--bf-steps 6 --bf-schedule cosine --bow-weight 3" in md and "default.onnx (model file)" in md
    # --remeasure: the shipped file measured again with the engine as it is, those sections replaced
    if has_real:
        before_md = md
        for _ in range(2):  # twice: the card's note is not repeated
            assert PL.main(["--remeasure", "--ship", str(ship), "--runs", str(runs), "--real", str(real),
                            "--held-out-timbre", str(held_out_build)]) == 0
        again = json.loads((ship / "default.eval.json").read_text())
        assert again["real_audio"]["real_notes"]["notes"] == shipped["real_audio"]["real_notes"]["notes"]
        assert again["held_out_timbre"]["pooled"] == shipped["held_out_timbre"]["pooled"]
        assert {k: v for k, v in again.items() if k not in ("real_audio", "held_out_timbre")} == \
            {k: v for k, v in shipped.items() if k not in ("real_audio", "held_out_timbre")}
        md2 = (ship / "default.eval.md").read_text()
        assert md2.count("--remeasure") == 1 and md2.count("## Real recordings") == 1
        ytvf = "## The YTVF test pieces"
        assert md2[md2.index(ytvf):] == before_md[before_md.index(ytvf):]
    assert PL.main(["--remeasure", "--ship", str(tmp_path / "nothing-shipped")]) == 2
    timing = json.loads((runs / "timing.json").read_text())
    assert timing["steps"] == 4 and set(timing["run_s"]) == {n for n, _ in PL.RUNS}
    # a second call keeps what is trained
    assert PL.main(["--data", str(ytvf_tiny), "--runs", str(runs), "--steps", "4", "--jobs", "1",
                    "--held-out-timbre", str(tmp_path / "none")]) == 0
