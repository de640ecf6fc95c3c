"""The vmc profile (realtime.osc.VmcEncoder), the props (models.instrument.props) in every stream, the
rotation presets (models.skeleton.convert_rotation), per-destination profiles, and the start-up errors of
--height, --profile vmc with --coords (issue 15, items 2, 3 and 8). Receivers written by others: python-osc's
parser and liblo's oscdump; a receiver written here rebuilds the joints by forward kinematics."""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Collector
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from test_osc import LineReader, free_udp_port, needs, stop

from models import humanoid as HU
from models import instrument as INS
from models.skeleton import COORD_PRESETS, convert_coords, convert_rotation, native_rotation
from realtime import cli, osc
from realtime.capture import Capture
from realtime.errors import EngineError
from realtime.osc import Destination, Message, OscDecodeError, OscError, OscOutput, check_message

REPO = Path(__file__).resolve().parents[1]
CODES = np.array([1, 2, 3, 4], np.int8)
CONF = np.array([0.5, 0.25, 0.75, 1.0])
N_VMC = 1 + HU.N_BONES + 2 + 2  # root, bones, two trackers, OK, T


# ---------------------------------------------------------------- helpers
def py_messages(datagram: bytes) -> list[OscMessage]:
    """python-osc's own parse of a datagram: a bundle's messages in order, or the one message."""
    if OscBundle.dgram_is_bundle(datagram):
        return [m for m in OscBundle(datagram)]
    return [OscMessage(datagram)]


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (x, y, z, w), as Unity's ``Quaternion * Quaternion``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by unit quaternion q (x, y, z, w), as Unity's ``Quaternion * Vector3``."""
    u, w = np.asarray(q[:3]), q[3]
    return v + 2.0 * w * np.cross(u, v) + 2.0 * np.cross(u, np.cross(u, v))


def vmc_frames(datagrams: list[bytes]) -> list[dict]:
    """A VMC receiver: the frames of a stream, each {"root": (pos, rot), "bones": {name: (pos, rot)},
    "trackers": {name: (pos, rot)}, "ok": int, "t": float}; a frame ends with /VMC/Ext/T."""
    frames, cur = [], {"bones": {}, "trackers": {}}
    for d in datagrams:
        for m in py_messages(d):
            a = m.params
            if m.address == "/VMC/Ext/Root/Pos":
                cur["root"] = (np.array(a[1:4]), np.array(a[4:8]))
            elif m.address == "/VMC/Ext/Bone/Pos":
                cur["bones"][a[0]] = (np.array(a[1:4]), np.array(a[4:8]))
            elif m.address == "/VMC/Ext/Tra/Pos":
                cur["trackers"][a[0]] = (np.array(a[1:4]), np.array(a[4:8]))
            elif m.address == "/VMC/Ext/OK":
                cur["ok"] = a[0]
            elif m.address == "/VMC/Ext/T":
                cur["t"] = a[0]
                frames.append(cur)
                cur = {"bones": {}, "trackers": {}}
    return frames


def fk_heads(frame: dict) -> np.ndarray:
    """(52, 3) each bone's head in Unity axes, by forward kinematics of what arrived (local positions and
    rotations relative to the parent bone, the Hips relative to the root), Unity's humanoid hierarchy."""
    root_pos, root_rot = frame["root"]
    world = np.zeros((HU.N_BONES, 3))
    rot = np.zeros((HU.N_BONES, 4))
    for b, name in enumerate(HU.BONE_NAMES):
        lp, lq = frame["bones"][name]
        p = HU.BONE_PARENTS[b]
        ppos, prot = (root_pos, root_rot) if p < 0 else (world[p], rot[p])
        world[b] = ppos + qrot(prot, lp)
        rot[b] = qmul(prot, lq)
    return world


@pytest.fixture(scope="module")
def take(demo_joints) -> np.ndarray:
    return np.asarray(demo_joints[:240], np.float64)


