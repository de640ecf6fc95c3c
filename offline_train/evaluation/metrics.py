"""The paper's evaluation metrics (DESIGN.md §11), numpy and scipy only.

Every function works on one take; :func:`average` then averages per-take
records. Joints are ``(T, 75, 3)`` in metres in the native frame (§5); labels
are ``(T, 4)`` integer codes in the order of :data:`models.labels.HEADS`; the
notes table is a built dataset's ``notes`` array ``(M, 10)`` whose columns are
:data:`offline_train.dataset.build.NOTE_COLUMNS`.

=========================  ==============================================================
metric                     definition
=========================  ==============================================================
``L1`` (mm)                mean absolute coordinate error over frames, joints and x/y/z
``L1_RA/LA/LF`` (mm)       the same over :data:`models.skeleton.METRIC_SETS`
``L1_norm`` …              the same on joints normalised by one global scalar mean/std
                           of the training split (:class:`PoseNorm`), the authors' form
``DTW`` (m²)               exact DTW, squared-Euclidean local cost between flattened
                           225-dim frames, accumulated along the optimal path
``jerk`` (m/s³)            mean over frames and joints of ‖d³x/dt³‖ (third finite difference)
``acc_frame``              per head, fraction of frames whose code is right
``acc_note``               per head, fraction of notes whose majority-voted frame code is
                           the note's code (:func:`note_accuracy`)
``attack_F1``              sign changes of the right-elbow x velocity, prediction vs truth,
                           one-to-one matched within ±3 frames (:func:`attack_f1`)
=========================  ==============================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import labels as L
from models import skeleton as S
from offline_train.dataset.build import NOTE_COLUMNS

# ---------------------------------------------------------------- constants (units in the names)
MM_PER_M = 1000.0
ATTACK_JOINT = S.INDEX["r_elbow"]  # 11: the bow arm's elbow
ATTACK_AXIS = 0  # x: to the performer's right, the bow's main direction of travel
ATTACK_TOLERANCE_FRAMES = 3  # a predicted bow change within ±3 frames of a true one is a hit
DTW_BLOCK_ROWS = 256  # rows of the local-cost matrix computed per matrix product (memory bound)
NORM_STD_FLOOR = 1e-9  # m; a constant training pose would otherwise divide by zero

# body parts of §5 for per-group errors (each joint in exactly one group)
JOINT_GROUPS: dict[str, tuple[int, ...]] = {
    "torso_head": tuple(range(0, 9)),
    "right_arm": (9, 10, 11, 12),
    "right_hand": tuple(range(13, 36)),
    "left_arm": (36, 37, 38, 39),
    "left_hand": tuple(range(40, 63)),
    "legs": tuple(range(63, 75)),
}
assert sorted(j for g in JOINT_GROUPS.values() for j in g) == list(range(S.N_JOINTS))

_COL = {c: i for i, c in enumerate(NOTE_COLUMNS)}  # notes-table column → index
_NOTE_FIELD = {"bow": "bow", "string": "string", "finger": "finger", "position": "position"}  # head → column


class MetricError(ValueError):
    """Inputs a metric cannot be computed on (shapes, lengths, codes)."""


# ---------------------------------------------------------------- input checks


def check_joints(joints: np.ndarray, what: str = "joints") -> np.ndarray:
    """Validate a (T, 75, 3) finite array of positions (m); returns it as float64."""
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[1:] != (S.N_JOINTS, 3):
        raise MetricError(f"{what}: expected shape (T, {S.N_JOINTS}, 3), got {j.shape}")
    j = j.astype(np.float64, copy=False)
    if not np.all(np.isfinite(j)):
        raise MetricError(f"{what}: contains NaN or infinite coordinates")
    return j


def _pair(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = check_joints(pred, "predicted joints"), check_joints(true, "true joints")
    if len(p) != len(t):
        raise MetricError(f"predicted and true joints must have the same frames, got {len(p)} and {len(t)}")
    if len(p) == 0:
        raise MetricError("no frames to evaluate")
    return p, t


# ---------------------------------------------------------------- normalisation


@dataclass(frozen=True)
class PoseNorm:
    """One global scalar mean and std (m) over every training coordinate, as the authors normalise."""

    mean: float
    std: float

    @classmethod
    def from_joints(cls, takes: list[np.ndarray]) -> PoseNorm:
        """Scalar mean/std of all coordinates of the (T_i, 75, 3) arrays (m), accumulated in float64."""
        if not takes:
            raise MetricError("need at least one training take for the joint normalisation")
        n, s, ss = 0, 0.0, 0.0
        for j in takes:
            a = check_joints(j, "training joints")
            n += a.size
            s += float(a.sum())
            ss += float(np.square(a).sum())
        mean = s / n
        std = math.sqrt(max(ss / n - mean * mean, 0.0))
        return cls(mean, max(std, NORM_STD_FLOOR))

    def apply(self, joints: np.ndarray) -> np.ndarray:
        """(..., 3) metres → normalised, dimensionless."""
        return (np.asarray(joints, dtype=np.float64) - self.mean) / self.std


# ---------------------------------------------------------------- joint metrics


def l1(pred: np.ndarray, true: np.ndarray, joints: tuple[int, ...] | None = None) -> float:
    """Mean absolute coordinate error (same unit as the input) over frames, ``joints`` (all: None) and x/y/z.

    pred, true: (T, 75, 3).
    """
    p, t = _pair(pred, true)
    if joints is not None:
        idx = list(joints)
        p, t = p[:, idx], t[:, idx]
    return float(np.mean(np.abs(p - t)))


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Exact DTW between two sequences with squared-Euclidean local cost.

    a: (Ta, ...), b: (Tb, ...) — every frame is flattened (75×3 joints → 225 dims).
    Returns the accumulated cost of the optimal warping path from (0, 0) to
    (Ta−1, Tb−1) with steps (1, 0), (0, 1), (1, 1), in the input unit squared.

    Cost O(Ta·Tb) time, O(Tb · DTW_BLOCK_ROWS) memory. The local costs come in
    blocks of rows from one matrix product; each row of the recursion
    ``D[i, j] = c[i, j] + min(D[i−1, j−1], D[i−1, j], D[i, j−1])`` is solved
    without a Python loop over j: with ``m[j] = min(D[i−1, j−1], D[i−1, j])``
    and ``C`` the running sum of row i's costs, ``D[i, j] = C[j] +
    min_{k≤j}(m[k] − C[k−1])`` (costs are ≥ 0), a cumulative minimum. Two
    10 000-frame pose sequences take a few seconds.
    """
    x = np.asarray(a, dtype=np.float64).reshape(len(a), -1)
    y = np.asarray(b, dtype=np.float64).reshape(len(b), -1)
    if x.shape[1] != y.shape[1]:
        raise MetricError(f"DTW needs frames of one size, got {x.shape[1]} and {y.shape[1]} dims")
    if len(x) == 0 or len(y) == 0:
        raise MetricError("DTW needs non-empty sequences")
    centre = y.mean(0)  # centring keeps |x|² + |y|² − 2x·y well conditioned
    x, y = x - centre, y - centre
    yy = np.einsum("ij,ij->i", y, y)
    prev: np.ndarray | None = None
    m = np.empty(len(y))
    for i0 in range(0, len(x), DTW_BLOCK_ROWS):
        blk = x[i0 : i0 + DTW_BLOCK_ROWS]
        cost = blk @ y.T  # (rows, Tb)
        cost *= -2.0
        cost += np.einsum("ij,ij->i", blk, blk)[:, None]
        cost += yy[None, :]
        np.maximum(cost, 0.0, out=cost)
        for c in cost:
            run = np.cumsum(c)
            if prev is None:
                prev = run
                continue
            m[0] = prev[0]
            np.minimum(prev[1:], prev[:-1], out=m[1:])
            prev = run + np.minimum.accumulate(m - (run - c))
    assert prev is not None
    return float(prev[-1])


