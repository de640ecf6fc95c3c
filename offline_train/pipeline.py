"""The default model from nothing: train every run, evaluate, export, ship.

    python -m offline_train.pipeline --data data/full --runs runs/default --jobs 2

Runs (all ``rt`` preset, the same steps — the bowing/fingering stage
:data:`BF_STEPS` on a cosine learning-rate decay, the motion stage ``--steps``
— every source an equal share of the training windows): the causal stack (look-ahead 0, the
engine's model), the bidirectional reference, the audio-only LSTM and
single-branch baselines, and causal stacks with look-ahead 1, 2 and 4 for the
latency/accuracy sweep; the bidirectional reference is the checkpoint of its
lowest validation loss (:data:`REFERENCE`), the others their final step.
Then ``offline_train.training.export`` of the causal run, as
float32 (``default-fp32.onnx``, equal to the torch model) and with int8
weights (``default.onnx``, the engine's default: 4× smaller, about twice as
fast a step), and ``offline_train.evaluation.evaluate`` on the test split (all sources,
and YTVF alone), both files evaluated beside the runs as the engine streams
them. The int8 file is then measured on real audio (:mod:`offline_train.evaluation.real_audio`, the real
notes and phrases) and on the held-out timbre (:mod:`offline_train.evaluation.held_out_timbre`, on the
``--held-out-timbre`` build when it is there). ``--ship DIR`` copies the two model files, the evaluation
JSON and a Markdown summary there (``models/pretrained`` for the shipped default). ``--jobs``
runs that many trainings at once, each on ``--threads`` torch threads. A run
whose checkpoints already exist is kept (delete its folder to retrain).

``--remeasure --ship DIR`` trains nothing: it measures the shipped ``default.onnx`` again on real audio and
the held-out timbre with the engine as it is now, for a change to the decoder or the tracker (neither is in
the model file), and replaces those two sections of the shipped evaluation (:func:`remeasure`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .fetch import default_data_root

#: (name, extra train arguments); the order is the order of work
#: the bidirectional reference keeps its best validated checkpoint (validated every 500 steps: its motion
#: stage was best at 500 and 6 % worse at 3000), so the causal model is measured against the reference at
#: its best; the other runs deliver their final step
REFERENCE = ("--val-every", "500", "--select", "best")
FINAL = ("--select", "last")
RUNS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("causal", ("--form", "causal", "--lookahead", "0", *FINAL)),
    ("bidirectional", ("--form", "bidirectional", *REFERENCE)),
    ("audio_lstm", ("--form", "causal", "--model", "audio_lstm", *FINAL)),
    ("single_branch", ("--form", "causal", "--model", "single_branch", *FINAL)),
    ("la1", ("--form", "causal", "--lookahead", "1", *FINAL)),
    ("la2", ("--form", "causal", "--lookahead", "2", *FINAL)),
    ("la4", ("--form", "causal", "--lookahead", "4", *FINAL)),
)

#: the bow-direction head's loss weight: bow direction is the weakest head (its cues, the dynamics
#: within a stroke, are small); weighting it 3 raised it and string on YTVF validation and test
BOW_WEIGHT = 3.0
#: the bowing/fingering stage trains twice as long as the motion stage, its learning rate on a cosine
#: decay: of the recipes tried, the lowest validation loss (2.85 against 3.02 for 3000 constant steps)
BF_STEPS = 6000
BF_SCHEDULE = "cosine"


def _py(*args: str) -> list[str]:
    return [sys.executable, "-m", *args]


def train_run(name: str, extra: tuple[str, ...], a) -> float:
    out = a.runs / name
    if (out / "motion.pt").exists() and (out / "log.json").exists():
        print(f"pipeline: {name}: trained already ({out}), kept", flush=True)
        return 0.0
    out.mkdir(parents=True, exist_ok=True)
    cmd = _py("offline_train.training.train", "--data", str(a.data), "--out", str(out), "--preset", "rt",
              "--steps", str(a.steps), "--val-every", str(a.val_every), "--threads", str(a.threads),
              "--balance", "source", "--bow-weight", str(a.bow_weight), "--bf-steps", str(a.bf_steps),
              "--bf-lr-schedule", a.bf_schedule, *extra)
    print(f"pipeline: {name}: {' '.join(cmd[2:])} (log {out / 'train.log'})", flush=True)
    t0 = time.perf_counter()
    with open(out / "train.log", "w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    if rc:
        raise SystemExit(f"pipeline: {name}: training failed (exit {rc}); see {out / 'train.log'}")
    return time.perf_counter() - t0


MODEL_FILES = {"default.onnx": ("--int8",), "default-fp32.onnx": ()}  # file → export options


def evaluate_cmd(a, out: Path, extra: tuple[str, ...] = (), sweep: bool = True) -> list[str]:
    """The evaluate command line (the exported model files included; the look-ahead sweep when ``sweep``)."""
    r = a.runs
    cmd = _py("offline_train.evaluation.evaluate", "--data", str(a.data), "--causal", str(r / "causal"),
              "--bidirectional", str(r / "bidirectional"),
              "--baseline", f"audio_lstm={r / 'audio_lstm'}",
              "--baseline", f"single_branch={r / 'single_branch'}",
              "--out", str(out), "--threads", "1", *extra)
    for name in MODEL_FILES:
        cmd += ["--model-file", f"{name}={r / name}"]
    if sweep:
        cmd += ["--latency-sweep", f"0={r / 'causal'}", f"1={r / 'la1'}", f"2={r / 'la2'}", f"4={r / 'la4'}"]
    return cmd


def real_md(res: dict) -> str:
    """The real-audio figures (:mod:`offline_train.evaluation.real_audio`) as a section of the model card."""
    rn, rp = res["real_notes"], res["real_phrases"]
    return ("## Real recordings (`default.eval.json`: `real_audio`)\n\n"
            f"| measured as the engine streams it | the model | the pitch rule |\n|---|---|---|\n"
            f"| real Iowa notes ({rn['n']}): string | {rn['string_acc']:.3f} | "
            f"{rn['rule_string_acc']:.3f} |\n"
            f"| … the {rn['n_held_out']} held out of the sampler | {rn['held_out_string_acc']:.3f} | "
            f"{rn['held_out_rule_string_acc']:.3f} |\n"
            f"| Coler2011 phrases ({rp['voiced_frames']} voiced frames): raw pitch accuracy | "
            f"{rp['raw_pitch_acc']:.3f} | – |\n"
            f"| … fingering–pitch consistency (±1 semitone) | {rp['consistency']:.3f} | – |\n"
            f"| … its ceiling: the voiced frames a violin (standard tuning) can play | "
            f"{rp['ceiling']:.3f} | – |\n"
            f"| … consistency on those frames | {rp['consistency_playable']:.3f} | – |\n\n")


def held_out_md(res: dict) -> str:
    """The held-out-timbre figures (:mod:`offline_train.evaluation.held_out_timbre`) for the model card."""
    p, g = res["pooled"], res["goals"]
    fa, q = p["frame_acc"], p["change_ratio"]
    rows = "".join(f"| {h} | {fa['engine'][h]:.3f} | {fa['network'][h]:.3f} | {fa['rule'][h]:.3f} | "
                   f"≥ {g['accuracy'][h]['target']:.3f} | {q['engine'][h]:.2f}× "
                   f"(≤ {g['change'][h]['max']}×) |\n"
                   for h in g["accuracy"])
    bow = fa["engine"]["bow"]
    return ("## The held-out timbre (`default.eval.json`: `held_out_timbre`)\n\n"
            f"{p['takes']} test takes, {p['minutes']:.0f} min, played by the sampler from the held-out real "
            "notes in the held-out real rooms; frame accuracy on labelled frames, and the emitted codes' "
            "change rate against the labels'.\n\n"
            "| head | the engine | the network's argmax | the pitch rule | goal (rule + 0.10) | changes |\n"
            "|---|---|---|---|---|---|\n" + rows
            + f"| bow | {bow:.3f} | {fa['network']['bow']:.3f} | {fa['rule']['bow']:.3f} | – | "
              f"{q['engine']['bow']:.2f}× |\n\n")


def measure_real(model: Path, out: Path, real: Path | None, held_out_timbre: Path,
                 jobs: int) -> tuple[dict | None, dict | None]:
    """``model`` (the int8 file) on the real recordings and on the held-out-timbre build, as their
    sections of ``default.eval.json`` (each None where its data is absent); their files go under ``out``."""
    real = real or default_data_root() / "real"
    real_res = None
    if (real / "iowa_violin").is_dir() and (real / "coler2011_violin").is_dir():
        print(f"pipeline: the engine on real recordings ({real}) → {out / 'real'}", flush=True)
        subprocess.check_call(_py("offline_train.evaluation.real_audio", "--model", str(model),
                                  "--real", str(real), "--out", str(out / "real")))
        real_res = json.loads((out / "real" / "real_audio.json").read_text())
    else:
        print(f"pipeline: no real recordings at {real}: the real-audio measurement is skipped", flush=True)
    hot_res = None
    if (held_out_timbre / "summary.json").is_file():
        res = out / "held_out_timbre.json"
        print(f"pipeline: the engine on the held-out timbre ({held_out_timbre}) → {res}", flush=True)
        subprocess.check_call(_py("offline_train.evaluation.held_out_timbre",
                                  "--data", str(held_out_timbre), "--model", str(model),
                                  "--jobs", str(max(1, jobs)), "--out", str(res)))
        hot_res = {k: v for k, v in json.loads(res.read_text()).items() if k != "per_take"}
    else:
        print(f"pipeline: no held-out-timbre build at {held_out_timbre}: that measurement is skipped",
              flush=True)
    return real_res, hot_res


_REAL_HEAD, _YTVF_HEAD = "## Real recordings", "## The YTVF test pieces"


def remeasure(ship: Path, out: Path, real: Path | None, held_out_timbre: Path, jobs: int) -> int:
    """The shipped ``default.onnx`` measured again on real audio and the held-out timbre with the engine as
    it is now (its decoder, its tracker: neither is in the model file), those two sections of
    ``default.eval.json`` and ``default.eval.md`` replaced, the rest (the test pieces, as trained) kept."""
    ev_path, md_path = ship / "default.eval.json", ship / "default.eval.md"
    for f in (ship / "default.onnx", ev_path, md_path):
        if not f.is_file():
            print(f"pipeline: --remeasure: expected {f} (a shipped model and its evaluation)",
                  file=sys.stderr)
            return 2
    md = md_path.read_text()
    if _REAL_HEAD not in md or _YTVF_HEAD not in md:
        print(f"pipeline: --remeasure: {md_path} has no '{_REAL_HEAD}' … '{_YTVF_HEAD}' sections to replace",
              file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    real_res, hot_res = measure_real(ship / "default.onnx", out, real, held_out_timbre, jobs)
    if real_res is None or hot_res is None:
        print("pipeline: --remeasure: both the real recordings and the held-out-timbre build are needed",
              file=sys.stderr)
        return 2
    ev = json.loads(ev_path.read_text())
    ev["real_audio"], ev["held_out_timbre"] = real_res, hot_res
    ev_path.write_text(json.dumps(ev, indent=1))
    head, tail = md[:md.index(_REAL_HEAD)], md[md.index(_YTVF_HEAD):]
    real_head, real_table = real_md(real_res).split("\n\n", 1)
    note = ("Re-measured after training by `python -m offline_train.pipeline --remeasure`, with the engine's "
            "decoder and pitch tracker as they are now (neither is in the model file); the test pieces below "
            "are as measured when the model was trained.\n\n")
    md_path.write_text(head + real_head + "\n\n" + note + real_table + held_out_md(hot_res) + tail)
    print(f"pipeline: re-measured {ship / 'default.onnx'}: real_audio and held_out_timbre in {ev_path} and "
          f"{md_path}", flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.pipeline",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/full"), help="a built dataset folder")
    ap.add_argument("--runs", type=Path, default=Path("runs/default"), help="folder for the run folders")
    ap.add_argument("--steps", type=int, default=3000, help="training steps of the motion stage")
    ap.add_argument("--bf-steps", type=int, default=BF_STEPS,
                    help="training steps of the bowing/fingering stage")
    ap.add_argument("--bf-schedule", choices=("constant", "cosine"), default=BF_SCHEDULE,
                    help="the bowing/fingering stage's learning-rate schedule")
    ap.add_argument("--val-every", type=int, default=1500)
    ap.add_argument("--bow-weight", type=float, default=BOW_WEIGHT,
                    help="weight of the bow-direction head in the bowing/fingering loss")
    ap.add_argument("--jobs", type=int, default=2, help="trainings at once")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per training")
    ap.add_argument("--dtw-stride", type=int, default=4, help="DTW on every n-th frame (exact DTW is O(T²))")
    ap.add_argument("--ship", type=Path, default=None, help="copy default.onnx + evaluation here")
    ap.add_argument("--real", type=Path, default=None,
                    help="the real recordings (iowa_violin/, coler2011_violin/) the shipped file is measured "
                         "on (default ../shared/data/real, else data/sources/real; skipped when absent)")
    ap.add_argument("--held-out-timbre", type=Path, default=Path("data/held_out_timbre"),
                    help="the held-out-timbre build the shipped file is measured on "
                         "(offline_train.dataset.build --held-out-timbre; skipped when absent)")
    ap.add_argument("--remeasure", action="store_true",
                    help="train nothing: measure the shipped default.onnx in --ship again on the real "
                         "recordings and the held-out timbre with the engine as it is now (after a change to "
                         "the decoder or the tracker), and replace those sections of its evaluation")
    a = ap.parse_args(argv)
    if a.remeasure:
        if a.ship is None:
            ap.error("--remeasure needs --ship DIR (where default.onnx and its evaluation are)")
        return remeasure(a.ship, a.runs / "remeasure", a.real, a.held_out_timbre, a.jobs)
    if not (a.data / "train").is_dir():
        ap.error(f"{a.data}: no train/ folder; build the data first (make data)")
    a.runs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        times = pool.map(lambda r: train_run(r[0], r[1], a), RUNS)
        secs = dict(zip([n for n, _ in RUNS], times, strict=True))
    train_wall = time.perf_counter() - t0
    for name, opts in MODEL_FILES.items():
        subprocess.check_call(_py("offline_train.training.export", str(a.runs / "causal"),
                                  "--out", str(a.runs / name), *opts))
    # the figures: the YTVF test pieces, every baseline and the look-ahead sweep, DTW on every
    # 4th frame; beside it, every test piece (TNUA and music21 too) without the pitch baseline (pYIN over
    # 5 h of audio) and the sweep, coarser DTW. Both at once, one thread each.
    stride = a.dtw_stride
    cmds = {"eval-ytvf": evaluate_cmd(a, a.runs / "eval-ytvf",
                                      ("--source", "ytvf", "--dtw-stride", str(stride))),
            "eval": evaluate_cmd(a, a.runs / "eval",
                                 ("--no-pitch-baseline", "--dtw-stride", str(4 * stride)), sweep=False)}
    procs = {}
    for name, cmd in cmds.items():
        log = a.runs / f"{name}.log"
        print(f"pipeline: evaluate → {a.runs / name} (log {log})", flush=True)
        with open(log, "w") as f:  # the child keeps its own copy of the handle
            procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
    for name, p in procs.items():
        if p.wait():
            raise SystemExit(f"pipeline: {name} failed (exit {p.returncode}); see {a.runs / name}.log")
    real_res, hot_res = measure_real(a.runs / "default.onnx", a.runs, a.real, a.held_out_timbre, a.jobs)
    timing = {"train_wall_s": round(train_wall, 1), "jobs": a.jobs, "threads": a.threads, "steps": a.steps,
              "bf_steps": a.bf_steps, "bf_schedule": a.bf_schedule,
              "run_s": {k: round(v, 1) for k, v in secs.items()},
              "total_s": round(time.perf_counter() - t0, 1)}
    (a.runs / "timing.json").write_text(json.dumps(timing, indent=2))
    print(f"pipeline: {json.dumps(timing)}", flush=True)
    if a.ship is not None:
        a.ship.mkdir(parents=True, exist_ok=True)
        for name in MODEL_FILES:
            shutil.copy(a.runs / name, a.ship / name)
        ev = json.loads((a.runs / "eval-ytvf" / "eval.json").read_text())
        if real_res is not None:
            ev["real_audio"] = real_res
        if hot_res is not None:
            ev["held_out_timbre"] = hot_res
        (a.ship / "default.eval.json").write_text(json.dumps(ev, indent=1))
        shutil.copy(a.runs / "eval" / "eval.json", a.ship / "default.eval-all.json")
        md = (a.runs / "eval" / "eval.md").read_text()
        md_y = (a.runs / "eval-ytvf" / "eval.md").read_text()
        kept = [name for name, s in secs.items() if not s]  # train_run gives 0 s for a kept run
        trained = ("the runs were trained by an earlier call (kept).\n\n" if len(kept) == len(secs) else
                   f"training wall time {train_wall / 60:.0f} min ({a.jobs} jobs × {a.threads} thread)"
                   + (f"; kept from an earlier call: {', '.join(kept)}" if kept else "") + ".\n\n")
        (a.ship / "default.eval.md").write_text(
            "# The default model's evaluation\n\n"
            f"Trained by `python -m offline_train.pipeline --data {a.data} --steps {a.steps} "
            f"--bf-steps {a.bf_steps} --bf-schedule {a.bf_schedule} --bow-weight {a.bow_weight:g}`; "
            + trained
            + (real_md(real_res) if real_res is not None else "")
            + (held_out_md(hot_res) if hot_res is not None else "")
            + f"## The YTVF test pieces (`default.eval.json`)\n\n{md_y}\n\n"
            f"## Every test piece: YTVF, TNUA, music21 (`default.eval-all.json`)\n\n{md}\n")
        print(f"pipeline: shipped {', '.join(MODEL_FILES)}, default.eval.json, default.eval.md to {a.ship}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
