"""A take to draw: read and checked from any of the three files the project writes, and its frames chosen.

:func:`load_clip` reads, by the keys it finds:

- a **dataset** file (``offline_train.dataset.build``): audio, log-mel, ground-truth labels, joints,
  usually the violin and bow (the layout in :mod:`offline_train.preview`);
- an **infer** file (``syncviolin infer``, :mod:`realtime.record`): the engine's labels (``bow``,
  ``string``, ``finger``, ``position`` codes) and joints, no sound; ``audio_file`` (newer files) names
  the audio it heard, from which the sound and the log-mel strip are taken (``time`` places the frames
  in it: an ``infer --start`` take);
- a **listen** recording (``syncviolin listen``, :mod:`realtime.capture`): the dataset layout with
  ``source`` ``osc``; its audio is silence unless it was recorded with ``--audio``.

What a file lacks is left out of the picture, not made up: a file without sound (an infer file whose
audio is not there, a listen recording without ``--audio``) has no log-mel strip and no sound, unless
``audio=`` names the take's audio file. A file with neither violin nor bow points gets both estimated
from the joints (:func:`models.instrument.estimate_from_joints`, as the browser viewer draws them).
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S
from models.instrument import estimate_from_joints

from ..errors import EngineError

# time
STRIP_WINDOW_S = 8.0  # width of the mel/label strip when the clip is longer than SINGLE_PAGE_MAX_S
SINGLE_PAGE_MAX_S = 12.0  # clips up to this long show their whole length in the strip
PAGE_LEAD_S = 1.0  # a new strip page starts this long before the cursor
AUDIO_TOLERANCE_FRAMES = 2  # audio may differ from T / fps by this many frames

VIOLIN_POINTS = ("scroll", "nut", "bridge", "endpin")
BOW_POINTS = ("frog", "tip")
REQUIRED_KEYS = ("audio", "sr", "fps", "mel", "labels", "joints", "parents", "performer", "source")
INFER_KEYS = ("fps", "joints", *L.HEADS)  # what an infer file must hold (no "labels": a code per head)
KINDS = ("dataset", "infer", "listen")


class PreviewError(EngineError, ValueError):
    """A file, option or frame the preview cannot draw; the message says what was expected.

    An :class:`~realtime.errors.EngineError`, so that ``syncviolin`` reports it as it reports a bad file."""


@dataclass
class Clip:
    """A take in memory, validated. T frames; frame ``t`` is the pose at ``(t + 1) / fps`` s."""

    path: Path
    audio: np.ndarray | None  # (N,) float32 at sr, the take's sound in memory; None: not in the file
    sr: int
    fps: int
    mel: np.ndarray | None  # (T, M) float32; None: no sound to take it from
    labels: np.ndarray  # (T, 4) int8 (ground truth in a dataset file, the engine's estimate otherwise)
    joints: np.ndarray  # (T, 75, 3) float32, metres
    parents: np.ndarray  # (75,) int64
    performer: str
    source: str
    name: str
    violin: np.ndarray | None  # (T, 4, 3) float32 or None
    bow: np.ndarray | None  # (T, 2, 3) float32 or None
    instrument_estimated: bool = False  # violin and bow estimated from the joints (the file had neither)
    kind: str = "dataset"  # one of KINDS
    audio_file: Path | None = None  # the take's audio on disk (when ``audio`` is None): the sound from it
    offset_s: float = 0.0  # where clip time 0 lies in ``audio_file``, s
    note: str = ""  # why the clip has no sound, when it has none

    @property
    def n_frames(self) -> int:
        return int(self.labels.shape[0])

    @property
    def duration(self) -> float:
        """Seconds covered by the frames: T / fps."""
        return self.n_frames / self.fps

    @property
    def has_sound(self) -> bool:
        return self.audio is not None or self.audio_file is not None

    def frame_time(self, frame: int) -> float:
        """Time of frame ``frame`` in seconds: (frame + 1) / fps."""
        return (frame + 1) / self.fps


class _Arrays:
    """A dict of arrays read like an open npz (``files``, ``[key]``)."""

    def __init__(self, arrays: Mapping[str, Any]) -> None:
        self._a = arrays
        self.files = list(arrays)

    def __getitem__(self, key: str) -> np.ndarray:
        return np.asarray(self._a[key])


def _scalar(z, key: str, path: Path, kind: type):
    a = z[key]
    if a.shape != () and a.size != 1:
        raise PreviewError(f"{path}: '{key}' must be a scalar, got shape {a.shape}")
    v = a.reshape(()).item()
    if kind is int:
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or int(v) <= 0:
            raise PreviewError(f"{path}: '{key}' must be a positive integer, got {v!r}")
        return int(v)
    return v.decode("utf-8", errors="replace") if isinstance(v, bytes) else str(v)


def _array(z, key: str, path: Path, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    a = np.asarray(z[key])
    ok = a.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, a.shape, strict=True))
    if not ok:
        want = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
        raise PreviewError(f"{path}: '{key}' must be {what} of shape {want}, got {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise PreviewError(f"{path}: '{key}' must be numeric, got dtype {a.dtype}")
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a))[0][0])
        raise PreviewError(f"{path}: '{key}' has NaN or infinite values (first at index {bad})")
    return a


def load_clip(path: str | Path, audio: str | Path | None = None) -> Clip:
    """Read and validate a dataset, infer or listen ``.npz`` (module docstring).

    ``audio``: the take's audio file, for a file without sound (or to replace the file's own).
    Raises :class:`PreviewError` for a missing file, a file that is not an npz, a file of none of the
    three kinds (the missing keys named), shapes that disagree (T must be the same for every per-frame
    key), label codes outside DESIGN.md §4, non-finite coordinates, or audio whose length does not
    match T / fps.
    """
    path = Path(path)
    if not path.is_file():
        raise PreviewError(f"{path}: no such file")
    if audio is not None and not Path(audio).is_file():
        raise PreviewError(f"{audio}: no such file; expected the take's audio file")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise PreviewError(f"{path}: not a readable .npz archive ({e})") from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise PreviewError(f"{path}: expected an .npz archive of named arrays, got a single .npy array")
    with z:
        try:
            return clip_from_arrays(z, path, audio)
        except PreviewError:
            raise
        except (ValueError, OSError, zipfile.BadZipFile) as e:  # object arrays need pickle; a corrupt member
            raise PreviewError(f"{path}: cannot read ({e})") from e


def clip_from_arrays(z: Any, path: str | Path, audio: str | Path | None = None) -> Clip:
    """:func:`load_clip` of arrays already in memory: an open npz, or a dict such as
    :meth:`realtime.record.Recorder.arrays` returns (``path`` names it in messages and the title)."""
    path = Path(path)
    if isinstance(z, Mapping):
        z = _Arrays(z)
    files = set(z.files)
    if "labels" not in files and set(INFER_KEYS) <= files:
        clip = _validate_infer(z, path)
    else:
        missing = [k for k in REQUIRED_KEYS if k not in files]
        if missing:
            raise PreviewError(f"{path}: not a dataset file: missing keys {', '.join(missing)} "
                               f"(expected {', '.join(REQUIRED_KEYS)}; or an infer file's "
                               f"{', '.join(INFER_KEYS)}; or a listen recording)")
        clip = _validate(z, path)
    if audio is not None:  # the take's audio, given: the sound (and, where the file has none, the strip)
        clip.audio, clip.audio_file, clip.note = None, Path(audio), ""
    if clip.mel is None and clip.audio_file is not None:
        clip.mel = _mel_of_file(clip, clip.audio_file)
    return clip


def _validate(z, path: Path) -> Clip:
    sr = _scalar(z, "sr", path, int)
    fps = _scalar(z, "fps", path, int)
    audio = _array(z, "audio", path, (None,), "mono audio")
    if not np.issubdtype(audio.dtype, np.floating):
        raise PreviewError(f"{path}: 'audio' must be float samples in [-1, 1], got dtype {audio.dtype}")
    labels = _labels(_array(z, "labels", path, (None, len(L.HEADS)),
                            "label codes (bow, string, finger, position)"), path, "labels")
    n = labels.shape[0]
    mel = _array(z, "mel", path, (n, None), "log-mel frames (same T as labels)")
    joints = _array(z, "joints", path, (n, S.N_JOINTS, 3), "joint positions in metres (same T as labels)")
    parents = _array(z, "parents", path, (S.N_JOINTS,), "parent indices")
    if not np.issubdtype(parents.dtype, np.integer):
        raise PreviewError(f"{path}: 'parents' must be integers, got dtype {parents.dtype}")
    if parents.min() < -1 or parents.max() >= S.N_JOINTS or np.any(parents == np.arange(S.N_JOINTS)):
        raise PreviewError(f"{path}: 'parents' must be -1 (root) or another joint's index 0..74")
    opt: dict[str, np.ndarray | None] = {}
    for key, pts, what in (("violin", VIOLIN_POINTS, "violin points"), ("bow", BOW_POINTS, "bow points")):
        if key in z.files:
            desc = f"{what} ({', '.join(pts)}) in metres (same T as labels)"
            opt[key] = _array(z, key, path, (n, len(pts), 3), desc).astype(np.float32)
        else:
            opt[key] = None
    estimated = opt["violin"] is None and opt["bow"] is None
    if estimated:  # a streamed pose (syncviolin listen): draw the violin and bow the viewer draws
        opt["violin"], opt["bow"] = estimate_from_joints(joints)
    audio_s, frames_s = len(audio) / sr, n / fps
    if abs(audio_s - frames_s) > AUDIO_TOLERANCE_FRAMES / fps:
        raise PreviewError(f"{path}: audio lasts {audio_s:.3f} s ({len(audio)} samples at {sr} Hz) but the "
                           f"{n} frames at {fps} fps last {frames_s:.3f} s")
    name = _scalar(z, "name", path, str) if "name" in z.files else path.stem
    source = _scalar(z, "source", path, str)
    kind, offset, note = "dataset", 0.0, ""
    sound: np.ndarray | None = audio.astype(np.float32, copy=False)
    mel_out: np.ndarray | None = mel.astype(np.float32, copy=False)
    if source == "osc" and "received" in z.files:  # syncviolin listen
        kind = "listen"
        if "frame" in z.files and np.asarray(z["frame"]).size:  # its audio starts at its first frame
            offset = float(np.asarray(z["frame"]).reshape(-1)[0]) / fps
        if not np.any(sound):  # recorded without --audio: silence stands in for the sound
            sound = mel_out = None
            note = "recorded without --audio"
    return Clip(path=path, audio=sound, sr=sr, fps=fps, mel=mel_out, labels=labels,
                joints=joints.astype(np.float32, copy=False), parents=parents.astype(np.int64),
                performer=_scalar(z, "performer", path, str), source=source,
                name=name, violin=opt["violin"], bow=opt["bow"], instrument_estimated=estimated, kind=kind,
                offset_s=offset, note=note)


def _labels(labels: np.ndarray, path: Path, key: str) -> np.ndarray:
    try:
        labels = L.check_labels(labels)
    except L.LabelError as e:
        raise PreviewError(f"{path}: '{key}': {e}") from e
    if labels.shape[0] == 0:
        raise PreviewError(f"{path}: the file has no frames")
    return labels


def _validate_infer(z, path: Path) -> Clip:
    """An infer file: the engine's codes per head and joints; the sound from ``audio_file`` when there."""
    from models.features import SAMPLE_RATE

    fps = _scalar(z, "fps", path, int)
    first = _array(z, L.HEADS[0], path, (None,), f"{L.HEADS[0]} codes")
    n = first.shape[0]
    heads = [first] + [_array(z, h, path, (n,), f"{h} codes (same T as {L.HEADS[0]})") for h in L.HEADS[1:]]
    labels = _labels(np.stack(heads, axis=1), path, "/".join(L.HEADS))
    joints = _array(z, "joints", path, (n, S.N_JOINTS, 3), "joint positions in metres (same T as the codes)")
    violin, bow = estimate_from_joints(joints)
    offset = 0.0
    if "time" in z.files:  # frame t ends at time[t] s of the file (infer --start: not at (t + 1) / fps)
        t = np.asarray(z["time"], dtype=np.float64).reshape(-1)
        if t.size and np.isfinite(t[0]):
            offset = max(0.0, float(t[0]) - 1.0 / fps)
    audio_file, note = None, "an infer file holds no sound"
    if "audio_file" in z.files:
        named = Path(_scalar(z, "audio_file", path, str))
        if named.is_file():
            audio_file, note = named, ""
        else:
            note = f"its audio {named} is not there"
    return Clip(path=path, audio=None, sr=SAMPLE_RATE, fps=fps, mel=None, labels=labels,
                joints=joints.astype(np.float32, copy=False), parents=np.asarray(S.PARENTS, np.int64),
                performer="", source="syncviolin infer", name=path.stem, violin=violin, bow=bow,
                instrument_estimated=True, kind="infer", audio_file=audio_file, offset_s=offset, note=note)


