"""`syncviolin render` and the preview's reading of infer and listen files (realtime/preview).

The takes are the synthetic performer of test_preview.py written as each kind of file, and the shipped
demo through the shipped model for the command end to end.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from test_preview import SILENT_S, SR, synthetic_arrays

from models import labels as L
from realtime import cli
from realtime.preview import video as V
from realtime.preview.clip import PreviewError, clip_from_arrays, load_clip
from realtime.preview.figure import PreviewFigure

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "realtime" / "demo" / "demo.ogg"
MODEL = REPO / "models" / "pretrained" / "default.onnx"


def _probe(path: Path) -> dict:
    ffprobe = Path(V._ffmpeg()).with_name("ffprobe")
    cmd = [str(ffprobe) if ffprobe.exists() else "ffprobe", "-v", "error", "-show_streams", "-show_format",
           "-of", "json", str(path)]
    info = json.loads(subprocess.run(cmd, capture_output=True, check=True, text=True).stdout)
    return {s["codec_type"]: s for s in info["streams"]}


def _sound(path: Path) -> np.ndarray:
    cmd = [V._ffmpeg(), "-v", "error", "-i", str(path), "-f", "f32le", "-ac", "1", "-ar", str(SR), "pipe:1"]
    return np.frombuffer(subprocess.run(cmd, capture_output=True, check=True).stdout, dtype=np.float32)


def _infer_arrays(duration: float = 2.0, audio_file: Path | None = None, start: float = 0.0) -> dict:
    """What `syncviolin infer` writes (realtime/record.py) for the synthetic take."""
    d = synthetic_arrays(duration=duration)
    n, fps = len(d["labels"]), int(d["fps"])
    out = {"fps": np.int64(fps), "time": start + (np.arange(n) + 1.0) / fps, "frame": np.arange(n),
           "joints": d["joints"], "onset": np.zeros(n, bool), "held": d["labels"]}
    for i, head in enumerate(L.HEADS):
        out[head] = d["labels"][:, i]
        out[f"post_{head}"] = np.eye(len(L.CLASSES[head]), dtype=np.float32)[d["labels"][:, i]]
    if audio_file is not None:
        out["audio_file"] = np.str_(str(audio_file))
    return out


def _take_wav(tmp_path: Path, lead: float = 0.0, duration: float = 2.0) -> Path:
    """The synthetic take's sound as a file, after ``lead`` s of silence."""
    audio = synthetic_arrays(duration=duration)["audio"]
    path = tmp_path / "take.wav"
    sf.write(path, np.concatenate([np.zeros(int(lead * SR), np.float32), audio]), SR, subtype="FLOAT")
    return path


# --------------------------------------------------------------------------- reading the three kinds
def test_an_infer_file_takes_its_sound_from_the_audio_it_names(tmp_path):
    wav = _take_wav(tmp_path, lead=1.0)
    p = tmp_path / "pred.npz"
    np.savez(p, **_infer_arrays(audio_file=wav, start=1.0))  # as `infer --start 1`
    clip = load_clip(p)
    assert clip.kind == "infer" and clip.n_frames == 120 and clip.instrument_estimated
    assert clip.audio is None and clip.audio_file == wav and clip.offset_s == pytest.approx(1.0)
    assert clip.mel is not None and clip.mel.shape == (120, 128)
    loud = clip.mel.mean(axis=1) > clip.mel.mean()  # the tone starts at SILENT_S into the clip
    assert int(np.argmax(loud)) == pytest.approx(SILENT_S * 60, abs=4)
    np.testing.assert_array_equal(clip.labels, synthetic_arrays(duration=2.0)["labels"])
    out = tmp_path / "pred.mp4"
    V.render_mp4(clip, out, duration=2.0, fps=10, scale=0.25, progress=False)
    kinds = _probe(out)
    assert float(kinds["audio"]["duration"]) == pytest.approx(2.0, abs=0.1)
    onset = int(np.argmax(np.abs(_sound(out)) > 0.1)) / SR
    assert onset == pytest.approx(SILENT_S, abs=0.02)  # the file's sound from 1 s: in sync


