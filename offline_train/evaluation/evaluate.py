"""Evaluate trained runs on whole test takes, side by side with the baselines (DESIGN.md §11).

    python -m offline_train.evaluation.evaluate --data DIR --causal RUN [--bidirectional RUN]
        [--baseline NAME=RUN ...] [--latency-sweep K=RUN ...] [--model-file NAME=FILE.onnx ...]
        [--split test] --out DIR
        [--dtw-stride N] [--no-pitch-baseline] [--device cpu|cuda]

DIR is a built dataset (``offline_train.dataset.build``) (or the authors' layout: no audio there, so
no pitch baseline). A stack RUN holds ``bf.pt`` and ``motion.pt`` from
:mod:`offline_train.training.train`; a baseline RUN (``--model audio_lstm`` or
``single_branch``) holds ``motion.pt``. Every model runs over each whole take
at once — for a causal run that is what streaming computes, frame for frame —
and its bowing/fingering comes from its own bf network, the motion network
being fed those posteriors as deployed (a single-branch baseline without a
``bf.pt`` of its own takes the posteriors of the stack of its form, or of the
causal stack when no bidirectional one is given). A causal run with look-ahead
k answers for frame t - k at step t (bowing/fingering and joints alike); that
is undone (:func:`offline_train.training.train.align_lookahead`) so every output is
aligned with the frame it describes.

Body size: the networks learn a reference-height body (:mod:`offline_train.training.data`);
every model's joints, and the mean pose, are scaled to the take's player before
they are compared with the truth in metres.

``causal_streamed`` is the causal stack's joints through the engine's One
Euro smoothing: what the engine streams (the other rows are raw network output,
as in the paper).

``--model-file NAME=FILE.onnx`` evaluates an exported streaming model file
(the shipped ``default.onnx``, an int8 one) exactly as the engine runs it:
onnxruntime through :class:`realtime.stepper.Stepper`, the take's log-mel fed
in blocks of :data:`MODEL_FILE_BLOCK` frames with the states carried; raw
joints, beside ``causal`` (``model_files`` {name: …} in ``eval.json``).

Baselines that need no training: ``mean_pose`` (the training split's mean
pose on every frame) and ``pitch_lowest_position`` (bowing/fingering from a
pitch tracker and the lowest-position rule, :func:`pitch_lowest_position`).

Metrics (:mod:`offline_train.evaluation.metrics`) are computed per take and averaged
over takes; ``groups`` averages them per piece, performer, sound and
condition — ``held_out_performer`` / ``held_out_sound`` mark test takes whose
performer / sound never occurs in the training split, which is how
generalisation shows.

OUT gets ``eval.json`` (top level: ``causal``, ``bidirectional`` when given,
``baselines`` {name: …}, ``model_files`` and ``latency_sweep`` when given, ``meta``), ``eval.md``
(the tables), ``l1_groups.png`` (per-joint-group L1 of every model),
``trajectory_right_wrist.png`` (x, y, z of the right wrist over ~10 s, true vs
causal vs bidirectional) and, with a sweep, ``latency_sweep.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models import features as F
from models import labels as L
from models import skeleton as S
from models.baselines import STACK, uses_labels
from models.networks import BowingFingeringNet, NetConfig
from offline_train.training import train as TR
from offline_train.training.data import DataError, Stats, Take, load_split

from . import metrics as M

# ---------------------------------------------------------------- constants
# pitch tracking + lowest-position baseline
PITCH_FRAME_LENGTH = F.N_FFT  # samples (42.7 ms at 24 kHz): the window of the model's own features
PITCH_FMIN_MIDI = L.VIOLIN_LOWEST_MIDI - 1  # a semitone of margin below open G
PITCH_FMAX_MIDI = L.VIOLIN_HIGHEST_MIDI + 1
PITCH_RESOLUTION = 0.25  # semitones per pYIN pitch bin (0.1 costs ~7× the time for no gain in MIDI)
PITCH_MAX_TRANSITION = 72.0  # octaves/s the pYIN HMM allows (librosa: 35.9): leaps of two octaves within
#                              a 50 ms string crossing are violin playing; slower limits give octave errors
MIN_NOTE_FRAMES = 3  # pitch/voicing runs shorter than this (50 ms at 60 fps) join their neighbour
ONSET_MIN_GAP_FRAMES = MIN_NOTE_FRAMES  # an onset this close to a pitch change is the same note start
ONSET_RISE_FRAMES = MIN_NOTE_FRAMES  # an onset must be louder over this many frames than over as many before
FIRST_BOW = L.DOWN  # the bow rule's first stroke
# report
TRAJECTORY_SECONDS = 10.0
TRAJECTORY_JOINT = S.INDEX["r_wrist"]
MAIN_ROWS = (  # (key, label) of the side-by-side table; acc_* rows are added per head
    ("L1", "L1 all joints (mm)"), ("L1_RA", "L1 right arm RA (mm)"), ("L1_LA", "L1 left arm LA (mm)"),
    ("L1_LF", "L1 left fingertips LF (mm)"), ("L1_norm", "L1 normalised"), ("L1_RA_norm", "L1 RA normalised"),
    ("L1_LA_norm", "L1 LA normalised"), ("L1_LF_norm", "L1 LF normalised"), ("DTW", "DTW (m²)"),
    ("DTW_norm", "DTW normalised"), ("jerk", "jerk (m/s³)"), ("attack_F1", "bowing-attack F1"),
)
GROUP_KINDS = ("condition", "performer", "sound", "piece")
MEAN_POSE, PITCH_BASELINE = "mean_pose", "pitch_lowest_position"  # the baselines that need no training
MODEL_FILE_BLOCK = 64  # frames per onnxruntime call when a model file is evaluated
STREAMED = "causal_streamed"  # the causal joints through the engine's One Euro smoothing, as streamed
SEEN, HELD_PERFORMER, HELD_SOUND, HELD_BOTH = ("seen", "held_out_performer", "held_out_sound",
                                               "held_out_performer_and_sound")


class EvalError(RuntimeError):
    """A run, data folder or option that the evaluation cannot use; the message names it."""


# ---------------------------------------------------------------- data


@dataclass
class EvalTake:
    """A test take with what the evaluation needs beyond :class:`offline_train.training.data.Take`."""

    take: Take
    piece: str
    condition: str
    audio: np.ndarray | None = None  # (N,) float32 at ``sr``
    sr: int = F.SAMPLE_RATE

    @property
    def tags(self) -> dict[str, str]:
        t = self.take
        return {"take": t.name, "piece": self.piece, "performer": t.performer, "sound": t.sound,
                "condition": self.condition}


def condition_of(performer: str, sound: str, train_performers: set[str], train_sounds: set[str]) -> str:
    """Which of performer / sound the training split never saw: one of the four condition names."""
    new_p = bool(performer) and performer not in train_performers
    new_s = bool(sound) and sound not in train_sounds
    return HELD_BOTH if new_p and new_s else HELD_PERFORMER if new_p else HELD_SOUND if new_s else SEEN


def load_eval_takes(data: Path, split: str, train: list[Take]) -> list[EvalTake]:
    """The takes of ``split`` with piece, audio (from the .npz files when present) and held-out condition."""
    takes = load_split(data, split)
    perf = {t.performer for t in train}
    sounds = {t.sound for t in train}
    out = []
    for t in takes:
        t.joints = t.to_metres(t.joints)  # the truth in the player's metres, as predictions are scaled
        piece, audio, sr = t.name, None, F.SAMPLE_RATE
        path = Path(data) / split / f"{t.name}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                if "piece" in z.files:
                    piece = str(z["piece"])
                if "audio" in z.files:
                    audio = z["audio"].astype(np.float32)
                    sr = int(z["sr"]) if "sr" in z.files else F.SAMPLE_RATE
        out.append(EvalTake(t, piece, condition_of(t.performer, t.sound, perf, sounds), audio, sr))
    return out


def mean_pose_of(takes: list[Take]) -> np.ndarray:
    """Mean pose (75, 3) over every frame of ``takes`` (body-normalised m), accumulated in float64."""
    total = np.zeros((S.N_JOINTS, 3))
    n = 0
    for t in takes:
        total += t.joints.astype(np.float64).sum(0)
        n += len(t)
    if n == 0:
        raise EvalError("the training split has no frames for the mean pose")
    return total / n


# ---------------------------------------------------------------- runs


@dataclass
class Run:
    """A trained run folder: its motion model (stack or baseline) and, when present, its bf network."""

    path: Path
    kind: str  # "stack" or a name in models.baselines.BASELINES
    cfg: NetConfig
    stats: Stats
    motion: nn.Module
    bf: nn.Module | None = None
    fps: int | None = None

    @property
    def form(self) -> str:
        return self.cfg.form


def load_run(path: Path, device) -> Run:
    """Load ``motion.pt`` (and ``bf.pt`` when there) of a run folder; refuses mismatching configs."""
    path = Path(path)
    if not (path / "motion.pt").is_file():
        raise EvalError(f"{path}: no motion.pt (expected a run folder of offline_train.training.train)")
    try:
        ckm = TR.load_checkpoint(path / "motion.pt", "motion", map_location=device)
        cfg = ckm["config_obj"]
        kind = ckm.get("model_kind", STACK)
        stats = Stats.from_dict(ckm["stats"])
        motion = TR.build_model("motion", cfg, stats, device, kind)
        motion.load_state_dict(ckm["model"])
        bf = None
        if (path / "bf.pt").is_file():
            ckb = TR.load_checkpoint(path / "bf.pt", "bf", cfg, map_location=device)
            bf = BowingFingeringNet(cfg).to(device)
            bf.load_state_dict(ckb["model"])
    except TR.TrainError as e:
        raise EvalError(str(e)) from e
    if kind == STACK and bf is None:
        raise EvalError(f"{path}: a stack run needs bf.pt beside motion.pt")
    fps = None
    if (path / "config.json").is_file():
        fps = json.loads((path / "config.json").read_text()).get("fps")
    motion.eval()
    if bf is not None:
        bf.eval()
    return Run(path, kind, cfg, stats, motion, bf, None if fps is None else int(fps))


def check_run(run: Run, takes: list[EvalTake], what: str) -> None:
    """The run must match the data: frame rate and mel bins."""
    fps = takes[0].take.fps
    if run.fps is not None and run.fps != fps:
        raise EvalError(f"{what} {run.path}: trained at {run.fps} fps, the test data is {fps} fps")
    n_mels = takes[0].take.mel.shape[1]
    if run.cfg.n_mels != n_mels:
        raise EvalError(f"{what} {run.path}: expects {run.cfg.n_mels} mel bins, the data has {n_mels}")


@torch.no_grad()
def predict(run: Run, take: Take, device, bf_run: Run | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Whole-take output of a run: joints (T, 75, 3) float64 m and, when it reads labels, codes (T, 4).

    The networks answer for a reference-height body; the joints are scaled to
    the take's player (:attr:`Take.scale`), as the engine scales to its avatar.

    The bowing/fingering posteriors come from ``run.bf`` or else ``bf_run.bf``;
    the motion model is fed them as the stack runs (k frames late beside the
    newest mel), and both outputs are then aligned to the frames.
    """
    T = len(take)
    if uses_labels(run.kind):
        src = run if run.bf is not None else bf_run
        if src is None or src.bf is None:
            raise EvalError(f"{run.path}: a {run.kind} model needs bowing/fingering posteriors and no bf "
                            "network is available (give --causal/--bidirectional stacks)")
        if src.cfg.lookahead != run.cfg.lookahead:
            raise EvalError(f"{run.path}: look-ahead {run.cfg.lookahead} cannot read the posteriors of "
                            f"{src.path} (look-ahead {src.cfg.lookahead})")
        post = TR.posteriors(src.bf, take.mel, src.stats, device, src.cfg.lookahead, aligned=False)
        labels: np.ndarray | None = L.from_onehot(TR.align_lookahead(post, src.cfg.lookahead))
    else:
        post = np.zeros((T, L.ONEHOT_DIM), np.float32)  # read by no layer of an audio-only model
        labels = None
    mel = torch.as_tensor(run.stats.norm_mel(take.mel))[None].to(device)
    run.motion.eval()
    joints = run.motion(torch.as_tensor(post, dtype=torch.float32)[None].to(device), mel)[0]
    return TR.align_lookahead(joints.double().cpu().numpy(), run.cfg.lookahead) * take.scale, labels


