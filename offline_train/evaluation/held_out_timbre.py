"""The held-out-timbre measurement (issue 14): a model file, as the engine streams it, on a held-out timbre.

    python -m offline_train.evaluation.held_out_timbre --data DIR --model FILE.onnx \\
        [--split test] [--source ytvf|tnua|music21] [--out FILE.json] [--jobs J] [--limit N] \\
        [--decoder NAME=VALUE ...]

``DIR`` is a build made with ``python -m offline_train.dataset.build ... --held-out-timbre``: the test
split's pieces, every take played by the sampler from the held-out real notes only, in the held-out real
rooms only (``summary.json``: ``"held_out_timbre": true``; another build is scored too, with a warning).
Every take is streamed through :class:`realtime.engine.Engine` exactly as the engine streams live input
(:func:`offline_train.evaluation.evaluate.stream_model_file`: features, the heard pitch, the fingering
decoder, the model's states carried), and scored against the take's labels:

- **frame accuracy** per head on the frames whose label (of that head) is not "none", pooled over the
  frames of every take, of three answers: ``engine`` (the codes the engine emits: string, finger and
  position decoded), ``network`` (the argmax of the network's own posteriors, before the decoder) and
  ``rule`` (:func:`~offline_train.evaluation.evaluate.pitch_lowest_position`, pYIN and the
  lowest-position rule, on the same audio);
- **note accuracy** per head (:func:`offline_train.evaluation.metrics.note_accuracy`: each note's majority
  code over its frames against the note's own code, the build's ``notes`` table), pooled over notes;
- **change rate** per head: changes per second (frame *t*'s code differs from frame *t* − 1's, "none"
  included, summed over takes and divided by their total length) of the labels and of each answer, and
  each answer's ratio to the labels' rate; ``playing`` counts only changes between two codes that are
  not "none".

Goals (issue 14): the engine's string, position and finger frame accuracy each at least the rule's
+ :data:`ACC_MARGIN`, and its emitted string, position and finger change rates each at most
:data:`CHANGE_RATIO_MAX` × the labels'. The figures are printed, per source too, and written as JSON
(``--out``, default ``DIR/held_out_timbre.json``) with one record per take.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from models import labels as L

ANSWERS = ("engine", "network", "rule")
GOAL_HEADS = ("string", "position", "finger")
ACC_MARGIN = 0.10  # the engine's accuracy must beat the rule's by this (issue 14)
CHANGE_RATIO_MAX = 1.25  # the engine's change rate at most this × the labels' (issue 14)
NONE_CODES = np.array([L.NONE[h] for h in L.HEADS])


# ----------------------------------------------------------------------------- one take
def changes(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per head of (T, 4) codes: the number of frames whose code differs from the frame before, and the
    number of those between two codes that are not "none"; (4,) int64 each."""
    c = np.asarray(codes, dtype=np.int64)
    if len(c) < 2:
        return np.zeros(len(L.HEADS), np.int64), np.zeros(len(L.HEADS), np.int64)
    diff = c[1:] != c[:-1]
    playing = diff & (c[1:] != NONE_CODES) & (c[:-1] != NONE_CODES)
    return diff.sum(axis=0), playing.sum(axis=0)


def network_codes(posteriors: dict[str, np.ndarray]) -> np.ndarray:
    """(T, 4) int8: the argmax of each head's posteriors (the network's own answer, before the decoder)."""
    return np.stack([np.argmax(posteriors[h], axis=1) for h in L.HEADS], axis=1).astype(np.int8)


def score_codes(labels: np.ndarray, notes: np.ndarray | None, fps: int, answers: dict[str, np.ndarray]
                ) -> dict:
    """The counts of one take: frames counted and correct, notes counted and correct, changes (all and
    while playing) of the labels and of every answer (:data:`ANSWERS` order), per head."""
    from . import metrics as M

    lab = L.check_labels(labels).astype(np.int64)
    counted = lab != NONE_CODES
    rec: dict = {"frames": len(lab), "seconds": len(lab) / fps,
                 "counted": {h: int(counted[:, i].sum()) for i, h in enumerate(L.HEADS)},
                 "correct": {}, "notes": {}, "note_correct": {}, "changes": {}, "playing_changes": {}}
    ch, pl = changes(lab)
    rec["changes"]["labels"] = dict(zip(L.HEADS, map(int, ch), strict=True))
    rec["playing_changes"]["labels"] = dict(zip(L.HEADS, map(int, pl), strict=True))
    for who, codes in answers.items():
        c = L.check_labels(codes).astype(np.int64)
        if c.shape != lab.shape:
            raise ValueError(f"{who}: codes of shape {c.shape} for labels of shape {lab.shape}")
        rec["correct"][who] = {h: int(((c[:, i] == lab[:, i]) & counted[:, i]).sum())
                               for i, h in enumerate(L.HEADS)}
        ch, pl = changes(c)
        rec["changes"][who] = dict(zip(L.HEADS, map(int, ch), strict=True))
        rec["playing_changes"][who] = dict(zip(L.HEADS, map(int, pl), strict=True))
        if notes is not None and len(notes):
            na = M.note_accuracy(c, notes, fps)
            rec["notes"] = {h: int(na["n"][h]) for h in L.HEADS}
            rec["note_correct"][who] = {h: int(round(na["acc"][h] * na["n"][h])) if na["n"][h] else 0
                                        for h in L.HEADS}
    return rec


