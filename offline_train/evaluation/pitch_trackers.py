"""Which per-frame pitch tracker the engine runs: measured side by side on real violin audio (DESIGN.md §8b).

Every tracker sits behind one small interface (:class:`Tracker`: 24 kHz mono audio → :class:`Track` of frame
times, f0 in Hz with 0 where the tracker says unvoiced, a voicing confidence, and the raw pitch it would give
on every frame). Each track is put on the engine's 60 fps grid (frame ``t`` ends at sample ``(t + 1) * 400``
at 24 kHz, DESIGN.md §3; its value is the pitch sounding at that instant) and scored on

* the 7 Coler2011 phrases against their f0 reference (a YIN-family tracker, so "agreement", not truth): raw
  pitch and chroma accuracy (|error| < 50 cents on reference-voiced frames, voicing decision ignored, as
  mir_eval), octave errors, gross errors (> 1 semitone, or no pitch at all), voicing recall at the tracker's
  own threshold, voicing on reference-unvoiced frames, and the AUC of the confidence for "the pitch is right";
* the 58 Iowa single notes against their labelled MIDI note (A440): share of voiced frames within 50 cents,
  note-level accuracy (median f0 of the voiced frames), octave errors, the median deviation in cents (tuning),
  and voicing false alarms on the leading/trailing silence (RMS below -50 dB of the note's peak);
* cost: CPU time per second of audio on one thread, whole file; and, for the causal framing, per 60 fps frame.

:class:`CausalSwiftF0` is the engine candidate: swift-f0's ONNX model called directly (numpy + onnxruntime,
no torch, not even the ``swift_f0`` Python package) on the most recent window of audio that ends at most
``lookahead_ms`` after the frame's end, one call per 60 fps frame. swift-f0's own ``PitchStream`` waits for
10 model frames (176 ms) of future; the model's receptive field is ±2792 samples at 16 kHz around a frame's
centre, so a frame centred on the engine frame's end with a look-ahead under 175 ms sees zeros for the rest.

Run: ``python -m offline_train.evaluation.pitch_trackers [--data ROOT] [--trackers swift,crepe-tiny,...]
[--lookaheads 0,25,50] [--json out.json]``. torchcrepe and pesto need torch (the ``train`` extra); both import
``torchaudio`` only to read files, which is not done here, so a stand-in module is used when no torchaudio
that loads is installed (no torchaudio wheel on PyPI matches torch 2.13).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import importlib.util
import json
import sys
import time
import types
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models import features as F
from offline_train.fetch import default_data_root

SR = F.SAMPLE_RATE  # 24 000 Hz, the engine's rate
FPS = F.FPS  # 60
HOP = F.FeatureConfig().hop  # 400 samples
CENTS_OK = 50.0  # a frame's pitch is right when |error| < 50 cents
GROSS_CENTS = 100.0  # a gross error: more than a semitone off
SILENCE_DB = -50.0  # Iowa: a frame is silent below this RMS relative to the note's loudest frame
RMS_WINDOW = 2048  # samples at 24 kHz (85 ms, centred on the grid instant) for that RMS
DEFAULT_TRACKERS = ("swift", "crepe-tiny", "crepe-full", "pesto", "pyin", "swift-causal", "yin-causal")
DEFAULT_LOOKAHEADS_MS = (0.0, 25.0, 50.0)
DEFAULT_PADS = ("silence", "mirror", "none")
MAX_LOOKAHEAD_MS = 50.0  # what the engine's latency budget allows beyond a frame's end


class TrackerUnavailable(RuntimeError):
    """A tracker whose package is not installed; the message is the one line to print."""


@dataclass
class Track:
    """One tracker's answer on one file.

    ``times`` are the instants (s) the frames describe (centres for offline trackers, the engine frame's end
    for the causal framing); ``f0_hz`` is 0 where the tracker calls the frame unvoiced at its own threshold;
    ``pitch_hz`` is the pitch it would give regardless of voicing (0 where it has none).
    """

    times: np.ndarray
    f0_hz: np.ndarray
    confidence: np.ndarray
    pitch_hz: np.ndarray

    def __post_init__(self) -> None:
        for name in ("times", "f0_hz", "confidence", "pitch_hz"):
            a = np.nan_to_num(np.asarray(getattr(self, name), dtype=np.float64).ravel(), nan=0.0)
            setattr(self, name, a)
        n = len(self.times)
        if not len(self.f0_hz) == len(self.confidence) == len(self.pitch_hz) == n:
            raise ValueError("times, f0_hz, confidence and pitch_hz must have one value per frame")


# ----------------------------------------------------------------------------------------------------
# metrics


def cents(est_hz, ref_hz) -> np.ndarray:
    """1200 log2(est / ref), NaN where either is not a positive frequency."""
    est = np.asarray(est_hz, dtype=np.float64)
    ref = np.asarray(ref_hz, dtype=np.float64)
    est, ref = np.broadcast_arrays(est, ref)
    out = np.full(est.shape, np.nan)
    ok = np.isfinite(est) & np.isfinite(ref) & (est > 0) & (ref > 0)
    out[ok] = 1200.0 * np.log2(est[ok] / ref[ok])
    return out


def classify(err_cents) -> dict[str, np.ndarray]:
    """Per-frame verdicts from cents errors (NaN = no pitch): ``correct`` (|e| < 50), ``chroma`` (within 50
    cents of the reference modulo octaves), ``octave`` (chroma right, pitch wrong: off by a whole number of
    octaves) and ``gross`` (|e| > 100, or no pitch)."""
    e = np.asarray(err_cents, dtype=np.float64)
    a = np.abs(e)
    with np.errstate(invalid="ignore"):
        correct = a < CENTS_OK
        folded = np.abs(np.mod(e + 600.0, 1200.0) - 600.0)
        chroma = folded < CENTS_OK
        gross = ~(a <= GROSS_CENTS)
    return {"correct": correct, "chroma": chroma, "octave": chroma & ~correct, "gross": gross}


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for the boolean ``labels`` (ties count one half); NaN if a class
    is empty."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)  # 1-based rank of each tie group's last member
    ranks = (upper - (counts - 1) / 2.0)[inverse]
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def _mean(mask) -> float:
    m = np.asarray(mask, dtype=bool)
    return float(m.mean()) if m.size else float("nan")


def phrase_metrics(ref_hz, f0_hz, pitch_hz, confidence) -> dict:
    """Scores of one tracker against a reference, all arrays on one grid (0 = unvoiced)."""
    ref = np.asarray(ref_hz, dtype=np.float64)
    f0 = np.asarray(f0_hz, dtype=np.float64)
    rv = ref > 0
    verdict = classify(cents(pitch_hz, ref))
    return {
        "frames": int(len(ref)),
        "ref_voiced": int(rv.sum()),
        "raw_pitch": _mean(verdict["correct"][rv]),
        "raw_chroma": _mean(verdict["chroma"][rv]),
        "octave": _mean(verdict["octave"][rv]),
        "gross": _mean(verdict["gross"][rv]),
        "voicing_recall": _mean((f0 > 0)[rv]),
        "voicing_false_alarm": _mean((f0 > 0)[~rv]),
        "auc": roc_auc(np.asarray(confidence)[rv], verdict["correct"][rv]),
    }


def threshold_sweep(ref_hz, pitch_hz, confidence, thresholds) -> list[dict]:
    """For each confidence threshold: the share of reference-voiced frames kept (recall), the share of kept
    frames whose pitch is right (precision) and the share of reference-unvoiced frames kept."""
    ref = np.asarray(ref_hz, dtype=np.float64)
    conf = np.asarray(confidence, dtype=np.float64)
    rv = ref > 0
    correct = classify(cents(pitch_hz, ref))["correct"]
    rows = []
    for th in thresholds:
        keep = conf >= th
        rows.append({
            "threshold": float(th),
            "recall": _mean(keep[rv]),
            "precision": _mean(correct[rv & keep]),
            "kept_right": _mean((keep & correct)[rv]),
            "false_alarm": _mean(keep[~rv]),
        })
    return rows


# ----------------------------------------------------------------------------------------------------
# the engine grid


def grid_times(n_samples: int, sr: int = SR, fps: int = FPS) -> np.ndarray:
    """The instants (s) of the complete engine frames in ``n_samples`` samples: frame ``t`` ends at sample
    ``(t + 1) * hop`` (DESIGN.md §3)."""
    if sr != SR:
        raise ValueError(f"the engine grid is defined at {SR} Hz, got {sr}")
    return F.frame_times(n_samples // (sr // fps), fps)


def resample_f0(times, f0_hz, grid, max_gap: float) -> np.ndarray:
    """f0 (0 = unvoiced) at each ``grid`` instant.

    Between two voiced frames no more than ``max_gap`` seconds apart the f0 is interpolated linearly in cents;
    otherwise the nearest frame within ``max_gap / 2`` gives its value (voiced or not); anything further from
    every frame is unvoiced. A reference that lists voiced frames only therefore stays unvoiced in its gaps.
    """
    t = np.asarray(times, dtype=np.float64)
    f = np.nan_to_num(np.asarray(f0_hz, dtype=np.float64), nan=0.0)
    g = np.asarray(grid, dtype=np.float64)
    out = np.zeros(len(g))
    if len(t) == 0:
        return out
    order = np.argsort(t, kind="stable")
    t, f = t[order], f[order]
    i = np.searchsorted(t, g, side="right") - 1  # t[i] <= g < t[i + 1]
    lo = np.clip(i, 0, len(t) - 1)
    hi = np.clip(i + 1, 0, len(t) - 1)
    d_lo = np.abs(g - t[lo])
    d_hi = np.abs(t[hi] - g)
    nearest = np.where(d_hi < d_lo, hi, lo)
    near_ok = np.minimum(d_lo, d_hi) <= max_gap / 2 + 1e-9
    out[near_ok] = f[nearest[near_ok]]
    both = (i >= 0) & (i + 1 < len(t))
    both &= (f[lo] > 0) & (f[hi] > 0) & (t[hi] - t[lo] <= max_gap + 1e-9)
    if both.any():
        span = t[hi[both]] - t[lo[both]]
        w = np.where(span > 0, (g[both] - t[lo[both]]) / np.where(span > 0, span, 1.0), 0.0)
        out[both] = np.exp2((1 - w) * np.log2(f[lo[both]]) + w * np.log2(f[hi[both]]))
    return out


def resample_value(times, values, grid, max_gap: float) -> np.ndarray:
    """A continuous per-frame value (confidence) at each ``grid`` instant: linear between frames, 0 further
    than ``max_gap / 2`` from every frame."""
    t = np.asarray(times, dtype=np.float64)
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0)
    g = np.asarray(grid, dtype=np.float64)
    if len(t) == 0:
        return np.zeros(len(g))
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    out = np.interp(g, t, v)
    j = np.clip(np.searchsorted(t, g), 1, max(1, len(t) - 1))
    dist = np.minimum(np.abs(g - t[j - 1]), np.abs(t[np.minimum(j, len(t) - 1)] - g))
    out[dist > max_gap / 2 + 1e-9] = 0.0
    return out


@dataclass
class GridTrack:
    """A :class:`Track` on the engine grid."""

    f0_hz: np.ndarray
    confidence: np.ndarray
    pitch_hz: np.ndarray


def to_grid(track: Track, grid) -> GridTrack:
    """Put a track on the engine grid (its own hop decides how far apart frames may be interpolated)."""
    hop = float(np.median(np.diff(track.times))) if len(track.times) > 1 else 1.0 / FPS
    gap = 1.5 * hop
    return GridTrack(
        resample_f0(track.times, track.f0_hz, grid, gap),
        resample_value(track.times, track.confidence, grid, gap),
        resample_f0(track.times, track.pitch_hz, grid, gap),
    )


# ----------------------------------------------------------------------------------------------------
# 24 kHz -> 16 kHz without scipy, soxr or torch (the engine side)


class Resample24to16:
    """24 kHz → 16 kHz (2/3) by a Kaiser-windowed sinc FIR at 48 kHz, numpy only.

    Output sample ``k`` lies at input time ``1.5 k``; samples outside the chunk count as zeros, so the output
    reads nothing beyond the chunk's last sample. Passband to ~6.5 kHz, about 60 dB stopband from 8 kHz.
    """

    def __init__(self, taps: int = 117, cutoff_hz: float = 7250.0, beta: float = 5.65) -> None:
        if taps % 2 == 0:
            raise ValueError("taps must be odd (a linear-phase filter centred on a sample)")
        m = np.arange(taps) - (taps - 1) / 2
        fc = cutoff_hz / 48_000.0
        self.h = (2.0 * 2.0 * fc * np.sinc(2.0 * fc * m) * np.kaiser(taps, beta)).astype(np.float64)
        self.centre = (taps - 1) // 2

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        n_out = -(-2 * len(x) // 3)  # outputs whose instant 1.5 k lies inside the chunk
        up = np.zeros(2 * len(x))
        up[::2] = x
        full = np.convolve(up, self.h)
        return full[self.centre + 3 * np.arange(n_out)].astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# trackers


def _need(module: str, pip_name: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise TrackerUnavailable(f"{module} is not installed: pip install {pip_name}") from None


def _torchaudio_stand_in() -> None:
    """torchcrepe and pesto import torchaudio only to read audio files (torchcrepe.load.audio,
    pesto.predict_from_files), which this module never calls. Where no torchaudio that loads is installed,
    a stand-in whose ``load`` raises takes its place."""
    try:
        import torchaudio  # noqa: F401

        return
    except (ImportError, OSError):
        for name in [n for n in sys.modules if n == "torchaudio" or n.startswith("torchaudio.")]:
            del sys.modules[name]
    stub = types.ModuleType("torchaudio")

    def load(*_a, **_k):
        raise RuntimeError("torchaudio is not installed (a stand-in from pitch_trackers)")

    stub.load = load  # type: ignore[attr-defined]
    stub.__version__ = "0+stand-in"  # type: ignore[attr-defined]
    sys.modules["torchaudio"] = stub


def _torch():
    torch = _need("torch", "torch  (the train extra)")
    torch.set_num_threads(1)
    return torch


def _resample(audio: np.ndarray, sr: int, to: int) -> np.ndarray:
    if sr == to:
        return np.asarray(audio, dtype=np.float32)
    import soxr

    return soxr.resample(np.asarray(audio, dtype=np.float32), sr, to, quality="HQ")


class Tracker:
    """A pitch tracker: ``track(audio, sr)`` → :class:`Track`; ``load()`` may raise TrackerUnavailable."""

    name = "?"
    threshold: float | str = 0.5  # the voicing threshold applied to the confidence for ``f0_hz``
    causal_lookahead_ms: float | None = None  # how far past a frame's end its answer reads, where known

    def load(self) -> None:  # pragma: no cover - trivial
        pass

    def track(self, audio: np.ndarray, sr: int) -> Track:
        raise NotImplementedError

    def __call__(self, audio: np.ndarray, sr: int) -> Track:
        return self.track(audio, sr)


class EngineYin(Tracker):
    """The engine's own tracker (:class:`realtime.pitch.PitchStream`: causal YIN, 20 ms window ending at the
    frame, look-ahead 0 by default), streamed hop by hop as the engine does; ``pitch_hz`` is its raw f0
    whatever the voicing (0 Hz only in silence)."""

    name = "yin-causal"

    def __init__(self, lookahead_ms: float = 0.0) -> None:
        from realtime.pitch import PitchConfig

        self.config = PitchConfig(lookahead_ms=lookahead_ms)
        self.threshold = self.config.voiced
        self.causal_lookahead_ms = lookahead_ms
        if lookahead_ms:
            self.name = f"yin-causal@{lookahead_ms:g}ms"

    def track(self, audio, sr):
        from realtime.pitch import PitchStream

        x = _resample(audio, sr, SR)
        ps = PitchStream(config=self.config)
        raw: list[tuple[float, float]] = []
        for end in range(ps.hop, len(x) + 1, ps.hop):  # frame t once sample (t + 1) * hop + look-ahead is in
            stop = end + ps.lookahead
            seg = x[max(0, stop - ps.span): stop]
            if stop > len(x):
                seg = np.concatenate([seg, np.zeros(stop - len(x), np.float32)])
            if len(seg) < ps.span:
                seg = np.concatenate([np.zeros(ps.span - len(seg), np.float32), seg])
            raw.append(ps.estimate_raw(seg))
        pitch = np.array([r[0] for r in raw])
        conf = np.array([r[1] for r in raw])
        times = F.frame_times(len(raw), FPS)
        return Track(times, np.where(conf >= self.threshold, pitch, 0.0), conf, pitch)


class SwiftOffline(Tracker):
    """swift-f0 0.3 ``SwiftF0.detect`` on the whole file (16 kHz, hop 256 = 16 ms, frame ``i`` centred at
    ``i * 16`` ms; voiced at confidence >= 0.5, the package's calibration)."""

    name = "swift"
    threshold = 0.5
    causal_lookahead_ms = 174.5  # its frame's receptive field: 2792 samples at 16 kHz past the centre

    def load(self) -> None:
        swift_f0 = _need("swift_f0", "swift-f0")
        self.detector = swift_f0.SwiftF0(threads=1, spin=False)

    def track(self, audio, sr):
        r = self.detector.detect(audio, sr)
        voiced = r.confidence >= self.threshold
        return Track(r.timestamps, np.where(voiced, r.pitch_hz, 0.0), r.confidence, r.pitch_hz)


class CrepeTracker(Tracker):
    """torchcrepe 0.0.24 (``tiny`` or ``full``) at 16 kHz, hop 10 ms, 50-2006 Hz, frame-wise decoding
    (``weighted_argmax``, as the original CREPE; the package's default Viterbi looks at the whole file);
    voiced at periodicity >= 0.21 (the threshold torchcrepe's users and its descendants use). Its 1024-sample
    frame is centred, so a frame reads 32 ms past its instant."""

    threshold = 0.21
    causal_lookahead_ms = 32.0

    def __init__(self, model: str = "tiny") -> None:
        self.model = model
        self.name = f"crepe-{model}"

    def load(self) -> None:
        self.torch = _torch()
        _torchaudio_stand_in()
        self.crepe = _need("torchcrepe", "torchcrepe")

    def track(self, audio, sr):
        torch, crepe = self.torch, self.crepe
        x = torch.from_numpy(_resample(audio, sr, 16_000)).float()[None]
        pitch, periodicity = crepe.predict(x, 16_000, 160, 50.0, crepe.MAX_FMAX, self.model,
                                           decoder=crepe.decode.weighted_argmax, return_periodicity=True,
                                           batch_size=1024, device="cpu")
        pitch, conf = pitch[0].numpy().astype(np.float64), periodicity[0].numpy().astype(np.float64)
        times = np.arange(len(pitch)) * 0.01
        return Track(times, np.where(conf >= self.threshold, pitch, 0.0), conf, pitch)


class PestoTracker(Tracker):
    """PESTO 2.0.1 (``mir-1k_g7``) at 24 kHz, hop 10 ms, centred CQT; voiced at confidence >= 0.5 (the
    package gives no threshold). Frame-wise: its longest CQT kernel (27.5 Hz) spans ~133 ms, so it reads
    ~66 ms past a frame."""

    name = "pesto"
    threshold = 0.5
    causal_lookahead_ms = 66.0

    def load(self) -> None:
        self.torch = _torch()
        _torchaudio_stand_in()
        pesto = _need("pesto", "pesto-pitch")
        self.model = pesto.load_model("mir-1k_g7", step_size=10.0, sampling_rate=SR)

    def track(self, audio, sr):
        torch = self.torch
        x = torch.from_numpy(_resample(audio, sr, SR)).float()
        with torch.inference_mode():
            pred, conf, _vol, _act = self.model(x, sr=SR, convert_to_freq=True, return_activations=True)
        pitch, conf = pred.numpy().astype(np.float64), conf.numpy().astype(np.float64)
        times = np.arange(len(pitch)) * self.model.hop_size / 1000.0
        return Track(times, np.where(conf >= self.threshold, pitch, 0.0), conf, pitch)


class PyinTracker(Tracker):
    """librosa 0.11 pYIN, the classical baseline: 24 kHz, frame 2048, hop 240 (10 ms), 65-3000 Hz, centred;
    voicing is its HMM's decision, confidence its voiced probability. Viterbi over the whole file: not
    causal."""

    name = "pyin"
    threshold = "hmm"

    def load(self) -> None:
        self.librosa = _need("librosa", "librosa")

    def track(self, audio, sr):
        lr = self.librosa
        y = _resample(audio, sr, SR)
        f0, voiced, prob = lr.pyin(y, fmin=65.4, fmax=3000.0, sr=SR, frame_length=2048, hop_length=240,
                                   fill_na=None)
        times = lr.times_like(f0, sr=SR, hop_length=240)
        return Track(times, np.where(voiced, f0, 0.0), prob, f0)


# swift-f0 0.3.0's model constants (swift_f0/core.py); tests check them against the installed package
SWIFT_SR = 16_000
SWIFT_HOP = 256
SWIFT_FMIN = 46.875
SWIFT_FMAX = 2093.75
SWIFT_SILENCE_PEAK = 1e-3
SWIFT_RECEPTIVE = 2792  # samples at 16 kHz either side of a frame's centre that change its answer (measured)


def swift_model_path() -> Path:
    """swift-f0's ``model.onnx``, found without importing the package."""
    spec = importlib.util.find_spec("swift_f0")
    if spec is None or spec.origin is None:
        raise TrackerUnavailable("swift_f0 is not installed: pip install swift-f0")
    return Path(spec.origin).parent / "model.onnx"


class CausalSwiftF0(Tracker):
    """swift-f0 run causally on the engine's 60 fps grid, one ONNX call per frame (numpy + onnxruntime).

    For engine frame ``t`` (ending at 24 kHz sample ``T = (t + 1) * 400``) it takes the 24 kHz audio
    ``[T - 384 * left_frames, T + lookahead)`` (zeros before the stream starts), resamples it to 16 kHz
    (:class:`Resample24to16`; nothing outside the window is read) so that model frame ``left_frames`` is
    centred exactly on ``T``, completes the future the model would read (its receptive field reaches 2792
    samples, 174.5 ms, past a frame's centre) and keeps that frame's pitch and confidence. ``pad`` says what
    stands in for the audio past the look-ahead:

    * ``"silence"``: zeros up to the whole receptive field, as if the stream stopped at the look-ahead;
    * ``"mirror"``: the window's audio time-reversed from its last sample (a causal continuation);
    * ``"none"``: nothing; the input ends at the look-ahead (zeros only to complete the frame's hop) and the
      model's own convolution padding takes over.

    As in swift-f0, the confidence is 0 where the last 16 ms of audio up to the frame's hop peaks below 1e-3.
    The model (STFTs and convolutions) keeps no state between calls: the state is the window of audio.
    ``left_frames = 12`` (192 ms) covers the model's reach into the past.
    """

    threshold = 0.5
    PADS = ("silence", "mirror", "none")

    def __init__(self, lookahead_ms: float = 0.0, pad: str = "silence", left_frames: int = 12,
                 threads: int = 1, sample_rate: int = SR, fps: int = FPS, fmin: float = SWIFT_FMIN,
                 fmax: float = SWIFT_FMAX, threshold: float = 0.5) -> None:
        if sample_rate != 24_000:
            raise ValueError("the causal framing resamples 24 kHz audio (the engine's rate)")
        if sample_rate % fps:
            raise ValueError(f"fps must divide {sample_rate}")
        if pad not in self.PADS:
            raise ValueError(f"pad must be one of {self.PADS}, got {pad!r}")
        la = lookahead_ms * sample_rate / 1000.0
        if la < 0 or abs(la - round(la)) > 1e-6:
            raise ValueError(f"look-ahead must be a whole number of 24 kHz samples >= 0, got {lookahead_ms}")
        self.lookahead_ms = float(lookahead_ms)
        self.causal_lookahead_ms = float(lookahead_ms)
        self.lookahead = int(round(la))
        self.pad = pad
        self.left_frames = int(left_frames)
        self.hop = sample_rate // fps
        self.sample_rate = sample_rate
        self.fps = fps
        self.fmin, self.fmax = float(fmin), float(fmax)
        self.threads = threads
        self.threshold = float(threshold)
        self.left = self.left_frames * SWIFT_HOP * 3 // 2  # 384 samples at 24 kHz per model hop
        self.window = self.left + self.lookahead
        reach = -(-SWIFT_RECEPTIVE // SWIFT_HOP) * SWIFT_HOP  # 2816: whole hops covering the reach
        self.model_len = self.left_frames * SWIFT_HOP + reach
        self.name = f"swift-causal@{lookahead_ms:g}ms/{pad}"
        self.resampler = Resample24to16()
        self.session = None
        self.reset()

    def load(self) -> None:
        ort = _need("onnxruntime", "onnxruntime")
        path = swift_model_path()
        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self._limits = {"fmin": np.asarray(self.fmin, np.float32), "fmax": np.asarray(self.fmax, np.float32)}
        self.frame_from_window(np.zeros(self.window, np.float32))  # warm-up: the first call allocates

    # -- one frame
    def model_input(self, window: np.ndarray) -> tuple[np.ndarray, int]:
        """The 16 kHz model input for one window, and how many of its samples are real audio."""
        if len(window) != self.window:
            raise ValueError(f"window must hold {self.window} samples, got {len(window)}")
        x16 = self.resampler(window)
        valid = len(x16)
        if self.pad == "none":
            need = (self.left_frames + 1) * SWIFT_HOP
        else:
            need = self.model_len
        if valid < need:
            if self.pad == "mirror":
                tail = np.resize(x16[::-1], need - valid)
            else:
                tail = np.zeros(need - valid, np.float32)
            x16 = np.concatenate([x16, tail.astype(np.float32)])
        elif self.pad != "none":
            x16 = x16[:need]
        return x16, valid

    def frame_from_window(self, window: np.ndarray) -> tuple[float, float]:
        """(pitch Hz, confidence) of the frame whose end lies ``lookahead`` samples before the end of
        ``window`` (exactly ``self.window`` samples at 24 kHz)."""
        if self.session is None:
            self.load()
        assert self.session is not None
        x16, valid = self.model_input(window)
        j = self.left_frames
        pitch, conf = self.session.run(["pitch", "confidence"], {"audio": x16[None, :], **self._limits})
        p, c = float(pitch[0, j]), float(conf[0, j])
        end = min((j + 1) * SWIFT_HOP, valid)
        gate = x16[max(0, end - SWIFT_HOP): end]
        if gate.size == 0 or float(np.abs(gate).max()) < SWIFT_SILENCE_PEAK:
            c = 0.0
        return p, c

    # -- streaming
    def reset(self) -> None:
        self._buf = np.zeros(self.window, np.float32)  # zeros before the stream starts
        self._base = -self.window  # stream index of _buf[0]
        self._received = 0
        self._next = 0  # next engine frame to emit

    def push(self, chunk: np.ndarray) -> list[tuple[int, float, float]]:
        """Feed 24 kHz samples; returns ``(frame, pitch_hz, confidence)`` for every frame that became ready
        (frame ``t`` is ready once sample ``(t + 1) * hop + lookahead`` has arrived)."""
        chunk = np.asarray(chunk, dtype=np.float32).ravel()
        self._buf = np.concatenate([self._buf, chunk])
        self._received += len(chunk)
        out = []
        while (self._next + 1) * self.hop + self.lookahead <= self._received:
            end = (self._next + 1) * self.hop + self.lookahead
            w = self._buf[end - self.window - self._base: end - self._base]
            p, c = self.frame_from_window(w)
            out.append((self._next, p, c))
            self._next += 1
        keep_from = (self._next + 1) * self.hop + self.lookahead - self.window  # next window's first sample
        drop = max(0, keep_from - self._base)
        if drop:
            self._buf = self._buf[drop:]
            self._base += drop
        return out

    def track(self, audio, sr, chunk: int | None = None, frame_times_out: list | None = None) -> Track:
        """The whole file streamed through :meth:`push` in engine hops (the tail is padded with the
        look-ahead's worth of zeros so that every complete frame is emitted, as at the end of a stream)."""
        x = _resample(audio, sr, self.sample_rate)
        n_frames = len(x) // self.hop
        self.reset()
        chunk = chunk or self.hop
        rows: list[tuple[int, float, float]] = []
        stream = np.concatenate([x, np.zeros(self.lookahead, np.float32)])
        for s in range(0, len(stream), chunk):
            t0 = time.perf_counter()
            got = self.push(stream[s: s + chunk])
            if frame_times_out is not None and got:
                frame_times_out.append((time.perf_counter() - t0) / len(got))
            rows.extend(got)
        rows = [r for r in rows if r[0] < n_frames]
        pitch = np.array([r[1] for r in rows])
        conf = np.array([r[2] for r in rows])
        times = F.frame_times(len(rows), self.fps)
        return Track(times, np.where(conf >= self.threshold, pitch, 0.0), conf, pitch)


def make_tracker(spec: str, lookaheads_ms=DEFAULT_LOOKAHEADS_MS, pads=DEFAULT_PADS) -> list[Tracker]:
    """Trackers from one name: swift, crepe-tiny, crepe-full, pesto, pyin, swift-causal (one per look-ahead
    and pad) or swift-causal@25 / swift-causal@25/silence (one look-ahead in ms, one or every pad), and the
    engine's yin-causal (or yin-causal@25: with a look-ahead)."""
    spec = spec.strip()
    if spec == "swift":
        return [SwiftOffline()]
    if spec in ("crepe-tiny", "crepe-full"):
        return [CrepeTracker(spec.split("-")[1])]
    if spec == "pesto":
        return [PestoTracker()]
    if spec == "pyin":
        return [PyinTracker()]
    if spec == "yin-causal":
        return [EngineYin()]
    if spec.startswith("yin-causal@"):
        return [EngineYin(float(spec.split("@", 1)[1].removesuffix("ms")))]
    if spec == "swift-causal":
        return [CausalSwiftF0(la, pad) for pad in pads for la in lookaheads_ms]
    if spec.startswith("swift-causal@"):
        la, _, pad = spec.split("@", 1)[1].partition("/")
        return [CausalSwiftF0(float(la.removesuffix("ms")), p) for p in ([pad] if pad else pads)]
    raise ValueError(f"unknown tracker {spec!r}: choose from {', '.join(DEFAULT_TRACKERS)}, swift-causal@MS")


# ----------------------------------------------------------------------------------------------------
# data


def load_audio(path: Path) -> np.ndarray:
    """A file as 24 kHz mono float32 (soxr HQ, the project's offline resampling)."""
    import soundfile as sf

    x, sr = sf.read(str(path), dtype="float32", always_2d=True)
    return _resample(x.mean(axis=1), sr, SR)


def read_reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A Coler2011 ``violin_N.f0.csv``: (times s, f0 Hz) of the voiced frames (CRLF lines ``time,f0``)."""
    rows = [r for r in csv.reader(Path(path).read_text().splitlines()) if len(r) >= 2 and r[0].strip()]
    a = np.array([[float(r[0]), float(r[1])] for r in rows], dtype=np.float64).reshape(-1, 2)
    return a[:, 0], a[:, 1]


def reference_on_grid(times, f0, grid) -> np.ndarray:
    """The reference on the grid; it lists voiced frames only, so frames may be joined across one hop only."""
    hop = float(np.median(np.diff(times))) if len(times) > 1 else 0.01
    return resample_f0(times, f0, grid, 1.5 * hop)


def coler_phrases(root: Path) -> list[dict]:
    folder = Path(root) / "real" / "coler2011_violin"
    out = []
    for flac in sorted(folder.glob("violin_*.flac"), key=lambda p: int(p.stem.split("_")[1])):
        ref = flac.with_name(flac.stem + ".f0.csv")
        if ref.exists():
            out.append({"name": flac.stem, "audio": flac, "ref": ref})
    return out


def iowa_notes(root: Path) -> list[dict]:
    folder = Path(root) / "real" / "iowa_violin"
    table = folder / "notes.csv"
    if not table.exists():
        return []
    with table.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{"name": r["file"].removesuffix(".flac"), "audio": folder / r["file"], "midi": int(r["midi"]),
             "string": r["string"], "note": r["note"]} for r in rows if (folder / r["file"]).exists()]


def midi_hz(midi) -> np.ndarray:
    return 440.0 * np.exp2((np.asarray(midi, dtype=np.float64) - 69.0) / 12.0)


def silence_frames(audio: np.ndarray, grid, db: float = SILENCE_DB, window: int = RMS_WINDOW) -> np.ndarray:
    """Boolean per grid frame: in the leading or trailing silence, where the RMS of ``window`` samples
    centred on the frame's instant stays below ``db`` relative to the loudest frame."""
    x = np.asarray(audio, dtype=np.float64)
    c = np.round(np.asarray(grid) * SR).astype(np.int64)
    csum = np.concatenate([[0.0], np.cumsum(x * x)])
    a = np.clip(c - window // 2, 0, len(x))
    b = np.clip(c + window // 2, 0, len(x))
    rms = np.sqrt((csum[b] - csum[a]) / np.maximum(b - a, 1))
    level = 20 * np.log10(np.maximum(rms, 1e-12) / max(float(rms.max()), 1e-12))
    active = level >= db
    out = np.zeros(len(c), dtype=bool)
    if not active.any():
        return ~out
    first, last = int(np.argmax(active)), len(active) - 1 - int(np.argmax(active[::-1]))
    out[:first] = True
    out[last + 1:] = True
    return out


def note_scores(label_hz: float, f0_hz, silent) -> dict:
    """One Iowa note: per-frame and note-level verdicts of a grid track against the labelled pitch."""
    f0 = np.asarray(f0_hz, dtype=np.float64)
    silent = np.asarray(silent, dtype=bool)
    note = ~silent
    voiced = note & (f0 > 0)
    err = cents(f0[voiced], label_hz)
    v = classify(err)
    near = err[np.abs(err) < GROSS_CENTS]
    med = float(np.median(f0[voiced])) if voiced.any() else 0.0
    nv = classify(cents([med], label_hz)) if med > 0 else None
    return {
        "note_frames": int(note.sum()),
        "voiced_frames": int(voiced.sum()),
        "in_50c": int(v["correct"].sum()),
        "octave_frames": int(v["octave"].sum()),
        "deviation_cents": float(np.median(near)) if near.size else float("nan"),
        "median_hz": med,
        "note_correct": bool(nv["correct"][0]) if nv else False,
        "note_octave": bool(nv["octave"][0]) if nv else False,
        "silence_frames": int(silent.sum()),
        "false_alarms": int((silent & (f0 > 0)).sum()),
    }


# ----------------------------------------------------------------------------------------------------
# the evaluation


@dataclass
class Result:
    tracker: str
    threshold: float | str
    lookahead_ms: float | None
    cpu_s: float = 0.0
    audio_s: float = 0.0
    frame_ms: list = field(default_factory=list)
    phrases: dict = field(default_factory=dict)  # name -> metrics
    pooled: dict = field(default_factory=dict)
    sweep: list = field(default_factory=list)
    notes: dict = field(default_factory=dict)  # name -> scores
    iowa: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)  # name -> (ref, f0, pitch, conf) arrays on the grid
    silence_conf: list = field(default_factory=list)  # Iowa: confidences on silent frames, for the sweep


def _timed(tracker: Tracker, audio: np.ndarray, frame_ms: list) -> tuple[Track, float]:
    t0 = time.process_time()
    if isinstance(tracker, CausalSwiftF0):
        per: list[float] = []
        tr = tracker.track(audio, SR, frame_times_out=per)
        frame_ms.extend(1000.0 * np.asarray(per))
    else:
        tr = tracker(audio, SR)
    return tr, time.process_time() - t0


def iowa_summary(notes: dict) -> dict:
    s = {k: sum(n[k] for n in notes.values()) for k in
         ("note_frames", "voiced_frames", "in_50c", "octave_frames", "silence_frames", "false_alarms")}
    dev = np.array([n["deviation_cents"] for n in notes.values()])
    return {
        "notes": len(notes),
        "voiced_in_50c": s["in_50c"] / max(s["voiced_frames"], 1),
        "note_voicing": s["voiced_frames"] / max(s["note_frames"], 1),
        "octave_frames": s["octave_frames"] / max(s["voiced_frames"], 1),
        "notes_correct": int(sum(n["note_correct"] for n in notes.values())),
        "notes_octave": int(sum(n["note_octave"] for n in notes.values())),
        "notes_unvoiced": int(sum(n["voiced_frames"] == 0 for n in notes.values())),
        "median_deviation_cents": float(np.nanmedian(dev)) if np.isfinite(dev).any() else float("nan"),
        "silence_frames": s["silence_frames"],
        "silence_false_alarm": s["false_alarms"] / max(s["silence_frames"], 1),
    }


SWEEP = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def evaluate(trackers: list[Tracker], root: Path, progress: bool = True) -> list[Result]:
    """Run every tracker on the Coler phrases and the Iowa notes under ``root``."""
    from tqdm import tqdm

    phrases, notes = coler_phrases(root), iowa_notes(root)
    if not phrases and not notes:
        raise FileNotFoundError(f"no Coler2011 phrases or Iowa notes under {root}/real")
    cache: dict[Path, np.ndarray] = {}

    def audio_of(p: Path) -> np.ndarray:
        if p not in cache:
            cache[p] = load_audio(p)
        return cache[p]

    results = []
    for tr in trackers:
        res = Result(tr.name, tr.threshold, tr.causal_lookahead_ms)
        files = [("phrase", p) for p in phrases] + [("note", n) for n in notes]
        for kind, item in tqdm(files, desc=tr.name, unit="file", disable=not progress, file=sys.stderr):
            x = audio_of(item["audio"])
            track, cpu = _timed(tr, x, res.frame_ms)
            res.cpu_s += cpu
            res.audio_s += len(x) / SR
            grid = grid_times(len(x))
            g = to_grid(track, grid)
            if kind == "phrase":
                ref = reference_on_grid(*read_reference(item["ref"]), grid)
                res.phrases[item["name"]] = phrase_metrics(ref, g.f0_hz, g.pitch_hz, g.confidence)
                res.grid[item["name"]] = (ref, g.f0_hz, g.pitch_hz, g.confidence)
            else:
                silent = silence_frames(x, grid)
                res.notes[item["name"]] = note_scores(float(midi_hz(item["midi"])), g.f0_hz, silent)
                res.silence_conf.append(g.confidence[silent])
        if res.grid:
            ref, f0, pitch, conf = (np.concatenate([v[i] for v in res.grid.values()]) for i in range(4))
            res.pooled = phrase_metrics(ref, f0, pitch, conf)
            res.sweep = threshold_sweep(ref, pitch, conf, SWEEP)
        if res.notes:
            res.iowa = iowa_summary(res.notes)
        results.append(res)
    return results


# ----------------------------------------------------------------------------------------------------
# tables


def _pct(v) -> str:
    return "   -" if v is None or not np.isfinite(v) else f"{100 * v:5.1f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    def line(cells: list[str]) -> str:
        pairs = enumerate(zip(cells, widths, strict=True))
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in pairs)

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def coler_table(results: list[Result]) -> str:
    """Pooled over the 7 phrases (frames weighted equally), every metric."""
    header = ["tracker", "ref.v", "ref.unv", "RPA%", "RCA%", "oct%", "gross%", "v.rec%", "v.fa%", "AUC"]
    rows = []
    for r in results:
        m = r.pooled
        if m:
            unv = str(m["frames"] - m["ref_voiced"])
            rows.append([r.tracker, str(m["ref_voiced"]), unv, _pct(m["raw_pitch"]), _pct(m["raw_chroma"]),
                         _pct(m["octave"]), _pct(m["gross"]), _pct(m["voicing_recall"]),
                         _pct(m["voicing_false_alarm"]), f"{m['auc']:.3f}"])
    return _table(header, rows)


PHRASE_METRICS = {"raw_pitch": "RPA%", "raw_chroma": "RCA%", "octave": "oct%", "gross": "gross%",
                  "voicing_recall": "v.rec%"}


def coler_phrase_table(results: list[Result], metric: str) -> str:
    """One metric per phrase (columns) and tracker (rows), with the pooled value last."""
    names = list(dict.fromkeys(k for r in results for k in r.phrases))
    header = [f"{PHRASE_METRICS[metric]} per phrase", *(n.replace("violin_", "#") for n in names), "pooled"]
    rows = []
    for r in results:
        if r.phrases:
            rows.append([r.tracker] + [_pct(r.phrases[n][metric]) if n in r.phrases else "-" for n in names]
                        + [_pct(r.pooled[metric])])
    return _table(header, rows)


def iowa_table(results: list[Result]) -> str:
    header = ["tracker", "v.in50c%", "note.v%", "oct.fr%", "notes ok", "oct", "unvoiced", "dev.c",
              "sil.fa%", "sil.fr"]
    rows = []
    for r in results:
        s = r.iowa
        if not s:
            continue
        rows.append([r.tracker, _pct(s["voiced_in_50c"]), _pct(s["note_voicing"]), _pct(s["octave_frames"]),
                     f"{s['notes_correct']}/{s['notes']}", str(s["notes_octave"]), str(s["notes_unvoiced"]),
                     f"{s['median_deviation_cents']:+.1f}", _pct(s["silence_false_alarm"]),
                     str(s["silence_frames"])])
    return _table(header, rows)


def cost_table(results: list[Result]) -> str:
    header = ["tracker", "thresh", "reads ahead", "CPU s / s audio", "CPU ms / frame", "wall ms / frame",
              "wall p99 ms", "audio s"]
    rows = []
    for r in results:
        fm = np.asarray(r.frame_ms)
        la = "-" if r.lookahead_ms is None else f"{r.lookahead_ms:g} ms"
        th = r.threshold if isinstance(r.threshold, str) else f"{r.threshold:g}"
        mean = f"{fm.mean():.3f}" if fm.size else "-"
        p99 = f"{np.percentile(fm, 99):.3f}" if fm.size else "-"
        cpu = f"{r.cpu_s / max(r.audio_s, 1e-9):.4f}"
        per = f"{1000 * r.cpu_s / fm.size:.3f}" if fm.size else "-"
        rows.append([r.tracker, th, la, cpu, per, mean, p99, f"{r.audio_s:.1f}"])
    return _table(header, rows)


def sweep_table(results: list[Result]) -> str:
    header = ["tracker", "thresh", "recall%", "precision%", "kept&right%", "ref-unv kept%", "Iowa sil.fa%"]
    rows = []
    for r in results:
        for s in r.sweep:
            fa = _silence_fa_at(r, s["threshold"])
            rows.append([r.tracker, f"{s['threshold']:.1f}", _pct(s["recall"]), _pct(s["precision"]),
                         _pct(s["kept_right"]), _pct(s["false_alarm"]), _pct(fa)])
    return _table(header, rows)


def _silence_fa_at(r: Result, threshold: float) -> float:
    conf = np.concatenate(r.silence_conf) if r.silence_conf else np.zeros(0)
    return float((conf >= threshold).mean()) if conf.size else float("nan")


def failures(results: list[Result]) -> str:
    """Iowa notes a tracker gets wrong at note level, with what it heard."""
    lines = []
    for r in results:
        bad = [(k, v) for k, v in r.notes.items() if not v["note_correct"]]
        if bad:
            desc = ", ".join(f"{k.removeprefix('violin_arco_ff_')}→"
                             + (f"{v['median_hz']:.0f}Hz" if v["median_hz"] else "unvoiced") for k, v in bad)
            lines.append(f"{r.tracker}: {desc}")
    return "\n".join(lines)


def to_json(results: list[Result]) -> dict:
    return {r.tracker: {"threshold": r.threshold, "lookahead_ms": r.lookahead_ms,
                        "cpu_s_per_audio_s": r.cpu_s / max(r.audio_s, 1e-9),
                        "frame_ms_mean": float(np.mean(r.frame_ms)) if r.frame_ms else None,
                        "frame_ms_p99": float(np.percentile(r.frame_ms, 99)) if r.frame_ms else None,
                        "coler": {"phrases": r.phrases, "pooled": r.pooled, "sweep": r.sweep},
                        "iowa": {"summary": r.iowa, "notes": r.notes}} for r in results}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.pitch_trackers",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None,
                    help="data root holding real/ (default: ../shared/data if present, else data/sources)")
    ap.add_argument("--trackers", default=",".join(DEFAULT_TRACKERS),
                    help=f"comma-separated, from {', '.join(DEFAULT_TRACKERS)}, swift-causal@MS")
    ap.add_argument("--lookaheads", default=",".join(f"{v:g}" for v in DEFAULT_LOOKAHEADS_MS),
                    help="look-aheads (ms past a frame's end) for swift-causal")
    ap.add_argument("--pads", default=",".join(DEFAULT_PADS), help="what stands in for the audio past the "
                    "look-ahead in swift-causal: silence, mirror, none")
    ap.add_argument("--json", type=Path, default=None, help="write every number here")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    root = args.data or default_data_root()
    warnings.filterwarnings("ignore", category=UserWarning)
    lookaheads = [float(v) for v in args.lookaheads.split(",") if v.strip()]
    pads = [v.strip() for v in args.pads.split(",") if v.strip()]
    trackers: list[Tracker] = []
    for spec in [s for s in args.trackers.split(",") if s.strip()]:
        for tr in make_tracker(spec, lookaheads, pads):
            try:
                tr.load()
            except TrackerUnavailable as e:
                print(f"{tr.name}: skipped, {e}", file=sys.stderr)
                continue
            if tr.causal_lookahead_ms is not None and tr.causal_lookahead_ms > MAX_LOOKAHEAD_MS:
                print(f"note: {tr.name} reads {tr.causal_lookahead_ms:g} ms past a frame, over the engine's "
                      f"{MAX_LOOKAHEAD_MS:g} ms", file=sys.stderr)
            trackers.append(tr)
    if not trackers:
        print("no tracker could be loaded", file=sys.stderr)
        return 1
    try:
        results = evaluate(trackers, root, progress=not args.no_progress)
    except FileNotFoundError as e:
        print(str(e), file=sys.stderr)
        return 1
    print(f"data: {root}\n")
    print("Coler2011 phrases, pooled (60 fps engine grid; vs the f0 reference; RPA/RCA/oct/gross over "
          "reference-voiced frames; v.fa over reference-unvoiced frames; AUC: confidence vs |error| < 50 c)")
    print(coler_table(results), "\n")
    for metric in PHRASE_METRICS:
        print(coler_phrase_table(results, metric), "\n")
    print("Iowa notes (vs labelled MIDI at A440; v.in50c: voiced note frames within 50 cents; dev.c: median "
          "over notes of the median deviation in cents; sil.fa: voiced frames in leading/trailing silence)")
    print(iowa_table(results), "\n")
    print("Iowa notes wrong at note level (median f0 of voiced frames not within 50 cents)")
    print(failures(results) or "(none)", "\n")
    print("Voicing threshold sweep (Coler, pooled)")
    print(sweep_table(results), "\n")
    print("Cost (one thread; CPU time per second of audio over all files; for the causal framing, streamed "
          "in 400-sample hops, CPU and wall time per 60 fps frame; 'reads ahead': past a frame's instant)")
    print(cost_table(results))
    if args.json:
        args.json.write_text(json.dumps(to_json(results), indent=1, default=float))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
