"""Train the bowing/fingering network and the motion network.

    python -m offline_train.training.train --data DIR --out RUN [--stage bf|motion|both]
        [--form causal|bidirectional] [--preset rt|paper] [--lookahead K]
        [--steps N] [--batch-bf 8] [--batch-motion 32] [--window 128] [--lr 1e-3] [--seed S] [--resume]
        [--val-every 250] [--select best|last] [--model stack|audio_lstm|single_branch]

    torchrun --nproc_per_node=2 -m offline_train.training.train ...   # DDP: gloo on CPU, nccl on GPU

DIR is a built dataset (``offline_train.dataset.build``) (train/ validation/ test/) or the authors'
layout (aud/ …). RUN gets ``bf.pt`` and ``motion.pt`` (config, weights,
optimiser, step, normalisation stats), ``log.csv``, ``log.json`` and
``loss_curve.png``. The motion stage learns from ground-truth one-hots with
realistic corruption and is validated on the bowing/fingering network's own
posteriors when ``bf.pt`` exists in RUN (computed once per stage: the
bowing/fingering network does not change while the motion network trains).

Every ``--val-every`` steps each stage is validated; ``--select best``
(default) keeps the checkpoint of the lowest validation loss as ``STAGE.pt``
(early stopping in effect: what evaluation, export and the motion stage read)
and the newest state as ``STAGE.last.pt`` for ``--resume``; ``--select last``
delivers the final step's.

``--model`` picks what is trained: ``stack`` (default) the two networks
above; a baseline of :mod:`models.baselines` (``audio_lstm``,
``single_branch``) trains the motion stage only, into ``motion.pt`` with the
same config and a ``model_kind`` entry naming the baseline.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models import labels as L
from models.baselines import BASELINES, MODEL_KINDS, STACK, build_baseline
from models.networks import BowingFingeringNet, MotionNet, NetConfig, preset

from .data import (
    BALANCE,
    DEFAULT_ERROR_RATES,
    DataError,
    Stats,
    Take,
    corrupt_onehot,
    load_split,
    sample_windows,
    take_weights,
)

# ---------------------------------------------------------------- defaults (the paper's, DESIGN.md §6)
LR = 1e-3
COSINE_FLOOR = 0.05  # --lr-schedule cosine ends at this share of --lr
BATCH_BF = 8
BATCH_MOTION = 32
WINDOW = 128  # frames per training window
DISPLACEMENT_WEIGHT = 0.3  # λ in L1(joints) + λ·L1(frame-to-frame displacement)
STEPS = 3000
VAL_EVERY = 250
LAST_SUFFIX = ".last.pt"  # beside STAGE.pt under --select best: the newest state, which --resume continues
SELECT = ("best", "last")
SCHEDULES = ("constant", "cosine")  # --lr-schedule, --bf-lr-schedule
GRAD_CLIP = 5.0


class TrainError(RuntimeError):
    pass


def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if cuda else "cpu")
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return rank, world, device


def build_model(stage: str, cfg: NetConfig, stats: Stats, device, kind: str = STACK) -> nn.Module:
    """The network of ``stage``; ``kind`` a baseline of :mod:`models.baselines` replaces MotionNet."""
    if stage == "bf":
        return BowingFingeringNet(cfg).to(device)
    m = MotionNet(cfg) if kind == STACK else build_baseline(kind, cfg)
    m.set_pose_stats(stats.mean_pose, stats.pose_scale)
    return m.to(device)


def bf_loss(logits: dict[str, torch.Tensor], lab: torch.Tensor, k: int,
            weights: dict[str, float] | None = None) -> torch.Tensor:
    """Cross-entropy summed over heads (each times ``weights[head]``, default 1); with look-ahead k
    the output at t answers for t - k."""
    W = lab.shape[1] - k
    loss = torch.zeros((), device=lab.device)
    for h, head in enumerate(L.HEADS):
        lg = logits[head][:, k:]  # (B, W, C)
        target = lab[:, :W, h].reshape(-1).long()
        w = 1.0 if weights is None else weights.get(head, 1.0)
        loss = loss + w * nn.functional.cross_entropy(lg.reshape(-1, lg.shape[-1]), target)
    return loss


def motion_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 on positions + λ · L1 on frame-to-frame displacement; (B, T, 75, 3) metres."""
    l1 = (pred - target).abs().mean()
    disp = ((pred[:, 1:] - pred[:, :-1]) - (target[:, 1:] - target[:, :-1])).abs().mean()
    return l1 + DISPLACEMENT_WEIGHT * disp


