"""Tests for offline_train.preview: PNG, GIF, MP4 output and the boundary errors.

The dataset file is synthetic: a standing stick figure on models/skeleton.py's parents that
bows a violin held on its left shoulder (two-bone IK for both arms, a triangular bow stroke),
with a tone where it plays and matching labels.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from models import labels as L
from models import skeleton as S
from offline_train import preview as P
from realtime.preview import video as V

FPS, SR = 60, 24_000
DURATION_S = 3.0
HEIGHT_M = 1.75
STROKE_S = 0.6  # one bow stroke
SILENT_S = 0.5  # silence before the first stroke


# --------------------------------------------------------------------------- synthetic performer
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _two_bone(root: np.ndarray, target: np.ndarray, l1: float, l2: float, pole: np.ndarray) -> np.ndarray:
    """Elbow positions (T, 3) for shoulder ``root`` and wrist ``target`` (T, 3), bending towards ``pole``."""
    d = target - root
    dist = np.clip(np.linalg.norm(d, axis=-1), 1e-6, l1 + l2 - 1e-6)
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    a = (l1**2 - l2**2 + dist**2) / (2 * dist)
    r = np.sqrt(np.maximum(l1**2 - a**2, 0.0))
    side = pole - np.sum(pole * u, axis=-1, keepdims=True) * u
    return root + a[:, None] * u + r[:, None] * _unit(side)


def _hand(wrist: np.ndarray, forward: np.ndarray, across: np.ndarray, curl: float) -> list[np.ndarray]:
    """Finger chains (thumb, index, middle, ring, pinky) of 4, 5, 5, 5, 4 joints from a wrist."""
    chains = []
    down = _unit(np.cross(forward, across))
    for k, n in enumerate((4, 5, 5, 5, 4)):
        spread = (k - 2) * 0.018
        p = wrist + spread * across + (0.01 if k else -0.01) * down
        d = _unit(forward + (k - 2) * 0.15 * across - (0.6 if k == 0 else 0.0) * across)
        pts = []
        for seg in range(n):
            step = 0.03 if seg < 2 else 0.022
            p = p + step * d
            pts.append(p)
            d = _unit(d + curl * down)
        chains.append(np.stack(pts, axis=1))  # (T, n, 3)
    return [c for chain in chains for c in np.moveaxis(chain, 1, 0)]


def synthetic_arrays(duration: float = DURATION_S, fps: int = FPS, sr: int = SR, with_props: bool = True
                     ) -> dict:
    """All keys of a dataset file for a figure bowing open/stopped notes on the A and D strings."""
    n = int(round(duration * fps))
    t = (np.arange(n) + 1.0) / fps
    sway = np.stack([0.012 * np.sin(2 * np.pi * 0.3 * t), 0.008 * np.sin(2 * np.pi * 0.2 * t),
                     np.zeros(n)], axis=1)
    J = np.zeros((n, S.N_JOINTS, 3))

    def put(name: str, xyz, moving: bool = True) -> None:
        J[:, S.INDEX[name]] = np.asarray(xyz, dtype=np.float64) + (sway if moving else 0.0)

    spine = {"pelvis": 0.98, "spine_lower": 1.08, "spine_middle": 1.2, "spine_upper": 1.31, "chest": 1.4,
             "neck_base": 1.49, "neck": 1.55, "head": 1.63, "head_top": 1.75}
    for name, z in spine.items():
        put(name, [0.0, 0.02 if name.startswith("head") else 0.0, z])
    for side, sx in (("r", 1.0), ("l", -1.0)):
        put(f"{side}_collar", [0.04 * sx, 0.0, 1.46])
        put(f"{side}_shoulder", [0.19 * sx, 0.0, 1.44])
        put(f"{side}_hip", [0.095 * sx, 0.0, 0.95], moving=False)
        put(f"{side}_knee", [0.1 * sx, 0.02, 0.52], moving=False)
        put(f"{side}_ankle", [0.1 * sx, 0.0, 0.09], moving=False)
        put(f"{side}_heel", [0.1 * sx, -0.05, 0.02], moving=False)
        put(f"{side}_ball", [0.11 * sx, 0.11, 0.02], moving=False)
        put(f"{side}_toe", [0.115 * sx, 0.17, 0.02], moving=False)

    # violin: endpin under the jaw, neck 40 degrees left of straight ahead, rolled G side up
    along = _unit(np.array([-np.sin(np.radians(40)), np.cos(np.radians(40)), 0.05]))
    top = _unit(np.array([0.25, 0.2, 1.0]) - np.dot([0.25, 0.2, 1.0], along) * along)
    endpin = np.array([-0.06, 0.1, 1.42]) + sway
    nut = endpin + 0.489 * along
    bridge = endpin + 0.161 * along + 0.03 * top
    violin = np.stack([endpin + 0.59 * along + 0.02 * top, nut + 0.02 * top, bridge, endpin], axis=1)

    # bow: triangular stroke along the hair, contact point 3 cm from the bridge on the strings
    across_strings = _unit(np.cross(top, along))
    to_frog = _unit(-across_strings + np.array([0.0, 0.0, -0.15]))
    phase = np.clip(t - SILENT_S, 0.0, None) / STROKE_S
    u = 0.1 + 0.8 * np.abs(((phase + 1.0) % 2.0) - 1.0)  # contact point along the hair from the frog
    du = np.gradient(u)
    contact = endpin + (0.161 + 0.03) * along + 0.045 * top
    frog = contact + (u * 0.65)[:, None] * to_frog
    tip = frog - 0.75 * to_frog
    bow = np.stack([frog, tip], axis=1)

    r_wrist = frog + np.array([0.02, -0.02, 0.06])
    l_wrist = endpin + 0.44 * along - 0.07 * top
    upper, fore = 0.186 * HEIGHT_M, 0.146 * HEIGHT_M
    r_sh, l_sh = J[:, S.INDEX["r_shoulder"]], J[:, S.INDEX["l_shoulder"]]
    J[:, S.INDEX["r_elbow"]] = _two_bone(r_sh, r_wrist, upper, fore, np.array([0.6, -0.3, -1.0]))
    J[:, S.INDEX["l_elbow"]] = _two_bone(l_sh, l_wrist, upper, fore, np.array([0.3, -0.2, -1.0]))
    J[:, S.INDEX["r_wrist"]] = r_wrist
    J[:, S.INDEX["l_wrist"]] = l_wrist
    r_fingers = _hand(r_wrist, _unit(np.array([-0.5, 0.5, -0.6])), np.array([-0.7, 0.7, 0.0]), 0.25)
    l_fingers = _hand(l_wrist, _unit(0.2 * along + top), along, 0.35)
    J[:, 13:36] = np.stack(r_fingers, axis=1)
    J[:, 40:63] = np.stack(l_fingers, axis=1)

    # labels: silent lead-in, then strokes on A then D, fingers stepping, 1st then 3rd position
    playing = t > SILENT_S
    labels = np.tile(L.NONE_ROW, (n, 1))
    labels[playing, 0] = np.where(du[playing] >= 0, L.DOWN, L.UP)
    labels[playing, 1] = np.where(t[playing] < 1.8, L.A, L.D)
    labels[playing, 2] = (np.floor((t[playing] - SILENT_S) / 0.3) % 5).astype(int)
    labels[playing, 3] = np.where(t[playing] < 2.2, 0, 2)

    # audio and a stand-in log-mel (a harmonic stack where the figure plays)
    ts = np.arange(n * sr // fps) / sr
    audio = (0.3 * np.sin(2 * np.pi * 440.0 * ts) * (ts > SILENT_S)).astype(np.float32)
    bins = np.arange(128)
    mel = np.full((n, 128), -11.0, dtype=np.float32)
    for h in range(1, 6):
        mel[playing] += (6.0 / h) * np.exp(-0.5 * ((bins - 24 * np.log2(h + 1)) / 1.5) ** 2)

    out = {"audio": audio, "sr": np.int64(sr), "fps": np.int64(fps), "mel": mel,
           "labels": labels.astype(np.int8),
           "joints": J.astype(np.float32), "parents": S.PARENTS.copy(), "performer": np.str_("synthetic-01"),
           "source": np.str_("test"), "name": np.str_("Open strings study")}
    if with_props:
        out["violin"] = violin.astype(np.float32)
        out["bow"] = bow.astype(np.float32)
    return out


@pytest.fixture(scope="module")
def npz_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("data") / "piece.npz"
    np.savez(p, **synthetic_arrays())
    return p


@pytest.fixture(scope="module")
def clip(npz_path) -> P.Clip:
    return P.load_clip(npz_path)


def _write(tmp_path: Path, filename: str = "x.npz", drop: tuple[str, ...] = (), **changes) -> Path:
    arrays = synthetic_arrays(duration=1.0)
    arrays.update(changes)
    for k in drop:
        del arrays[k]
    p = tmp_path / filename
    np.savez(p, **arrays)
    return p


def _colour_pixels(img: np.ndarray, box: tuple[int, int, int, int], colour: str, tol: int = 20) -> int:
    x0, y0, x1, y1 = box
    rgb = (P._hex_rgb(colour) * 255).round().astype(int)
    region = img[y0:y1, x0:x1].astype(int)
    return int(np.sum(np.all(np.abs(region - rgb) <= tol, axis=-1)))


def _probe(path: Path) -> dict:
    ffprobe = Path(P._ffmpeg()).with_name("ffprobe")
    cmd = [str(ffprobe) if ffprobe.exists() else "ffprobe", "-v", "error", "-show_streams", "-show_format",
           "-of", "json", str(path)]
    return json.loads(subprocess.run(cmd, capture_output=True, check=True, text=True).stdout)


# --------------------------------------------------------------------------- loading and frames
def test_load_keeps_layout(clip):
    assert clip.n_frames == int(DURATION_S * FPS)
    assert clip.joints.shape == (clip.n_frames, 75, 3) and clip.joints.dtype == np.float32
    assert clip.violin.shape == (clip.n_frames, 4, 3) and clip.bow.shape == (clip.n_frames, 2, 3)
    assert clip.name == "Open strings study" and clip.performer == "synthetic-01" and clip.source == "test"


def test_default_frame_is_middle_of_first_bowed_stretch(clip):
    f = P.default_frame(clip)
    bowed = clip.labels[:, 0] != L.NONE["bow"]
    first = int(np.argmax(bowed))
    assert bowed[f] and f > first
    assert f == (first + clip.n_frames - 1) // 2  # the synthetic file bows to its end


def test_frame_at_time_and_bounds(clip):
    assert P.frame_at(clip, 1.0) == FPS - 1  # pose at (t + 1) / fps = 1.0 s
    assert P.frame_at(clip, 0.0) == 0
    assert P.frame_at(clip, clip.duration) == clip.n_frames - 1
    with pytest.raises(P.PreviewError, match="outside the file"):
        P.frame_at(clip, clip.duration + 0.5)
    with pytest.raises(P.PreviewError, match="outside the file"):
        P.check_frame(clip, clip.n_frames)


def test_output_frames_follow_time(clip):
    f = P.output_frames(clip, 1.0, 2.0, 20)
    assert len(f) == 20
    assert f[0] == FPS - 1 and np.all(np.diff(f) == FPS // 20)


def test_strip_pages_cover_cursor():
    arrays = synthetic_arrays(duration=30.0, fps=30, sr=8000)
    c = P.Clip(path=Path("long.npz"), audio=arrays["audio"], sr=8000, fps=30, mel=arrays["mel"],
               labels=arrays["labels"], joints=arrays["joints"], parents=arrays["parents"], performer="p",
               source="s", name="n", violin=None, bow=None)
    for t in np.linspace(0.1, 29.9, 60):
        w0, w1 = P.strip_window(c, t, 0.0, 30.0)
        assert 0.0 <= w0 and w1 <= 30.0 + 1e-9
        assert w0 <= t <= w1
        assert w1 - w0 == pytest.approx(P.STRIP_WINDOW_S)
    assert P.strip_window(c, 3.0, 2.0, 10.0) == (2.0, 10.0)  # a short clip is one page


def test_violin_outline_is_a_body_of_the_right_size(clip):
    out = P.violin_outline(clip.violin)
    assert out.shape[0] == clip.n_frames and out.shape[2] == 3
    width = np.linalg.norm(out[:, :, None] - out[:, None, :], axis=-1).max(axis=(1, 2))
    assert np.all((width > 0.34) & (width < 0.40))  # body length 0.356 m is its longest chord
    endpin = clip.violin[:, 3]
    assert np.allclose(out[:, 0], endpin, atol=1e-5)


def test_stroke_arrow_points_the_way_the_bow_travels(clip):
    arrows = P.stroke_arrows(clip.bow, clip.labels[:, 0])
    frog, tip = clip.bow[:, 0], clip.bow[:, 1]
    towards_tip = np.sum((arrows[:, 1] - arrows[:, 0]) * (tip - frog), axis=-1)
    bow = clip.labels[:, 0]
    assert np.all(towards_tip[bow == L.UP] > 0) and np.all(towards_tip[bow == L.DOWN] < 0)
    assert np.all(np.isnan(arrows[bow == L.NONE["bow"], 1]))
    # in the synthetic file the frog moves away from the bow's contact point exactly on down-bows
    travel = np.sum(np.gradient(frog, axis=0) * (arrows[:, 1] - arrows[:, 0]), axis=-1)
    moving = (bow != L.NONE["bow"]) & (np.linalg.norm(np.gradient(frog, axis=0), axis=-1) > 1e-4)
    assert np.mean(travel[moving] > 0) > 0.95


def test_layout_has_equal_aspect_and_holds_every_frame(clip):
    fig = P.PreviewFigure(clip)
    lo, hi = P.scene_limits(clip)
    assert np.all(lo <= clip.joints.min(axis=(0, 1))) and np.all(hi >= clip.joints.max(axis=(0, 1)))
    assert np.all(lo <= clip.bow.min(axis=(0, 1))) and np.all(hi >= clip.bow.max(axis=(0, 1)))
    boxes = fig.panel_boxes()
    for view, (h, v) in P.VIEWS.items():
        x0, y0, x1, y1 = boxes[view]
        m_per_px_h = (hi[h] - lo[h]) / (x1 - x0)
        m_per_px_v = (hi[v] - lo[v]) / (y1 - y0)
        assert m_per_px_h == pytest.approx(m_per_px_v, rel=0.02), view
    # front and side share a scale, and no panel runs into the readout or the strip
    assert boxes["front"][3] - boxes["front"][1] == pytest.approx(boxes["side"][3] - boxes["side"][1], abs=1)
    assert boxes["top"][2] < boxes["readout"][0]
    assert max(boxes[v][3] for v in P.VIEWS) < boxes["mel"][1] - 20  # room for the x labels


def test_long_title_is_shortened_to_fit(tmp_path):
    p = _write(tmp_path, name=np.str_("Sonata " * 40))
    fig = P.PreviewFigure(P.load_clip(p))
    title = fig.title
    assert title.get_text().endswith("source test") and "\u2026" in title.get_text()
    assert title.get_window_extent(fig.canvas.get_renderer()).x1 <= fig.size[0]


def test_readout_names():
    row = np.array([L.DOWN, L.A, 1, 2], dtype=np.int8)
    v = P.readout_values(row)
    assert v == {"bow": "\u2193 down", "string": "A", "finger": "1 index", "position": "3rd"}
    assert P.readout_values(L.NONE_ROW)["position"].endswith("none")


# --------------------------------------------------------------------------- pictures
def test_png_draws_every_part_in_both_panels(clip, tmp_path):
    out = tmp_path / "frame.png"
    r = P.render_png(clip, out)
    assert out.stat().st_size > 30_000
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (720, 1280, 3)
    boxes = P.PreviewFigure(clip).panel_boxes()
    for view in ("front", "side"):
        for part, colour in P.BONE_COLOURS.items():
            assert _colour_pixels(img, boxes[view], colour) > 10, (view, part)
        assert _colour_pixels(img, boxes[view], P.BOW_COLOUR) > 15, view
        assert _colour_pixels(img, boxes[view], P.VIOLIN_FILL, tol=3) > 20, view
    assert r.start == pytest.approx(clip.frame_time(P.default_frame(clip)))
    # the readout swatch shows the frame's string colour, the timeline shows all classes played
    string_colour = P.CLASS_COLOURS["string"][int(clip.labels[P.default_frame(clip), 1])]
    assert _colour_pixels(img, boxes["readout"], string_colour, tol=2) > 50
    assert _colour_pixels(img, boxes["timeline"], P.CLASS_COLOURS["bow"][L.UP], tol=2) > 50
    assert _colour_pixels(img, boxes["timeline"], P.CLASS_COLOURS["bow"][L.DOWN], tol=2) > 50


def test_png_frames_differ_but_axes_stay(clip, tmp_path):
    fig = P.PreviewFigure(clip)
    w = (0.0, clip.duration)
    a, b = fig.render(40, w), fig.render(100, w)
    lim_before = [fig.axes[v].get_xlim() for v in P.VIEWS]
    c = fig.render(40, w)
    assert np.array_equal(a, c)  # rendering is a function of the frame: no leftovers from blitting
    assert np.mean(np.any(a != b, axis=-1)) > 0.001
    assert [fig.axes[v].get_xlim() for v in P.VIEWS] == lim_before


def test_missing_violin_is_captioned(tmp_path):
    p = _write(tmp_path, drop=("violin",))
    c = P.load_clip(p)
    fig = P.PreviewFigure(c)
    assert not c.instrument_estimated and c.bow is not None
    assert fig.caption is not None and "no violin points" in fig.caption.get_text()
    assert P.PreviewFigure(P.load_clip(_write(tmp_path, "full.npz"))).caption is None
    img = fig.render(10, (0.0, 1.0))
    for view in P.VIEWS:
        assert _colour_pixels(img, fig.panel_boxes()[view], P.VIOLIN_FILL, tol=3) == 0
        assert _colour_pixels(img, fig.panel_boxes()[view], P.BONE_COLOURS["left_arm"]) > 10


def test_a_stream_without_violin_and_bow_gets_them_estimated(tmp_path):
    """A file with neither (what `syncviolin listen` records) gets the viewer's estimate, and says so."""
    c = P.load_clip(_write(tmp_path, drop=("violin", "bow")))
    assert c.instrument_estimated and c.violin.shape == (c.n_frames, 4, 3)
    assert c.bow.shape == (c.n_frames, 2, 3)
    fig = P.PreviewFigure(c)
    assert fig.caption is None and "estimated from the joints" in fig.title.get_text()
    img = fig.render(10, (0.0, 1.0))
    assert sum(_colour_pixels(img, fig.panel_boxes()[v], P.VIOLIN_FILL, tol=3) for v in P.VIEWS) > 100


