"""The shipped receivers agree with the skeleton and the OSC contract."""

import math
import re

import numpy as np

from models import skeleton as S
from realtime.receivers import make_unity


def test_unity_script_is_generated_from_the_skeleton():
    text = make_unity.OUT.read_text()
    assert text == make_unity.render(), "rerun `python -m realtime.receivers.make_unity`"
    names = re.search(r"JointNames = \{ (.*?) \};", text).group(1)
    parents = re.search(r"Parents = \{ (.*?) \};", text).group(1)
    assert [n.strip('"') for n in names.split(", ")] == list(S.NAMES)
    assert [int(p) for p in parents.split(", ")] == [int(p) for p in S.PARENTS]
    for address in ("/syncviolin/joints", "/syncviolin/playing"):
        assert f'"{address}"' in text
    # frame i, time f, then 75 × (x, y, z) floats from argument 2 on
    assert "GetElementAsFloat(2 + 3 * j)" in text and "GetElementAsInt(0)" in text


NOTE_NAMES = ["C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B"]


def note_name(f0_hz: float) -> str:
    """The receivers' pitch wording, written anew: nearest equal-tempered note (A4 = 440 Hz), cents."""
    if not f0_hz > 0:
        return "—"
    semitones = 12 * math.log2(f0_hz / 440.0)  # from A4
    n = math.floor(semitones + 0.5)
    cents = math.floor(100 * (semitones - n) + 0.5)
    return f"{NOTE_NAMES[(n + 9) % 12]}{4 + (n + 9) // 12} {'-' if cents < 0 else '+'}{abs(cents)} c"


# (f0 Hz, wording): open strings, a sharp, cents either side, octave edges, unvoiced
PITCHES = [(440.0 * 2 ** (0.12 / 12), "A4 +12 c"), (196.0, "G3 +0 c"), (293.66, "D4 +0 c"),
           (659.26, "E5 +0 c"), (277.18 * 2 ** (-0.3 / 12), "C#4 -30 c"),
           (261.63 * 2 ** (0.49 / 12), "C4 +49 c"), (246.94 * 2 ** (-0.07 / 12), "B3 -7 c"),
           (3520.0, "A7 +0 c"), (0.0, "—")]


def test_the_reference_wording():
    assert [note_name(f) for f, _ in PITCHES] == [w for _, w in PITCHES]


def test_unity_script_handles_the_pitch():
    text = make_unity.OUT.read_text()
    assert 'AddCallback("/syncviolin/pitch", OnPitch)' in text
    on_pitch = re.search(r"void OnPitch\(string address, OscDataHandle data\)\s*\{(.*?)\n    \}", text, re.S)
    body = on_pitch.group(1)  # i f f f: frame, time, f0 Hz at 2, confidence at 3
    assert "_pitchHz = data.GetElementAsFloat(2)" in body and "_pitchConf = data.GetElementAsFloat(3)" in body
    assert "lock (_lock)" in body
    # shown in the inspector like the playing state, with the note name
    assert '[Header("Heard pitch (read only)")]' in text
    for field in ("public float pitchHz;", "public float pitchConfidence;", 'public string pitchNote = "—";'):
        assert field in text
    assert "public static string NoteName(float hz, float a4 = 440f)" in text
    assert "pitchNote = NoteName(_pitchHz)" in text
    # the pitch comes after the frame's joints: applied in Update() whether or not a new frame came
    update = text[text.index("void Update()"):]
    assert update.index("if (_newPitch)") < update.index("if (_newFrames == 0) return;")


