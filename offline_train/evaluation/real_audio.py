"""The engine on real violin recordings: what a model file hears in real notes and real phrases.

    python -m offline_train.evaluation.real_audio --model models/pretrained/default.onnx \\
        [--real ../shared/data/real] [--holdout every-3] [--out runs/real] [--plot docs/images]

Everything runs as the engine streams it (:func:`offline_train.evaluation.evaluate.stream_model_file`:
features, the heard pitch, the decoded fingering, the model's states), on real audio only:

- ``real_notes``: the 58 Iowa notes (``real/iowa_violin``), each played on a known string. A note's
  string is the engine's most frequent string code over the frames it heard a pitch in; the pitch
  rule beside it (the lowest-position rule on the note's heard pitch, DESIGN.md §11's baseline) and
  the same on the held-out subset of the sampler (``--holdout``, the build's default: notes no
  training take was rendered from), so that every figure for held-out notes comes from a model that
  never heard that note's file.
- ``real_phrases``: the 7 Coler2011 phrases (``real/coler2011_violin``, never used in training) with
  their f0: the tracker's raw pitch accuracy (the engine's f0 within 50 cents of the shipped f0, on
  the frames the reference calls voiced, put on the engine's 60 fps grid) and the fingering–pitch
  consistency (the emitted string/position/finger plays the reference f0's nearest semitone within
  ±1; "none" counts as wrong), per phrase and pooled.

``--plot`` draws the per-string confusion on the real notes and one phrase: reference f0, heard f0,
and the emitted fingering's pitch range.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from models import fingering as FG
from models import labels as L
from offline_train.fetch import default_data_root

from .evaluate import stream_audio

STRING_NAMES = L.CLASSES["string"]  # E A D G none
FPS_GRID_TOL_S = 0.006  # a reference f0 frame within this of an engine frame's instant marks it voiced


def _audio(path: Path) -> tuple[np.ndarray, int]:
    import soundfile as sf

    x, sr = sf.read(str(path), dtype="float32", always_2d=True)
    return x.mean(axis=1), int(sr)


# ----------------------------------------------------------------------------- real notes
def note_string(codes: np.ndarray, pitch_hz: np.ndarray) -> int:
    """The string a note was heard on: the most frequent string code over the frames with a heard pitch
    (all playing frames when none was heard); "none" when the engine never played."""
    s = codes[:, 1]
    frames = (pitch_hz > 0) & (s != L.NONE["string"])
    if not frames.any():
        frames = s != L.NONE["string"]
    if not frames.any():
        return L.NONE["string"]
    return int(np.bincount(s[frames], minlength=5).argmax())


def rule_string(pitch_hz: np.ndarray) -> int:
    """The lowest-position rule's string for the note's heard pitch (median over voiced frames)."""
    from offline_train.dataset.planner import lowest_position_fingering

    voiced = pitch_hz[pitch_hz > 0]
    if not voiced.size:
        return L.NONE["string"]
    midi = int(round(69 + 12 * np.log2(np.median(voiced) / 440.0)))
    try:
        return lowest_position_fingering(midi)[0]
    except ValueError:
        return L.NONE["string"]


def real_notes(stepper, root: Path, held_out: tuple[str, ...], log=print, decoder=None) -> dict:
    import csv

    rows = list(csv.DictReader((root / "notes.csv").open()))
    per_note = []
    for i, r in enumerate(rows):
        audio, sr = _audio(root / r["file"])
        out = stream_audio(stepper, audio, sr, decoder=decoder)
        pitch = out.pitch_hz
        got, rule = note_string(out.codes(), pitch), rule_string(pitch)
        per_note.append({"file": r["file"], "string": r["string"], "midi": int(r["midi"]),
                         "engine": STRING_NAMES[got], "rule": STRING_NAMES[rule],
                         "held_out": r["file"] in held_out})
        log(f"real_notes: {i + 1}/{len(rows)} {r['file']}: {r['string']} → engine {STRING_NAMES[got]}, "
            f"rule {STRING_NAMES[rule]}")
    return {"notes": per_note, **_note_scores(per_note)}


def _note_scores(per_note: list[dict]) -> dict:
    def acc(sel, key):
        return round(float(np.mean([n[key] == n["string"] for n in sel])), 4) if sel else None

    held = [n for n in per_note if n["held_out"]]
    confusion = {s: {t: sum(1 for n in per_note if n["string"] == s and n["engine"] == t)
                     for t in STRING_NAMES} for s in STRING_NAMES[:4]}
    return {"n": len(per_note), "n_held_out": len(held), "string_acc": acc(per_note, "engine"),
            "rule_string_acc": acc(per_note, "rule"), "held_out_string_acc": acc(held, "engine"),
            "held_out_rule_string_acc": acc(held, "rule"), "confusion": confusion}


# ----------------------------------------------------------------------------- real phrases
def reference_on_grid(ref: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The reference f0 (rows time s, f0 Hz; voiced frames only) at the engine frames' instants: the
    interpolated f0 where a reference frame lies within :data:`FPS_GRID_TOL_S`, else 0 (unvoiced)."""
    if not len(ref):
        return np.zeros(len(times))
    idx = np.clip(np.searchsorted(ref[:, 0], times), 0, len(ref) - 1)
    near = np.minimum(np.abs(ref[idx, 0] - times), np.abs(ref[np.maximum(idx - 1, 0), 0] - times))
    f0 = np.interp(times, ref[:, 0], ref[:, 1])
    return np.where(near <= FPS_GRID_TOL_S, f0, 0.0)


