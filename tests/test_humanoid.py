"""Retargeting (models.humanoid): the joints → humanoid bone rotations → the joints again, over the shipped
model's output on the demo and over the test split of built datasets."""

from pathlib import Path

import numpy as np
import pytest

from models import humanoid as H
from models import skeleton as S


def _test_split(out: Path) -> list[np.ndarray]:
    files = sorted((out / "test").glob("*.npz"))
    assert files
    takes = []
    for f in files:
        with np.load(f) as z:
            takes.append(z["joints"].astype(np.float64))
    return takes


@pytest.fixture(scope="session")
def fixture_split(built_fixture) -> list[np.ndarray]:
    """The test split of the dataset built from the hand-written YTVF pieces (tests/fixtures/ytvf)."""
    return _test_split(built_fixture)


@pytest.fixture(scope="session")
def ytvf_split(built) -> list[np.ndarray]:
    """The test split of the dataset built from three real YTVF pieces (skipped without the data)."""
    return _test_split(built)


@pytest.fixture(params=["demo", "fixture_split", "ytvf_split"])
def takes(request) -> list[np.ndarray]:
    """Each source of joints in turn: the demo's prediction, the fixture pieces' test split, the real
    YTVF pieces' test split."""
    if request.param == "demo":
        return [request.getfixturevalue("demo_joints")]
    return request.getfixturevalue(request.param)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Degrees between unit vectors."""
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


# ---------------------------------------------------------------- unit checks
def test_the_table_covers_every_humanoid_bone_once():
    assert H.N_BONES == 52 and len(set(H.BONE_NAMES)) == 52
    fingers = [b for b in H.BONE_NAMES if any(f in b for f in ("Thumb", "Index", "Middle", "Ring", "Little"))]
    assert len(fingers) == 30
    for name in ("Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftShoulder", "RightUpperArm",
                 "LeftLowerArm", "RightHand", "LeftUpperLeg", "RightLowerLeg", "LeftFoot", "RightToes"):
        assert name in H.BONE_INDEX
    assert H.UNITY_ENUM["UpperChest"] == 54 and H.UNITY_ENUM["LeftThumbProximal"] == 24
    assert H.UNITY_ENUM["RightLittleDistal"] == 53
    # every joint but the pelvis hangs off exactly one bone; bone tails are their own bone's
    assert H.CARRIER[0] == -1 and (H.CARRIER[1:] >= 0).all()
    assert all(H.BONE_PARENTS[b] < b for b in range(H.N_BONES))


def test_rest_pose_is_the_identity_and_gives_back_the_rest_skeleton():
    rest = H.rest_skeleton()
    pose = H.retarget(rest.positions)
    np.testing.assert_allclose(np.abs(pose.rotations[..., 3]), 1.0, atol=1e-9)
    np.testing.assert_allclose(pose.root[0], rest.positions[0])
    np.testing.assert_allclose(pose.offsets[0], rest.offsets, atol=1e-12)
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (1, H.N_BONES, 1))
    np.testing.assert_allclose(H.forward_kinematics(identity, rest.offsets, rest.positions[0])[0],
                               rest.positions, atol=1e-12)


def test_rest_skeleton_is_a_t_pose_of_the_given_size():
    rest = H.rest_skeleton(height=1.70)
    P = rest.positions
    assert rest.height_m == pytest.approx(1.70, abs=1e-3)
    assert P[:, 2].min() == pytest.approx(0.0) and np.allclose(P[0, :2], 0.0)
    # arms out along ±x at one height, hands level with the shoulders, palms down
    for s, sgn in (("r", 1.0), ("l", -1.0)):
        arm = P[[S.INDEX[f"{s}_{n}"] for n in ("shoulder", "elbow", "wrist", "middle_mcp", "middle_tip")]]
        assert np.allclose(arm[:, 1:], arm[0, 1:], atol=1e-9) and np.all(np.diff(sgn * arm[:, 0]) > 0)
        assert P[S.INDEX[f"{s}_knee"], 2] < P[S.INDEX[f"{s}_hip"], 2]
        assert P[S.INDEX[f"{s}_toe"], 1] > P[S.INDEX[f"{s}_heel"], 1]
    assert P[S.INDEX["head_top"], 2] > P[S.INDEX["neck"], 2] > P[S.INDEX["chest"], 2] > P[0, 2]
    tall, small = H.rest_skeleton(height=1.95), H.rest_skeleton(height=1.50)
    np.testing.assert_allclose(tall.lengths / small.lengths, 1.95 / 1.50)
    assert tall.height_m == pytest.approx(1.95, abs=1e-3)
    with pytest.raises(ValueError):
        H.rest_skeleton(height=-1.0)
    with pytest.raises(ValueError):
        H.rest_skeleton(np.ones(3))


def test_quaternions_are_unit_and_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    R = H.quat_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    back = H.quat_from_matrix(R)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-12)  # the same rotation (± q)
    assert (back[:, 3] >= 0).all()
    # over a take: every bone's rotation is a unit quaternion, signs continuous frame to frame
    pose = H.retarget(H.rest_skeleton().positions[None] + rng.normal(scale=0.002, size=(20, 75, 3)))
    np.testing.assert_allclose(np.linalg.norm(pose.rotations, axis=-1), 1.0, atol=1e-12)
    assert (np.sum(pose.rotations[1:] * pose.rotations[:-1], -1) >= 0).all()


def test_a_known_rotation():
    """The rest skeleton turned a quarter about z (the body faces the performer's left): the Hips turn by
    that quarter and nothing else turns locally; a right elbow bent 90° forward turns the lower arm by a
    quarter about +z."""
    rest = H.rest_skeleton()
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose = H.retarget(rest.positions @ quarter.T)
    s = np.sin(np.pi / 4)
    np.testing.assert_allclose(pose.rotations[0, H.BONE_INDEX["Hips"]], [0.0, 0.0, s, s], atol=1e-9)
    others = np.delete(pose.rotations[0], H.BONE_INDEX["Hips"], axis=0)
    np.testing.assert_allclose(np.abs(others[:, 3]), 1.0, atol=1e-9)
    # bend the right elbow: everything from the wrist on turns 90° about +z around the elbow
    P = rest.positions.copy()
    elbow = P[S.INDEX["r_elbow"]]
    below = [j for j in range(S.N_JOINTS) if _descends(j, S.INDEX["r_elbow"]) and j != S.INDEX["r_elbow"]]
    P[below] = (P[below] - elbow) @ quarter.T + elbow
    pose = H.retarget(P)
    np.testing.assert_allclose(pose.rotations[0, H.BONE_INDEX["RightLowerArm"]], [0.0, 0.0, s, s], atol=1e-9)
    np.testing.assert_allclose(abs(pose.rotations[0, H.BONE_INDEX["RightUpperArm"], 3]), 1.0, atol=1e-9)
    np.testing.assert_allclose(abs(pose.rotations[0, H.BONE_INDEX["RightHand"], 3]), 1.0, atol=1e-9)
    np.testing.assert_allclose(H.forward_kinematics(pose.rotations, rest.offsets, pose.root)[0], P, atol=1e-9)


def _descends(j: int, ancestor: int) -> bool:
    while j >= 0:
        if j == ancestor:
            return True
        j = int(S.PARENTS[j])
    return False


def test_twist_is_kept():
    """A forearm turned about its own axis (the hand and fingers roll with it) is a roll of the lower arm,
    not lost: the lower arm's rotation is the turn about the arm's axis."""
    rest = H.rest_skeleton()
    P = rest.positions.copy()
    wrist = P[S.INDEX["r_wrist"]]
    a = np.deg2rad(70.0)
    roll = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    below = [j for j in range(S.N_JOINTS) if _descends(j, S.INDEX["r_wrist"]) and j != S.INDEX["r_wrist"]]
    P[below] = (P[below] - wrist) @ roll.T + wrist
    pose = H.retarget(P)
    q = pose.rotations[0, H.BONE_INDEX["RightLowerArm"]]
    np.testing.assert_allclose(q, [np.sin(a / 2), 0.0, 0.0, np.cos(a / 2)], atol=1e-9)
    np.testing.assert_allclose(abs(pose.rotations[0, H.BONE_INDEX["RightHand"], 3]), 1.0, atol=1e-9)


def test_degenerate_input_gives_finite_rotations():
    pose = H.retarget(np.zeros((2, S.N_JOINTS, 3)))
    assert np.isfinite(pose.rotations).all() and np.isfinite(pose.offsets).all()
    with pytest.raises(ValueError):
        H.retarget(np.zeros((3, 74, 3)))


# ---------------------------------------------------------------- over real joints
def test_forward_kinematics_gives_back_every_joint(takes):
    """FK of the rotations with the take's own bone lengths (its local offsets) gives back all 75 joints
    within 5 mm; with the rest skeleton of its median lengths the bones still point the same way."""
    for joints in takes:
        pose = H.retarget(joints)
        back = H.forward_kinematics(pose.rotations, pose.offsets, pose.root)
        assert np.linalg.norm(back - joints, axis=-1).max() < 0.005
        # a single frame at a time gives the same (the engine's use)
        one = H.retarget(joints[len(joints) // 2])
        np.testing.assert_allclose(one.offsets[0], pose.offsets[len(joints) // 2], atol=1e-12)


def test_the_compiled_kernel_is_the_numpy_computation(takes):
    for joints in takes:
        fast, ref = H.retarget(joints), H._retarget_numpy(joints)
        np.testing.assert_allclose(fast.rotations, ref.rotations, atol=1e-9)
        np.testing.assert_allclose(fast.offsets, ref.offsets, atol=1e-12)
        np.testing.assert_allclose(H.global_rotations_from_joints(joints), H._globals(joints)[:, 1:],
                                   atol=1e-9)


def test_other_proportions_point_every_bone_the_same_way(takes):
    """The rotations alone on a 1.50 m and a 1.95 m rest skeleton: every humanoid bone within 2° of the
    joints' bone, and every one of the 74 skeleton bones whose offset is a bone's own (not a carried
    metacarpal or heel) too."""
    for joints in takes:
        pose = H.retarget(joints)
        want = H.bone_directions(joints)
        for height in (1.50, 1.95):
            rest = H.rest_skeleton(height=height)
            fk = H.forward_kinematics(pose.rotations, rest.offsets, pose.root * height / 1.7)
            got = H.bone_directions(fk)
            assert _angle(got, want).max() < 2.0, (height, H.BONE_NAMES[_angle(got, want).max(0).argmax()])
            assert S.body_height(fk) == pytest.approx(height, rel=1e-3)


def _jumps(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pair of consecutive frames and bone (T-1, 52), in degrees: the local rotation's turn, the global
    rotation's turn, and the bone direction's own turn."""
    pose = H.retarget(joints)
    local = np.degrees(H.quat_angle(pose.rotations[1:], pose.rotations[:-1]))
    g = H.quat_from_matrix(pose.global_matrices())
    glob = np.degrees(H.quat_angle(g[1:], g[:-1]))
    d = H.bone_directions(joints)
    return local, glob, _angle(d[1:], d[:-1])


def test_no_flips_on_the_demo(demo_joints):
    """The model's (smoothed) joints: no bone's rotation, local or global, turns by more than 30° between
    consecutive frames anywhere."""
    local, glob, _ = _jumps(demo_joints)
    assert local.max() < 30.0, H.BONE_NAMES[local.max(0).argmax()]
    assert glob.max() < 30.0, H.BONE_NAMES[glob.max(0).argmax()]


@pytest.mark.parametrize("split", ["fixture_split", "ytvf_split"])
def test_no_flips_over_the_test_split(split, request):
    """Over every pair of frames where no bone's direction turns by more than 15° (more than 96% of them), no
    bone's rotation, local or global, turns by more than 30° (a flip turns a bone's roll half round while its
    joints barely move). And the test splits' own joints move at a human pace: on the fixture pieces no
    rotation turns by more than 30° between frames anywhere; over the three real YTVF pieces, fewer than
    one frame in 10 000 does (2 of 35 831, at most 34.7°: a pinky stretched to its reach, where its middle
    joint turns fast), where the violinist before this round's finger speed limits jumped by up to 177°."""
    frames = over = 0
    for joints in request.getfixturevalue(split):
        local, glob, dirs = _jumps(joints)
        calm = dirs.max(1) < 15.0
        assert calm.mean() > 0.96
        assert local[calm].max() < 30.0, H.BONE_NAMES[local[calm].max(0).argmax()]
        assert glob[calm].max() < 30.0, H.BONE_NAMES[glob[calm].max(0).argmax()]
        turn = np.maximum(local, glob).max(1)
        assert turn.max() < 45.0, H.BONE_NAMES[np.maximum(local, glob).max(0).argmax()]
        frames, over = frames + len(turn), over + int((turn > 30.0).sum())
    assert over <= (0 if split == "fixture_split" else frames // 10_000), (over, frames)
