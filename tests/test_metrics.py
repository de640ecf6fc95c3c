"""Evaluation metrics on hand-made arrays with known answers."""

import itertools

import numpy as np
import pytest

from models import labels as L
from models import skeleton as S
from offline_train.dataset.build import NOTE_COLUMNS
from offline_train.evaluation import metrics as M

FPS = 60


@pytest.fixture
def pose():
    """A (T, 75, 3) pose sequence in metres: a fixed skeleton drifting slowly."""
    T = 50
    rng = np.random.default_rng(0)
    base = rng.uniform(-0.5, 1.7, (S.N_JOINTS, 3))
    drift = np.linspace(0, 0.1, T)[:, None, None]
    return base[None] + drift


def brute_dtw(a, b):
    """Textbook O(n·m) DTW with squared-Euclidean local cost."""
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    D = np.full((len(a) + 1, len(b) + 1), np.inf)
    D[0, 0] = 0.0
    for i, j in itertools.product(range(1, len(a) + 1), range(1, len(b) + 1)):
        c = float(np.sum((a[i - 1] - b[j - 1]) ** 2))
        D[i, j] = c + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    return D[-1, -1]


def elbow_track(change_frames, T):
    """Joints whose right-elbow x velocity is ±1 mm/frame, flipping sign at ``change_frames``."""
    v = np.ones(T - 1)
    for c in change_frames:
        v[c:] *= -1  # v[c-1] and v[c] differ: the change is reported at frame c
    j = np.zeros((T, S.N_JOINTS, 3))
    j[1:, M.ATTACK_JOINT, M.ATTACK_AXIS] = 1e-3 * np.cumsum(v)
    return j


def notes_table(rows):
    """rows of (start_s, end_s, pitch, string, position, finger, bow, chord) → (M, 10) notes table."""
    col = {c: i for i, c in enumerate(NOTE_COLUMNS)}
    out = np.zeros((len(rows), len(NOTE_COLUMNS)))
    for k, (s, e, p, st, pos, f, bow, chord) in enumerate(rows):
        values = {"start_s": s, "end_s": e, "pitch": p, "string": st, "position": pos, "finger": f,
                  "bow": bow, "velocity": 0.7, "new_stroke": 1.0, "chord": chord}
        for name, v in values.items():
            out[k, col[name]] = v
    return out


# ------------------------------------------------------------------ L1 and normalisation


def test_l1_in_mm_all_joints_and_sets(pose):
    norm = M.PoseNorm(mean=0.7, std=0.5)
    pred = pose.copy()
    pred[..., 0] += 0.006  # 6 mm on x of every joint: 2 mm mean over x, y, z
    pred[:, [11, 12]] += 0.003  # RA: 3 mm more on every coordinate
    out = M.joint_metrics(pred, pose, FPS, norm, dtw=False)
    assert out["L1"] == pytest.approx(2.0 + 3.0 * 2 / 75)
    assert out["L1_RA"] == pytest.approx(5.0)
    assert out["L1_LA"] == pytest.approx(2.0) and out["L1_LF"] == pytest.approx(2.0)
    assert out["L1_norm"] == pytest.approx(out["L1"] / 1000 / 0.5)
    assert out["L1_RA_norm"] == pytest.approx(5.0 / 1000 / 0.5)
    assert out["L1_groups"]["right_arm"] == pytest.approx(2.0 + 3.0 * 2 / 4)
    assert out["L1_groups"]["legs"] == pytest.approx(2.0)
    assert M.l1(pred, pose, S.METRIC_SETS["RA"]) == pytest.approx(0.005)


def test_pose_norm_is_the_global_scalar_mean_and_std(pose):
    takes = [pose, pose[:20] * 2.0]
    norm = M.PoseNorm.from_joints(takes)
    flat = np.concatenate([t.ravel() for t in takes])
    assert norm.mean == pytest.approx(flat.mean()) and norm.std == pytest.approx(flat.std())
    z = norm.apply(np.concatenate(takes))
    assert z.mean() == pytest.approx(0.0, abs=1e-9) and z.std() == pytest.approx(1.0)


