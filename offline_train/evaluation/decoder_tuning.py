"""Choosing the fingering decoder's costs: stream a split once, then replay the decoder for many settings.

    python -m offline_train.evaluation.decoder_tuning --data DIR --model FILE.onnx --cache FILE.npz \\
        [--split validation] [--jobs J] [--limit N] [--seconds S] \\
        [--grid NAME=V1,V2,... ...] [--out FILE.json]

The decoder (:class:`realtime.fingering.FingeringDecoder`) reads, per frame, the heard pitch, its
confidence and the network's posteriors of the frame before; none of them depends on the decoder (the
bowing/fingering network hears only the audio). So a take is streamed through the engine once
(:func:`offline_train.evaluation.evaluate.stream_model_file`) and its labels, notes, posteriors, pitch
and the rule's answer are kept in ``--cache`` (made when missing, reused when it is there for the same
model and takes); each setting of the ``--grid`` (every combination of the values given) is then the
decoder alone over the cached frames, scored as :mod:`offline_train.evaluation.held_out_timbre` scores
the engine (frame accuracy, note accuracy and change ratios to the labels, per head). The replay is the
engine's own decoding, frame for frame (tested). ``--seconds`` keeps the first S seconds of each take.

Choose on a validation build (``offline_train.dataset.build ... --only-split validation --renderer
sampler``: kept notes, training rooms), never on the test split the goals are measured on.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from models import labels as L

from .held_out_timbre import GOAL_HEADS, decoder_config, load_streamable, pool, score_codes

CACHE_VERSION = 1


def stream_take(path: Path, stepper, seconds: float | None = None, rule: bool = True) -> dict:
    """One take streamed through the engine: what the decoder reads, the labels, and (``rule``) the rule's
    answer (pYIN over the take: 0.4 CPU s per s of audio, twenty times the engine)."""
    from .evaluate import pitch_lowest_position, stream_model_file

    take, audio, sr, mel, meta = load_streamable(path, stepper)
    source = meta["source"]
    n = len(take) if seconds is None else min(len(take), int(round(seconds * take.fps)))
    if n < len(take):  # notes past the end fall outside every frame and are not counted
        take = dataclasses.replace(take, mel=take.mel[:n], labels=take.labels[:n], joints=take.joints[:n])
    audio = audio[: int(round(n / take.fps * sr))]
    out = stream_model_file(stepper, take, audio, sr)
    notes = take.notes if take.notes is not None else np.zeros((0, 10))
    rec = {"name": take.name, "source": source, "fps": take.fps, "labels": np.asarray(take.labels, np.int8),
           "notes": np.asarray(notes), "pitch_hz": out.pitch_hz.astype(np.float32),
           "confidence": out.pitch_confidence.astype(np.float32), "engine": out.codes().astype(np.int8)}
    if rule:
        rec["rule"] = pitch_lowest_position(audio, sr, n, take.fps, mel=mel[:n]).astype(np.int8)
    for h in L.HEADS:
        rec[f"post_{h}"] = out.posteriors[h].astype(np.float32)
    return rec


def replay(rec: dict, decoder=None) -> np.ndarray:
    """(T, 4) codes the engine emits for a streamed take with the decoder's ``decoder`` settings: the bow as
    the network says, string/finger/position decoded from each frame's pitch and the frame before's
    posteriors (the engine's order, look-ahead 0)."""
    from realtime.fingering import FingeringDecoder

    dec = FingeringDecoder(rec["fps"], decoder)
    post = {h: rec[f"post_{h}"] for h in L.HEADS}
    prev = {h: np.eye(L.N_CLASSES[h], dtype=np.float32)[L.NONE[h]] for h in L.HEADS}
    f0, conf = rec["pitch_hz"], rec["confidence"]
    out = np.empty((len(f0), len(L.HEADS)), np.int8)
    bow = np.argmax(post["bow"], axis=1)
    for t in range(len(f0)):
        s, p, f = dec.push(float(f0[t]), float(conf[t]), prev)
        out[t] = (bow[t], s, f, p)
        prev = {h: post[h][t] for h in L.HEADS}
    return out


# ----------------------------------------------------------------------------- the cache
def _cache_key(model: Path, files: list[Path], seconds: float | None, rule: bool = True) -> str:
    st = Path(model).stat()
    return json.dumps({"v": CACHE_VERSION, "model": str(Path(model).resolve()), "size": st.st_size,
                       "mtime": int(st.st_mtime), "takes": [f.name for f in files], "seconds": seconds,
                       "rule": rule})


def save_cache(path: Path, key: str, recs: list[dict]) -> None:
    from realtime.record import save_npz

    arrays: dict = {"key": np.array(key), "n": np.array(len(recs))}
    for i, r in enumerate(recs):
        for k, v in r.items():
            arrays[f"{i}/{k}"] = np.asarray(v)
    save_npz(path, arrays)


def load_cache(path: Path, key: str) -> list[dict] | None:
    """The cached takes, or None when the cache is missing or of another model, takes or length."""
    if not Path(path).is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        if str(z["key"]) != key:
            return None
        recs: list[dict] = [{} for _ in range(int(z["n"]))]
        for name in z.files:
            if "/" in name:
                i, k = name.split("/", 1)
                v = z[name]
                recs[int(i)][k] = v.item() if v.ndim == 0 else v
    for r in recs:
        r["name"], r["source"], r["fps"] = str(r["name"]), str(r["source"]), int(r["fps"])
    return recs


_STEPPER = None


def _open(model: str) -> None:
    global _STEPPER
    from .evaluate import open_model_file

    _STEPPER = open_model_file(Path(model), 60)


def _stream_path(args: tuple[str, float | None, bool]) -> dict:
    return stream_take(Path(args[0]), _STEPPER, args[1], args[2])


def stream_all(data: Path, model: Path, *, split: str, cache: Path, jobs: int = 1, limit: int | None = None,
               seconds: float | None = None, rule: bool = True, log=print) -> list[dict]:
    """Every take of ``data/split`` streamed once (the first ``limit``, ``seconds`` of each; the rule's
    answer beside it when ``rule``), from ``cache`` when it holds them."""
    from .evaluate import EvalError

    files = sorted((Path(data) / split).glob("*.npz"))[:limit]
    if not files:
        raise EvalError(f"no {split} takes in {data}")
    key = _cache_key(model, files, seconds, rule)
    recs = load_cache(cache, key)
    if recs is not None:
        log(f"decoder_tuning: {len(recs)} takes from {cache}")
        return recs
    t0 = time.perf_counter()
    _open(str(model))
    items = [(str(f), seconds, rule) for f in files]
    recs = []
    it: Iterator[dict]
    if jobs <= 1:
        it = map(_stream_path, items)
        pool_ = None
    else:
        import multiprocessing as mp

        pool_ = mp.get_context("spawn").Pool(jobs, initializer=_open, initargs=(str(model),))
        it = pool_.imap(_stream_path, items)
    try:
        for i, r in enumerate(it):
            recs.append(r)
            took = time.perf_counter() - t0
            log(f"decoder_tuning: streamed {i + 1}/{len(files)} {r['name']} ({took:.0f} s)")
    finally:
        if pool_ is not None:
            pool_.close()
            pool_.join()
    save_cache(cache, key, recs)
    log(f"decoder_tuning: cached in {cache}")
    return recs


# ----------------------------------------------------------------------------- the grid
def settings_grid(specs: list[str]) -> list[dict[str, str]]:
    """``NAME=V1,V2`` strings → every combination, as ``{NAME: value}`` dicts (one empty dict: none)."""
    axes = []
    for spec in specs:
        name, sep, values = spec.partition("=")
        if not sep or not values:
            raise ValueError(f"grid {spec!r}: expected NAME=V1,V2,...")
        axes.append([(name.strip(), v.strip()) for v in values.split(",")])
    return [dict(c) for c in itertools.product(*axes)]


def score_setting(recs: list[dict], settings: dict[str, str]) -> dict:
    """The pooled figures (:func:`offline_train.evaluation.held_out_timbre.pool`) of one decoder setting."""
    cfg = decoder_config(settings)
    records = []
    for r in recs:
        notes = r["notes"] if len(r["notes"]) else None
        answers = {"engine": replay(r, cfg)}
        if "rule" in r:
            answers["rule"] = r["rule"]
        rec = score_codes(r["labels"], notes, r["fps"], answers)
        records.append({"name": r["name"], "source": r["source"], **rec})
    return pool(records)


def summary_row(settings: dict, p: dict) -> dict:
    fa, q = p["frame_acc"], p["change_ratio"]
    return {"settings": settings,
            "frame_acc": {h: fa["engine"][h] for h in GOAL_HEADS},
            "rule_frame_acc": {h: fa["rule"][h] for h in GOAL_HEADS} if "rule" in fa else None,
            "note_acc": {h: p["note_acc"]["engine"][h] for h in GOAL_HEADS},
            "change_ratio": {h: q["engine"][h] for h in GOAL_HEADS}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.decoder_tuning",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a built dataset (a validation build)")
    ap.add_argument("--model", type=Path, required=True, help="a streaming model file (.onnx)")
    ap.add_argument("--cache", type=Path, required=True, help="the streamed takes (made when missing)")
    ap.add_argument("--split", default="validation")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N takes")
    ap.add_argument("--seconds", type=float, default=None, metavar="S", help="the first S seconds of each")
    ap.add_argument("--grid", nargs="*", default=[], metavar="NAME=V1,V2",
                    help="decoder settings to try (realtime.fingering.DecoderConfig fields); every "
                         "combination; none: the engine's default alone")
    ap.add_argument("--no-rule", action="store_true",
                    help="leave the pitch rule out (its pYIN costs twenty times the engine)")
    ap.add_argument("--out", type=Path, default=None, help="JSON of every setting's figures")
    a = ap.parse_args(argv)
    from .evaluate import EvalError

    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    try:
        grid = settings_grid(a.grid)
        for g in grid:
            decoder_config(g)  # every setting checked before the streaming
        recs = stream_all(a.data, a.model, split=a.split, cache=a.cache, jobs=a.jobs, limit=a.limit,
                          seconds=a.seconds, rule=not a.no_rule, log=log)
    except (EvalError, ValueError) as e:
        print(f"decoder_tuning: error: {e}", file=sys.stderr)
        return 2
    minutes = sum(len(r["labels"]) / r["fps"] for r in recs) / 60
    print(f"decoder_tuning: {len(recs)} takes, {minutes:.1f} min of {a.data / a.split}, {len(grid)} settings")
    print(f"  {'settings':<44} " + " ".join(f"{h[:3] + ' acc':>8}" for h in GOAL_HEADS) + "  "
          + " ".join(f"{h[:3] + ' chg×':>8}" for h in GOAL_HEADS))
    rows = []
    for g in grid:
        row = summary_row(g, score_setting(recs, g))
        rows.append(row)
        name = " ".join(f"{k}={v}" for k, v in g.items()) or "(default)"
        print(f"  {name:<44} " + " ".join(f"{row['frame_acc'][h]:>8.3f}" for h in GOAL_HEADS) + "  "
              + " ".join(f"{row['change_ratio'][h]:>8.2f}" for h in GOAL_HEADS), flush=True)
    r0 = rows[0]["rule_frame_acc"]
    if r0 is not None:
        print("  rule (lowest position)" + " " * 23 + " ".join(f"{r0[h]:>8.3f}" for h in GOAL_HEADS))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"data": str(a.data / a.split), "model": str(a.model), "takes": len(recs),
                                     "minutes": round(minutes, 2), "rows": rows}, indent=1))
        print(f"decoder_tuning: {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
