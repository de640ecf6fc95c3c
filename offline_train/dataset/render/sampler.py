"""A sampler over real violin notes recorded string by string (the Iowa MIS set), true to the string.

The library is a folder holding ``notes.csv`` (columns ``file, string, note, midi,
dynamic, articulation, seconds, sample_rate``; ``string`` one of E, A, D, G) and the
audio files it names (one sustained arco note each, any rate, mono or not). A note
the performance puts on the D string is always made from a D-string sample.

Preparing a sample (once per library and rate, at the work rate :data:`WORK_SR`):

* **onset** — trimmed to its first sound (:data:`ONSET_DB` below its loudest frame),
  so a stroke's attack starts exactly at the note's start: labels stay frame-exact;
* **pitch** — its own f0 is measured (YIN, median over the sustain) and every shift is
  relative to it: the Iowa notes are up to ±30 cents off their nominal pitch;
* **level** — the sustain is flattened to :data:`SUSTAIN_RMS` (a slow envelope: the
  bowing's fast life stays, the recording's own crescendo goes) and the attack keeps
  its shape relative to it; dynamics are then the performance's;
* **loop** — a stable stretch of the sustain (level within :data:`STABLE_DB` of its
  median, away from attack and release) is looped with a raised-cosine crossfade of
  :data:`LOOP_XFADE_S` whose end point is chosen, within :data:`LOOP_SEARCH_S`, where
  the waveform best matches the loop start (normalised cross-correlation): notes last
  as long as the score asks, with no click and no level dip at the loop points.

Playing, per stroke (:func:`offline_train.dataset.render.strokes`) and voice:

* **sample choice** — the nearest sample (by nominal pitch) *on the note's string*; a
  note beyond that string's sampled range uses its nearest (highest or lowest) sample;
  ties go to the lower sample. Held-out files are never loaded (a library built with
  ``play="held-out"`` is the reverse: only they are, for the held-out-timbre test set);
* **pitch** — variable-rate reading (4-point cubic interpolation) of the prepared
  sample along the shared pitch track (:func:`~offline_train.dataset.render.nominal_track`
  + :func:`~offline_train.dataset.render.vibrato_track`, none on open strings) plus a
  small intonation error; the shift by resampling moves the body resonances with the
  pitch, so ``sampler:iowa`` puts them back with a minimum-phase correction filter
  ``E(f) / E(f / r)`` (``E``: the library's smoothed long-term spectrum, ``r``: the
  shift ratio; at most ±:data:`FORMANT_MAX_DB`); ``sampler:iowa-raw`` does not;
* **détaché** — every stroke starts at the sample's own attack (the bow change you
  hear), the previous stroke of that voice on the same string is damped at the new
  onset; **legato** — notes inside a slur never re-attack: the same sample's sustain
  continues along a :data:`~offline_train.dataset.render.LEGATO_GLIDE_S` pitch glide while
  the next note stays on that string within :data:`LEGATO_KEEP_ST` semitones of the
  sample, otherwise the next note's own sample enters from inside its sustain,
  phase-aligned to the outgoing one, through a :data:`LEGATO_XFADE_S` crossfade;
* **staccato** — a single-note stroke of at most :data:`STACCATO_MAX_S` followed by a
  gap: a bitten attack (:data:`STACCATO_ACCENT_DB`) and a fast stop
  (:data:`STACCATO_RELEASE_TAU_S`); **spiccato** — the same at a fast rate (inter-onset
  interval at most :data:`SPICCATO_MAX_IOI_S`), and in :data:`SPICCATO_TAKE_PROBABILITY`
  of takes every run of :data:`SPICCATO_MIN_RUN` or more fast separate notes: the bow
  bounces, so the tone decays from its attack (:data:`SPICCATO_TAU_S`) with no sustain.
  ``perf.meta["articulation"]`` (one of ``detache``, ``staccato``, ``spiccato`` per
  played note) overrides the inference;
* **dynamics** — :func:`~offline_train.dataset.render.dynamics_db` (velocity, swells,
  the down/up-bow tilt and the heavier down-bow attack, the dip before a bow change),
  a softer attack for soft notes, and a brightness tilt: above :data:`TILT_HZ` a
  first-order shelf down by :data:`SOFT_TILT_DB` × (1 − velocity) (the samples are
  all ff), more for harmonics;
* **release** — the sustain keeps sounding under an exponential decay once the bow
  stops (an open string rings longer);
* **pizzicato** — no plucked samples exist in the set: plucks come from the built-in
  synth's string model and body (:mod:`offline_train.dataset.render.builtin`).

Rendering runs at :data:`WORK_SR` (so shifts of up to ~8 semitones up leave nothing
folded below the output's Nyquist) and soxr resamples to the output rate.
Deterministic: randomness comes from ``perf.seed`` and the sound name.
"""

from __future__ import annotations

import csv
import math
import zlib
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import signal

from models import labels as L
from models.features import SAMPLE_RATE
from offline_train.dataset.render import (
    LEVEL_GLIDE_S,
    RenderError,
    Stroke,
    check_performance,
    dynamics_db,
    nominal_track,
    normalise_peak,
    note_spans,
    stepped,
    strokes,
    vibrato_track,
)
from offline_train.dataset.render.holdout import HoldoutError, resolve_holdout
from offline_train.dataset.score import Performance

