"""Training on a tiny synthetic dataset: loss goes down, checkpoints are checked, DDP runs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from models import labels as L
from models import skeleton as S
from models.networks import preset
from offline_train.training import train as TR
from offline_train.training.data import Stats, corrupt_onehot, load_split, sample_windows

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _take(rng, T=400):
    """Labels in segments; mel carries the string as a band of energy; joints follow the labels."""
    seg = np.repeat(rng.integers(0, 4, T // 40 + 1), 40)[:T]
    lab = np.stack([seg % 2, seg, (seg + 1) % 5, seg * 2], 1).astype(np.int8)
    mel = rng.normal(-8, 0.5, (T, 128)).astype(np.float32)
    for s in range(4):
        mel[lab[:, 1] == s, 20 * s : 20 * s + 20] += 6
    base = np.zeros((75, 3), np.float32)
    base[:, 2] = np.linspace(0, 1.7, 75)
    joints = base[None] + 0.05 * lab[:, 1, None, None].astype(np.float32)
    return mel, lab, joints


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    rng = np.random.default_rng(0)
    for split, n in (("train", 4), ("validation", 1), ("test", 1)):
        (root / split).mkdir()
        for i in range(n):
            mel, lab, j = _take(rng)
            np.savez(root / split / f"t{i}.npz", mel=mel, labels=lab, joints=j, fps=np.int64(60),
                     parents=S.PARENTS, performer=np.str_("p"), source=np.str_("synthetic"))
    return root


def test_windows_and_corruption(tiny):
    takes = load_split(tiny, "train")
    rng = np.random.default_rng(1)
    mel, lab, j = sample_windows(takes, 3, 64, rng)
    assert mel.shape == (3, 64, 128) and lab.shape == (3, 64, 4) and j.shape == (3, 64, 75, 3)
    oh = corrupt_onehot(lab, rng)
    assert oh.shape == (3, 64, 27)
    o = 0
    for h in L.HEADS:  # each head's block stays a distribution
        np.testing.assert_allclose(oh[..., o : o + L.N_CLASSES[h]].sum(-1), 1.0, atol=1e-5)
        o += L.N_CLASSES[h]
    agree = np.mean(L.from_onehot(oh.reshape(-1, 27)) == lab.reshape(-1, 4))
    assert 0.5 < agree < 0.9  # corrupted, but mostly right


def test_corruption_matches_the_estimators_error_rates():
    rng = np.random.default_rng(0)
    lab = np.tile(np.array([1, 2, 2, 3], np.int8), (300, 128, 1))
    rates = (0.4, 0.2, 0.3, 0.1)
    oh = corrupt_onehot(lab, rng, error_rates=rates)
    err = np.mean(L.from_onehot(oh.reshape(-1, 27)) != lab.reshape(-1, 4), axis=0)
    np.testing.assert_allclose(err, rates, atol=0.06)


def test_a_few_steps_lower_the_loss(tiny, tmp_path):
    run = tmp_path / "run"
    rc = TR.main(["--data", str(tiny), "--out", str(run), "--steps", "60", "--val-every", "30",
                  "--window", "64", "--batch-motion", "8", "--seed", "0"])
    assert rc == 0
    rows = [r for r in __import__("csv").DictReader(open(run / "log.csv"))]
    for stage in ("bf", "motion"):
        tr = [float(r["train_loss"]) for r in rows if r["stage"] == stage]
        assert np.mean(tr[-2:]) < 0.8 * np.mean(tr[:2]), f"{stage}: {tr[:2]} → {tr[-2:]}"
    assert (run / "loss_curve.png").stat().st_size > 10_000
    summary = json.loads((run / "log.json").read_text())
    assert summary["final"]["motion"][0]["val_l1_mm_estimated"] > 0
    ck = TR.load_checkpoint(run / "bf.pt", "bf")
    val = [(int(r["step"]), float(r["val_loss"])) for r in rows if r["stage"] == "bf" and r.get("val_loss")]
    assert [v[0] for v in val] == [30, 60]
    best_step = min(val, key=lambda v: v[1])[0]
    assert ck["config_obj"] == preset("rt", "causal") and ck["step"] == best_step  # the best is delivered
    assert int(summary["selected"]["bf"][0]["step"]) == best_step and summary["select"] == "best"
    assert TR.load_checkpoint(run / "bf.last.pt", "bf")["step"] == 60  # and the newest kept to resume
    assert TR.estimator_error_rates(run, None, ck) == tuple(1 - ck["val"][f"acc_{h}"] for h in L.HEADS)
    Stats.from_dict(ck["stats"])
    with pytest.raises(TR.TrainError, match="different config"):
        TR.load_checkpoint(run / "bf.pt", "bf", preset("rt", "bidirectional"))
    with pytest.raises(TR.TrainError, match="expected 'motion'"):
        TR.load_checkpoint(run / "bf.pt", "motion")
    # resume continues from the stored step
    rc = TR.main(["--data", str(tiny), "--out", str(run), "--steps", "70", "--val-every", "70",
                  "--window", "64", "--batch-motion", "8", "--resume", "--stage", "bf"])
    assert rc == 0 and torch.load(run / "bf.last.pt", weights_only=False)["step"] == 70
    assert torch.load(run / "bf.pt", weights_only=False)["step"] in (best_step, 70)


def test_select_last_delivers_the_final_step(tiny, tmp_path):
    run = tmp_path / "run"
    assert TR.main(["--data", str(tiny), "--out", str(run), "--steps", "6", "--val-every", "3", "--window",
                    "32", "--stage", "bf", "--select", "last"]) == 0
    assert TR.load_checkpoint(run / "bf.pt", "bf")["step"] == 6 and not (run / "bf.last.pt").exists()


def test_cosine_schedule_decays_the_learning_rate(tiny, tmp_path):
    assert TR.cosine_factor(0, 100) == 1.0 and TR.cosine_factor(100, 100) == pytest.approx(TR.COSINE_FLOOR)
    f = [TR.cosine_factor(i, 100) for i in range(101)]
    assert all(a > b for a, b in zip(f, f[1:], strict=False))
    assert f[50] == pytest.approx((1 + TR.COSINE_FLOOR) / 2)
    run = tmp_path / "run"
    assert TR.main(["--data", str(tiny), "--out", str(run), "--steps", "6", "--val-every", "6", "--window",
                    "32",
                    "--stage", "bf", "--lr", "0.002", "--lr-schedule", "cosine"]) == 0
    lr = torch.load(run / "bf.pt", weights_only=False)["optim"]["param_groups"][0]["lr"]
    assert lr == pytest.approx(0.002 * TR.cosine_factor(5, 6))  # what the last of the 6 steps used


def test_source_balance_gives_every_source_an_equal_share():
    from offline_train.training.data import Take, take_weights

    def take(n, src):
        return Take("t", np.zeros((n, 128), np.float16), np.zeros((n, 4), np.int8),
                    np.zeros((n, 75, 3), np.float32), 60, source=src)

    takes = [take(1000, "tnua"), take(3000, "tnua"), take(100, "ytvf"), take(300, "music21"),
             take(100, "music21")]
    w = take_weights(takes)
    np.testing.assert_allclose(w, np.array([1000, 3000, 100, 300, 100]) / 4500)
    b = take_weights(takes, "source")
    np.testing.assert_allclose([b[:2].sum(), b[2], b[3:].sum()], [1 / 3] * 3)
    np.testing.assert_allclose(b[0] / b[1], 1 / 3)  # within a source still by length
    with pytest.raises(ValueError, match="balance"):
        take_weights(takes, "pieces")


def test_takes_load_body_normalised(tiny):
    """Joints are scaled to the reference height on load; to_metres gives the file's joints back."""
    take = load_split(tiny, "train")[0]
    with np.load(tiny / "train" / "t0.npz") as z:
        raw = z["joints"]
    assert take.height_m == pytest.approx(S.body_height(raw))
    assert S.body_height(take.joints) == pytest.approx(S.REFERENCE_HEIGHT_M, rel=1e-5)
    np.testing.assert_allclose(take.to_metres(take.joints), raw, atol=1e-6)


