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


def test_the_summary_and_motion_pace_measure_the_bone_turns(built_fixture, capsys):
    """The build's summary counts the frames where a humanoid bone turns by more than 30° (none in the
    fixture build); motion_pace measures the same over a split, and its --replay poses the takes again with
    this checkout's violinist from the sources the summary names: the very joints the build wrote. The
    pressed fingertips land on their stops within 3 frames of the note's start (p99)."""
    from offline_train.evaluation import motion_pace

    summary = json.loads((built_fixture / "summary.json").read_text())
    assert 5.0 < summary["max_bone_turn_deg"] < 30.0 and summary["bone_turn_frames_over_30"] == 0
    out = {}
    for mode in ("built", "replay"):
        path = built_fixture.parent / f"pace-{mode}.json"
        args = [str(built_fixture), "--split", "train", "--limit", "10", "--out", str(path)]
        assert motion_pace.main(args + (["--replay"] if mode == "replay" else [])) == 0
        out[mode] = json.loads(path.read_text())
    assert "with a bone turning by more than 10°" in capsys.readouterr().out
    assert out["built"]["frames_over"] > 0  # the fixture's fast notes exceed 10°: the counts say something
    assert out["built"]["landing_notes"] >= 10 and out["built"]["landing_p99_frames"] <= 3  # fingers land
    for key in ("frames", "frames_over", "bones_over", "landing_notes", "landing_p99_frames"):
        assert out["built"][key] == out["replay"][key], key
    assert out["built"]["max_deg"] == pytest.approx(out["replay"]["max_deg"], abs=1e-3)
    assert motion_pace.main([str(built_fixture), "--split", "nowhere"]) == 2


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


# --- real notes and rooms -------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def real_dir(tmp_path_factory):
    """A --real folder in the Iowa/rooms layout: a synthetic sample library and six synthetic rooms."""
    from test_augment import write_rooms
    from test_render_sampler import write_library

    root = tmp_path_factory.mktemp("real")
    write_library(root / "iowa_violin")
    write_rooms(root / "rooms")
    return root


@pytest.fixture(scope="session")
def built_real(real_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds_real")
    rc = B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--renderer", "sampler", "--real",
                 str(real_dir), "--room-holdout", "room_00,room_01", "--seed", "7", "--jobs", "1"])
    assert rc == 0
    return out


def test_sampler_build_plays_each_note_from_its_string_and_never_a_held_out_one(built_real):
    summary = json.loads((built_real / "summary.json").read_text())
    au = summary["audio"]
    held = set(au["sampler"]["held_out"])
    assert held == {"synth_G_58.flac", "synth_D_65.flac", "synth_A_72.flac", "synth_E_80.flac"}  # every-3
    assert au["sampler"]["holdout"] == "every-3" and au["sampler"]["takes"] == summary["performances"] == 5
    played = set(au["sampler"]["files_played"])
    assert played and not played & held
    col = list(B.NOTE_COLUMNS)
    for f in _files(built_real):
        with np.load(f) as z:
            assert str(z["sound"]).startswith("sampler:")
            files, per_note, notes = set(z["sampler_files"].tolist()), z["note_samples"], z["notes"]
            assert files <= played and len(per_note) == len(notes)
            for name, n in zip(per_note, notes, strict=True):
                if n[col.index("bow")] == -1:  # pizzicato: no sample
                    assert name == ""
                    continue
                assert name in files
                code = {"G": L.G, "D": L.D, "A": L.A, "E": L.E}[str(name).split("_")[1]]
                assert code == n[col.index("string")]
            info = json.loads(str(z["render_info"]))
            assert sum(info["articulations"].values()) > 0