# ---------------------------------------------------------------- rotations in the presets
@pytest.mark.parametrize("preset", COORD_PRESETS)
def test_convert_rotation_turns_the_presets_vectors_as_the_native_ones(preset):
    """A quaternion in a preset's axes rotates the preset's vectors as the native one rotates the native
    vectors, both ways; the maps are reflections (unity, unreal): the axis is mapped and the sense flips."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = rng.normal(size=(200, 3))
    qp = convert_rotation(q, preset)
    turned_native = np.array([qrot(a, b) for a, b in zip(q, v, strict=True)])
    turned_there = np.array([qrot(a, b) for a, b in zip(qp, convert_coords(v, preset), strict=True)])
    np.testing.assert_allclose(turned_there, convert_coords(turned_native, preset), atol=1e-9)
    back = np.array([qrot(a, b) for a, b in zip(native_rotation(qp, preset), v, strict=True)])
    np.testing.assert_allclose(back, turned_native, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(qp, axis=1), 1.0)
    # the matrix way: M R Mᵀ (M the axis permutation) is the rotation of the converted quaternion
    M = convert_coords(np.eye(3), preset).T / (100.0 if preset == "unreal" else 1.0)
    np.testing.assert_allclose(HU.quat_to_matrix(qp), M @ HU.quat_to_matrix(q) @ M.T, atol=1e-12)
    if preset == "unity":
        np.testing.assert_array_equal(qp, q[:, [0, 2, 1, 3]] * [-1, -1, -1, 1])


# ---------------------------------------------------------------- the props: one estimate
def test_props_are_the_estimate_with_their_axes(take):
    p = INS.props(take)
    v_ref, b_ref = INS._estimate_numpy(take)
    np.testing.assert_allclose(p.violin, v_ref, atol=1e-6)
    np.testing.assert_allclose(p.bow, b_ref, atol=1e-6)
    v, b = INS.estimate_from_joints(take)
    np.testing.assert_array_equal(v, p.violin.astype(np.float32))
    np.testing.assert_array_equal(b, p.bow.astype(np.float32))
    R, Rb = HU.quat_to_matrix(p.violin_rotation), HU.quat_to_matrix(p.bow_rotation)
    # a model attached at the prop's origin with the prop's rotation has its points where the estimate is
    np.testing.assert_allclose(p.violin, p.violin_position[:, None] +
                               np.einsum("tij,pj->tpi", R, INS.VIOLIN_POINTS_LOCAL), atol=1e-12)
    np.testing.assert_allclose(p.violin_position, p.violin[:, 3])  # the origin is the endpin
    np.testing.assert_allclose(p.bow_position, p.bow[:, 0])  # … the frog
    np.testing.assert_allclose(p.bow[:, 1], p.bow[:, 0] + INS.BOW_LENGTH * Rb[:, :, 1], atol=1e-12)  # +y
    assert (np.einsum("ti,ti->t", Rb[:, :, 2], R[:, :, 2]) > 0).all()  # the stick: away from the top
    assert (np.einsum("ti,ti->t", R[:, :, 1], p.violin[:, 0] - p.violin[:, 3]) > 0.5).all()  # +y: the scroll
    assert np.allclose(np.linalg.det(R), 1) and np.allclose(np.linalg.det(Rb), 1)
    one = INS.props(take[7])  # one frame, as the streams call it
    np.testing.assert_allclose(one.bow_rotation[0], p.bow_rotation[7])


def test_props_in_the_frame_profile_in_each_preset(take):
    p = INS.props(take[5])
    for preset in COORD_PRESETS:
        d = osc.datagrams_for_frame(5, 0.1, take[5], CODES, CONF, profile="frame", coords=preset)
        assert len(d) == 3 and OscBundle.dgram_is_bundle(d[2]) and len(d[2]) == 156
        violin, bow = py_messages(d[2])
        assert (violin.address, bow.address) == ("/syncviolin/violin", "/syncviolin/bow")
        for m, pos, rot in ((violin, p.violin_position, p.violin_rotation),
                            (bow, p.bow_position, p.bow_rotation)):
            assert m.params[:2] == [5, pytest.approx(0.1)]
            np.testing.assert_allclose(m.params[2:5], convert_coords(pos[0], preset), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(m.params[5:], convert_rotation(rot[0], preset), atol=1e-6)
            assert check_message(Message(m.address, ",if" + "f" * 7, tuple(m.params)))


def test_the_new_addresses_are_checked_and_not_bad():
    good = Message("/syncviolin/violin", ",if" + "f" * 7, (3, 0.05, 0.1, 1.2, 1.4, 0.0, 0.0, 0.0, 1.0))
    assert check_message(good) and check_message(good._replace(address="/syncviolin/bow"))
    for args, match in [((3, 0.05, 0.1, 1.2, 1.4, 0.0, 0.0, 0.0, 1.5), "unit quaternion"),
                        ((3, 0.05, float("nan"), 1.2, 1.4, 0.0, 0.0, 0.0, 1.0), "finite"),
                        ((-1, 0.05, 0.1, 1.2, 1.4, 0.0, 0.0, 0.0, 1.0), "frame number")]:
        with pytest.raises(OscDecodeError, match=match):
            check_message(good._replace(args=args))
    with pytest.raises(OscDecodeError, match=r"i f f×7"):
        check_message(Message("/syncviolin/bow", ",iffff", (3, 0.05, 0.1, 1.2, 1.4)))
    rng = np.random.default_rng(0)
    cap = Capture(max_gap=600)
    for f in range(5):
        pose = HU.rest_skeleton().positions + rng.normal(0, 0.01, (75, 3))
        for d in osc.datagrams_for_frame(f, f / 60, pose, CODES, CONF):
            cap.feed(d)
    assert cap.bad_datagrams == 0 and cap.counts["/syncviolin/violin"] == cap.counts["/syncviolin/bow"] == 5


# ---------------------------------------------------------------- destinations with their profiles
@pytest.mark.parametrize("spec, default, host, port, profile", [
    ("127.0.0.1:39539/vmc", None, "127.0.0.1", 39539, "vmc"),
    ("127.0.0.1/vmc", None, "127.0.0.1", 39539, "vmc"),
    ("127.0.0.1", "vmc", "127.0.0.1", 39539, None),
    ("[::1]:9000/frame", "vmc", "::1", 9000, "frame"),
    ("[::1]/vmc", None, "::1", 39539, "vmc"),
    ("localhost:9001/joints", None, "localhost", 9001, "joints"),
    ("localhost/vmc", "frame", "localhost", 39539, "vmc"),
    ("127.0.0.1:9000", "vmc", "127.0.0.1", 9000, None),
])
def test_destination_with_a_profile(spec, default, host, port, profile):
    d = Destination.parse(spec, profile=default)
    assert (d.host, d.port, d.profile) == (host, port, profile) and d.sockaddr[1] == port
    assert str(d) == (f"[{host}]:{port}" if ":" in host else f"{host}:{port}")


@pytest.mark.parametrize("spec, default, match", [
    ("127.0.0.1:9000/vmx", None, "one of frame, joints, vmc"),
    ("127.0.0.1:9000/", None, "one of frame, joints, vmc"),
    ("127.0.0.1/frame", None, "the port may be left out only for vmc"),
    ("127.0.0.1", "frame", "the port may be left out only for vmc"),
    ("::1/vmc", None, "IPv6 host in brackets"),
    ("/vmc", None, "HOST:PORT"),
])
def test_destination_profile_errors(spec, default, match):
    with pytest.raises(OscError, match=match):
        Destination.parse(spec, profile=default)


def test_the_cli_and_the_output_agree_on_the_vmc_port():
    assert cli.VMC_PORT == osc.VMC_PORT == 39539


# ---------------------------------------------------------------- the VMC stream
def test_vmc_datagrams_and_cost(take):
    enc = osc.VmcEncoder()
    assert enc.sizes == [1176, 1188, 1196, 1000]
    d = enc.encode_joints(0.5, take[0])
    assert [len(x) for x in d] == enc.sizes and all(OscBundle.dgram_is_bundle(x) for x in d)
    msgs = [m for x in d for m in py_messages(x)]
    assert [m.address for m in msgs] == (["/VMC/Ext/Root/Pos"] + ["/VMC/Ext/Bone/Pos"] * HU.N_BONES +
                                         ["/VMC/Ext/Tra/Pos"] * 2 + ["/VMC/Ext/OK", "/VMC/Ext/T"])
    assert [m.params[0] for m in msgs[1:1 + HU.N_BONES]] == list(HU.BONE_NAMES)
    assert [m.params[0] for m in msgs[-4:-2]] == ["violin", "bow"]
    assert msgs[0].params == ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert msgs[-2].params == [1] and msgs[-1].params == [0.5]
    HU.warm_up()
    best = np.inf
    for _ in range(5):  # best of 5 batches: retarget, props and encoding of one frame
        t0 = time.perf_counter()
        for i in range(100):
            enc.encode_joints(i / 60, take[i])
        best = min(best, (time.perf_counter() - t0) / 100)
    assert best < 2e-4, f"{best * 1e6:.0f} µs a frame"  # measured about 60 µs; 0.012 of real time at 60 fps


def test_a_mixed_run_vmc_rebuilds_the_unity_joints_by_forward_kinematics(take, monkeypatch):
    """One OscOutput, a vmc destination and a frame destination (--coords unity): every VMC datagram ≤ 1200
    bytes and parsed by python-osc; every frame has the root, all 52 bones, both trackers, OK and T; the
    bones' heads rebuilt by forward kinematics match the frame stream's unity joints within 5 mm; the
    trackers are the frame stream's props; the frame destination gets no VMC, the vmc one nothing else."""
    calls = []
    real = HU.bone_locals
    monkeypatch.setattr(HU, "bone_locals", lambda j: calls.append(1) or real(j))
    vmc, frame = Collector(), Collector()
    try:
        dests = [Destination.parse(f"127.0.0.1:{vmc.port}/vmc"), Destination.parse(f"127.0.0.1:{frame.port}")]
        with OscOutput(dests, profile="frame", coords="unity") as out:
            assert len(calls) == 1  # the kernels warmed up at the start, on the rest skeleton
            calls.clear()
            for f in range(len(take)):
                out.send_frame(f, (f + 1) / 60, take[f], CODES, CONF, pitch=(440.0, 0.9))
                time.sleep(0.0005)  # a stream's pace, roughly: the receivers' buffers never fill
                if f % 60 == 0:
                    out.send_status(60.0, 1.0, 2.0, 0)
                    time.sleep(0.01)
        gv, gf = vmc.drain(), frame.drain()
    finally:
        vmc.close()
        frame.close()
    assert len(calls) == len(take)  # retargeted once a sent frame
    assert len(gv) == 4 * len(take) and max(map(len, gv)) <= osc.MAX_DATAGRAM
    assert all(m.address.startswith("/VMC/") for d in gv for m in py_messages(d))
    tags = {m.tags for d in gv + gf for m in osc.decode_datagram(d)}  # only i, f and s arguments, everywhere
    assert {",sfffffff", ",i", ",f"} <= tags and all(set(t[1:]) <= set("ifs") for t in tags), tags
    assert not [m for d in gf for m in py_messages(d) if m.address.startswith("/VMC/")]
    frames = vmc_frames(gv)
    assert len(frames) == len(take)
    joints, props = {}, {}
    for d in gf:
        for m in py_messages(d):
            if m.address == "/syncviolin/joints":
                joints[m.params[1]] = np.reshape(m.params[2:], (75, 3))
            elif m.address in ("/syncviolin/violin", "/syncviolin/bow"):
                props.setdefault(m.params[1], {})[m.address.rsplit("/", 1)[1]] = np.array(m.params[2:])
    worst = 0.0
    for fr in frames:
        assert set(fr["bones"]) == set(HU.BONE_NAMES) and set(fr["trackers"]) == {"violin", "bow"}
        assert fr["ok"] == 1 and "root" in fr
        unity = joints[fr["t"]]  # the same frame of the frame stream, by its media time
        worst = max(worst, float(np.abs(fk_heads(fr) - unity[HU.BONE_HEAD]).max()))
        for name, (pos, rot) in fr["trackers"].items():
            sent = props[fr["t"]][name]
            np.testing.assert_allclose(pos, sent[:3], atol=1e-6)
            assert abs(abs(np.dot(rot, sent[3:])) - 1) < 1e-5  # the same rotation (either sign)
    assert worst < 0.005, f"forward kinematics {1000 * worst:.2f} mm from the unity joints"
    # a model attached to the violin tracker (Unity axes) puts the scroll where the estimate has it
    fr = frames[100]
    pos, rot = fr["trackers"]["violin"]
    local = convert_coords(INS.VIOLIN_POINTS_LOCAL, "unity")  # the prop's own axes, written the Unity way
    want = convert_coords(INS.props(native_from_unity(joints[fr["t"]])).violin[0], "unity")
    np.testing.assert_allclose([pos + qrot(rot, p) for p in local], want, atol=1e-4)
    # quaternion signs continuous frame to frame (the same rotations; interpolation takes the short way)
    q = np.array([[fr["bones"][n][1] for n in HU.BONE_NAMES] for fr in frames])
    assert (np.einsum("tbi,tbi->tb", q[1:], q[:-1]) > 0).all()