def open_model_file(path: Path, fps: int):
    """A :class:`realtime.stepper.Stepper` of a streaming model file, checked against the takes' fps."""
    from realtime.errors import EngineError
    from realtime.stepper import Stepper

    try:
        st = Stepper(path)
    except EngineError as e:
        raise EvalError(f"--model-file {path}: {e}") from e
    if st.fps != fps:
        raise EvalError(f"--model-file {path}: a {st.fps} fps model; the takes are {fps} fps")
    return st


def take_audio(data: Path, split: str, name: str) -> tuple[np.ndarray, int]:
    """A built take's audio (N,) float32 and its rate, from its npz; EvalError when the file has none."""
    path = Path(data) / split / f"{name}.npz"
    with np.load(path, allow_pickle=False) as z:
        if "audio" not in z.files:
            raise EvalError(f"{path}: no audio; a model file is evaluated on audio, as the engine hears it")
        return z["audio"].astype(np.float32), int(z["sr"]) if "sr" in z.files else F.SAMPLE_RATE


def stream_audio(stepper, audio: np.ndarray, sr: int, n_frames: int | None = None, *, decoder=None):
    """A model file's answers for a recording, exactly as the engine gives them: the audio streamed
    through :class:`realtime.engine.Engine` (features, the heard pitch, the decoded fingering the motion
    network plays, the model's states carried), unpaced and unsmoothed, one hop a chunk; ``n_frames``:
    the frames to answer (default all the audio holds); ``decoder``: the fingering decoder's settings
    (a :class:`realtime.fingering.DecoderConfig`; default the engine's).

    Returns :class:`Streamed`: posteriors (T, C) per head, joints (T, 75, 3) body-normalised m, the
    engine's codes (bow as the network says; string, finger and position as decoded), heard f0 and
    frame times, aligned with the frames (look-ahead undone).
    """
    from realtime.engine import Engine
    from realtime.record import Recorder
    from realtime.sources import Chunk

    rate = stepper.info.sample_rate
    x = np.asarray(audio, dtype=np.float32)
    if sr != rate:
        import soxr

        x = soxr.resample(x, sr, rate).astype(np.float32)
    hop = stepper.info.features.hop
    if n_frames is not None:
        x = x[: n_frames * hop]
    rec = Recorder()
    engine = Engine(stepper, [rec], max_lag_s=None, decoder=decoder)
    engine.run((Chunk(x[i : i + hop], 0.0, min(i + hop, len(x)) / rate) for i in range(0, len(x), hop)),
               flush=True)
    a = rec.arrays(stepper.fps)
    return Streamed({h: a[f"post_{h}"] for h in L.HEADS}, a["joints"], np.stack([a[h] for h in L.HEADS], 1),
                    a["pitch_hz"], a["time"], a["pitch_confidence"])


