"""BVH export (models.bvh): the file read back and posed by the BVH convention, Blender's importer, and
``syncviolin infer --bvh`` / ``listen --bvh``."""

import json
import socket
import subprocess
import threading

import numpy as np
import pytest
from conftest import REPO, blender_or_skip

from models import bvh as B
from models import humanoid as H
from models import skeleton as S
from realtime import cli

BLENDER_SCRIPT = REPO / "realtime" / "receivers" / "blender" / "import_bvh.py"


def _joints_of(path) -> np.ndarray:
    """A BVH file's joints, posed by the BVH convention, back in the native frame (T, 75, 3) m."""
    b = B.read_bvh(path)
    pos = B.from_bvh_axes(B.bvh_positions(b))
    out = np.zeros((len(pos), S.N_JOINTS, 3))
    out[:, [S.INDEX[n] for n in b.names]] = pos
    return out


def test_the_hierarchy_is_the_skeleton(demo_take, demo_joints):
    b = B.read_bvh(demo_take[1])
    assert b.names[0] == "pelvis" and sorted(b.names) == sorted(S.NAMES)
    for k, name in enumerate(b.names):
        parent = S.PARENTS[S.INDEX[name]]
        assert (b.parents[k] == -1) if parent < 0 else (b.names[b.parents[k]] == S.NAMES[parent])
        leaf = not any(p == k for p in b.parents)
        assert (b.ends[k] is not None) == leaf
        assert b.channels[k] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                 "Yrotation"]
    assert {n for k, n in enumerate(b.names) if b.ends[k] is not None} == {
        "head_top", *(S.NAMES[t] for t in S.RIGHT_TIPS + S.LEFT_TIPS), "r_heel", "l_heel", "r_toe", "l_toe"}
    with np.load(demo_take[0]) as z:
        assert b.frame_time == pytest.approx(1.0 / int(z["fps"]), rel=1e-9)
        assert len(b.motion) == len(z["joints"])
    # the OFFSETs are the T-pose rest skeleton of the take's median bone lengths, in centimetres, Y up
    rest = H.rest_skeleton(H.model_lengths(demo_joints))
    got = np.array(b.offsets)[[b.names.index(S.NAMES[j]) for j in range(1, S.N_JOINTS)]]
    np.testing.assert_allclose(got, B.to_bvh_axes(rest.offsets[1:]), atol=0.01)
    assert b.offsets[0][1] > 80 and b.offsets[0][0] == 0 and b.offsets[0][2] == 0  # the pelvis, cm above


def test_round_trip_gives_back_every_joint(demo_take, demo_joints):
    got = _joints_of(demo_take[1])
    assert np.linalg.norm(got - demo_joints, axis=-1).max() < 0.005


def test_axes_and_units():
    """Native (metres, z up, x right, y forward) → BVH centimetres (X the performer's left, Y up, Z
    forward), right-handed both."""
    np.testing.assert_allclose(B.to_bvh_axes([1.0, 2.0, 3.0]), [-100.0, 300.0, 200.0])
    np.testing.assert_allclose(B.from_bvh_axes(B.to_bvh_axes([0.1, -0.2, 1.3])), [0.1, -0.2, 1.3])
    assert np.linalg.det(B.BVH_FROM_NATIVE) == pytest.approx(1.0)


def test_rigid_file_poses_the_rest_skeleton_by_the_rotations(tmp_path, demo_joints):
    """exact=False: rotations only, bones of the take's median lengths; every humanoid bone points where
    the joints' does, and the joints come within the model's own bone-length wobble."""
    joints = demo_joints[::7]
    path = B.write_bvh(tmp_path / "rigid.bvh", joints, 60.0, exact=False)
    b = B.read_bvh(path)
    assert all(len(c) == 3 for c in b.channels[1:]) and len(b.channels[0]) == 6
    got = _joints_of(path)
    pose, rest = H.retarget(joints), H.rest_skeleton(H.model_lengths(joints))
    np.testing.assert_allclose(got, H.forward_kinematics(pose.rotations, rest.offsets, pose.root), atol=1e-5)
    d_got, d_want = H.bone_directions(got), H.bone_directions(joints)
    assert np.degrees(np.arccos(np.clip(np.sum(d_got * d_want, -1), -1, 1))).max() < 2.0
    assert np.median(np.linalg.norm(got - joints, axis=-1)) < 0.01


def test_chunks_write_the_same_file(demo_joints):
    """Long takes are retargeted and written a chunk at a time (memory stays flat): the same text, the
    angles continuous across the chunk borders."""
    import io

    joints = demo_joints[:300]
    whole, chunked = io.StringIO(), io.StringIO()
    B.write_take(whole, joints, 60.0, chunk=10_000)
    B.write_take(chunked, joints, 60.0, chunk=7)
    assert chunked.getvalue() == whole.getvalue()