def consistent(codes: np.ndarray, ref_hz: np.ndarray) -> np.ndarray:
    """Per frame: the emitted (string, position, finger) can play the reference's nearest semitone ±1."""
    out = np.zeros(len(codes), bool)
    for i, (c, f) in enumerate(zip(codes, ref_hz, strict=True)):
        if f > 0 and c[1] != L.NONE["string"]:
            n = int(round(69 + 12 * np.log2(f / 440.0)))
            out[i] = bool(FG.pitches_of(c[1], c[3], c[2]) & {n - 1, n, n + 1})
    return out


def playable(ref_hz: np.ndarray) -> np.ndarray:
    """Per frame: the reference is voiced and its nearest semitone ±1 reaches the violin's range (open G
    to the top of the E string) in standard tuning, so that some fingering can be consistent with it."""
    f = np.asarray(ref_hz, np.float64)
    n = np.round(69 + 12 * np.log2(np.maximum(f, 1e-9) / 440.0))
    return (f > 0) & (n >= L.VIOLIN_LOWEST_MIDI - 1) & (n <= L.VIOLIN_HIGHEST_MIDI + 1)


def real_phrases(stepper, root: Path, log=print, decoder=None) -> dict:
    """Per phrase and pooled over the voiced frames: raw pitch accuracy, consistency, and the ceiling of
    consistency (the share of voiced frames some violin fingering can play, :func:`playable`) with the
    consistency on those frames alone."""
    per = {}
    tot = {"voiced": 0, "rpa": 0, "consistency": 0, "playable": 0, "playable_consistent": 0}
    for wav in sorted(root.glob("violin_*.flac"), key=lambda p: int(p.stem.split("_")[1])):
        audio, sr = _audio(wav)
        out = stream_audio(stepper, audio, sr, decoder=decoder)
        pitch = out.pitch_hz
        ref = np.loadtxt(wav.with_suffix(".f0.csv"), delimiter=",", ndmin=2)
        r = reference_on_grid(ref, out.time)
        v = r > 0
        good = v & (pitch > 0) & (np.abs(1200 * np.log2(np.maximum(pitch, 1e-9) / np.maximum(r, 1e-9))) < 50)
        cons = consistent(out.codes(), r)
        ok = playable(r)
        per[wav.stem] = {"voiced_frames": int(v.sum()),
                         "raw_pitch_acc": round(float(good.sum() / max(v.sum(), 1)), 4),
                         "consistency": round(float(cons[v].mean()) if v.any() else 0.0, 4),
                         "ceiling": round(float(ok.sum() / max(v.sum(), 1)), 4),
                         "consistency_playable": round(float(cons[ok].mean()) if ok.any() else 0.0, 4)}
        tot["voiced"] += int(v.sum())
        tot["rpa"] += int(good.sum())
        tot["consistency"] += int(cons[v].sum())
        tot["playable"] += int(ok.sum())
        tot["playable_consistent"] += int(cons[ok].sum())
        log(f"real_phrases: {wav.stem}: {per[wav.stem]}")
    n = max(tot["voiced"], 1)
    return {"phrases": per, "voiced_frames": tot["voiced"], "raw_pitch_acc": round(tot["rpa"] / n, 4),
            "consistency": round(tot["consistency"] / n, 4), "playable_frames": tot["playable"],
            "ceiling": round(tot["playable"] / n, 4),
            "consistency_playable": round(tot["playable_consistent"] / max(tot["playable"], 1), 4)}


