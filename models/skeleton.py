"""The 75-joint skeleton (DESIGN.md §5), numpy only.

Index layout follows the authors' data; names and parents are ours and live
only in :data:`JOINTS`. Native frame: metres, right-handed, z up, x to the
performer's right, y forward (towards the audience), origin on the floor
between the feet.
"""

from __future__ import annotations

import numpy as np

SKELETON_ID = "syncviolinist-75-v1"

_FINGERS = (("thumb", ("cmc", "mcp", "ip", "tip")),
            ("index", ("carpal", "mcp", "pip", "dip", "tip")),
            ("middle", ("carpal", "mcp", "pip", "dip", "tip")),
            ("ring", ("carpal", "mcp", "pip", "dip", "tip")),
            ("pinky", ("mcp", "pip", "dip", "tip")))  # chains of 4, 5, 5, 5, 4


def _table() -> list[tuple[str, str | None]]:
    t: list[tuple[str, str | None]] = [
        ("pelvis", None), ("spine_lower", "pelvis"), ("spine_middle", "spine_lower"),
        ("spine_upper", "spine_middle"), ("chest", "spine_upper"), ("neck_base", "chest"),
        ("neck", "neck_base"), ("head", "neck"), ("head_top", "head"),
    ]
    for side in ("r", "l"):
        t += [(f"{side}_collar", "chest"), (f"{side}_shoulder", f"{side}_collar"),
              (f"{side}_elbow", f"{side}_shoulder"), (f"{side}_wrist", f"{side}_elbow")]
        for finger, parts in _FINGERS:
            parent = f"{side}_wrist"
            for p in parts:
                t.append((f"{side}_{finger}_{p}", parent))
                parent = f"{side}_{finger}_{p}"
    for side in ("r", "l"):
        t += [(f"{side}_hip", "pelvis"), (f"{side}_knee", f"{side}_hip"),
              (f"{side}_ankle", f"{side}_knee"), (f"{side}_heel", f"{side}_ankle"),
              (f"{side}_ball", f"{side}_ankle"), (f"{side}_toe", f"{side}_ball")]
    return t


JOINTS: tuple[tuple[str, str | None], ...] = tuple(_table())
NAMES: tuple[str, ...] = tuple(n for n, _ in JOINTS)
N_JOINTS = len(NAMES)
INDEX = {n: i for i, n in enumerate(NAMES)}
PARENTS = np.array([-1 if p is None else INDEX[p] for _, p in JOINTS], dtype=np.int64)
BONES = tuple((int(PARENTS[j]), j) for j in range(N_JOINTS) if PARENTS[j] >= 0)

assert N_JOINTS == 75
assert [INDEX[n] for n in ("r_collar", "r_shoulder", "r_elbow", "r_wrist")] == [9, 10, 11, 12]
assert [INDEX[n] for n in ("l_collar", "l_shoulder", "l_elbow", "l_wrist")] == [36, 37, 38, 39]
assert INDEX["r_hip"] == 63 and INDEX["l_hip"] == 69

RIGHT_TIPS = tuple(INDEX[f"r_{f}_tip"] for f, _ in _FINGERS)  # 16, 21, 26, 31, 35
LEFT_TIPS = tuple(INDEX[f"l_{f}_tip"] for f, _ in _FINGERS)  # 43, 48, 53, 58, 62
assert RIGHT_TIPS == (16, 21, 26, 31, 35) and LEFT_TIPS == (43, 48, 53, 58, 62)

# motion-network branches (authors' code); a later group wins an overlap, and
# the arm/hand branches predict positions relative to their root joint.
BRANCH_GROUPS: dict[str, tuple[int, ...]] = {
    "others": tuple(range(0, 11)) + (36, 37) + tuple(range(63, 75)),
    "left_arm": (37, 38, 39),
    "left_hand": tuple(range(39, 63)),
    "right_arm_hand": tuple(range(10, 36)),
}
BRANCH_ROOTS = {"others": None, "left_arm": 37, "left_hand": 39, "right_arm_hand": 10}


def branch_assignment() -> dict[str, tuple[int, ...]]:
    """Each joint in exactly one branch: the last listed group that names it wins."""
    owner = {}
    for name, idx in BRANCH_GROUPS.items():
        for j in idx:
            owner[j] = name
    return {name: tuple(sorted(j for j, o in owner.items() if o == name)) for name in BRANCH_GROUPS}


# metric joint sets (DESIGN.md §11)
METRIC_SETS = {"RA": (11, 12), "LA": (38, 39), "LF": LEFT_TIPS}

# coordinate presets for output (DESIGN.md §9)
COORD_PRESETS = ("zup", "unity", "unreal")


