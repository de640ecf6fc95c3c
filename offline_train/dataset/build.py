"""Build the training data: annotated notes → played → rendered audio + labels + joints.

    python -m offline_train.dataset.build --ytvf DIR [--tnua DIR] [--music21 N] --out DIR
        [--fps 60] [--seed S] [--renderer fluidsynth|builtin|sampler|mixed] [--pieces K] [--takes N]
        [--jobs J] [--real DIR] [--sampler-holdout SPEC] [--sampler-share P] [--rooms auto|real|synthetic]
        [--room-holdout SPEC] [--codec-probability P] [--no-mic]
        [--only-split SPLIT] [--sampler-notes kept|held-out] [--rooms held-out] [--held-out-timbre]
        [--sul-share P]

One ``.npz`` per performance under ``OUT/{train,validation,test}/``; the split
is by piece (all takes and all TNUA annotators of one piece land together),
per source, deterministic from the seed. Test pieces get two extra takes: one
by a performer and one with a violin sound that train/validation never use,
for the cross-performer and new-timbre evaluations. Files are written to a
temporary name and renamed, so OUT never holds a half-written file.

Sound: ``--real DIR`` (the folder with ``iowa_violin/`` and ``rooms/``, e.g.
``DATA/real``) makes the real-note sampler available (``--renderer sampler``, and
``mixed`` then plays ``--sampler-share`` of the takes with it) and puts every take,
whatever its renderer, through a real room (``--rooms``). Held out, never heard in
any take: the sampler notes of ``--sampler-holdout`` (default every third note per
string) — and never in a train or validation take: the rooms of ``--room-holdout``
(half the test takes use them). Every take also gets a microphone's colour and, with
``--codec-probability`` (default 0.3 where ffmpeg is installed), a lossy mp3/opus round
trip realigned to the original timing. With the sampler in the pool, ``--sul-share`` (default 0.4) of
the train/validation renditions get one more take, its fingering planned anew *sul* G, D or A
(:data:`.planner.SUL_COSTS`: high notes on the lower strings, which the annotations rarely have) and
played by the sampler, whose notes are true to the string (``-sulG`` etc. in the file name).
``summary.json`` records all of it under ``audio`` (the sul takes under ``sul``); each file under
``augment``, ``room``, ``sampler_files``, ``note_samples``, ``sul``.

The held-out-timbre test set (``--held-out-timbre``, short for ``--only-split test --renderer sampler
--sampler-notes held-out --rooms held-out``): the pieces and takes of the test split exactly as a build of
the same sources and seed splits them (``--only-split`` keeps the other splits' takes out of the plan, so
each kept take's performer and seed are those it has in a build with the same sound pool), every take
played by the sampler from the held-out notes only and put through a held-out room only, with the usual
microphone, noise and codec. Held-out notes or rooms go only into a build that writes the test split alone
(``--only-split test``), so training audio never holds them. ``summary.json`` then says
``"held_out_timbre": true``; :mod:`offline_train.evaluation.held_out_timbre` scores a model on it.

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
``room``         str                 the real room's name ("" for a synthetic room)
``sul``          str                 "G", "D" or "A" for a sul take, else ""
===============  ==================  ===========================================

and what played it: ``sampler_files`` (K,) str, the real note files of the take
(empty when not the sampler); ``note_samples`` (M,) str, the file that played each
row of ``notes`` ("" where none); ``render_info`` JSON str, the sampler's
articulation counts and largest pitch shift (``{}`` otherwise).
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
REAL_NOTES, REAL_ROOMS = "iowa_violin", "rooms"  # folders under --real
SAMPLER_SHARE = 0.5  # share of takes the sampler plays in --renderer mixed (when --real has the notes)
#: share of train/validation piece renditions that get one more take, fingered *sul* a lower string
#: (:data:`.planner.SUL_COSTS`) and played by the sampler, whose notes are true to the string
SUL_SHARE = 0.5
SUL_STRINGS = ((L.G, 0.35), (L.D, 0.3), (L.A, 0.35))  # the string of a sul take, and how often
HELD_OUT_ROOM_SHARE = 0.5  # share of test takes in a held-out room
SAMPLER_NOTES_CHOICES = ("kept", "held-out")  # = render.sampler.SAMPLER_NOTES (not imported at start-up)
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
class AudioSettings:
    """How takes sound beyond the renderer: real notes and rooms, microphone, codec (see the module notes).

    ``real``: the folder with ``iowa_violin/`` and ``rooms/`` ("" = none);
    ``sampler_held_out`` / ``room_held_out``: resolved names.
    """

    real: str = ""
    sampler_held_out: tuple[str, ...] = ()
    rooms: str = "synthetic"  # "real", "synthetic" or "held-out" (real rooms, the held-out ones only)
    room_held_out: tuple[str, ...] = ()
    mic: bool = False
    codec_probability: float = 0.0
    sampler_notes: str = "kept"  # "held-out": the sampler plays the held-out notes only

    @property
    def real_rooms(self) -> bool:
        return self.rooms in ("real", "held-out")

    @property
    def notes_dir(self) -> Path:
        return Path(self.real) / REAL_NOTES

    @property
    def rooms_dir(self) -> Path:
        return Path(self.real) / REAL_ROOMS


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
    audio: AudioSettings = AudioSettings()
    room: str = ""  # a real room's name; "" = a synthetic room
    sul: int | None = None  # a string code: the fingering planned anew sul that string (planner.plan)

    @property
    def stem(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(self.ref).stem.split("#")[0])
        tag = self.ref.split("#")[1] if "#" in self.ref else ""
        sul = f"-sul{L.CLASSES['string'][self.sul]}" if self.sul is not None else ""
        return f"{self.piece.source}-{safe}{('-' + tag) if tag else ''}-t{self.take}{sul}-{self.performer}"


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


def sound_pool(renderer: str, real_notes: Path | None = None) -> list[str]:
    """The sounds of ``renderer``; the sampler's first (so that the held-out sound, the last, is never it)."""
    from .render import RenderError, available_sounds

    kinds = {"builtin": ["builtin"], "fluidsynth": ["fluidsynth"], "sampler": ["sampler"],
             "mixed": ["sampler", "fluidsynth", "builtin"]}
    if renderer not in kinds:
        raise BuildError(f"--renderer must be one of {sorted(kinds)}, got {renderer!r}")
    pool: list[str] = []
    for k in kinds[renderer]:
        try:
            if k == "sampler":
                if renderer == "sampler" and real_notes is None:
                    raise RenderError("the sampler plays real violin notes: pass --real DIR (the folder "
                                      f"holding {REAL_NOTES}/notes.csv and {REAL_ROOMS}/, e.g. DATA/real)")
                if real_notes is not None:
                    pool += available_sounds(k, real_notes=real_notes)
            else:
                pool += available_sounds(k)
        except RenderError as e:
            raise BuildError(f"--renderer {renderer}: {e}") from e
    if not pool:
        raise BuildError(f"--renderer {renderer}: no violin sound is available on this machine")
    return pool