def align_lookahead(x: np.ndarray, k: int) -> np.ndarray:
    """Outputs whose row t describes frame t - k (a look-ahead-k model) → row t describes frame t.

    The last k frames have no answer yet; they repeat the last one.
    """
    if not k:
        return x
    return np.concatenate([x[k:], np.repeat(x[-1:], k, 0)])


@torch.no_grad()
def posteriors(bf: nn.Module, mel: np.ndarray, stats: Stats, device, k: int = 0,
               aligned: bool = True) -> np.ndarray:
    """Whole-take bowing/fingering posteriors (T, 27).

    ``aligned``: look-ahead undone (row t = frame t); otherwise as the stack
    runs them (row t = frame t - k, what the motion network of a look-ahead-k
    stack consumes next to the current mel frame).
    """
    bf.eval()
    x = torch.as_tensor(stats.norm_mel(mel))[None].to(device)
    out = bf(x)
    probs = torch.cat([torch.softmax(out[h][0], -1) for h in L.HEADS], -1).cpu().numpy()
    return align_lookahead(probs, k) if aligned else probs


def motion_inputs(mel: np.ndarray, lab: np.ndarray, jts: np.ndarray, k: int):
    """Windows of W + k frames → what a look-ahead-k motion network sees and answers, W frames each.

    At step i the network reads the mel of frame s + i + k (the newest audio)
    and the bowing/fingering of frame s + i (which the bowing/fingering network
    gives k frames late), and answers the joints of frame s + i.
    """
    W = mel.shape[1] - k
    return mel[:, k:], lab[:, :W], jts[:, :W]


@torch.no_grad()
def validate(stage: str, model: nn.Module, takes: list[Take], stats: Stats, cfg: NetConfig, device,
             bf: nn.Module | None = None, cache: dict[int, torch.Tensor] | None = None,
             gt_onehot: bool = True) -> dict[str, float]:
    """Validation loss and metrics of a stage. ``cache``: the fixed ``bf``'s estimates per take (by position
    in ``takes``), filled on the first call and reused, as they do not change during the motion stage.
    ``gt_onehot``: also the motion network's error on ground-truth one-hots (a diagnostic beside the
    loss, which is on ``bf``'s estimates when there is a ``bf``; always computed without one)."""
    model.eval()
    if stage == "bf":
        correct = {h: 0 for h in L.HEADS}
        total, loss = 0, 0.0
        for t in takes:
            mel = torch.as_tensor(stats.norm_mel(t.mel))[None].to(device)
            lab = torch.as_tensor(t.labels.astype(np.int64))[None].to(device)
            out = model(mel)
            k = cfg.lookahead
            loss += float(bf_loss(out, lab, k)) * (len(t) - k)
            for h, head in enumerate(L.HEADS):
                correct[head] += int((out[head][0, k:].argmax(-1) == lab[0, : len(t) - k, h]).sum())
            total += len(t) - k
        return {"val_loss": loss / total, **{f"acc_{h}": correct[h] / total for h in L.HEADS}}
    errs_gt, errs_est, n = 0.0, 0.0, 0
    for i, t in enumerate(takes):
        mel = torch.as_tensor(stats.norm_mel(t.mel))[None].to(device)
        k = cfg.lookahead
        gt = L.to_onehot(t.labels)
        if k:  # the ground truth as the stack would deliver it: k frames late
            gt = np.concatenate([np.repeat(gt[:1], k, 0), gt[:-k]])
        if gt_onehot or bf is None:
            pred = model(torch.as_tensor(gt)[None].to(device), mel)[0].cpu().numpy()
            errs_gt += float(np.abs(align_lookahead(pred, k) - t.joints).mean()) * len(t) * t.scale
        if bf is not None:
            est = None if cache is None else cache.get(i)
            if est is None:
                est = torch.as_tensor(posteriors(bf, t.mel, stats, device, k, aligned=False))[None].to(device)
                if cache is not None:
                    cache[i] = est
            pred = model(est, mel)[0].cpu().numpy()
            errs_est += float(np.abs(align_lookahead(pred, k) - t.joints).mean()) * len(t) * t.scale
        n += len(t)
    out = {"val_l1_mm_gt_onehot": 1000 * errs_gt / n} if gt_onehot or bf is None else {}
    if bf is not None:
        out["val_l1_mm_estimated"] = 1000 * errs_est / n
    out["val_loss"] = out["val_l1_mm_estimated" if bf is not None else "val_l1_mm_gt_onehot"] / 1000
    return out