def test_real_rooms_held_out_never_train(built_real, real_dir):
    summary = json.loads((built_real / "summary.json").read_text())
    rooms = summary["audio"]["rooms"]
    assert rooms["kind"] == "real" and rooms["held_out"] == ["room_00", "room_01"]
    assert set(rooms["train"]) == {f"room_{i:02d}" for i in range(2, 6)}
    for f in _files(built_real):
        with np.load(f) as z:
            aug = json.loads(str(z["augment"]))
            room = str(z["room"])
            assert aug["room"]["kind"] == "real" and aug["room"]["name"] == room
            assert 0 < aug["room"]["wet"] <= 1 and aug["mic"] and aug["noise"]["noise_dbfs"] < 0
            if f.parent.name != "test":
                assert room not in rooms["held_out"], f.name
            if aug["codec"] is not None:
                assert aug["codec"]["codec"] in ("mp3", "opus")
    # the job plan: over many pieces train/validation never draw a held-out room, test takes do
    pieces = [B.PieceRef(f"ytvf:p{i}", "ytvf", (f"p{i}.csv",)) for i in range(40)]
    splits = B.assign_splits(pieces, 0)
    jobs = B.make_jobs(pieces, splits, ["a", "b", "c"], ["sampler:iowa", "fluid:violin", "builtin:warm"],
                       takes=2, seed=0, fps=60, out="o", weights=B.sound_weights(
                           ["sampler:iowa", "fluid:violin", "builtin:warm"], 0.6),
                       rooms=(("r2", "r3", "r4"), ("r0", "r1")))
    assert all(j.room in ("r2", "r3", "r4") for j in jobs if j.split != "test")
    test_rooms = [j.room for j in jobs if j.split == "test"]
    assert {"r0", "r1"} & set(test_rooms) and {"r2", "r3", "r4"} & set(test_rooms)
    drawn = [j.sound for j in jobs if j.sound != "builtin:warm"]  # builtin:warm is the held-out sound
    assert 0.62 < np.mean([s == "sampler:iowa" for s in drawn]) < 0.88  # 0.6 / (0.6 + 0.2) = 0.75