def sound_weights(sounds: list[str], sampler_share: float) -> list[float] | None:
    """Draw weights giving the sampler's sounds ``sampler_share`` of the takes; None (uniform) when the pool
    is all sampler or has none."""
    from .render import SAMPLER_PREFIX

    n_s = sum(s.startswith(SAMPLER_PREFIX) for s in sounds)
    if n_s in (0, len(sounds)):
        return None
    other = (1.0 - sampler_share) / (len(sounds) - n_s)
    return [sampler_share / n_s if s.startswith(SAMPLER_PREFIX) else other for s in sounds]


def choose_room(rooms: tuple[tuple[str, ...], tuple[str, ...]] | None, split: str,
                rng: np.random.Generator) -> str:
    """A take's real room: train and validation takes never get a held-out one; test takes get one with
    :data:`HELD_OUT_ROOM_SHARE`. "" (synthetic) without real rooms."""
    if rooms is None:
        return ""
    train, held = rooms
    use_held = split == "test" and bool(held) and rng.uniform() < HELD_OUT_ROOM_SHARE
    pool = held if use_held or not train else train
    return pool[int(rng.integers(len(pool)))]


def make_jobs(pieces, splits, performers, sounds, *, takes, seed, fps, out, weights=None, rooms=None,
              audio: AudioSettings | None = None, sul_share: float = 0.0) -> list[Job]:
    """Takes per piece; performer and sound drawn per take; extra held-out takes on test pieces.

    ``weights``: draw probabilities of ``sounds`` (:func:`sound_weights`; None: uniform); ``rooms``:
    (train rooms, held-out rooms) to draw each take's room from (:func:`choose_room`), None: synthetic.
    ``sul_share``: the share of train/validation renditions (piece × annotator) that get one more take,
    fingered sul a string drawn from :data:`SUL_STRINGS` and played by a sampler sound (none when the pool
    has no sampler sound). Its draws have their own random stream, so every other take is as without it.
    """
    from .render import SAMPLER_PREFIX

    sul_codes = [c for c, _ in SUL_STRINGS]
    sul_p = np.array([w for _, w in SUL_STRINGS]) / sum(w for _, w in SUL_STRINGS)
    if len(performers) < 2 or len(sounds) < 2:
        hold_perf, hold_sound = None, None
    else:
        hold_perf, hold_sound = performers[HOLDOUT_PERFORMER_INDEX], sounds[-1]
    seen_perf = [p for p in performers if p != hold_perf]
    seen_sound = [s for s in sounds if s != hold_sound]
    samplers = [s for s in seen_sound if s.startswith(SAMPLER_PREFIX)]
    p_sound = None
    if weights is not None:
        w = np.array([wt for s, wt in zip(sounds, weights, strict=True) if s != hold_sound], dtype=np.float64)
        p_sound = w / w.sum()

    def draw_sound(rng: np.random.Generator) -> str:
        if p_sound is None:
            return seen_sound[rng.integers(len(seen_sound))]
        return seen_sound[int(rng.choice(len(seen_sound), p=p_sound))]

    jobs: list[Job] = []
    for pi, piece in enumerate(pieces):
        split = splits[piece.key]
        for ri, ref in enumerate(piece.refs):
            rng = np.random.default_rng([seed, pi, ri])
            plan: list[tuple] = [(t, seen_perf[rng.integers(len(seen_perf))], draw_sound(rng))
                                 for t in range(takes)]
            if split == "test" and hold_perf is not None:
                plan.append((takes, hold_perf, draw_sound(rng)))
                plan.append((takes + 1, seen_perf[rng.integers(len(seen_perf))], hold_sound))
            room_rng = np.random.default_rng([seed, pi, ri, 0x524F4F4D])  # its own stream: seeds unchanged
            settings = audio if audio is not None else AudioSettings()
            for take, perf, sound in plan:
                jobs.append(Job(piece, ref, split, take, perf, sound, int(rng.integers(2**31)) ^ take, fps,
                                str(out), settings, choose_room(rooms, split, room_rng)))
            sul_rng = np.random.default_rng([seed, pi, ri, 0x53554C])  # "SUL": its own stream too
            if split != "test" and samplers and sul_rng.uniform() < sul_share:
                sul = sul_codes[int(sul_rng.choice(len(sul_codes), p=sul_p))]
                jobs.append(Job(piece, ref, split, takes, seen_perf[sul_rng.integers(len(seen_perf))],
                                samplers[int(sul_rng.integers(len(samplers)))], int(sul_rng.integers(2**31)),
                                fps, str(out), settings, choose_room(rooms, split, sul_rng), sul=sul))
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
    """Largest bone-length deviation (m), joint speed (m/s) and humanoid bone turn between frames (degrees,
    :func:`models.humanoid.bone_turns`; the frames where one turns by more than its limit) of one take."""
    from models.humanoid import TURN_LIMIT_DEG, bone_turns

    j64 = joints.astype(np.float64)
    bl = S.bone_lengths(j64)
    dev = float(np.max(np.abs(bl - bl[:1]))) if len(bl) else 0.0
    speed = float(np.max(np.linalg.norm(np.diff(joints, axis=0), axis=-1)) * fps) if len(joints) > 1 else 0.0
    turn = bone_turns(j64) if len(joints) > 1 else np.zeros((1, 1))
    return {"bone_dev_m": dev, "max_speed_mps": speed, "max_turn_deg": float(turn.max()),
            "turn_frames_over": int((turn.max(1) > TURN_LIMIT_DEG).sum())}