def test_euler_zxy_round_trip():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(400, 4))
    R = H.quat_to_matrix(q)
    # and the gimbal: x = ±90°
    locked = B.rotation_from_channels("ZXY", np.array([[30.0, 90.0, 10.0], [-50.0, -90.0, 0.0]]))
    R = np.concatenate([R, locked])
    ang = np.rad2deg(B.euler_zxy(R))
    np.testing.assert_allclose(B.rotation_from_channels("ZXY", ang), R, atol=1e-9)
    np.testing.assert_allclose(B.rotation_from_channels("Z", [[90.0]])[0] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                               atol=1e-12)


def test_a_take_with_no_frames_still_writes_a_hierarchy(tmp_path):
    path = B.write_bvh(tmp_path / "empty.bvh", np.zeros((0, S.N_JOINTS, 3)), 60)
    b = B.read_bvh(path)
    assert len(b.names) == S.N_JOINTS and b.motion.shape == (0, 6 * S.N_JOINTS)
    with pytest.raises(ValueError):
        B.write_bvh(tmp_path / "bad.bvh", np.zeros((2, 3)), 60)


@pytest.mark.integration
def test_blender_imports_the_file_and_its_bones_sit_on_the_joints(demo_take, demo_joints, tmp_path):
    """Blender from Debian, headless, by realtime/receivers/blender/import_bvh.py: its BVH importer
    (Forward −Z, Up Y, Scale 0.01) puts every bone's head (in world space) on its joint at sampled frames,
    within 5 mm: Blender's (x, y, z) = native (−x, −y, z) in metres, at the file's 60 fps."""
    blender = blender_or_skip()
    out = tmp_path / "heads.json"
    T = len(demo_joints)
    frames = [0, 1, T // 3, T // 2, T - 1]
    proc = subprocess.run([blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                           str(BLENDER_SCRIPT), "--", str(demo_take[1]), "--heads", str(out),
                           "--frames", ",".join(map(str, frames)), "--save", str(tmp_path / "take.blend")],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0 and out.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (tmp_path / "take.blend").exists()
    res = json.loads(out.read_text())
    assert res["fps"] == pytest.approx(60.0, rel=1e-6) and res["frame_end"] >= T
    flip = np.array([-1.0, -1.0, 1.0])
    for f in frames:
        heads = res["frames"][str(f)]
        assert set(heads) == set(S.NAMES)
        got = np.array([heads[n] for n in S.NAMES])
        assert np.linalg.norm(got - demo_joints[f] * flip, axis=-1).max() < 0.005, f


# ---------------------------------------------------------------- the command line
def _main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


@pytest.fixture
def tone(tmp_path):
    import soundfile as sf

    sr = 24000
    t = np.arange(2 * sr) / sr
    path = tmp_path / "tone.wav"
    sf.write(path, (0.3 * np.sin(2 * np.pi * 440.0 * t)).astype(np.float32), sr)
    return path


def test_infer_bvh_is_the_npz_take(tone, tmp_path, capsys):
    out, bvh = tmp_path / "pred.npz", tmp_path / "sub" / "take.bvh"
    rc, text = _main(capsys, "infer", tone, "--out", out, "--bvh", bvh)
    assert rc == 0, text
    assert str(bvh) in text
    with np.load(out) as z:
        joints, fps = z["joints"].astype(np.float64), int(z["fps"])
    assert B.read_bvh(bvh).frame_time == pytest.approx(1.0 / fps)
    assert np.linalg.norm(_joints_of(bvh) - joints, axis=-1).max() < 0.005
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.parametrize("how", ["directory", "under_a_file"])
def test_an_unwritable_bvh_path_is_one_error_before_any_work(how, tone, tmp_path, capsys):
    if how == "directory":
        bvh = tmp_path
    else:
        (tmp_path / "file").write_text("x")
        bvh = tmp_path / "file" / "take.bvh"
    out = tmp_path / "pred.npz"
    rc, text = _main(capsys, "infer", tone, "--out", out, "--bvh", bvh)
    assert rc == 2 and not out.exists()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--bvh" in lines[0] and "error" in lines[0], text
    # listen says so at once too, not after waiting for a stream
    rc, text = _main(capsys, "listen", "--port", "9", "--out", tmp_path / "s.npz", "--bvh", bvh,
                     "--wait", "30")
    assert rc == 2 and "--bvh" in text and not (tmp_path / "s.npz").exists()


def test_listen_bvh_is_what_arrived(tone, tmp_path, capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, bvh = tmp_path / "streamed.npz", tmp_path / "streamed.bvh"
    res = {}
    t = threading.Thread(target=lambda: res.setdefault("rc", cli.main(
        ["listen", "--port", str(port), "--out", str(out), "--bvh", str(bvh), "--idle", "1", "--coords",
         "unity", "--quiet"])))
    t.start()
    import time

    time.sleep(0.5)
    assert cli.main(["replay", str(tone), "--fast", "--coords", "unity", "--osc", f"127.0.0.1:{port}",
                     "--quiet"]) == 0
    t.join(20)
    assert res.get("rc") == 0
    with np.load(out) as z:
        joints = z["joints"].astype(np.float64)
    assert len(joints) == 2 * 60
    assert B.read_bvh(bvh).frame_time == pytest.approx(1.0 / 60)
    assert np.linalg.norm(_joints_of(bvh) - joints, axis=-1).max() < 0.005