_STEPPER = None  # one per worker process
_DECODER = None  # the fingering decoder's settings (a DecoderConfig; None: the engine's default)


def _open(model: str, decoder=None) -> None:
    global _STEPPER, _DECODER
    from .evaluate import open_model_file

    _STEPPER = open_model_file(Path(model), 60)
    _DECODER = decoder


def decoder_config(settings: list[str] | dict | None):
    """``NAME=VALUE`` strings (or a dict) → a :class:`realtime.fingering.DecoderConfig`; None when empty."""
    import dataclasses

    from realtime.fingering import DecoderConfig

    if not settings:
        return None
    if not isinstance(settings, dict):
        d = {}
        for item in settings:
            name, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"decoder setting {item!r}: expected NAME=VALUE")
            d[name.strip()] = value
        settings = d
    names = {f.name for f in dataclasses.fields(DecoderConfig)}
    kw = {}
    for name, value in settings.items():
        if name not in names:
            raise ValueError(f"decoder setting {name!r}: not one of {', '.join(sorted(names))}")
        try:
            kw[name] = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"decoder setting {name}={value!r}: not a number") from None
    return DecoderConfig(**kw)


def load_streamable(path: Path, stepper):
    """A built take with what the engine hears of it: ``(take, audio, sr, mel, meta)``, ``meta`` its
    source, sound, room and piece; checked against the model's frame rate."""
    from offline_train.training.data import load_take

    from .evaluate import EvalError

    take = load_take(Path(path))
    if stepper.fps != take.fps:
        raise EvalError(f"{path}: a {take.fps} fps take for a {stepper.fps} fps model")
    with np.load(path, allow_pickle=False) as z:
        if "audio" not in z.files:
            raise EvalError(f"{path}: no audio; the engine is scored on audio, as it hears it")
        audio, sr = z["audio"].astype(np.float32), int(z["sr"])
        mel = z["mel"].astype(np.float32)
        meta = {k: str(z[k]) if k in z.files else "" for k in ("source", "sound", "room", "piece")}
    return take, audio, sr, mel, meta


def score_take(path: Path, stepper=None, decoder=None) -> dict:
    """Stream one built take through the engine and score it (:func:`score_codes`) beside the rule;
    ``decoder``: the fingering decoder's settings (default those given to :func:`_open`, else the
    engine's)."""
    from .evaluate import EvalError, pitch_lowest_position, stream_model_file

    st = stepper if stepper is not None else _STEPPER
    if st is None:
        raise EvalError("no model file is open (call _open(MODEL) first, or pass stepper=)")
    take, audio, sr, mel, meta = load_streamable(path, st)
    out = stream_model_file(st, take, audio, sr, decoder=decoder if decoder is not None else _DECODER)
    answers = {"engine": out.codes(), "network": network_codes(out.posteriors),
               "rule": pitch_lowest_position(audio, sr, len(take), take.fps, mel=mel)}
    rec = score_codes(take.labels, take.notes, take.fps, answers)
    return {"name": take.name, **meta, **rec}


def _score_path(path: str) -> dict:
    return score_take(Path(path))


# ----------------------------------------------------------------------------- pooling
def pool(records: list[dict]) -> dict:
    """Pooled figures of take records: frame and note accuracy, change rates and ratios, per head."""
    heads = L.HEADS
    seconds = sum(r["seconds"] for r in records)
    counted = {h: sum(r["counted"][h] for r in records) for h in heads}
    notes = {h: sum(r["notes"].get(h, 0) for r in records) for h in heads}
    out: dict = {"takes": len(records), "minutes": round(seconds / 60, 2), "frames": counted, "notes": notes,
                 "frame_acc": {}, "note_acc": {}, "change_rate": {}, "playing_change_rate": {},
                 "change_ratio": {}, "playing_change_ratio": {}}

    def ratio(a: float, b: float) -> float | None:
        return round(a / b, 4) if b else None

    for kind, key in (("change_rate", "changes"), ("playing_change_rate", "playing_changes")):
        out[kind]["labels"] = {h: round(sum(r[key]["labels"][h] for r in records) / seconds, 4)
                               if seconds else None for h in heads}
    for who in ANSWERS:
        if not all(who in r["correct"] for r in records):
            continue
        out["frame_acc"][who] = {h: ratio(sum(r["correct"][who][h] for r in records), counted[h])
                                 for h in heads}
        out["note_acc"][who] = {h: ratio(sum(r["note_correct"].get(who, {}).get(h, 0) for r in records),
                                         notes[h]) for h in heads}
        for kind, key, rkind in (("change_rate", "changes", "change_ratio"),
                                 ("playing_change_rate", "playing_changes", "playing_change_ratio")):
            n = {h: sum(r[key][who][h] for r in records) for h in heads}
            out[kind][who] = {h: round(n[h] / seconds, 4) if seconds else None for h in heads}
            lab = {h: sum(r[key]["labels"][h] for r in records) for h in heads}
            out[rkind][who] = {h: ratio(n[h], lab[h]) for h in heads}
    return out


