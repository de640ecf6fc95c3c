"""Training windows from built datasets (``offline_train.dataset.build`` .npz files) or the authors' layout.

A split is loaded whole into memory (a few hundred MB for hours of 60 fps
data) as a list of :class:`Take`; :func:`sample_windows` draws random
fixed-length windows from it for a training step. Normalisation statistics
come from the training split only.

Joints are loaded body-normalised: each take is scaled about the floor
origin to a :data:`models.skeleton.REFERENCE_HEIGHT_M` player (its own height
read off its bones, kept in :attr:`Take.height_m`), because audio cannot tell
how tall the player is. :meth:`Take.to_metres` scales back.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models import labels as L
from models import skeleton as S


class DataError(ValueError):
    """A dataset folder or file that does not match the layout."""


@dataclass
class Take:
    name: str
    mel: np.ndarray  # (T, 128) float16 in memory (log-mel needs no more; halves a split's footprint)
    labels: np.ndarray  # (T, 4) int8
    joints: np.ndarray  # (T, 75, 3) float32, body-normalised m (a REFERENCE_HEIGHT_M player)
    fps: int
    performer: str = ""
    sound: str = ""
    source: str = ""
    notes: np.ndarray | None = None  # (M, 10) see dataset.build.NOTE_COLUMNS
    height_m: float = S.REFERENCE_HEIGHT_M  # the player's height, estimated from the bones as loaded

    def __len__(self) -> int:
        return len(self.mel)

    @property
    def scale(self) -> float:
        """Body-normalised → true metres for this take's player."""
        return self.height_m / S.REFERENCE_HEIGHT_M

    def to_metres(self, joints: np.ndarray) -> np.ndarray:
        """Body-normalised joints (predicted or true) → metres of this take's player."""
        return joints * self.scale


def normalise_body(joints_m: np.ndarray) -> tuple[np.ndarray, float]:
    """(T, 75, 3) joints in metres → (body-normalised float32 joints, estimated height m)."""
    h = S.body_height(joints_m)
    return (joints_m * (S.REFERENCE_HEIGHT_M / h)).astype(np.float32), h


REQUIRED = ("mel", "labels", "joints", "fps")


def load_take(path: Path) -> Take:
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: not a readable .npz ({e})") from e
    with z:
        missing = [k for k in REQUIRED if k not in z.files]
        if missing:
            raise DataError(f"{path}: missing keys {missing}; expected a built dataset file")
        mel, lab, j = z["mel"], z["labels"], z["joints"]
        if mel.ndim != 2 or lab.shape != (len(mel), 4) or j.shape != (len(mel), S.N_JOINTS, 3):
            raise DataError(f"{path}: shapes mel {mel.shape}, labels {lab.shape}, joints {j.shape} disagree")
        get = lambda k: str(z[k]) if k in z.files else ""  # noqa: E731
        try:
            jn, h = normalise_body(j)
        except ValueError as e:
            raise DataError(f"{path}: {e}") from e
        return Take(path.stem, mel.astype(np.float16), L.check_labels(lab), jn,
                    int(z["fps"]), get("performer"), get("sound"), get("source"),
                    z["notes"] if "notes" in z.files else None, h)


def load_split(root: Path, split: str, *, fps: int | None = None) -> list[Take]:
    """All takes of OUT/<split>/ (a built dataset folder) or an authors'-layout root."""
    root = Path(root)
    if (root / "aud").is_dir():
        from offline_train.dataset.readers.authors import iter_authors

        takes = []
        for it in iter_authors(root, split):
            jn, h = normalise_body(it.joints)
            takes.append(Take(it.name, it.mel, it.labels, jn, it.fps, source="authors", height_m=h))
        return takes
    folder = root / split
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise DataError(f"no .npz files in {folder} (expected OUT/{{train,validation,test}}/ "
                        "from offline_train.dataset.build, or the authors' layout with aud/)")
    takes = [load_take(f) for f in files]
    fpss = {t.fps for t in takes}
    if len(fpss) != 1 or (fps is not None and fps not in fpss):
        want = "" if fps is None else f" = {fps}"
        raise DataError(f"{folder}: frame rates {sorted(fpss)} (expected one rate{want})")
    return takes