# ---------------------------------------------------------------------------
# constants (units in the names or comments)
# ---------------------------------------------------------------------------
NOTES_CSV = "notes.csv"
CSV_COLUMNS = ("file", "string", "note", "midi", "dynamic", "articulation", "seconds", "sample_rate")
STRING_CODES = {"E": L.E, "A": L.A, "D": L.D, "G": L.G}
STRING_NAMES = {v: k for k, v in STRING_CODES.items()}
DEFAULT_HOLDOUT = "every-3"  # every third note per string (by pitch, the open note kept) is never heard
SAMPLER_NOTES = ("kept", "held-out")  # the side of the hold-out a library plays: training audio, or the test
WORK_SR = 48_000  # Hz, the rate samples are read and mixed at (for output rates up to 48 kHz)
FRAME_S = 0.01  # s, frames of the level analysis
ONSET_DB = -40.0  # dB below the loudest frame: the sample's sound starts here
ONSET_LEAD_S = 0.0005  # s kept before the first sample above that level
ACTIVE_DB = -20.0  # frames within this of the loudest are the note (their median is the sustain level)
ATTACK_END_DB = -3.0  # the attack ends where the level first reaches the sustain median + this
RELEASE_DB = -6.0  # the sustain ends at the last frame at the median + this or louder
STABLE_DB = 4.0  # the loop lies where the smoothed level stays within ± this of the median
LOOP_MARGIN_S = 0.06  # s kept between the loop and the attack end / sustain end
LOOP_XFADE_S = 0.05  # s, crossfade at the loop point
LOOP_MIN_S = 0.15  # s, shortest loop wanted (shorter stable stretches loop what there is)
ENTRY_SMOOTH_S = 0.05  # s, level window that picks a sample's legato entry point
LOOP_SEARCH_S = 0.012  # s searched for the best-matching loop end (> two periods of G3)
FLATTEN_SMOOTH_S = 0.12  # s, moving average of the level envelope that the sustain is flattened by
FLATTEN_RAMP_S = 0.05  # s, from the attack's scale to the flattening after the attack end
FLATTEN_MAX_DB = 12.0  # dB, most the flattening lifts a weak frame
SUSTAIN_RMS = 0.1  # RMS of every prepared sustain
SPICCATO_ENTRY_DB = -8.0  # a spiccato reads from where the attack reaches the sustain level + this
YIN_FRAME = 2048
PITCH_SEARCH_ST = 4.0  # semitones around the nominal pitch searched for the sample's f0
MAX_F0_OFFSET_ST = 1.0  # a measured f0 further than this from the nominal pitch is not trusted
INTONATION_CENTS, MAX_INTONATION_CENTS = 3.0, 8.0  # per-note intonation error (std, clip)
LEGATO_KEEP_ST = 2  # semitones: a slurred note this close to the playing sample (same string) keeps it
LEGATO_XFADE_S = 0.04  # s, crossfade between two samples inside a slur, centred on the new note
SAME_STRING_DAMP_S = 0.01  # s, the previous stroke's tail on the same string fades out at a re-attack
RELEASE_TAU_S = 0.045  # s, decay once the bow stops (stopped string) …
OPEN_RELEASE_TAU_S = 0.15  # … and an open string, which rings on
RELEASE_TAUS = 7.0  # releases last this many time constants
FADE_IN_S = 0.001  # s, raised-cosine fade on a stroke's first samples (no click at a trimmed onset)
SOFT_ATTACK_S = 0.06  # s, extra attack rise at velocity 0 (none at velocity 1)
TILT_HZ = 1200.0  # Hz, corner of the brightness shelf
SOFT_TILT_DB = 12.0  # dB, shelf cut at velocity 0 (none at velocity 1: the samples are ff)
HARMONIC_TILT_DB = 10.0  # dB, extra shelf cut for a harmonic (flageolet) note
VIBRATO_AM_DB_PER_ST = 2.0  # dB of level change per semitone of vibrato deviation (body resonances)
STACCATO_MAX_S = 0.25  # s, a staccato/spiccato note sounds at most this long
STACCATO_MIN_GAP_S = 0.055  # s, a short note followed by at least this silence (more than the longest
# détaché bow-change gap of offline_train.dataset.performance, 50 ms) …
STACCATO_GAP_FRACTION = 0.35  # … and by at least this fraction of its length is staccato
STACCATO_ACCENT_DB, STACCATO_ACCENT_S = 3.0, 0.04  # the bite of a staccato attack
STACCATO_RELEASE_TAU_S = 0.012  # s, the bow stops on the string
SPICCATO_MAX_IOI_S = 0.2  # s, short notes at most this far apart bounce
SPICCATO_MAX_S = 0.17  # s, … and at most this long
SPICCATO_TAKE_PROBABILITY = 0.35  # share of takes that play every fast separate passage spiccato …
SPICCATO_MIN_RUN = 4  # … of at least this many notes in a row
SPICCATO_TAU_S = (0.02, 0.04)  # s, decay of a bounce: 35 % of the note's length, clipped to this
SPICCATO_RISE_S = 0.002  # s
FORMANT_MAX_DB = 6.0  # dB, the body-resonance correction is clipped to this
FORMANT_BAND_HZ = (150.0, 10_000.0)  # Hz, corrected between these (tapered to 0 dB outside)
FORMANT_SMOOTH_OCT = 1.0 / 3.0  # octaves, smoothing of the long-term spectrum
FORMANT_TAPS = 1024  # taps of the minimum-phase correction filter (at WORK_SR)
FORMANT_STEP_ST = 0.25  # semitones: corrections are cached on this grid
AA_MARGIN = 0.9  # the anti-alias low-pass of a far upward shift sits this far below the folding limit
AA_ORDER = 8
PIZZ_GAIN = 0.12  # level of the built-in plucks against a sustain of SUSTAIN_RMS (their peaks match)
ARTICULATIONS = ("detache", "legato", "staccato", "spiccato", "pizzicato")
SAMPLER_PREFIX = "sampler:"


@dataclass(frozen=True)
class SamplerSound:
    """A sampler sound: ``formant``: put the body resonances back after a pitch shift."""

    name: str
    formant: bool


SAMPLER_SOUNDS: dict[str, SamplerSound] = {
    s.name: s for s in (SamplerSound("sampler:iowa", True), SamplerSound("sampler:iowa-raw", False))
}


# ---------------------------------------------------------------------------
# the library
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleNote:
    """One row of ``notes.csv``: ``string`` a code of :mod:`models.labels`, ``midi`` nominal pitch."""

    file: str
    string: int
    note: str
    midi: int