def goals(p: dict) -> dict:
    """Issue 14's goals on pooled figures: accuracy ≥ rule + :data:`ACC_MARGIN`, change ratio ≤
    :data:`CHANGE_RATIO_MAX`, per head of :data:`GOAL_HEADS`."""
    acc, chg = {}, {}
    for h in GOAL_HEADS:
        e, r = p["frame_acc"]["engine"][h], p["frame_acc"]["rule"][h]
        target = None if r is None else round(r + ACC_MARGIN, 4)
        acc[h] = {"engine": e, "rule": r, "target": target,
                  "met": bool(e is not None and target is not None and e >= target)}
        q = p["change_ratio"]["engine"][h]
        chg[h] = {"ratio": q, "max": CHANGE_RATIO_MAX, "met": bool(q is not None and q <= CHANGE_RATIO_MAX)}
    return {"accuracy": acc, "change": chg, "all_met": all(g["met"] for g in (*acc.values(), *chg.values()))}


# ----------------------------------------------------------------------------- report
def _f(v, d: int = 3) -> str:
    return "–" if v is None else f"{v:.{d}f}"


def report_lines(res: dict) -> list[str]:
    p, g = res["pooled"], res["goals"]
    b = res["build"]
    lines = [f"held_out_timbre: {p['takes']} takes, {p['minutes']:.1f} min of {res['data']} "
             f"(sampler notes: {b['sampler_notes']}, rooms: {b['rooms']} {b['rooms_used']}; "
             f"held-out-timbre build: {b['held_out_timbre']})",
             "held_out_timbre: frame accuracy (frames whose label is not none)",
             f"  {'head':<9} {'frames':>8} {'engine':>7} {'network':>8} {'rule':>6}   "
             f"goal (rule + {ACC_MARGIN})"]
    for h in L.HEADS:
        fa = p["frame_acc"]
        goal = ""
        if h in g["accuracy"]:
            goal = f"≥ {_f(g['accuracy'][h]['target'])} {'met' if g['accuracy'][h]['met'] else 'NOT met'}"
        lines.append(f"  {h:<9} {p['frames'][h]:>8} {_f(fa['engine'][h]):>7} {_f(fa['network'][h]):>8} "
                     f"{_f(fa['rule'][h]):>6}   {goal}")
    lines.append("held_out_timbre: note accuracy (majority code over each note's frames)")
    lines.append(f"  {'head':<9} {'notes':>8} {'engine':>7} {'network':>8} {'rule':>6}")
    for h in L.HEADS:
        na = p["note_acc"]
        lines.append(f"  {h:<9} {p['notes'][h]:>8} {_f(na['engine'][h]):>7} {_f(na['network'][h]):>8} "
                     f"{_f(na['rule'][h]):>6}")
    lines.append("held_out_timbre: code changes per second (× the labels' rate); playing: between two "
                 "codes that are not none")
    lines.append(f"  {'head':<9} {'labels':>7} {'engine':>14} {'network':>14} {'rule':>14}   "
                 f"goal (engine ≤ {CHANGE_RATIO_MAX}×)   playing: labels, engine ×")
    cr, q = p["change_rate"], p["change_ratio"]
    for h in L.HEADS:
        cells = [f"{_f(cr[w][h], 2)} ({_f(q[w][h], 2)}×)" for w in ANSWERS]
        goal = ""
        if h in g["change"]:
            goal = f"{'met' if g['change'][h]['met'] else 'NOT met':<8}"
        lines.append(f"  {h:<9} {_f(cr['labels'][h], 2):>7} {cells[0]:>14} {cells[1]:>14} {cells[2]:>14}   "
                     f"{goal:<24}   {_f(p['playing_change_rate']['labels'][h], 2)}, "
                     f"{_f(p['playing_change_ratio']['engine'][h], 2)}×")
    for src, s in res["by_source"].items():
        fa, q = s["frame_acc"], s["change_ratio"]
        lines.append(f"held_out_timbre: {src} ({s['takes']} takes, {s['minutes']:.1f} min): "
                     + ", ".join(f"{h} {_f(fa['engine'][h])} (rule {_f(fa['rule'][h])}, "
                                 f"changes {_f(q['engine'][h], 2)}×)" for h in GOAL_HEADS))
    lines.append(f"held_out_timbre: goals {'all met' if g['all_met'] else 'not all met'}")
    return lines


