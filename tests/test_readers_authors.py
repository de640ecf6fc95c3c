"""Authors' data layout: small takes written with joblib.dump in tmp_path and read back."""

from __future__ import annotations

from pathlib import Path

import joblib
import numpy as np
import pytest
import soundfile as sf

from models import labels as L
from offline_train.dataset.readers import (
    AuthorsItem,
    AuthorsLayoutError,
    iter_authors,
    list_authors,
    read_authors,
)
from offline_train.dataset.readers.authors import (
    AUDIO_DIR,
    JOINTS_DIR,
    MEL_DIR,
    ONEHOT_DIR,
    SPLITS,
    decode_audio,
)

T = 40
SR = 16_000


def _codes(t: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(0, L.N_CLASSES[h], t) for h in L.HEADS], axis=1).astype(np.int8)


def _dump(root: Path, folder: str, split: str, name: str, obj) -> Path:
    d = root / folder / split
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{name}.jb"
    joblib.dump(obj, p)
    return p


def _take(root: Path, split: str, name: str, *, t: int = T, seed: int = 0, flat_joints: bool = False,
          audio=None, t_mel: int | None = None, t_joints: int | None = None) -> dict:
    rng = np.random.default_rng(seed)
    mel = rng.normal(size=(128, t_mel or t)).astype(np.float32)
    joints = rng.normal(size=(t_joints or t, 75, 3)).astype(np.float32)
    codes = _codes(t, seed)
    _dump(root, MEL_DIR, split, name, mel)
    _dump(root, JOINTS_DIR, split, name, joints.reshape(len(joints), 225) if flat_joints else joints)
    _dump(root, ONEHOT_DIR, split, name, L.to_authors_onehot(codes))
    if audio is not None:
        _dump(root, AUDIO_DIR, split, name, audio)
    return {"mel": mel, "joints": joints, "codes": codes}


