"""What a streaming model file says about itself (DESIGN.md §7), numpy only.

:mod:`models.export` writes these ``metadata_props``; the engine reads them
with :func:`parse_metadata` and refuses a file that does not fit its feature
settings, skeleton or label layout (:func:`check_compatible`). Keeping both
sides on the keys below is what makes a mismatched model a clear error at
load instead of wrong joints on stage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from . import labels as L
from . import skeleton as S
from .features import FeatureConfig

FORMAT_VERSION = "2"  # 2: the ``fingering`` input (the motion network plays the decoded fingering)
REQUIRED_KEYS = ("format_version", "sample_rate", "fps", "n_fft", "mel", "lookahead_frames", "normalisation",
                 "skeleton_id", "label_layout", "fingering_input")
# the step graph's ``fingering`` input: these heads' classes side by side (string 5, finger 6, position 13)
FINGERING_HEADS = ("string", "finger", "position")
FINGERING_DIM = sum(L.N_CLASSES[h] for h in FINGERING_HEADS)  # 24
UPGRADE_HINT = "upgrade it with `python -m offline_train.training.export --upgrade FILE --out NEW.onnx`"


class ModelFileError(ValueError):
    """Metadata that is missing, malformed or does not match what the reader expects."""


@dataclass(frozen=True)
class ModelInfo:
    format_version: str
    features: FeatureConfig
    lookahead: int
    skeleton_id: str
    heads: tuple[str, ...]
    classes: dict[str, tuple[str, ...]]
    body_height_m: float
    training_data: str
    raw: dict[str, str]

    @property
    def fps(self) -> int:
        return self.features.fps

    @property
    def sample_rate(self) -> int:
        return self.features.sample_rate

    @property
    def weights(self) -> str:
        """``float32``, or ``int8`` for a file quantized by ``offline_train.training.export --int8``."""
        return self.raw.get("weights", "float32")


def label_layout() -> dict:
    return {"heads": list(L.HEADS), "classes": {h: list(c) for h, c in L.CLASSES.items()}}


def fingering_layout() -> dict:
    return {"name": "fingering", "heads": list(FINGERING_HEADS), "dims": FINGERING_DIM}


def fingering_of(posteriors) -> np.ndarray:
    """Posteriors or one-hots per head (..., C), by head name → the step graph's ``fingering`` (..., 24)."""
    return np.concatenate([np.asarray(posteriors[h], dtype=np.float32) for h in FINGERING_HEADS], -1)


def parse_metadata(props: dict[str, str], what: str = "model file") -> ModelInfo:
    """``metadata_props`` (a dict) → :class:`ModelInfo`; :class:`ModelFileError` names any problem."""
    if props.get("format_version") == "1":
        raise ModelFileError(f"{what}: model format version '1' has no 'fingering_input' (the step graph's "
                             "input for the fingering the engine decodes from the heard pitch, DESIGN.md §7, "
                             f"§8b); this engine reads version {FORMAT_VERSION!r}: {UPGRADE_HINT}")
    missing = [k for k in REQUIRED_KEYS if k not in props]
    if missing:
        raise ModelFileError(f"{what}: metadata lacks {missing}; expected a streaming model exported by "
                             "`python -m offline_train.training.export` (DESIGN.md §7)")
    if props["format_version"] != FORMAT_VERSION:
        raise ModelFileError(f"{what}: model format version {props['format_version']!r}; this engine reads "
                             f"version {FORMAT_VERSION!r}")
    try:
        mel = json.loads(props["mel"])
        layout = json.loads(props["label_layout"])
        feat = FeatureConfig.from_dict(mel)
        for key in ("sample_rate", "fps", "n_fft"):
            if int(props[key]) != getattr(feat, key):
                raise ModelFileError(f"{what}: metadata {key}={props[key]} disagrees with its mel settings")
        info = ModelInfo(
            format_version=props["format_version"], features=feat, lookahead=int(props["lookahead_frames"]),
            skeleton_id=props["skeleton_id"], heads=tuple(layout["heads"]),
            classes={h: tuple(c) for h, c in layout["classes"].items()},
            body_height_m=float(props.get("body_height_m", S.REFERENCE_HEIGHT_M)),
            training_data=props.get("training_data", ""), raw=dict(props))
    except (ValueError, KeyError, TypeError) as e:
        if isinstance(e, ModelFileError):
            raise
        raise ModelFileError(f"{what}: malformed metadata ({type(e).__name__}: {e})") from e
    if info.lookahead < 0:
        raise ModelFileError(f"{what}: negative look-ahead {info.lookahead}")
    return info


def check_compatible(info: ModelInfo, features: FeatureConfig | None = None,
                     what: str = "model file") -> None:
    """Refuse a model whose features, skeleton or labels differ from what this code streams and sends."""
    want = features or FeatureConfig(fps=info.fps)
    if info.features != want:
        diff = {k: (v, getattr(want, k)) for k, v in info.features.to_dict().items() if getattr(want, k) != v}
        raise ModelFileError(f"{what}: feature settings differ from the engine's (model, engine): {diff}")
    if info.skeleton_id != S.SKELETON_ID:
        raise ModelFileError(f"{what}: skeleton {info.skeleton_id!r}, the engine sends {S.SKELETON_ID!r}")
    try:
        fing = json.loads(info.raw["fingering_input"])
    except (ValueError, KeyError) as e:
        raise ModelFileError(f"{what}: malformed 'fingering_input' metadata ({e})") from e
    if fing != fingering_layout():
        raise ModelFileError(f"{what}: fingering input {fing} differs from the engine's {fingering_layout()}")
    layout = label_layout()
    classes = {h: list(c) for h, c in info.classes.items()}
    if list(info.heads) != layout["heads"] or classes != layout["classes"]:
        raise ModelFileError(f"{what}: label layout {info.heads}/{info.classes} differs from DESIGN.md §4 "
                             f"({layout})")
