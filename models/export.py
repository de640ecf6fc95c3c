"""The streaming step graph (DESIGN.md §7) and its ONNX export (torch).

:class:`StreamingStack` runs the causal bowing/fingering network and the
motion network over ``n ≥ 1`` new frames, with every piece of context as an
explicit state: the last ``k - 1`` input frames of each causal time
convolution and each LSTM's ``h`` and ``c``. Zeros are the initial states.
With look-ahead k, the bowing/fingering network answers for frame ``t - k``
at step ``t`` and the motion network reads those posteriors beside the
newest mel frame, so the joints of a step describe frame ``t - k`` too.
Normalisation (per-bin mel mean/std) is inside the graph: the engine feeds
raw log-mel from :mod:`models.features`.

Contract of the exported file: inputs ``mel`` float32 [1, n, 128], ``fingering``
float32 [1, n, 24] and ``in_state_*``; outputs ``bow``, ``string``, ``finger``,
``position`` (posteriors [1, n, C]), ``joints`` [1, n, 75, 3] (metres, native
frame) and ``out_state_X`` for every ``in_state_X``. With look-ahead k, the
outputs of a call describe the frames ``k`` frames before the newest input
frames, and so do the rows of ``fingering``.

``fingering`` is what the motion network plays: string, finger and position
side by side (:data:`models.modelfile.FINGERING_HEADS`, 5 + 6 + 13), one-hot or soft, for the
frames the outputs describe. The engine decodes it from the heard pitch and the
network's own posteriors (:mod:`realtime.fingering`, DESIGN.md §8b), so the
left hand goes where the note is; the bow's posteriors go to the motion
network as they come out of the bowing/fingering network. Fed the network's
own string/finger/position posteriors, the step graph is the offline causal
model exactly (:meth:`StreamingStack.offline`).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import torch
from torch import nn

from . import labels as L
from . import skeleton as S
from .features import FeatureConfig
from .modelfile import FINGERING_DIM, FINGERING_HEADS, FORMAT_VERSION, fingering_layout, label_layout
from .networks import CRNN, BowingFingeringNet, MotionNet, NetConfig

OPSET = 17
assert FINGERING_HEADS == L.HEADS[1:] and FINGERING_DIM == L.ONEHOT_DIM - L.N_CLASSES["bow"]


class StreamingStack(nn.Module):
    """Step graph: (mel [1, n, M], *states) → (4 posteriors, joints, *new states)."""

    def __init__(self, bf: BowingFingeringNet, motion: MotionNet, mel_mean: np.ndarray, mel_std: np.ndarray):
        super().__init__()
        if bf.cfg.bidirectional or motion.cfg.bidirectional:
            raise ValueError("only the causal form streams; the bidirectional form needs the whole piece")
        self.bf, self.motion, self.cfg = bf.eval(), motion.eval(), bf.cfg
        self.register_buffer("mel_mean", torch.as_tensor(mel_mean, dtype=torch.float32))
        self.register_buffer("mel_std", torch.as_tensor(mel_std, dtype=torch.float32))
        self.eval()  # the step graph is inference only (BatchNorm running stats, no dropout)
        self.specs = self._state_specs()
        w, b = self._fused_joint_layer()
        self.register_buffer("joint_w", w)
        self.register_buffer("joint_b", b)
        if self.cfg.shared_trunk:
            names = ("head_w1", "head_b1", "head_w2", "head_b2")
            for name, t in zip(names, self._fused_heads(), strict=True):
                self.register_buffer(name, t)

    @torch.no_grad()
    def _fused_heads(self) -> tuple[torch.Tensor, ...]:
        """The four heads on a shared trunk as two matrices: first layers side by side, second
        layers block-diagonal (exact). Returns W1 (H, ΣF), b1, W2 (ΣF, 27), b2."""
        heads = [self.bf.heads[h].net for h in L.HEADS]
        w1 = torch.cat([hd[0].weight for hd in heads]).T
        b1 = torch.cat([hd[0].bias for hd in heads])
        w2 = torch.block_diag(*[hd[2].weight for hd in heads]).T
        b2 = torch.cat([hd[2].bias for hd in heads])
        return w1.contiguous(), b1, w2.contiguous(), b2

    @torch.no_grad()
    def _fused_joint_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The branch output layers and :meth:`MotionNet.assemble` as one affine map.

        Both are affine (the roots' positions are sums of earlier outputs), so
        joints = concat(branch LSTM outputs) @ W + b exactly; probing with the
        zero vector and the unit vectors reads W (D, 225) and b (225,) off the
        torch model. In the step graph this replaces ~170 small gather/stack
        nodes with one MatMul (about half the step time).
        """
        m = self.motion
        sizes: list[int] = [int(m.lstms[n].hidden_size) for n in m.branch_names]
        d = sum(sizes)
        probe = torch.cat([torch.zeros(1, d), torch.eye(d)])[None]  # (1, 1 + D, D)
        parts, o = {}, 0
        for name, h in zip(m.branch_names, sizes, strict=True):
            parts[name] = m.outs[name](probe[..., o:o + h])
            o += h
        out = m.assemble(parts).reshape(1 + d, -1).double()  # (1 + D, 225)
        b = out[0]
        return (out[1:] - b).float(), b.float()

    # ------------------------------------------------------------------ states
    def _state_specs(self) -> list[tuple[str, tuple[int, ...]]]:
        specs: list[tuple[str, tuple[int, ...]]] = []
        for ti, trunk in enumerate(self.bf.trunks):
            f = self.cfg.n_mels
            c_in = 1
            for bi, block in enumerate(trunk.blocks):
                if block.conv.context:
                    specs.append((f"bf{ti}_conv{bi}", (1, c_in, block.conv.context, f)))
                c_in = block.conv.conv.out_channels
                f //= block.pool.kernel_size[1]
            lstm = trunk.lstm
            specs += [(f"bf{ti}_h", (lstm.num_layers, 1, lstm.hidden_size)),
                      (f"bf{ti}_c", (lstm.num_layers, 1, lstm.hidden_size))]
        for name in self.motion.branch_names:
            lstm = self.motion.lstms[name]
            specs += [(f"motion_{name}_h", (lstm.num_layers, 1, lstm.hidden_size)),
                      (f"motion_{name}_c", (lstm.num_layers, 1, lstm.hidden_size))]
        return specs

    def initial_states(self) -> list[torch.Tensor]:
        return [torch.zeros(shape) for _, shape in self.specs]

    # ------------------------------------------------------------------ step
    def _trunk_step(self, trunk: CRNN, x: torch.Tensor, st: dict, ti: int, new: dict) -> torch.Tensor:
        h = x.unsqueeze(1)  # (1, 1, n, M)
        for bi, block in enumerate(trunk.blocks):
            if block.conv.context:
                key = f"bf{ti}_conv{bi}"
                h = torch.cat([st[key], h], dim=2)  # (1, C, ctx + n, F)
                new[key] = h[:, :, -block.conv.context :]
            h = block.act(block.pool(block.bn(block.conv.conv(h))))  # (1, C', n, F')
        # C'·F' from the configuration, not from h.shape: a constant shape is one Reshape in the graph, where
        # a traced h.shape would be ten nodes computing it on every step
        width = trunk.lstm.input_size
        feats = h.permute(0, 2, 1, 3).reshape(1, -1, width)
        y, (hh, cc) = trunk.lstm(feats, (st[f"bf{ti}_h"], st[f"bf{ti}_c"]))
        new[f"bf{ti}_h"], new[f"bf{ti}_c"] = hh, cc
        return y  # (1, n, H)

    def forward(self, mel: torch.Tensor, fingering: torch.Tensor, *states: torch.Tensor):
        st = {name: s for (name, _), s in zip(self.specs, states, strict=True)}
        new: dict[str, torch.Tensor] = {}
        x = (mel - self.mel_mean) / self.mel_std  # (1, n, M)
        if self.cfg.shared_trunk:
            y = self._trunk_step(self.bf.trunks[0], x, st, 0, new)
            z = nn.functional.leaky_relu(y @ self.head_w1 + self.head_b1, 0.01) @ self.head_w2 + self.head_b2
            logits = dict(zip(L.HEADS, torch.split(z, [L.N_CLASSES[h] for h in L.HEADS], -1), strict=True))
        else:
            logits = {h: self.bf.heads[h](self._trunk_step(self.bf.trunks[i], x, st, i, new))
                      for i, h in enumerate(L.HEADS)}
        post = {h: torch.softmax(logits[h], dim=-1) for h in L.HEADS}  # (1, n, C) each
        m = self.motion
        # the bow's posteriors and the fingering to play: the 27-dim layout of §4 (FINGERING_HEADS follow bow)
        emb = torch.cat([m.emb_onehot(torch.cat([post["bow"], fingering], -1)), m.emb_mel(x)], -1)
        ys = []
        for name in m.branch_names:
            yb, (hh, cc) = m.lstms[name](emb, (st[f"motion_{name}_h"], st[f"motion_{name}_c"]))
            new[f"motion_{name}_h"], new[f"motion_{name}_c"] = hh, cc
            ys.append(yb)
        y = torch.cat(ys, -1)
        joints = (y @ self.joint_w + self.joint_b).reshape(1, -1, S.N_JOINTS, 3)
        return (*[post[h] for h in L.HEADS], joints, *[new[name] for name, _ in self.specs])

    @torch.no_grad()
    def offline(self, mel: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The whole-sequence causal model on raw log-mel (1, T, M): what streaming must reproduce.

        Row t of every output describes frame ``t - lookahead``, as in streaming.
        """
        self.eval()
        x = (mel - self.mel_mean) / self.mel_std
        logits = self.bf(x)
        post = {h: torch.softmax(logits[h], -1) for h in L.HEADS}
        joints = self.motion(torch.cat([post[h] for h in L.HEADS], -1), x)
        return post, joints


def metadata(cfg: NetConfig, feat: FeatureConfig, mel_mean, mel_std, training_data: str,
             extra: dict | None = None) -> dict[str, str]:
    """The model file's metadata_props (all values strings; JSON where structured)."""
    md = {
        "format_version": FORMAT_VERSION,
        "sample_rate": str(feat.sample_rate),
        "fps": str(feat.fps),
        "n_fft": str(feat.n_fft),
        "hop": str(feat.hop),
        "mel": json.dumps(feat.to_dict()),
        "lookahead_frames": str(cfg.lookahead),
        "normalisation": json.dumps({"mel_mean": np.asarray(mel_mean).tolist(),
                                     "mel_std": np.asarray(mel_std).tolist(), "applied": "in-graph"}),
        "skeleton_id": S.SKELETON_ID,
        "body_height_m": str(S.REFERENCE_HEIGHT_M),  # joints are for a player this tall; scale for another
        "joint_names": json.dumps(list(S.NAMES)),
        "parents": json.dumps(S.PARENTS.tolist()),
        "label_layout": json.dumps(label_layout()),
        "fingering_input": json.dumps(fingering_layout()),
        "net_config": json.dumps(cfg.to_dict()),
        "training_data": training_data,
        "weights": "float32",
    }
    md.update({k: str(v) for k, v in (extra or {}).items()})
    return md


def export_onnx(stack: StreamingStack, path: str, md: dict[str, str]) -> None:
    """Write the step graph with a dynamic frame axis and the metadata."""
    import onnx

    n = 3
    mel = torch.zeros(1, n, stack.cfg.n_mels)
    fingering = torch.zeros(1, n, FINGERING_DIM)
    states = stack.initial_states()
    in_names = ["mel", "fingering"] + [f"in_state_{s}" for s, _ in stack.specs]
    out_names = list(L.HEADS) + ["joints"] + [f"out_state_{s}" for s, _ in stack.specs]
    dyn = {"mel": {1: "n"}, "fingering": {1: "n"}, "joints": {1: "n"}, **{h: {1: "n"} for h in L.HEADS}}
    with warnings.catch_warnings():
        # tracing the LSTMs warns about batch sizes and shape checks; the graph is batch 1 with h/c inputs
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*batch_size other than 1.*")
        torch.onnx.export(stack, (mel, fingering, *states), path, input_names=in_names,
                          output_names=out_names, dynamic_axes=dyn, opset_version=OPSET, dynamo=False,
                          training=torch.onnx.TrainingMode.EVAL)
    stack.eval()
    model = onnx.load(path)
    del model.metadata_props[:]
    for k, v in md.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, path)


def quantize_int8(src: str, dst: str) -> None:
    """Dynamic int8 quantization of a step graph's MatMul and LSTM weights (onnxruntime.quantization).

    Weights are stored as int8 with a scale per tensor, activations are
    quantized on the fly: the file is about 4× smaller and fits a core's L2
    cache, which roughly halves the onnxruntime step. The contract (names,
    shapes, states, metadata) is unchanged; the metadata key ``weights``
    becomes ``int8``. Outputs differ from the float graph by quantization
    error: ``offline_train.training.export --int8`` measures it against the torch model.
    """
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # quantize_dynamic logs advice about pre-processing that does not apply
    try:
        quantize_dynamic(src, dst, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "LSTM"])
    finally:
        root.setLevel(level)
    model = onnx.load(dst)
    for p in model.metadata_props:
        if p.key == "weights":
            p.value = "int8"
    onnx.save(model, dst)
