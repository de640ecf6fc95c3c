"""Build the training data: annotated notes → played → rendered audio + labels + joints.

    python -m offline_train.dataset.build --ytvf DIR [--tnua DIR] [--music21 N] --out DIR
        [--fps 60] [--seed S] [--renderer fluidsynth|builtin|mixed] [--pieces K] [--takes N] [--jobs J]

One ``.npz`` per performance under ``OUT/{train,validation,test}/``; the split
is by piece (all takes and all TNUA annotators of one piece land together),
per source, deterministic from the seed. Test pieces get two extra takes: one
by a performer and one with a violin sound that train/validation never use,
for the cross-performer and new-timbre evaluations. Files are written to a
temporary name and renamed, so OUT never holds a half-written file.

Keys of each file (arrays, shapes, units):

===============  ==================  ===========================================
``audio``        (N,) float32        mono, ``sr`` Hz, what the model hears
``sr``, ``fps``  int                 24 000 and 60 (or 30)
``mel``          (T, 128) float32    :func:`models.features.logmel` of ``audio``
``labels``       (T, 4) int8         codes bow, string, finger, position (§4)
``joints``       (T, 75, 3) float32  metres, native frame (§5)
``parents``      (75,) int64         :data:`models.skeleton.PARENTS`
``violin``       (T, 4, 3) float32   scroll, nut, bridge, endpin
``bow``          (T, 2, 3) float32   frog, tip
``notes``        (M, 10) float64     :data:`NOTE_COLUMNS`, one row per played note
``performer``, ``source``, ``name``, ``piece``, ``split``, ``sound``: str
``take``, ``seed``: int; ``tempo_bpm``: float; ``augment``: JSON str
===============  ==================  ===========================================
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import features as F
from models import labels as L
from models import skeleton as S

from .score import Performance, PieceError

SPLITS = ("train", "validation", "test")
TEST_FRACTION = 0.15
VALIDATION_FRACTION = 0.10
NOTE_COLUMNS = ("start_s", "end_s", "pitch", "string", "position", "finger", "bow", "velocity",
                "new_stroke", "chord")  # bow: -1 for pizzicato
HOLDOUT_PERFORMER_INDEX = -1  # the last performer in PERFORMERS is kept out of train/validation
SANITY_MAX_SPEED = 8.0  # m/s, reported per file
SANITY_BONE_TOL = 1e-4  # m


class BuildError(RuntimeError):
    """A setting or input that stops the whole build (not a single piece)."""


@dataclass(frozen=True)
class PieceRef:
    key: str  # split unit, e.g. "ytvf:Ave Maria", "tnua:bach2", "music21:…"
    source: str
    refs: tuple[str, ...]  # file paths or corpus identifiers (TNUA: one per annotator)


@dataclass(frozen=True)
class Job:
    piece: PieceRef
    ref: str
    split: str
    take: int
    performer: str
    sound: str
    seed: int
    fps: int
    out: str

    @property
    def stem(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(self.ref).stem.split("#")[0])
        tag = self.ref.split("#")[1] if "#" in self.ref else ""
        return f"{self.piece.source}-{safe}{('-' + tag) if tag else ''}-t{self.take}-{self.performer}"


# ----------------------------------------------------------------------------- listing


def list_pieces(ytvf: Path | None, tnua: Path | None, music21_n: int, seed: int) -> list[PieceRef]:
    """Every piece in a stable order: YTVF, TNUA (one piece = all its annotators), music21."""
    from .readers import list_tnua, list_ytvf, tnua_piece_groups

    pieces: list[PieceRef] = []
    if ytvf is not None:
        if not ytvf.is_dir():
            raise BuildError(f"--ytvf {ytvf}: not a directory (expected the YTVF CSV folder)")
        files = list_ytvf(ytvf)
        if not files:
            raise BuildError(f"--ytvf {ytvf}: no .csv files found")
        pieces += [PieceRef(f"ytvf:{p.stem}", "ytvf", (str(p),)) for p in files]
    if tnua is not None:
        if not tnua.is_dir():
            raise BuildError(f"--tnua {tnua}: not a directory (expected the TNUA CSV folder)")
        if not list_tnua(tnua):
            raise BuildError(f"--tnua {tnua}: no .csv files found")
        for name, files in sorted(tnua_piece_groups(tnua).items()):
            pieces.append(PieceRef(f"tnua:{name}", "tnua", tuple(str(p) for p in files)))
    if music21_n > 0:
        from .readers.music21_corpus import list_music21

        pieces += [PieceRef(f"music21:{i}", "music21", (i,)) for i in list_music21(music21_n, seed=seed)]
    return pieces


def assign_splits(pieces: list[PieceRef], seed: int) -> dict[str, str]:
    """Piece key → split; per source, a seeded permutation, ≥ 1 test and validation piece when ≥ 3."""
    out: dict[str, str] = {}
    for source in sorted({p.source for p in pieces}):
        keys = sorted(p.key for p in pieces if p.source == source)
        order = np.random.default_rng([seed, len(keys)]).permutation(len(keys))
        n = len(keys)
        n_test = max(1, round(TEST_FRACTION * n)) if n >= 3 else 0
        n_val = max(1, round(VALIDATION_FRACTION * n)) if n >= 3 else 0
        for rank, idx in enumerate(order):
            out[keys[idx]] = "test" if rank < n_test else "validation" if rank < n_test + n_val else "train"
    return out


def sound_pool(renderer: str) -> list[str]:
    from .render import RenderError, available_sounds

    kinds = {"builtin": ["builtin"], "fluidsynth": ["fluidsynth"], "mixed": ["fluidsynth", "builtin"]}
    if renderer not in kinds:
        raise BuildError(f"--renderer must be one of {sorted(kinds)}, got {renderer!r}")
    pool: list[str] = []
    for k in kinds[renderer]:
        try:
            pool += available_sounds(k)
        except RenderError as e:
            raise BuildError(f"--renderer {renderer}: {e}") from e
    if not pool:
        raise BuildError(f"--renderer {renderer}: no violin sound is available on this machine")
    return pool


def make_jobs(pieces, splits, performers, sounds, *, takes, seed, fps, out) -> list[Job]:
    """Takes per piece; performer and sound drawn per take; extra held-out takes on test pieces."""
    if len(performers) < 2 or len(sounds) < 2:
        hold_perf, hold_sound = None, None
    else:
        hold_perf, hold_sound = performers[HOLDOUT_PERFORMER_INDEX], sounds[-1]
    seen_perf = [p for p in performers if p != hold_perf]
    seen_sound = [s for s in sounds if s != hold_sound]
    jobs: list[Job] = []
    for pi, piece in enumerate(pieces):
        split = splits[piece.key]
        for ri, ref in enumerate(piece.refs):
            rng = np.random.default_rng([seed, pi, ri])
            plan = [(t, seen_perf[rng.integers(len(seen_perf))], seen_sound[rng.integers(len(seen_sound))])
                    for t in range(takes)]
            if split == "test" and hold_perf is not None:
                plan.append((takes, hold_perf, seen_sound[rng.integers(len(seen_sound))]))
                plan.append((takes + 1, seen_perf[rng.integers(len(seen_perf))], hold_sound))
            for take, perf, sound in plan:
                jobs.append(Job(piece, ref, split, take, perf, sound,
                                int(rng.integers(2**31)) ^ take, fps, str(out)))
    return jobs


# ----------------------------------------------------------------------------- one performance


def read_piece(source: str, ref: str):
    from . import readers

    if source == "ytvf":
        return readers.read_ytvf(Path(ref))
    if source == "tnua":
        return readers.read_tnua(Path(ref))
    if source == "music21":
        from .readers.music21_corpus import read_music21

        return read_music21(ref)
    raise BuildError(f"unknown source {source!r}")


def notes_table(perf: Performance) -> np.ndarray:
    rows = [(n.start, n.end, n.pitch, n.string, n.position, n.finger, -1 if n.bow is None else n.bow,
             n.velocity, float(n.new_stroke), n.chord) for n in perf.notes]
    return np.asarray(rows, dtype=np.float64).reshape(-1, len(NOTE_COLUMNS))


def motion_sanity(joints: np.ndarray, fps: int) -> dict[str, float]:
    """Largest bone-length deviation (m) and joint speed (m/s) of one take."""
    bl = S.bone_lengths(joints.astype(np.float64))
    dev = float(np.max(np.abs(bl - bl[:1]))) if len(bl) else 0.0
    speed = float(np.max(np.linalg.norm(np.diff(joints, axis=0), axis=-1)) * fps) if len(joints) > 1 else 0.0
    return {"bone_dev_m": dev, "max_speed_mps": speed}


def build_one(job: Job) -> dict:
    """Make and write one performance; returns a summary row (status 'ok' or 'skipped')."""
    from .performance import frame_labels, interpret
    from .planner import plan
    from .render import RenderError, render
    from .render.augment import augment
    from .violinist import PERFORMERS, perform

    row: dict = {"file": None, "piece": job.piece.key, "ref": job.ref, "split": job.split, "take": job.take,
           "performer": job.performer, "sound": job.sound, "source": job.piece.source}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            piece = plan(read_piece(job.piece.source, job.ref), seed=job.seed)
            perf = interpret(piece, seed=job.seed)
        audio = render(perf, job.sound, sr=F.SAMPLE_RATE)
        rng = np.random.default_rng(job.seed)
        audio, aug = augment(audio, F.SAMPLE_RATE, rng, return_params=True)
        cfg = F.FeatureConfig(fps=job.fps)
        mel = F.logmel(audio, cfg)
        T = len(mel)
        labels = L.check_labels(frame_labels(perf, T, job.fps))
        motion = perform(perf, PERFORMERS[job.performer], n_frames=T, fps=job.fps, seed=job.seed)
    except (PieceError, RenderError, F.FeatureError, L.LabelError) as e:
        row.update(status="skipped", reason=f"{type(e).__name__}: {e}")
        return row
    for arr, what in ((audio, "audio"), (motion.joints, "joints"), (mel, "mel")):
        if not np.all(np.isfinite(arr)):
            row.update(status="skipped", reason=f"non-finite values in {what}")
            return row
    out_dir = Path(job.out) / job.split
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / f"{job.stem}.npz"
    tmp = out_dir / f".{job.stem}.npz.tmp"
    try:
        with open(tmp, "wb") as f:
            np.savez(
                f, audio=audio.astype(np.float32), sr=np.int64(F.SAMPLE_RATE), fps=np.int64(job.fps),
                mel=mel, labels=labels, joints=motion.joints.astype(np.float32), parents=S.PARENTS,
                violin=motion.violin.astype(np.float32), bow=motion.bow.astype(np.float32),
                notes=notes_table(perf), note_columns=np.array(NOTE_COLUMNS),
                performer=np.str_(job.performer), source=np.str_(job.piece.source), name=np.str_(perf.name),
                piece=np.str_(job.piece.key), split=np.str_(job.split), sound=np.str_(job.sound),
                take=np.int64(job.take), seed=np.int64(job.seed), tempo_bpm=np.float64(perf.tempo_bpm),
                augment=np.str_(json.dumps(aug, default=float)),
                repairs=np.str_(json.dumps(piece.meta.get("repairs", []))),
            )
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    row.update(status="ok", file=str(final), seconds=len(audio) / F.SAMPLE_RATE, frames=T,
               repairs=len(piece.meta.get("repairs", [])), warnings=[str(w.message) for w in caught][:5],
               **motion_sanity(motion.joints, job.fps))
    return row


# ----------------------------------------------------------------------------- driver


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and cleans up


def run_jobs(jobs: list[Job], n_jobs: int) -> list[dict]:
    from tqdm import tqdm

    rows: list[dict] = []
    bar = tqdm(total=len(jobs), unit="take", desc="building", file=sys.stderr, dynamic_ncols=True)
    if n_jobs <= 1:
        for j in jobs:
            rows.append(build_one(j))
            bar.update()
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(n_jobs, initializer=_worker_init, maxtasksperchild=20) as pool:
            for r in pool.imap_unordered(build_one, jobs):
                rows.append(r)
                bar.update()
                bar.set_postfix(audio_min=f"{sum(x.get('seconds', 0) for x in rows) / 60:.1f}")
    bar.close()
    return rows


def summarise(rows: list[dict], pieces: list[PieceRef], elapsed: float) -> dict:
    ok = [r for r in rows if r["status"] == "ok"]
    skipped = [r for r in rows if r["status"] != "ok"]
    per_split = {s: {"performances": sum(r["split"] == s for r in ok),
                     "minutes": round(sum(r["seconds"] for r in ok if r["split"] == s) / 60, 2),
                     "pieces": len({r["piece"] for r in ok if r["split"] == s})} for s in SPLITS}
    return {
        "pieces": len(pieces),
        "pieces_by_source": dict(Counter(p.source for p in pieces)),
        "performances": len(ok),
        "minutes": round(sum(r["seconds"] for r in ok) / 60, 2),
        "splits": per_split,
        "performers": dict(Counter(r["performer"] for r in ok)),
        "sounds": dict(Counter(r["sound"] for r in ok)),
        "skipped": len(skipped),
        "skipped_why": [f"{r['ref']}: {r['reason']}" for r in skipped],
        "repaired_rows": sum(r.get("repairs", 0) for r in ok),
        "max_bone_dev_mm": round(1000 * max((r["bone_dev_m"] for r in ok), default=0.0), 4),
        "max_joint_speed_mps": round(max((r["max_speed_mps"] for r in ok), default=0.0), 3),
        "elapsed_s": round(elapsed, 1),
    }


def print_summary(s: dict, out: Path) -> None:
    print(f"\nbuilt {s['performances']} performances of {s['pieces']} pieces {s['pieces_by_source']}: "
          f"{s['minutes']:.1f} min of audio in {s['elapsed_s']:.0f} s")
    for split, d in s["splits"].items():
        print(f"  {split:<10} {d['pieces']:>4} pieces {d['performances']:>5} takes {d['minutes']:>8.1f} min")
    print(f"  performers {s['performers']}")
    print(f"  sounds     {s['sounds']}")
    print(f"  motion: max bone-length deviation {s['max_bone_dev_mm']} mm, "
          f"max joint speed {s['max_joint_speed_mps']} m/s; rows repaired {s['repaired_rows']}")
    print(f"  skipped {s['skipped']}" + ("" if not s["skipped"] else ":"))
    for why in s["skipped_why"]:
        print(f"    - {why}")
    print(f"  written to {out}/ (summary.json, manifest.csv)")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m offline_train.dataset.build",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--ytvf", type=Path, help="folder of YTVF CSVs (e.g. ../shared/data/ytvf)")
    ap.add_argument("--tnua", type=Path, help="folder of TNUA CSVs")
    ap.add_argument("--music21", type=int, default=0, metavar="N",
                    help="add N melodies from the music21 corpus")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--fps", type=int, default=F.FPS, choices=F.SUPPORTED_FPS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--renderer", default="fluidsynth", choices=("fluidsynth", "builtin", "mixed"))
    ap.add_argument("--pieces", type=int, default=None, metavar="K", help="only the first K pieces")
    ap.add_argument("--takes", type=int, default=1, help="renditions per piece and annotator (default 1)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes (default: all cores)")
    a = ap.parse_args(argv)
    if a.ytvf is None and a.tnua is None and a.music21 <= 0:
        ap.error("give at least one source: --ytvf DIR, --tnua DIR or --music21 N")
    if a.pieces is not None and a.pieces < 1:
        ap.error("--pieces must be at least 1")
    if a.takes < 1:
        ap.error("--takes must be at least 1")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.perf_counter()
    try:
        from .violinist import PERFORMERS

        sounds = sound_pool(a.renderer)
        pieces = list_pieces(a.ytvf, a.tnua, a.music21, a.seed)
        if a.pieces is not None:
            pieces = pieces[: a.pieces]
        splits = assign_splits(pieces, a.seed)
        jobs = make_jobs(pieces, splits, sorted(PERFORMERS), sounds, takes=a.takes, seed=a.seed,
                         fps=a.fps, out=a.out)
    except BuildError as e:
        print(f"dataset.build: error: {e}", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    for stale in a.out.glob("*/.*.npz.tmp"):
        stale.unlink()
    print(f"{len(pieces)} pieces, {len(jobs)} takes, {len(sounds)} sounds, {len(PERFORMERS)} performers, "
          f"{a.jobs} workers → {a.out}", file=sys.stderr)
    try:
        rows = run_jobs(jobs, a.jobs)
    except KeyboardInterrupt:
        for stale in a.out.glob("*/.*.npz.tmp"):
            stale.unlink()
        print("dataset.build: interrupted; files written so far are complete", file=sys.stderr)
        return 130
    summary = summarise(rows, pieces, time.perf_counter() - t0)
    summary["settings"] = {k: str(v) for k, v in vars(a).items()}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2))
    with open(a.out / "manifest.csv", "w", newline="") as f:
        cols = ["file", "split", "piece", "ref", "take", "performer", "sound", "source", "status", "seconds",
                "reason"]
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(sorted(rows, key=lambda r: (r["split"], r["piece"], r["ref"], r["take"])))
    print_summary(summary, a.out)
    return 0 if summary["performances"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

