"""Retargeting: the 75 joints → a humanoid pose (Unity ``HumanBodyBones``), and back by forward kinematics.

numpy and numba (one compiled kernel per frame, as :mod:`models.features` has; the numpy version, vectorised
over frames, is kept as its reference); shared by every output that drives an avatar (BVH, VMC).

Pose: the root (hips) position and the LOCAL rotation of each of the 52 humanoid bones in
:data:`BONE_NAMES`, relative to a T-pose rest skeleton, as unit quaternions ``(x, y, z, w)`` (scalar last,
as Unity, VMC and scipy write them), in the native frame (metres, right-handed, z up, x to the performer's
right, y forward; :mod:`models.skeleton`).

Rest pose (T-pose): every bone's rest orientation is the identity, so a bone's global rotation maps rest
directions to the pose's. Spine, neck and head point up (+z); shoulders, arms, hands and fingers point
straight out along ±x (the right side +x), palms down (the back of the hand +z), the thumbs forward and out
at 45° in the horizontal plane, ``(±1, 1, 0)/√2``; legs point down (−z), the foot from the ankle to the ball
forward and 17° down (the reference skeleton's foot), the toes forward (+y). :func:`rest_skeleton` builds
it for any bone lengths or height (the reference proportions scaled).

Mapping of our joints (head → tail of each bone; the parent bone is the one above it in the list,
Shoulders and Neck on UpperChest, UpperLegs on Hips, fingers on their Hand):

==============================  ======================================  ================================
bone                            joints (head → tail)                    roll (twist) from
==============================  ======================================  ================================
Hips                            pelvis → spine_lower                    the hip line l_hip → r_hip (+x)
Spine                           spine_lower → spine_middle              ⅔ hip line + ⅓ collar line
Chest                           spine_middle → spine_upper              ⅓ hip line + ⅔ collar line
UpperChest                      chest → neck_base                       the collar line l → r_collar
Neck                            neck_base → neck                        least rotation from UpperChest
Head                            head → head_top                         least rotation from Neck
Left/RightShoulder              collar → shoulder (the clavicle)        least rotation from UpperChest
Left/RightUpperArm              shoulder → elbow                        the elbow's bend (the forearm,
                                                                        +y at rest); a straight arm keeps
                                                                        the Shoulder's roll
Left/RightLowerArm              elbow → wrist                           the knuckle line pinky_mcp →
                                                                        index_mcp (+y at rest)
Left/RightHand                  wrist → middle_mcp                      the knuckle line (palm plane)
…ThumbProximal                  thumb_cmc → thumb_mcp                   the back of the hand (+z at rest)
…ThumbIntermediate, Distal      thumb mcp → ip, ip → tip                least rotation from the previous
…Index/Middle/Ring/Little       mcp → pip, pip → dip, dip → tip         the finger's own bend plane, and
Proximal/Intermediate/Distal    (Little = our pinky)                    the hand's (knuckle line, back of
                                                                        the hand) where it is straight
Left/RightUpperLeg              hip → knee                              the knee's bend and the foot
Left/RightLowerLeg              knee → ankle                            the foot (ankle → ball, +y)
Left/RightFoot                  ankle → ball                            the heel (the foot's own plane)
Left/RightToes                  ball → toe                              the heel
==============================  ======================================  ================================

Joints that do not end a bone starting at their parent joint hang off a bone with an offset in that bone's
frame (:data:`CARRIER`): r_hip, l_hip on Hips; chest (above spine_upper) on Chest; the collars on UpperChest;
head (the skull base, above neck) on Neck; the metacarpal bases (``thumb_cmc``, the ``carpal`` joints,
Unity has no bone for them), the knuckles (``mcp``) and pinky_mcp on Hand; the heel on Foot. The neck, head
and clavicle twists are not in the 75 joints (their points are nearly in line): those bones take the least
rotation from their parent, so the head faces where the upper chest faces.

Local offsets: :func:`retarget` also gives every joint's offset from its parent joint in the local frame of
the bone that carries it (the frame's rest axes turned by the bone's global rotation), per frame: with them
:func:`forward_kinematics` gives back the joints exactly (the model's bone lengths wobble frame to frame, by
up to 27 mm over the demo; VMC sends such local positions). With a rest skeleton's fixed offsets it poses a
body of those proportions: every bone points the way the joints' bone points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from . import skeleton as S

_SIDES = (("Left", "l", -1.0), ("Right", "r", 1.0))
_DIGITS = (("Thumb", "thumb", ("cmc", "mcp", "ip", "tip")), ("Index", "index", ("mcp", "pip", "dip", "tip")),
           ("Middle", "middle", ("mcp", "pip", "dip", "tip")), ("Ring", "ring", ("mcp", "pip", "dip", "tip")),
           ("Little", "pinky", ("mcp", "pip", "dip", "tip")))
_PHALANGES = ("Proximal", "Intermediate", "Distal")
_FOOT_DIR = np.array([0.0, 0.100, -0.030]) / np.linalg.norm([0.0, 0.100, -0.030])
_R2 = 1.0 / np.sqrt(2.0)

# Unity's HumanBodyBones enum values (for receivers that address bones by number)
UNITY_ENUM = {
    "Hips": 0, "LeftUpperLeg": 1, "RightUpperLeg": 2, "LeftLowerLeg": 3, "RightLowerLeg": 4, "LeftFoot": 5,
    "RightFoot": 6, "Spine": 7, "Chest": 8, "Neck": 9, "Head": 10, "LeftShoulder": 11, "RightShoulder": 12,
    "LeftUpperArm": 13, "RightUpperArm": 14, "LeftLowerArm": 15, "RightLowerArm": 16, "LeftHand": 17,
    "RightHand": 18, "LeftToes": 19, "RightToes": 20, "UpperChest": 54,
}
for _s, _base in (("Left", 24), ("Right", 39)):
    for _d, (_digit, _finger, _parts) in enumerate(_DIGITS):
        for _p, _ph in enumerate(_PHALANGES):
            UNITY_ENUM[f"{_s}{_digit}{_ph}"] = _base + 3 * _d + _p


def _table() -> list[tuple]:
    """(name, head joint, tail joint, parent bone, rest direction, roll): roll is ``None`` (least rotation
    from the parent) or (terms, rest roll vector s). Each term (vector, weight, kind) adds a vector of the
    pose, made unit, that stands for s (kind 0) or for rest direction × s (kind 1, turned a quarter about the
    bone into s's place): ("d", a, b) is joint a − joint b, ("dorsal", side) the back of that hand,
    ("parent",) s turned by the parent bone (its roll kept where the others vanish)."""
    z, x, y = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    hip, collar = ("d", "r_hip", "l_hip"), ("d", "r_collar", "l_collar")
    t: list[tuple] = [
        ("Hips", "pelvis", "spine_lower", None, z, (((hip, 1.0, 0),), x)),
        ("Spine", "spine_lower", "spine_middle", "Hips", z, (((hip, 2 / 3, 0), (collar, 1 / 3, 0)), x)),
        ("Chest", "spine_middle", "spine_upper", "Spine", z, (((hip, 1 / 3, 0), (collar, 2 / 3, 0)), x)),
        ("UpperChest", "chest", "neck_base", "Chest", z, (((collar, 1.0, 0),), x)),
        ("Neck", "neck_base", "neck", "UpperChest", z, None),
        ("Head", "head", "head_top", "Neck", z, None),
    ]
    for side, s, sgn in _SIDES:
        out = (sgn, 0.0, 0.0)
        knuckles = ("d", f"{s}_index_mcp", f"{s}_pinky_mcp")
        axis = ("d", f"{s}_middle_mcp", f"{s}_wrist")
        dorsal = ("dorsal", s)
        t += [
            (f"{side}Shoulder", f"{s}_collar", f"{s}_shoulder", "UpperChest", out, None),
            (f"{side}UpperArm", f"{s}_shoulder", f"{s}_elbow", f"{side}Shoulder", out,
             (((("d", f"{s}_wrist", f"{s}_elbow"), 1.0, 0), (("parent",), 0.15, 0)), y)),
            (f"{side}LowerArm", f"{s}_elbow", f"{s}_wrist", f"{side}UpperArm", out,
             (((knuckles, 1.0, 0),), y)),
            (f"{side}Hand", f"{s}_wrist", f"{s}_middle_mcp", f"{side}LowerArm", out,
             (((knuckles, 1.0, 0),), y)),
        ]
        # fingers: the finger's own bend (its plane's normal, _finger_planes), and the hand's plane: the
        # knuckle line (s) and the back of the hand (rest direction × s: +z on the right, −z on the left),
        # so that neither a straight finger, nor one bent right over, nor one spread along the knuckles
        # loses its roll
        finger_roll = (((knuckles, 1.0, 0), (dorsal, 0.5 * sgn, 1)), y)
        # the thumb's metacarpal: the back of the hand (s), and the palm's line from the thumb towards the
        # little finger's side (rest direction × s, sgn · (axis − knuckle line) / √2)
        thumb_roll = (((dorsal, 1.0, 0), (axis, 0.5 * sgn * _R2, 1), (knuckles, -0.5 * sgn * _R2, 1)), z)
        for digit, finger, parts in _DIGITS:
            parent = f"{side}Hand"
            thumb = digit == "Thumb"
            rest = (sgn * _R2, _R2, 0.0) if thumb else out
            for ph, (a, b) in zip(_PHALANGES, zip(parts[:-1], parts[1:], strict=True), strict=True):
                # past its metacarpal the thumb bends without turning about the bone: least rotation
                roll = (thumb_roll if ph == "Proximal" else None) if thumb else finger_roll
                t.append((f"{side}{digit}{ph}", f"{s}_{finger}_{a}", f"{s}_{finger}_{b}", parent, rest, roll))
                parent = f"{side}{digit}{ph}"
    for side, s, _ in _SIDES:
        heel = ("d", f"{s}_heel", f"{s}_ankle")
        foot = ("d", f"{s}_ball", f"{s}_ankle")
        down = (0.0, 0.0, -1.0)
        t += [
            (f"{side}UpperLeg", f"{s}_hip", f"{s}_knee", "Hips", down,
             (((("d", f"{s}_knee", f"{s}_ankle"), 1.0, 0), (foot, 0.5, 0)), y)),
            (f"{side}LowerLeg", f"{s}_knee", f"{s}_ankle", f"{side}UpperLeg", down, (((foot, 1.0, 0),), y)),
            (f"{side}Foot", f"{s}_ankle", f"{s}_ball", f"{side}LowerLeg", tuple(_FOOT_DIR),
             (((heel, 1.0, 0),), down)),
            (f"{side}Toes", f"{s}_ball", f"{s}_toe", f"{side}Foot", y, (((heel, 1.0, 0),), down)),
        ]
    return t


_T = _table()
BONE_NAMES: tuple[str, ...] = tuple(b[0] for b in _T)
N_BONES = len(BONE_NAMES)
BONE_INDEX = {n: i for i, n in enumerate(BONE_NAMES)}
BONE_PARENTS = np.array([-1 if b[3] is None else BONE_INDEX[b[3]] for b in _T], np.int64)
BONE_HEAD = np.array([S.INDEX[b[1]] for b in _T], np.int64)
BONE_TAIL = np.array([S.INDEX[b[2]] for b in _T], np.int64)
REST_DIR = np.array([b[4] for b in _T], np.float64)  # (B, 3) unit rest direction of each bone
assert N_BONES == 52 and all(BONE_PARENTS[b] < b for b in range(N_BONES))
assert set(BONE_NAMES) == set(UNITY_ENUM)


def _carriers() -> np.ndarray:
    """Each joint's carrying bone: the bone whose tail it is (its parent joint the bone's head), else the
    bone that carries its parent joint's offsets (module docstring); -1 for the pelvis."""
    explicit = {"r_hip": "Hips", "l_hip": "Hips", "chest": "Chest", "r_collar": "UpperChest",
                "l_collar": "UpperChest", "head": "Neck"}
    for _, s, _ in _SIDES:
        explicit[f"{s}_heel"] = f"{'Left' if s == 'l' else 'Right'}Foot"
        for finger in ("thumb_cmc", "index_carpal", "middle_carpal", "ring_carpal", "pinky_mcp",
                       "index_mcp", "middle_mcp", "ring_mcp"):
            explicit[f"{s}_{finger}"] = f"{'Left' if s == 'l' else 'Right'}Hand"
    out = np.full(S.N_JOINTS, -1, np.int64)
    for b, (_, head, tail, *_rest) in enumerate(_T):
        if S.PARENTS[S.INDEX[tail]] == S.INDEX[head]:
            out[S.INDEX[tail]] = b
    for name, bone in explicit.items():
        assert out[S.INDEX[name]] == -1, name
        out[S.INDEX[name]] = BONE_INDEX[bone]
    assert (out[1:] >= 0).all() and out[0] == -1
    return out