@dataclass
class Stats:
    """Normalisation: per-bin mel mean/std, the mean pose and a scalar joint scale."""

    mel_mean: np.ndarray  # (128,) float32
    mel_std: np.ndarray  # (128,) float32
    mean_pose: np.ndarray  # (75, 3) float32 m
    pose_scale: float  # m

    @classmethod
    def from_takes(cls, takes: list[Take]) -> Stats:
        """Over every frame of ``takes``, take by take in float64 (two passes: the means, then the squared
        deviations), so that no copy of the whole split is made: a split of 3 million frames would need
        about 10 GB more at once for its concatenation and the deviations."""
        n = sum(len(t) for t in takes)
        if n == 0:
            raise DataError("no frames to take the normalisation from")
        mel_sum = np.zeros(takes[0].mel.shape[1])
        pose_sum = np.zeros((S.N_JOINTS, 3))
        for t in takes:
            mel_sum += t.mel.sum(0, dtype=np.float64)
            pose_sum += t.joints.sum(0, dtype=np.float64)
        mel_mean, mean_pose = mel_sum / n, pose_sum / n
        mel_sq = np.zeros_like(mel_sum)
        pose_sq = 0.0
        for t in takes:
            mel_sq += np.square(t.mel.astype(np.float64) - mel_mean).sum(0)
            pose_sq += float(np.square(t.joints.astype(np.float64) - mean_pose).sum())
        return cls(mel_mean.astype(np.float32), (np.sqrt(mel_sq / n) + 1e-3).astype(np.float32),
                   mean_pose.astype(np.float32), float(np.sqrt(pose_sq / (n * S.N_JOINTS * 3)) + 1e-6))

    def to_dict(self) -> dict:
        return {"mel_mean": self.mel_mean.tolist(), "mel_std": self.mel_std.tolist(),
                "mean_pose": self.mean_pose.tolist(), "pose_scale": self.pose_scale}

    @classmethod
    def from_dict(cls, d: dict) -> Stats:
        return cls(np.asarray(d["mel_mean"], np.float32), np.asarray(d["mel_std"], np.float32),
                   np.asarray(d["mean_pose"], np.float32), float(d["pose_scale"]))

    def norm_mel(self, mel: np.ndarray) -> np.ndarray:
        return ((mel - self.mel_mean) / self.mel_std).astype(np.float32)


BALANCE = ("length", "source")


def take_weights(takes: list[Take], balance: str = "length") -> np.ndarray:
    """How often each take is drawn: ``length`` in proportion to its frames; ``source`` the same, but
    every source (ytvf, tnua, music21, …) gets an equal share of the windows."""
    lengths = np.array([len(t) for t in takes], dtype=np.float64)
    if balance == "length":
        return lengths / lengths.sum()
    if balance != "source":
        raise ValueError(f"balance must be one of {BALANCE}, got {balance!r}")
    sources = [t.source for t in takes]
    per_source = {s: lengths[[i for i, x in enumerate(sources) if x == s]].sum() for s in set(sources)}
    w = np.array([lengths[i] / per_source[s] for i, s in enumerate(sources)]) / len(per_source)
    return w / w.sum()