def test_bad_data_folder(tmp_path, capsys):
    assert TR.main(["--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "no .npz files" in capsys.readouterr().err


def test_ddp_two_cpu_processes_run_a_step(tiny, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "-m", "offline_train.training.train", "--data", str(tiny), "--out", str(run), "--steps", "2",
           "--val-every", "2", "--window", "32", "--batch-motion", "4", "--batch-bf", "2"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["world_size"] == 2
    assert torch.load(run / "motion.pt", weights_only=False)["step"] == 2


def test_export_cli_writes_a_checked_model_file(tiny, tmp_path):
    from offline_train.training import export as EX

    run = tmp_path / "run"
    assert TR.main(["--data", str(tiny), "--out", str(run), "--steps", "4", "--val-every", "4",
                    "--window", "32", "--batch-motion", "4", "--lookahead", "1"]) == 0
    out = tmp_path / "m.onnx"
    assert EX.main([str(run), "--out", str(out), "--check-frames", "120"]) == 0
    import onnx

    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["lookahead_frames"] == "1" and props["fps"] == "60"
    assert json.loads(props["training_data"])["data"] == str(tiny)
    # a bidirectional run is refused with a clear message
    bi = tmp_path / "bi"
    assert TR.main(["--data", str(tiny), "--out", str(bi), "--steps", "2", "--val-every", "2",
                    "--window", "32", "--batch-motion", "4", "--form", "bidirectional"]) == 0
    assert EX.main([str(bi), "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


def test_lookahead_alignment_of_the_motion_stage():
    T, k = 10, 3
    frames = np.arange(T)
    mel = np.broadcast_to(frames[None, :, None], (1, T, 128)).astype(np.float32)
    lab = np.broadcast_to(frames[None, :, None], (1, T, 4)).astype(np.int8)
    jts = np.broadcast_to(frames[None, :, None, None], (1, T, 75, 3)).astype(np.float32)
    m, la, j = TR.motion_inputs(mel, lab, jts, k)
    assert m.shape[1] == la.shape[1] == j.shape[1] == T - k
    # step i: mel of frame i + k, labels and joints of frame i
    np.testing.assert_array_equal(m[0, :, 0], frames[k:])
    np.testing.assert_array_equal(la[0, :, 0], frames[: T - k])
    np.testing.assert_array_equal(j[0, :, 0, 0], frames[: T - k])
    # outputs of a look-ahead-k model (row t = frame t - k) re-aligned to the frames
    out = np.r_[np.zeros(k), frames[: T - k]]
    np.testing.assert_array_equal(TR.align_lookahead(out, k)[: T - k], frames[: T - k])


def test_normalisation_stats_equal_those_of_the_whole_split_at_once():
    """Stats are taken take by take (no concatenated copy of the split); they equal the direct formulas."""
    from offline_train.training.data import Stats, Take

    rng = np.random.default_rng(4)
    takes = [Take(f"t{i}", rng.normal(-4.0, 2.0, (n, 128)).astype(np.float16),
                  np.zeros((n, 4), np.int8), rng.normal(0.0, 0.3, (n, 75, 3)).astype(np.float32), 60)
             for i, n in enumerate((50, 7, 300))]
    st = Stats.from_takes(takes)
    mel = np.concatenate([t.mel for t in takes]).astype(np.float64)
    joints = np.concatenate([t.joints for t in takes]).astype(np.float64)
    np.testing.assert_allclose(st.mel_mean, mel.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st.mel_std, mel.std(0) + 1e-3, rtol=1e-6)
    np.testing.assert_allclose(st.mean_pose, joints.mean(0), atol=1e-7)
    assert st.pose_scale == pytest.approx(np.std(joints - joints.mean(0)) + 1e-6, rel=1e-9)