def test_gif_has_expected_frames(clip, tmp_path):
    out = tmp_path / "clip.gif"
    r = P.render_gif(clip, out, start=0.5, duration=1.5, fps=10, progress=False)
    assert r.n_frames == 15
    with Image.open(out) as im:
        assert im.n_frames == 15
        assert im.size == (960, 540)
        assert im.info["duration"] == 100
    assert out.stat().st_size < P.GIF_SIZE_WARN_BYTES


def test_mp4_has_video_and_audio_of_the_clip_length(clip, tmp_path):
    out = tmp_path / "clip.mp4"
    r = P.render_mp4(clip, out, start=0.4, duration=2.0, fps=20, scale=0.5, progress=False)
    assert r.n_frames == 40
    info = _probe(out)
    kinds = {s["codec_type"]: s for s in info["streams"]}
    assert kinds["video"]["codec_name"] == "h264" and kinds["audio"]["codec_name"] == "aac"
    assert int(kinds["audio"]["sample_rate"]) == SR
    for k in ("video", "audio"):
        assert float(kinds[k]["duration"]) == pytest.approx(2.0, abs=0.2), k
    # the sound is the file's own slice: the tone that starts at SILENT_S comes 0.1 s into the video
    cmd = [P._ffmpeg(), "-v", "error", "-i", str(out), "-f", "f32le", "-ac", "1", "-ar", str(SR), "pipe:1"]
    pcm = subprocess.run(cmd, capture_output=True, check=True).stdout
    sound = np.frombuffer(pcm, dtype=np.float32)
    onset = int(np.argmax(np.abs(sound) > 0.1)) / SR
    assert onset == pytest.approx(SILENT_S - 0.4, abs=0.01)


