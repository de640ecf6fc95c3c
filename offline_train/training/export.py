"""Export a trained causal run as the engine's streaming model file.

    python -m offline_train.training.export RUN --out FILE.onnx [--int8] [--check-frames 600]
    python -m offline_train.training.export --upgrade OLD.onnx --out FILE.onnx

RUN holds ``bf.pt`` and ``motion.pt`` from :mod:`offline_train.training.train` (causal
form, same config). The file is checked after writing: chunked streaming
through onnxruntime must equal the whole-sequence causal torch model (within
:data:`STREAM_TOLERANCE`). ``--int8`` then quantizes the weights
(:func:`models.export.quantize_int8`) and checks the quantized file the same
way against the looser :data:`INT8_TOLERANCE`, printing the differences.

``--upgrade`` turns a model file of format 1 (whose motion network read the
bowing/fingering network's own posteriors) into format 2 (it reads the
``fingering`` input: DESIGN.md §7, §8b) without retraining: the one node that
joins the four heads' posteriors for the motion network joins the bow's with
the new input instead (their layouts are the same). Checked after writing: fed
the network's own posteriors, the upgraded file gives the old file's joints.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from models.export import StreamingStack, export_onnx, metadata, quantize_int8
from models.features import FeatureConfig
from models.modelfile import fingering_of
from models.networks import BowingFingeringNet, MotionNet

from .data import Stats
from .train import TrainError, load_checkpoint

STREAM_TOLERANCE = 1e-4
INT8_TOLERANCE = {"joints": 0.02, "posteriors": 0.15}  # m, probability: an int8 file against torch


def load_stack(run: Path) -> tuple[StreamingStack, dict]:
    ckb = load_checkpoint(run / "bf.pt", "bf")
    ckm = load_checkpoint(run / "motion.pt", "motion", ckb["config_obj"])
    cfg = ckb["config_obj"]
    if cfg.bidirectional:
        raise TrainError(f"{run}: a bidirectional run cannot stream; export a causal run")
    bf, mo = BowingFingeringNet(cfg), MotionNet(cfg)
    bf.load_state_dict(ckb["model"])
    mo.load_state_dict(ckm["model"])
    stats = Stats.from_dict(ckb["stats"])
    return StreamingStack(bf, mo, stats.mel_mean, stats.mel_std), {"bf": ckb, "motion": ckm, "stats": stats}


def run_fps(run: Path) -> int:
    cfg = run / "config.json"
    if not cfg.exists():
        raise TrainError(f"{run}: no config.json (not a run folder from offline_train.training.train?)")
    return int(json.loads(cfg.read_text())["fps"])


def describe_training_data(run: Path) -> str:
    cfg = run / "config.json"
    data = "unknown"
    if cfg.exists():
        data = json.loads(cfg.read_text()).get("args", {}).get("data", "unknown")
    summary = Path(data) / "summary.json"
    if summary.exists():
        s = json.loads(summary.read_text())
        return json.dumps({"data": data, "minutes": s.get("minutes"), "pieces": s.get("pieces_by_source"),
                           "performers": sorted(s.get("performers", {})),
                           "sounds": sorted(s.get("sounds", {}))})
    return json.dumps({"data": data})


def stream_diff(path: Path, stack: StreamingStack, frames: int, seed: int = 0) -> dict[str, float]:
    """Max |ONNX chunked − torch whole| of the joints (m) and of the posteriors, on random log-mel."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((1, frames, stack.cfg.n_mels))
    mel = (stack.mel_mean.numpy() + stack.mel_std.numpy() * noise).astype(np.float32)
    post, joints = stack.offline(torch.as_tensor(mel))
    fingering = fingering_of({h: p.numpy() for h, p in post.items()})  # the network's own: the offline model
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    states = {f"in_state_{n}": np.zeros(s, np.float32) for n, s in stack.specs}
    got: dict[str, list] = {k: [] for k in ("bow", "string", "finger", "position", "joints")}
    i = 0
    while i < frames:
        n = int(rng.integers(1, 9))
        feed = {"mel": mel[:, i : i + n], "fingering": fingering[:, i : i + n], **states}
        out = dict(zip(names, sess.run(None, feed), strict=True))
        states = {f"in_state_{s}": out[f"out_state_{s}"] for s, _ in stack.specs}
        for k in got:
            got[k].append(out[k])
        i += n
    post_err = max(float(np.max(np.abs(np.concatenate(got[h], 1) - post[h].numpy())))
                   for h in ("bow", "string", "finger", "position"))
    return {"joints": float(np.max(np.abs(np.concatenate(got["joints"], 1) - joints.numpy()))),
            "posteriors": post_err}


def stream_check(path: Path, stack: StreamingStack, frames: int, seed: int = 0) -> float:
    """Max |ONNX chunked − torch whole| over all outputs on random log-mel; raises above tolerance."""
    err = max(stream_diff(path, stack, frames, seed).values())
    if err > STREAM_TOLERANCE:
        raise TrainError(f"{path}: streaming differs from the causal model by {err:.2e} "
                         f"(> {STREAM_TOLERANCE})")
    return err