def test_bad_shapes_are_refused(pose):
    with pytest.raises(M.MetricError, match="expected shape"):
        M.l1(pose[:, :10], pose[:, :10])
    with pytest.raises(M.MetricError, match="same frames"):
        M.l1(pose[:10], pose)
    bad = pose.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(M.MetricError, match="NaN"):
        M.joint_metrics(bad, pose, FPS, M.PoseNorm(0.0, 1.0))


# ------------------------------------------------------------------ DTW


@pytest.mark.parametrize("ta,tb", [(1, 1), (1, 6), (7, 1), (5, 5), (9, 13), (14, 6)])
def test_dtw_matches_brute_force(ta, tb):
    rng = np.random.default_rng(ta * 31 + tb)
    a, b = rng.normal(size=(ta, 4, 3)), rng.normal(size=(tb, 4, 3))
    assert M.dtw_distance(a, b) == pytest.approx(brute_dtw(a, b), rel=1e-9)
    assert M.dtw_distance(b, a) == pytest.approx(M.dtw_distance(a, b), rel=1e-9)


def test_dtw_across_row_blocks(monkeypatch):
    monkeypatch.setattr(M, "DTW_BLOCK_ROWS", 3)  # several blocks of the cost matrix
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(11, 6)), rng.normal(size=(8, 6))
    assert M.dtw_distance(a, b) == pytest.approx(brute_dtw(a, b), rel=1e-9)


def test_dtw_is_zero_under_time_warping_and_positive_otherwise(pose):
    warped = np.repeat(pose, np.where(np.arange(len(pose)) % 3 == 0, 3, 1), axis=0)  # some frames held
    assert M.dtw_distance(warped, pose) == pytest.approx(0.0, abs=1e-9)
    assert M.l1(pose, pose) == 0.0
    static = np.repeat(pose[:1], 20, axis=0)
    # a still pose moved by 1 cm on every coordinate: the diagonal, 20 cells of 225 · (0.01 m)²
    assert M.dtw_distance(static + 0.01, static) == pytest.approx(20 * 225 * 1e-4)
    shifted = pose + 0.01
    out = M.joint_metrics(shifted, pose, FPS, M.PoseNorm(0.0, 0.1))
    assert out["DTW"] == pytest.approx(brute_dtw(shifted, pose), rel=1e-9)
    assert out["DTW_norm"] == pytest.approx(out["DTW"] / 0.01)


# ------------------------------------------------------------------ jerk


def test_jerk_of_a_cubic():
    T, fps = 40, 30
    t = np.arange(T) / fps
    coef = np.array([0.5, -1.0, 2.0])  # x = a t³ per axis → d³x/dt³ = 6 a
    j = np.zeros((T, S.N_JOINTS, 3))
    j[:] = (coef[None, :] * t[:, None] ** 3)[:, None, :]
    assert M.jerk(j, fps) == pytest.approx(6 * np.linalg.norm(coef), rel=1e-6)
    # a quadratic has no jerk
    j2 = np.zeros_like(j)
    j2[..., 2] = (t**2)[:, None]
    assert M.jerk(j2, fps) == pytest.approx(0.0, abs=1e-6)
    assert np.isnan(M.jerk(j[:3], fps))


# ------------------------------------------------------------------ bowing attacks


def test_bow_changes_found_at_the_turning_frames():
    j = elbow_track([10, 25, 40], 60)
    np.testing.assert_array_equal(M.bow_changes(j), [10, 25, 40])
    # a pause (zero velocity) inside one stroke direction is no change; a pause before a reversal is one
    x = np.concatenate([np.arange(10), np.full(5, 9.0), np.arange(10, 20), np.arange(18, 8, -1)]) * 1e-3
    jj = np.zeros((len(x), S.N_JOINTS, 3))
    jj[:, M.ATTACK_JOINT, 0] = x
    np.testing.assert_array_equal(M.bow_changes(jj), [24])
    assert M.bow_changes(np.zeros((20, S.N_JOINTS, 3))).size == 0