def sample_windows(takes: list[Take], n: int, window: int, rng: np.random.Generator,
                   weights: np.ndarray | None = None):
    """n random windows → mel (n, W, 128), labels (n, W, 4), joints (n, W, 75, 3).

    Takes are drawn with probabilities ``weights`` (default: in proportion to
    their length, :func:`take_weights`); a take shorter than the window is
    zero-padded at the end with "none" labels and its last pose.
    """
    p = take_weights(takes) if weights is None else weights
    pick = rng.choice(len(takes), size=n, p=p)
    mel = np.zeros((n, window, takes[0].mel.shape[1]), np.float32)
    lab = np.tile(L.NONE_ROW, (n, window, 1))
    jts = np.zeros((n, window, S.N_JOINTS, 3), np.float32)
    for i, k in enumerate(pick):
        t = takes[k]
        s = int(rng.integers(0, max(1, len(t) - window + 1)))
        e = min(len(t), s + window)
        m = e - s
        mel[i, :m], lab[i, :m], jts[i, :m] = t.mel[s:e], t.labels[s:e], t.joints[s:e]
        jts[i, m:] = t.joints[e - 1]
    return mel, lab, jts


#: frame error rates per head (bow, string, finger, position) of the corruption when the run's own
#: estimator has not been validated yet: about those of the rt CRNN on the validation split
DEFAULT_ERROR_RATES = (0.45, 0.22, 0.40, 0.29)
OVERLAP = 1.25  # wrong segments overlap; this much more budget brings the error rate to the target


def corrupt_onehot(labels: np.ndarray, rng: np.random.Generator, *,
                   error_rates: tuple[float, ...] = DEFAULT_ERROR_RATES, max_shift: int = 3,
                   segment: tuple[int, int] = (4, 60), p_frame: float = 0.02,
                   smooth: float = 0.5) -> np.ndarray:
    """Ground-truth codes (n, W, 4) → soft one-hots (n, W, 27) that look like estimated posteriors.

    The motion network trains on these so that it copes with the estimator's
    mistakes: per head, wrong segments of ``segment`` frames cover on average
    the estimator's own frame error rate (``error_rates``, drawn per window
    between 0 and twice the rate, so some windows are clean and some bad), the
    wrong class half the time a neighbour (the adjacent string, position or
    finger, the estimator's usual confusion); boundaries shift by up to
    ``max_shift`` frames; isolated frames flip (``p_frame``); the one-hot is
    softened to a random confidence, down to 1 − ``smooth``.
    """
    n, W, _ = labels.shape
    lab = labels.astype(np.int64).copy()
    lo, hi = segment
    for i in range(n):
        shift = int(rng.integers(-max_shift, max_shift + 1))
        if shift:
            lab[i] = np.roll(lab[i], shift, axis=0)
        base = lab[i].copy()
        for h, head in enumerate(L.HEADS):
            c = L.N_CLASSES[head]
            budget = rng.uniform(0.0, 2.0 * OVERLAP * error_rates[h]) * W
            while budget >= lo:
                a = int(rng.integers(0, W))
                b = min(W, a + min(int(rng.integers(lo, hi + 1)), int(budget)))
                budget -= max(b - a, 1)
                seg = lab[i, a:b, h]
                if head == "bow":  # up ↔ down of the truth, the estimator's usual bow mistake
                    true = base[a:b, h]
                    lab[i, a:b, h] = np.where(true < c - 1, 1 - true, rng.integers(0, c - 1))
                elif rng.random() < 0.5:  # a neighbouring class, away from "none"
                    lab[i, a:b, h] = np.clip(seg + rng.choice([-1, 1]), 0, c - 2)
                else:
                    lab[i, a:b, h] = rng.integers(0, c)
            flips = rng.random(W) < p_frame
            lab[i, flips, h] = rng.integers(0, c, int(np.count_nonzero(flips)))
    oh = L.to_onehot(lab.reshape(-1, 4)).reshape(n, W, L.ONEHOT_DIM)
    conf = 1.0 - smooth * rng.random((n, W, 1)).astype(np.float32)
    out = np.empty_like(oh)
    o = 0
    for head in L.HEADS:
        c = L.N_CLASSES[head]
        out[..., o : o + c] = oh[..., o : o + c] * conf + (1 - conf) / c
        o += c
    return out
