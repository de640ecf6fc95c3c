"""Writing a clip out: one frame as PNG, an animation as GIF, or a video with its sound as MP4.

Animations are drawn one frame at a time by :class:`~realtime.preview.figure.PreviewFigure` and each
frame is written straight into ffmpeg's standard input (raw RGB), so a take of any length renders in
flat memory. ffmpeg is the one imageio-ffmpeg ships, else the system's (``ffmpeg`` on ``PATH``).

- ``.png``: one frame;
- ``.gif``: one palette and inter-frame transparency so a clip stays a few MB;
- ``.mp4``: H.264 with the matching slice of the take's sound muxed as AAC, so picture and sound stay
  in sync: the clip's own samples (a dataset file, a listen recording made with ``--audio``), or read
  by ffmpeg from the take's audio file (an infer file's ``audio_file``, ``audio=``); a clip without
  sound gives a video without an audio stream.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .clip import (
    Clip,
    PreviewError,
    check_frame,
    clip_range,
    default_frame,
    frame_at,
    load_clip,
    output_frames,
    strip_window,
)
from .figure import PreviewFigure

GIF_SCALE = 0.75  # GIFs are written at 960 × 540 px to stay small
DEFAULT_GIF_FPS = 20  # frames per second of a GIF (50 ms: an exact GIF delay)
DEFAULT_MP4_FPS = 30
DEFAULT_DURATION_S = 8.0
GIF_SIZE_WARN_BYTES = 8 * 2**20
X264_PRESET, X264_CRF = "veryfast", 23  # H.264 speed preset and constant quality (lower: better)
AAC_BITRATE = "160k"  # bits per second of the MP4's sound
GIF_COLOURS = 255  # palette entries; the 256th is the transparent "unchanged" index
EXTENSIONS = (".png", ".gif", ".mp4")


@dataclass
class RenderResult:
    """What a writer produced: the file, frames written, and the time span drawn (s)."""

    path: Path
    n_frames: int
    start: float
    end: float


def render_png(clip: Clip, out: str | Path, frame: int | None = None, scale: float = 1.0) -> RenderResult:
    """Write one frame (default :func:`default_frame`) as a PNG of (1280 · scale) × (720 · scale) px."""
    from PIL import Image

    frame = default_frame(clip) if frame is None else check_frame(clip, frame)
    fig = PreviewFigure(clip, scale)
    t = clip.frame_time(frame)
    img = fig.render(frame, strip_window(clip, t))
    Image.fromarray(img).save(out, optimize=True)
    return RenderResult(Path(out), 1, t, t)


def _ffmpeg() -> str:
    """Path of the ffmpeg binary that imageio-ffmpeg ships (or finds), else the system's."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as e:
        system = shutil.which("ffmpeg")
        if system:
            return system
        raise PreviewError(f"GIF and MP4 output need ffmpeg: pip install imageio-ffmpeg, or install the "
                           f"system's (apt install ffmpeg) ({e})") from e


def _frames(fig: PreviewFigure, clip: Clip, frames: np.ndarray, start: float, end: float, progress: bool,
            what: str) -> Iterator[np.ndarray]:
    from tqdm import tqdm

    for f in tqdm(frames, desc=what, unit="frame", disable=not progress, leave=False):
        t = clip.frame_time(int(f))
        yield fig.render(int(f), strip_window(clip, t, start, end))


