"""The two networks of the paper, each in a causal and a bidirectional form (torch).

* :class:`BowingFingeringNet` — log-mel → four class posteriors (bow, string,
  finger, position). The paper uses one CRNN per head (``shared_trunk=False``):
  three conv blocks (Conv2d → BatchNorm → MaxPool over frequency → LeakyReLU),
  two (Bi)LSTM layers, FC 64 → FC classes. The ``rt`` preset shares one small
  trunk between the four heads.
* :class:`MotionNet` — 27-dim bowing/fingering one-hot (or posteriors) and
  log-mel → 75 joints. FC 16 / FC 128 embeddings, concatenated, into four
  parallel LSTM branches (left hand, left arm, right hand & arm, others), each
  with an FC to its joints. The arm and hand branches predict positions
  relative to their root joint (37, 39, 10), whose absolute position comes
  from the branch before it (others → left arm → left hand; others → right).

``form="causal"``: time convolutions padded on the past side only,
unidirectional LSTMs; look-ahead k is realised by training the causal network
to answer for frame ``t - k`` at frame ``t`` (the output lags k frames).
``form="bidirectional"``: centred time padding, BiLSTMs (the offline reference).

Shapes: B batch, T frames, M mel bins (128), J joints (75).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from . import labels as L
from . import skeleton as S

FORMS = ("causal", "bidirectional")
PRESETS = ("paper", "rt")


@dataclass(frozen=True)
class NetConfig:
    """Everything that fixes the networks' shapes; stored in every checkpoint and model file."""

    form: str = "causal"
    preset: str = "rt"
    lookahead: int = 0  # frames; causal form only
    n_mels: int = 128
    # bowing/fingering CRNN
    shared_trunk: bool = True
    conv_channels: tuple[int, ...] = (16, 32, 32)
    conv_kernels: tuple[int, ...] = (1, 3, 3)  # square kernels over (time, frequency)
    freq_pools: tuple[int, ...] = (4, 2, 2)
    crnn_hidden: int = 128
    crnn_layers: int = 1
    fc_hidden: int = 64
    dropout: float = 0.3
    # motion network
    onehot_fc: int = 16
    mel_fc: int = 128
    branches: tuple[tuple[str, int, int], ...] = (  # (name, layers, hidden)
        ("others", 1, 64), ("left_arm", 1, 64), ("left_hand", 1, 128), ("right_arm_hand", 1, 128),
    )
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {self.form!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.lookahead < 0 or (self.form == "bidirectional" and self.lookahead):
            raise ValueError("lookahead must be ≥ 0 and only applies to the causal form")
        if len({len(self.conv_channels), len(self.conv_kernels), len(self.freq_pools)}) != 1:
            raise ValueError("conv_channels, conv_kernels and freq_pools must have one entry per block")
        if self.n_mels % int(np.prod(self.freq_pools)):
            raise ValueError(f"n_mels {self.n_mels} must be divisible by the pooling {self.freq_pools}")

    @property
    def bidirectional(self) -> bool:
        return self.form == "bidirectional"

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__ and k != "extra"}
        for k in ("conv_channels", "conv_kernels", "freq_pools"):
            if k in d:
                d[k] = tuple(d[k])
        if "branches" in d:
            d["branches"] = tuple(tuple(b) for b in d["branches"])
        return cls(**d)


def preset(name: str, form: str = "causal", lookahead: int = 0) -> NetConfig:
    """The paper's sizes (``paper``) or the real-time sizes (``rt``)."""
    if name == "paper":
        return NetConfig(
            form=form, preset="paper", lookahead=lookahead, shared_trunk=False,
            conv_channels=(32, 64, 128), conv_kernels=(1, 3, 3), freq_pools=(4, 2, 2),
            crnn_hidden=512, crnn_layers=2, fc_hidden=64, dropout=0.3, onehot_fc=16, mel_fc=128,
            branches=(("others", 3, 128), ("left_arm", 2, 256), ("left_hand", 2, 256),
                      ("right_arm_hand", 2, 512)),
        )
    if name == "rt":
        return NetConfig(form=form, preset="rt", lookahead=lookahead)
    raise ValueError(f"unknown preset {name!r}; expected one of {PRESETS}")