def jerk(joints: np.ndarray, fps: float) -> float:
    """Mean magnitude of the third time derivative of joint positions.

    joints: (T, 75, 3) m, ``fps`` frames per second. Third finite difference
    × fps³, Euclidean norm per joint, mean over frames and joints: m/s³.
    NaN for fewer than 4 frames.
    """
    j = check_joints(joints)
    if fps <= 0:
        raise MetricError(f"fps must be positive, got {fps}")
    if len(j) < 4:
        return float("nan")
    d3 = np.diff(j, n=3, axis=0) * float(fps) ** 3  # (T-3, 75, 3)
    return float(np.mean(np.linalg.norm(d3, axis=-1)))


def bow_changes(joints: np.ndarray, joint: int = ATTACK_JOINT, axis: int = ATTACK_AXIS) -> np.ndarray:
    """Frames where the velocity of ``joint`` along ``axis`` changes sign: (K,) int64, ascending.

    joints: (T, 75, 3). Velocity ``v[t] = x[t+1] − x[t]``; a zero velocity keeps
    the sign before it (a pause is not a change). A change between ``v[t−1]``
    and ``v[t]`` is reported at frame ``t``, the turning point.
    """
    x = check_joints(joints)[:, joint, axis]
    s = np.sign(np.diff(x))
    nz = np.flatnonzero(s)
    if nz.size < 2:
        return np.empty(0, dtype=np.int64)
    # each frame takes the sign of the last non-zero velocity at or before it; the run-up takes the first
    last = np.maximum.accumulate(np.where(s != 0, np.arange(len(s)), -1))
    filled = s[np.where(last >= 0, last, nz[0])]
    return (np.flatnonzero(filled[1:] != filled[:-1]) + 1).astype(np.int64)