def test_an_infer_file_without_sound_is_drawn_without_it(tmp_path):
    p = tmp_path / "pred.npz"
    np.savez(p, **_infer_arrays(audio_file=tmp_path / "gone.wav"))
    clip = load_clip(p)
    assert not clip.has_sound and clip.mel is None and "gone.wav" in clip.note
    fig = PreviewFigure(clip, 0.3)
    assert fig.no_sound is not None and "no sound" in fig.no_sound.get_text()
    assert "estimate" in fig.title.get_text()
    assert fig.render(10, (0.0, 2.0)).shape[2] == 3
    out = tmp_path / "silent.mp4"
    V.render_mp4(clip, out, duration=1.0, fps=10, scale=0.25, progress=False)
    assert set(_probe(out)) == {"video"}
    given = load_clip(p, audio=_take_wav(tmp_path))  # --audio: the sound and the strip come back
    assert given.has_sound and given.mel is not None


def test_a_listen_recording_without_audio_has_no_sound(tmp_path):
    d = synthetic_arrays(duration=1.0, with_props=False)
    d.update(audio=np.zeros_like(d["audio"]), source=np.str_("osc"), performer=np.str_("streamed"),
             received=np.ones(len(d["labels"]), bool), frame=np.arange(30, 30 + len(d["labels"])))
    p = tmp_path / "streamed.npz"
    np.savez(p, **d)
    clip = load_clip(p)
    assert clip.kind == "listen" and not clip.has_sound and clip.mel is None
    assert clip.instrument_estimated and clip.offset_s == pytest.approx(0.5)
    assert "received over OSC" in PreviewFigure(clip, 0.3).title.get_text()
    d["audio"] = synthetic_arrays(duration=1.0)["audio"]  # recorded with --audio: its own sound
    np.savez(p, **d)
    assert load_clip(p).audio is not None


def test_an_npz_of_no_known_kind_names_what_is_missing(tmp_path):
    p = tmp_path / "other.npz"
    np.savez(p, weights=np.zeros(3))
    with pytest.raises(PreviewError, match="missing keys audio, sr, fps.*infer file's fps, joints, bow"):
        load_clip(p)
    with pytest.raises(PreviewError, match="'string' must be string codes"):
        clip_from_arrays({**_infer_arrays(), "string": np.zeros(5, np.int8)}, "x.npz")


def test_the_preview_command_draws_an_infer_file(tmp_path, capsys):
    from offline_train import preview as P

    p = tmp_path / "pred.npz"
    np.savez(p, **_infer_arrays(audio_file=_take_wav(tmp_path)))
    assert P.main([str(p), "--out", str(tmp_path / "pred.png"), "--scale", "0.3"]) == 0
    assert "wrote" in capsys.readouterr().out


# --------------------------------------------------------------------------- the command
def _render(capsys, *argv) -> tuple[int, str]:
    rc = cli.main(["render", *(str(a) for a in argv)])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_render_an_audio_file_and_the_infer_file_of_it(tmp_path, capsys):
    """An audio file runs through the engine as infer runs it; infer's own file renders the same take."""
    out = tmp_path / "take.mp4"
    rc, text = _render(capsys, DEMO, "--out", out, "--model", MODEL, "--start", "5", "--duration", "2",
                       "--fps", "10", "--scale", "0.25")
    assert rc == 0, text
    assert "120 frames, 0 dropped" in text and "20 frames (0.00-2.00 s at 10 fps)" in text
    kinds = _probe(out)
    assert kinds["video"]["codec_name"] == "h264" and kinds["audio"]["codec_name"] == "aac"
    for k in ("video", "audio"):
        assert float(kinds[k]["duration"]) == pytest.approx(2.0, abs=0.1), k
    pred = tmp_path / "pred.npz"
    assert cli.main(["infer", str(DEMO), "--out", str(pred), "--model", str(MODEL), "--start", "5",
                     "--duration", "2", "--quiet"]) == 0
    assert Path(str(np.load(pred)["audio_file"])) == DEMO.resolve()
    again = tmp_path / "pred.mp4"
    rc, text = _render(capsys, pred, "--out", again, "--fps", "10", "--scale", "0.25", "--quiet")
    assert rc == 0 and text == ""
    a, b = _sound(out), _sound(again)  # the same slice of the demo's sound (from 5 s) in both
    n = min(len(a), len(b))
    assert n > 1.9 * SR and np.corrcoef(a[:n], b[:n])[0, 1] > 0.99