def test_the_touchdesigner_note_handles_the_pitch():
    text = (make_unity.OUT.parents[1] / "touchdesigner.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert "elif address == '/syncviolin/pitch':" in code and "f0, conf = args[2], args[3]" in code
    ns: dict = {}
    exec(compile(code, "touchdesigner.md", "exec"), ns)  # the callback DAT's code, as written
    assert [ns["note_name"](f) for f, _ in PITCHES] == [w for _, w in PITCHES]


def test_the_unreal_note_names_the_pitch_arguments():
    text = (make_unity.OUT.parents[1] / "unreal.md").read_text()
    assert "`/syncviolin/pitch`" in text
    assert "2 (the heard f0 in Hz" in text and "3 (the pitch tracker's" in text


def _method(text: str, signature: str) -> str:
    """The body of a C# method of the Unity script (4-space class indentation)."""
    m = re.search(re.escape(signature) + r"\s*\{(.*?)\n    \}", text, re.S)
    assert m, signature
    return m.group(1)


def test_unity_script_drives_a_humanoid_from_vmc():
    from models import humanoid as H

    text = make_unity.OUT.read_text()
    names = re.search(r"BoneNames = \{ (.*?) \};", text).group(1)
    parents = re.search(r"BoneParents = \{ (.*?) \};", text).group(1)
    assert [n.strip('"') for n in names.split(", ")] == list(H.BONE_NAMES)
    assert [int(p) for p in parents.split(", ")] == [int(p) for p in H.BONE_PARENTS]
    assert f"const int NBones = {H.N_BONES};" in text
    assert "public int vmcPort = 39539;" in text
    listen = _method(text, "void ListenVmc(OscServer server)")
    for address, callback in (("/VMC/Ext/Root/Pos", "OnVmcRoot"), ("/VMC/Ext/Bone/Pos", "OnVmcBone"),
                              ("/VMC/Ext/Tra/Pos", "OnVmcTracker"), ("/VMC/Ext/T", "OnVmcTime")):
        assert f'AddCallback("{address}", {callback})' in listen
    # VMC on its own port and on the frame stream's
    assert "ListenVmc(_server);" in text and "ListenVmc(_vmcServer);" in text
    # s f×7: the name at 0, position x y z at 1–3, quaternion x y z w at 4–7 (Unity's Quaternion(x, y, z, w))
    bone = _method(text, "void OnVmcBone(string address, OscDataHandle data)")
    assert "_boneIndex.TryGetValue(data.GetElementAsString(0), out k)" in bone
    assert "Vec(data, 1)" in bone and "Quat(data, 4)" in bone
    root = _method(text, "void OnVmcRoot(string address, OscDataHandle data)")
    assert "Vec(data, 1)" in root and "Quat(data, 4)" in root
    vec = _method(text, "static Vector3 Vec(OscDataHandle d, int at)")
    assert re.sub(r"\s+", " ", vec).strip() == ("return new Vector3(d.GetElementAsFloat(at), "
                                                "d.GetElementAsFloat(at + 1), d.GetElementAsFloat(at + 2));")
    quat = re.sub(r"\s+", " ", _method(text, "static Quaternion Quat(OscDataHandle d, int at)")).strip()
    assert quat == ("return new Quaternion(d.GetElementAsFloat(at), d.GetElementAsFloat(at + 1), "
                    "d.GetElementAsFloat(at + 2), d.GetElementAsFloat(at + 3));")
    time = _method(text, "void OnVmcTime(string address, OscDataHandle data)")
    assert "_vmcT = data.GetElementAsFloat(0);" in time and "_vmcNew = true;" in time
    # bones by HumanBodyBones through the Animator; the T-pose from the Avatar's definition
    find = _method(text, "void FindAvatarBones()")
    assert "Enum.TryParse(BoneNames[k], out hb)" in find and "avatar.GetBoneTransform(hb)" in find
    assert "avatar.avatar.humanDescription.skeleton" in find and "tpose[sb.name] = sb.rotation" in find
    apply = _method(text, "void ApplyPose()")
    assert "_g[k] = p < 0 ? _poseR[k] : _g[p] * _poseR[k];" in apply
    assert "t.rotation = root.rotation * _g[k] * _rest[k];" in apply
    assert "if (_havePose && avatar != null) ApplyPose();" in _method(text, "void LateUpdate()")


def test_unity_script_places_the_props():
    text = make_unity.OUT.read_text()
    # /syncviolin/violin and /bow i f f×7: position at 2–4, quaternion at 5–8; the trackers s f×7 from 1
    assert 'AddCallback("/syncviolin/violin", OnViolin)' in text
    assert 'AddCallback("/syncviolin/bow", OnBow)' in text
    assert "SetProp(0, data, 2)" in _method(text, "void OnViolin(string address, OscDataHandle data)")
    assert "SetProp(1, data, 2)" in _method(text, "void OnBow(string address, OscDataHandle data)")
    tracker = _method(text, "void OnVmcTracker(string address, OscDataHandle data)")
    assert "Array.IndexOf(PropNames, data.GetElementAsString(0))" in tracker
    assert "SetProp(i, data, 1)" in tracker
    assert 'PropNames = { "violin", "bow" };' in text
    prop = _method(text, "void SetProp(int i, OscDataHandle data, int at)")
    assert "Vec(data, at)" in prop and "Quat(data, at + 3)" in prop
    assert "public Transform violinProp;" in text and "public Transform bowProp;" in text


def test_the_unity_rule_poses_any_rest_onto_the_joints(demo_joints):
    """The script's rule, in numpy: a bone whose T-pose rotation (relative to the avatar root) is A, set
    to G·A with G the product of the stream's local rotations, points where the joints' bone points,
    whatever A is (an avatar whose bones' own axes are not the world's)."""
    from models import humanoid as H

    rng = np.random.default_rng(1)
    frames = demo_joints[::300]
    pose = H.retarget(frames)
    G = H.global_matrices(pose.rotations)  # the product of local rotations down each bone
    A = H.quat_to_matrix(rng.normal(size=(H.N_BONES, 4)))  # the avatar's T-pose rotations, any
    axis = np.einsum("bji,bj->bi", A, H.REST_DIR)  # each avatar bone's own axis: A maps it onto the rest
    posed = np.einsum("tbij,bjk,bk->tbi", G, A, axis)
    np.testing.assert_allclose(posed, H.bone_directions(frames), atol=1e-9)