def _mel_of_file(clip: Clip, audio_file: Path) -> np.ndarray:
    """The log-mel strip of ``clip`` from its audio file, as the engine hears it (mono, model rate), read
    in chunks from ``clip.offset_s`` (memory: the (T, M) result only)."""
    from models.features import FeatureConfig, StreamingLogMel

    from ..sources import FileSource, SourceError

    try:
        src = FileSource(audio_file, paced=False, start=clip.offset_s, duration=clip.duration)
    except SourceError as e:
        raise PreviewError(f"{audio_file}: {e}") from e
    mel = StreamingLogMel(FeatureConfig(fps=clip.fps))
    out = np.empty((clip.n_frames, mel.cfg.n_mels), np.float32)
    k = 0
    try:
        for chunk in src.chunks():
            m = mel.push(chunk.samples)[: clip.n_frames - k]
            out[k : k + len(m)] = m
            k += len(m)
    finally:
        src.close()
    out[k:] = out[:k].min() if k else 0.0  # frames past the file's end: as quiet as the quietest
    return out


# --------------------------------------------------------------------------- frame selection
def default_frame(clip: Clip) -> int:
    """Middle frame of the first run of frames with a bow label up or down (else the middle frame)."""
    bowed = clip.labels[:, 0] != L.NONE["bow"]
    if not bowed.any():
        return clip.n_frames // 2
    first = int(np.argmax(bowed))
    rest = np.flatnonzero(~bowed[first:])
    last = first + int(rest[0]) if rest.size else clip.n_frames  # one past the run
    return (first + last - 1) // 2