def upgrade(src: Path, dst: Path, frames: int = 300, seed: int = 0) -> float:
    """Format 1 → 2 (see the module docstring); returns the check's max |joint difference| (m)."""
    import onnx
    import onnxruntime as ort

    from models.modelfile import FINGERING_DIM, FORMAT_VERSION, fingering_layout

    model = onnx.load(str(src))
    props = {p.key: p.value for p in model.metadata_props}
    if props.get("format_version") != "1":
        raise TrainError(f"{src}: format version {props.get('format_version')!r}; --upgrade reads format 1")
    heads = ["bow", "string", "finger", "position"]
    joins = [n for n in model.graph.node if n.op_type == "Concat" and list(n.input) == heads]
    if len(joins) != 1:
        raise TrainError(f"{src}: expected one Concat of the posteriors {heads} feeding the motion network, "
                         f"found {len(joins)}")
    del joins[0].input[:]
    joins[0].input.extend(["bow", "fingering"])
    mel = next(i for i in model.graph.input if i.name == "mel")
    n_dim = mel.type.tensor_type.shape.dim[1]
    fing = onnx.helper.make_tensor_value_info("fingering", onnx.TensorProto.FLOAT, [1, "n", FINGERING_DIM])
    fing.type.tensor_type.shape.dim[1].CopyFrom(n_dim)
    model.graph.input.insert(1, fing)
    for p in model.metadata_props:
        if p.key == "format_version":
            p.value = FORMAT_VERSION
    entry = model.metadata_props.add()
    entry.key, entry.value = "fingering_input", json.dumps(fingering_layout())
    onnx.checker.check_model(model)
    tmp = dst.with_suffix(".tmp.onnx")
    onnx.save(model, str(tmp))
    # the check: the old file's joints, from the new file fed the old file's own posteriors
    old = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"])
    new = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    norm = json.loads(props["normalisation"])
    rng = np.random.default_rng(seed)
    x = (np.asarray(norm["mel_mean"]) + np.asarray(norm["mel_std"]) * rng.standard_normal((1, frames, 128)))
    x = x.astype(np.float32)
    names = [o.name for o in old.get_outputs()]
    zero = {i.name: np.zeros(i.shape, np.float32) for i in old.get_inputs() if i.name.startswith("in_state_")}
    a = dict(zip(names, old.run(None, {"mel": x, **zero}), strict=True))
    b = dict(zip(names, new.run(names, {"mel": x, "fingering": fingering_of(a), **zero}), strict=True))
    err = float(np.max(np.abs(a["joints"] - b["joints"])))
    if err > STREAM_TOLERANCE:
        tmp.unlink()
        raise TrainError(f"{dst}: the upgraded file differs from {src} by {err:.2e} m (> {STREAM_TOLERANCE})")
    tmp.replace(dst)
    return err


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.training.export",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, nargs="?", help="training run folder (bf.pt, motion.pt)")
    ap.add_argument("--upgrade", type=Path, metavar="OLD.onnx",
                    help="turn a format-1 model file into format 2 (the fingering input) instead")
    ap.add_argument("--out", type=Path, required=True, help="output .onnx file")
    ap.add_argument("--fps", type=int, default=None, help="override the frame rate stored with the data")
    ap.add_argument("--check-frames", type=int, default=600)
    ap.add_argument("--int8", action="store_true",
                    help="quantize the weights to int8 (smaller, faster step; checked against torch)")
    a = ap.parse_args(argv)
    if a.upgrade is not None:
        try:
            err = upgrade(a.upgrade, a.out)
        except (TrainError, OSError) as e:
            print(f"export: error: {e}", file=sys.stderr)
            return 2
        print(f"export: wrote {a.out} (format 2, from {a.upgrade}); joints max |diff| = {err:.1e} m")
        return 0
    if a.run is None:
        ap.error("give a training run folder, or --upgrade OLD.onnx")
    try:
        stack, cks = load_stack(a.run)
        feat = FeatureConfig(fps=a.fps or run_fps(a.run))
        stats = cks["stats"]
        md = metadata(stack.cfg, feat, stats.mel_mean, stats.mel_std, describe_training_data(a.run),
                      {"bf_steps": cks["bf"]["step"], "motion_steps": cks["motion"]["step"]})
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(".tmp.onnx")
        export_onnx(stack, str(tmp), md)
        err = stream_check(tmp, stack, a.check_frames)
        q_err = None
        if a.int8:
            qtmp = a.out.with_suffix(".int8.tmp.onnx")
            quantize_int8(str(tmp), str(qtmp))
            tmp.unlink()
            q_err = stream_diff(qtmp, stack, a.check_frames)
            bad = {k: v for k, v in q_err.items() if v > INT8_TOLERANCE[k]}
            if bad:
                qtmp.unlink()
                raise TrainError(f"the int8 model differs from the causal model by {bad} "
                                 f"(tolerance {INT8_TOLERANCE})")
            tmp = qtmp
        tmp.replace(a.out)
    except (TrainError, OSError, KeyError) as e:
        print(f"export: error: {e}", file=sys.stderr)
        return 2
    size = a.out.stat().st_size
    print(f"export: wrote {a.out} ({size / 1e6:.2f} MB), streaming check max |diff| = {err:.1e}"
          + ("" if q_err is None else f"; int8 weights: max |diff| joints {1000 * q_err['joints']:.1f} mm, "
             f"posteriors {q_err['posteriors']:.3f}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