CARRIER = _carriers()  # (75,) bone index carrying each joint's offset from its parent (-1: the pelvis)


# ---------------------------------------------------------------- the roll references, as index arrays
def _roll_arrays():
    """The difference vectors (a − b) as index arrays; the (2, B, V) weights that sum the unit vectors
    (the differences, then the left and the right dorsal normals) into each bone's kind 0 and kind 1 roll
    references; the rest roll vectors (B, 3); which bones take the least rotation from the parent."""
    diffs: list[tuple[int, int]] = []
    for _, s, _ in _SIDES:  # per side the hand axis and the knuckle line first: the dorsal normals' makings
        diffs += [(S.INDEX[f"{s}_middle_mcp"], S.INDEX[f"{s}_wrist"]),
                  (S.INDEX[f"{s}_index_mcp"], S.INDEX[f"{s}_pinky_mcp"])]
    terms: list[tuple[int, object, float, int]] = []
    rest_roll = np.zeros((N_BONES, 3))
    swing = np.zeros(N_BONES, bool)
    parent_w = np.zeros(N_BONES)
    for b, entry in enumerate(_T):
        roll = entry[5]
        if roll is None:
            swing[b] = True
            rest_roll[b] = (1.0, 0.0, 0.0)  # unused
            continue
        for vec, weight, kind in roll[0]:
            if vec[0] == "d":
                pair = (S.INDEX[vec[1]], S.INDEX[vec[2]])
                if pair not in diffs:
                    diffs.append(pair)
                terms.append((b, pair, weight, kind))
            elif vec[0] == "parent":
                parent_w[b] = weight
            else:
                terms.append((b, vec[1], weight, kind))
        rest_roll[b] = roll[1]
    nd = len(diffs)
    W = np.zeros((2, N_BONES, nd + 2))
    for b, key, weight, kind in terms:
        k = diffs.index(key) if isinstance(key, tuple) else nd + (0 if key == "l" else 1)
        W[kind, b, k] += weight
    return np.array([p[0] for p in diffs]), np.array([p[1] for p in diffs]), W, rest_roll, swing, parent_w


