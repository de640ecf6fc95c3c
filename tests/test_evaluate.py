"""Evaluation end to end on a tiny synthetic dataset: runs trained for a few steps, report checked."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from models import features as F
from models import labels as L
from models import skeleton as S
from models.baselines import AudioLSTM, SingleBranchMotion
from models.networks import MotionNet, preset
from offline_train.dataset.build import NOTE_COLUMNS
from offline_train.dataset.planner import lowest_position_fingering
from offline_train.evaluation import evaluate as EV
from offline_train.evaluation import metrics as M
from offline_train.training import train as TR
from offline_train.training.data import Stats, Take, load_split

FPS = 60
HOP = F.SAMPLE_RATE // FPS
PITCHES = (55, 59, 62, 66, 69, 72, 76, 81)  # on G, D, A and E strings, 1st position
STEPS = "6"
TRAIN_ARGS = ["--steps", STEPS, "--val-every", STEPS, "--window", "48", "--batch-motion", "4",
              "--batch-bf", "4"]


def score_tiny_split(main, root, model, more=()) -> dict:
    """A scoring command's ``main`` (onset_eval, event_eval) with ``--tune`` on 2 synthetic takes of
    :func:`make_take` in ``root``/validation, with the streaming ``model``; the JSON it wrote."""
    rng = np.random.default_rng(5)
    (root / "validation").mkdir()
    for i in range(2):
        np.savez(root / "validation" / f"t{i}.npz", **make_take(rng), source=np.str_("synthetic"))
    out = root / "scores.json"
    assert main(["--data", str(root), "--split", "validation", "--model", str(model), "--tune",
                 "--out", str(out), *more]) == 0
    return json.loads(out.read_text())


def make_take(rng, n_notes=7, pizz_note=None):
    """Notes with lowest-position codes and alternating bows → sine audio, mel, labels, notes, joints.

    Joints: a still skeleton raised by the string code; the whole right arm
    moves along x with the bow (down: +x), so its elbow reverses at bow changes.
    """
    col = {c: i for i, c in enumerate(NOTE_COLUMNS)}
    t, rows = 0.25, []
    for i in range(n_notes):
        dur = float(rng.uniform(0.3, 0.45))
        pitch = int(rng.choice(PITCHES))
        s, p, f = lowest_position_fingering(pitch)
        bow = -1 if i == pizz_note else (L.DOWN if i % 2 == 0 else L.UP)
        row = np.zeros(len(NOTE_COLUMNS))
        for k, v in (("start_s", t), ("end_s", t + dur), ("pitch", pitch), ("string", s), ("position", p),
                     ("finger", f), ("bow", bow), ("velocity", 0.7), ("new_stroke", 1.0)):
            row[col[k]] = v
        rows.append(row)
        t += dur + 0.05
    notes = np.array(rows)
    n = int((t + 0.25) * F.SAMPLE_RATE)
    time_s = np.arange(n) / F.SAMPLE_RATE
    audio = np.zeros(n)
    for r in notes:
        on = (time_s >= r[col["start_s"]]) & (time_s < r[col["end_s"]])
        hz = 440.0 * 2 ** ((r[col["pitch"]] - 69) / 12)
        audio[on] = 0.3 * np.sin(2 * np.pi * hz * time_s[on]) + 0.1 * np.sin(4 * np.pi * hz * time_s[on])
    audio = audio.astype(np.float32)
    mel = F.logmel(audio)
    T = len(mel)
    labels = np.tile(L.NONE_ROW, (T, 1))
    t0, t1 = M.note_frames(notes, T, FPS)
    for r, a, b in zip(notes, t0, t1, strict=True):
        bow = L.NONE["bow"] if r[col["bow"]] < 0 else int(r[col["bow"]])
        labels[a:b] = (bow, r[col["string"]], r[col["finger"]], r[col["position"]])
    base = np.zeros((S.N_JOINTS, 3), np.float32)
    base[:, 2] = np.linspace(0.0, 1.7, S.N_JOINTS)
    joints = base[None] + 0.02 * np.where(labels[:, 1] < 4, labels[:, 1], 0)[:, None, None].astype(np.float32)
    v = np.select([labels[:, 0] == L.DOWN, labels[:, 0] == L.UP], [0.4, -0.4], 0.0) / FPS  # m per frame
    joints[:, 10:36, 0] += np.cumsum(v)[:, None].astype(np.float32)
    return dict(audio=audio, sr=np.int64(F.SAMPLE_RATE), fps=np.int64(FPS), mel=mel, labels=labels,
                joints=joints, parents=S.PARENTS, notes=notes, note_columns=np.array(NOTE_COLUMNS))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """train: 4 takes (performers p1/p2, sound s1); validation 1; test: seen, new performer, new sound."""
    root = tmp_path_factory.mktemp("evaldata")
    rng = np.random.default_rng(0)
    plan = {"train": [("p1", "s1"), ("p2", "s1"), ("p1", "s1"), ("p2", "s1")], "validation": [("p1", "s1")],
            "test": [("p1", "s1"), ("p3", "s1"), ("p2", "s2")]}
    for split, takes in plan.items():
        (root / split).mkdir()
        for i, (perf, sound) in enumerate(takes):
            d = make_take(rng, pizz_note=3 if split == "test" else None)
            np.savez(root / split / f"{split}{i}.npz", **d, performer=np.str_(perf), sound=np.str_(sound),
                     piece=np.str_(f"piece{i % 2}"), source=np.str_("synthetic"))
    return root


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory):
    """Tiny runs: causal and bidirectional stacks, a look-ahead-2 stack, the two trained baselines."""
    base = tmp_path_factory.mktemp("runs")
    specs = {"causal": [], "bidirectional": ["--form", "bidirectional"], "la2": ["--lookahead", "2"],
             "audio_lstm": ["--model", "audio_lstm"], "single_branch": ["--model", "single_branch"]}
    for name, extra in specs.items():
        assert TR.main(["--data", str(tiny), "--out", str(base / name), *TRAIN_ARGS, *extra]) == 0
    return base


def test_baseline_runs_hold_only_a_motion_checkpoint(runs):
    assert not (runs / "audio_lstm" / "bf.pt").exists()
    ck = TR.load_checkpoint(runs / "audio_lstm" / "motion.pt", "motion")
    assert ck["model_kind"] == "audio_lstm" and ck["config_obj"] == preset("rt", "causal")
    assert isinstance(EV.load_run(runs / "single_branch", "cpu").motion, SingleBranchMotion)
    assert isinstance(EV.load_run(runs / "causal", "cpu").motion, MotionNet)
    assert json.loads((runs / "audio_lstm" / "log.json").read_text())["model"] == "audio_lstm"
    # resuming a baseline run as another model is refused
    with pytest.raises(TR.TrainError, match="'audio_lstm' checkpoint"):
        a = TR.parse_args(["--data", "x", "--out", str(runs / "audio_lstm"), "--resume", *TRAIN_ARGS])
        tr = [Take("t", np.zeros((60, 128), np.float32), np.tile(L.NONE_ROW, (60, 1)),
                   np.zeros((60, 75, 3), np.float32), FPS)]
        TR.train_stage("motion", a, preset("rt", "causal"), tr, tr, Stats.from_takes(tr), runs / "audio_lstm",
                       0, 1, torch.device("cpu"), [])


def test_audio_lstm_ignores_the_labels():
    torch.manual_seed(0)
    m = AudioLSTM(preset("rt", "causal")).eval()
    mel = torch.randn(1, 20, 128)
    a = m(torch.zeros(1, 20, 27), mel)
    b = m(torch.rand(1, 20, 27), mel)
    assert torch.equal(a, b) and a.shape == (1, 20, 75, 3)
    sb = SingleBranchMotion(preset("rt", "bidirectional")).eval()
    assert not torch.equal(sb(torch.zeros(1, 20, 27), mel), sb(torch.ones(1, 20, 27), mel))


def test_evaluate_end_to_end(tiny, runs, tmp_path):
    out = tmp_path / "eval"
    argv = ["--data", str(tiny), "--causal", str(runs / "causal"),
            "--bidirectional", str(runs / "bidirectional"),
            "--baseline", f"audio_lstm={runs / 'audio_lstm'}",
            "--baseline", f"single_branch={runs / 'single_branch'}",
            "--latency-sweep", f"0={runs / 'causal'}", f"2={runs / 'la2'}",
            "--out", str(out), "--device", "cpu"]
    assert EV.main(argv) == 0
    res = json.loads((out / "eval.json").read_text())
    for name in ("causal", "bidirectional"):
        r = res[name]
        assert r["L1"] > 0 and r["n_takes"] == 3 and len(r["per_take"]) == 3
        for k in ("L1_RA", "L1_LA", "L1_LF", "L1_norm", "DTW", "jerk", "attack_F1"):
            assert r[k] is not None and r[k] >= 0, k
        assert set(r["acc_frame"]) == set(L.HEADS) and set(r["acc_note"]) == set(L.HEADS)
        assert all(0.0 <= v <= 1.0 for v in r["acc_frame"].values())
        assert set(r["groups"]["condition"]) == {"seen", "held_out_performer", "held_out_sound"}
        assert set(r["groups"]["piece"]) == {"piece0", "piece1"}
        # the overall numbers are the mean over takes
        assert r["L1"] == pytest.approx(np.mean([t["L1"] for t in r["per_take"]]))
    s = res["causal_streamed"]  # the causal joints as the engine streams them: smoothed
    assert s["L1"] > 0 and s["jerk"] < res["causal"]["jerk"] and "acc_frame" not in s
    b = res["baselines"]
    assert set(b) == {"mean_pose", "pitch_lowest_position", "audio_lstm", "single_branch"}
    assert "acc_frame" in b["pitch_lowest_position"] and "L1" not in b["pitch_lowest_position"]
    assert b["audio_lstm"]["L1"] > 0 and "acc_frame" not in b["audio_lstm"]
    # mean-pose baseline = a direct computation from the training split (body-normalised, then
    # scaled to each test player, whose truth is compared in metres)
    train = load_split(tiny, "train")
    mp = np.concatenate([t.joints for t in train]).astype(np.float64).mean(0)
    test = load_split(tiny, "test")
    direct = np.mean([1000 * np.abs(t.to_metres(t.joints) - t.to_metres(mp)).mean() for t in test])
    assert b["mean_pose"]["L1"] == pytest.approx(direct, rel=1e-6)
    std = np.concatenate([t.joints.ravel() for t in train]).astype(np.float64).std()
    assert b["mean_pose"]["L1_norm"] == pytest.approx(direct / 1000 / std, rel=1e-6)
    assert b["mean_pose"]["jerk"] == pytest.approx(0.0)
    # latency sweep
    sweep = res["latency_sweep"]
    assert [r["lookahead"] for r in sweep] == [0, 2]
    assert [r["latency_ms"] for r in sweep] == pytest.approx([1000 / 60, 3000 / 60])
    assert sweep[0]["L1"] == pytest.approx(res["causal"]["L1"])
    md = (out / "eval.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| metric |"))
    assert header.startswith("| metric | causal | causal_streamed | bidirectional |")
    for name in b:
        assert f"| {name} (baseline) |" in header
    assert "held_out_performer" in md and "Latency sweep" in md
    for png in ("l1_groups.png", "trajectory_right_wrist.png", "latency_sweep.png"):
        assert (out / png).stat().st_size > 10_000, png


def test_model_files_are_evaluated_as_the_engine_runs_them(tiny, runs, tmp_path):
    """Exported files (float and int8) of the causal run, streamed through the engine: the bow scores as
    the run (the same network), string/finger/position are the decoded fingering of the heard pitch, and
    the motion that plays it stays near the run's."""
    from offline_train.training import export as EX
    from realtime.stepper import Stepper

    fp32, int8 = tmp_path / "fp32.onnx", tmp_path / "int8.onnx"
    assert EX.main([str(runs / "causal"), "--out", str(fp32), "--check-frames", "60"]) == 0
    assert EX.main([str(runs / "causal"), "--out", str(int8), "--int8", "--check-frames", "60"]) == 0
    assert Stepper(fp32).info.weights == "float32" and Stepper(int8).info.weights == "int8"
    assert int8.stat().st_size < fp32.stat().st_size / 2
    out = tmp_path / "eval"
    assert EV.main(["--data", str(tiny), "--causal", str(runs / "causal"), "--no-pitch-baseline",
                    "--model-file", f"fp32={fp32}", "--model-file", f"int8={int8}",
                    "--out", str(out), "--device", "cpu"]) == 0
    res = json.loads((out / "eval.json").read_text())
    files, causal = res["model_files"], res["causal"]
    assert files["fp32"]["acc_frame"]["bow"] == pytest.approx(causal["acc_frame"]["bow"], abs=0.02)
    assert files["fp32"]["L1"] < 1.5 * causal["L1"]
    assert files["int8"]["L1"] == pytest.approx(files["fp32"]["L1"], rel=0.1)
    # every decoded fingering of a heard note plays that note: it shares a pitch with the labelled one
    from models import fingering as FG

    st = Stepper(fp32)
    consistent = total = 0
    for f in sorted((tiny / "test").glob("*.npz")):
        z = np.load(f)
        take = SimpleNamespace(name=f.stem, mel=z["mel"])
        codes = EV.stream_model_file(st, take, z["audio"], int(z["sr"])).codes()
        lab = z["labels"]
        for c, t in zip(codes, lab, strict=True):
            if t[1] != L.NONE["string"] and c[1] != L.NONE["string"]:
                total += 1
                consistent += bool(FG.pitches_of(c[1], c[3], c[2]) & FG.pitches_of(t[1], t[3], t[2]))
    assert total > 300 and consistent / total > 0.9, (consistent, total)
    assert "int8 weights" in files["int8"]["run"]
    lines = (out / "eval.md").read_text().splitlines()
    header = next(line for line in lines if line.startswith("| metric |"))
    assert "| fp32 (model file) | int8 (model file) |" in header