@pytest.fixture
def layout(tmp_path):
    root = tmp_path / "data"
    for split in SPLITS:
        for f in (MEL_DIR, JOINTS_DIR, ONEHOT_DIR, AUDIO_DIR):
            (root / f / split).mkdir(parents=True)
    wave = np.sin(np.linspace(0, 200, T * SR // 30)).astype(np.float32)
    takes = {
        "b_take": _take(root, "train", "b_take", seed=1, audio=wave),
        "a_take": _take(root, "train", "a_take", seed=2, flat_joints=True, audio=(wave, SR)),
        "c_take": _take(root, "train", "c_take", seed=3, audio={"y": wave, "sr": SR}),
        "v_take": _take(root, "validation", "v_take", seed=4),
    }
    return root, takes, wave


def test_round_trip_shapes_dtypes_and_codes(layout):
    root, takes, wave = layout
    assert list_authors(root, "train") == ["a_take", "b_take", "c_take"]
    for name in ("a_take", "b_take", "c_take"):
        it = read_authors(root, "train", name)
        assert isinstance(it, AuthorsItem) and it.name == name and it.split == "train" and it.fps == 30
        assert it.mel.shape == (T, 128) and it.mel.dtype == np.float32
        assert it.joints.shape == (T, 75, 3) and it.joints.dtype == np.float32
        assert it.labels.shape == (T, 4) and it.labels.dtype == np.int8
        np.testing.assert_array_equal(it.mel, takes[name]["mel"].T)
        np.testing.assert_array_equal(it.joints, takes[name]["joints"])
        np.testing.assert_array_equal(it.labels, takes[name]["codes"])
        np.testing.assert_array_equal(it.audio, wave)
        assert it.warnings == [] and it.n_frames == T
    assert read_authors(root, "train", "b_take").sr is None  # a bare array carries no rate
    assert read_authors(root, "train", "a_take").sr == SR
    assert read_authors(root, "train", "c_take").sr == SR
    v = read_authors(root, "validation", "v_take")
    assert v.audio is None and v.sr is None and any("no audio" in w for w in v.warnings)
    assert [it.name for it in iter_authors(root, "train")] == ["a_take", "b_take", "c_take"]
    assert list_authors(root, "test") == []


def test_onehot_group_order_against_known_codes(tmp_path):
    # rows 0-4 string (E A D G none), 5-10 finger, 11-23 position, 24-26 bow (up down none)
    oh = np.zeros((27, 3), dtype=np.float32)
    oh[[2, 5 + 3, 11 + 4, 24 + 1], 0] = 1  # D string, ring finger, 5th position, down bow
    oh[[0, 5 + 0, 11 + 0, 24 + 0], 1] = 1  # E string, open, 1st position, up bow
    oh[[4, 5 + 5, 11 + 12, 24 + 2], 2] = 1  # silence: none everywhere
    root = tmp_path / "d"
    _dump(root, MEL_DIR, "test", "x", np.zeros((128, 3), np.float32))
    _dump(root, JOINTS_DIR, "test", "x", np.zeros((3, 75, 3), np.float32))
    _dump(root, ONEHOT_DIR, "test", "x", oh)
    it = read_authors(root, "test", "x")
    expected = [[L.DOWN, L.D, 3, 4], [L.UP, L.E, L.OPEN, 0], list(L.NONE_ROW)]
    np.testing.assert_array_equal(it.labels, np.array(expected, dtype=np.int8))
    assert L.names(it.labels[0]) == {"bow": "down", "string": "D", "finger": "ring", "position": "5"}


def test_wav_files_are_found_in_the_split_or_flat(layout):
    root, _, wave = layout
    _take(root, "test", "w1")
    _take(root, "test", "w2")
    sf.write(root / AUDIO_DIR / "test" / "w1.wav", np.stack([wave, wave], axis=1), SR)
    sf.write(root / AUDIO_DIR / "w2.wav", wave, SR)
    w1 = read_authors(root, "test", "w1")
    assert w1.sr == SR and w1.audio.shape == wave.shape and any("mixed down" in w for w in w1.warnings)
    w2 = read_authors(root, "test", "w2")
    assert w2.sr == SR and np.abs(w2.audio - wave).max() < 1e-3 and w2.warnings == []


def test_small_frame_mismatch_is_trimmed_with_a_warning(tmp_path):
    root = tmp_path / "d"
    _take(root, "train", "x", t=T, t_mel=T + 2, t_joints=T + 1)
    it = read_authors(root, "train", "x")
    assert it.n_frames == T and it.joints.shape[0] == T and it.labels.shape[0] == T
    assert len(it.warnings) == 1 and "trimmed to 40" in it.warnings[0]


def test_large_frame_mismatch_names_the_files(tmp_path):
    root = tmp_path / "d"
    _take(root, "train", "x", t=T, t_joints=T + 5)
    with pytest.raises(AuthorsLayoutError) as e:
        read_authors(root, "train", "x")
    msg = str(e.value)
    assert "disagree" in msg
    assert f"{JOINTS_DIR}/train/x.jb: {T + 5}" in msg and f"{MEL_DIR}/train/x.jb: {T}" in msg


def test_missing_folder_and_files(tmp_path):
    root = tmp_path / "d"
    _dump(root, MEL_DIR, "train", "x", np.zeros((128, 4), np.float32))
    with pytest.raises(AuthorsLayoutError, match=rf"expected .*{JOINTS_DIR}/train/ .*DESIGN\.md §8"):
        list_authors(root, "train")
    with pytest.raises(AuthorsLayoutError, match=r"expected .*aud/validation/"):
        list_authors(root, "validation")
    (root / JOINTS_DIR / "train").mkdir(parents=True)
    (root / ONEHOT_DIR / "train").mkdir(parents=True)
    with pytest.raises(AuthorsLayoutError, match=r"2 file\(s\) of train takes are missing: .*x.jb"):
        list_authors(root, "train")
    with pytest.raises(AuthorsLayoutError, match="split must be one of"):
        list_authors(root, "valid")
    with pytest.raises(AuthorsLayoutError, match="not a directory"):
        list_authors(tmp_path / "nowhere", "train")


@pytest.mark.parametrize("folder,obj,what", [
    (MEL_DIR, np.zeros((64, T), np.float32), "expected a log-mel of shape (128, T)"),
    (MEL_DIR, "not an array", "real numeric array"),
    (JOINTS_DIR, np.zeros((T, 74, 3), np.float32), "expected keypoints of shape (T, 75, 3) or (T, 225)"),
    (ONEHOT_DIR, np.zeros((23, T), np.float32), "expected a one-hot of shape (27, T)"),
    (ONEHOT_DIR, np.zeros((27, T), np.float32), "the string group (rows 0..4) sums to 0 at frame 0"),
    (ONEHOT_DIR, np.full((27, T), 2.0, np.float32), "values must lie in [0, 1]"),
])
def test_bad_arrays_are_refused_with_the_file_named(tmp_path, folder, obj, what):
    root = tmp_path / "d"
    _take(root, "train", "x")
    p = _dump(root, folder, "train", "x", obj)
    with pytest.raises(AuthorsLayoutError) as e:
        read_authors(root, "train", "x")
    assert str(p) in str(e.value) and what in str(e.value)


def test_nan_is_refused(tmp_path):
    root = tmp_path / "d"
    take = _take(root, "train", "x")
    j = take["joints"].copy()
    j[7, 40, 1] = np.nan
    _dump(root, JOINTS_DIR, "train", "x", j)
    with pytest.raises(AuthorsLayoutError, match=r"NaN/inf value\(s\), the first at index \(7, 40, 1\)"):
        read_authors(root, "train", "x")


def test_unreadable_file(tmp_path):
    root = tmp_path / "d"
    _take(root, "train", "x")
    (root / MEL_DIR / "train" / "x.jb").write_bytes(b"not a joblib file")
    with pytest.raises(AuthorsLayoutError, match="cannot be read with joblib"):
        read_authors(root, "train", "x")


def test_audio_variants():
    p = Path("a.jb")
    y = np.arange(10, dtype=np.float32) / 10
    for obj, sr in [(y, None), ((y, 22050), 22050), ((22050, y), 22050), ([y, 8000.0], 8000),
                    ({"audio": y, "sample_rate": 24000}, 24000), ({"wav": y}, None), (y[None, :], None)]:
        a, r = decode_audio(obj, p)
        np.testing.assert_array_equal(a, y)
        assert r == sr and a.dtype == np.float32
    pcm, _ = decode_audio(np.array([0, 16384, -32767], dtype=np.int16), p)
    np.testing.assert_allclose(pcm, [0, 0.5, -1], atol=1e-4)
    for bad, what in [(np.zeros((2, 10)), "expected mono audio"), ("wave", "got str"),
                      ({"y": y, "audio": y}, "one audio key"), ((y, -5), "positive whole sample rate"),
                      ((y, y), "got tuple of shape (2, 10)"), (np.zeros(0), "expected mono audio")]:
        with pytest.raises(AuthorsLayoutError) as e:
            decode_audio(bad, p)
        assert what in str(e.value), (bad, str(e.value))
