"""The Blender VMC add-on (realtime/receivers/blender/vmc_receiver.py): its rest skeleton is the project's,
its OSC parser reads python-osc's bundles, and in real Blender (Debian's, headless) a VMC stream of the
demo's retargeted frames poses the armature onto the joints."""

import importlib.util
import json
import socket
import subprocess
import time

import numpy as np
import pytest
from conftest import REPO, blender_or_skip
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from models import humanoid as H
from realtime.receivers import make_blender

ADDON = REPO / "realtime" / "receivers" / "blender" / "vmc_receiver.py"
MAX_DATAGRAM = 1200  # DESIGN.md §9


def _addon():
    """The add-on imported in this Python (no bpy here: the parser and the tables)."""
    spec = importlib.util.spec_from_file_location("vmc_receiver", ADDON)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------- a minimal VMC sender, for these tests
# (the engine's own encoder is --profile vmc, realtime/osc/vmc.py; this one is written anew from DESIGN.md §9)
def unity_position(v: np.ndarray) -> np.ndarray:
    """Native (x right, y forward, z up; right-handed) → Unity (x, y up, z forward; left-handed)."""
    return np.asarray(v)[..., [0, 2, 1]]


def unity_quaternion(q: np.ndarray) -> np.ndarray:
    """A native rotation (x, y, z, w) → Unity's: the axis swap y ↔ z is a reflection, so the rotation's
    matrix P R P has the quaternion (−x, −z, −y, w)."""
    q = np.asarray(q)
    return np.stack([-q[..., 0], -q[..., 2], -q[..., 1], q[..., 3]], -1)


def vmc_messages(joints: np.ndarray, t: float, trackers: dict | None = None) -> list[tuple[str, list]]:
    """One frame of (75, 3) native joints as VMC: the root at the origin, every humanoid bone's LOCAL
    position (its head from its parent bone's head, in the parent's frame) and LOCAL rotation, Unity axes;
    then trackers, /VMC/Ext/OK and /VMC/Ext/T."""
    pose = H.retarget(joints)
    G = H.global_matrices(pose.rotations)[0]
    out: list[tuple[str, list]] = [("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])]
    for b, name in enumerate(H.BONE_NAMES):
        p, head = H.BONE_PARENTS[b], joints[H.BONE_HEAD[b]]
        local = head if p < 0 else G[p].T @ (head - joints[H.BONE_HEAD[p]])
        out.append(("/VMC/Ext/Bone/Pos", [name, *map(float, unity_position(local)),
                                          *map(float, unity_quaternion(pose.rotations[0, b]))]))
    for name, (pos, quat) in (trackers or {}).items():
        out.append(("/VMC/Ext/Tra/Pos", [name, *map(float, unity_position(pos)),
                                         *map(float, unity_quaternion(quat))]))
    return out + [("/VMC/Ext/OK", [1]), ("/VMC/Ext/T", [float(t)])]


def _message(address: str, args: list):
    m = OscMessageBuilder(address)
    for a in args:
        m.add_arg(a, "s" if isinstance(a, str) else "i" if isinstance(a, int) else "f")
    return m.build()


def bundles(messages: list[tuple[str, list]]) -> list[bytes]:
    """The messages in order, packed into bundles of at most 1200 bytes."""
    out, group, size = [], [], 16
    for address, args in messages:
        m = _message(address, args)
        if group and size + 4 + m.size > MAX_DATAGRAM:
            out.append(group)
            group, size = [], 16
        group.append(m)
        size += 4 + m.size
    out.append(group)
    built = []
    for g in out:
        b = OscBundleBuilder(IMMEDIATELY)
        for m in g:
            b.add_content(m)
        built.append(b.build().dgram)
    return built


# ---------------------------------------------------------------- no Blender needed
def test_the_addon_rest_skeleton_is_generated_from_the_humanoid():
    text = ADDON.read_text()
    assert text == make_blender.render(text), "rerun `python -m realtime.receivers.make_blender`"
    V = _addon()
    assert V.bpy is None  # imports without Blender
    assert [b[0] for b in V.BONES] == list(H.BONE_NAMES)
    assert [b[1] for b in V.BONES] == ["" if p < 0 else H.BONE_NAMES[p] for p in H.BONE_PARENTS]
    rest = H.rest_skeleton()
    head = np.array([b[2] for b in V.BONES]) * [-1, -1, 1]  # back to the native axes
    tail = np.array([b[3] for b in V.BONES]) * [-1, -1, 1]
    np.testing.assert_allclose(head, rest.positions[H.BONE_HEAD], atol=6e-6)
    np.testing.assert_allclose(tail, rest.positions[H.BONE_TAIL], atol=6e-6)
    d = (tail - head) / np.linalg.norm(tail - head, axis=-1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(d * H.REST_DIR, -1), -1, 1))).max() < 0.05
    assert V.REST_HEIGHT_M == pytest.approx(1.70) and V.DEFAULT_PORT == 39539