def estimator_error_rates(run: Path, log_rows: list[dict] | None = None,
                          bf_checkpoint: dict | None = None) -> tuple[float, ...]:
    """Frame error rate per head of the run's bowing/fingering network on validation.

    The motion stage corrupts its ground-truth one-hots to this rate. From the
    validation stored in the bf checkpoint (that of the network the run
    delivers), else this process's log (both stages in one call) or the run's
    ``log.csv`` (the newest validation); without a validated bf stage:
    :data:`DEFAULT_ERROR_RATES`.
    """
    val = (bf_checkpoint or {}).get("val") or {}
    if all(f"acc_{h}" in val for h in L.HEADS):
        return tuple(1.0 - float(val[f"acc_{h}"]) for h in L.HEADS)
    rows = [r for r in log_rows or [] if r.get("stage") == "bf" and r.get("acc_bow") not in (None, "")]
    if not rows and (run / "log.csv").exists():
        with open(run / "log.csv") as f:
            rows = [r for r in csv.DictReader(f) if r.get("stage") == "bf" and r.get("acc_bow")]
    if rows:
        return tuple(1.0 - float(rows[-1][f"acc_{h}"]) for h in L.HEADS)
    return DEFAULT_ERROR_RATES


def save_checkpoint(path: Path, stage, model, opt, step, cfg, stats, extra) -> None:
    m = model.module if hasattr(model, "module") else model
    tmp = path.with_suffix(".tmp")
    torch.save({"stage": stage, "config": cfg.to_dict(), "model": m.state_dict(), "optim": opt.state_dict(),
                "step": step, "stats": stats.to_dict(), **extra}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, stage: str, cfg: NetConfig | None = None, map_location="cpu") -> dict:
    """Load and check a checkpoint; refuses one whose stored config differs from ``cfg``."""
    try:
        ck = torch.load(path, map_location=map_location, weights_only=False)
    except (OSError, RuntimeError) as e:
        raise TrainError(f"{path}: cannot read checkpoint ({e})") from e
    if ck.get("stage") != stage:
        raise TrainError(f"{path}: a {ck.get('stage')!r} checkpoint, expected {stage!r}")
    stored = NetConfig.from_dict(ck["config"])
    if cfg is not None and stored != cfg:
        diff = {k: (v, getattr(cfg, k)) for k, v in stored.to_dict().items() if getattr(cfg, k) != v}
        raise TrainError(f"{path}: trained with a different config (stored, requested): {diff}")
    ck["config_obj"] = stored
    return ck


def plot_curves(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, stage, title in ((axes[0], "bf", "bowing/fingering (cross-entropy)"),
                             (axes[1], "motion", "motion (L1 + 0.3·disp, m)")):
        tr = [r for r in rows if r["stage"] == stage and r.get("train_loss") not in (None, "")]
        va = [r for r in rows if r["stage"] == stage and r.get("val_loss") not in (None, "")]
        if tr:
            ax.plot([r["step"] for r in tr], [float(r["train_loss"]) for r in tr], label="train", alpha=0.7)
        if va:
            ax.plot([r["step"] for r in va], [float(r["val_loss"]) for r in va], "o-", label="validation")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if tr or va:
            ax.set_yscale("log")
            ax.legend()
        else:
            ax.text(0.5, 0.5, "not trained in this run", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cosine_factor(step: int, steps: int, floor: float = COSINE_FLOOR) -> float:
    """The learning rate's share at ``step`` of ``steps`` on a cosine decay from 1 to ``floor``."""
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / max(1, steps)))


def stage_steps(a, stage: str) -> int:
    """Optimiser steps of ``stage``: ``--steps``, or ``--bf-steps`` for the bowing/fingering stage."""
    bf = getattr(a, "bf_steps", None)
    return int(bf) if stage == "bf" and bf else int(a.steps)


def stage_schedule(a, stage: str) -> str:
    """Learning-rate schedule of ``stage``: ``--lr-schedule``, or ``--bf-lr-schedule`` for bowing/fingering
    (the motion stage always follows ``--lr-schedule``)."""
    bf = getattr(a, "bf_lr_schedule", None)
    return bf if stage == "bf" and bf else getattr(a, "lr_schedule", "constant")