# ----------------------------------------------------------------------------- plots
def plot(res: dict, stepper, phrase: Path, out: Path, decoder=None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    conf = res["real_notes"]["confusion"]
    m = np.array([[conf[s][t] for t in STRING_NAMES] for s in STRING_NAMES[:4]], float)
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    ax.imshow(m / np.maximum(m.sum(1, keepdims=True), 1), cmap="Blues", vmin=0, vmax=1)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", fontsize=9)
    ax.set_xticks(range(5), STRING_NAMES)
    ax.set_yticks(range(4), STRING_NAMES[:4])
    ax.set_xlabel("string the engine heard")
    ax.set_ylabel("string played")
    rn = res["real_notes"]
    ax.set_title(f"real Iowa notes: engine {rn['string_acc']:.2f}, pitch rule {rn['rule_string_acc']:.2f}",
                 fontsize=9)
    fig.tight_layout()
    paths.append(out / "real_notes_confusion.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    audio, sr = _audio(phrase)
    o = stream_audio(stepper, audio, sr, decoder=decoder)
    pitch = o.pitch_hz
    ref = reference_on_grid(np.loadtxt(phrase.with_suffix(".f0.csv"), delimiter=",", ndmin=2), o.time)
    codes = o.codes()
    lo = np.array([min(FG.pitches_of(c[1], c[3], c[2]) or {np.nan}) for c in codes], float)
    hi = np.array([max(FG.pitches_of(c[1], c[3], c[2]) or {np.nan}) for c in codes], float)
    midi = lambda f: np.where(f > 0, 69 + 12 * np.log2(np.maximum(f, 1e-9) / 440.0), np.nan)  # noqa: E731
    fig, ax = plt.subplots(2, 1, figsize=(9, 4.6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax[0].fill_between(o.time, lo - 0.5, hi + 0.5, color="tab:green", alpha=0.25, step="mid",
                       label="pitches the emitted fingering plays")
    ax[0].plot(o.time, midi(ref), color="black", lw=2.2, label="reference f0 (shipped)")
    ax[0].plot(o.time, midi(pitch), color="tab:orange", lw=1.0, label="heard f0 (engine)")
    ax[0].set_ylabel("MIDI")
    ax[0].legend(fontsize=7, loc="upper right")
    ph = res["real_phrases"]["phrases"][phrase.stem]
    ax[0].set_title(f"{phrase.stem}: raw pitch accuracy {ph['raw_pitch_acc']:.3f}, fingering–pitch "
                    f"consistency {ph['consistency']:.3f}", fontsize=9)
    s = codes[:, 1].astype(float)
    s[s == L.NONE["string"]] = np.nan
    ax[1].step(o.time, s, where="mid", color="tab:blue")
    ax[1].set_yticks(range(4), STRING_NAMES[:4])
    ax[1].set_ylabel("string")
    ax[1].set_xlabel("s")
    fig.tight_layout()
    paths.append(out / "real_phrase.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.real_audio",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="a streaming model file (.onnx)")
    ap.add_argument("--real", type=Path, default=None, help="folder with iowa_violin/ and coler2011_violin/ "
                    "(default ../shared/data/real, else data/sources/real)")
    ap.add_argument("--holdout", default="every-3", help="the sampler's held-out notes (the build's setting)")
    ap.add_argument("--out", type=Path, default=Path("runs/real"))
    ap.add_argument("--plot", type=Path, default=None, help="folder for the two pictures")
    ap.add_argument("--decoder", nargs="+", default=[], metavar="NAME=VALUE",
                    help="fingering decoder settings (realtime.fingering.DecoderConfig fields; default the "
                         "engine's)")
    a = ap.parse_args(argv)
    from offline_train.dataset.render.sampler import resolve_sampler_holdout

    from .evaluate import EvalError, open_model_file
    from .held_out_timbre import decoder_config

    root = a.real or default_data_root() / "real"
    try:
        if not (root / "iowa_violin" / "notes.csv").is_file() or not (root / "coler2011_violin").is_dir():
            raise EvalError(f"{root}: expected iowa_violin/notes.csv and coler2011_violin/ (make fetch-data)")
        stepper = open_model_file(a.model, 60)
        held = resolve_sampler_holdout(root / "iowa_violin", a.holdout)
        decoder = decoder_config(a.decoder)
    except (EvalError, ValueError) as e:
        print(f"real_audio: error: {e}", file=sys.stderr)
        return 2
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    res = {"model": str(a.model), "real": str(root), "holdout": a.holdout,
           "decoder": a.decoder,
           "real_notes": real_notes(stepper, root / "iowa_violin", held, log, decoder),
           "real_phrases": real_phrases(stepper, root / "coler2011_violin", log, decoder)}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "real_audio.json").write_text(json.dumps(res, indent=1))
    rn, rp = res["real_notes"], res["real_phrases"]
    print(f"real_audio: real notes ({rn['n']}): string {rn['string_acc']:.3f} (pitch rule "
          f"{rn['rule_string_acc']:.3f}); held out ({rn['n_held_out']}): {rn['held_out_string_acc']:.3f} "
          f"(rule {rn['held_out_rule_string_acc']:.3f})")
    print(f"real_audio: real phrases ({rp['voiced_frames']} voiced frames): raw pitch accuracy "
          f"{rp['raw_pitch_acc']:.3f}, fingering-pitch consistency {rp['consistency']:.3f} (its ceiling "
          f"{rp['ceiling']:.3f}: the frames a violin can play; on those {rp['consistency_playable']:.3f})")
    if a.plot is not None:
        for p in plot(res, stepper, root / "coler2011_violin" / "violin_1.flac", a.plot, decoder):
            print(f"real_audio: wrote {p}")
    print(f"real_audio: {a.out / 'real_audio.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