def test_the_parser_reads_python_osc_bundles(demo_joints):
    V = _addon()
    messages = vmc_messages(demo_joints[10], 11 / 60)
    datagrams = bundles(messages)
    assert len(datagrams) > 1 and max(map(len, datagrams)) <= MAX_DATAGRAM
    got = [m for d in datagrams for m in V.parse_packet(d)]
    assert [a for a, _ in got] == [a for a, _ in messages]
    for (_, args), (_, want) in zip(got, messages, strict=True):
        assert [a for a in args if isinstance(a, str)] == [a for a in want if isinstance(a, str)]
        assert [type(a) for a in args] == [type(a) for a in want]
        np.testing.assert_allclose([a for a in args if not isinstance(a, str)],
                                   [a for a in want if not isinstance(a, str)], rtol=1e-6, atol=1e-7)
    # a plain message, other argument types, a nested bundle; what is not OSC is one error type
    m = OscMessageBuilder("/x")
    for v, t in ((1.5, "d"), (b"abc", "b"), (True, "T"), ("é", "s"), (7, "i")):
        m.add_arg(v, t)
    assert V.parse_packet(m.build().dgram) == [("/x", [1.5, b"abc", True, "é", 7])]
    inner = OscBundleBuilder(IMMEDIATELY)
    inner.add_content(_message("/VMC/Ext/T", [2.0]))
    outer = OscBundleBuilder(IMMEDIATELY)
    outer.add_content(_message("/VMC/Ext/OK", [1]))
    outer.add_content(inner.build())
    assert V.parse_packet(outer.build().dgram) == [("/VMC/Ext/OK", [1]), ("/VMC/Ext/T", [2.0])]
    for bad in (b"nope\0\0\0\0", b"/a\0\0,q\0\0", b"#bundle\0" + bytes(8) + b"\0\0\0\x40/a\0\0"):
        with pytest.raises(V.OSCError):
            V.parse_packet(bad)


def test_the_receiver_completes_a_frame_at_its_time_message(demo_joints):
    """Over a real socket: a frame is done when /VMC/Ext/T arrives; bad datagrams are counted."""
    V = _addon()
    rx = V.VMCReceiver(0, "127.0.0.1")
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k in (3, 4):
                for d in bundles(vmc_messages(demo_joints[k], (k + 1) / 60)):
                    tx.sendto(d, ("127.0.0.1", rx.port))
            tx.sendto(b"garbage", ("127.0.0.1", rx.port))
            frames, deadline = [], time.monotonic() + 5
            while (len(frames) < 2 or rx.bad_datagrams < 1) and time.monotonic() < deadline:
                frames += rx.poll()
                time.sleep(0.005)
    finally:
        rx.close()
    assert [round(f["time"] * 60) for f in frames] == [4, 5] and rx.bad_datagrams == 1
    assert set(frames[1]["bones"]) == set(H.BONE_NAMES) and frames[1]["root"][0] == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------- in Blender