def test_ffmpeg_failure_is_reported_and_leaves_no_file(clip, tmp_path, monkeypatch):
    monkeypatch.setattr(V, "_ffmpeg", lambda: "false")  # exits 1 at once, reading nothing
    out = tmp_path / "broken.mp4"
    with pytest.raises(P.PreviewError, match="ffmpeg failed writing"):
        P.render_mp4(clip, out, duration=0.5, fps=10, scale=0.3, progress=False)
    assert not out.exists()


def test_main_writes_png_and_reports(npz_path, tmp_path, capsys):
    out = tmp_path / "m.png"
    assert P.main([str(npz_path), "--out", str(out), "--time", "1.0"]) == 0
    assert out.exists() and "wrote" in capsys.readouterr().out


# --------------------------------------------------------------------------- errors
def test_missing_file(tmp_path):
    with pytest.raises(P.PreviewError, match="no such file"):
        P.load_clip(tmp_path / "absent.npz")


def test_not_an_npz(tmp_path):
    p = tmp_path / "notes.npz"
    p.write_text("bar,beat,pitch\n1,1,60\n")
    with pytest.raises(P.PreviewError, match="not a readable .npz"):
        P.load_clip(p)
    q = tmp_path / "single.npy"
    np.save(q, np.zeros(3))
    with pytest.raises(P.PreviewError, match="single .npy"):
        P.load_clip(q)