def _even(img: np.ndarray) -> np.ndarray:
    return img[: img.shape[0] // 2 * 2, : img.shape[1] // 2 * 2]


def _pipe(cmd: list[str], frames: Iterator[np.ndarray], tmp: Path, out: Path) -> int:
    """Run ``cmd`` (ffmpeg reading rawvideo on stdin, writing its last argument inside ``tmp``),
    feed it RGB frames, then move its output to ``out``; returns the number of frames written.

    ``out`` is only replaced once ffmpeg succeeded; a failure raises :class:`PreviewError` with the
    end of ffmpeg's log.
    """
    n, log = 0, tmp / "ffmpeg.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err)
        stdin = proc.stdin
        assert stdin is not None  # stdin=PIPE
        try:
            for img in frames:
                stdin.write(np.ascontiguousarray(img).tobytes())
                n += 1
        except BrokenPipeError:
            pass  # ffmpeg stopped reading: its exit status and log say why
        finally:
            with contextlib.suppress(BrokenPipeError):
                stdin.close()
            rc = proc.wait()
    if rc != 0:
        msg = log.read_text(errors="replace").strip().splitlines()[-5:]
        raise PreviewError(f"ffmpeg failed writing {out} (exit {rc}): {' | '.join(msg)}")
    shutil.move(cmd[-1], out)
    return n


def _raw_input(size: tuple[int, int], fps: float) -> list[str]:
    return ["-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size[0]}x{size[1]}", "-r", f"{fps}",
            "-i", "pipe:0"]


def _clip_setup(clip: Clip, start: float, duration: float, fps: float, scale: float):
    """Checked [start, end) s, the data frame of each output frame, and the figure of an animation."""
    start, end = clip_range(clip, start, duration)
    if not fps > 0:
        raise PreviewError(f"fps must be positive, got {fps}")
    return start, end, output_frames(clip, start, end, fps), PreviewFigure(clip, scale)


def render_gif(clip: Clip, out: str | Path, start: float = 0.0, duration: float = DEFAULT_DURATION_S,
               fps: float = DEFAULT_GIF_FPS, scale: float = GIF_SCALE, progress: bool = True) -> RenderResult:
    """Write [start, start + duration) s (end clamped to the file) as a looping GIF at ``fps``.

    One 255-colour palette (from a few frames of the clip) for all frames, unchanged pixels left
    transparent between frames; a warning on stderr if the file exceeds ~8 MB.
    """
    from PIL import Image

    start, end, frames, fig = _clip_setup(clip, start, duration, fps, scale)
    out = Path(out)
    with tempfile.TemporaryDirectory() as tmp:
        samples = frames[np.linspace(0, len(frames) - 1, min(4, len(frames))).astype(int)]
        sheet = np.concatenate(list(_frames(fig, clip, samples, start, end, False, "palette")), axis=0)
        palette = Image.fromarray(sheet).quantize(GIF_COLOURS, method=Image.Quantize.MEDIANCUT,
                                                  dither=Image.Dither.NONE)
        pal = np.array(palette.getpalette() or [255, 255, 255], dtype=np.uint8).reshape(-1, 3)[:GIF_COLOURS]
        rgba = np.zeros((GIF_COLOURS + 1, 4), dtype=np.uint8)  # the last entry stays transparent
        rgba[:GIF_COLOURS, :3] = pal[np.minimum(np.arange(GIF_COLOURS), len(pal) - 1)]  # pad: repeat the last
        rgba[:GIF_COLOURS, 3] = 255
        pal_png = Path(tmp) / "palette.png"
        Image.fromarray(rgba.reshape(16, 16, 4)).save(pal_png)  # ffmpeg reads a palette as 16 × 16 RGBA
        w, h = fig.size
        cmd = [_ffmpeg(), "-y", "-loglevel", "error", *_raw_input((w, h), fps), "-i", str(pal_png),
               "-lavfi", "[0:v][1:v]paletteuse=dither=none:diff_mode=rectangle", "-loop", "0",
               str(Path(tmp) / "out.gif")]
        n = _pipe(cmd, _frames(fig, clip, frames, start, end, progress, "gif"), Path(tmp), out)
    if out.stat().st_size > GIF_SIZE_WARN_BYTES:
        print(f"warning: {out} is {out.stat().st_size / 2**20:.1f} MB; use a shorter --duration, lower --fps "
              "or .mp4", file=sys.stderr)
    return RenderResult(out, n, start, end)


def render_mp4(clip: Clip, out: str | Path, start: float = 0.0, duration: float = DEFAULT_DURATION_S,
               fps: float = DEFAULT_MP4_FPS, scale: float = 1.0, progress: bool = True) -> RenderResult:
    """Write [start, start + duration) s as H.264 (yuv420p) with the same slice of audio as AAC.

    Video frame k is presented at k / fps and shows the pose of that instant; the audio is the
    clip's samples from round(start · sr), or its audio file's from ``clip.offset_s + start`` s,
    padded with silence to the video's length (a clip without sound: no audio stream).
    """
    start, end, frames, fig = _clip_setup(clip, start, duration, fps, scale)
    out = Path(out)
    seconds = len(frames) / fps
    w, h = fig.size
    with tempfile.TemporaryDirectory() as tmp:
        sound = _sound_input(clip, start, seconds, Path(tmp))
        audio = ["-map", "1:a", "-c:a", "aac", "-b:a", AAC_BITRATE, "-af", "apad", "-t", f"{seconds:.6f}"]
        cmd = [_ffmpeg(), "-y", "-loglevel", "error", *_raw_input((w // 2 * 2, h // 2 * 2), fps), *sound,
               "-map", "0:v", "-c:v", "libx264", "-preset", X264_PRESET, "-crf", str(X264_CRF),
               "-pix_fmt", "yuv420p", *(audio if sound else []), "-movflags", "+faststart",
               str(Path(tmp) / "out.mp4")]
        video = (_even(img) for img in _frames(fig, clip, frames, start, end, progress, "mp4"))
        n = _pipe(cmd, video, Path(tmp), out)
    return RenderResult(out, n, start, end)


def _sound_input(clip: Clip, start: float, seconds: float, tmp: Path) -> list[str]:
    """ffmpeg's input options for the sound of [start, start + seconds) s of ``clip`` ([] without sound).

    Samples in memory go through a 16-bit WAV of that slice; an audio file is read by ffmpeg itself
    from ``clip.offset_s + start`` (accurate seek), in its own rate and channels.
    """
    if clip.audio is not None:
        import soundfile as sf

        a = int(round(start * clip.sr))
        b = min(a + int(round(seconds * clip.sr)), len(clip.audio))  # ffmpeg pads the rest (apad)
        wav = tmp / "audio.wav"
        with sf.SoundFile(wav, "w", clip.sr, 1, subtype="PCM_16") as f:
            for s in range(a, b, clip.sr):  # a second at a time: no copy of the whole slice
                f.write(np.clip(clip.audio[s : min(s + clip.sr, b)], -1.0, 1.0))
        return ["-i", str(wav)]
    if clip.audio_file is not None:
        return ["-ss", f"{clip.offset_s + start:.6f}", "-t", f"{seconds:.6f}", "-i", str(clip.audio_file)]
    return []


def render(npz: str | Path, out: str | Path, *, frame: int | None = None, time: float | None = None,
           start: float | None = None, duration: float | None = None, fps: float | None = None,
           scale: float | None = None, progress: bool = True, audio: str | Path | None = None
           ) -> RenderResult:
    """Load ``npz`` and write ``out`` by its extension (.png, .gif, .mp4); see the module docstring.

    ``frame``/``time`` apply to .png only, ``start``/``duration``/``fps`` to .gif and .mp4 only;
    ``audio`` is the take's audio file (:func:`~realtime.preview.clip.load_clip`).
    """
    out = Path(out)
    ext = out.suffix.lower()
    if ext not in EXTENSIONS:
        raise PreviewError(f"{out}: unknown output type {ext or '(none)'!r}; "
                           f"expected one of {', '.join(EXTENSIONS)}")
    if not out.parent.is_dir():
        raise PreviewError(f"{out}: folder {out.parent} does not exist")
    if ext == ".png" and (start is not None or duration is not None or fps is not None):
        raise PreviewError("--start, --duration and --fps apply to .gif and .mp4; "
                           "a .png takes --frame or --time")
    if ext != ".png" and (frame is not None or time is not None):
        raise PreviewError("--frame and --time apply to .png; a .gif or .mp4 takes --start and --duration")
    if frame is not None and time is not None:
        raise PreviewError("give --frame or --time, not both")
    clip = load_clip(npz, audio)
    if ext == ".png":
        f = frame_at(clip, time) if time is not None else frame
        return render_png(clip, out, f, scale or 1.0)
    start = 0.0 if start is None else start
    duration = DEFAULT_DURATION_S if duration is None else duration
    if ext == ".gif":
        return render_gif(clip, out, start, duration, fps=fps or DEFAULT_GIF_FPS, scale=scale or GIF_SCALE,
                          progress=progress)
    return render_mp4(clip, out, start, duration, fps=fps or DEFAULT_MP4_FPS, scale=scale or 1.0,
                      progress=progress)