def train_stage(stage: str, a, cfg: NetConfig, train: list[Take], val: list[Take], stats: Stats,
                run: Path, rank: int, world: int, device, log_rows: list[dict]) -> nn.Module:
    from tqdm import tqdm

    torch.manual_seed(a.seed + rank)
    rng = np.random.default_rng([a.seed, rank, 0 if stage == "bf" else 1])
    kind = getattr(a, "model", STACK)
    model = build_model(stage, cfg, stats, device, kind)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    ck_path, last_path = run / f"{stage}.pt", run / f"{stage}{LAST_SUFFIX}"
    select = getattr(a, "select", "best")
    step, best = 0, math.inf
    resume_from = last_path if select == "best" and last_path.exists() else ck_path
    if a.resume and resume_from.exists():
        ck = load_checkpoint(resume_from, stage, cfg, map_location=device)
        best = float(ck.get("best_val_loss", math.inf))
        if ck.get("model_kind", STACK) != kind:
            raise TrainError(f"{resume_from}: a {ck.get('model_kind', STACK)!r} checkpoint, --model is "
                             f"{kind!r}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        step = int(ck["step"])
        rng = np.random.default_rng([a.seed, rank, step])
    ddp = model
    if world > 1:
        ddp = nn.parallel.DistributedDataParallel(model)
    bf, ckb = None, None
    if stage == "motion" and (run / "bf.pt").exists():
        ckb = load_checkpoint(run / "bf.pt", "bf", cfg, map_location=device)
        bf = BowingFingeringNet(cfg).to(device)
        bf.load_state_dict(ckb["model"])
    batch = a.batch_bf if stage == "bf" else a.batch_motion
    weights = take_weights(train, getattr(a, "balance", "length"))
    rates = estimator_error_rates(run, log_rows, ckb) if stage == "motion" else DEFAULT_ERROR_RATES
    if stage == "motion" and rank == 0:
        print("train: motion one-hots corrupted to frame error rates "
              + ", ".join(f"{h} {r:.2f}" for h, r in zip(L.HEADS, rates, strict=True)), file=sys.stderr)
    k = cfg.lookahead
    steps, schedule = stage_steps(a, stage), stage_schedule(a, stage)
    val_cache: dict[int, torch.Tensor] = {}
    bar = tqdm(total=steps, initial=step, desc=f"{stage} ({cfg.form})", disable=rank != 0, file=sys.stderr,
               dynamic_ncols=True)
    t0 = time.perf_counter()
    while step < steps:
        ddp.train()
        mel, lab, jts = sample_windows(train, batch, a.window + k, rng, weights)
        if stage == "bf":
            x = torch.as_tensor(stats.norm_mel(mel)).to(device)
            loss = bf_loss(ddp(x), torch.as_tensor(lab.astype(np.int64)).to(device), k,
                           {"bow": getattr(a, "bow_weight", 1.0)})
        else:
            mel_in, lab_in, jts_out = motion_inputs(mel, lab, jts, k)
            x = torch.as_tensor(stats.norm_mel(mel_in)).to(device)
            oh = torch.as_tensor(corrupt_onehot(lab_in, rng, error_rates=rates)).to(device)
            loss = motion_loss(ddp(oh, x), torch.as_tensor(jts_out).to(device))
        if schedule == "cosine":  # from the step, so --resume continues it
            for g in opt.param_groups:
                g["lr"] = a.lr * cosine_factor(step, steps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(ddp.parameters(), GRAD_CLIP)
        opt.step()
        step += 1
        loss_value = float(loss.detach())
        bar.update()
        bar.set_postfix(loss=f"{loss_value:.4f}")
        row = {"stage": stage, "step": step, "train_loss": loss_value, "time_s": time.perf_counter() - t0}
        if step % a.val_every == 0 or step == steps:
            if rank == 0:
                metrics = validate(stage, model, val, stats, cfg, device, bf, val_cache,
                                   gt_onehot=step == steps)
                row.update(metrics)
                better = metrics["val_loss"] < best
                best = min(best, metrics["val_loss"])
                extra = {"train_seconds": time.perf_counter() - t0, "model_kind": kind, "val": metrics,
                         "best_val_loss": best}
                if select == "last" or better:  # the checkpoint the run delivers
                    save_checkpoint(ck_path, stage, model, opt, step, cfg, stats, extra)
                if select == "best":  # and the newest state, to resume from
                    save_checkpoint(last_path, stage, model, opt, step, cfg, stats, extra)
                bar.write(f"{stage} step {step}: " + ", ".join(
                    f"{kk}={v:.4f}" for kk, v in row.items() if kk.startswith(("val", "acc")))
                    + (" (kept)" if select == "best" and better else ""))
        if rank == 0 and (step % 10 == 0 or "val_loss" in row):
            log_rows.append(row)
    bar.close()
    return model


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m offline_train.training.train",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True, help="run folder")
    ap.add_argument("--stage", choices=("bf", "motion", "both"), default="both")
    ap.add_argument("--form", choices=("causal", "bidirectional"), default="causal")
    ap.add_argument("--preset", choices=("rt", "paper"), default="rt")
    ap.add_argument("--lookahead", type=int, default=0)
    ap.add_argument("--steps", type=int, default=STEPS, help="optimiser steps per stage")
    ap.add_argument("--batch-bf", type=int, default=BATCH_BF)
    ap.add_argument("--batch-motion", type=int, default=BATCH_MOTION)
    ap.add_argument("--window", type=int, default=WINDOW)
    ap.add_argument("--balance", choices=BALANCE, default="length",
                    help="draw training windows in proportion to take length, or with every source "
                         "(ytvf, tnua, music21) given an equal share")
    ap.add_argument("--bow-weight", type=float, default=1.0,
                    help="weight of the bow-direction head in the bowing/fingering loss (others 1)")
    ap.add_argument("--lr", type=float, default=LR)
    ap.add_argument("--lr-schedule", choices=SCHEDULES, default="constant",
                    help=f"constant --lr (the paper's), or a cosine decay to {COSINE_FLOOR:g} of it over the "
                         "stage's steps")
    ap.add_argument("--bf-steps", type=int, default=None,
                    help="steps of the bowing/fingering stage (default --steps)")
    ap.add_argument("--bf-lr-schedule", choices=SCHEDULES, default=None,
                    help="schedule of the bowing/fingering stage (default --lr-schedule)")
    ap.add_argument("--val-every", type=int, default=VAL_EVERY)
    ap.add_argument("--select", choices=SELECT, default="best",
                    help="the checkpoint a stage delivers (STAGE.pt): the validation with the lowest loss, "
                         f"or the last (with best, the newest state is kept as STAGE{LAST_SUFFIX} to resume)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads per process")
    ap.add_argument("--resume", action="store_true", help="continue from the checkpoints in --out")
    ap.add_argument("--model", choices=MODEL_KINDS, default=STACK,
                    help="stack (default): bf + motion networks; a baseline trains the motion stage only")
    a = ap.parse_args(argv)
    if a.model in BASELINES and a.stage == "bf":
        ap.error(f"--model {a.model} has no bowing/fingering stage; use --stage motion or both")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    rank, world, device = setup_distributed()
    if a.threads:
        torch.set_num_threads(a.threads)
    elif world > 1 and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    try:
        cfg = preset(a.preset, a.form, a.lookahead)
        train = load_split(a.data, "train")
        val = load_split(a.data, "validation")
    except (DataError, ValueError) as e:
        print(f"train: error: {e}", file=sys.stderr)
        return 2
    run = a.out
    run.mkdir(parents=True, exist_ok=True)
    stats_path = run / "stats.json"
    if a.resume and stats_path.exists():
        stats = Stats.from_dict(json.loads(stats_path.read_text()))
    else:
        stats = Stats.from_takes(train)
        if rank == 0:
            stats_path.write_text(json.dumps(stats.to_dict()))
    if rank == 0:
        run_cfg = {"net": cfg.to_dict(), "fps": train[0].fps, "world_size": world, "model": a.model,
                   "args": {k: str(v) for k, v in vars(a).items()}}
        (run / "config.json").write_text(json.dumps(run_cfg, indent=2))
    log_rows: list[dict] = []
    stages = ("bf", "motion") if a.stage == "both" else (a.stage,)
    if a.model in BASELINES:
        stages = ("motion",)
    try:
        for stage in stages:
            train_stage(stage, a, cfg, train, val, stats, run, rank, world, device, log_rows)
    except TrainError as e:
        print(f"train: error: {e}", file=sys.stderr)
        return 2
    if rank == 0:
        log_csv = run / "log.csv"
        old = list(csv.DictReader(open(log_csv))) if (a.resume and log_csv.exists()) else []
        rows = old + log_rows
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k not in ("stage", "step"), k))
        with open(log_csv, "w", newline="") as f:
            w = csv.DictWriter(f, keys)
            w.writeheader()
            w.writerows(rows)
        validated = {s: [r for r in rows if r["stage"] == s and r.get("val_loss") not in (None, "")]
                     for s in stages}
        last = {s: v[-1:] for s, v in validated.items()}
        kept = {s: [min(v, key=lambda r: float(r["val_loss"]))] if v and a.select == "best" else v[-1:]
                for s, v in validated.items()}
        summary = {"final": last, "selected": kept, "select": a.select, "config": cfg.to_dict(),
                   "model": a.model}
        (run / "log.json").write_text(json.dumps(summary, indent=2, default=str))
        for r in rows:
            r["step"] = int(r["step"])
        plot_curves(rows, run / "loss_curve.png")
        print(f"train: checkpoints, log.csv, log.json, loss_curve.png in {run}")
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