BLENDER_SCRIPT = r'''
import json, sys, time
import bpy

args = json.loads(sys.argv[sys.argv.index("--") + 1])
sys.path.insert(0, args["addon_dir"])
import vmc_receiver as V

V.register()
for ob in list(bpy.data.objects):  # the factory scene's cube, camera and light
    bpy.data.objects.remove(ob)
scene = bpy.context.scene
scene.syncviolin_vmc_height = args["height"]
assert bpy.ops.syncviolin.vmc_create_armature() == {"FINISHED"}
arm = scene.syncviolin_vmc_armature
violin = bpy.data.objects.new("violin", None)
scene.collection.objects.link(violin)
rest = {b.name: [list(b.head_local), list(b.tail_local)] for b in arm.data.bones}
rx = V.VMCReceiver(0, "127.0.0.1")
print("VMC_PORT", rx.port, flush=True)
out, deadline = {}, time.monotonic() + args["timeout"]
while len(out) < args["frames"] and time.monotonic() < deadline:
    for frame in rx.poll():  # timers do not run in background mode: poll here
        V.apply_frame(arm, frame, positions=args["positions"], props={"violin": violin})
        bpy.context.view_layer.update()
        mw = arm.matrix_world
        out[str(round(frame["time"] * 60))] = {
            "heads": {pb.name: list(mw @ pb.head) for pb in arm.pose.bones},
            "tails": {pb.name: list(mw @ pb.tail) for pb in arm.pose.bones},
            "violin": [list(r) for r in violin.matrix_world]}
    time.sleep(0.001)
ticked = None
if args["panel"]:  # the panel's way: Start listens on the scene's port, the timer's function poses
    rx.close()
    scene.syncviolin_vmc_port = rx.port
    scene.syncviolin_vmc_violin = violin
    assert bpy.ops.syncviolin.vmc_start() == {"FINISHED"}
    assert bpy.app.timers.is_registered(V._tick)
    panel_rx = V._state["receiver"]
    print("VMC_PANEL", flush=True)
    deadline = time.monotonic() + args["timeout"]
    while panel_rx.frames < 1 and time.monotonic() < deadline:
        assert V._tick() == 1.0 / 120.0
        time.sleep(0.001)
    bpy.context.view_layer.update()
    mw = arm.matrix_world
    ticked = {"time": panel_rx.time, "heads": {pb.name: list(mw @ pb.head) for pb in arm.pose.bones},
              "violin": [list(r) for r in violin.matrix_world]}
    assert bpy.ops.syncviolin.vmc_stop() == {"FINISHED"} and V._state["receiver"] is None
with open(args["out"], "w") as f:
    json.dump({"frames": out, "rest": rest, "datagrams": rx.datagrams, "bad": rx.bad_datagrams,
               "ticked": ticked}, f)
V.unregister()
'''


_blender = blender_or_skip