def plan_take(source: str, ref: str, seed: int, sul: int | None):
    """One take's piece read from its source and fingered and bowed by the planner (``sul``: a string to
    finger it on, or None), and its Performance interpreted with the take's seed: ``(piece, perf)``."""
    from .performance import interpret
    from .planner import plan

    piece = plan(read_piece(source, ref), seed=seed, sul=sul)
    return piece, interpret(piece, seed=seed)


def build_one(job: Job) -> dict:
    """Make and write one performance; returns a summary row (status 'ok' or 'skipped')."""
    from .performance import frame_labels
    from .render import SAMPLER_PREFIX, RenderError, render
    from .render.augment import AugmentError, augment, load_room_library
    from .render.sampler import load_library
    from .violinist import PERFORMERS, perform

    row: dict = {"file": None, "piece": job.piece.key, "ref": job.ref, "split": job.split, "take": job.take,
           "performer": job.performer, "sound": job.sound, "source": job.piece.source, "room": job.room,
           "sul": "" if job.sul is None else L.CLASSES["string"][job.sul]}
    settings = job.audio
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            piece, perf = plan_take(job.piece.source, job.ref, job.seed, job.sul)
        library = None
        if job.sound.startswith(SAMPLER_PREFIX):
            library = load_library(str(settings.notes_dir), settings.sampler_held_out, settings.sampler_notes)
        render_info: dict = {}
        audio = render(perf, job.sound, sr=F.SAMPLE_RATE, library=library, info=render_info)
        rng = np.random.default_rng(job.seed)
        rooms = None
        if job.room:
            rooms = [load_room_library(str(settings.rooms_dir), settings.room_held_out).load(job.room,
                                                                                             F.SAMPLE_RATE)]
        audio, aug = augment(audio, F.SAMPLE_RATE, rng, mic=settings.mic, codec=settings.codec_probability,
                             rooms=rooms, return_params=True)
        cfg = F.FeatureConfig(fps=job.fps)
        mel = F.logmel(audio, cfg)
        T = len(mel)
        labels = L.check_labels(frame_labels(perf, T, job.fps))
        motion = perform(perf, PERFORMERS[job.performer], n_frames=T, fps=job.fps, seed=job.seed)
    except (PieceError, RenderError, AugmentError, F.FeatureError, L.LabelError) as e:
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
                augment=np.str_(json.dumps(aug, default=float)), room=np.str_(job.room),
                sampler_files=np.array(render_info.get("files", []), dtype=np.str_),
                note_samples=np.array(render_info.get("note_files", [""] * len(perf.notes)), dtype=np.str_),
                render_info=np.str_(json.dumps({k: v for k, v in render_info.items()
                                                if k in ("articulations", "max_shift_st")})),
                repairs=np.str_(json.dumps(piece.meta.get("repairs", []))),
                sul=np.str_(piece.meta.get("sul", "")),
            )
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    row.update(status="ok", file=str(final), seconds=len(audio) / F.SAMPLE_RATE, frames=T,
               repairs=len(piece.meta.get("repairs", [])), warnings=[str(w.message) for w in caught][:5],
               sampler_files=render_info.get("files", []),
               codec=f"{aug['codec']['codec']}@{aug['codec']['bitrate_kbps']}" if aug.get("codec") else "",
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
        "sul": {"takes": sum(bool(r.get("sul")) for r in ok),
                "minutes": round(sum(r["seconds"] for r in ok if r.get("sul")) / 60, 2),
                "strings": dict(Counter(r["sul"] for r in ok if r.get("sul")))},
        "skipped": len(skipped),
        "skipped_why": [f"{r['ref']}: {r['reason']}" for r in skipped],
        "repaired_rows": sum(r.get("repairs", 0) for r in ok),
        "max_bone_dev_mm": round(1000 * max((r["bone_dev_m"] for r in ok), default=0.0), 4),
        "max_joint_speed_mps": round(max((r["max_speed_mps"] for r in ok), default=0.0), 3),
        "max_bone_turn_deg": round(max((r["max_turn_deg"] for r in ok), default=0.0), 1),
        "bone_turn_frames_over_30": sum(r["turn_frames_over"] for r in ok),
        "elapsed_s": round(elapsed, 1),
    }