def frame_at(clip: Clip, seconds: float) -> int:
    """The frame shown at time ``seconds`` (nearest pose time (t + 1) / fps), clamped to the file.

    Raises :class:`PreviewError` for a time outside [0, T / fps].
    """
    if not 0.0 <= seconds <= clip.duration:
        raise PreviewError(f"{clip.path}: time {seconds} s is outside the file, 0 .. {clip.duration:.3f} s")
    return int(np.clip(round(seconds * clip.fps) - 1, 0, clip.n_frames - 1))


def check_frame(clip: Clip, frame: int) -> int:
    """Return ``frame`` if 0 <= frame < T, else raise :class:`PreviewError`."""
    if not 0 <= frame < clip.n_frames:
        raise PreviewError(f"{clip.path}: frame {frame} is outside the file, 0 .. {clip.n_frames - 1}")
    return int(frame)


def clip_range(clip: Clip, start: float, duration: float) -> tuple[float, float]:
    """Validate a time range and clamp its end to the file: returns (start, end) in seconds."""
    if not duration > 0:
        raise PreviewError(f"duration must be positive seconds, got {duration}")
    if not 0.0 <= start < clip.duration:
        raise PreviewError(f"{clip.path}: start {start} s is outside the file, 0 .. {clip.duration:.3f} s")
    return float(start), float(min(start + duration, clip.duration))