def build_info(data: Path) -> dict:
    """What ``summary.json`` says the build is (empty fields when it has none)."""
    path = Path(data) / "summary.json"
    s = json.loads(path.read_text()) if path.is_file() else {}
    au = s.get("audio") or {}
    return {"held_out_timbre": bool(s.get("held_out_timbre", False)),
            "sampler_notes": (au.get("sampler") or {}).get("notes_played", "?"),
            "rooms": (au.get("rooms") or {}).get("kind", "?"),
            "rooms_used": (au.get("rooms") or {}).get("used", [])}


def evaluate(data: Path, model: Path, *, split: str = "test", source: str = "", jobs: int = 1,
             limit: int | None = None, decoder=None, log=print) -> dict:
    """Score every take of ``data/split`` (of ``source`` only, when given; the first ``limit``);
    ``decoder``: the fingering decoder's settings (a DecoderConfig; default the engine's)."""
    from .evaluate import EvalError

    files = sorted((Path(data) / split).glob("*.npz"))
    if source:
        keep = []
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                if str(z["source"]) == source:
                    keep.append(f)
        files = keep
    if limit is not None:
        files = files[:limit]
    if not files:
        raise EvalError(f"no {split} takes{' from ' + source if source else ''} in {data}")
    records: list[dict] = []
    t0 = time.perf_counter()
    if jobs <= 1:
        _open(str(model), decoder)
        for i, f in enumerate(files):
            records.append(score_take(f))
            log(f"held_out_timbre: {i + 1}/{len(files)} {f.stem} ({time.perf_counter() - t0:.0f} s)")
    else:
        import multiprocessing as mp

        _open(str(model))  # checked here first: a bad file is one clear error
        ctx = mp.get_context("spawn")
        with ctx.Pool(jobs, initializer=_open, initargs=(str(model), decoder)) as workers:
            for i, r in enumerate(workers.imap(_score_path, [str(f) for f in files])):
                records.append(r)
                log(f"held_out_timbre: {i + 1}/{len(files)} {r['name']} ({time.perf_counter() - t0:.0f} s)")
    pooled = pool(records)
    by_source = {s: pool([r for r in records if r["source"] == s])
                 for s in sorted({r["source"] for r in records})}
    import dataclasses

    from realtime.fingering import DecoderConfig

    dec = dataclasses.asdict(decoder if decoder is not None else DecoderConfig())
    return {"data": str(Path(data) / split), "model": str(model), "build": build_info(data), "decoder": dec,
            "pooled": pooled,
            "goals": goals(pooled), "by_source": by_source, "elapsed_s": round(time.perf_counter() - t0, 1),
            "per_take": records}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.held_out_timbre",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True,
                    help="a held-out-timbre build (offline_train.dataset.build --held-out-timbre)")
    ap.add_argument("--model", type=Path, required=True, help="a streaming model file (.onnx)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", default="", help="only takes of this source (default: all)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON of the figures (default DATA/held_out_timbre.json)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N takes")
    ap.add_argument("--decoder", nargs="+", default=[], metavar="NAME=VALUE",
                    help="fingering decoder settings (realtime.fingering.DecoderConfig fields, e.g. "
                         "crossing=3 shift=4; default the engine's)")
    a = ap.parse_args(argv)
    from .evaluate import EvalError

    try:
        decoder = decoder_config(a.decoder)
    except ValueError as e:
        print(f"held_out_timbre: error: {e}", file=sys.stderr)
        return 2

    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    info = build_info(a.data)
    if not info["held_out_timbre"]:
        log(f"held_out_timbre: warning: {a.data}/summary.json does not mark a held-out-timbre build "
            "(offline_train.dataset.build --held-out-timbre); scoring it anyway")
    try:
        res = evaluate(a.data, a.model, split=a.split, source=a.source, jobs=a.jobs, limit=a.limit,
                       decoder=decoder, log=log)
    except (EvalError, ValueError) as e:
        print(f"held_out_timbre: error: {e}", file=sys.stderr)
        return 2
    out = a.out or a.data / "held_out_timbre.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    for line in report_lines(res):
        print(line)
    print(f"held_out_timbre: {out} ({res['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