_DA, _DB, _W, _REST_ROLL, _SWING, _PARENT_W = _roll_arrays()
_REF = ~_SWING
_REF_IDX = np.flatnonzero(_REF)
_W0, _W1 = _W[0][_REF_IDX], _W[1][_REF_IDX]


def _finger_planes():
    """For the eight fingers (not the thumbs): their three phalanx bones (8, 3), the sign that turns the
    bend normal into the knuckle line's rest direction (+y), and where their phalanges sit among the
    reference bones with the finger each belongs to."""
    bones, sgn = [], []
    for side, _, sg in _SIDES:
        for digit, _, _ in _DIGITS[1:]:
            bones.append([BONE_INDEX[f"{side}{digit}{ph}"] for ph in _PHALANGES])
            sgn.append(sg)
    bones_a = np.array(bones, np.int64)
    pos = {int(b): i for i, b in enumerate(_REF_IDX)}
    at = np.array([pos[int(b)] for b in bones_a.ravel()], np.int64)
    return bones_a, np.array(sgn)[:, None], at, np.repeat(np.arange(len(bones)), 3)


_FINGERS, _FINGER_SGN, _FINGER_AT, _FINGER_OF = _finger_planes()
_DORSAL_SGN = np.array([[-1.0], [1.0]])  # left, right
FINGER_PLANE_WEIGHT = 2.0  # a finger bent at two joints by 90° leans on its own plane 4:1 over the hand's
# the bones that need their parent's rotation, by depth among them (parents first): per level the swing
# bones, and the bones whose roll reference has a share of the parent's, with their place among _REF_IDX
_LEVELS: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
_level = {int(b): 0 for b in _REF_IDX if _PARENT_W[b] == 0}
for _b in range(N_BONES):
    if _b not in _level:
        _level[_b] = _level[int(BONE_PARENTS[_b])] + 1
for _lv in range(1, max(_level.values()) + 1):
    _at = [b for b in range(N_BONES) if _level[b] == _lv]
    _hy = [b for b in _at if not _SWING[b]]
    _LEVELS.append((np.array([b for b in _at if _SWING[b]], np.int64), np.array(_hy, np.int64),
                    np.array([int(np.flatnonzero(_REF_IDX == b)[0]) for b in _hy], np.int64)))


_I1, _I2 = np.array([1, 2, 0]), np.array([2, 0, 1])
# skew(v) = v @ _SKEW as 9 entries; a 3 × 3 rotation's 9 entries → the 4 × 4 quaternion candidates (below)
_SKEW = np.zeros((3, 9))
for _r, _c, _k, _v in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1)):
    _SKEW[_k, 3 * _r + _c] = _v


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (np.cross's work, without its overhead: this runs per frame)."""
    return a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]


