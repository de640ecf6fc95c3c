"""Rotations, frames and length-preserving inverse kinematics, vectorised over time.

Conventions: vectors are ``(..., 3)`` float64 arrays, rotations ``(..., 3, 3)``
matrices whose columns are the rotated frame's axes, so ``R @ v`` maps local
coordinates to the parent frame. Angles are radians. Every solver here places a
child joint at exactly its bone length from its parent (up to float64 rounding),
so poses built from them keep constant bone lengths by construction.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-12  # guards divisions by vector norms
REACH_SLACK = 1e-6  # m: a two-bone chain is never solved closer than this to straight or folded


class KinematicsError(ValueError):
    """Inputs to a kinematic solver that do not fit its contract."""


def norm(v: np.ndarray) -> np.ndarray:
    """(..., 3) → (...,) Euclidean length."""
    return np.linalg.norm(v, axis=-1)


def normalize(v: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3) unit vectors (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, EPS)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of broadcastable (..., 3) arrays → (...,)."""
    return np.sum(a * b, axis=-1)


def apply(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate: (..., 3, 3) @ (..., 3) → (..., 3), broadcasting the leading axes."""
    return np.einsum("...ij,...j->...i", R, v)


def _rot(angle: np.ndarray | float, i: int, j: int) -> np.ndarray:
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    k = 3 - i - j
    R[..., k, k] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about +x by ``angle`` (rad, any shape S) → (S, 3, 3); +angle turns +y towards +z."""
    return _rot(angle, 1, 2)


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about +y by ``angle`` (rad) → (S, 3, 3); +angle turns +z towards +x."""
    return _rot(angle, 2, 0)


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about +z by ``angle`` (rad) → (S, 3, 3); +angle turns +x towards +y."""
    return _rot(angle, 0, 1)


def axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rodrigues rotation about unit-normalised ``axis`` (..., 3) by ``angle`` (...) rad → (..., 3, 3)."""
    k = normalize(np.asarray(axis, dtype=np.float64))
    a = np.asarray(angle, dtype=np.float64)
    shape = np.broadcast_shapes(k.shape[:-1], a.shape)
    k = np.broadcast_to(k, shape + (3,))
    a = np.broadcast_to(a, shape)
    K = np.zeros(shape + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def frame(primary: np.ndarray, secondary: np.ndarray, order: str = "xy") -> np.ndarray:
    """Right-handed orthonormal frame (..., 3, 3) from two directions.

    ``primary`` becomes the axis named first in ``order`` exactly; ``secondary``
    is made orthogonal to it and becomes the second named axis; the third
    completes a right-handed frame. ``order`` is one of "xy", "xz", "yz", "zx", "yx", "zy".
    """
    if len(order) != 2 or order[0] == order[1] or set(order) - set("xyz"):
        raise KinematicsError(f"order must name two different axes of 'xyz', got {order!r}")
    p = normalize(np.asarray(primary, dtype=np.float64))
    q = np.asarray(secondary, dtype=np.float64)
    q = normalize(q - dot(q, p)[..., None] * p)
    idx = {"x": 0, "y": 1, "z": 2}
    i, j = idx[order[0]], idx[order[1]]
    k = 3 - i - j
    # sign of the third axis: (i, j, k) cyclic → +p×q, else −p×q
    r = np.cross(p, q) if (j - i) % 3 == 1 else np.cross(q, p)
    shape = np.broadcast_shapes(p.shape, q.shape)
    R = np.zeros(shape[:-1] + (3, 3))
    R[..., :, i] = p
    R[..., :, j] = q
    R[..., :, k] = r
    return R


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest right-handed rotation to (..., 3, 3) by Gram–Schmidt on its x then y column."""
    return frame(R[..., :, 0], R[..., :, 1], "xy")


def blend_frames(R0: np.ndarray, R1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation between R0 (w = 0) and R1 (w = 1), (..., 3, 3); w (...,) in [0, 1].

    Linear blend of the matrices re-orthonormalised: exact at the ends, smooth in
    ``w``, and close to a slerp for the < 90° differences it is used for (larger
    ones: :func:`slerp_frames`).
    """
    ww = np.asarray(w, dtype=np.float64)[..., None, None]
    return orthonormalize((1.0 - ww) * R0 + ww * R1)


def slerp_frames(R0: np.ndarray, R1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation between R0 (w = 0) and R1 (w = 1) over time, (T, 3, 3); w (T,) in [0, 1].

    Spherical: R0 · exp(w · log(R0ᵀ R1)), constant angular speed in ``w``. Near a
    half-turn difference the short way round is ambiguous and may switch sides from
    one frame to the next; the way is chosen continuous in time instead (a linear
    blend of the matrices degenerates there and flips the frame within one step).
    """
    from scipy.spatial.transform import Rotation

    R0 = np.asarray(R0, dtype=np.float64)
    R1 = np.asarray(R1, dtype=np.float64)
    shape = np.broadcast_shapes(R0.shape, R1.shape)
    ww = np.broadcast_to(np.asarray(w, dtype=np.float64), shape[:-2]).reshape(-1)
    a = np.broadcast_to(R0, shape).reshape(-1, 3, 3)
    b = np.broadcast_to(R1, shape).reshape(-1, 3, 3)
    rel = Rotation.from_matrix(np.swapaxes(a, -1, -2) @ b).as_rotvec()  # (N, 3), angle ≤ π
    active = np.flatnonzero((ww > 0) & (ww < 1))
    for i, j in zip(active[:-1], active[1:], strict=True):  # same rotation, the other way round
        if j == i + 1 and rel[j] @ rel[i] < 0:
            ang = np.linalg.norm(rel[j])
            if ang > 1e-9:
                rel[j] = -rel[j] / ang * (2.0 * np.pi - ang)
    step = Rotation.from_rotvec(rel * ww[:, None]).as_matrix()
    return (a @ step).reshape(shape)


def soft_reach(dist: np.ndarray, reach: float, soft_from: float) -> np.ndarray:
    """Distance a chain of length ``reach`` actually spans for a wanted ``dist``: exact up to
    ``soft_from · reach``, then easing (tanh) towards full extension, which it never reaches.
    Removes the speed blow-up of an IK chain passing through straight."""
    s0 = soft_from * reach
    span = reach - s0
    d = np.asarray(dist, dtype=np.float64)
    return np.where(d <= s0, d, s0 + span * np.tanh((d - s0) / span))


def two_bone_ik(
    root: np.ndarray, target: np.ndarray, l1: float, l2: float, pole: np.ndarray, soft_from: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Two-bone chain root → mid → end reaching for ``target``, bending towards ``pole``.

    root, target: (T, 3) m; l1, l2: bone lengths (m); pole: (T, 3) or (3,) direction
    (not a point) that the middle joint is pushed towards. Returns ``(mid, end)``,
    each (T, 3) m, with ``|mid − root| = l1`` and ``|end − mid| = l2`` exactly. A
    target out of reach is approached along the root→target line (the chain is
    then straight or folded up to :data:`REACH_SLACK`), so ``end`` may miss it.
    ``soft_from`` < 1: beyond that share of the full reach, :func:`soft_reach` eases
    the extension (``end`` falls slightly short of far targets instead of snapping).
    """
    if not (l1 > 0 and l2 > 0):
        raise KinematicsError(f"bone lengths must be positive, got {l1}, {l2}")
    root = np.asarray(root, dtype=np.float64)
    D = np.asarray(target, dtype=np.float64) - root
    dist = norm(D)
    u = D / np.maximum(dist, EPS)[..., None]
    lo, hi = abs(l1 - l2) + REACH_SLACK, l1 + l2 - REACH_SLACK
    d = np.clip(soft_reach(dist, l1 + l2, soft_from) if soft_from < 1.0 else dist, lo, hi)
    p = np.broadcast_to(np.asarray(pole, dtype=np.float64), u.shape)
    v = p - dot(p, u)[..., None] * u
    # a pole along the chain axis gives no bend plane: fall back to any perpendicular
    weak = norm(v) < 1e-6
    if np.any(weak):
        alt = np.cross(u[weak], np.array([0.0, 0.0, 1.0]))
        alt2 = np.cross(u[weak], np.array([1.0, 0.0, 0.0]))
        alt = np.where((norm(alt) < 1e-6)[..., None], alt2, alt)
        v = v.copy()
        v[weak] = alt
    v = normalize(v)
    cos_a = np.clip((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    mid = root + l1 * (cos_a[..., None] * u + sin_a[..., None] * v)
    end = root + d[..., None] * u
    return mid, end


def finger_ik(
    mcp: np.ndarray, target: np.ndarray, lengths: tuple[float, float, float], dip_flex: float,
    dorsal: np.ndarray, soft_from: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three-phalanx finger mcp → pip → dip → tip reaching ``target`` with a fixed DIP flexion.

    mcp, target: (T, 3) m; lengths: proximal, middle, distal phalanx (m);
    dip_flex: flexion of the distal joint (rad, ≥ 0, towards the palm); dorsal:
    (T, 3) or (3,) direction of the back of the finger (the PIP knuckle bulges
    that way). The middle and distal phalanges act as one rigid virtual bone from
    PIP to tip, solved with :func:`two_bone_ik`; the DIP is then placed on it.
    Returns ``(pip, dip, tip)`` (T, 3) m with every phalanx at its exact length.
    ``soft_from``: as in :func:`two_bone_ik`.
    """
    l1, l2, l3 = (float(x) for x in lengths)
    if not 0.0 <= dip_flex < np.pi:
        raise KinematicsError(f"dip_flex must be in [0, pi) rad, got {dip_flex}")
    lv = float(np.sqrt(l2 * l2 + l3 * l3 + 2.0 * l2 * l3 * np.cos(dip_flex)))
    # angle between the middle phalanx and the virtual bone
    beta = float(np.arctan2(l3 * np.sin(dip_flex), l2 + l3 * np.cos(dip_flex)))
    pip, tip = two_bone_ik(mcp, target, l1, lv, dorsal, soft_from)
    u = normalize(tip - pip)
    # bend plane normal, oriented so that positive rotation about it flexes the finger palmwards
    nrm = normalize(np.cross(pip - mcp, tip - pip))
    straight = norm(nrm) < 1e-9
    if np.any(straight):
        fallback = normalize(np.cross(np.broadcast_to(dorsal, u.shape), u))
        nrm = np.where(straight[..., None], fallback, nrm)
    # the middle phalanx sits between the proximal direction and the virtual bone: rotate u back by beta
    m = apply(axis_angle(nrm, -beta), u)
    dip = pip + l2 * m
    return pip, dip, tip


def rigid(origin: np.ndarray, R: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Points given in a moving frame → parent coordinates.

    origin (T, 3), R (T, 3, 3), local (P, 3) or (T, P, 3) → (T, P, 3).
    """
    loc = np.asarray(local, dtype=np.float64)
    if loc.ndim == 2:
        return origin[:, None, :] + np.einsum("tij,pj->tpi", R, loc)
    return origin[:, None, :] + np.einsum("tij,tpj->tpi", R, loc)


def to_local(origin: np.ndarray, R: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rigid` for (T, 3) or (T, P, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 2:
        return np.einsum("tji,tj->ti", R, p - origin)
    return np.einsum("tji,tpj->tpi", R, p - origin[:, None, :])


def kabsch(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid fit ``world ≈ origin + R @ local``.

    local (P, 3) fixed points; world (T, P, 3). Returns origin (T, 3), R (T, 3, 3).
    """
    loc = np.asarray(local, dtype=np.float64)
    w = np.asarray(world, dtype=np.float64)
    lc = loc.mean(axis=0)
    wc = w.mean(axis=1)
    H = np.einsum("pi,tpj->tij", loc - lc, w - wc[:, None, :])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("tij,tjk->tik", U, Vt).transpose(0, 2, 1)))
    Dm = np.zeros_like(H)
    Dm[:, 0, 0] = 1.0
    Dm[:, 1, 1] = 1.0
    Dm[:, 2, 2] = d
    R = np.einsum("tji,tjk,tlk->til", Vt, Dm, U)
    origin = wc - apply(R, lc)
    return origin, R