def match_events(pred: np.ndarray, true: np.ndarray, tolerance: int = ATTACK_TOLERANCE_FRAMES) -> int:
    """Largest number of one-to-one pairs (p, t) with |p − t| ≤ ``tolerance`` frames (maximum matching)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    p = np.asarray(pred, dtype=np.int64)
    t = np.sort(np.asarray(true, dtype=np.int64))
    if p.size == 0 or t.size == 0:
        return 0
    lo = np.searchsorted(t, p - tolerance, side="left")
    hi = np.searchsorted(t, p + tolerance, side="right")
    counts = hi - lo
    if not counts.any():
        return 0
    rows = np.repeat(np.arange(p.size), counts)
    cols = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True) if b > a])
    graph = csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(p.size, t.size))
    match = maximum_bipartite_matching(graph, perm_type="column")
    return int(np.sum(match >= 0))


def attack_f1(pred: np.ndarray, true: np.ndarray,
              tolerance: int = ATTACK_TOLERANCE_FRAMES) -> dict[str, float]:
    """Bowing-attack precision, recall and F1 of predicted vs true joints (T, 75, 3).

    Events are :func:`bow_changes` of the right elbow's x velocity in each
    sequence, matched one to one within ±``tolerance`` frames. With no event in
    either sequence the scores are 1 (nothing to find, nothing invented); with
    events on one side only they are 0.
    """
    p_ev, t_ev = bow_changes(pred), bow_changes(true)
    if p_ev.size == 0 and t_ev.size == 0:
        return {"attack_precision": 1.0, "attack_recall": 1.0, "attack_F1": 1.0,
                "attack_n_pred": 0, "attack_n_true": 0}
    hits = match_events(p_ev, t_ev, tolerance)
    prec = hits / p_ev.size if p_ev.size else 0.0
    rec = hits / t_ev.size if t_ev.size else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"attack_precision": prec, "attack_recall": rec, "attack_F1": f1,
            "attack_n_pred": int(p_ev.size), "attack_n_true": int(t_ev.size)}


def joint_metrics(pred: np.ndarray, true: np.ndarray, fps: float, norm: PoseNorm, *,
                  dtw: bool = True, dtw_stride: int = 1) -> dict:
    """Every joint metric of one take: pred, true (T, 75, 3) m at ``fps``.

    Keys: ``L1``, ``L1_RA``, ``L1_LA``, ``L1_LF`` (mm); the same with ``_norm``
    (normalised units, :class:`PoseNorm`); ``L1_groups`` {part: mm} over
    :data:`JOINT_GROUPS`; ``DTW`` (m²) and ``DTW_norm`` when ``dtw`` (on every
    ``dtw_stride``-th frame of both sequences; 1 = exact on all frames);
    ``jerk`` and ``jerk_true`` (m/s³); the :func:`attack_f1` scores.
    """
    p, t = _pair(pred, true)
    if dtw_stride < 1:
        raise MetricError(f"dtw_stride must be ≥ 1, got {dtw_stride}")
    err = np.abs(p - t)  # (T, 75, 3) m
    per_joint = err.mean(axis=(0, 2))  # (75,) m
    out: dict = {"L1": MM_PER_M * float(per_joint.mean())}
    for name, idx in S.METRIC_SETS.items():
        out[f"L1_{name}"] = MM_PER_M * float(per_joint[list(idx)].mean())
    out["L1_norm"] = float(per_joint.mean()) / norm.std  # the mean cancels in a difference
    for name, idx in S.METRIC_SETS.items():
        out[f"L1_{name}_norm"] = float(per_joint[list(idx)].mean()) / norm.std
    out["L1_groups"] = {g: MM_PER_M * float(per_joint[list(idx)].mean()) for g, idx in JOINT_GROUPS.items()}
    if dtw:
        d = dtw_distance(p[::dtw_stride], t[::dtw_stride])
        out["DTW"] = d
        out["DTW_norm"] = d / norm.std**2
    out["jerk"] = jerk(p, fps)
    out["jerk_true"] = jerk(t, fps)
    out.update(attack_f1(p, t))
    return out


# ---------------------------------------------------------------- label metrics


def _check_label_pair(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = L.check_labels(pred), L.check_labels(true)
    if len(p) != len(t):
        raise MetricError(f"predicted and true labels must have the same frames, got {len(p)} and {len(t)}")
    return p, t


def frame_accuracy(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Per head, the fraction of frames whose predicted code equals the true one; (T, 4) codes each."""
    p, t = _check_label_pair(pred, true)
    if len(p) == 0:
        raise MetricError("no frames to evaluate")
    return {h: float(np.mean(p[:, i] == t[:, i])) for i, h in enumerate(L.HEADS)}