def native_from_unity(j: np.ndarray) -> np.ndarray:
    return np.asarray(j)[:, [0, 2, 1]]


def test_no_retargeting_without_a_vmc_destination(take, monkeypatch):
    calls = []
    monkeypatch.setattr(HU, "bone_locals", lambda j: calls.append(1))
    with OscOutput([Destination.parse(f"127.0.0.1:{free_udp_port()}")], profile="joints") as out:
        for f in range(10):
            out.send_frame(f, f / 60, take[f], CODES, CONF)
    assert not calls


@pytest.mark.integration
@needs("oscdump", "liblo-tools")
def test_liblo_oscdump_reads_the_vmc_stream(take):
    port = free_udp_port()
    proc = subprocess.Popen(["oscdump", "-L", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    n = 30
    try:
        reader = LineReader(proc.stdout)
        poke = OscOutput([Destination.parse(f"127.0.0.1:{port}")])
        reader.until(lambda s: "/syncviolin/status" in s, poke=lambda: poke.send_status(1.0, 0.0, 0.0, 0))
        poke.close()
        out = OscOutput([Destination.parse(f"127.0.0.1:{port}/vmc")])
        for f in range(n):
            out.send_frame(f, (f + 1) / 60, take[f], CODES, CONF)
            time.sleep(0.002)
        lines = reader.until(lambda s: "/VMC/Ext/T" in s and f"{n / 60:.6f}" in s)
        out.close()
    finally:
        stop(proc)
    rows: dict[str, list] = {}
    for line in lines:
        parts = line.split()  # time tag, address, type tags, values
        if parts[1].startswith("/VMC/"):
            rows.setdefault(parts[1], []).append((parts[2], parts[3:]))
    assert len(rows["/VMC/Ext/T"]) == n and {t for t, _ in rows["/VMC/Ext/T"]} == {"f"}
    assert rows["/VMC/Ext/OK"] == [("i", ["1"])] * n
    assert rows["/VMC/Ext/Root/Pos"][0] == ("sfffffff", ['"root"'] + ["0.000000"] * 6 + ["1.000000"])
    bones = [v[0].strip('"') for t, v in rows["/VMC/Ext/Bone/Pos"]]
    assert bones == list(HU.BONE_NAMES) * n and {t for t, _ in rows["/VMC/Ext/Bone/Pos"]} == {"sfffffff"}
    assert [v[0] for _, v in rows["/VMC/Ext/Tra/Pos"]] == ['"violin"', '"bow"'] * n
    # liblo's values are python-osc's: the last frame's Hips, in Unity axes
    b = HU.bone_locals(take[n - 1])
    hips = np.array(rows["/VMC/Ext/Bone/Pos"][-HU.N_BONES][1][1:], float)
    np.testing.assert_allclose(hips[:3], convert_coords(b.positions[0, 0], "unity"), atol=1e-5)
    assert abs(abs(np.dot(hips[3:], convert_rotation(b.rotations[0, 0], "unity"))) - 1) < 1e-5


# ---------------------------------------------------------------- bad input at the start
def _args(**kw) -> argparse.Namespace:
    base = {"osc": None, "profile": "frame", "coords": None}
    base.update(kw)
    return argparse.Namespace(**base)


def test_vmc_with_coords_is_one_clear_error():
    for kw in ({"profile": "vmc", "coords": "unreal"}, {"profile": "vmc", "coords": "zup"},
               {"osc": ["127.0.0.1/vmc"], "coords": "unreal"}):
        with pytest.raises(EngineError, match="VMC is always in Unity axes"):
            cli.make_outputs(_args(**kw))
    for kw in ({"profile": "vmc"}, {"profile": "vmc", "coords": "unity"},  # fine: no preset, or unity's
               {"osc": ["127.0.0.1/vmc", "127.0.0.1:9000"], "coords": "unreal"}):  # unreal for the frame one
        out = cli.make_outputs(_args(**kw))
        out.close()
    out = cli.make_outputs(_args(profile="vmc"))
    assert [str(d) for d in out.destinations] == ["127.0.0.1:39539"] and list(out.groups) == ["vmc"]
    out.close()
    out = cli.make_outputs(_args(osc=["127.0.0.1/vmc", "127.0.0.1:9000"], coords="unreal"))
    assert {p: [k.name for k in v] for p, v in out.groups.items()} == {
        "vmc": ["127.0.0.1:39539"], "frame": ["127.0.0.1:9000"]} and out.coords == "unreal"
    out.close()


@pytest.mark.parametrize("height, ok", [(1.39, False), (1.40, True), (1.75, True), (2.20, True),
                                        (2.21, False), (175.0, False), (0.0, False)])
def test_height_is_a_plausible_adult(height, ok):
    if ok:
        cli.check_height(height)
        return
    with pytest.raises(EngineError, match=r"an adult's 1\.40–2\.20") as e:
        cli.check_height(height)
    assert ("centimetres?" in str(e.value)) == (height > 100)


def test_start_up_errors_from_the_command_line(tmp_path, capsys):
    demo = REPO / "realtime" / "demo" / "demo.ogg"
    rc = cli.main(["replay", str(demo), "--fast", "--profile", "vmc", "--coords", "unreal", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "VMC is always in Unity axes" in err and "Traceback" not in err
    rc = cli.main(["infer", str(demo), "--out", str(tmp_path / "x.npz"), "--height", "1.2", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "an adult's 1.40–2.20" in err and not (tmp_path / "x.npz").exists()
    rc = cli.main(["replay", str(demo), "--fast", "--osc", "127.0.0.1:9000/avatar", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "one of frame, joints, vmc" in err


def test_a_replay_streams_vmc_and_frame_at_once(tmp_path):
    """The command line end to end: ``replay --osc HOST:PORT/vmc --osc HOST:PORT --coords unity --rate 30``:
    both destinations get every sent frame, decimated alike."""
    vmc, frame = Collector(), Collector()
    demo = REPO / "realtime" / "demo" / "demo.ogg"
    try:
        rc = cli.main(["replay", str(demo), "--fast", "--duration", "2", "--quiet", "--osc",
                       f"127.0.0.1:{vmc.port}/vmc", "--osc", f"127.0.0.1:{frame.port}", "--coords", "unity",
                       "--rate", "30",
                       "--json-stats", str(tmp_path / "s.json")])
        gv, gf = vmc.drain(), frame.drain()
    finally:
        vmc.close()
        frame.close()
    assert rc == 0
    frames = vmc_frames(gv)
    n_joints = sum(m.address == "/syncviolin/joints" for d in gf for m in py_messages(d))
    assert len(frames) == n_joints and 55 <= n_joints <= 61 and max(map(len, gv)) <= osc.MAX_DATAGRAM
    assert np.allclose(np.diff([f["t"] for f in frames]), 1 / 30, atol=1e-4)  # every other model frame
    assert all(len(f["bones"]) == HU.N_BONES and len(f["trackers"]) == 2 and f["ok"] == 1 for f in frames)