def audio_summary(rows: list[dict], settings: AudioSettings, args: argparse.Namespace) -> dict:
    """What the takes sounded like beyond the renderer: real notes and rooms held out and used, codecs."""
    from .render import SAMPLER_PREFIX

    ok = [r for r in rows if r["status"] == "ok"]
    rooms_by_split = {sp: dict(Counter(r["room"] or "synthetic" for r in ok if r["split"] == sp))
                      for sp in SPLITS}
    out: dict = {
        "real": settings.real or None,
        "sampler": None,
        "rooms": {"kind": settings.rooms, "by_split": rooms_by_split},
        "mic": settings.mic,
        "codec": {"probability": settings.codec_probability,
                  "takes": dict(Counter(r.get("codec") or "none" for r in ok))},
    }
    if settings.real and (settings.notes_dir / "notes.csv").is_file():
        sampler_takes = [r for r in ok if r["sound"].startswith(SAMPLER_PREFIX)]
        out["sampler"] = {
            "notes": str(settings.notes_dir), "holdout": args.sampler_holdout,
            "held_out": list(settings.sampler_held_out), "notes_played": settings.sampler_notes,
            "takes": len(sampler_takes),
            "files_played": sorted({f for r in sampler_takes for f in r.get("sampler_files", [])}),
        }
    if settings.real_rooms:
        from .render.augment import load_room_library

        lib = load_room_library(str(settings.rooms_dir), settings.room_held_out)
        out["rooms"].update(folder=str(settings.rooms_dir), holdout=args.room_holdout,
                            held_out=list(lib.held_out), train=list(lib.train),
                            used=sorted({r["room"] for r in ok if r["room"]}))
    return out