def note_frames(notes: np.ndarray, n_frames: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """First and one-past-last frame of every note, (M,) int64 each, as the frame labels place notes.

    Frame ``t`` carries the note sounding at ``(t + 1) / fps``
    (:func:`offline_train.dataset.performance.frame_labels`); the note's own span, without
    the bridge to the next note. Clipped to ``[0, n_frames]``.
    """
    nt = _check_notes(notes)
    times = (np.arange(n_frames, dtype=np.float64) + 1.0) / fps
    t0 = np.searchsorted(times, nt[:, _COL["start_s"]], side="left")
    t1 = np.searchsorted(times, nt[:, _COL["end_s"]], side="left")
    return t0.astype(np.int64), t1.astype(np.int64)


def note_accuracy(pred: np.ndarray, notes: np.ndarray, fps: float) -> dict[str, dict[str, float]]:
    """Note-level accuracy per head from predicted frame codes (T, 4) and a notes table (M, 10).

    Each note's predicted code is the majority vote of the predicted codes over
    its frames (:func:`note_frames`; ties go to the lower code) and is compared
    with the note's own code: bow from the ``bow`` column (pizzicato notes, bow
    −1, are left out of the bow head), string, finger, position from theirs.
    Of a double stop only the highest note counts, as the frame labels carry
    it. Notes shorter than one frame are left out.

    Returns ``{"acc": {head: fraction}, "n": {head: notes counted}}``; a head
    with no note counted has accuracy NaN.
    """
    p = L.check_labels(pred)
    nt = _check_notes(notes)
    keep = _top_of_chords(nt)
    t0, t1 = note_frames(nt, len(p), fps)
    keep &= t1 > t0
    acc: dict[str, float] = {}
    n: dict[str, float] = {}
    for h, head in enumerate(L.HEADS):
        col = nt[:, _COL[_NOTE_FIELD[head]]].astype(np.int64)
        sel = keep & (col >= 0)
        counts = np.zeros((len(p) + 1, L.N_CLASSES[head]), dtype=np.int64)
        counts[np.arange(1, len(p) + 1), p[:, h].astype(np.int64)] = 1
        counts = np.cumsum(counts, axis=0)  # counts[t] = votes per class in frames [0, t)
        votes = counts[t1[sel]] - counts[t0[sel]]  # (M', C)
        won = np.argmax(votes, axis=1)
        n[head] = float(sel.sum())
        acc[head] = float(np.mean(won == col[sel])) if sel.any() else float("nan")
    return {"acc": acc, "n": n}


def label_metrics(pred: np.ndarray, true: np.ndarray, fps: float, notes: np.ndarray | None = None) -> dict:
    """``acc_frame`` {head: fraction} and, with a notes table, ``acc_note`` {head: fraction}."""
    out: dict = {"acc_frame": frame_accuracy(pred, true)}
    if notes is not None and len(notes):
        out["acc_note"] = note_accuracy(pred, notes, fps)["acc"]
    return out


def _check_notes(notes: np.ndarray) -> np.ndarray:
    nt = np.asarray(notes, dtype=np.float64)
    if nt.ndim != 2 or nt.shape[1] != len(_COL):
        raise MetricError(f"expected a notes table of shape (M, {len(_COL)}) with columns {tuple(_COL)}, "
                          f"got {nt.shape}")
    return nt


def _top_of_chords(nt: np.ndarray) -> np.ndarray:
    """(M,) bool: True for notes outside chords and for the highest note of each chord id."""
    chord = nt[:, _COL["chord"]].astype(np.int64)
    pitch = nt[:, _COL["pitch"]]
    keep = chord <= 0
    for c in np.unique(chord[chord > 0]):
        members = np.flatnonzero(chord == c)
        keep[members[np.argmax(pitch[members])]] = True
    return keep


# ---------------------------------------------------------------- averaging


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def average(records: list[dict]) -> dict:
    """Mean of per-take records key by key (nested dicts recursively); NaN entries are left out.

    Keys missing from some records are averaged over the records that have
    them; non-numeric values are dropped.
    """
    out: dict = {}
    keys: list[str] = []
    for r in records:
        keys += [k for k in r if k not in keys]
    for k in keys:
        vals = [r[k] for r in records if k in r]
        if all(isinstance(v, dict) for v in vals):
            out[k] = average(vals)
        elif all(_is_number(v) for v in vals):
            arr = np.asarray(vals, dtype=np.float64)
            arr = arr[np.isfinite(arr)]
            out[k] = float(arr.mean()) if arr.size else float("nan")
    return out
