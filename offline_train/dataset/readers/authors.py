"""The SyncViolinist authors' data layout (DESIGN.md §8), for users who obtain their data.

::

    ROOT/aud/<split>/<name>.jb                        (128, T) log-mel, 30 fps
    ROOT/keyps_norm_hiroki_ver_6ch/<split>/<name>.jb  (T, 75, 3) or (T, 225) joints
    ROOT/pp_one_hot/<split>/<name>.jb                 (27, T) one-hot: string, finger, position, bow
    ROOT/wav_normalized/<split>/<name>.jb             audio (optional folder; see below)

``<split>`` is ``train``, ``validation`` or ``test``; a take has the same file
name in every folder and its frames are aligned one to one. The one-hot is
converted by :func:`models.labels.from_authors_onehot` (the only converter)
into our (T, 4) codes.

Audio, when present, is looked for as ``wav_normalized/<split>/<name>.jb``
holding a 1-D float array, an ``(array, rate)`` / ``(rate, array)`` pair or a
dict with one audio and one rate entry (:data:`AUDIO_DATA_KEYS`,
:data:`AUDIO_RATE_KEYS`); else as ``wav_normalized/<split>/<name>.wav`` or
``wav_normalized/<name>.wav`` (the authors' evaluation script reads the
latter). Anything else is refused with a message saying what was found.

``.jb`` files are joblib pickles: loading one runs code chosen by whoever
wrote it — read only files from a source you trust.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import joblib
import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import N_MELS

# ----------------------------------------------------------------------------- constants
SPLITS = ("train", "validation", "test")
MEL_DIR = "aud"
JOINTS_DIR = "keyps_norm_hiroki_ver_6ch"
ONEHOT_DIR = "pp_one_hot"
AUDIO_DIR = "wav_normalized"
REQUIRED_DIRS = (MEL_DIR, JOINTS_DIR, ONEHOT_DIR)
SUFFIX = ".jb"
AUTHORS_FPS = 30  # frames per second of every array in the layout
MAX_TRIM_FRAMES = 2  # frame counts differing by at most this are trimmed to the shortest
ONEHOT_SUM_TOL = 1e-3  # each head's group of the one-hot must sum to 1 within this, per frame
AUDIO_DATA_KEYS = ("audio", "wav", "y", "data", "signal", "samples")
AUDIO_RATE_KEYS = ("sr", "sample_rate", "samplerate", "rate", "fs")
AUDIO_LENGTH_TOL_FRAMES = 3  # audio longer/shorter than the frames by more than this: a warning
_LOAD_ERRORS = (OSError, EOFError, ValueError, TypeError, KeyError, AttributeError, ImportError,
                IndexError, pickle.UnpicklingError)

_LAYOUT_HELP = (f"the authors' layout is ROOT/{{{', '.join((*REQUIRED_DIRS, AUDIO_DIR))}}}/"
                f"{{{', '.join(SPLITS)}}}/<name>{SUFFIX}; see DESIGN.md §8")


class AuthorsLayoutError(ValueError):
    """A folder, file or array that does not follow the authors' layout; the message names it."""


@dataclass
class AuthorsItem:
    """One take of the authors' data, converted to our conventions, frames aligned at ``fps``."""

    name: str
    split: str
    mel: np.ndarray  # (T, 128) float32, the authors' log-mel as stored
    joints: np.ndarray  # (T, 75, 3) float32, the authors' (normalised) keypoints, §5 index layout
    labels: np.ndarray  # (T, 4) int8 codes (bow, string, finger, position), DESIGN.md §4
    audio: np.ndarray | None = None  # (N,) float32 mono, or None when the layout has none for this take
    sr: int | None = None  # Hz; None when the audio came without a sample rate
    fps: int = AUTHORS_FPS
    warnings: list[str] = field(default_factory=list)  # trimming and other non-fatal findings

    @property
    def n_frames(self) -> int:
        return len(self.mel)


