"""The streaming model, stepped frame by frame in onnxruntime (DESIGN.md §7).

:class:`Stepper` loads a step-graph model file, checks its metadata against
the engine's feature settings, skeleton and label layout (a mismatch is an
:class:`~realtime.errors.EngineError` at load, never wrong joints later),
and owns the recurrent and convolution-context states: each :meth:`Stepper.step`
feeds the new log-mel frames with the states of the previous call and keeps
the new ones. :meth:`Stepper.reset` starts a new stream (zero states).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import FeatureConfig
from models.modelfile import ModelFileError, ModelInfo, check_compatible, parse_metadata

from .errors import EngineError

IN_STATE, OUT_STATE = "in_state_", "out_state_"


@dataclass
class StepOutput:
    """One call's answers, n frames: posteriors per head (n, C) and joints (n, 75, 3) m, native frame."""

    posteriors: dict[str, np.ndarray]
    joints: np.ndarray

    def __len__(self) -> int:
        return len(self.joints)

    def codes(self) -> np.ndarray:
        """(n, 4) int8 class codes (argmax per head, DESIGN.md §4)."""
        return np.stack([self.posteriors[h].argmax(-1) for h in L.HEADS], -1).astype(np.int8)

    def confidence(self) -> np.ndarray:
        """(n, 4) float32: each head's top posterior."""
        return np.stack([self.posteriors[h].max(-1) for h in L.HEADS], -1).astype(np.float32)


class Stepper:
    """An onnxruntime session of a streaming model file with its states.

    ``threads``: onnxruntime intra-op threads (1 by default: one core per
    stream leaves the others for audio, sending and further streams).
    ``features``: the engine's feature settings the model must match (default:
    the contract's at the model's fps).
    """

    def __init__(self, path: str | Path, *, threads: int = 1, features: FeatureConfig | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise EngineError(f"model file {path} does not exist (expected a .onnx file from "
                              "`python -m offline_train.export`)")
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own pybind exception types
            raise EngineError(f"{path}: not a loadable ONNX model ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200]})") from e
        self.path = path
        try:
            self.info: ModelInfo = parse_metadata(self.session.get_modelmeta().custom_metadata_map, str(path))
            check_compatible(self.info, features, str(path))
        except ModelFileError as e:
            raise EngineError(str(e)) from e
        self._check_graph()
        self._out_names = list(L.HEADS) + ["joints"] + [OUT_STATE + n[len(IN_STATE):] for n in self._states]
        self.reset()

    # ------------------------------------------------------------ contract
    def _check_graph(self) -> None:
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = {o.name for o in self.session.get_outputs()}
        want_out = set(L.HEADS) | {"joints"}
        if "mel" not in ins or not want_out <= outs:
            raise EngineError(f"{self.path}: inputs {sorted(ins)}, outputs {sorted(outs)}; expected input "
                              f"'mel' and outputs {sorted(want_out)} (DESIGN.md §7)")
        mel_shape = ins["mel"].shape
        if len(mel_shape) != 3 or mel_shape[2] != self.info.features.n_mels:
            raise EngineError(f"{self.path}: input mel has shape {mel_shape}, expected [1, n, "
                              f"{self.info.features.n_mels}]")
        self._states: dict[str, tuple[int, ...]] = {}
        for name, i in ins.items():
            if name == "mel":
                continue
            if not name.startswith(IN_STATE) or OUT_STATE + name[len(IN_STATE):] not in outs:
                raise EngineError(f"{self.path}: input {name!r} is neither 'mel' nor an in_state_X with a "
                                  "matching out_state_X output")
            if not all(isinstance(d, int) for d in i.shape):
                raise EngineError(f"{self.path}: state {name} has a dynamic shape {i.shape}; "
                                  "states must have fixed shapes")
            self._states[name] = tuple(i.shape)

    # ------------------------------------------------------------ streaming
    @property
    def fps(self) -> int:
        return self.info.fps

    @property
    def lookahead(self) -> int:
        return self.info.lookahead

    def reset(self) -> None:
        """Zero every state: the next step starts a new stream."""
        self.state = {n: np.zeros(s, np.float32) for n, s in self._states.items()}
        self.frames_in = 0

    def step(self, mel: np.ndarray) -> StepOutput:
        """Feed (n, n_mels) raw log-mel frames (n ≥ 1) → the n frames' outputs; the states move on."""
        x = np.asarray(mel, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.info.features.n_mels or not len(x):
            raise ValueError(f"expected mel frames (n >= 1, {self.info.features.n_mels}), got {x.shape}")
        feed = {"mel": x[None], **self.state}
        res = self.session.run(self._out_names, feed)  # heads, joints, then the states in input order
        n_heads = len(L.HEADS)
        self.state = dict(zip(self.state, res[n_heads + 1:], strict=True))
        self.frames_in += len(x)
        joints = res[n_heads][0]
        if joints.shape[1:] != (S.N_JOINTS, 3):
            raise EngineError(f"{self.path}: joints output has shape {joints.shape}, expected (n, 75, 3)")
        return StepOutput({h: r[0] for h, r in zip(L.HEADS, res[:n_heads], strict=True)}, joints)
