"""The streaming model, stepped frame by frame in onnxruntime (DESIGN.md §7).

:class:`Stepper` loads a step-graph model file, checks its metadata against
the engine's feature settings, skeleton and label layout (a mismatch is an
:class:`~realtime.errors.EngineError` at load, never wrong joints later),
and owns the recurrent and convolution-context states: each :meth:`Stepper.step`
feeds the new log-mel frames with the states of the previous call and keeps
the new ones. :meth:`Stepper.reset` starts a new stream (zero states).

A one-frame call (the live case) runs through onnxruntime's I/O binding:
the mel frame, the fingering row, the outputs and two sets of state buffers
are bound once, and each call reads one set and writes the other (then they
swap), so a step allocates nothing and skips the per-call feed checks. Calls of several frames
take the plain ``run`` path with the same states; the two give the same
numbers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import FeatureConfig
from models.modelfile import FINGERING_DIM, ModelFileError, ModelInfo, check_compatible, parse_metadata

from .errors import EngineError

IN_STATE, OUT_STATE = "in_state_", "out_state_"


def out_state(name: str) -> str:
    """The output that carries input state ``name`` (``in_state_X`` → ``out_state_X``)."""
    return OUT_STATE + name[len(IN_STATE):]


HEAD_WIDTH = max(L.N_CLASSES.values())  # the widest head (position, 13 classes)


def side_by_side(posteriors: dict[str, np.ndarray]) -> np.ndarray:
    """Posteriors per head (n, C) → (n, 4, HEAD_WIDTH) float32, heads in §4 order, padded with -1."""
    n = len(posteriors[L.HEADS[0]])
    heads = np.full((n, len(L.HEADS), HEAD_WIDTH), -1.0, np.float32)
    for j, h in enumerate(L.HEADS):
        heads[:, j, : L.N_CLASSES[h]] = posteriors[h]
    return heads


def head_views(heads: np.ndarray) -> dict[str, np.ndarray]:
    """Each head's posteriors as views of side-by-side ``heads`` (..., 4, HEAD_WIDTH) → (..., C) by name."""
    return {h: heads[..., j, : L.N_CLASSES[h]] for j, h in enumerate(L.HEADS)}


