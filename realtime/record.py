"""A sink that keeps every answered frame and writes the ``infer`` npz (issue contract).

Keys: ``fps``; ``time`` (T,) s of each frame's last sample (media time);
``frame`` (T,) frame numbers; ``joints`` (T, 75, 3) float32 m, native frame;
``bow``, ``string``, ``finger``, ``position`` (T,) int8 codes (DESIGN.md §4);
``post_<head>`` (T, C) float32 posteriors; ``onset`` (T,) bool; ``held`` (T, 4) int8 the held codes
that the bow and string events follow (:mod:`realtime.events`; -1 before the first); ``pitch_hz`` (T,)
the heard f0 (0: unvoiced) and ``pitch_confidence`` (T,) (:mod:`realtime.pitch`); ``joint_names``;
``audio_file`` () str, the absolute path of the audio the engine heard (where ``save`` is given it: the
preview and ``syncviolin render`` take the take's sound from it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S

from .engine import Frame


class Recorder:
    """Collects frames (a sink); :meth:`save` writes them atomically."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []

    def __call__(self, frame: Frame) -> None:
        self.frames.append(frame)

    def arrays(self, fps: int, audio_file: str | Path | None = None) -> dict[str, Any]:
        fr = self.frames
        out: dict[str, Any] = {
            "fps": np.int64(fps),
            "time": np.array([f.time_s for f in fr], np.float64),
            "frame": np.array([f.index for f in fr], np.int64),
            "joints": np.array([f.joints for f in fr], np.float32).reshape(len(fr), S.N_JOINTS, 3),
            "onset": np.array([f.onset for f in fr], bool),
            "held": np.array([f.held if f.held is not None else f.codes for f in fr],
                             np.int8).reshape(len(fr), len(L.HEADS)),
            "pitch_hz": np.array([f.pitch_hz for f in fr], np.float32),
            "pitch_confidence": np.array([f.pitch_confidence for f in fr], np.float32),
            "joint_names": np.array(S.NAMES),
        }
        codes = np.array([f.codes for f in fr], np.int8).reshape(len(fr), len(L.HEADS))
        for h, head in enumerate(L.HEADS):
            out[head] = codes[:, h]
            out[f"post_{head}"] = np.array([f.posteriors[head] for f in fr], np.float32).reshape(
                len(fr), len(L.CLASSES[head]))
        if audio_file is not None:
            out["audio_file"] = np.str_(str(Path(audio_file).resolve()))
        return out

    def save(self, path: str | Path, fps: int, audio_file: str | Path | None = None) -> Path:
        return save_npz(path, self.arrays(fps, audio_file))


def save_npz(path: str | Path, arrays: dict[str, Any]) -> Path:
    """Write a compressed npz atomically (a reader never sees half a file); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path