def test_render_shows_a_progress_bar_on_a_terminal_only(tmp_path, capsys, monkeypatch):
    take = tmp_path / "take.npz"
    np.savez(take, **_infer_arrays(duration=1.0, audio_file=_take_wav(tmp_path)))
    args = (take, "--out", tmp_path / "x.mp4", "--fps", "10", "--scale", "0.25")
    rc, text = _render(capsys, *args)
    assert rc == 0 and "frame/s" not in text and "10 frames (0.00-1.00 s at 10 fps)" in text
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    rc, text = _render(capsys, *args)
    assert rc == 0 and "\rmp4:" in text and "/10 [" in text and "frame/s]" in text
    rc, text = _render(capsys, *args, "--quiet")
    assert rc == 0 and text == ""


@pytest.mark.parametrize("case, match", [
    ("missing", "absent.wav: no such file"),
    ("unknown", "not a dataset file: missing keys"),
    ("not_mp4", "expected a .mp4 file"),
    ("no_folder", "does not exist"),
    ("folder_is_a_file", "does not exist"),
    ("out_is_a_folder", "is a folder"),
    ("bad_fps", "--fps must be"),
    ("audio_missing", "--audio .*: no such file"),
    ("start_outside", "start 5.0 s is outside the file"),
])
def test_render_bad_input_is_one_clear_error_at_start(tmp_path, capsys, case, match):
    take = tmp_path / "take.npz"
    np.savez(take, **_infer_arrays(duration=1.0))
    args = {"missing": [tmp_path / "absent.wav", "--out", tmp_path / "x.mp4"],
            "unknown": [tmp_path / "other.npz", "--out", tmp_path / "x.mp4"],
            "not_mp4": [take, "--out", tmp_path / "x.avi"],
            "no_folder": [take, "--out", tmp_path / "nowhere" / "x.mp4"],
            "folder_is_a_file": [take, "--out", take / "x.mp4"],
            "out_is_a_folder": [take, "--out", tmp_path],
            "bad_fps": [take, "--out", tmp_path / "x.mp4", "--fps", "0"],
            "audio_missing": [take, "--out", tmp_path / "x.mp4", "--audio", tmp_path / "gone.wav"],
            "start_outside": [take, "--out", tmp_path / "x.mp4", "--start", "5"]}[case]
    if case == "unknown":
        np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    if case == "out_is_a_folder":
        args[2] = tmp_path / "folder.mp4"
        args[2].mkdir()
    rc, text = _render(capsys, *args)
    assert rc == 2
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("syncviolin: error: ") and match.split(".*")[0] in text
    assert not (tmp_path / "x.mp4").exists()


def test_render_without_matplotlib_names_the_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` raises ImportError
    take = tmp_path / "take.npz"
    np.savez(take, **_infer_arrays(duration=1.0))
    rc, text = _render(capsys, take, "--out", tmp_path / "x.mp4")
    assert rc == 2 and "syncviolinist-rt[preview]" in text and "matplotlib" in text


# --------------------------------------------------------------------------- any length, flat memory
PEAK_SCRIPT = """
import sys
from realtime import cli

rc = cli.main(["render", sys.argv[1], "--out", sys.argv[2], "--fps", "5", "--scale", "0.25", "--quiet"])
status = open("/proc/self/status").read()
print(rc, next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")))
"""


def _peak_kib(tmp_path: Path, seconds: float) -> int:
    """Peak resident memory (KiB) of a process that renders the synthetic take of ``seconds``."""
    npz, mp4 = tmp_path / f"take{seconds:g}.npz", tmp_path / f"take{seconds:g}.mp4"
    np.savez(npz, **synthetic_arrays(duration=seconds))
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-c", PEAK_SCRIPT, str(npz), str(mp4)], capture_output=True,
                       text=True, timeout=180, cwd=REPO, env=env)
    assert r.returncode == 0, r.stderr
    rc, peak = map(int, r.stdout.split()[-2:])
    assert rc == 0
    kinds = _probe(mp4)
    for k in ("video", "audio"):
        assert float(kinds[k]["duration"]) == pytest.approx(seconds, abs=0.3), k
    return peak


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_a_long_take_renders_in_flat_memory(tmp_path):
    """60 s renders with the peak memory of 5 s (give or take its own arrays): frames are streamed.

    Each frame at scale 0.25 is 320 x 180 x 3 bytes; kept, the 300 frames of 60 s would take 50 MB."""
    short, long = _peak_kib(tmp_path, 5.0), _peak_kib(tmp_path, 60.0)
    print(f"peak resident memory: 5 s take {short / 1024:.1f} MiB, 60 s take {long / 1024:.1f} MiB")
    assert long - short < 25 * 1024, (short, long)