def stream_model_file(stepper, take: Take, audio: np.ndarray, sr: int, *, decoder=None):
    """:func:`stream_audio` of a take: one answer per mel frame of the take (checked); ``decoder``: the
    fingering decoder's settings (default the engine's)."""
    out = stream_audio(stepper, audio, sr, len(take.mel), decoder=decoder)
    if len(out.joints) != len(take.mel):
        raise EvalError(f"{take.name}: the engine answered {len(out.joints)} frames for {len(take.mel)} mel "
                        "frames")
    return out


class Streamed:
    """What :func:`stream_audio` returns: the engine's answers for a recording, frame by frame."""

    def __init__(self, posteriors: dict[str, np.ndarray], joints: np.ndarray, codes: np.ndarray,
                 pitch_hz: np.ndarray, time_s: np.ndarray, pitch_confidence: np.ndarray) -> None:
        self.posteriors, self.joints, self._codes = posteriors, joints, codes
        self.pitch_hz, self.time = pitch_hz, time_s
        self.pitch_confidence = pitch_confidence

    def codes(self) -> np.ndarray:
        return self._codes


def predict_model_file(stepper, take: Take, audio: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
    """A model file's answers for a whole take, streamed as the engine does.

    Returns joints (T, 75, 3) m of the take's player and codes (T, 4), aligned with the frames.
    """
    out = stream_model_file(stepper, take, audio, sr)
    return out.joints.astype(np.float64) * take.scale, out.codes()


def smooth_as_streamed(joints: np.ndarray, fps: int) -> np.ndarray:
    """(T, 75, 3) joints through the engine's default One Euro filter, frame by frame."""
    from realtime.smoothing import joint_filter

    f = joint_filter(fps)
    return np.stack([f(j, (i + 1) / fps) for i, j in enumerate(joints)])


# ---------------------------------------------------------------- pitch + lowest-position baseline


def _merge_short_runs(values: np.ndarray, min_len: int) -> np.ndarray:
    """(T,) ints: runs of equal values shorter than ``min_len`` take the value of the last long run before
    them (the first long run for a short start). Unchanged when no run is long enough."""
    v = np.asarray(values)
    if v.size == 0:
        return v.copy()
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
    lens = np.diff(np.r_[starts, v.size])
    long_ = lens >= min_len
    if not long_.any():
        return v.copy()
    idx = np.arange(starts.size)
    last_long = np.maximum.accumulate(np.where(long_, idx, -1))
    last_long[last_long < 0] = np.flatnonzero(long_)[0]
    return np.repeat(v[starts[last_long]], lens)


def _fingering_table() -> np.ndarray:
    """(VIOLIN_HIGHEST_MIDI + 1, 3) int64: (string, position, finger) of the lowest-position rule
    per MIDI pitch; rows below the violin's range are unused."""
    from offline_train.dataset.planner import lowest_position_fingering

    tab = np.zeros((L.VIOLIN_HIGHEST_MIDI + 1, 3), np.int64)
    for p in range(L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI + 1):
        tab[p] = lowest_position_fingering(p)
    return tab


def track_pitch(audio: np.ndarray, sr: int, n_frames: int, fps: int) -> np.ndarray:
    """Frame-wise MIDI pitch of a mono take: (n_frames,) int64, −1 unvoiced or outside the violin's range.

    librosa's pYIN at 24 kHz, window :data:`PITCH_FRAME_LENGTH`, hop = 24 000 / fps
    (400 at 60 fps). Framing as the model's features: the audio is preceded by
    ``window − hop`` zeros and ``center=False``, so frame t's window ends at
    sample (t + 1)·hop and sees no later sample. pYIN's voicing/pitch HMM is
    decoded over the whole take (Viterbi), so the tracker as a whole is
    offline — an upper bound for a streaming tracker of its kind. Pitch runs
    shorter than :data:`MIN_NOTE_FRAMES` frames (vibrato across a semitone
    boundary, glitches) join their neighbour.
    """
    import librosa

    a = F.check_audio(audio)
    if sr != F.SAMPLE_RATE:
        import soxr

        a = soxr.resample(a, sr, F.SAMPLE_RATE)
    cfg = F.FeatureConfig(fps=fps)
    padded = np.concatenate([np.zeros(PITCH_FRAME_LENGTH - cfg.hop), a])
    midi = np.full(n_frames, -1, np.int64)
    if len(padded) < PITCH_FRAME_LENGTH:
        return midi
    f0, voiced, _ = librosa.pyin(
        padded, fmin=float(librosa.midi_to_hz(PITCH_FMIN_MIDI)),
        fmax=float(librosa.midi_to_hz(PITCH_FMAX_MIDI)), sr=F.SAMPLE_RATE, frame_length=PITCH_FRAME_LENGTH,
        hop_length=cfg.hop, center=False, resolution=PITCH_RESOLUTION,
        max_transition_rate=PITCH_MAX_TRANSITION)
    n = min(n_frames, len(f0))
    ok = voiced[:n] & np.isfinite(f0[:n])
    m = np.full(n, -1, np.int64)
    m[ok] = np.rint(librosa.hz_to_midi(f0[:n][ok])).astype(np.int64)
    m[(m < L.VIOLIN_LOWEST_MIDI) | (m > L.VIOLIN_HIGHEST_MIDI)] = -1
    midi[:n] = _merge_short_runs(m, MIN_NOTE_FRAMES)
    return midi


def pitch_lowest_position(audio: np.ndarray, sr: int, n_frames: int, fps: int,
                          mel: np.ndarray | None = None) -> np.ndarray:
    """The pitch-tracking baseline for bowing/fingering: (n_frames, 4) int8 codes.

    Voiced frames: :func:`track_pitch` → MIDI →
    :func:`offline_train.dataset.planner.lowest_position_fingering` → string, position, finger;
    unvoiced frames: "none" on every head.
    Bow rule: a new stroke at every note start — the start of a voiced run, a
    change of tracked pitch, or a spectral-flux onset of ``mel`` (T, 128) raw
    log-mel, when given, at least :data:`ONSET_MIN_GAP_FRAMES` from another
    start (repeated notes) — strokes alternating from a down-bow, across rests
    too; unvoiced frames have bow "none".
    """
    midi = track_pitch(audio, sr, n_frames, fps)
    out = np.tile(L.NONE_ROW, (n_frames, 1))
    voiced = midi >= 0
    if not voiced.any():
        return out
    tab = _fingering_table()
    s_p_f = tab[midi[voiced]]
    out[voiced, 1] = s_p_f[:, 0]
    out[voiced, 3] = s_p_f[:, 1]
    out[voiced, 2] = s_p_f[:, 2]
    starts = voiced & np.r_[True, midi[1:] != midi[:-1]]
    if mel is not None and len(mel) == n_frames:
        for t in _onsets(mel, fps):
            lo, hi = max(0, t - ONSET_MIN_GAP_FRAMES + 1), min(n_frames, t + ONSET_MIN_GAP_FRAMES)
            if voiced[t] and not starts[lo:hi].any():
                starts[t] = True
    stroke = np.cumsum(starts) - 1  # index of the stroke each frame belongs to
    bow = np.where(stroke % 2 == 0, FIRST_BOW, 1 - FIRST_BOW)
    out[voiced, 0] = bow[voiced]
    return out


def _onsets(mel: np.ndarray, fps: int) -> np.ndarray:
    """Note attacks in a raw log-mel (T, 128): (K,) int64 frames, ascending.

    Spectral-flux peaks (librosa's onset envelope and peak picking) where the
    level rises: the mean log mel power of the :data:`ONSET_RISE_FRAMES` frames
    from the peak on exceeds that of as many frames before it. A release
    (a click, then silence) also makes flux but no rise.
    """
    import librosa

    m = np.asarray(mel, np.float64)
    hop = F.SAMPLE_RATE // fps
    env = librosa.onset.onset_strength(S=m.T, sr=F.SAMPLE_RATE, center=False)
    peaks = np.asarray(librosa.onset.onset_detect(onset_envelope=env, sr=F.SAMPLE_RATE, hop_length=hop,
                                                  units="frames"), dtype=np.int64)
    level = np.log(np.exp(m).sum(axis=1))  # (T,) log of the frame's total mel power
    c = np.r_[0.0, np.cumsum(level)]
    w = ONSET_RISE_FRAMES
    peaks = peaks[(peaks >= w) & (peaks + w <= len(m))]
    rise = (c[peaks + w] - c[peaks]) - (c[peaks] - c[peaks - w])
    return peaks[rise > 0]


# ---------------------------------------------------------------- evaluating


@dataclass
class ModelReport:
    """Per-take records of one model; :meth:`summary` averages them."""

    name: str
    records: list[dict] = field(default_factory=list)
    source: str = ""

    def summary(self) -> dict:
        metric_recs = [{k: v for k, v in r.items() if k not in _TAG_KEYS} for r in self.records]
        out = M.average(metric_recs)
        out["n_takes"] = len(self.records)
        if self.source:
            out["run"] = self.source
        groups: dict[str, dict] = {}
        for g in GROUP_KINDS:
            values = sorted({r[g] for r in self.records})
            groups[g] = {}
            for v in values:
                sel = [m for m, r in zip(metric_recs, self.records, strict=True) if r[g] == v]
                groups[g][v] = {**M.average(sel), "n_takes": len(sel)}
        out["groups"] = groups
        out["per_take"] = self.records
        return out


_TAG_KEYS = ("take", "piece", "performer", "sound", "condition", "frames")


def add_take_metrics(name: str, runs_out: dict, et: EvalTake, joints: np.ndarray | None,
                    labels: np.ndarray | None, norm: M.PoseNorm, dtw_stride: int, source: str = "") -> None:
    """Add one take's metrics of model ``name`` to ``runs_out`` {name: ModelReport}.

    joints (T, 75, 3) m and/or labels (T, 4) codes, aligned with the take's frames; None: not produced.
    """
    t = et.take
    rec: dict = {**et.tags, "frames": len(t)}
    if joints is not None:
        rec.update(M.joint_metrics(joints, t.joints, t.fps, norm, dtw_stride=dtw_stride))
    if labels is not None:
        rec.update(M.label_metrics(labels, t.labels, t.fps, t.notes))
    runs_out.setdefault(name, ModelReport(name, source=source)).records.append(rec)


def evaluate(data: Path, causal: Path, out: Path, *, bidirectional: Path | None = None,
             baselines: dict[str, Path] | None = None, sweep: dict[int, Path] | None = None,
             split: str = "test", dtw_stride: int = 1, pitch_baseline: bool = True,
             device: str | None = None, sources: tuple[str, ...] | None = None,
             model_files: dict[str, Path] | None = None, log=print) -> dict:
    """Run the whole evaluation and write OUT (see the module docstring); returns the eval.json object."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        train = load_split(data, "train")
        takes = load_eval_takes(data, split, train)
    except DataError as e:
        raise EvalError(str(e)) from e
    if sources:
        takes = [t for t in takes if t.take.source in sources]
        if not takes:
            raise EvalError(f"no {split} takes from source(s) {', '.join(sources)} in {data}")
    norm = M.PoseNorm.from_joints([t.joints for t in train])
    mean_pose = mean_pose_of(train)
    fps = takes[0].take.fps
    del train

    stacks: dict[str, Run] = {"causal": load_run(causal, dev)}
    if bidirectional is not None:
        stacks["bidirectional"] = load_run(bidirectional, dev)
    for name, run in stacks.items():
        check_run(run, takes, f"--{name}")
        if run.kind != STACK:
            raise EvalError(f"--{name} {run.path}: a {run.kind!r} baseline run, expected a stack run")
        if run.form != name:
            raise EvalError(f"--{name} {run.path}: a {run.form} run")
    base_runs: dict[str, Run] = {}
    for name, path in (baselines or {}).items():
        if name in (MEAN_POSE, PITCH_BASELINE):
            raise EvalError(f"--baseline {name}: that name is the built-in baseline's; pick another")
        base_runs[name] = load_run(path, dev)
        check_run(base_runs[name], takes, f"--baseline {name}")
    sweep_runs = {k: load_sweep_run(k, path, takes, dev) for k, path in sorted((sweep or {}).items())}
    steppers = {name: (path, open_model_file(path, fps)) for name, path in (model_files or {}).items()}

    reports: dict[str, ModelReport] = {}
    base_reports: dict[str, ModelReport] = {}
    file_reports: dict[str, ModelReport] = {}
    for i, et in enumerate(takes):
        t = et.take
        log(f"evaluate: take {i + 1}/{len(takes)} {t.name} ({len(t)} frames, {et.condition})")
        for name, run in stacks.items():
            j, lab = predict(run, t, dev)
            add_take_metrics(name, reports, et, j, lab, norm, dtw_stride, str(run.path))
            if name == "causal":
                add_take_metrics(STREAMED, reports, et, smooth_as_streamed(j, t.fps), None, norm, dtw_stride,
                                 f"{run.path} + the engine's One Euro smoothing")
        for name, (path, stepper) in steppers.items():
            if et.audio is None:
                raise EvalError(f"--model-file {path}: take {t.name} has no audio; a model file is evaluated "
                                "on the audio, as the engine hears it")
            j, lab = predict_model_file(stepper, t, et.audio, et.sr)
            add_take_metrics(name, file_reports, et, j, lab, norm, dtw_stride,
                             f"{path} ({stepper.info.weights} weights, onnxruntime)")
        for name, run in base_runs.items():
            j, _ = predict(run, t, dev, stacks.get(run.form, stacks["causal"]))
            add_take_metrics(name, base_reports, et, j, None, norm, dtw_stride, f"{run.path} ({run.kind})")
        add_take_metrics(MEAN_POSE, base_reports, et,
                         np.broadcast_to(mean_pose * t.scale, t.joints.shape), None,
                         norm, dtw_stride, "training split mean pose")
        if pitch_baseline and et.audio is not None:
            lab = pitch_lowest_position(et.audio, et.sr, len(t), t.fps, t.mel)
            add_take_metrics(PITCH_BASELINE, base_reports, et, None, lab, norm, dtw_stride,
                            "pYIN + lowest-position rule + alternating bows")

    result: dict = {name: rep.summary() for name, rep in reports.items()}
    result["baselines"] = {name: rep.summary() for name, rep in base_reports.items()}
    if file_reports:
        result["model_files"] = {name: rep.summary() for name, rep in file_reports.items()}
    if sweep_runs:
        result["latency_sweep"] = latency_sweep(sweep_runs, takes, dev, log)
    result["meta"] = {"data": str(data), "split": split, "sources": list(sources or []),
                      "fps": fps, "n_takes": len(takes),
                      "dtw_stride": dtw_stride, "conditions": sorted({et.condition for et in takes}),
                      "pose_norm": {"mean_m": norm.mean, "std_m": norm.std},
                      "units": {"L1": "mm", "DTW": "m^2 (accumulated)", "jerk": "m/s^3",
                                "_norm": "joints normalised by the training split's scalar mean/std"}}
    if pitch_baseline and not any(et.audio is not None for et in takes):
        result["meta"][PITCH_BASELINE] = "skipped: the test takes carry no audio"
    write_report(result, takes, stacks, out, dev)
    return result


def load_sweep_run(k: int, path: Path, takes: list[EvalTake], dev) -> Run:
    """A causal stack run that must have been trained with look-ahead ``k`` frames."""
    run = load_run(path, dev)
    check_run(run, takes, f"--latency-sweep {k}")
    if run.kind != STACK or run.form != "causal":
        raise EvalError(f"--latency-sweep {k}={path}: expected a causal stack run")
    if run.cfg.lookahead != k:
        raise EvalError(f"--latency-sweep {k}={path}: the run was trained with look-ahead "
                        f"{run.cfg.lookahead}, not {k}")
    return run


def latency_sweep(runs: dict[int, Run], takes: list[EvalTake], dev, log=print) -> list[dict]:
    """Per look-ahead k: L1 (mm), per-head frame accuracy and algorithmic latency (1 + k) hops / fps in ms."""
    rows = []
    for k, run in sorted(runs.items()):
        path = run.path
        recs = []
        for et in takes:
            j, lab = predict(run, et.take, dev)
            assert lab is not None  # a stack reads labels
            r = {"L1": M.l1(j, et.take.joints) * M.MM_PER_M}
            r.update(M.label_metrics(lab, et.take.labels, et.take.fps, et.take.notes))
            recs.append(r)
        fps = takes[0].take.fps
        row = {"lookahead": k, "latency_ms": 1000.0 * (1 + k) / fps, "run": str(path), **M.average(recs)}
        log(f"evaluate: look-ahead {k}: L1 {row['L1']:.1f} mm, latency {row['latency_ms']:.1f} ms")
        rows.append(row)
    return rows


# ---------------------------------------------------------------- report


def _jsonable(x):
    """NaN/inf → None, numpy scalars → Python, recursively."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _fmt(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(v)
    a = abs(v)
    if a != 0 and (a >= 1e5 or a < 1e-3):
        return f"{v:.3g}"
    return f"{v:.{digits}f}" if a < 10 else f"{v:.1f}"


def _models(result: dict) -> dict[str, dict]:
    cols = {k: result[k] for k in ("causal", STREAMED, "bidirectional") if k in result}
    cols.update({f"{k} (model file)": v for k, v in result.get("model_files", {}).items()})
    cols.update({f"{k} (baseline)": v for k, v in result["baselines"].items()})
    return cols


def markdown(result: dict) -> str:
    """The Markdown report of an eval.json object."""
    cols = _models(result)
    meta = result["meta"]
    lines = [f"# Evaluation on `{meta['data']}` / {meta['split']}", "",
             f"{meta['n_takes']} takes at {meta['fps']} fps; metrics per take, averaged over takes. "
             "L1 in mm, DTW in m² (exact, squared-Euclidean local cost"
             + ("" if meta["dtw_stride"] == 1 else f", every {meta['dtw_stride']}th frame")
             + "), jerk in m/s³; "
             "*normalised*: joints divided by the training split's scalar std "
             f"({1000 * meta['pose_norm']['std_m']:.1f} mm), the paper's form.", ""]
    lines += ["| metric | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    rows = list(MAIN_ROWS)
    rows += [(f"acc_frame.{h}", f"frame accuracy {h}") for h in L.HEADS]
    rows += [(f"acc_note.{h}", f"note accuracy {h}") for h in L.HEADS]
    for key, label in rows:
        vals = [_get(c, key) for c in cols.values()]
        if all(v is None for v in vals):
            continue
        lines.append(f"| {label} | " + " | ".join(_fmt(v) for v in vals) + " |")
    true_jerk = next((_get(c, "jerk_true") for c in cols.values() if _get(c, "jerk_true") is not None), None)
    if true_jerk is not None:
        lines += ["", f"Jerk of the true motion: {_fmt(true_jerk)} m/s³."]
    for name in ("causal", "bidirectional"):
        if name not in result:
            continue
        for g in GROUP_KINDS:
            groups = result[name]["groups"][g]
            lines += ["", f"## {name}: by {g}", "",
                      f"| {g} | takes | L1 (mm) | L1 RA | L1 LA | L1 LF | attack F1 | "
                      + " | ".join(f"acc {h}" for h in L.HEADS) + " |",
                      "|---|---:|---:|---:|---:|---:|---:|" + "---:|" * len(L.HEADS)]
            for v, m in groups.items():
                lines.append(f"| {v or '–'} | {m['n_takes']} | " + " | ".join(
                    _fmt(_get(m, k)) for k in ("L1", "L1_RA", "L1_LA", "L1_LF", "attack_F1")) + " | "
                    + " | ".join(_fmt(_get(m, f"acc_frame.{h}")) for h in L.HEADS) + " |")
    if result.get("latency_sweep"):
        lines += ["", "## Latency sweep (causal stack)", "",
                  "| look-ahead (frames) | algorithmic latency (ms) | L1 (mm) | "
                  + " | ".join(f"acc {h}" for h in L.HEADS) + " |",
                  "|---:|---:|---:|" + "---:|" * len(L.HEADS)]
        for r in result["latency_sweep"]:
            lines.append(f"| {r['lookahead']} | {_fmt(r['latency_ms'])} | {_fmt(r['L1'])} | "
                         + " | ".join(_fmt(_get(r, f"acc_frame.{h}")) for h in L.HEADS) + " |")
    lines += ["", "Plots: `l1_groups.png`, `trajectory_right_wrist.png`"
              + (", `latency_sweep.png`" if result.get("latency_sweep") else "") + ".", ""]
    return "\n".join(lines)


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_l1_groups(result: dict, path: Path) -> None:
    """Grouped bars: L1 (mm) per joint group
    (:data:`~offline_train.evaluation.metrics.JOINT_GROUPS`), per model."""
    plt = _plt()
    cols = {k: v for k, v in _models(result).items() if "L1_groups" in v}
    groups = list(M.JOINT_GROUPS)
    fig, ax = plt.subplots(figsize=(max(7, 1.6 * len(groups)), 4))
    width = 0.8 / max(1, len(cols))
    x = np.arange(len(groups))
    for i, (name, m) in enumerate(cols.items()):
        ax.bar(x + (i - (len(cols) - 1) / 2) * width, [m["L1_groups"].get(g, np.nan) for g in groups], width,
               label=name)
    ax.set_xticks(x, [g.replace("_", " ") for g in groups])
    ax.set_ylabel("L1 (mm)")
    ax.set_title("Mean absolute joint error per body part")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectory(et: EvalTake, preds: dict[str, np.ndarray], path: Path) -> None:
    """x, y, z (m) of the right wrist, ~:data:`TRAJECTORY_SECONDS` mid-take: the truth and each model."""
    plt = _plt()
    t = et.take
    n = min(len(t), int(round(TRAJECTORY_SECONDS * t.fps)))
    s = (len(t) - n) // 2
    time_s = (np.arange(s, s + n) + 1.0) / t.fps  # frame t ends at (t + 1) / fps
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for a, ax in enumerate(axes):
        ax.plot(time_s, t.joints[s : s + n, TRAJECTORY_JOINT, a], color="black", lw=1.6, label="true")
        for name, j in preds.items():
            ax.plot(time_s, j[s : s + n, TRAJECTORY_JOINT, a], lw=1.1, label=name)
        ax.set_ylabel(f"{'xyz'[a]} (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title(f"right wrist, {t.name}")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_latency(rows: list[dict], path: Path) -> None:
    """Per-head frame accuracy and L1 (mm) against algorithmic latency (ms)."""
    plt = _plt()
    lat = [r["latency_ms"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for h in L.HEADS:
        a1.plot(lat, [_get(r, f"acc_frame.{h}") for r in rows], "o-", label=h)
    a1.set_xlabel("algorithmic latency (ms)")
    a1.set_ylabel("frame accuracy")
    a1.legend()
    a1.grid(alpha=0.3)
    a2.plot(lat, [r["L1"] for r in rows], "o-", color="black")
    for r in rows:
        a2.annotate(f"k={r['lookahead']}", (r["latency_ms"], r["L1"]), fontsize=8)
    a2.set_xlabel("algorithmic latency (ms)")
    a2.set_ylabel("L1 (mm)")
    a2.ticklabel_format(axis="y", useOffset=False)
    a2.grid(alpha=0.3)
    fig.suptitle("causal stack: accuracy and error vs look-ahead")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(result: dict, takes: list[EvalTake], stacks: dict[str, Run], out: Path, dev) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    clean = _jsonable(result)
    (out / "eval.json").write_text(json.dumps(clean, indent=2))
    (out / "eval.md").write_text(markdown(clean))
    plot_l1_groups(clean, out / "l1_groups.png")
    et = max(takes, key=lambda e: len(e.take))
    preds = {name: predict(run, et.take, dev)[0] for name, run in stacks.items()}
    plot_trajectory(et, preds, out / "trajectory_right_wrist.png")
    if clean.get("latency_sweep"):
        plot_latency(clean["latency_sweep"], out / "latency_sweep.png")


# ---------------------------------------------------------------- CLI


def _name_path(spec: str, flag: str) -> tuple[str, Path]:
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise EvalError(f"{flag} expects NAME=RUN, got {spec!r}")
    return name, Path(path)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.evaluate",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a built dataset (or the authors' layout)")
    ap.add_argument("--causal", type=Path, required=True, help="causal stack run folder (bf.pt, motion.pt)")
    ap.add_argument("--bidirectional", type=Path, help="bidirectional stack run folder (the reference)")
    ap.add_argument("--baseline", action="append", default=[], metavar="NAME=RUN",
                    help="a baseline run (train --model audio_lstm|single_branch); repeatable")
    ap.add_argument("--latency-sweep", nargs="+", default=[], metavar="K=RUN",
                    help="causal stack runs trained with look-ahead K frames")
    ap.add_argument("--model-file", action="append", default=[], metavar="NAME=FILE.onnx",
                    help="an exported streaming model file, evaluated as the engine runs it; repeatable")
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", action="append", default=[], metavar="NAME",
                    help="only takes of this source (ytvf, tnua, music21); repeatable")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dtw-stride", type=int, default=1,
                    help="DTW on every N-th frame (1: exact on all frames; O(T²) time)")
    ap.add_argument("--no-pitch-baseline", action="store_true",
                    help="skip the pYIN + lowest-position baseline")
    ap.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    a = ap.parse_args(argv)
    if a.dtw_stride < 1:
        ap.error("--dtw-stride must be at least 1")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        baselines = dict(_name_path(s, "--baseline") for s in a.baseline)
        sweep = {}
        for s in a.latency_sweep:
            k, path = _name_path(s, "--latency-sweep")
            if not k.isdigit():
                raise EvalError(f"--latency-sweep expects K=RUN with K the look-ahead in frames, got {s!r}")
            sweep[int(k)] = path
        result = evaluate(a.data, a.causal, a.out, bidirectional=a.bidirectional, baselines=baselines,
                          sweep=sweep, split=a.split, dtw_stride=a.dtw_stride,
                          pitch_baseline=not a.no_pitch_baseline, device=a.device,
                          sources=tuple(a.source) or None,
                          model_files=dict(_name_path(s, "--model-file") for s in a.model_file),
                          log=lambda s: print(s, file=sys.stderr))
    except (EvalError, M.MetricError) as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 2
    c = result["causal"]
    print(f"evaluate: causal L1 {c['L1']:.1f} mm, frame accuracy "
          + ", ".join(f"{h} {c['acc_frame'][h]:.3f}" for h in L.HEADS) + f"; report in {a.out}/eval.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