@dataclass
class Prepared:
    """A sample ready to play at ``sr``: ``src`` = attack and sustain up to the loop start, then one loop
    body whose end crossfades into the loop start (indices ≥ ``loop_start`` wrap with ``loop_len``)."""

    note: SampleNote
    sr: int
    src: np.ndarray  # float32 (loop_start + loop_len,)
    loop_start: int
    loop_len: int
    xfade: int  # samples of the loop crossfade
    attack_end: int
    spiccato_entry: int
    legato_entry: int  # where a slurred note from another sample starts reading (level nearest the median)
    f0_midi: float  # measured pitch (MIDI, float)
    spectrum_db: np.ndarray = field(repr=False)  # long-term spectrum of the sustain (dB, rfft grid)


def read_notes_csv(root: Path) -> list[SampleNote]:
    """The rows of ``root/notes.csv``; :class:`RenderError` naming the row for anything unusable."""
    path = Path(root) / NOTES_CSV
    if not path.is_file():
        raise RenderError(
            f"real violin notes not found: {path} does not exist (the sampler needs the folder holding "
            f"{NOTES_CSV} and its audio files, e.g. DATA/real/iowa_violin; build: --real DIR)"
        )
    out: list[SampleNote] = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise RenderError(f"{path}: missing columns {missing}; expected {','.join(CSV_COLUMNS)}")
        for k, row in enumerate(reader, start=2):
            where = f"{path} row {k}"
            s = row["string"].strip().upper()
            if s not in STRING_CODES:
                raise RenderError(f"{where}: string must be one of E, A, D, G, got {row['string']!r}")
            try:
                midi = int(row["midi"])
            except ValueError as e:
                raise RenderError(f"{where}: midi must be an integer, got {row['midi']!r}") from e
            file = row["file"].strip()
            if not (Path(root) / file).is_file():
                raise RenderError(f"{where}: audio file {file!r} not found in {root}")
            out.append(SampleNote(file, STRING_CODES[s], row["note"].strip(), midi))
    if not out:
        raise RenderError(f"{path}: no notes listed")
    return out


def holdout_groups(notes: list[SampleNote]) -> dict[str, list[str]]:
    """String name → its files by pitch (the groups of :func:`resolve_holdout`)."""
    groups: dict[str, list[str]] = {}
    for n in sorted(notes, key=lambda n: (n.string, n.midi, n.file)):
        groups.setdefault(STRING_NAMES[n.string], []).append(n.file)
    return groups