def test_missing_keys_are_named(tmp_path):
    p = _write(tmp_path, drop=("joints", "parents"))
    with pytest.raises(P.PreviewError, match="missing keys joints, parents"):
        P.load_clip(p)


@pytest.mark.parametrize("key, value, match", [
    ("joints", np.zeros((60, 74, 3), np.float32), "'joints' must be"),
    ("labels", np.full((60, 4), 7, np.int8), "bow codes must be in 0..2"),
    ("mel", np.zeros((59, 128), np.float32), "'mel' must be"),
    ("bow", np.zeros((60, 3, 3), np.float32), "'bow' must be"),
    ("fps", np.int64(0), "'fps' must be a positive integer"),
    ("audio", np.zeros(SR * 3, np.float32), "audio lasts 3.000 s"),
])
def test_bad_layout(tmp_path, key, value, match):
    with pytest.raises(P.PreviewError, match=match):
        P.load_clip(_write(tmp_path, **{key: value}))


def test_object_arrays_are_refused(tmp_path):
    p = _write(tmp_path, performer=np.array([{"id": 1}], dtype=object))
    with pytest.raises(P.PreviewError, match="cannot read"):
        P.load_clip(p)


def test_non_finite_joints_name_the_frame(tmp_path):
    j = synthetic_arrays(duration=1.0)["joints"]
    j[17, 3, 0] = np.nan
    with pytest.raises(P.PreviewError, match="first at index 17"):
        P.load_clip(_write(tmp_path, joints=j))


def test_option_errors(npz_path, tmp_path):
    with pytest.raises(P.PreviewError, match="unknown output type '.jpg'"):
        P.render(npz_path, tmp_path / "x.jpg")
    with pytest.raises(P.PreviewError, match="frame 9999 is outside"):
        P.render(npz_path, tmp_path / "x.png", frame=9999)
    with pytest.raises(P.PreviewError, match="time -1.0 s is outside"):
        P.render(npz_path, tmp_path / "x.png", time=-1.0)
    with pytest.raises(P.PreviewError, match="start 10.0 s is outside"):
        P.render(npz_path, tmp_path / "x.gif", start=10.0)
    with pytest.raises(P.PreviewError, match="apply to .png"):
        P.render(npz_path, tmp_path / "x.mp4", frame=3)
    assert P.main([str(npz_path), "--out", str(tmp_path / "x.webm")]) == 2
