"""One hand model for both hands: the palm as a rigid frame, the fingers solved by IK to targets.

Hand frame (columns f, r, k): ``f`` from the wrist towards the middle knuckle,
``r`` radial (towards the thumb), ``k`` dorsal (out of the back of the hand).
For a right hand r = k × f; for a left hand r = f × k, so a left hand's frame
matrix is a mirror (det −1) of a right hand's and the same local table serves
both. Lengths are fractions of the hand length (wrist → middle fingertip).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from models import skeleton as S

from . import kinematics as K

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
SOFT_REACH = 0.88  # fingers ease into full extension beyond this share of their reach
# palm joints in the hand frame (f, r, k) × hand length: metacarpal bases ("carpal"/"cmc") and knuckles
PALM_LOCAL: dict[str, dict[str, tuple[float, float, float]]] = {
    "thumb": {"cmc": (0.10, 0.10, -0.05), "mcp": (0.27, 0.25, -0.13)},
    "index": {"carpal": (0.08, 0.07, 0.0), "mcp": (0.46, 0.12, 0.0)},
    "middle": {"carpal": (0.08, 0.02, 0.0), "mcp": (0.47, 0.02, 0.01)},
    "ring": {"carpal": (0.08, -0.03, 0.0), "mcp": (0.44, -0.08, 0.0)},
    "pinky": {"mcp": (0.40, -0.18, -0.02)},
}
# phalanges after the knuckle, × hand length (thumb: proximal, distal; others: proximal, middle, distal)
PHALANGES: dict[str, tuple[float, ...]] = {
    "thumb": (0.17, 0.14),
    "index": (0.21, 0.12, 0.10),
    "middle": (0.24, 0.15, 0.11),
    "ring": (0.22, 0.14, 0.10),
    "pinky": (0.17, 0.10, 0.09),
}
JOINT_NAMES = {  # skeleton joint suffixes after the knuckle, in chain order
    "thumb": ("ip", "tip"),
    "index": ("pip", "dip", "tip"),
    "middle": ("pip", "dip", "tip"),
    "ring": ("pip", "dip", "tip"),
    "pinky": ("pip", "dip", "tip"),
}


def finger_length(finger: str, hand_length: float) -> float:
    """Knuckle → tip length (m) of a straight finger."""
    return float(sum(PHALANGES[finger])) * hand_length


def knuckle_local(finger: str, hand_length: float) -> np.ndarray:
    """(3,) knuckle (mcp) of ``finger`` in hand-frame coordinates, m."""
    return np.array(PALM_LOCAL[finger]["mcp"]) * hand_length


def hand_frame(f: np.ndarray, k: np.ndarray, side: str) -> np.ndarray:
    """(T, 3, 3) hand frame with columns f, r, k from a finger direction and a dorsal direction (T, 3)."""
    ff = K.normalize(f)
    kk = K.normalize(k - K.dot(k, ff)[..., None] * ff)
    r = np.cross(kk, ff) if side == "r" else np.cross(ff, kk)
    return np.stack([ff, r, kk], axis=-1)


def hand_frame_fr(f: np.ndarray, r: np.ndarray, side: str) -> np.ndarray:
    """(T, 3, 3) hand frame (columns f, r, k) from the finger direction and the knuckle line to the index."""
    ff = K.normalize(f)
    rr = K.normalize(r - K.dot(r, ff)[..., None] * ff)
    k = np.cross(rr, ff) if side == "l" else np.cross(ff, rr)
    return np.stack([ff, rr, k], axis=-1)


def flexion_pole(R: np.ndarray, mcp: np.ndarray, target: np.ndarray, side: str) -> np.ndarray:
    """(T, 3) the direction a finger's PIP bulges towards when it reaches from ``mcp`` to ``target``
    (T, 3) m in the hand frame R (T, 3, 3): anatomically, a finger flexes in the plane through the target
    whose normal is the knuckle line (``r``) made perpendicular to the reach. The bulge is that normal × the
    reach, turned to the back of the hand (+f for a reach straight down into the palm). A pole fixed in the
    hand instead lets the bend plane swing round the finger as the target moves to the side, so the finger
    bends sideways or backwards, and its roll turns by up to 180° from one frame to the next."""
    u = K.normalize(np.asarray(target, dtype=np.float64) - mcp)
    r = R[:, :, 1]
    n = K.normalize(r - K.dot(r, u)[:, None] * u)
    # the left hand's frame is a mirror of the right's (module doc): the same bulge needs the other order
    return np.cross(n, u) if side == "l" else np.cross(u, n)


def pose_hand(
    side: str, wrist: np.ndarray, R: np.ndarray, hand_length: float, targets: dict[str, np.ndarray],
    poles: Mapping[str, np.ndarray | None], dip_flex: dict[str, float], flexion: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Every joint of one hand (T, 3) m, by skeleton name.

    wrist (T, 3) m; R (T, 3, 3) hand frame (see module doc); targets: finger →
    (T, 3) world fingertip target; poles: finger → (T, 3) or (3,) world direction
    the middle knuckle bulges towards, or None for :func:`flexion_pole` (not for the thumb);
    dip_flex: finger → distal-joint flexion (rad, not used for the thumb); flexion: (T,)
    weights that blend the four fingers' given poles into :func:`flexion_pole` (1: all of it). Every bone
    keeps its length exactly.
    """
    out: dict[str, np.ndarray] = {}
    for finger in FINGERS:
        parent = wrist
        for name, loc in PALM_LOCAL[finger].items():
            p = wrist + K.apply(R, np.array(loc) * hand_length)
            out[f"{side}_{finger}_{name}"] = p
            parent = p
        mcp = parent
        ph = [x * hand_length for x in PHALANGES[finger]]
        names = JOINT_NAMES[finger]
        if finger == "thumb":
            thumb_pole = poles[finger]
            if thumb_pole is None:
                raise K.KinematicsError("the thumb needs a pole (flexion_pole is for the four fingers)")
            ip, tip = K.two_bone_ik(mcp, targets[finger], ph[0], ph[1], thumb_pole, SOFT_REACH)
            out[f"{side}_thumb_{names[0]}"], out[f"{side}_thumb_{names[1]}"] = ip, tip
        else:
            pole = poles[finger]
            if pole is None:
                pole = flexion_pole(R, mcp, targets[finger], side)
            elif flexion is not None and np.any(flexion > 0):
                w = np.asarray(flexion, dtype=np.float64)[:, None]
                pole = (1.0 - w) * K.normalize(np.broadcast_to(pole, mcp.shape)) + w * flexion_pole(
                    R, mcp, targets[finger], side)
            pip, dip, tip = K.finger_ik(mcp, targets[finger], (ph[0], ph[1], ph[2]), dip_flex[finger],
                                        pole, SOFT_REACH)
            for nm, p in zip(names, (pip, dip, tip), strict=True):
                out[f"{side}_{finger}_{nm}"] = p
    for n in out:
        if n not in S.INDEX:
            raise KeyError(f"hand joint {n!r} is not in the skeleton table")
    return out
