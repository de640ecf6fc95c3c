"""The streaming model file: chunked ONNX equals the whole-sequence causal torch model."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from models import labels as L
from models.export import StreamingStack, export_onnx, metadata
from models.features import FeatureConfig
from models.modelfile import fingering_of
from models.networks import BowingFingeringNet, MotionNet, preset


def _stack(k=0, form="causal", seed=0):
    torch.manual_seed(seed)
    cfg = preset("rt", form, k)
    bf, mo = BowingFingeringNet(cfg), MotionNet(cfg)
    for m in bf.modules():  # non-trivial BatchNorm statistics, as after training
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    mean = np.linspace(-9, -3, 128).astype(np.float32)
    std = np.linspace(1, 3, 128).astype(np.float32)
    if form == "bidirectional":
        return bf, mo
    return StreamingStack(bf, mo, mean, std)


def _run_chunks(sess, stack, mel, sizes, fingering, carry=True):
    names = [o.name for o in sess.get_outputs()]
    zero = {f"in_state_{n}": np.zeros(s, np.float32) for n, s in stack.specs}
    states, got, i = dict(zero), [], 0
    for n in sizes:
        feed = {"mel": mel[:, i : i + n], "fingering": fingering[:, i : i + n], **states}
        out = dict(zip(names, sess.run(None, feed), strict=True))
        states = {f"in_state_{s}": out[f"out_state_{s}"] for s, _ in stack.specs} if carry else dict(zero)
        got.append(out)
        i += n
    return {k: np.concatenate([g[k] for g in got], 1) for k in ("joints", *L.HEADS)}


@pytest.mark.parametrize("k", [0, 2])
def test_chunked_onnx_equals_whole_causal_model(tmp_path, k):
    stack = _stack(k)
    path = tmp_path / "m.onnx"
    export_onnx(stack, str(path), metadata(stack.cfg, FeatureConfig(), stack.mel_mean, stack.mel_std, "t"))
    rng = np.random.default_rng(k)
    T = 240
    mel = (-6 + 2 * rng.standard_normal((1, T, 128))).astype(np.float32)
    post, joints = stack.offline(torch.as_tensor(mel))
    sizes = []
    while sum(sizes) < T:
        sizes.append(int(min(rng.integers(1, 20), T - sum(sizes))))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    own = fingering_of({h: p.numpy() for h, p in post.items()})  # the network's own: the offline model
    got = _run_chunks(sess, stack, mel, sizes, own)
    assert got["joints"].shape == (1, T, 75, 3)
    assert np.max(np.abs(got["joints"] - joints.numpy())) <= 1e-4
    for h in L.HEADS:
        assert got[h].shape == (1, T, L.N_CLASSES[h])
        assert np.max(np.abs(got[h] - post[h].numpy())) <= 1e-4
    # without carrying the state, the result differs
    lost = _run_chunks(sess, stack, mel, sizes, own, carry=False)
    assert np.max(np.abs(lost["joints"] - joints.numpy())) > 1e-3


def test_the_motion_plays_the_fingering_it_is_given(tmp_path):
    """Another fingering moves the joints and leaves the bowing/fingering posteriors as they were."""
    stack = _stack(0)
    path = tmp_path / "m.onnx"
    export_onnx(stack, str(path), metadata(stack.cfg, FeatureConfig(), stack.mel_mean, stack.mel_std, "t"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    mel = (-6 + 2 * np.random.default_rng(3).standard_normal((1, 60, 128))).astype(np.float32)
    g_string, g_pos = np.zeros((1, 60, 24), np.float32), np.zeros((1, 60, 24), np.float32)
    g_string[..., 3] = 1.0  # G string
    g_pos[..., 0] = 1.0  # E string
    for g in (g_string, g_pos):
        g[..., 5 + 1] = 1.0  # index finger
        g[..., 5 + 6 + 4] = 1.0  # 5th position
    a = _run_chunks(sess, stack, mel, [60], g_string)
    b = _run_chunks(sess, stack, mel, [60], g_pos)
    assert np.max(np.abs(a["joints"] - b["joints"])) > 1e-3
    for h in L.HEADS:
        np.testing.assert_array_equal(a[h], b[h])


def test_contract_names_and_metadata(tmp_path):
    stack = _stack(1)
    path = tmp_path / "m.onnx"
    md = metadata(stack.cfg, FeatureConfig(), stack.mel_mean, stack.mel_std, "unit test data")
    export_onnx(stack, str(path), md)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ins = {i.name: i for i in sess.get_inputs()}
    outs = [o.name for o in sess.get_outputs()]
    assert ins["mel"].shape[0] == 1 and ins["mel"].shape[2] == 128 and isinstance(ins["mel"].shape[1], str)
    assert ins["fingering"].shape[0] == 1 and ins["fingering"].shape[2] == 24
    states_in = sorted(n[len("in_state_"):] for n in ins if n.startswith("in_state_"))
    states_out = sorted(n[len("out_state_"):] for n in outs if n.startswith("out_state_"))
    assert states_in == states_out and {"bf0_h", "bf0_c", "motion_left_hand_h"} <= set(states_in)
    assert outs[:5] == ["bow", "string", "finger", "position", "joints"]
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    for key in ("format_version", "sample_rate", "fps", "n_fft", "lookahead_frames", "normalisation",
                "skeleton_id", "body_height_m", "label_layout", "training_data", "fingering_input"):
        assert key in props
    assert props["sample_rate"] == "24000" and props["fps"] == "60" and props["lookahead_frames"] == "1"
    norm = json.loads(props["normalisation"])
    np.testing.assert_allclose(norm["mel_mean"], stack.mel_mean.numpy(), rtol=1e-6)
    assert json.loads(props["label_layout"])["heads"] == list(L.HEADS)
    assert props["training_data"] == "unit test data" and props["format_version"] == "2"
    fingering = {"name": "fingering", "heads": ["string", "finger", "position"], "dims": 24}
    assert json.loads(props["fingering_input"]) == fingering


def test_bidirectional_differs_from_causal_and_uses_the_future():
    bf, _ = _stack(form="bidirectional")
    bf.eval()
    x = torch.randn(1, 80, 128)
    y = x.clone()
    y[:, 60:] = torch.randn(1, 20, 128)
    with torch.no_grad():
        a, b = bf(x)["string"], bf(y)["string"]
    assert (a[:, :60] - b[:, :60]).abs().max() > 1e-4  # the past changed because the future did
    causal = _stack(0)
    with torch.no_grad():
        c, d = causal.bf(x)["string"], causal.bf(y)["string"]
    assert (c[:, :60] - d[:, :60]).abs().max() == 0.0
    with pytest.raises(ValueError, match="causal"):
        StreamingStack(bf, MotionNet(preset("rt", "bidirectional")), np.zeros(128), np.ones(128))


def _as_format_1(src, dst):
    """A format-1 file (its motion network read the four heads' posteriors) made from a format-2 one."""
    m = onnx.load(str(src))
    join = next(n for n in m.graph.node if n.op_type == "Concat" and list(n.input) == ["bow", "fingering"])
    del join.input[:]
    join.input.extend(["bow", "string", "finger", "position"])
    keep = [i for i in m.graph.input if i.name != "fingering"]
    del m.graph.input[:]
    m.graph.input.extend(keep)
    props = {p.key: p.value for p in m.metadata_props if p.key != "fingering_input"}
    props["format_version"] = "1"
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(dst))