def _run_in_blender(tmp_path, joints: np.ndarray, *, height: float, positions: bool, trackers=None,
                    panel: bool = False) -> dict:
    """Start Blender headless with the add-on listening, send each frame k of ``joints`` as VMC (time
    (k + 1)/60), and return what Blender reports per frame: bone heads and tails in world space. With
    ``panel``, then the last frame once more to the panel's receiver (the Start operator and the timer's
    function, called by the script): "ticked"."""
    script, out = tmp_path / "vmc_pose.py", tmp_path / "posed.json"
    script.write_text(BLENDER_SCRIPT)
    args = {"addon_dir": str(ADDON.parent), "height": height, "positions": positions,
            "frames": len(joints), "timeout": 60, "out": str(out), "panel": panel}
    proc = subprocess.Popen([_blender(), "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                             str(script), "--", json.dumps(args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("VMC_PORT"):
                port = int(line.split()[1])
                break
        else:
            raise AssertionError("Blender did not start listening:\n" + "".join(lines)[-3000:])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k, j in enumerate(joints):
                for d in bundles(vmc_messages(j, (k + 1) / 60, trackers[k] if trackers else None)):
                    tx.sendto(d, ("127.0.0.1", port))
                time.sleep(0.02)
            if panel:
                for line in proc.stdout:
                    lines.append(line)
                    if line.startswith("VMC_PANEL"):
                        break
                k = len(joints) - 1
                for d in bundles(vmc_messages(joints[k], (k + 1) / 60, trackers[k] if trackers else None)):
                    tx.sendto(d, ("127.0.0.1", port))
        lines.append(proc.stdout.read())
        assert proc.wait(timeout=120) == 0, "".join(lines)[-4000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    res = json.loads(out.read_text())
    got = sorted(map(int, res["frames"]))
    assert got == list(range(1, len(joints) + 1)) and res["bad"] == 0, (got, res["datagrams"], res["bad"],
                                                                          "".join(lines)[-2000:])
    return res


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


FLIP = np.array([-1.0, -1.0, 1.0])  # Blender's (x, y, z) = native (−x, −y, z)


@pytest.mark.integration
def test_blender_poses_the_armature_onto_the_joints(demo_joints, tmp_path):
    """With bone positions applied, every posed bone's head (world space) lies on its joint within 5 mm,
    and every bone points the joints' way within 2°; a tracker places its object."""
    T = len(demo_joints)
    ks = [0, 1, T // 3, T // 2, T - 1]
    joints = demo_joints[ks]
    rng = np.random.default_rng(5)
    q = rng.normal(size=(len(ks), 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    trackers = [{"violin": (joints[i, 0] + [0.1, 0.2, 0.3], q[i])} for i in range(len(ks))]
    res = _run_in_blender(tmp_path, joints, height=1.70, positions=True, trackers=trackers, panel=True)
    for i in range(len(ks)):
        f = res["frames"][str(i + 1)]
        heads = np.array([f["heads"][n] for n in H.BONE_NAMES]) * FLIP
        tails = np.array([f["tails"][n] for n in H.BONE_NAMES]) * FLIP
        want = joints[i][H.BONE_HEAD]
        assert np.linalg.norm(heads - want, axis=-1).max() < 0.005, ks[i]
        assert _angles_deg(tails - heads, H.bone_directions(joints[i])[0]).max() < 2.0, ks[i]
        m = np.array(f["violin"])
        np.testing.assert_allclose(m[:3, 3] * FLIP, trackers[i]["violin"][0], atol=1e-5)
        np.testing.assert_allclose(m[:3, :3] * FLIP[:, None] * FLIP[None, :], H.quat_to_matrix(q[i]),
                                   atol=1e-5)
    # the panel's Start and its timer's function pose the same way, the violin from the scene's setting
    ticked = res["ticked"]
    assert round(ticked["time"] * 60) == len(ks)
    heads = np.array([ticked["heads"][n] for n in H.BONE_NAMES]) * FLIP
    assert np.linalg.norm(heads - joints[-1][H.BONE_HEAD], axis=-1).max() < 0.005
    np.testing.assert_allclose(np.array(ticked["violin"])[:3, 3] * FLIP, trackers[-1]["violin"][0], atol=1e-5)


@pytest.mark.integration
def test_blender_poses_a_taller_armature_by_the_rotations_alone(demo_joints, tmp_path):
    """A 1.95 m armature, rotations only (the Hips placed, every other bone at its own length): every bone
    points the joints' way within 2°, the Hips sit on the pelvis."""
    ks = [5, len(demo_joints) // 4, len(demo_joints) - 2]
    joints = demo_joints[ks]
    res = _run_in_blender(tmp_path, joints, height=1.95, positions=False)
    rest = res["rest"]
    rest_len = np.array([np.linalg.norm(np.subtract(*rest[n])) for n in H.BONE_NAMES])
    tall = H.rest_skeleton(height=1.95).positions
    np.testing.assert_allclose(rest_len, np.linalg.norm(tall[H.BONE_TAIL] - tall[H.BONE_HEAD], axis=-1),
                               atol=2e-4)
    for i in range(len(ks)):
        f = res["frames"][str(i + 1)]
        heads = np.array([f["heads"][n] for n in H.BONE_NAMES]) * FLIP
        tails = np.array([f["tails"][n] for n in H.BONE_NAMES]) * FLIP
        assert _angles_deg(tails - heads, H.bone_directions(joints[i])[0]).max() < 2.0, ks[i]
        np.testing.assert_allclose(heads[H.BONE_INDEX["Hips"]], joints[i][0], atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(tails - heads, axis=-1), rest_len, atol=1e-4)