def output_frames(clip: Clip, start: float, end: float, out_fps: float) -> np.ndarray:
    """Data frame shown in each output frame k (presented at start + k / out_fps): (K,) int64."""
    k = max(1, round((end - start) * out_fps))
    tau = start + np.arange(k) / out_fps
    return np.clip(np.round(tau * clip.fps).astype(np.int64) - 1, 0, clip.n_frames - 1)


def strip_window(clip: Clip, t: float, start: float | None = None, end: float | None = None
                 ) -> tuple[float, float]:
    """Time span (s) of the mel/label strip when the cursor is at ``t``.

    A still (no ``start``/``end``): :data:`STRIP_WINDOW_S` centred on ``t``. A clip up to
    :data:`SINGLE_PAGE_MAX_S` long: the clip itself. A longer clip: pages of
    :data:`STRIP_WINDOW_S` that turn when the cursor nears the right edge; a page is a function of
    ``t`` alone, so frames can be drawn in any order. Always inside [0, T / fps].
    """
    total = clip.duration
    width = min(STRIP_WINDOW_S, total)
    if start is None or end is None:
        w0 = t - width / 2
    elif end - start <= SINGLE_PAGE_MAX_S:
        return start, max(end, start + 1.0 / clip.fps)
    else:
        step = width - 2 * PAGE_LEAD_S
        page = int(max(0.0, t - start) // step)
        w0 = start + page * step - PAGE_LEAD_S
    w0 = float(np.clip(w0, 0.0, total - width))
    return w0, w0 + width