def test_a_format_1_file_is_refused_by_name_and_upgraded_without_retraining(test_models, tmp_path):
    from offline_train.training import export as EX
    from realtime.errors import EngineError
    from realtime.stepper import Stepper

    old, new = tmp_path / "old.onnx", tmp_path / "new.onnx"
    _as_format_1(test_models[0], old)
    with pytest.raises(EngineError, match=r"format version '1' has no 'fingering_input'.*--upgrade"):
        Stepper(old)
    assert EX.main(["--upgrade", str(old), "--out", str(new)]) == 0
    st = Stepper(new)
    assert st.info.format_version == "2"
    # the upgraded file, fed the old file's own posteriors, gives the old file's joints
    sess_old = ort.InferenceSession(str(old), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess_old.get_outputs()]
    zero = {i.name: np.zeros(i.shape, np.float32) for i in sess_old.get_inputs() if i.name != "mel"}
    mel = (-6 + 2 * np.random.default_rng(5).standard_normal((1, 50, 128))).astype(np.float32)
    a = dict(zip(names, sess_old.run(None, {"mel": mel, **zero}), strict=True))
    b = st.step(mel[0], fingering_of({h: a[h][0] for h in L.HEADS}))
    np.testing.assert_allclose(b.joints, a["joints"][0], atol=1e-6)
    # not twice
    assert EX.main(["--upgrade", str(new), "--out", str(tmp_path / "again.onnx")]) == 2