class StepOutput:
    """One call's answers, n frames: posteriors per head (n, C) and joints (n, 75, 3) m, native frame.

    ``heads`` holds the four heads' posteriors side by side, (n, 4, HEAD_WIDTH)
    padded with -1 (a posterior is never below 0), so that the codes and the
    confidences of all heads are one reduction each; ``posteriors`` are views
    of it.
    """

    def __init__(self, posteriors: dict[str, np.ndarray] | None, joints: np.ndarray,
                 heads: np.ndarray | None = None) -> None:
        if heads is None:
            if posteriors is None:
                raise ValueError("expected posteriors per head or their side-by-side array")
            heads = side_by_side(posteriors)
        self.heads = heads
        self.joints = joints
        self._posteriors = posteriors

    @property
    def posteriors(self) -> dict[str, np.ndarray]:
        if self._posteriors is None:
            self._posteriors = head_views(self.heads)
        return self._posteriors

    def __len__(self) -> int:
        return len(self.joints)

    def codes(self) -> np.ndarray:
        """(n, 4) int8 class codes (argmax per head, DESIGN.md §4)."""
        return self.heads.argmax(-1).astype(np.int8)

    def confidence(self) -> np.ndarray:
        """(n, 4) float32: each head's top posterior."""
        return self.heads.max(-1)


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
                              "`python -m offline_train.training.export`)")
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
        self._out_names = list(L.HEADS) + ["joints"] + [out_state(n) for n in self._states]
        self._bind_one_frame()
        self.reset()

    def _bind_one_frame(self) -> None:
        """Buffers and two I/O bindings for one-frame steps: binding ``a`` reads state set ``a`` and
        writes set ``1 - a``; the mel frame and the head/joint outputs are shared."""
        m = self.info.features.n_mels
        self._mel1 = np.zeros((1, 1, m), np.float32)
        self._fing1 = np.zeros((1, 1, FINGERING_DIM), np.float32)
        self._sets = [{n: np.zeros(shape, np.float32) for n, shape in self._states.items()} for _ in range(2)]
        self._heads1 = np.full((1, len(L.HEADS), HEAD_WIDTH), -1.0, np.float32)  # heads written in place
        self._joints1 = np.zeros((1, S.N_JOINTS, 3), np.float32)
        outs = {h: (self._heads1[0, j, : L.N_CLASSES[h]], [1, 1, L.N_CLASSES[h]])
                for j, h in enumerate(L.HEADS)}
        outs["joints"] = (self._joints1, [1, 1, S.N_JOINTS, 3])

        def bind(io, name: str, arr: np.ndarray, output: bool, shape: list[int] | None = None) -> None:
            (io.bind_output if output else io.bind_input)(name, "cpu", 0, np.float32,
                                                           shape or list(arr.shape), arr.ctypes.data)

        self._bindings = []
        for a in range(2):
            io = self.session.io_binding()
            bind(io, "mel", self._mel1, False)
            bind(io, "fingering", self._fing1, False)
            for n in self._states:
                bind(io, n, self._sets[a][n], False)
                bind(io, out_state(n), self._sets[1 - a][n], True)
            for name, (arr, shape) in outs.items():
                bind(io, name, arr, True, shape)
            self._bindings.append(io)
        self._cur = 0  # the state set the next step reads

    # ------------------------------------------------------------ contract
    def _check_graph(self) -> None:
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = {o.name for o in self.session.get_outputs()}
        want_out = set(L.HEADS) | {"joints"}
        if "mel" not in ins or not want_out <= outs:
            raise EngineError(f"{self.path}: inputs {sorted(ins)}, outputs {sorted(outs)}; expected input "
                              f"'mel' and outputs {sorted(want_out)} (DESIGN.md §7)")
        out_shapes = {o.name: o.shape for o in self.session.get_outputs()}
        want_shape = {h: [L.N_CLASSES[h]] for h in L.HEADS} | {"joints": [S.N_JOINTS, 3]}
        for name, tail in want_shape.items():
            shape = out_shapes[name]  # symbolic where onnxruntime could not infer a size: checked per call
            known = [(d, t) for d, t in zip(shape[2:], tail, strict=False) if isinstance(d, int)]
            if len(shape) != 2 + len(tail) or any(d != t for d, t in known):
                raise EngineError(f"{self.path}: output {name} has shape {shape}, expected [1, n, "
                                  f"{', '.join(map(str, tail))}] (DESIGN.md §4, §7)")
        mel_shape = ins["mel"].shape
        if len(mel_shape) != 3 or mel_shape[2] != self.info.features.n_mels:
            raise EngineError(f"{self.path}: input mel has shape {mel_shape}, expected [1, n, "
                              f"{self.info.features.n_mels}]")
        fing = ins.get("fingering")
        if fing is None or len(fing.shape) != 3 or fing.shape[2] != FINGERING_DIM:
            shape = None if fing is None else fing.shape
            raise EngineError(f"{self.path}: input fingering has shape {shape}, "
                              f"expected [1, n, {FINGERING_DIM}] (DESIGN.md §7)")
        self._states: dict[str, tuple[int, ...]] = {}
        for name, i in ins.items():
            if name in ("mel", "fingering"):
                continue
            if not name.startswith(IN_STATE) or out_state(name) not in outs:
                raise EngineError(f"{self.path}: input {name!r} is neither 'mel', 'fingering' nor an "
                                  "in_state_X with a matching out_state_X output")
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
        for arr in self._sets[self._cur].values():
            arr.fill(0.0)
        self.frames_in = 0

    @property
    def state(self) -> dict[str, np.ndarray]:
        """The states the next step reads, by input name (the stepper's own buffers: do not keep them)."""
        return self._sets[self._cur]

    def step(self, mel: np.ndarray, fingering: np.ndarray) -> StepOutput:
        """Feed (n, n_mels) raw log-mel frames (n ≥ 1) and the (n, 24) fingering the motion network plays
        for the frames the outputs describe (:func:`models.modelfile.fingering_of`) → the n frames'
        outputs; the states move on."""
        x = np.asarray(mel, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.info.features.n_mels or not len(x):
            raise ValueError(f"expected mel frames (n >= 1, {self.info.features.n_mels}), got {x.shape}")
        g = np.asarray(fingering, dtype=np.float32)
        if g.shape != (len(x), FINGERING_DIM):
            raise ValueError(f"expected fingering rows ({len(x)}, {FINGERING_DIM}), got {g.shape}")
        cur, nxt = self._sets[self._cur], self._sets[1 - self._cur]
        if len(x) == 1:
            joints, heads = self.step_frame(x[0], g)
            return StepOutput(None, joints[None], heads[None])
        else:
            res = self.session.run(self._out_names, {"mel": x[None], "fingering": g[None], **cur})
            n_heads = len(L.HEADS)
            for arr, new in zip(nxt.values(), res[n_heads + 1:], strict=True):
                arr[...] = new
            joints = res[n_heads][0]
            if joints.shape[1:] != (S.N_JOINTS, 3):
                raise EngineError(f"{self.path}: joints output has shape {joints.shape}, expected (n, 75, 3)")
            result = StepOutput({h: r[0] for h, r in zip(L.HEADS, res[:n_heads], strict=True)}, joints)
        self._cur = 1 - self._cur
        self.frames_in += len(x)
        return result

    def step_frame(self, mel: np.ndarray, fingering: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` of one frame, for the engine's loop: ``mel`` (n_mels,) and ``fingering`` (1, 24) as
        the engine makes them (float32; not checked again) → the frame's joints (75, 3) and its heads
        (4, HEAD_WIDTH) side by side (:class:`StepOutput`), both copies."""
        self._mel1[0, 0] = mel
        self._fing1[0] = fingering
        self._run_bound()
        return self._joints1[0].copy(), self._heads1[0].copy()

    def _run_bound(self) -> None:
        """One frame through the bound buffers; the states move on."""
        try:
            self.session.run_with_iobinding(self._bindings[self._cur])
        except Exception as e:  # a graph whose output sizes were not known at load
            raise EngineError(f"{self.path}: one-frame step failed ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200]}); expected outputs [1, n, C] per head "
                              "and joints [1, n, 75, 3] (DESIGN.md §7)") from e
        self._cur = 1 - self._cur
        self.frames_in += 1