def test_attack_f1_with_shifted_changes():
    T = 100
    true = elbow_track([10, 30, 50, 70], T)
    inside = elbow_track([12, 28, 53, 70], T)  # every change within ±3 frames
    assert M.attack_f1(inside, true)["attack_F1"] == pytest.approx(1.0)
    outside = elbow_track([14, 34, 54, 74], T)  # every change 4 frames late
    assert M.attack_f1(outside, true)["attack_F1"] == 0.0
    extra = elbow_track([10, 30, 40, 50, 70], T)  # one invented change
    r = M.attack_f1(extra, true)
    assert r["attack_precision"] == pytest.approx(4 / 5) and r["attack_recall"] == pytest.approx(1.0)
    assert r["attack_F1"] == pytest.approx(2 * 0.8 / 1.8)
    half = elbow_track([11, 51], T)
    r = M.attack_f1(half, true)
    assert r["attack_precision"] == 1.0 and r["attack_recall"] == 0.5


def test_matching_is_one_to_one():
    # two predictions near one true event: only one hit; the maximum matching finds 2 for the chain case
    assert M.match_events(np.array([10, 11]), np.array([10])) == 1
    assert M.match_events(np.array([10, 13]), np.array([12, 16])) == 2  # greedy nearest would find 1
    assert M.match_events(np.array([], dtype=int), np.array([3])) == 0


# ------------------------------------------------------------------ label accuracy


def test_frame_accuracy_per_head():
    true = np.tile(np.array([1, 2, 3, 4], np.int8), (10, 1))
    pred = true.copy()
    pred[:3, 0] = 0  # bow wrong on 3 of 10 frames
    pred[:, 3] = 12  # position always wrong
    acc = M.frame_accuracy(pred, true)
    assert acc == {"bow": pytest.approx(0.7), "string": 1.0, "finger": 1.0, "position": 0.0}
    with pytest.raises(L.LabelError):
        M.frame_accuracy(np.full((10, 4), 9), true)


def test_note_accuracy_by_majority_vote():
    fps = 10
    T = 40
    notes = notes_table([
        (0.0, 1.0, 69, L.A, 0, 0, L.DOWN, 0),  # frames 0..8 (frame t sounds at (t + 1) / fps)
        (1.0, 2.0, 62, L.D, 0, 0, -1, 0),  # frames 9..18, pizzicato: no bow vote
        (2.0, 3.0, 76, L.E, 0, 0, L.UP, 5),  # chord 5, highest note: counts
        (2.0, 3.0, 69, L.A, 0, 0, L.UP, 5),  # chord 5, lower note: left out
        (3.01, 3.05, 71, L.A, 0, 2, L.UP, 0),  # no frame ends inside it: left out
    ])
    t0, t1 = M.note_frames(notes, T, fps)
    np.testing.assert_array_equal(t0[:3], [0, 9, 19])
    np.testing.assert_array_equal(t1[:3], [9, 19, 29])
    pred = np.tile(L.NONE_ROW, (T, 1))
    pred[0:5, 1], pred[5:9, 1] = L.A, L.D  # note 1: 5 A vs 4 D → A, right
    pred[0:9, 0] = L.DOWN
    pred[9:14, 1], pred[14:19, 1] = L.D, L.G  # note 2: 5 D vs 5 G, tie → lower code D, right
    pred[19:29, 1] = L.A  # chord: A voted, the highest note is on E → wrong
    pred[19:29, 0] = L.UP
    pred[0:29, 2], pred[0:29, 3] = 0, 0
    out = M.note_accuracy(pred, notes, fps)
    assert out["n"] == {"bow": 2, "string": 3, "finger": 3, "position": 3}
    assert out["acc"]["string"] == pytest.approx(2 / 3)
    assert out["acc"]["bow"] == 1.0 and out["acc"]["finger"] == 1.0
    with pytest.raises(M.MetricError, match="notes table"):
        M.note_accuracy(pred, notes[:, :5], fps)


def test_average_nests_and_skips_nan():
    recs = [{"L1": 2.0, "acc": {"bow": 0.5, "string": float("nan")}, "name": "a"},
            {"L1": 4.0, "acc": {"bow": 1.0, "string": 0.8}, "extra": 1}]
    avg = M.average(recs)
    assert avg == {"L1": 3.0, "acc": {"bow": 0.75, "string": 0.8}, "extra": 1.0}