class TimeConv(nn.Module):
    """Conv2d over (time, frequency) with causal or centred time padding.

    In: (B, C, T, F) → out (B, C', T, F). Causal: output frame t sees input frames t-k+1 … t.
    """

    def __init__(self, c_in: int, c_out: int, k: int, causal: bool) -> None:
        super().__init__()
        self.k, self.causal = k, causal
        self.conv = nn.Conv2d(c_in, c_out, kernel_size=(k, k), padding=(0, k // 2))

    @property
    def context(self) -> int:
        """Past frames this layer needs besides the current one."""
        return self.k - 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.k > 1:
            pad = (self.k - 1, 0) if self.causal else (self.k // 2, self.k - 1 - self.k // 2)
            x = nn.functional.pad(x, (0, 0, pad[0], pad[1]))  # pad time axis
        return self.conv(x)


class ConvBlock(nn.Module):
    """TimeConv → BatchNorm2d → MaxPool over frequency → LeakyReLU."""

    def __init__(self, c_in: int, c_out: int, k: int, pool: int, causal: bool) -> None:
        super().__init__()
        self.conv = TimeConv(c_in, c_out, k, causal)
        self.bn = nn.BatchNorm2d(c_out)
        self.pool = nn.MaxPool2d(kernel_size=(1, pool))
        self.act = nn.LeakyReLU(0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T, F) → (B, C', T, F / pool)
        return self.act(self.pool(self.bn(self.conv(x))))


class CRNN(nn.Module):
    """Conv blocks + (Bi)LSTM over time: (B, T, M) → (B, T, H') frame features."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        causal = not cfg.bidirectional
        chans = (1,) + tuple(cfg.conv_channels)
        self.blocks = nn.ModuleList(
            ConvBlock(chans[i], chans[i + 1], cfg.conv_kernels[i], cfg.freq_pools[i], causal)
            for i in range(len(cfg.conv_channels))
        )
        feat = cfg.conv_channels[-1] * cfg.n_mels // int(np.prod(cfg.freq_pools))
        self.lstm = nn.LSTM(feat, cfg.crnn_hidden, num_layers=cfg.crnn_layers, batch_first=True,
                            bidirectional=cfg.bidirectional,
                            dropout=cfg.dropout if cfg.crnn_layers > 1 else 0.0)
        self.drop = nn.Dropout(cfg.dropout)
        self.out_dim = cfg.crnn_hidden * (2 if cfg.bidirectional else 1)

    def conv_features(self, mel: torch.Tensor) -> torch.Tensor:
        x = mel.unsqueeze(1)  # (B, 1, T, M)
        for b in self.blocks:
            x = b(x)  # (B, C, T, F)
        B, C, T, Fq = x.shape
        return x.permute(0, 2, 1, 3).reshape(B, T, C * Fq)  # (B, T, C·F)

    def forward(self, mel: torch.Tensor, state=None):
        y, state = self.lstm(self.conv_features(mel), state)  # (B, T, H')
        return self.drop(y), state


class Head(nn.Module):
    """FC → LeakyReLU → FC to one head's logits."""

    def __init__(self, d_in: int, hidden: int, n_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.LeakyReLU(0.01), nn.Linear(hidden, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BowingFingeringNet(nn.Module):
    """(B, T, M) normalised log-mel → dict head → (B, T, C_head) logits."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n_trunks = 1 if cfg.shared_trunk else len(L.HEADS)
        self.trunks = nn.ModuleList(CRNN(cfg) for _ in range(n_trunks))
        d = self.trunks[0].out_dim
        self.heads = nn.ModuleDict({h: Head(d, cfg.fc_hidden, L.N_CLASSES[h]) for h in L.HEADS})

    def forward(self, mel: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.cfg.shared_trunk:
            y, _ = self.trunks[0](mel)
            return {h: self.heads[h](y) for h in L.HEADS}
        return {h: self.heads[h](self.trunks[i](mel)[0]) for i, h in enumerate(L.HEADS)}


def branch_layout() -> dict[str, dict]:
    """Per branch: the joints it predicts and the root its offsets are added to (None: absolute).

    The branches run in the order of :data:`models.skeleton.BRANCH_GROUPS`; a root
    joint (37, 39, 10) keeps the absolute position an earlier branch gave it, and
    its own branch predicts the other joints of the group relative to it.
    """
    out = {}
    for name, group in S.BRANCH_GROUPS.items():
        root = S.BRANCH_ROOTS[name]
        out[name] = {"joints": tuple(j for j in group if j != root), "root": root}
    return out


class MotionNet(nn.Module):
    """(B, T, 27) one-hot/posteriors + (B, T, M) normalised log-mel → (B, T, 75, 3) joints (m).

    Joints are produced as ``mean_pose + scale · network`` so training starts at
    the mean pose; ``mean_pose`` (75, 3) and ``scale`` are buffers set from data.
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        bi = cfg.bidirectional
        self.emb_onehot = nn.Sequential(nn.Linear(L.ONEHOT_DIM, cfg.onehot_fc), nn.LeakyReLU(0.01))
        self.emb_mel = nn.Sequential(nn.Linear(cfg.n_mels, cfg.mel_fc), nn.LeakyReLU(0.01))
        d_in = cfg.onehot_fc + cfg.mel_fc
        self.layout = branch_layout()
        self.branch_names = [b[0] for b in cfg.branches]
        if sorted(self.branch_names) != sorted(self.layout):
            raise ValueError(f"branches must be {sorted(self.layout)}, got {self.branch_names}")
        self.lstms = nn.ModuleDict()
        self.outs = nn.ModuleDict()
        for name, layers, hidden in cfg.branches:
            self.lstms[name] = nn.LSTM(d_in, hidden, num_layers=layers, batch_first=True, bidirectional=bi,
                                       dropout=cfg.dropout if layers > 1 else 0.0)
            self.outs[name] = nn.Linear(hidden * (2 if bi else 1), 3 * len(self.layout[name]["joints"]))
        self.drop = nn.Dropout(cfg.dropout)
        self.register_buffer("mean_pose", torch.zeros(S.N_JOINTS, 3))
        self.register_buffer("scale", torch.ones(()))

    def set_pose_stats(self, mean_pose: np.ndarray, scale: float) -> None:
        """mean_pose (75, 3) m: the training mean; per-branch means are made relative to their roots."""
        self.mean_pose.copy_(torch.as_tensor(mean_pose, dtype=torch.float32))
        self.scale.fill_(float(scale))

    def assemble(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        """Branch outputs (B, T, 3·J_b) → absolute joints (B, T, 75, 3), roots resolved in order."""
        B, T = next(iter(parts.values())).shape[:2]
        joints: list[torch.Tensor] = [self.mean_pose[0].expand(B, T, 3)] * S.N_JOINTS
        for name, lay in self.layout.items():
            idx, root = lay["joints"], lay["root"]
            y = parts[name].reshape(B, T, len(idx), 3) * self.scale
            mp = self.mean_pose[list(idx)]
            if root is None:
                pos = mp + y
            else:
                pos = joints[root].unsqueeze(2) + (mp - self.mean_pose[root]) + y
            for k, j in enumerate(idx):
                joints[j] = pos[:, :, k]
        return torch.stack(joints, dim=2)

    def forward(self, onehot: torch.Tensor, mel: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.emb_onehot(onehot), self.emb_mel(mel)], dim=-1)  # (B, T, 144)
        parts = {n: self.outs[n](self.drop(self.lstms[n](x)[0])) for n in self.branch_names}
        return self.assemble(parts)