def test_pitch_baseline_finds_strings_and_alternates_bows(tiny):
    z = np.load(tiny / "test" / "test0.npz")
    lab = EV.pitch_lowest_position(z["audio"], int(z["sr"]), len(z["mel"]), FPS, z["mel"])
    true = z["labels"]
    playing = true[:, 1] != L.NONE["string"]
    for h in (1, 2, 3):  # string, finger, position: the audio's pitches follow the lowest-position rule
        assert np.mean(lab[playing, h] == true[playing, h]) > 0.85, L.HEADS[h]
    assert np.all(lab[:10] == L.NONE_ROW) and np.all(lab[-10:] == L.NONE_ROW)  # lead-in and tail: silence
    bows = lab[lab[:, 0] != L.NONE["bow"], 0]
    assert bows[0] == L.DOWN and 5 <= np.count_nonzero(np.diff(bows)) <= 7  # 7 notes, one stroke each
    bowed = true[:, 0] != L.NONE["bow"]
    assert np.mean(lab[bowed, 0] == true[bowed, 0]) > 0.7
    # resampled input gives the same answer
    import soxr

    a48 = soxr.resample(z["audio"].astype(np.float64), F.SAMPLE_RATE, 48_000)
    lab48 = EV.pitch_lowest_position(a48, 48_000, len(z["mel"]), FPS)
    assert np.mean(lab48[playing, 1] == lab[playing, 1]) > 0.95