def resolve_audio(a: argparse.Namespace) -> AudioSettings:
    """The audio settings of the command line, checked before any work (:class:`BuildError` otherwise)."""
    from .render import RenderError
    from .render.augment import CODEC_PROBABILITY, AugmentError, RoomLibrary, ffmpeg_path
    from .render.sampler import resolve_sampler_holdout

    real = a.real
    if real is not None and not real.is_dir():
        raise BuildError(f"--real {real}: not a directory (expected the folder holding {REAL_NOTES}/ and "
                         f"{REAL_ROOMS}/, e.g. DATA/real)")
    held_notes: tuple[str, ...] = ()
    if real is not None and (real / REAL_NOTES / "notes.csv").is_file():
        try:
            held_notes = resolve_sampler_holdout(real / REAL_NOTES, a.sampler_holdout)
        except RenderError as e:
            raise BuildError(f"--sampler-holdout {a.sampler_holdout}: {e}") from e
    if a.sampler_notes == "held-out":
        if a.renderer != "sampler":
            raise BuildError("--sampler-notes held-out makes a test set of the sampler alone: pass "
                             f"--renderer sampler (got --renderer {a.renderer})")
        if a.only_split != "test":
            raise BuildError("--sampler-notes held-out writes the held-out notes into the takes: only into "
                             "the test split (pass --only-split test), so that no training take holds them")
        if not held_notes:
            raise BuildError(f"--sampler-notes held-out: --sampler-holdout {a.sampler_holdout} holds no "
                             "note out")
    has_rooms = real is not None and (real / REAL_ROOMS).is_dir()
    rooms = {"auto": "real" if has_rooms else "synthetic"}.get(a.rooms, a.rooms)
    held_rooms: tuple[str, ...] = ()
    if rooms in ("real", "held-out"):
        if not has_rooms:
            where = "no --real was given" if real is None else f"{real / REAL_ROOMS} is not a folder"
            raise BuildError(f"--rooms {rooms} needs the real impulse responses ({where}): pass --real DIR "
                             f"(the folder holding {REAL_ROOMS}/, e.g. DATA/real)")
        try:
            held_rooms = RoomLibrary(real / REAL_ROOMS, holdout=a.room_holdout).held_out
        except AugmentError as e:
            raise BuildError(f"--room-holdout {a.room_holdout}: {e}") from e
    if rooms == "held-out":
        if a.only_split != "test":
            raise BuildError("--rooms held-out puts every take in a held-out room: only the test split may "
                             "(pass --only-split test), so that no training take is heard in one")
        if not held_rooms:
            raise BuildError(f"--rooms held-out: --room-holdout {a.room_holdout} holds no room out")
    codec = a.codec_probability
    if codec is None:
        try:
            ffmpeg_path()
            codec = CODEC_PROBABILITY
        except AugmentError:
            print("dataset.build: ffmpeg not found: no lossy-codec round trips (install ffmpeg for them)",
                  file=sys.stderr)
            codec = 0.0
    elif codec > 0:
        try:
            ffmpeg_path()
        except AugmentError as e:
            raise BuildError(f"--codec-probability {codec}: {e}") from e
    return AudioSettings(str(real) if real is not None else "", held_notes, rooms, held_rooms, a.mic,
                         float(codec), a.sampler_notes)