# ----------------------------------------------------------------------------- listing
def _split_dir(root: Path, folder: str, split: str) -> Path:
    d = root / folder / split
    if not d.is_dir():
        raise AuthorsLayoutError(f"expected {d}/ ({_LAYOUT_HELP})")
    return d


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise AuthorsLayoutError(f"split must be one of {SPLITS}, got {split!r}")


def list_authors(root: Path, split: str) -> list[str]:
    """Take names of ``split`` (file stems in ``ROOT/aud/<split>/``), sorted.

    Raises :class:`AuthorsLayoutError` when a required folder is missing or a
    take lacks its keypoint or one-hot file.
    """
    root = Path(root)
    _check_split(split)
    if not root.is_dir():
        raise AuthorsLayoutError(f"{root}: not a directory ({_LAYOUT_HELP})")
    dirs = {f: _split_dir(root, f, split) for f in REQUIRED_DIRS}
    names = sorted(p.stem for p in dirs[MEL_DIR].iterdir() if p.suffix == SUFFIX and p.is_file())
    missing = [str(dirs[f] / f"{n}{SUFFIX}") for n in names for f in REQUIRED_DIRS[1:]
               if not (dirs[f] / f"{n}{SUFFIX}").is_file()]
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise AuthorsLayoutError(f"{len(missing)} file(s) of {split} takes are missing: "
                                 f"{', '.join(missing[:5])}{more} (file names must match across folders)")
    return names


# ----------------------------------------------------------------------------- arrays
def _load(path: Path):
    try:
        return joblib.load(path)
    except _LOAD_ERRORS as e:
        raise AuthorsLayoutError(f"{path}: cannot be read with joblib ({type(e).__name__}: {e})") from e


def _numeric(obj, path: Path, what: str) -> np.ndarray:
    try:
        a = np.asarray(obj)
    except (TypeError, ValueError) as e:
        raise AuthorsLayoutError(f"{path}: expected {what} as an array, got {type(obj).__name__}") from e
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise AuthorsLayoutError(f"{path}: expected {what} as a real numeric array, got dtype {a.dtype}")
    return a