def test_real_data_options_are_clear_errors_before_any_work(tmp_path, capsys, monkeypatch, real_dir):
    base = ["--ytvf", str(FIXTURES / "ytvf"), "--out", str(tmp_path / "o")]
    assert B.main([*base, "--renderer", "sampler"]) == 2
    assert "--real DIR" in capsys.readouterr().err
    assert B.main([*base, "--renderer", "builtin", "--rooms", "real"]) == 2
    assert "--rooms real" in capsys.readouterr().err
    assert B.main([*base, "--renderer", "builtin", "--real", str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
    rc = B.main([*base, "--renderer", "sampler", "--real", str(real_dir), "--sampler-holdout", "x.flac"])
    assert rc == 2
    assert "not found" in capsys.readouterr().err
    import offline_train.dataset.render.augment as A

    monkeypatch.setattr(A.shutil, "which", lambda name: None)
    assert B.main([*base, "--renderer", "builtin", "--codec-probability", "0.5"]) == 2
    assert "ffmpeg" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_mixed_without_real_data_keeps_the_old_pool():
    pool = B.sound_pool("mixed")
    assert not any(s.startswith("sampler:") for s in pool) and "builtin:warm" in pool
    assert B.sound_weights(pool, 0.5) is None


# --- the held-out-timbre test set ---------------------------------------------------------------------------
HELD_OUT_NOTES = {"synth_G_58.flac", "synth_D_65.flac", "synth_A_72.flac", "synth_E_80.flac"}  # every-3


@pytest.fixture(scope="session")
def built_held_out(real_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds_held_out")
    rc = B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--held-out-timbre", "--real",
                 str(real_dir), "--room-holdout", "room_00,room_01", "--seed", "7", "--jobs", "1"])
    assert rc == 0
    return out


def test_held_out_timbre_build_is_the_test_split_from_held_out_notes_in_held_out_rooms(built_held_out,
                                                                                       built_real):
    summary = json.loads((built_held_out / "summary.json").read_text())
    assert summary["held_out_timbre"] is True and summary["only_split"] == "test"
    assert {p.parent.name for p in _files(built_held_out)} == {"test"}
    # the same pieces and takes as the test split of the default build (same sources, seed and sounds)
    default_test = sorted(p.name for p in (built_real / "test").glob("*.npz"))
    assert sorted(p.name for p in _files(built_held_out)) == default_test
    assert summary["splits"]["test"]["performances"] == len(default_test) == summary["performances"]
    au = summary["audio"]
    assert au["sampler"]["notes_played"] == "held-out" and set(au["sampler"]["held_out"]) == HELD_OUT_NOTES
    assert set(au["sampler"]["files_played"]) <= HELD_OUT_NOTES and au["sampler"]["files_played"]
    assert au["rooms"]["kind"] == "held-out" and au["rooms"]["held_out"] == ["room_00", "room_01"]
    assert set(au["rooms"]["used"]) <= {"room_00", "room_01"}
    col = list(B.NOTE_COLUMNS)
    for f in _files(built_held_out):
        with np.load(f) as z, np.load(built_real / "test" / f.name) as d:
            assert int(z["seed"]) == int(d["seed"]) and str(z["performer"]) == str(d["performer"])
            assert np.array_equal(z["labels"], d["labels"]) and np.array_equal(z["notes"], d["notes"])
            assert str(z["sound"]).startswith("sampler:")
            assert set(z["sampler_files"].tolist()) <= HELD_OUT_NOTES
            for name, n in zip(z["note_samples"], z["notes"], strict=True):
                if n[col.index("bow")] != -1:
                    assert name in HELD_OUT_NOTES
                    code = {"G": L.G, "D": L.D, "A": L.A, "E": L.E}[str(name).split("_")[1]]
                    assert code == n[col.index("string")]
            aug = json.loads(str(z["augment"]))
            assert str(z["room"]) in ("room_00", "room_01") and aug["room"]["name"] == str(z["room"])
            assert aug["mic"] and aug["noise"] is not None  # the usual microphone and noise


def test_a_held_out_room_pool_serves_every_take():
    pieces = [B.PieceRef(f"ytvf:p{i}", "ytvf", (f"p{i}.csv",)) for i in range(40)]
    splits = B.assign_splits(pieces, 0)
    args = dict(takes=1, seed=0, fps=60, out="o", rooms=(("r0", "r1"), ()))
    jobs = B.make_jobs(pieces, splits, ["a", "b", "c"], ["sampler:iowa", "sampler:iowa-raw"], **args)
    test = [j for j in jobs if j.split == "test"]
    assert test and {j.room for j in jobs} <= {"r0", "r1"}  # (held-out rooms only: every split draws them)
    assert len({j.piece.key for j in test}) == sum(v == "test" for v in splits.values())


def test_sul_takes_are_sampler_takes_of_train_and_validation_pieces_only():
    pieces = [B.PieceRef(f"ytvf:p{i}", "ytvf", (f"p{i}.csv",)) for i in range(60)]
    splits = B.assign_splits(pieces, 0)
    sounds = ["sampler:iowa", "sampler:iowa-raw", "fluid:violin", "builtin:warm"]
    args = dict(takes=1, seed=0, fps=60, out="o", weights=B.sound_weights(sounds, 0.5),
                rooms=(("r2", "r3"), ("r0", "r1")))
    base = B.make_jobs(pieces, splits, ["a", "b", "c"], sounds, **args)
    jobs = B.make_jobs(pieces, splits, ["a", "b", "c"], sounds, sul_share=0.5, **args)
    assert [j for j in jobs if j.sul is None] == base  # every other take exactly as without sul takes
    sul = [j for j in jobs if j.sul is not None]
    eligible = sum(v != "test" for v in splits.values())
    assert 0.3 * eligible < len(sul) < 0.7 * eligible
    assert all(j.split != "test" and j.sound.startswith("sampler:") and j.room in ("r2", "r3") for j in sul)
    assert {j.sul for j in sul} == {L.G, L.D, L.A}
    assert len({j.stem for j in jobs}) == len(jobs) and all("-sul" in j.stem for j in sul)
    # no sampler in the pool: no sul take (the soundfonts' notes are not true to the string)
    assert B.make_jobs(pieces, splits, ["a", "b", "c"], ["fluid:violin", "builtin:warm"], sul_share=1.0,
                       takes=1, seed=0, fps=60, out="o") == B.make_jobs(
        pieces, splits, ["a", "b", "c"], ["fluid:violin", "builtin:warm"], takes=1, seed=0, fps=60, out="o")


def test_held_out_options_are_clear_errors_before_any_work(tmp_path, capsys, real_dir):
    base = ["--ytvf", str(FIXTURES / "ytvf"), "--out", str(tmp_path / "o"), "--real", str(real_dir)]
    assert B.main([*base, "--renderer", "sampler", "--sampler-notes", "held-out"]) == 2
    assert "--only-split test" in capsys.readouterr().err
    assert B.main([*base, "--renderer", "mixed", "--sampler-notes", "held-out", "--only-split", "test"]) == 2
    assert "--renderer sampler" in capsys.readouterr().err
    assert B.main([*base, "--renderer", "builtin", "--rooms", "held-out"]) == 2
    assert "--only-split test" in capsys.readouterr().err
    assert B.main([*base, "--held-out-timbre", "--room-holdout", "none"]) == 2
    assert "holds no room out" in capsys.readouterr().err
    assert B.main([*base, "--held-out-timbre", "--sampler-holdout", "none"]) == 2
    assert "holds no note out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        B.main([*base, "--held-out-timbre", "--renderer", "builtin"])
    assert "--held-out-timbre means --renderer sampler" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(tmp_path / "o"), "--held-out-timbre"])
    assert "--real DIR" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_codec_summary_line_groups_bitrates_by_codec():
    assert B.codec_line({"none": 388, "opus@148": 1, "mp3@96": 16, "mp3@160": 23, "opus@64": 2}) == \
        "mp3 39 (96–160 kbit/s), opus 3 (64–148 kbit/s), none 388"
    assert B.codec_line({"mp3@128": 2}) == "mp3 2 (128 kbit/s)" and B.codec_line({"none": 3}) == "none 3"