def resolve_sampler_holdout(root: Path | str, spec: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The files of ``root`` held out by ``spec`` (a spec string of :mod:`.holdout` or a list of names)."""
    notes = read_notes_csv(Path(root))
    if not isinstance(spec, str):
        spec = ",".join(spec) if spec else "none"
    try:
        return resolve_holdout(spec, holdout_groups(notes), default_every=3)
    except HoldoutError as e:
        raise RenderError(f"sampler hold-out: {e}") from e


class SampleLibrary:
    """The real notes of one folder, less the held-out ones (never even loaded).

    ``holdout``: a spec (:mod:`offline_train.dataset.render.holdout`; default
    :data:`DEFAULT_HOLDOUT`) or an explicit list of file names. ``play``: which side of
    the hold-out the library plays (:data:`SAMPLER_NOTES`): ``"kept"`` (the default, for
    training audio) or ``"held-out"``, the held-out notes only (the held-out-timbre test
    set; the kept notes are then never loaded).
    """

    def __init__(self, root: Path | str, *, holdout: str | tuple[str, ...] | list[str] = DEFAULT_HOLDOUT,
                 play: str = "kept"):
        if play not in SAMPLER_NOTES:
            raise RenderError(f"the sampler plays one of {SAMPLER_NOTES} of its notes, got {play!r}")
        self.root = Path(root)
        self.play = play
        self.notes_all = read_notes_csv(self.root)
        self.held_out: tuple[str, ...] = resolve_sampler_holdout(self.root, holdout)
        held = set(self.held_out)
        self.notes = [n for n in self.notes_all if (n.file in held) == (play == "held-out")]
        if not self.notes:
            raise RenderError(f"the sample library {self.root} has no {play} note to play "
                              f"({len(held)} of {len(self.notes_all)} held out)")
        self.by_string: dict[int, list[SampleNote]] = {s: [] for s in STRING_CODES.values()}
        for n in sorted(self.notes, key=lambda n: (n.midi, n.file)):
            self.by_string[n.string].append(n)
        self._prepared: dict[int, dict[str, Prepared]] = {}
        self._envelope: dict[int, np.ndarray] = {}
        self._formant: dict[tuple[int, str, int], np.ndarray] = {}
        self._band_limited: dict[tuple[int, str, int], Prepared] = {}

    @property
    def files(self) -> list[str]:
        """The files this library plays, sorted."""
        return sorted(n.file for n in self.notes)

    def choose(self, string: int, pitch: float) -> SampleNote:
        """The sample for a note at ``pitch`` on ``string``: nearest nominal pitch on that string (ties: the
        lower one); beyond the string's range its nearest sample."""
        cands = self.by_string.get(string, [])
        if not cands:
            raise RenderError(
                f"the sample library {self.root} has no note on the {STRING_NAMES.get(string, string)} "
                f"string (held out: {len(self.held_out)} files)"
            )
        return min(cands, key=lambda n: (abs(n.midi - pitch), n.midi > pitch))

    def prepared(self, sr: int) -> dict[str, Prepared]:
        """Every playable sample prepared at ``sr`` (cached)."""
        if sr not in self._prepared:
            import soundfile as sf
            import soxr

            out: dict[str, Prepared] = {}
            for n in self.notes:
                path = self.root / n.file
                try:
                    x, file_sr = sf.read(str(path), dtype="float64", always_2d=True)
                except (RuntimeError, OSError) as e:
                    raise RenderError(f"cannot read the sample {path}: {e}") from e
                x = x.mean(axis=1)
                if file_sr != sr:
                    x = np.asarray(soxr.resample(x, file_sr, sr, quality="HQ"), dtype=np.float64)
                out[n.file] = prepare_sample(x, sr, n)
            self._prepared[sr] = out
        return self._prepared[sr]

    def envelope_db(self, sr: int) -> np.ndarray:
        """The library's smoothed long-term spectrum (dB on the rfft grid of :data:`FORMANT_TAPS`·2)."""
        if sr not in self._envelope:
            spectra = np.array([p.spectrum_db for p in self.prepared(sr).values()])
            self._envelope[sr] = _smooth_log_freq(np.mean(spectra, axis=0), sr)
        return self._envelope[sr]

    def formant_filter(self, sr: int, file: str, shift_st: float) -> np.ndarray | None:
        """Minimum-phase FIR (float64) undoing the body-resonance shift of a ``shift_st`` resampling."""
        key = (sr, file, int(round(shift_st / FORMANT_STEP_ST)))
        if key[2] == 0:
            return None
        if key not in self._formant:
            self._formant[key] = _formant_fir(self.envelope_db(sr), sr, key[2] * FORMANT_STEP_ST)
        return self._formant[key]


    def band_limited(self, p: Prepared, ratio_max: float, out_sr: int) -> Prepared:
        """``p`` low-passed so that reading it ``ratio_max`` times faster folds nothing below ``out_sr / 2``
        (``p`` itself when no filter is needed); cached on a quarter-octave grid of ratios."""
        limit = (p.sr - out_sr / 2) / (p.sr / 2)  # ratio up to which the full band folds above out_sr / 2
        if ratio_max <= limit:
            return p
        step = int(math.ceil(4.0 * math.log2(ratio_max / limit)))
        key = (p.sr, p.note.file, step)
        if key not in self._band_limited:
            ratio_bucket = limit * 2.0 ** (step / 4.0)  # >= ratio_max
            cut = min(AA_MARGIN * (p.sr - out_sr / 2) / ratio_bucket, 0.45 * p.sr)
            sos = signal.butter(AA_ORDER, cut, fs=p.sr, output="sos")
            src = signal.sosfiltfilt(sos, p.src.astype(np.float64)).astype(np.float32)
            self._band_limited[key] = replace(p, src=src)
        return self._band_limited[key]


@lru_cache(maxsize=4)
def load_library(root: str, held_out: tuple[str, ...], play: str = "kept") -> SampleLibrary:
    """One :class:`SampleLibrary` per folder, held-out set and side played (``play``) per process (build
    workers share it)."""
    return SampleLibrary(root, holdout=list(held_out), play=play)


# ---------------------------------------------------------------------------
# preparing one sample
# ---------------------------------------------------------------------------
def _frame_db(x: np.ndarray, hop: int) -> np.ndarray:
    n = len(x) // hop
    return 10.0 * np.log10(np.mean(x[: n * hop].reshape(n, hop) ** 2, axis=1) + 1e-20)


def _measure_f0(x: np.ndarray, sr: int, nominal: int) -> float:
    import librosa

    lo = 440.0 * 2.0 ** ((nominal - PITCH_SEARCH_ST - 69) / 12.0)
    hi = 440.0 * 2.0 ** ((nominal + PITCH_SEARCH_ST - 69) / 12.0)
    if len(x) < 2 * YIN_FRAME:
        return float(nominal)
    f0 = librosa.yin(x, fmin=lo, fmax=min(hi, 0.45 * sr), sr=sr, frame_length=YIN_FRAME,
                     hop_length=YIN_FRAME // 4)
    f0 = f0[np.isfinite(f0) & (f0 > lo * 1.01) & (f0 < hi * 0.99)]
    if not len(f0):
        return float(nominal)
    midi = 69.0 + 12.0 * math.log2(float(np.median(f0)) / 440.0)
    return midi if abs(midi - nominal) <= MAX_F0_OFFSET_ST else float(nominal)


def _correlation(u: np.ndarray, v: np.ndarray) -> float:
    """Normalised correlation of two equally long windows, clipped to 0..1."""
    d = float(np.sqrt(np.sum(u**2) * np.sum(v**2)))
    return float(np.clip(np.sum(u * v) / d, 0.0, 1.0)) if d > 0 else 1.0


def _xfade_norm(w: np.ndarray, rho: float) -> np.ndarray:
    """Gain keeping the power of ``(1 − w)·u + w·v`` constant for signals of equal power correlated by
    ``rho`` (1 for identical signals: an equal-gain crossfade; 0: equal power)."""
    return 1.0 / np.sqrt((1.0 - w) ** 2 + w**2 + 2.0 * rho * w * (1.0 - w))


def _best_loop_end(y: np.ndarray, a: int, b: int, xf: int, search: int) -> int:
    """Loop end in [b − search, b] whose preceding ``xf`` samples best match those before ``a``."""
    template = y[a - xf : a]
    lo = max(b - search, a + 2 * xf)
    if lo >= b:
        return b
    region = y[lo - xf : b]
    num = np.correlate(region, template, mode="valid")  # one value per end in lo..b
    c = np.concatenate([[0.0], np.cumsum(region**2)])
    energy = c[xf:] - c[:-xf]
    score = num / (np.sqrt(energy * np.sum(template**2)) + 1e-20)
    return lo + int(np.argmax(score))


def prepare_sample(x: np.ndarray, sr: int, note: SampleNote) -> Prepared:
    """Trim, measure, flatten and loop one recorded note (mono float at ``sr``); see the module notes."""
    x = np.asarray(x, dtype=np.float64)
    hop = max(1, int(round(FRAME_S * sr)))
    if len(x) < 20 * hop:
        raise RenderError(f"sample {note.file} is too short ({len(x) / sr:.3f} s) to be played")
    e = _frame_db(x, hop)
    peak = float(e.max())
    thr = 10.0 ** ((peak + ONSET_DB) / 20.0)
    fr_on = int(np.argmax(e > peak + ONSET_DB))
    start = max(0, (fr_on - 1) * hop)
    above = np.flatnonzero(np.abs(x[start:]) > thr)
    onset = max(0, start + (int(above[0]) if len(above) else 0) - int(round(ONSET_LEAD_S * sr)))
    x = x[onset:]
    e = _frame_db(x, hop)
    active = e > peak + ACTIVE_DB
    med = float(np.median(e[active]))
    att_fr = int(np.argmax(e >= med + ATTACK_END_DB))
    loud = np.flatnonzero(e >= med + RELEASE_DB)
    rel_fr = int(loud[-1]) if len(loud) else len(e) - 1
    rel_fr = max(rel_fr, att_fr + 3)

    # flatten the sustain: a slow envelope, the attack scaled by the median level
    k = max(1, int(round(FLATTEN_SMOOTH_S / FRAME_S)))
    lin = np.sqrt(10.0 ** (e / 10.0))
    smooth = np.convolve(lin, np.ones(k) / k, mode="same")
    target = 10.0 ** (med / 20.0)
    smooth = np.maximum(smooth, target * 10.0 ** (-FLATTEN_MAX_DB / 20.0))
    centres = (np.arange(len(e)) + 0.5) * hop
    env = np.interp(np.arange(len(x)), centres, smooth)
    att = att_fr * hop
    ramp = np.clip((np.arange(len(x)) - att) / max(1, FLATTEN_RAMP_S * sr), 0.0, 1.0)
    scale = (1.0 - ramp) / target + ramp / env
    y = x * scale * SUSTAIN_RMS

    # the loop: a stable stretch between attack and release
    e_s = 20.0 * np.log10(smooth + 1e-20)
    stable = np.abs(e_s - med) <= STABLE_DB
    margin = int(round(LOOP_MARGIN_S / FRAME_S))
    lo_fr, hi_fr = att_fr + margin, rel_fr - margin
    best = (0, 0)
    run_start = None
    for i in range(max(lo_fr, 0), max(hi_fr, 0) + 1):  # longest run of stable frames in [lo_fr, hi_fr]
        if i < hi_fr and i < len(stable) and stable[i]:
            run_start = i if run_start is None else run_start
        else:
            if run_start is not None and i - run_start > best[1] - best[0]:
                best = (run_start, i)
            run_start = None
    if (best[1] - best[0]) * FRAME_S < LOOP_MIN_S:  # too little stable sustain: loop what there is
        best = (att_fr + 1, rel_fr)
    a, b = best[0] * hop, min(best[1] * hop, len(y))
    xf = int(min(LOOP_XFADE_S * sr, (b - a) / 3))
    a = max(a, att + xf, xf)
    if b - a < 3 * xf or xf < 8:
        raise RenderError(
            f"sample {note.file}: no sustain to loop (attack {att / sr:.3f} s, end {b / sr:.3f} s)")
    b = _best_loop_end(y, a, b, xf, int(round(LOOP_SEARCH_S * sr)))
    body = y[a:b].copy()
    w = 0.5 - 0.5 * np.cos(np.pi * (np.arange(xf) + 0.5) / xf)
    body[-xf:] = (y[b - xf : b] * (1.0 - w) + y[a - xf : a] * w) * _xfade_norm(
        w, _correlation(y[b - xf : b], y[a - xf : a]))
    src = np.concatenate([y[:a], body]).astype(np.float32)
    # where a slurred note enters this sample: the loop frame whose level is nearest the sustain's
    e_loop = _frame_db(y[a:b], hop)
    k_e = max(1, int(round(ENTRY_SMOOTH_S / FRAME_S)))
    if len(e_loop) > k_e:
        e_sm = np.convolve(e_loop, np.ones(k_e) / k_e, mode="valid")
        entry = a + int(np.argmin(np.abs(e_sm - 20.0 * np.log10(SUSTAIN_RMS)))) * hop
    else:
        entry = a

    env_db = 20.0 * np.log10(env * scale * SUSTAIN_RMS + 1e-20)
    reach = np.flatnonzero(env_db[: max(att, 1) + 1] >= 20.0 * np.log10(SUSTAIN_RMS) + SPICCATO_ENTRY_DB)
    spicc = int(reach[0]) if len(reach) else 0
    f0 = _measure_f0(y[a:b], sr, note.midi)
    _, spec = signal.welch(y[a:b], sr, nperseg=min(2 * FORMANT_TAPS, b - a), nfft=2 * FORMANT_TAPS)
    spec_db = 10.0 * np.log10(spec / (spec.sum() + 1e-30) + 1e-20)
    return Prepared(note, sr, src, a, b - a, xf, att, spicc, entry, f0, spec_db)


# ---------------------------------------------------------------------------
# the body-resonance correction
# ---------------------------------------------------------------------------
def _smooth_log_freq(db: np.ndarray, sr: int) -> np.ndarray:
    """Gaussian smoothing of a dB spectrum over :data:`FORMANT_SMOOTH_OCT` octaves (rfft grid)."""
    f = np.linspace(0.0, sr / 2, len(db))
    out = db.copy()
    logf = np.log2(np.maximum(f, 1.0))
    sigma = FORMANT_SMOOTH_OCT / 2.0
    for i in range(1, len(f)):
        w = np.exp(-0.5 * ((logf - logf[i]) / sigma) ** 2)
        w[0] = 0.0
        out[i] = np.sum(w * db) / np.sum(w)
    return out


def _formant_fir(env_db: np.ndarray, sr: int, shift_st: float) -> np.ndarray:
    """Minimum-phase FIR with magnitude ``E(f) − E(f / r)`` dB (clipped, tapered), ``r = 2^(shift/12)``."""
    n_half = len(env_db)
    f = np.linspace(0.0, sr / 2, n_half)
    r = 2.0 ** (shift_st / 12.0)
    corr = env_db - np.interp(f / r, f, env_db)
    lo, hi = FORMANT_BAND_HZ
    f1 = np.maximum(f, 1.0)
    taper = np.clip(np.log2(f1 / (lo / 2)), 0.0, 1.0) * np.clip(np.log2(2 * hi / f1), 0.0, 1.0)
    corr = np.clip(corr, -FORMANT_MAX_DB, FORMANT_MAX_DB) * taper
    n_fft = 2 * (n_half - 1)
    log_mag = np.concatenate([corr, corr[-2:0:-1]]) * (math.log(10.0) / 20.0)
    cep = np.fft.ifft(log_mag).real
    fold = np.zeros(n_fft)
    fold[0] = cep[0]
    fold[1 : n_fft // 2] = 2.0 * cep[1 : n_fft // 2]
    fold[n_fft // 2] = cep[n_fft // 2]
    h = np.fft.ifft(np.exp(np.fft.fft(fold))).real[:FORMANT_TAPS]
    h[FORMANT_TAPS // 2 :] *= np.hanning(FORMANT_TAPS)[FORMANT_TAPS // 2 :]  # taper the tail
    return h


# ---------------------------------------------------------------------------
# reading and playing
# ---------------------------------------------------------------------------
def read_sample(p: Prepared, pos: np.ndarray) -> np.ndarray:
    """The prepared sample at fractional positions ``pos`` (≥ 0, in samples; past the loop start they
    wrap around the loop), by 4-point cubic (Catmull-Rom) interpolation; float64, shape of ``pos``."""
    i = np.floor(pos).astype(np.int64)
    frac = pos - i
    a, n = p.loop_start, p.loop_len

    def at(k: np.ndarray) -> np.ndarray:
        k = np.maximum(k, 0)
        k = np.where(k >= a, a + (k - a) % n, k)
        return p.src[k].astype(np.float64)

    x0, x1, x2, x3 = at(i - 1), at(i), at(i + 1), at(i + 2)
    return x1 + 0.5 * frac * (x2 - x0 + frac * (2.0 * x0 - 5.0 * x1 + 4.0 * x2 - x3
                                                 + frac * (3.0 * (x1 - x2) + x3 - x0)))


def _positions(p0: float, ratio: np.ndarray) -> np.ndarray:
    return p0 + np.concatenate([[0.0], np.cumsum(ratio[:-1])])


def _ramp(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


@dataclass
class _Context:
    perf: Performance
    lib: SampleLibrary
    sound: SamplerSound
    sr: int  # work rate
    out_sr: int
    mix: np.ndarray  # float32 (N at sr,)
    rng: np.random.Generator
    note_files: list[str]
    tilt_sos: np.ndarray
    articulation_counts: dict[str, int]
    shifts: list[float]


def articulations(perf: Performance, sts: list[Stroke], rng: np.random.Generator) -> list[str]:
    """One of :data:`ARTICULATIONS` per stroke (see the module notes)."""
    explicit = perf.meta.get("articulation") if isinstance(perf.meta, dict) else None
    bouncy = bool(rng.uniform() < SPICCATO_TAKE_PROBABILITY)
    next_start: dict[int, float] = {}
    nxt = [math.inf] * len(sts)
    for k in range(len(sts) - 1, -1, -1):
        nxt[k] = next_start.get(sts[k].voice, math.inf)
        next_start[sts[k].voice] = sts[k].start
    prev_start: dict[int, float] = {}
    prv = [-math.inf] * len(sts)
    for k, st in enumerate(sts):
        prv[k] = prev_start.get(st.voice, -math.inf)
        prev_start[st.voice] = st.start
    ioi = [min(nxt[k] - st.start, st.start - prv[k]) for k, st in enumerate(sts)]  # the nearer neighbour
    fast = [not st.pizz and len(st.notes) == 1 and st.end - st.start <= SPICCATO_MAX_S
            and ioi[k] <= SPICCATO_MAX_IOI_S for k, st in enumerate(sts)]
    in_run = [False] * len(sts)  # part of a run of SPICCATO_MIN_RUN fast separate notes of one voice
    for v in {st.voice for st in sts}:
        ks = [k for k, st in enumerate(sts) if st.voice == v]
        i = 0
        while i < len(ks):
            j = i
            while j < len(ks) and fast[ks[j]]:
                j += 1
            if j - i >= SPICCATO_MIN_RUN:
                for k in ks[i:j]:
                    in_run[k] = True
            i = j + 1
    out: list[str] = []
    for k, st in enumerate(sts):
        if st.pizz:
            out.append("pizzicato")
            continue
        if explicit is not None and st.notes[0] < len(explicit) and explicit[st.notes[0]] in (
                "detache", "staccato", "spiccato") and len(st.notes) == 1:
            out.append(str(explicit[st.notes[0]]))
            continue
        if len(st.notes) > 1:
            out.append("legato")
            continue
        dur = st.end - st.start
        gap = nxt[k] - st.end
        if dur <= STACCATO_MAX_S and gap >= max(STACCATO_MIN_GAP_S, STACCATO_GAP_FRACTION * dur):
            out.append("spiccato" if ioi[k] <= SPICCATO_MAX_IOI_S else "staccato")
        elif bouncy and in_run[k]:
            out.append("spiccato")
        else:
            out.append("detache")
    return out


def _segments(ctx: _Context, st: Stroke) -> list[tuple[int, int, SampleNote]]:
    """The stroke's notes grouped by the sample that plays them: (first, last + 1, sample)."""
    notes = [ctx.perf.notes[i] for i in st.notes]
    segs: list[tuple[int, int, SampleNote]] = []
    for j, n in enumerate(notes):
        if segs:
            cur = segs[-1][2]
            if n.string == cur.string and abs(n.pitch - cur.midi) <= LEGATO_KEEP_ST:
                segs[-1] = (segs[-1][0], j + 1, cur)
                continue
        segs.append((j, j + 1, ctx.lib.choose(n.string, n.pitch)))
    return segs


def _align(out_win: np.ndarray, cand: np.ndarray, period: int) -> int:
    """Shift s in [0, period) that best matches ``cand[s : s + len(out_win)]`` to ``out_win``."""
    if period <= 1 or not np.any(out_win):
        return 0
    num = np.correlate(cand[: len(out_win) + period - 1], out_win, mode="valid")[:period]
    c = np.concatenate([[0.0], np.cumsum(cand**2)])
    m = len(out_win)
    energy = c[m : m + len(num)] - c[: len(num)]
    return int(np.argmax(num / (np.sqrt(energy) + 1e-20)))


def _bowed(ctx: _Context, st: Stroke, art: str, next_same: tuple[float, bool] | None) -> None:
    perf, sr, lib = ctx.perf, ctx.sr, ctx.lib
    prep = lib.prepared(sr)
    notes = [perf.notes[i] for i in st.notes]
    starts, _ = note_spans(perf, st)
    last = notes[-1]
    stop = st.end
    if art in ("staccato", "spiccato"):
        stop = min(st.end, st.start + STACCATO_MAX_S)
    tau = RELEASE_TAU_S if last.finger != L.OPEN else OPEN_RELEASE_TAU_S
    if art == "staccato":
        tau = STACCATO_RELEASE_TAU_S
    end_t = stop + RELEASE_TAUS * tau
    damp_at = None
    if next_same is not None and next_same[1]:  # the same string re-attacked: the new stroke stops this one
        damp_at = next_same[0]
        end_t = min(end_t, damp_at + SAME_STRING_DAMP_S)
    n0 = int(round(st.start * sr))
    n1 = min(len(ctx.mix), int(round(end_t * sr)))
    if n1 <= n0 + 1:
        return
    t = (n0 + np.arange(n1 - n0)) / sr
    cents = np.clip(ctx.rng.normal(0.0, INTONATION_CENTS, len(notes)), -MAX_INTONATION_CENTS,
                    MAX_INTONATION_CENTS)
    vib_on = np.array([0.0 if n.finger == L.OPEN else 1.0 for n in notes])
    vib = vibrato_track(perf, st, t) * stepped(t, starts, vib_on, 0.0)
    semis = nominal_track(perf, st, t, detune_st=cents / 100.0) + vib

    segs = _segments(ctx, st)
    half_x = int(round(LEGATO_XFADE_S * sr / 2))
    voice = np.zeros(len(t))
    xfades: list[tuple[int, int, float]] = []  # crossfades between samples: (lo, hi, correlation)
    prev_raw: np.ndarray | None = None
    prev_lo = 0
    for g, (j0, j1, sample) in enumerate(segs):
        p = prep[sample.file]
        lo = 0 if g == 0 else max(0, int(round(starts[j0] * sr)) - n0 - half_x)
        hi = len(t) if g == len(segs) - 1 else min(len(t), int(round(starts[j1] * sr)) - n0 + half_x)
        if hi <= lo:
            continue
        ratio = 2.0 ** ((semis[lo:hi] - p.f0_midi) / 12.0)
        p = lib.band_limited(p, float(ratio.max()), ctx.out_sr)  # far shifts up: nothing folds into the band
        if g == 0:
            p0 = float(p.spiccato_entry if art == "spiccato" else 0)
        else:  # enter from inside the sustain, phase-aligned with the outgoing sample
            period = int(round(sr / (440.0 * 2.0 ** ((notes[j0].pitch - 69) / 12.0))))
            span = min(2 * half_x, hi - lo)
            pre = min(period, lo)
            cand_ratio = 2.0 ** ((semis[lo - pre : lo + span] - p.f0_midi) / 12.0)
            q = _positions(float(p.legato_entry), cand_ratio)  # read from the entry at output index lo - pre
            assert prev_raw is not None
            out_win = prev_raw[lo - prev_lo : lo - prev_lo + span]
            cand = read_sample(p, q)
            s = _align(out_win, cand, pre + 1) if len(out_win) == span else pre
            p0 = float(q[s])  # the position read at output index lo when the candidate is shifted by s
            if len(out_win) == span:
                xfades.append((lo, lo + span, _correlation(out_win, cand[s : s + span])))
        raw = read_sample(p, _positions(p0, ratio))
        win = np.ones(hi - lo)
        if g > 0:
            k = min(2 * half_x, hi - lo)
            win[:k] = _ramp((np.arange(k) + 0.5) / k)
        if g < len(segs) - 1:
            k = min(2 * half_x, hi - lo)
            win[-k:] *= 1.0 - _ramp((np.arange(k) + 0.5) / k)
        seg = raw * win
        if ctx.sound.formant:
            shift = float(np.median(semis[lo:hi]) - p.f0_midi)
            h = lib.formant_filter(sr, sample.file, shift)
            if h is not None:
                seg = signal.oaconvolve(seg, h)[: hi - lo]
        voice[lo:hi] += seg
        ctx.shifts.append(float(np.median(semis[lo:hi]) - p.f0_midi))
        for j in range(j0, j1):
            ctx.note_files[st.notes[j]] = sample.file
        prev_raw, prev_lo = raw, lo

    for lo, hi, rho in xfades:  # both sides of a crossfade were windowed by (1 − w, w): keep the power
        voice[lo:hi] *= _xfade_norm(_ramp((np.arange(hi - lo) + 0.5) / (hi - lo)), rho)

    # level: dynamics, vibrato's level wobble, soft attacks, articulation, release
    level_db = dynamics_db(perf, st, t) + VIBRATO_AM_DB_PER_ST * vib
    if art == "staccato":
        level_db += STACCATO_ACCENT_DB * np.exp(-(t - st.start) / STACCATO_ACCENT_S)
    amp = 10.0 ** (level_db / 20.0)
    u = t - st.start
    amp *= _ramp(u / FADE_IN_S)
    soft = SOFT_ATTACK_S * (1.0 - notes[0].velocity)
    if soft > 1e-4 and art != "spiccato":
        amp *= _ramp(u / soft)
    if art == "spiccato":
        tau_sp = float(np.clip(0.35 * (st.end - st.start), *SPICCATO_TAU_S))
        amp *= _ramp(u / SPICCATO_RISE_S) * np.exp(-np.maximum(u - SPICCATO_RISE_S, 0.0) / tau_sp)
    after = t > stop
    amp[after] *= np.exp(-(t[after] - stop) / tau)
    if damp_at is not None:
        amp *= 1.0 - _ramp((t - damp_at) / SAME_STRING_DAMP_S)
    voice *= amp

    # brightness: a first-order shelf above TILT_HZ, down for soft (and harmonic) notes
    vel = np.array([n.velocity for n in notes])
    cut_db = SOFT_TILT_DB * (1.0 - vel) + np.array([HARMONIC_TILT_DB if n.harmonic else 0.0 for n in notes])
    if np.any(cut_db > 0.05):
        g_hi = 10.0 ** (-stepped(t, starts, cut_db, LEVEL_GLIDE_S) / 20.0)
        low = signal.sosfilt(ctx.tilt_sos, voice)
        voice = low + g_hi * (voice - low)
    ctx.mix[n0:n1] += voice.astype(np.float32)


def _pizz_strokes(ctx: _Context, sts: list[Stroke]) -> None:
    """Plucks from the built-in synth (no plucked samples in the library), level-matched."""
    from offline_train.dataset.render import builtin as B

    sound = B.BUILTIN_SOUNDS["builtin:warm"]
    n = min(len(ctx.mix), int((max(st.end for st in sts) + 2 * B.RELEASE_TAUS * B.OPEN_PIZZ_TAU_S) * ctx.sr))
    mix = B._Mix(n)  # up to the last pluck's ring (the plucks write at their absolute sample indices)
    for st in sts:
        B._pizz(ctx.perf, st, sound, mix, ctx.rng, ctx.sr)
        ctx.note_files[st.notes[0]] = ""
    scratch = signal.sosfilt(B.design_biquad("bandpass", B.SCRATCH_BAND[0], ctx.sr, q=B.SCRATCH_BAND[1]),
                             ctx.rng.standard_normal(n))
    out = mix.tone.astype(np.float64) + scratch * mix.scratch_env
    ctx.mix[:n] += (PIZZ_GAIN * signal.sosfilt(B._body_sos(sound.body, ctx.sr), out)).astype(np.float32)


def _seed(perf: Performance, sound_name: str) -> np.random.Generator:
    return np.random.default_rng([int(perf.seed) & 0xFFFFFFFF, zlib.crc32(sound_name.encode()), 0x5A4D])


def render_sampler(
    perf: Performance, sound: str = "sampler:iowa", *, sr: int = SAMPLE_RATE,
    library: SampleLibrary | Path | str | None = None, info: dict | None = None,
) -> np.ndarray:
    """Render ``perf`` from real string-labelled notes: float32 mono (N,), ``N = round(perf.duration * sr)``.

    ``library``: a :class:`SampleLibrary` or the folder of one (then with
    :data:`DEFAULT_HOLDOUT` held out). ``info``, when given, is filled with
    ``note_files`` (the sample file of each played note, ``""`` for pizzicato),
    ``files`` (sorted, the take's samples), ``articulations`` (strokes per kind) and
    ``max_shift_st`` (largest pitch shift applied). Peak at
    :data:`~offline_train.dataset.render.PEAK_DBFS`.
    """
    if sound not in SAMPLER_SOUNDS:
        raise RenderError(f"unknown sampler sound {sound!r}: expected one of {sorted(SAMPLER_SOUNDS)}")
    if library is None:
        raise RenderError(
            f"{sound!r} plays real violin notes: give the sample library (the folder holding {NOTES_CSV}, "
            "e.g. DATA/real/iowa_violin; build: --real DIR)"
        )
    lib = library if isinstance(library, SampleLibrary) else SampleLibrary(library)
    n_out = check_performance(perf, sr)
    import soxr

    work = max(WORK_SR, sr)
    n_work = int(round(perf.duration * work))
    rng = _seed(perf, sound)
    ctx = _Context(perf, lib, SAMPLER_SOUNDS[sound], work, sr, np.zeros(n_work, dtype=np.float32), rng,
                   [""] * len(perf.notes), signal.butter(1, TILT_HZ, fs=work, output="sos"),
                   dict.fromkeys(ARTICULATIONS, 0), [])
    sts = strokes(perf)
    arts = articulations(perf, sts, rng)
    nxt: list[tuple[float, bool] | None] = [None] * len(sts)
    last_by_voice: dict[int, int] = {}
    for k, st in enumerate(sts):
        prev = last_by_voice.get(st.voice)
        if prev is not None and not sts[prev].pizz and not st.pizz:
            same = perf.notes[sts[prev].notes[-1]].string == perf.notes[st.notes[0]].string
            nxt[prev] = (st.start, same)
        last_by_voice[st.voice] = k
    for k, st in enumerate(sts):
        ctx.articulation_counts[arts[k]] += 1
        if not st.pizz:
            _bowed(ctx, st, arts[k], nxt[k])
    pizz = [st for st in sts if st.pizz]
    if pizz:
        _pizz_strokes(ctx, pizz)
    out = ctx.mix.astype(np.float64)
    if work != sr:
        out = np.asarray(soxr.resample(out, work, sr, quality="HQ"), dtype=np.float64)
    out = out[:n_out]
    if len(out) < n_out:
        out = np.pad(out, (0, n_out - len(out)))
    if info is not None:
        info["note_files"] = list(ctx.note_files)
        info["files"] = sorted({f for f in ctx.note_files if f})
        info["articulations"] = {k: v for k, v in ctx.articulation_counts.items() if v}
        info["max_shift_st"] = round(max((abs(s) for s in ctx.shifts), default=0.0), 3)
        info["held_out"] = list(lib.held_out)
        info["notes_played"] = lib.play
    return normalise_peak(out)