def _finite(a: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        first = np.argwhere(bad)[0]
        raise AuthorsLayoutError(f"{path}: {what} has {int(bad.sum())} NaN/inf value(s), the first at "
                                 f"index {tuple(int(i) for i in first)}")


def load_mel(path: Path) -> np.ndarray:
    """``aud`` file → (T, 128) float32 (stored as (128, T))."""
    a = _numeric(_load(path), path, "a log-mel")
    if a.ndim != 2 or a.shape[0] != N_MELS:
        raise AuthorsLayoutError(f"{path}: expected a log-mel of shape ({N_MELS}, T), got {a.shape}")
    a = np.ascontiguousarray(a.T, dtype=np.float32)
    _finite(a, path, "the log-mel")
    return a


def load_joints(path: Path) -> np.ndarray:
    """Keypoint file → (T, 75, 3) float32 (stored as (T, 75, 3) or (T, 225))."""
    a = _numeric(_load(path), path, "keypoints")
    n = S.N_JOINTS
    if a.ndim == 2 and a.shape[1] == 3 * n:
        a = a.reshape(len(a), n, 3)
    if a.ndim != 3 or a.shape[1:] != (n, 3):
        raise AuthorsLayoutError(f"{path}: expected keypoints of shape (T, {n}, 3) or (T, {3 * n}), "
                                 f"got {a.shape}")
    a = a.astype(np.float32)
    _finite(a, path, "the keypoints")
    return a


def load_labels(path: Path) -> np.ndarray:
    """``pp_one_hot`` file, (27, T) in the group order string, finger, position, bow → (T, 4) int8 codes.

    Every group must hold one class per frame: values in [0, 1] summing to 1.
    """
    a = _numeric(_load(path), path, "a one-hot")
    if a.ndim != 2 or a.shape[0] != L.ONEHOT_DIM:
        raise AuthorsLayoutError(f"{path}: expected a one-hot of shape ({L.ONEHOT_DIM}, T) in the group "
                                 f"order {', '.join(L.AUTHORS_GROUP_ORDER)}, got {a.shape}")
    a = a.astype(np.float64)
    _finite(a, path, "the one-hot")
    if a.size and (a.min() < -ONEHOT_SUM_TOL or a.max() > 1 + ONEHOT_SUM_TOL):
        raise AuthorsLayoutError(f"{path}: one-hot values must lie in [0, 1], got {a.min():g}..{a.max():g}")
    row = 0
    for group in L.AUTHORS_GROUP_ORDER:
        k = L.N_CLASSES[group]
        sums = a[row:row + k].sum(axis=0)
        bad = np.flatnonzero(np.abs(sums - 1.0) > ONEHOT_SUM_TOL)
        if bad.size:
            raise AuthorsLayoutError(f"{path}: the {group} group (rows {row}..{row + k - 1}) sums to "
                                     f"{sums[bad[0]]:g} at frame {bad[0]} ({bad.size} frame(s)); expected "
                                     "exactly one class per frame")
        row += k
    return L.check_labels(L.from_authors_onehot(a))


def _mono(a: np.ndarray, path: Path) -> np.ndarray:
    if a.ndim == 2 and 1 in a.shape:
        a = a.reshape(-1)
    if a.ndim != 1 or a.size == 0:
        raise AuthorsLayoutError(f"{path}: expected mono audio of shape (N,), got {a.shape}")
    if np.issubdtype(a.dtype, np.integer):
        a = a / float(np.iinfo(a.dtype).max)  # PCM → [-1, 1]
    a = a.astype(np.float32)
    _finite(a, path, "the audio")
    return a


def _rate(value, path: Path) -> int:
    try:
        sr = float(value)
    except (TypeError, ValueError):
        raise AuthorsLayoutError(f"{path}: expected a sample rate in Hz, got {value!r}") from None
    if not (sr > 0 and sr == int(sr)):
        raise AuthorsLayoutError(f"{path}: expected a positive whole sample rate in Hz, got {value!r}")
    return int(sr)


def decode_audio(obj, path: Path) -> tuple[np.ndarray, int | None]:
    """A loaded ``wav_normalized`` object → ((N,) float32 mono, sample rate in Hz or None).

    Accepted: a 1-D array (rate unknown); ``(array, rate)`` or ``(rate, array)``;
    a dict with one key of :data:`AUDIO_DATA_KEYS` and optionally one of
    :data:`AUDIO_RATE_KEYS`. Integer PCM is scaled to [-1, 1].
    """
    if isinstance(obj, np.ndarray):
        return _mono(_numeric(obj, path, "audio"), path), None
    if isinstance(obj, (tuple, list)) and len(obj) == 2:
        first_scalar = np.ndim(obj[0]) == 0
        if first_scalar != (np.ndim(obj[1]) == 0):
            sr, data = (obj[0], obj[1]) if first_scalar else (obj[1], obj[0])
            return _mono(_numeric(data, path, "audio"), path), _rate(sr, path)
    if isinstance(obj, dict):
        data_keys = [k for k in AUDIO_DATA_KEYS if k in obj]
        rate_keys = [k for k in AUDIO_RATE_KEYS if k in obj]
        if len(data_keys) == 1 and len(rate_keys) <= 1:
            sr = _rate(obj[rate_keys[0]], path) if rate_keys else None
            return _mono(_numeric(obj[data_keys[0]], path, "audio"), path), sr
        raise AuthorsLayoutError(f"{path}: expected a dict with one audio key of {AUDIO_DATA_KEYS} and at "
                                 f"most one rate key of {AUDIO_RATE_KEYS}, got keys {sorted(map(str, obj))}")
    shape = f" of shape {np.shape(obj)}" if isinstance(obj, (tuple, list)) else ""
    raise AuthorsLayoutError(f"{path}: expected audio as a 1-D array, an (array, rate) pair or a dict, got "
                             f"{type(obj).__name__}{shape}")


def _read_wav(path: Path, warnings: list[str]) -> tuple[np.ndarray, int]:
    import soundfile as sf

    try:
        data, sr = sf.read(str(path), dtype="float32", always_2d=True)
    except (RuntimeError, sf.LibsndfileError) as e:
        raise AuthorsLayoutError(f"{path}: cannot be read as audio ({e})") from e
    if data.shape[1] > 1:
        warnings.append(f"{path}: {data.shape[1]} channels mixed down to mono")
    return _mono(data.mean(axis=1), path), int(sr)


def load_audio(root: Path, split: str, name: str,
               warnings: list[str]) -> tuple[np.ndarray | None, int | None]:
    """The take's audio from ``wav_normalized`` (see the module doc), or (None, None) when there is none."""
    base = root / AUDIO_DIR
    if not base.is_dir():
        return None, None
    jb = base / split / f"{name}{SUFFIX}"
    if jb.is_file():
        return decode_audio(_load(jb), jb)
    for wav in (base / split / f"{name}.wav", base / f"{name}.wav"):
        if wav.is_file():
            return _read_wav(wav, warnings)
    warnings.append(f"no audio for {split}/{name} in {base} (looked for {jb.name} and {name}.wav)")
    return None, None


# ----------------------------------------------------------------------------- items
def read_authors(root: Path, split: str, name: str) -> AuthorsItem:
    """One take → :class:`AuthorsItem` (arrays checked for shape and NaN, frame counts aligned).

    Frame counts of mel, keypoints and one-hot that differ by at most
    :data:`MAX_TRIM_FRAMES` are trimmed to the shortest (recorded in
    ``warnings``); a larger difference raises :class:`AuthorsLayoutError`
    naming the files.
    """
    root = Path(root)
    _check_split(split)
    paths = {f: _split_dir(root, f, split) / f"{name}{SUFFIX}" for f in REQUIRED_DIRS}
    for p in paths.values():
        if not p.is_file():
            raise AuthorsLayoutError(f"expected {p} ({_LAYOUT_HELP})")
    mel = load_mel(paths[MEL_DIR])
    joints = load_joints(paths[JOINTS_DIR])
    labels = load_labels(paths[ONEHOT_DIR])
    counts = {MEL_DIR: len(mel), JOINTS_DIR: len(joints), ONEHOT_DIR: len(labels)}
    warnings: list[str] = []
    t = min(counts.values())
    if max(counts.values()) - t > MAX_TRIM_FRAMES:
        listing = ", ".join(f"{paths[f]}: {n}" for f, n in counts.items())
        raise AuthorsLayoutError(f"frame counts of {split}/{name} disagree by more than {MAX_TRIM_FRAMES} "
                                 f"({listing}); expected frames aligned one to one")
    if max(counts.values()) != t:
        warnings.append(f"{split}/{name}: frame counts {counts} trimmed to {t}")
        mel, joints, labels = mel[:t], joints[:t], labels[:t]
    if t == 0:
        raise AuthorsLayoutError(f"{paths[MEL_DIR]}: the take has no frames")
    audio, sr = load_audio(root, split, name, warnings)
    if audio is not None and sr is not None:
        off = len(audio) / sr - t / AUTHORS_FPS
        if abs(off) * AUTHORS_FPS > AUDIO_LENGTH_TOL_FRAMES:
            warnings.append(f"{split}/{name}: audio is {len(audio) / sr:.3f} s for {t} frames "
                            f"({t / AUTHORS_FPS:.3f} s at {AUTHORS_FPS} fps)")
    return AuthorsItem(name=name, split=split, mel=mel, joints=joints, labels=labels, audio=audio, sr=sr,
                       fps=AUTHORS_FPS, warnings=warnings)


def iter_authors(root: Path, split: str) -> Iterator[AuthorsItem]:
    """Every take of ``split`` in name order, read one at a time."""
    for name in list_authors(root, split):
        yield read_authors(root, split, name)
