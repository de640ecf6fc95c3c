"""The dataset builder end to end on real YTVF pieces and on the hand-written fixture pieces, and the motion
invariants on what it built."""

import json
import shutil

import numpy as np
import pytest
from conftest import FIXTURES
from scipy.stats import spearmanr

from models import labels as L
from models import skeleton as S
from models.features import FeatureConfig, logmel
from offline_train.dataset import build as B
from offline_train.dataset.readers import read_ytvf


@pytest.fixture(scope="session")
def built(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    rc = B.main(["--ytvf", str(shared_data / "ytvf"), "--out", str(out), "--pieces", "3",
                 "--renderer", "builtin", "--seed", "7"])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def built_fixture(tmp_path_factory):
    """The three hand-written YTVF fixture pieces (tests/fixtures/ytvf): one per split, a few seconds."""
    out = tmp_path_factory.mktemp("ds_fixture")
    rc = B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--renderer", "builtin", "--seed", "7"])
    assert rc == 0
    return out


@pytest.fixture(params=["built", "built_fixture"])
def build(request):
    """Each build in turn: the real YTVF pieces (skipped without the data) and the fixture pieces."""
    return request.getfixturevalue(request.param)


def _files(out):
    return sorted(out.glob("*/*.npz"))


def test_layout_and_summary(build):
    files = _files(build)
    splits = {f.parent.name for f in files}
    assert splits == {"train", "validation", "test"}
    summary = json.loads((build / "summary.json").read_text())
    assert summary["pieces"] == 3 and summary["performances"] == len(files)
    assert summary["skipped"] == 0
    assert not list(build.glob("*/.*.tmp"))
    # split by piece: one piece never in two splits
    owner = {}
    for f in files:
        with np.load(f) as z:
            assert owner.setdefault(str(z["piece"]), f.parent.name) == f.parent.name
    # the test piece carries held-out performer and sound takes
    test_perf = {str(np.load(f)["performer"]) for f in build.glob("test/*.npz")}
    train_perf = {str(np.load(f)["performer"]) for f in build.glob("train/*.npz")}
    assert test_perf - train_perf


def test_file_contract(build):
    for f in _files(build):
        with np.load(f) as z:
            audio, sr, fps = z["audio"], int(z["sr"]), int(z["fps"])
            T = len(z["mel"])
            assert audio.dtype == np.float32 and audio.ndim == 1 and sr == 24_000 and fps == 60
            assert z["mel"].shape == (len(audio) // 400, 128) and z["mel"].dtype == np.float32
            assert z["labels"].shape == (T, 4) and z["labels"].dtype == np.int8
            L.check_labels(z["labels"])
            assert z["joints"].shape == (T, 75, 3) and z["joints"].dtype == np.float32
            np.testing.assert_array_equal(z["parents"], S.PARENTS)
            assert str(z["performer"]) and str(z["source"]) == "ytvf"
            assert np.all(np.isfinite(audio)) and np.max(np.abs(audio)) <= 1.0
            # the stored mel is the models/ extractor's output on the stored audio
            np.testing.assert_allclose(logmel(audio[: 60 * 400], FeatureConfig()), z["mel"][:60], atol=1e-5)
            # every head is exercised; there is playing and there is silence
            assert np.mean(z["labels"][:, 0] != L.NONE["bow"]) > 0.5
            assert np.any(np.all(z["labels"] == L.NONE_ROW, axis=1))


def _rho(a, b):
    """Spearman rho, or None where it is undefined (a piece played on one string or in one position)."""
    if len(np.unique(a)) < 2:
        return None
    return spearmanr(a, b).statistic


def _invariants(z):
    j = z["joints"].astype(np.float64)
    fps = int(z["fps"])
    lab = z["labels"]
    bl = S.bone_lengths(j)
    bone_dev = np.max(np.abs(bl - bl[0]))
    vel = np.diff(j, axis=0) * fps  # (T-1, 75, 3), velocity between frame t and t+1
    speed = np.max(np.linalg.norm(vel, axis=-1))
    # right wrist lateral velocity vs bow direction (down bow: +x)
    vx = np.gradient(j[:, S.INDEX["r_wrist"], 0]) * fps
    bowed = lab[:, 0] != L.NONE["bow"]
    moving = bowed & (np.abs(vx) > 0.02)
    agree = np.mean(np.sign(vx[moving]) == np.where(lab[moving, 0] == L.DOWN, 1, -1))
    # elbow height vs string (E=0 … G=3) over bowed frames
    rho_elbow = _rho(lab[bowed, 1], j[bowed, S.INDEX["r_elbow"], 2])
    # left wrist to left shoulder vs position over pressed frames
    pressed = (lab[:, 2] != L.OPEN) & (lab[:, 2] != L.NONE["finger"])
    dist = np.linalg.norm(j[:, S.INDEX["l_wrist"]] - j[:, S.INDEX["l_shoulder"]], axis=-1)
    rho_pos = _rho(lab[pressed, 3], dist[pressed])
    return bone_dev, speed, agree, rho_elbow, rho_pos


def test_motion_invariants_on_every_built_piece(build):
    defined = {"string": 0, "position": 0}
    for f in _files(build):
        with np.load(f) as z:
            bone_dev, speed, agree, rho_elbow, rho_pos = _invariants(z)
        assert bone_dev <= 1e-4, f"{f.name}: bone length varies by {bone_dev * 1000:.3f} mm"
        assert speed <= 8.0, f"{f.name}: a joint moves at {speed:.2f} m/s"
        assert agree >= 0.90, f"{f.name}: right wrist x velocity agrees with the bow on {agree:.1%}"
        if rho_elbow is not None:
            defined["string"] += 1
            assert rho_elbow >= 0.3, f"{f.name}: elbow height vs string rho = {rho_elbow:.2f}"
        if rho_pos is not None:
            defined["position"] += 1
            assert rho_pos <= -0.3, f"{f.name}: wrist-shoulder distance vs position rho = {rho_pos:.2f}"
    # the first three YTVF pieces use all four strings and (but for the Minuet, in 1st position only)
    # several positions, so both correlations are checked on real pieces; each fixture piece crosses
    # strings and leaves the 1st position
    assert defined["string"] >= 3 and defined["position"] >= 2, defined


def test_fixture_build_plays_every_annotated_note(built_fixture):
    """Each fixture take holds every note of its file, as annotated, and the reader's repairs."""
    files = _files(built_fixture)
    assert len(files) == 5  # three pieces, the test piece with its two held-out takes
    cols = list(B.NOTE_COLUMNS)
    for f in files:
        with np.load(f) as z:
            piece = read_ytvf(FIXTURES / "ytvf" / f"{z['name']}.csv")
            notes, repairs = z["notes"], json.loads(str(z["repairs"]))
        assert repairs == piece.meta["repairs"] and repairs, f.name
        placed = notes[:, [cols.index(c) for c in ("pitch", "string", "position", "finger")]]
        written = [(n.pitch, n.string, n.position, n.finger) for n in piece.notes]
        assert sorted(map(tuple, placed.tolist())) == sorted(written), f.name
        assert np.sum(notes[:, cols.index("bow")] == -1) == sum(n.pizz for n in piece.notes), f.name
        assert np.all(np.diff(notes[:, cols.index("start_s")]) >= 0)


def test_split_is_deterministic_and_by_piece():
    pieces = [B.PieceRef(f"ytvf:p{i}", "ytvf", (f"p{i}.csv",)) for i in range(24)]
    pieces += [B.PieceRef(f"tnua:q{i}", "tnua", tuple(f"vio{k}_q{i}.csv" for k in range(1, 11)))
               for i in range(12)]
    a, b, c = B.assign_splits(pieces, 0), B.assign_splits(pieces, 0), B.assign_splits(pieces, 1)
    assert a == b and a != c
    for src in ("ytvf", "tnua"):
        got = [a[p.key] for p in pieces if p.source == src]
        assert {"train", "validation", "test"} <= set(got)
        assert got.count("train") > got.count("test")


def test_bad_csv_is_skipped_and_counted(tmp_path, capsys):
    src = tmp_path / "ytvf"
    src.mkdir()
    # third of the four files by name: with seed 0 the test piece, so its two extra takes are not of a bad
    # file and each bad file is skipped once
    shutil.copy(FIXTURES / "ytvf" / "Nocturne in G.csv", src / "Nocturne in G.csv")
    (src / "Broken.csv").write_text("pitch,bars,start,duration,string,position,finger,bowing,harmonic\n"
                                    "76,1,0,1,3,1,1,1,\n77,1,one,1,3,1,2,2,\n")
    (src / "Empty.csv").write_text("pitch,bars,start,duration,string,position,finger,bowing,harmonic\n")
    (src / "Too low.csv").write_text("pitch,bars,start,duration,string,position,finger,bowing,harmonic\n"
                                     "40,1,0,1,1,1,1,1,\n")
    out = tmp_path / "out"
    rc = B.main(["--ytvf", str(src), "--out", str(out), "--renderer", "builtin", "--jobs", "1"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == 3 and summary["performances"] >= 1
    why = "\n".join(summary["skipped_why"])
    assert "Broken.csv" in why and "row 3" in why
    assert "Empty.csv" in why and "Too low.csv" in why
    assert "skipped 3" in capsys.readouterr().out
    assert not list(out.glob("*/.*.tmp"))
    assert all(f.stat().st_size > 0 for f in out.glob("*/*.npz"))


def test_bad_settings_are_clear_errors(tmp_path, capsys):
    assert B.main(["--ytvf", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        B.main(["--out", str(tmp_path / "o")])  # no source at all


def test_missing_fluidsynth_is_a_clear_error_before_any_work(tmp_path, capsys, monkeypatch):
    import offline_train.dataset.render as R

    def no_library(renderer=None):
        raise R.RenderError("FluidSynth library not found: install the Debian package libfluidsynth3")

    monkeypatch.setattr(R, "available_sounds", no_library)
    out = tmp_path / "o"
    rc = B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--renderer", "fluidsynth"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--renderer fluidsynth" in err and "libfluidsynth3" in err
    assert not out.exists()  # nothing started, nothing half-written