_ONES3 = np.ones((3, 1))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 1) dot products over the last axis (3)."""
    return (a * b) @ _ONES3


def _frames(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3, 3) right-handed orthonormal frames with columns [a, s⊥a, a × s⊥a] (a unit)."""
    s = s - _dot(s, a) * a
    n = np.sqrt(_dot(s, s))
    bad = n[..., 0] < 1e-9
    if bad.any():  # the reference lies along the bone: any perpendicular, the same every time
        alt = np.where(np.abs(a[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
        alt = alt - _dot(alt, a) * a
        s = np.where(bad[..., None], alt, s)
        n = np.sqrt(_dot(s, s))
    s = s / n
    F = np.empty(a.shape + (3,))
    F[..., 0], F[..., 1], F[..., 2] = a, s, _cross(a, s)
    return F


_REST_FRAMES = _frames(REST_DIR, _REST_ROLL)  # (B, 3, 3)
_REST_FRAMES_T = np.swapaxes(_REST_FRAMES, -1, -2)


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.sqrt(_dot(v, v))
    if fallback is None:
        return v / np.maximum(n, 1e-12)
    return np.where(n > 1e-9, v / np.maximum(n, 1e-12), fallback)


def _min_rotation(u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the least rotation taking unit u onto unit d (a half turn about a perpendicular when
    they are opposite)."""
    v = _cross(u, d)
    c = _dot(u, d)[..., 0]
    opposite = c < -1.0 + 1e-9
    f = 1.0 / np.where(opposite, 1.0, 1.0 + c)
    # R = c I + [v]× + v vᵀ / (1 + c)
    R = (v @ _SKEW).reshape(v.shape[:-1] + (3, 3)) + v[..., :, None] * (v * f[..., None])[..., None, :]
    R += c[..., None, None] * np.eye(3)
    if opposite.any():
        p = _frames(u, np.broadcast_to(np.array([0.3, 0.5, 0.8]), u.shape))[..., 1]
        R = np.where(opposite[..., None, None], 2.0 * p[..., :, None] * p[..., None, :] - np.eye(3), R)
    return R


# ---------------------------------------------------------------- quaternions (x, y, z, w)
def _quat_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear maps: a rotation's 9 entries (and 1) → the 4 candidate rows 4·q·qᵢ (Shepperd), and a
    quaternion's outer product's 16 entries → the rotation's 9."""
    A = np.zeros((10, 16))  # [R00 … R22, 1] → rows (w-, x-, y-, z-based) of (x, y, z, w)
    r = {f"{i}{j}": 3 * i + j for i in range(3) for j in range(3)}
    one = 9
    rows = (  # (row, column, {entry: weight})
        (0, 0, {r["21"]: 1, r["12"]: -1}), (0, 1, {r["02"]: 1, r["20"]: -1}),
        (0, 2, {r["10"]: 1, r["01"]: -1}), (0, 3, {one: 1, r["00"]: 1, r["11"]: 1, r["22"]: 1}),
        (1, 0, {one: 1, r["00"]: 1, r["11"]: -1, r["22"]: -1}), (1, 1, {r["01"]: 1, r["10"]: 1}),
        (1, 2, {r["02"]: 1, r["20"]: 1}), (1, 3, {r["21"]: 1, r["12"]: -1}),
        (2, 0, {r["01"]: 1, r["10"]: 1}), (2, 1, {one: 1, r["00"]: -1, r["11"]: 1, r["22"]: -1}),
        (2, 2, {r["12"]: 1, r["21"]: 1}), (2, 3, {r["02"]: 1, r["20"]: -1}),
        (3, 0, {r["02"]: 1, r["20"]: 1}), (3, 1, {r["12"]: 1, r["21"]: 1}),
        (3, 2, {one: 1, r["00"]: -1, r["11"]: -1, r["22"]: 1}), (3, 3, {r["10"]: 1, r["01"]: -1}),
    )
    for row, col, terms in rows:
        for k, v in terms.items():
            A[k, 4 * row + col] += v
    Q = np.zeros((16, 9))  # q qᵀ entries (x, y, z, w)² → R, for a unit q
    X, Y, Z, W = 0, 1, 2, 3

    def qq(i: int, j: int) -> int:
        return 4 * i + j

    entries = {
        "00": {qq(W, W): 1, qq(X, X): 1, qq(Y, Y): -1, qq(Z, Z): -1},
        "01": {qq(X, Y): 2, qq(Z, W): -2}, "02": {qq(X, Z): 2, qq(Y, W): 2},
        "10": {qq(X, Y): 2, qq(Z, W): 2},
        "11": {qq(W, W): 1, qq(X, X): -1, qq(Y, Y): 1, qq(Z, Z): -1},
        "12": {qq(Y, Z): 2, qq(X, W): -2},
        "20": {qq(X, Z): 2, qq(Y, W): -2}, "21": {qq(Y, Z): 2, qq(X, W): 2},
        "22": {qq(W, W): 1, qq(X, X): -1, qq(Y, Y): -1, qq(Z, Z): 1},
    }
    for key, terms in entries.items():
        for k, v in terms.items():
            Q[k, r[key]] = v
    diag = np.array([3, 4, 9, 14])  # each row's own 4·qᵢ² entry: w, x, y, z
    return A, Q, diag


_QA, _QQ, _QDIAG = _quat_maps()


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 4) unit quaternions (x, y, z, w), w ≥ 0."""
    R = np.asarray(R, np.float64)
    shape = R.shape[:-2]
    flat = R.reshape(-1, 9)
    cand = (flat @ _QA[:9] + _QA[9]).reshape(-1, 4, 4)  # (N, 4, 4): row k is 4·q·(component k of w, x, y, z)
    k = np.argmax(cand.reshape(-1, 16)[:, _QDIAG], -1)
    q = cand[np.arange(len(cand)), k]
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    q = np.where(q[:, 3:] < 0, -q, q)
    return q.reshape(shape + (4,))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), normalised here → (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    outer = (q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,))
    return (outer @ _QQ).reshape(q.shape[:-1] + (3, 3))


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between unit quaternions q1 and q2 (either sign)."""
    d = np.abs(np.sum(np.asarray(q1) * np.asarray(q2), -1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def continuous(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4) quaternions with signs chosen so that each frame's is on the same side as the last's
    (the same rotations; interpolating receivers then take the short way)."""
    q = np.array(q, np.float64)
    if len(q) > 1:
        flip = np.sum(q[1:] * q[:-1], -1) < 0
        sign = np.cumprod(np.where(flip, -1.0, 1.0), axis=0)
        q[1:] *= sign[..., None]
    return q


# ---------------------------------------------------------------- retargeting
@dataclass
class Pose:
    """A humanoid pose over T frames (native frame, metres).

    root: (T, 3) the hips (pelvis joint) position. rotations: (T, 52, 4) each bone's local rotation (x, y,
    z, w) relative to its parent bone (the Hips: to the world), T-pose rest. offsets: (T, 75, 3) each
    joint's offset from its parent joint in its carrying bone's local frame (:data:`CARRIER`; zero for the
    pelvis)."""

    root: np.ndarray
    rotations: np.ndarray
    offsets: np.ndarray

    def global_matrices(self) -> np.ndarray:
        """(T, 52, 3, 3) each bone's rotation relative to the world."""
        return global_matrices(self.rotations)


def _as_frames(joints: np.ndarray) -> tuple[np.ndarray, bool]:
    j = np.asarray(joints, np.float64)
    single = j.ndim == 2
    if single:
        j = j[None]
    if j.ndim != 3 or j.shape[1:] != (S.N_JOINTS, 3):
        raise ValueError(f"expected joints (T, {S.N_JOINTS}, 3) or ({S.N_JOINTS}, 3), got {np.shape(joints)}")
    return j, single


# one gather for the bones and the difference vectors; the fingers' consecutive phalanges; both weights
_GATHER_A, _GATHER_B = np.concatenate([BONE_TAIL, _DA]), np.concatenate([BONE_HEAD, _DB])
_GATHER_FALLBACK = np.concatenate([REST_DIR, np.tile([1.0, 0.0, 0.0], (len(_DA), 1))])
_BEND_A = np.concatenate([_FINGERS[:, 0], _FINGERS[:, 1]])
_BEND_B = np.concatenate([_FINGERS[:, 1], _FINGERS[:, 2]])
_W01 = np.concatenate([_W0, _W1])
_NREF = len(_REF_IDX)


def _globals(p: np.ndarray) -> np.ndarray:
    """(T, 75, 3) joints → (T, 1 + 52, 3, 3): the identity (the world, the Hips' parent), then each bone's
    global rotation."""
    T = len(p)
    both = _unit(p[:, _GATHER_A] - p[:, _GATHER_B], _GATHER_FALLBACK)
    d, vec = both[:, :N_BONES], both[:, N_BONES:]  # bone directions (T, B, 3), difference vectors (T, V, 3)
    # left, right: the back of the hand, sgn · (hand axis × knuckle line)
    dorsal = _unit(_cross(vec[:, 0:4:2], vec[:, 1:4:2])) * _DORSAL_SGN
    vec = np.concatenate([vec, dorsal], 1)
    dr = d[:, _REF_IDX]
    w = _W01 @ vec
    ref = w[:, :_NREF] + _cross(w[:, _NREF:], dr)
    # each finger's bend plane: sin-weighted normals of its two bends (vanishing when it is straight)
    bend = _cross(d[:, _BEND_A], d[:, _BEND_B])
    bend = (bend[:, : len(_FINGERS)] + bend[:, len(_FINGERS):]) * _FINGER_SGN
    ref[:, _FINGER_AT] += FINGER_PLANE_WEIGHT * bend[:, _FINGER_OF]
    G = np.empty((T, 1 + N_BONES, 3, 3))
    G[:, 0] = np.eye(3)
    G[:, 1 + _REF_IDX] = _frames(dr, ref) @ _REST_FRAMES_T[_REF_IDX]
    for lv, hy, at in _LEVELS:
        if len(lv):
            Gp = G[:, 1 + BONE_PARENTS[lv]]
            r = REST_DIR[lv]
            u = Gp[..., 0] * r[:, 0, None] + Gp[..., 1] * r[:, 1, None] + Gp[..., 2] * r[:, 2, None]
            G[:, 1 + lv] = _min_rotation(u, d[:, lv]) @ Gp
        if len(hy):
            Gp = G[:, 1 + BONE_PARENTS[hy]]
            r = _REST_ROLL[hy]
            u = Gp[..., 0] * r[:, 0, None] + Gp[..., 1] * r[:, 1, None] + Gp[..., 2] * r[:, 2, None]
            G[:, 1 + hy] = _frames(d[:, hy], ref[:, at] + _PARENT_W[hy, None] * u) @ _REST_FRAMES_T[hy]
    return G


def global_rotations_from_joints(joints: np.ndarray) -> np.ndarray:
    """(T, 75, 3) or (75, 3) joints → (T, 52, 3, 3) each bone's global rotation (module docstring)."""
    p, _ = _as_frames(joints)
    return _retarget_compiled(p)[0]


_PARENT_JOINT = np.maximum(S.PARENTS, 0)
_CARRIER0 = np.maximum(CARRIER, 0)


def retarget(joints: np.ndarray) -> Pose:
    """(T, 75, 3) or (75, 3) joints (native metres) → the humanoid :class:`Pose` (always with a frame axis).

    Rotations are continuous in sign over the frames (:func:`continuous`). Compiled (numba; the first
    call in a fresh checkout compiles for some seconds, then the cache is used): one frame costs about
    ten µs."""
    p, _ = _as_frames(joints)
    _, q, offsets = _retarget_compiled(p)
    return Pose(root=p[:, 0].copy(), rotations=continuous(q), offsets=offsets)


TURN_LIMIT_DEG = 30.0  # issue 15's "no flips": no bone turns by more than this between frames


def bone_turns(joints: np.ndarray) -> np.ndarray:
    """(T, 75, 3) joints → (T − 1, 52) degrees: each humanoid bone's rotation turn between consecutive
    frames, the larger of its local turn (against its parent) and its global one."""
    pose = retarget(joints)
    local = np.degrees(quat_angle(pose.rotations[1:], pose.rotations[:-1]))
    g = quat_from_matrix(pose.global_matrices())
    return np.maximum(local, np.degrees(quat_angle(g[1:], g[:-1])))


@dataclass
class BoneLocals:
    """What VMC sends of a pose over T frames (native frame, metres): ``root`` (T, 3) the hips' position
    (the pelvis joint); ``positions`` (T, 52, 3) each bone's head relative to its parent bone's head, in
    the parent bone's local frame (the Hips': the pelvis in the world); ``rotations`` (T, 52, 4) the
    local rotations (x, y, z, w) of :func:`retarget`, w ≥ 0 (not made continuous over frames)."""

    root: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray


_HEAD_PARENT = BONE_HEAD[np.maximum(BONE_PARENTS, 0)]
_PARENT0 = np.maximum(BONE_PARENTS, 0)


def bone_locals(joints: np.ndarray) -> BoneLocals:
    """(T, 75, 3) or (75, 3) joints (native metres) → :class:`BoneLocals`: the compiled kernel of
    :func:`retarget` once, then each bone's head in its parent's frame. Forward kinematics over the bones
    (a bone's world rotation is its parent's times its local rotation; its head is the parent's head plus
    the parent's world rotation of its local position) gives back the 52 bones' head joints exactly."""
    p, _ = _as_frames(joints)
    G, q, _ = _retarget_compiled(p)
    local = np.empty((len(p), N_BONES, 3))
    _locals_nb(p, G, BONE_HEAD, _HEAD_PARENT, _PARENT0, local)
    return BoneLocals(root=p[:, 0].copy(), positions=local, rotations=q)


@numba.njit(cache=True, nogil=True)
def _locals_nb(P, G, HEAD, HEADPAR, PAR, out):  # pragma: no cover - compiled
    """out (T, 52, 3): each bone's head minus its parent's, in the parent's frame (Gₚᵀ d); the Hips: the
    pelvis."""
    for t in range(P.shape[0]):
        out[t, 0, 0], out[t, 0, 1], out[t, 0, 2] = P[t, 0, 0], P[t, 0, 1], P[t, 0, 2]
        for b in range(1, HEAD.shape[0]):
            h, hp, g = HEAD[b], HEADPAR[b], G[t, PAR[b]]
            d0, d1, d2 = P[t, h, 0] - P[t, hp, 0], P[t, h, 1] - P[t, hp, 1], P[t, h, 2] - P[t, hp, 2]
            for m in range(3):
                out[t, b, m] = g[0, m] * d0 + g[1, m] * d1 + g[2, m] * d2


def warm_up() -> None:
    """Compile (a fresh checkout) or load from the cache the retargeting kernel now, not on a first frame."""
    retarget(rest_skeleton().positions)


def _retarget_numpy(p: np.ndarray) -> Pose:
    """:func:`retarget` in numpy, vectorised over the frames: the reference the compiled kernel matches."""
    Gw = _globals(p)
    G = Gw[:, 1:]
    local = np.swapaxes(Gw[:, BONE_PARENTS + 1], -1, -2) @ G
    rel = p - p[:, _PARENT_JOINT]
    offsets = (rel[:, :, None, :] @ G[:, _CARRIER0])[:, :, 0]  # Gᵀ rel
    offsets[:, 0] = 0.0
    return Pose(root=p[:, 0].copy(), rotations=continuous(quat_from_matrix(local)), offsets=offsets)


def global_matrices(rotations: np.ndarray) -> np.ndarray:
    """(T, 52, 4) or (52, 4) local rotations → (T, 52, 3, 3) global rotation matrices."""
    q = np.asarray(rotations, np.float64)
    if q.ndim == 2:
        q = q[None]
    if q.shape[1:] != (N_BONES, 4):
        raise ValueError(f"expected rotations (T, {N_BONES}, 4), got {np.shape(rotations)}")
    L = quat_to_matrix(q)
    G = np.empty_like(L)
    for lv in _BONE_LEVELS:
        par = BONE_PARENTS[lv]
        G[:, lv] = L[:, lv] if par[0] < 0 else G[:, par] @ L[:, lv]
    return G


def _bone_levels() -> list[np.ndarray]:
    depth = np.zeros(N_BONES, np.int64)
    for b in range(N_BONES):
        depth[b] = 0 if BONE_PARENTS[b] < 0 else depth[BONE_PARENTS[b]] + 1
    return [np.flatnonzero(depth == k) for k in range(depth.max() + 1)]


_BONE_LEVELS = _bone_levels()


def _ancestors() -> np.ndarray:
    """(75, 75): A[j, k] = 1 where joint k is j or one of its ancestors below the pelvis."""
    A = np.zeros((S.N_JOINTS, S.N_JOINTS))
    for j in range(1, S.N_JOINTS):
        k = j
        while k > 0:
            A[j, k] = 1.0
            k = int(S.PARENTS[k])
    return A


_ANCESTORS = _ancestors()


def forward_kinematics(rotations: np.ndarray, offsets: np.ndarray,
                       root: np.ndarray | None = None) -> np.ndarray:
    """Local rotations (T, 52, 4) and joint offsets (75, 3) of a rest skeleton or (T, 75, 3) of a
    :class:`Pose` → (T, 75, 3) joint positions; ``root`` (T, 3) or (3,) the pelvis (default the origin)."""
    G = global_matrices(rotations)
    T = len(G)
    off = np.broadcast_to(np.asarray(offsets, np.float64), (T, S.N_JOINTS, 3))
    world = (G[:, _CARRIER0] @ off[..., None])[..., 0]
    world[:, 0] = 0.0
    pos = _ANCESTORS @ world
    if root is not None:
        pos = pos + np.broadcast_to(np.asarray(root, np.float64), (T, 3))[:, None, :]
    return pos


def bone_directions(joints: np.ndarray) -> np.ndarray:
    """(T, 75, 3) joints → (T, 52, 3) unit direction of each humanoid bone (head → tail)."""
    p, _ = _as_frames(joints)
    return _unit(p[:, BONE_TAIL] - p[:, BONE_HEAD])


# ---------------------------------------------------------------- rest skeletons
# The reference body (REFERENCE_HEIGHT_M): each joint's bone length (m) and, for joints no bone ends at,
# the unit direction of its offset in its carrying bone's local frame (the world's axes at rest). Measured
# as the medians of the shipped model's output over realtime/demo/demo.ogg, scaled to 1.70 m
# (_reference_table()).
_REFERENCE: dict[str, tuple[float, tuple[float, ...] | None]] = {}  # filled below


@dataclass
class Rest:
    """A T-pose rest skeleton: ``offsets`` (75, 3) each joint from its parent (the rest frame is the
    world: every bone's rest rotation is the identity); ``positions`` (75, 3) with the feet on the floor
    (z = 0 at the lowest joint) and the pelvis above the origin; ``height_m`` by
    :func:`models.skeleton.body_height`."""

    offsets: np.ndarray
    positions: np.ndarray
    height_m: float

    @property
    def lengths(self) -> np.ndarray:
        """(74,) bone lengths in :data:`models.skeleton.BONES` order."""
        return np.linalg.norm(self.offsets[[c for _, c in S.BONES]], axis=-1)


def _rest_directions() -> np.ndarray:
    dirs = np.zeros((S.N_JOINTS, 3))
    for j in range(1, S.N_JOINTS):
        b = CARRIER[j]
        if BONE_TAIL[b] == j:
            dirs[j] = REST_DIR[b]
        elif S.NAMES[j].endswith("middle_carpal"):  # set below
            continue
        else:
            ref = _REFERENCE[S.NAMES[j]][1]
            assert ref is not None, S.NAMES[j]
            dirs[j] = ref  # a bone's local frame is the world's axes at rest
    for _, s, _ in _SIDES:  # the middle metacarpal on the hand axis: the Hand bone points along it at rest
        b = BONE_INDEX[f"{'Left' if s == 'l' else 'Right'}Hand"]
        dirs[S.INDEX[f"{s}_middle_carpal"]] = dirs[S.INDEX[f"{s}_middle_mcp"]] = REST_DIR[b]
    return dirs / np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)


def reference_lengths() -> np.ndarray:
    """(74,) the reference body's bone lengths (m, :data:`models.skeleton.BONES` order), 1.70 m tall."""
    return np.array([_REFERENCE[S.NAMES[c]][0] for _, c in S.BONES])


def rest_skeleton(lengths: np.ndarray | None = None, *, height: float | None = None) -> Rest:
    """The T-pose rest skeleton for ``lengths`` (74,) (:data:`models.skeleton.BONES` order, e.g. the
    median of :func:`models.skeleton.bone_lengths` of a take), or for a body ``height`` in metres (the
    reference proportions scaled), or the reference body (1.70 m) when neither is given."""
    if lengths is not None and height is not None:
        raise ValueError("give lengths or height, not both")
    if lengths is None:
        scale = 1.0 if height is None else float(height) / S.REFERENCE_HEIGHT_M
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"expected a positive height in metres, got {height}")
        ln = reference_lengths() * scale
    else:
        ln = np.asarray(lengths, np.float64)
        if ln.shape != (len(S.BONES),) or not np.all(np.isfinite(ln)) or (ln < 0).any():
            raise ValueError(f"expected {len(S.BONES)} finite bone lengths ≥ 0, got shape {ln.shape}")
    per_joint = np.zeros(S.N_JOINTS)
    per_joint[[c for _, c in S.BONES]] = ln
    offsets = _REST_DIRS * per_joint[:, None]
    pos = _ANCESTORS @ offsets
    pos[:, :2] -= pos[0, :2]
    pos[:, 2] -= pos[:, 2].min()
    return Rest(offsets=offsets, positions=pos, height_m=float(ln.sum() / S.BONE_TOTAL_PER_HEIGHT))


def model_lengths(joints: np.ndarray) -> np.ndarray:
    """(74,) the median bone lengths of a (T, 75, 3) take: its body for :func:`rest_skeleton`."""
    p, _ = _as_frames(joints)
    return np.median(S.bone_lengths(p), axis=0)


def _reference_table(joints: np.ndarray) -> dict[str, tuple[float, tuple[float, ...] | None]]:
    """The reference body from a take (how :data:`_REFERENCE` was made): each joint's median bone length
    scaled to 1.70 m, and for carried joints the median direction of its offset in its carrier's local
    frame (the world's axes at rest)."""
    p, _ = _as_frames(joints)
    ln = model_lengths(p)
    ln = ln * S.REFERENCE_HEIGHT_M * S.BONE_TOTAL_PER_HEIGHT / ln.sum()
    pose = retarget(p)
    out: dict[str, tuple[float, tuple[float, ...] | None]] = {}
    for k, (_, c) in enumerate(S.BONES):
        b = CARRIER[c]
        direction = None
        if BONE_TAIL[b] != c:
            v = np.median(_unit(pose.offsets[:, c]), axis=0)
            v = v / np.linalg.norm(v)
            direction = tuple(float(round(x, 4)) for x in v)
        out[S.NAMES[c]] = (float(round(ln[k], 4)), direction)
    return out


_REFERENCE.update({  # _reference_table(the shipped model's joints over realtime/demo/demo.ogg)
    'spine_lower': (0.1051, None),
    'spine_middle': (0.1021, None),
    'spine_upper': (0.102, None),
    'chest': (0.099, (0.0003, -0.0212, 0.9998)),
    'neck_base': (0.1065, None),
    'neck': (0.0775, None),
    'head': (0.0692, (0.0, -0.0767, 0.9971)),  # the median's sideways lean (-0.2137) left out: upright
    'head_top': (0.1516, None),
    'r_collar': (0.0768, (0.2642, 0.6493, 0.7132)),  # the two sides' mean, mirrored
    'r_shoulder': (0.2101, None),
    'r_elbow': (0.3069, None),
    'r_wrist': (0.2314, None),
    'r_thumb_cmc': (0.0263, (0.6753, 0.6161, -0.4054)),
    'r_thumb_mcp': (0.0422, None),
    'r_thumb_ip': (0.0296, None),
    'r_thumb_tip': (0.0246, None),
    'r_index_carpal': (0.0187, (0.7821, 0.6208, -0.0543)),
    'r_index_mcp': (0.0677, (0.9959, 0.0838, -0.0339)),
    'r_index_pip': (0.0375, None),
    'r_index_dip': (0.0214, None),
    'r_index_tip': (0.018, None),
    'r_middle_carpal': (0.0144, None),
    'r_middle_mcp': (0.069, None),
    'r_middle_pip': (0.0429, None),
    'r_middle_dip': (0.0269, None),
    'r_middle_tip': (0.0198, None),
    'r_ring_carpal': (0.0148, (0.9169, -0.3986, -0.0175)),
    'r_ring_mcp': (0.064, (0.9842, -0.177, -0.0085)),
    'r_ring_pip': (0.0385, None),
    'r_ring_dip': (0.0248, None),
    'r_ring_tip': (0.0177, None),
    'r_pinky_mcp': (0.0767, (0.8932, -0.4475, -0.0439)),
    'r_pinky_pip': (0.0276, None),
    'r_pinky_dip': (0.0173, None),
    'r_pinky_tip': (0.0159, None),
    'l_collar': (0.0769, (-0.2642, 0.6493, 0.7132)),
    'l_shoulder': (0.2077, None),
    'l_elbow': (0.306, None),
    'l_wrist': (0.2344, None),
    'l_thumb_cmc': (0.0497, (-0.7345, 0.4844, -0.4752)),
    'l_thumb_mcp': (0.043, None),
    'l_thumb_ip': (0.0305, None),
    'l_thumb_tip': (0.025, None),
    'l_index_carpal': (0.0398, (-0.7766, 0.5148, -0.3631)),
    'l_index_mcp': (0.0689, (-0.9875, -0.0284, 0.1552)),
    'l_index_pip': (0.0373, None),
    'l_index_dip': (0.0215, None),
    'l_index_tip': (0.0182, None),
    'l_middle_carpal': (0.0341, None),
    'l_middle_mcp': (0.0705, None),
    'l_middle_pip': (0.0426, None),
    'l_middle_dip': (0.0267, None),
    'l_middle_tip': (0.0196, None),
    'l_ring_carpal': (0.0299, (-0.8923, 0.0704, -0.4459)),
    'l_ring_mcp': (0.0655, (-0.9402, -0.2897, 0.1794)),
    'l_ring_pip': (0.0384, None),
    'l_ring_dip': (0.0247, None),
    'l_ring_tip': (0.018, None),
    'l_pinky_mcp': (0.0851, (-0.9163, -0.3983, -0.0417)),
    'l_pinky_pip': (0.0289, None),
    'l_pinky_dip': (0.0179, None),
    'l_pinky_tip': (0.0152, None),
    'r_hip': (0.1654, (0.9932, 0.0074, -0.1165)),  # the two sides' mean, mirrored
    'r_knee': (0.4143, None),
    'r_ankle': (0.4142, None),
    'r_heel': (0.0911, (0.0, -0.7429, -0.6694)),
    'r_ball': (0.1771, None),
    'r_toe': (0.0685, None),
    'l_hip': (0.1659, (-0.9932, 0.0074, -0.1165)),
    'l_knee': (0.4146, None),
    'l_ankle': (0.4141, None),
    'l_heel': (0.091, (0.0, -0.743, -0.6693)),
    'l_ball': (0.1775, None),
    'l_toe': (0.068, None),
})
_REST_DIRS = _rest_directions()  # (75, 3) unit direction of each joint from its parent at rest


def _settle_rest_frames() -> None:
    """Make the reference rest skeleton's pose the identity exactly: each bone's rest frame becomes the
    frame its own roll references give on that skeleton (its bone direction is the rest direction already;
    the knuckle line, collar line … of the reference body are a hair off the axes)."""
    G = _globals(rest_skeleton().positions[None])[0, 1:]
    frames = G @ _REST_FRAMES
    _REST_FRAMES[:] = frames
    _REST_FRAMES_T[:] = np.swapaxes(frames, -1, -2)


_settle_rest_frames()


# ---------------------------------------------------------------- the per-frame kernel
# The same computation as _globals() and retarget()'s numpy, frame by frame in compiled loops: numpy's
# per-call overhead makes one frame cost several hundred µs, the engine retargets every frame.
def _kernel_tables() -> tuple[np.ndarray, ...]:
    terms = [(r, v, _W01[k * _NREF + r, v], k) for k in (0, 1) for r in range(_NREF)
             for v in np.flatnonzero(_W01[k * _NREF + r])]
    order: list[tuple[int, int, int]] = []
    for lv, hy, at in _LEVELS:  # level by level: the swing bones, then the bones with a parent share
        order += [(int(b), 0, -1) for b in lv] + [(int(b), 1, int(a)) for b, a in zip(hy, at, strict=True)]
    return (np.array([t[0] for t in terms], np.int64), np.array([t[1] for t in terms], np.int64),
            np.array([t[2] for t in terms], np.float64), np.array([t[3] for t in terms], np.int64),
            np.array([o[0] for o in order], np.int64), np.array([o[1] for o in order], np.int64),
            np.array([o[2] for o in order], np.int64), _FINGER_AT.reshape(len(_FINGERS), 3).copy())


_TERM_REF, _TERM_VEC, _TERM_W, _TERM_KIND, _SEQ_BONE, _SEQ_KIND, _SEQ_AT, _FINGER_AT3 = _kernel_tables()


@numba.njit(cache=True, nogil=True)
def _frame_nb(a, s, out):  # pragma: no cover - compiled
    """out (3, 3) = [a, s⊥a, a × s⊥a] as columns (:func:`_frames`)."""
    k = s[0] * a[0] + s[1] * a[1] + s[2] * a[2]
    s0, s1, s2 = s[0] - k * a[0], s[1] - k * a[1], s[2] - k * a[2]
    n = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    if n < 1e-9:
        if abs(a[0]) < 0.9:
            s0, s1, s2 = 1.0, 0.0, 0.0
        else:
            s0, s1, s2 = 0.0, 1.0, 0.0
        k = s0 * a[0] + s1 * a[1] + s2 * a[2]
        s0, s1, s2 = s0 - k * a[0], s1 - k * a[1], s2 - k * a[2]
        n = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    s0, s1, s2 = s0 / n, s1 / n, s2 / n
    out[0, 0], out[1, 0], out[2, 0] = a[0], a[1], a[2]
    out[0, 1], out[1, 1], out[2, 1] = s0, s1, s2
    out[0, 2], out[1, 2], out[2, 2] = a[1] * s2 - a[2] * s1, a[2] * s0 - a[0] * s2, a[0] * s1 - a[1] * s0


@numba.njit(cache=True, nogil=True)
def _mm_nb(A, B, out, at=False):  # pragma: no cover - compiled
    """out (3, 3) = A · B (Aᵀ · B with ``at``), unrolled: no BLAS call for a 3 × 3."""
    for i in range(3):
        for j in range(3):
            if at:
                out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]
            else:
                out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@numba.njit(cache=True, nogil=True)
def cross_nb(a, b, out):  # pragma: no cover - compiled
    """out (3,) = a × b."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@numba.njit(cache=True, nogil=True)
def quat_of_matrix_nb(R, q):  # pragma: no cover - compiled
    """q (4,) = the unit quaternion (x, y, z, w), w ≥ 0, of rotation matrix R (3, 3) (Shepperd)."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    dw, dx = 1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22
    dy, dz = 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22
    if dw >= dx and dw >= dy and dw >= dz:
        x, y, z, w = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], dw
    elif dx >= dy and dx >= dz:
        x, y, z, w = dx, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]
    elif dy >= dz:
        x, y, z, w = R[0, 1] + R[1, 0], dy, R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]
    else:
        x, y, z, w = R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], dz, R[1, 0] - R[0, 1]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        n = -n
    q[0], q[1], q[2], q[3] = x / n, y / n, z / n, w / n