class _DelayedOracle(nn.Module):
    """A stand-in bf network with look-ahead k: at frame t it answers (the string) for frame t − k."""

    def __init__(self, string_codes: np.ndarray, k: int) -> None:
        super().__init__()
        self.codes = torch.as_tensor(np.r_[np.zeros(k, np.int64), string_codes[: len(string_codes) - k]])

    def forward(self, mel):
        T = mel.shape[1]
        out = {h: torch.zeros(1, T, L.N_CLASSES[h]) for h in L.HEADS}
        out["string"][0, torch.arange(T), self.codes[:T]] = 10.0
        return out


def test_lookahead_is_undone_when_aligning(tiny):
    take = load_split(tiny, "test")[0]
    k = 3
    cfg = preset("rt", "causal", lookahead=k)
    stats = Stats.from_takes([take])
    motion = MotionNet(cfg)
    run = EV.Run(tiny, "stack", cfg, stats, motion, _DelayedOracle(take.labels[:, 1].astype(np.int64), k))
    _, lab = EV.predict(run, take, "cpu")
    np.testing.assert_array_equal(lab[: len(take) - k, 1], take.labels[: len(take) - k, 1])


def test_errors_name_the_problem(tiny, runs, tmp_path, capsys):
    out = str(tmp_path / "e")
    assert EV.main(["--data", str(tiny), "--causal", str(runs / "audio_lstm"), "--out", out]) == 2
    assert "baseline run, expected a stack run" in capsys.readouterr().err
    assert EV.main(["--data", str(tiny), "--causal", str(runs / "causal"), "--out", out,
                    "--latency-sweep", f"1={runs / 'la2'}"]) == 2
    assert "look-ahead 2, not 1" in capsys.readouterr().err
    assert EV.main(["--data", str(tiny), "--causal", str(runs / "causal"), "--out", out,
                    "--baseline", str(runs / "audio_lstm")]) == 2
    assert "NAME=RUN" in capsys.readouterr().err
    assert EV.main(["--data", str(tiny), "--causal", str(tmp_path), "--out", out]) == 2
    assert "no motion.pt" in capsys.readouterr().err
    assert EV.main(["--data", str(tiny), "--causal", str(runs / "causal"), "--out", out,
                    "--source", "ytvf", "--no-pitch-baseline"]) == 2
    assert "no test takes from source(s) ytvf" in capsys.readouterr().err