# each preset's axis map: the native axes it takes, in order; its unit (× metres); the map's determinant (−1:
# left-handed, a reflection). Every map here is its own inverse, up to the unit.
_AXIS_MAPS = {"zup": ([0, 1, 2], 1.0, 1.0), "unity": ([0, 2, 1], 1.0, -1.0),
              "unreal": ([1, 0, 2], 100.0, -1.0)}


def axis_map(preset: str) -> tuple[list[int], float, float]:
    """``preset``'s axes (a permutation of the native x, y, z), unit scale and the permutation's determinant
    (:func:`convert_coords`, :func:`convert_rotation`)."""
    if preset not in _AXIS_MAPS:
        raise ValueError(f"unknown coordinate preset {preset!r}; expected one of {COORD_PRESETS}")
    return _AXIS_MAPS[preset]


def convert_coords(joints: np.ndarray, preset: str) -> np.ndarray:
    """Native (..., 3) metres → ``preset``.

    zup: unchanged. unity: left-handed, y up, z forward, metres → (x, z, y).
    unreal: left-handed, z up, x forward, centimetres → 100 · (y, x, z).
    """
    j = np.asarray(joints)
    if j.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) coordinates, got shape {j.shape}")
    axes, unit, _ = axis_map(preset)
    if preset == "zup":
        return j
    return j[..., axes] if unit == 1.0 else unit * j[..., axes]


def native_coords(joints: np.ndarray, preset: str) -> np.ndarray:
    """The inverse of :func:`convert_coords`: ``preset`` (..., 3) → native metres."""
    j = np.asarray(joints)
    axes, unit, _ = axis_map(preset)
    if preset == "zup":
        return j
    return j[..., axes] if unit == 1.0 else j[..., axes] / unit


def convert_rotation(quaternions: np.ndarray, preset: str) -> np.ndarray:
    """Native (..., 4) unit quaternions (x, y, z, w) → the same rotations written in ``preset``'s axes.

    A preset's point is p' = s·M p (:func:`convert_coords`; M a permutation of the axes, s the unit's scale,
    which a rotation does not see), so a rotation R of the native frame is M R Mᵀ there. For a reflection
    (det M = −1: ``unity``, ``unreal``) that turns the axis with M and reverses the angle's sense, so the
    quaternion's vector part becomes −M (x, y, z) and w stays: unity (x, y, z, w) → (−x, −z, −y, w),
    unreal → (−y, −x, −z, w). The quaternion then rotates the preset's vectors by the usual formula (the
    one Unity's ``Quaternion * Vector3`` and Unreal's ``FQuat::RotateVector`` use on their own axes)."""
    q = np.asarray(quaternions)
    if q.shape[-1] != 4:
        raise ValueError(f"expected (..., 4) quaternions (x, y, z, w), got shape {q.shape}")
    axes, _, det = axis_map(preset)
    if preset == "zup":
        return q
    out = np.empty_like(q)
    out[..., :3] = det * q[..., axes]
    out[..., 3] = q[..., 3]
    return out


def native_rotation(quaternions: np.ndarray, preset: str) -> np.ndarray:
    """The inverse of :func:`convert_rotation`: ``preset`` (..., 4) quaternions → native ones (each of the
    maps here is its own inverse)."""
    return convert_rotation(quaternions, preset)


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """(T, 75, 3) positions → (T, n_bones) lengths in the same unit, bones in :data:`BONES` order."""
    j = np.asarray(joints)
    par = np.array([b[0] for b in BONES])
    chi = np.array([b[1] for b in BONES])
    return np.linalg.norm(j[..., chi, :] - j[..., par, :], axis=-1)


# Body size. Audio says nothing about how tall the player is, so the motion
# networks learn one body: every take's joints are scaled about the floor
# origin to a REFERENCE_HEIGHT_M player (offline_train.training.data), and the engine
# scales the output to the avatar's height. The height of a skeleton is read
# off its bones: the sum of the 74 bone lengths is 3.94–4.00 × body height for
# the five virtual performers (1.55–1.90 m), whose mean ratio is the constant.
REFERENCE_HEIGHT_M = 1.70
BONE_TOTAL_PER_HEIGHT = 3.96


def body_height(joints: np.ndarray) -> float:
    """Estimated body height (m) of a (T, 75, 3) or (75, 3) skeleton in metres, from its bone lengths."""
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim == 2:
        j = j[None]
    if j.ndim != 3 or j.shape[1:] != (N_JOINTS, 3) or not len(j):
        raise ValueError(f"expected joints (T, {N_JOINTS}, 3), got {j.shape}")
    total = float(np.median(bone_lengths(j[:: max(1, len(j) // 64)]).sum(-1)))
    if not np.isfinite(total) or total <= 0:
        raise ValueError("joints have no finite positive bone lengths; cannot estimate body height")
    return total / BONE_TOTAL_PER_HEIGHT