@numba.njit(cache=True, nogil=True)
def _retarget_nb(P, GA, GB, fallback, RDIR, RROLL, RFT, PAR, TREF, TVEC, TW, TKIND, FING, FSGN, FAT, fpw,
                 REFIDX, SEQB, SEQK, SEQAT, PW, PJ, CAR, Gout, Qout, Oout):  # pragma: no cover - compiled
    T, nb, ng = P.shape[0], RDIR.shape[0], GA.shape[0]
    nv = ng - nb
    both = np.empty((ng, 3))
    vec = np.empty((nv + 2, 3))
    ref = np.empty((REFIDX.shape[0], 3))
    G = np.empty((nb + 1, 3, 3))
    F = np.empty((3, 3))
    R = np.empty((3, 3))
    L = np.empty((3, 3))
    c = np.empty(3)
    c2 = np.empty(3)
    s = np.empty(3)
    for t in range(T):
        for k in range(ng):
            x0 = P[t, GA[k], 0] - P[t, GB[k], 0]
            x1 = P[t, GA[k], 1] - P[t, GB[k], 1]
            x2 = P[t, GA[k], 2] - P[t, GB[k], 2]
            n = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            if n > 1e-9:
                both[k, 0], both[k, 1], both[k, 2] = x0 / n, x1 / n, x2 / n
            else:
                both[k] = fallback[k]
        d = both[:nb]
        vec[:nv] = both[nb:]
        for side in range(2):  # the back of the hand, sgn · (hand axis × knuckle line)
            cross_nb(vec[2 * side], vec[2 * side + 1], c)
            n = max(np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]), 1e-12)
            sg = -1.0 if side == 0 else 1.0
            for i in range(3):
                vec[nv + side, i] = sg * c[i] / n
        ref[:] = 0.0
        for i in range(TREF.shape[0]):
            r = TREF[i]
            if TKIND[i] == 0:
                for m in range(3):
                    ref[r, m] += TW[i] * vec[TVEC[i], m]
            else:
                cross_nb(vec[TVEC[i]], d[REFIDX[r]], c)
                for m in range(3):
                    ref[r, m] += TW[i] * c[m]
        for f in range(FING.shape[0]):  # each finger's bend plane
            cross_nb(d[FING[f, 0]], d[FING[f, 1]], c)
            cross_nb(d[FING[f, 1]], d[FING[f, 2]], c2)
            for ph in range(3):
                for m in range(3):
                    ref[FAT[f, ph], m] += fpw * FSGN[f] * (c[m] + c2[m])
        G[0] = 0.0
        G[0, 0, 0] = G[0, 1, 1] = G[0, 2, 2] = 1.0
        for r in range(REFIDX.shape[0]):
            b = REFIDX[r]
            _frame_nb(d[b], ref[r], F)
            _mm_nb(F, RFT[b], G[1 + b])
        for i in range(SEQB.shape[0]):
            b = SEQB[i]
            Gp = G[1 + PAR[b]]
            if SEQK[i] == 0:  # least rotation from the parent
                for m in range(3):
                    s[m] = Gp[m, 0] * RDIR[b, 0] + Gp[m, 1] * RDIR[b, 1] + Gp[m, 2] * RDIR[b, 2]
                cross_nb(s, d[b], c)
                cc = s[0] * d[b, 0] + s[1] * d[b, 1] + s[2] * d[b, 2]
                if cc < -1.0 + 1e-9:
                    c2[0], c2[1], c2[2] = 0.3, 0.5, 0.8
                    _frame_nb(s, c2, F)
                    for m in range(3):
                        for q in range(3):
                            R[m, q] = 2.0 * F[m, 1] * F[q, 1] - (1.0 if m == q else 0.0)
                else:
                    f1 = 1.0 / (1.0 + cc)
                    for m in range(3):
                        for q in range(3):
                            R[m, q] = c[m] * c[q] * f1 + (cc if m == q else 0.0)
                    R[0, 1] -= c[2]
                    R[0, 2] += c[1]
                    R[1, 0] += c[2]
                    R[1, 2] -= c[0]
                    R[2, 0] -= c[1]
                    R[2, 1] += c[0]
                _mm_nb(R, Gp, G[1 + b])
            else:  # a reference with a share of the parent's roll
                for m in range(3):
                    s[m] = ref[SEQAT[i], m] + PW[b] * (Gp[m, 0] * RROLL[b, 0] + Gp[m, 1] * RROLL[b, 1]
                                                       + Gp[m, 2] * RROLL[b, 2])
                _frame_nb(d[b], s, F)
                _mm_nb(F, RFT[b], G[1 + b])
        for b in range(nb):
            Gout[t, b] = G[1 + b]
            _mm_nb(G[1 + PAR[b]], G[1 + b], L, True)
            quat_of_matrix_nb(L, Qout[t, b])
        Oout[t, 0] = 0.0
        for j in range(1, PJ.shape[0]):
            Gc = G[1 + CAR[j]]
            for m in range(3):
                s[m] = P[t, j, m] - P[t, PJ[j], m]
            for m in range(3):
                Oout[t, j, m] = Gc[0, m] * s[0] + Gc[1, m] * s[1] + Gc[2, m] * s[2]


_REST_FRAMES_TC = np.ascontiguousarray(_REST_FRAMES_T)  # after _settle_rest_frames()
_FINGER_SGN_1D = np.ascontiguousarray(_FINGER_SGN[:, 0])


def _retarget_compiled(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 75, 3) float64 joints → global rotations (T, 52, 3, 3), local quaternions (T, 52, 4), offsets
    (T, 75, 3), by the compiled kernel."""
    T = len(p)
    G, Q, O = np.empty((T, N_BONES, 3, 3)), np.empty((T, N_BONES, 4)), np.empty((T, S.N_JOINTS, 3))
    _retarget_nb(np.ascontiguousarray(p, np.float64), _GATHER_A, _GATHER_B, _GATHER_FALLBACK, REST_DIR,
                 _REST_ROLL, _REST_FRAMES_TC, BONE_PARENTS, _TERM_REF, _TERM_VEC, _TERM_W, _TERM_KIND,
                 _FINGERS, _FINGER_SGN_1D, _FINGER_AT3, FINGER_PLANE_WEIGHT, _REF_IDX, _SEQ_BONE, _SEQ_KIND,
                 _SEQ_AT, _PARENT_W, _PARENT_JOINT, _CARRIER0, G, Q, O)
    return G, Q, O
