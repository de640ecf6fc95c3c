"""A sink that keeps every answered frame and writes the ``infer`` npz (issue contract).

Keys: ``fps``; ``time`` (T,) s of each frame's last sample (media time);
``frame`` (T,) frame numbers; ``joints`` (T, 75, 3) float32 m, native frame;
``bow``, ``string``, ``finger``, ``position`` (T,) int8 codes (DESIGN.md §4);
``post_<head>`` (T, C) float32 posteriors; ``onset`` (T,) bool; ``held`` (T, 4) int8 the held codes
that the bow and string events follow (:mod:`realtime.events`; -1 before the first); ``pitch_hz`` (T,)
the heard f0 (0: unvoiced) and ``pitch_confidence`` (T,) (:mod:`realtime.pitch`); ``joint_names``;
``audio_file`` () str, the absolute path of the audio the engine heard (where :meth:`Recorder.arrays` is
given it: the preview and ``syncviolin render`` take the take's sound from it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S

from .engine import Frame
from .stepper import HEAD_WIDTH, head_views

BLOCK_FRAMES = 4096  # the recorder's storage grows by this many frames at a time


class Recorder:
    """Collects frames (a sink) into compact blocks of arrays (about 1.2 KB a frame, whatever the take's
    length: no frame objects kept); :meth:`arrays` joins them (:func:`save_npz` writes them atomically)."""

    def __init__(self) -> None:
        self._blocks: list[dict[str, np.ndarray]] = []
        self.n_frames = 0

    def __len__(self) -> int:
        return self.n_frames

    @staticmethod
    def _new_block(n: int | None = None) -> dict[str, np.ndarray]:
        n, heads = BLOCK_FRAMES if n is None else n, (len(L.HEADS), HEAD_WIDTH)
        return {"time": np.zeros(n, np.float64), "frame": np.zeros(n, np.int64),
                "joints": np.zeros((n, S.N_JOINTS, 3), np.float32), "onset": np.zeros(n, bool),
                "held": np.zeros((n, len(L.HEADS)), np.int8), "codes": np.zeros((n, len(L.HEADS)), np.int8),
                "pitch_hz": np.zeros(n, np.float32), "pitch_confidence": np.zeros(n, np.float32),
                "heads": np.zeros((n, *heads), np.float32)}

    def __call__(self, frame: Frame) -> None:
        i = self.n_frames % BLOCK_FRAMES
        if i == 0:
            self._blocks.append(self._new_block())
        b = self._blocks[-1]
        b["time"][i], b["frame"][i], b["onset"][i] = frame.time_s, frame.index, frame.onset
        b["joints"][i] = np.reshape(frame.joints, (S.N_JOINTS, 3))
        b["codes"][i] = frame.codes
        b["held"][i] = frame.held if frame.held is not None else frame.codes
        b["pitch_hz"][i], b["pitch_confidence"][i] = frame.pitch_hz, frame.pitch_confidence
        b["heads"][i] = frame.heads
        self.n_frames += 1

    def _joined(self, key: str) -> np.ndarray:
        blocks = self._blocks or [self._new_block(0)]
        return np.concatenate([b[key] for b in blocks])[: self.n_frames]

    def arrays(self, fps: int, audio_file: str | Path | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "fps": np.int64(fps),
            "time": self._joined("time"),
            "frame": self._joined("frame"),
            "joints": self._joined("joints"),
            "onset": self._joined("onset"),
            "held": self._joined("held"),
            "pitch_hz": self._joined("pitch_hz"),
            "pitch_confidence": self._joined("pitch_confidence"),
            "joint_names": np.array(S.NAMES),
        }
        codes = self._joined("codes")
        heads = self._joined("heads")
        for h, head in enumerate(L.HEADS):
            out[head] = codes[:, h].copy()
            out[f"post_{head}"] = np.ascontiguousarray(head_views(heads)[head])
        if audio_file is not None:
            out["audio_file"] = np.str_(str(Path(audio_file).resolve()))
        return out


def save_npz(path: str | Path, arrays: dict[str, Any]) -> Path:
    """Write a compressed npz atomically (a reader never sees half a file); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    return path