def codec_line(takes: dict[str, int]) -> str:
    """``{"mp3@128": 2, "opus@96": 1, "none": 5}`` → "mp3 2 (128 kbit/s), opus 1 (96 kbit/s), none 5"."""
    counts: Counter[str] = Counter()
    rates: dict[str, list[int]] = {}
    for key, n in takes.items():
        codec, _, rate = key.partition("@")
        counts[codec] += n
        if rate.isdigit():
            rates.setdefault(codec, []).append(int(rate))
    parts = []
    for codec in sorted(counts, key=lambda c: (c == "none", c)):
        r = rates.get(codec)
        span = "" if not r else f" ({min(r)} kbit/s)" if min(r) == max(r) else f" ({min(r)}–{max(r)} kbit/s)"
        parts.append(f"{codec} {counts[codec]}{span}")
    return ", ".join(parts)


def print_summary(s: dict, out: Path) -> None:
    print(f"\nbuilt {s['performances']} performances of {s['pieces']} pieces {s['pieces_by_source']}: "
          f"{s['minutes']:.1f} min of audio in {s['elapsed_s']:.0f} s")
    for split, d in s["splits"].items():
        print(f"  {split:<10} {d['pieces']:>4} pieces {d['performances']:>5} takes {d['minutes']:>8.1f} min")
    print(f"  performers {s['performers']}")
    print(f"  sounds     {s['sounds']}")
    au = s.get("audio")
    if au:
        if au["sampler"]:
            sa = au["sampler"]
            side = " (the held-out ones only)" if sa["notes_played"] == "held-out" else ""
            print(f"  sampler    {sa['takes']} takes, {len(sa['files_played'])} real notes played{side}, "
                  f"{len(sa['held_out'])} held out ({sa['holdout']})")
        rooms = au["rooms"]
        held = ""
        if rooms["kind"] in ("real", "held-out"):
            held = f", {len(rooms['used'])} used, {len(rooms['held_out'])} held out ({rooms['holdout']})"
        print(f"  rooms      {rooms['kind']}{held}; codec {codec_line(au['codec']['takes'])}")
    if s["sul"]["takes"]:
        print(f"  sul        {s['sul']['takes']} takes ({s['sul']['minutes']} min) fingered sul a lower "
              "string: " + ", ".join(f"{k} {v}" for k, v in sorted(s["sul"]["strings"].items())))
    print(f"  motion: max bone-length deviation {s['max_bone_dev_mm']} mm, "
          f"max joint speed {s['max_joint_speed_mps']} m/s, max bone turn {s['max_bone_turn_deg']}° a frame "
          f"({s['bone_turn_frames_over_30']} frames over 30°); rows repaired {s['repaired_rows']}")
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
    ap.add_argument("--renderer", default=None, choices=("fluidsynth", "builtin", "sampler", "mixed"),
                    help="mixed: the sampler (with --real), the soundfonts and the built-in synth (default "
                         "fluidsynth; sampler with --held-out-timbre)")
    ap.add_argument("--real", type=Path, default=None, metavar="DIR",
                    help=f"folder of the real recordings ({REAL_NOTES}/ with notes.csv, {REAL_ROOMS}/), e.g. "
                         "DATA/real: the sampler and the real rooms need it (default: none)")
    ap.add_argument("--sampler-holdout", default="every-3", metavar="SPEC",
                    help="real notes the sampler never plays: every-N per string (default every-3: every "
                         "third note), SEED/FRACTION, none, or file names (a,b,… or @LIST)")
    ap.add_argument("--sampler-share", type=float, default=SAMPLER_SHARE, metavar="P",
                    help=f"share of --renderer mixed takes played by the sampler (default {SAMPLER_SHARE})")
    ap.add_argument("--sul-share", type=float, default=SUL_SHARE, metavar="P",
                    help="share of train/validation renditions with one more take fingered sul G, D or A and "
                         f"played by the sampler (needs a sampler sound; default {SUL_SHARE})")
    ap.add_argument("--rooms", default=None, choices=("auto", "real", "synthetic", "held-out"),
                    help="room of every take: real impulse responses from --real, synthetic ones, auto "
                         "(real when --real has them; the default), or held-out: the held-out real rooms "
                         "only (with --only-split test)")
    ap.add_argument("--room-holdout", default="every-5", metavar="SPEC",
                    help="real rooms never used in train/validation takes (default every-5 of the rooms by "
                         "name); same forms as --sampler-holdout")
    ap.add_argument("--codec-probability", type=float, default=None, metavar="P",
                    help="share of takes through an mp3/opus round trip, needs ffmpeg (default 0.3 when "
                         "ffmpeg is installed, else 0)")
    ap.add_argument("--mic", action=argparse.BooleanOptionalAction, default=True,
                    help="a random microphone colour on every take (default on)")
    ap.add_argument("--sampler-notes", default=None, choices=SAMPLER_NOTES_CHOICES,
                    help="the side of --sampler-holdout the sampler plays: kept (the default) or held-out, "
                         "the held-out notes only (with --renderer sampler --only-split test)")
    ap.add_argument("--only-split", default=None, choices=SPLITS, metavar="SPLIT",
                    help="write only the takes of this split (train, validation or test), the pieces split "
                         "as in a build of all of them")
    ap.add_argument("--held-out-timbre", action="store_true",
                    help="the held-out-timbre test set: --only-split test --renderer sampler --sampler-notes "
                         "held-out --rooms held-out (needs --real)")
    ap.add_argument("--pieces", type=int, default=None, metavar="K", help="only the first K pieces")
    ap.add_argument("--takes", type=int, default=1, help="renditions per piece and annotator (default 1)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="worker processes (default: all cores)")
    a = ap.parse_args(argv)
    if a.held_out_timbre:
        for flag, key, want in (("--only-split", "only_split", "test"),
                                ("--renderer", "renderer", "sampler"),
                                ("--sampler-notes", "sampler_notes", "held-out"),
                                ("--rooms", "rooms", "held-out")):
            if getattr(a, key) not in (None, want):
                ap.error(f"--held-out-timbre means {flag} {want}; got {flag} {getattr(a, key)}")
            setattr(a, key, want)
        if a.real is None:
            ap.error("--held-out-timbre plays the held-out real notes in the held-out real rooms: "
                     "pass --real DIR")
    a.renderer = a.renderer or "fluidsynth"
    a.rooms = a.rooms or "auto"
    a.sampler_notes = a.sampler_notes or "kept"
    if a.ytvf is None and a.tnua is None and a.music21 <= 0:
        ap.error("give at least one source: --ytvf DIR, --tnua DIR or --music21 N")
    if a.pieces is not None and a.pieces < 1:
        ap.error("--pieces must be at least 1")
    if a.takes < 1:
        ap.error("--takes must be at least 1")
    if not 0.0 <= a.sampler_share <= 1.0:
        ap.error("--sampler-share must be in 0..1")
    if not 0.0 <= a.sul_share <= 1.0:
        ap.error("--sul-share must be in 0..1")
    if a.codec_probability is not None and not 0.0 <= a.codec_probability <= 1.0:
        ap.error("--codec-probability must be in 0..1")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.perf_counter()
    try:
        from .violinist import PERFORMERS

        settings = resolve_audio(a)
        sounds = sound_pool(a.renderer, settings.notes_dir if settings.real else None)
        pieces = list_pieces(a.ytvf, a.tnua, a.music21, a.seed)
        if a.pieces is not None:
            pieces = pieces[: a.pieces]
        splits = assign_splits(pieces, a.seed)
        rooms = None
        if settings.real_rooms:
            from .render.augment import load_room_library

            lib = load_room_library(str(settings.rooms_dir), settings.room_held_out)
            # held-out: every take (all of the test split) draws from the held-out rooms alone
            rooms = (lib.held_out, ()) if settings.rooms == "held-out" else (lib.train, lib.held_out)
        jobs = make_jobs(pieces, splits, sorted(PERFORMERS), sounds, takes=a.takes, seed=a.seed,
                         fps=a.fps, out=a.out, weights=sound_weights(sounds, a.sampler_share), rooms=rooms,
                         audio=settings, sul_share=a.sul_share)
        if a.only_split is not None:  # the plan of the whole build, less the other splits' takes
            jobs = [j for j in jobs if j.split == a.only_split]
            pieces = [p for p in pieces if splits[p.key] == a.only_split]
            if not jobs:
                raise BuildError(f"--only-split {a.only_split}: no piece falls in that split")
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
    summary["only_split"] = a.only_split
    summary["audio"] = audio_summary(rows, settings, a)
    summary["held_out_timbre"] = (a.only_split == "test" and settings.sampler_notes == "held-out"
                                  and settings.rooms == "held-out")
    summary["settings"] = {k: str(v) for k, v in vars(a).items()}
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2))
    with open(a.out / "manifest.csv", "w", newline="") as f:
        cols = ["file", "split", "piece", "ref", "take", "sul", "performer", "sound", "room", "codec",
                "source", "status", "seconds", "reason"]
        w = csv.DictWriter(f, cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(sorted(rows, key=lambda r: (r["split"], r["piece"], r["ref"], r["take"])))
    print_summary(summary, a.out)
    return 0 if summary["performances"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

