"""realtime.record.Recorder: the infer npz's arrays, kept in compact blocks, across block boundaries."""

import numpy as np

from models import labels as L
from models import skeleton as S
from realtime import record
from realtime.engine import Frame
from realtime.stepper import HEAD_WIDTH


def _frame(i: int, rng: np.random.Generator) -> Frame:
    heads = np.full((len(L.HEADS), HEAD_WIDTH), -1.0, np.float32)
    for j, h in enumerate(L.HEADS):
        p = rng.random(L.N_CLASSES[h]).astype(np.float32)
        heads[j, : L.N_CLASSES[h]] = p / p.sum()
    codes = np.array([i % 3, i % 5, i % 6, i % 13], np.int8)
    return Frame(index=i, time_s=(i + 1) / 60, joints=rng.normal(size=(S.N_JOINTS, 3)), codes=codes,
                 confidence=np.ones(4, np.float32), heads=heads, onset=i % 7 == 0, t_handover=0.0,
                 held=None if i < 3 else [int(c) for c in codes[::-1]], pitch_hz=float(i),
                 pitch_confidence=0.5)


def test_the_arrays_are_every_frame_in_order_across_blocks(monkeypatch):
    monkeypatch.setattr(record, "BLOCK_FRAMES", 64)
    rng = np.random.default_rng(0)
    frames = [_frame(i, rng) for i in range(150)]  # three blocks, the last part full
    rec = record.Recorder()
    for f in frames:
        rec(f)
    a = rec.arrays(60, audio_file="take.wav")
    assert len(rec) == 150 and a["joints"].shape == (150, S.N_JOINTS, 3) and a["joints"].dtype == np.float32
    np.testing.assert_array_equal(a["frame"], np.arange(150))
    np.testing.assert_allclose(a["time"], (np.arange(150) + 1) / 60)
    np.testing.assert_allclose(a["joints"], np.array([f.joints for f in frames], np.float32))
    np.testing.assert_array_equal(a["onset"], [f.onset for f in frames])
    np.testing.assert_array_equal(a["held"][:3], [f.codes for f in frames[:3]])  # before the first: the codes
    np.testing.assert_array_equal(a["held"][3:], [f.held for f in frames[3:]])
    for j, h in enumerate(L.HEADS):
        assert a[h].dtype == np.int8 and a[f"post_{h}"].shape == (150, L.N_CLASSES[h])
        np.testing.assert_array_equal(a[h], [f.codes[j] for f in frames])
        np.testing.assert_array_equal(a[f"post_{h}"], [f.posteriors[h] for f in frames])
    assert str(a["audio_file"]).endswith("take.wav") and "audio_file" not in rec.arrays(60)


def test_no_frames_give_empty_arrays():
    a = record.Recorder().arrays(60)
    assert a["joints"].shape == (0, S.N_JOINTS, 3)
    assert a["post_position"].shape == (0, L.N_CLASSES["position"])
