"""Baseline motion networks that the stack is measured against (DESIGN.md §11), torch.

* :class:`AudioLSTM` — audio only, after Shlizerman et al. 2018 ("Audio to Body
  Dynamics"): log-mel → FC → LSTM → FC → 75×3 joints. No bowing/fingering
  input: it shows what the labels add.
* :class:`SingleBranchMotion` — the inputs of :class:`models.networks.MotionNet`
  (27-dim one-hot/posteriors → FC, mel → FC) into *one* LSTM for all joints,
  absolute positions: it shows what the four branches add.

Both come in the causal (unidirectional LSTM) and bidirectional forms of
:class:`models.networks.NetConfig` and take their embedding sizes, dropout and
form from it; the LSTM sizes per preset are in :data:`BASELINE_SIZES`, chosen
so the baseline has about as many parameters as the stack's motion network of
the same preset (rt: one 256-unit LSTM ≈ the four branches' 64+64+128+128).

Both share MotionNet's call ``model(onehot, mel) → joints`` and its output
parametrisation ``mean_pose + scale · network`` (:meth:`set_pose_stats`), so
the training loop, validation and evaluation treat all motion models alike;
:class:`AudioLSTM` accepts the one-hot and ignores it.

Shapes: B batch, T frames, M mel bins (128), J joints (75).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from . import labels as L
from . import skeleton as S
from .networks import NetConfig

BASELINES = ("audio_lstm", "single_branch")
STACK = "stack"  # the paper's two-network model (models.networks), for model-kind switches
MODEL_KINDS = (STACK,) + BASELINES

# (LSTM layers, hidden units) per baseline and preset
BASELINE_SIZES: dict[tuple[str, str], tuple[int, int]] = {
    ("audio_lstm", "rt"): (1, 256),
    ("single_branch", "rt"): (1, 256),
    ("audio_lstm", "paper"): (2, 512),
    ("single_branch", "paper"): (3, 512),  # the deepest and the widest of the paper's branches
}
LEAKY_SLOPE = 0.01


class _PoseOutput(nn.Module):
    """Shared output head: (B, T, H) features → mean_pose + scale · FC(features), (B, T, 75, 3) m."""

    mean_pose: torch.Tensor  # (75, 3) buffer, m
    scale: torch.Tensor  # () buffer, m

    def __init__(self, d_in: int) -> None:
        super().__init__()
        self.fc = nn.Linear(d_in, 3 * S.N_JOINTS)
        self.register_buffer("mean_pose", torch.zeros(S.N_JOINTS, 3))
        self.register_buffer("scale", torch.ones(()))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        B, T, _ = h.shape
        return self.mean_pose + self.scale * self.fc(h).reshape(B, T, S.N_JOINTS, 3)


class _BaselineBase(nn.Module):
    kind: str
    out: _PoseOutput

    def __init__(self, cfg: NetConfig, d_in: int) -> None:
        super().__init__()
        self.cfg = cfg
        layers, hidden = BASELINE_SIZES[(self.kind, cfg.preset)]
        self.lstm = nn.LSTM(d_in, hidden, num_layers=layers, batch_first=True,
                            bidirectional=cfg.bidirectional, dropout=cfg.dropout if layers > 1 else 0.0)
        self.drop = nn.Dropout(cfg.dropout)
        self.out = _PoseOutput(hidden * (2 if cfg.bidirectional else 1))

    def set_pose_stats(self, mean_pose: np.ndarray, scale: float) -> None:
        """mean_pose (75, 3) m, the training mean; scale (m) multiplies the network's output."""
        mp = np.asarray(mean_pose)
        if mp.shape != (S.N_JOINTS, 3):
            raise ValueError(f"mean_pose must have shape ({S.N_JOINTS}, 3), got {mp.shape}")
        self.out.mean_pose.copy_(torch.as_tensor(mp, dtype=torch.float32))
        self.out.scale.fill_(float(scale))

    def _decode(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.lstm(x)  # (B, T, H·dirs)
        return self.out(self.drop(h))  # (B, T, 75, 3)


class AudioLSTM(_BaselineBase):
    """(B, T, 27) ignored + (B, T, M) normalised log-mel → (B, T, 75, 3) joints (m); audio only."""

    kind = "audio_lstm"

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__(cfg, cfg.mel_fc)
        self.emb_mel = nn.Sequential(nn.Linear(cfg.n_mels, cfg.mel_fc), nn.LeakyReLU(LEAKY_SLOPE))

    def forward(self, onehot: torch.Tensor | None, mel: torch.Tensor) -> torch.Tensor:
        return self._decode(self.emb_mel(mel))  # (B, T, mel_fc) → (B, T, 75, 3)


class SingleBranchMotion(_BaselineBase):
    """(B, T, 27) one-hot/posteriors + (B, T, M) normalised log-mel → (B, T, 75, 3) joints (m), one LSTM."""

    kind = "single_branch"

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__(cfg, cfg.onehot_fc + cfg.mel_fc)
        self.emb_onehot = nn.Sequential(nn.Linear(L.ONEHOT_DIM, cfg.onehot_fc), nn.LeakyReLU(LEAKY_SLOPE))
        self.emb_mel = nn.Sequential(nn.Linear(cfg.n_mels, cfg.mel_fc), nn.LeakyReLU(LEAKY_SLOPE))

    def forward(self, onehot: torch.Tensor, mel: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.emb_onehot(onehot), self.emb_mel(mel)], dim=-1)  # (B, T, onehot_fc + mel_fc)
        return self._decode(x)


def build_baseline(kind: str, cfg: NetConfig) -> _BaselineBase:
    """The baseline named ``kind`` (one of :data:`BASELINES`) with the sizes of ``cfg``'s preset and form."""
    if kind == "audio_lstm":
        return AudioLSTM(cfg)
    if kind == "single_branch":
        return SingleBranchMotion(cfg)
    raise ValueError(f"unknown baseline {kind!r}; expected one of {BASELINES}")


def uses_labels(kind: str) -> bool:
    """Whether a motion model of this kind reads the bowing/fingering input."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {MODEL_KINDS}")
    return kind != "audio_lstm"
