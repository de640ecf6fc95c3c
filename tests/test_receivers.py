"""The shipped receivers agree with the skeleton and the OSC contract."""

import math
import re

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
