"""The violin and bow of a pose that came without them, estimated from the joints alone.

The violin's reference numbers (DESIGN.md §8) that the estimate needs, and ONE estimate, :func:`props`
(the violin's and the bow's pose: position, rotation, and their points), shared by the procedural
violinist (``offline_train.dataset.violinist.instrument``, which re-exports the numbers), the preview and
``syncviolin render`` (``realtime.preview``, by :func:`estimate_from_joints`), the OSC streams
(``/syncviolin/violin``, ``/syncviolin/bow``, the VMC trackers) and the browser viewer (whose server puts
the props into every frame it pushes; the page draws them, it estimates nothing).

The violin's own frame, in metres: origin at the endpin; local axes ``b`` across the strings (G side
→ E side), ``a`` from the endpin towards the scroll, ``n`` out of the top; local coordinates
``(l, s, h)``. As a prop (the pose :func:`props` gives): origin at the endpin, +x = b (towards the E
string), +y = a (towards the scroll), +z = n (out of the top), right-handed in the native frame.

The bow as a prop: origin at the frog end of the hair, +y along the hair towards the tip, +z from the
hair towards the stick (the violin's n made square to the bow: away from the strings), +x = y × z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .humanoid import cross_nb, quat_of_matrix_nb

# ----------------------------------------------------------------- violin, m ---
VIOLIN_LENGTH = 0.59  # endpin → scroll tip
BODY_LENGTH = 0.356
STRING_LENGTH = 0.328  # vibrating length, nut → bridge
STOP_LENGTH = 0.195  # top edge of the body → bridge
BRIDGE_S = BODY_LENGTH - STOP_LENGTH  # 0.161: bridge, from the endpin along a
NUT_S = BRIDGE_S + STRING_LENGTH  # 0.489: nut, from the endpin
STRING_HEIGHT_BRIDGE = 0.033  # middle of the string arc above the rim plane, at the bridge
STRING_HEIGHT_NUT = 0.024  # … at the nut

# points reported per frame, in this order (DESIGN.md/preview: scroll, nut, bridge, endpin)
VIOLIN_POINT_NAMES = ("scroll", "nut", "bridge", "endpin")
VIOLIN_POINTS_LOCAL = np.array([  # (l, s, h)
    [0.0, VIOLIN_LENGTH, 0.020],  # scroll tip
    [0.0, NUT_S, STRING_HEIGHT_NUT],  # nut, middle of the strings
    [0.0, BRIDGE_S, STRING_HEIGHT_BRIDGE],  # bridge top, middle of the strings
    [0.0, 0.0, 0.0],  # endpin
])

# ------------------------------------------------------------------- bow, m ---
BOW_LENGTH = 0.75
BOW_POINT_NAMES = ("frog", "tip")  # the two ends of the hair, reported per frame in this order

# ---------------------------------------------------- estimated from joints ---
ESTIMATE_ROLL_RAD = np.deg2rad(25.0)  # the violin rolled about its long axis, G side up
ESTIMATE_CHIN_DROP, ESTIMATE_CHIN_FORWARD = 0.01, 0.02  # m: the endpin under the jaw
BOW_AIM_S, BOW_AIM_H = 0.20, 0.04  # m: the bow crosses the strings here (along the violin, above the top)


def _estimate_numpy(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimate_from_joints` in numpy, vectorised over frames: the reference the compiled kernel of
    :func:`props` matches (the tests compare them).

    The endpin under the jaw (the neck joint, at the
    left shoulder's height less 1 cm, 2 cm forward), the long axis towards the
    left index knuckle, rolled 25° G side up; the bow from the frog between the
    right thumb and index knuckle through the string line between bridge and
    fingerboard (:data:`BOW_AIM_S`, :data:`BOW_AIM_H`).

    joints (T, 75, 3) m native frame → violin points (T, 4, 3) (scroll, nut,
    bridge, endpin) and bow points (T, 2, 3) (frog, tip), float32.
    """
    from models.skeleton import INDEX

    j = np.asarray(joints)  # only the joints used are taken to float64 (a long take: no copy of it all)
    if j.ndim != 3 or j.shape[2] != 3:
        raise ValueError(f"expected joints of shape (T, 75, 3), got {j.shape}")

    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)

    at = {name: j[:, INDEX[name]].astype(np.float64) for name in ("neck", "l_shoulder", "r_shoulder",
                                                                 "l_index_mcp", "r_thumb_ip", "r_index_mcp")}
    up = np.array([0.0, 0.0, 1.0])
    fwd = unit(np.cross(up, unit(at["r_shoulder"] - at["l_shoulder"])))
    chin = np.stack([at["neck"][:, 0], at["neck"][:, 1], at["l_shoulder"][:, 2] - ESTIMATE_CHIN_DROP], -1)
    chin = chin + ESTIMATE_CHIN_FORWARD * fwd
    a = unit(at["l_index_mcp"] - chin)
    n0 = unit(up - (a @ up)[:, None] * a)
    b0 = np.cross(a, n0)
    c, s = np.cos(ESTIMATE_ROLL_RAD), np.sin(ESTIMATE_ROLL_RAD)
    b, n = b0 * c - n0 * s, b0 * s + n0 * c
    R = np.stack([b, a, n], -1)  # (T, 3, 3), columns b, a, n
    violin = chin[:, None] + np.einsum("tij,pj->tpi", R, VIOLIN_POINTS_LOCAL)
    frog = 0.5 * (at["r_thumb_ip"] + at["r_index_mcp"])
    bow_dir = unit(chin + BOW_AIM_S * a + BOW_AIM_H * n - frog)
    bow = np.stack([frog, frog + BOW_LENGTH * bow_dir], 1)
    return violin.astype(np.float32), bow.astype(np.float32)


# ---------------------------------------------------------------- the one estimate, compiled
_USED = ("neck", "l_shoulder", "r_shoulder", "l_index_mcp", "r_thumb_ip", "r_index_mcp")


def _used_index() -> np.ndarray:
    from models.skeleton import INDEX

    return np.array([INDEX[n] for n in _USED], np.int64)


_USED_INDEX = _used_index()


@dataclass
class Props:
    """The violin and the bow over T frames, native frame (metres; module docstring for the props' axes).

    violin_position (T, 3): the endpin; violin_rotation (T, 4) unit quaternions (x, y, z, w), w ≥ 0: the
    prop's axes in the world; violin (T, 4, 3) its points scroll, nut, bridge, endpin
    (:data:`VIOLIN_POINT_NAMES`). bow_position (T, 3): the frog; bow_rotation (T, 4); bow (T, 2, 3) frog,
    tip (:data:`BOW_POINT_NAMES`). All float64."""

    violin_position: np.ndarray
    violin_rotation: np.ndarray
    bow_position: np.ndarray
    bow_rotation: np.ndarray
    violin: np.ndarray
    bow: np.ndarray


@numba.njit(cache=True, nogil=True)
def _unit_nb(v):  # pragma: no cover - compiled
    n = max(np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-9)
    v[0], v[1], v[2] = v[0] / n, v[1] / n, v[2] / n


@numba.njit(cache=True, nogil=True)
def _props_nb(J, local, roll, drop, forward, aim_s, aim_h, bow_len,
              vpos, vrot, bpos, brot, vpts, bpts):  # pragma: no cover - compiled
    """J (T, 6, 3) the joints of _USED → the outputs (:class:`Props`), frame by frame."""
    cr, sr = np.cos(roll), np.sin(roll)
    right, fwd, chin, a, n0, b0 = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    frog, y, z, x = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    R = np.empty((3, 3))
    for t in range(J.shape[0]):
        neck, ls, rs, lidx, rthumb, ridx = J[t, 0], J[t, 1], J[t, 2], J[t, 3], J[t, 4], J[t, 5]
        for m in range(3):
            right[m] = rs[m] - ls[m]
        _unit_nb(right)
        fwd[0], fwd[1], fwd[2] = -right[1], right[0], 0.0  # up × right
        _unit_nb(fwd)
        chin[0] = neck[0] + forward * fwd[0]
        chin[1] = neck[1] + forward * fwd[1]
        chin[2] = ls[2] - drop + forward * fwd[2]
        for m in range(3):
            a[m] = lidx[m] - chin[m]
        _unit_nb(a)
        n0[0], n0[1], n0[2] = -a[2] * a[0], -a[2] * a[1], 1.0 - a[2] * a[2]  # up, square to a
        _unit_nb(n0)
        cross_nb(a, n0, b0)
        for m in range(3):
            R[m, 0] = b0[m] * cr - n0[m] * sr  # b
            R[m, 1] = a[m]
            R[m, 2] = b0[m] * sr + n0[m] * cr  # n
        quat_of_matrix_nb(R, vrot[t])
        for m in range(3):
            vpos[t, m] = chin[m]
        for p in range(local.shape[0]):
            for m in range(3):
                vpts[t, p, m] = (chin[m] + R[m, 0] * local[p, 0] + R[m, 1] * local[p, 1]
                                 + R[m, 2] * local[p, 2])
        for m in range(3):
            frog[m] = 0.5 * (rthumb[m] + ridx[m])
            y[m] = chin[m] + aim_s * R[m, 1] + aim_h * R[m, 2] - frog[m]
        _unit_nb(y)
        k = R[0, 2] * y[0] + R[1, 2] * y[1] + R[2, 2] * y[2]
        for m in range(3):
            z[m] = R[m, 2] - k * y[m]
        if z[0] * z[0] + z[1] * z[1] + z[2] * z[2] < 1e-12:  # the bow along the violin's normal: world up
            k = y[2]
            z[0], z[1], z[2] = -k * y[0], -k * y[1], 1.0 - k * y[2]
        _unit_nb(z)
        cross_nb(y, z, x)
        for m in range(3):
            R[m, 0], R[m, 1], R[m, 2] = x[m], y[m], z[m]
            bpos[t, m] = frog[m]
            bpts[t, 0, m] = frog[m]
            bpts[t, 1, m] = frog[m] + bow_len * y[m]
        quat_of_matrix_nb(R, brot[t])


@numba.njit(cache=True, nogil=True)
def props_frame_nb(J, vpos, vrot, bpos, brot, vpts, bpts):  # pragma: no cover - compiled
    """:func:`props` for compiled callers (``realtime.osc.encode``): J (T, 6, 3) float64, the joints of
    ``_USED`` (:data:`USED_INDEX`), into the outputs of :class:`Props` (T, …) float64, this module's
    constants built in."""
    _props_nb(J, VIOLIN_POINTS_LOCAL, ESTIMATE_ROLL_RAD, ESTIMATE_CHIN_DROP, ESTIMATE_CHIN_FORWARD, BOW_AIM_S,
              BOW_AIM_H, BOW_LENGTH, vpos, vrot, bpos, brot, vpts, bpts)


USED_INDEX = _USED_INDEX  # the joints the props are estimated from, in the order props_frame_nb takes them


def props(joints: np.ndarray) -> Props:
    """The violin's and the bow's pose from the joints: (T, 75, 3) or (75, 3) native metres → :class:`Props`
    (always with a frame axis). The estimate of :func:`estimate_from_joints` (its docstring), with the
    props' rotations (module docstring for their axes). Compiled (numba): a frame costs a few µs."""
    j = np.asarray(joints)
    if j.ndim == 2:
        j = j[None]
    if j.ndim != 3 or j.shape[1:] != (75, 3):
        raise ValueError(f"expected joints of shape (T, 75, 3) or (75, 3), got {np.shape(joints)}")
    J = np.ascontiguousarray(j[:, _USED_INDEX], np.float64)
    T = len(J)
    out = Props(np.empty((T, 3)), np.empty((T, 4)), np.empty((T, 3)), np.empty((T, 4)),
                np.empty((T, len(VIOLIN_POINTS_LOCAL), 3)), np.empty((T, 2, 3)))
    _props_nb(J, VIOLIN_POINTS_LOCAL, ESTIMATE_ROLL_RAD, ESTIMATE_CHIN_DROP, ESTIMATE_CHIN_FORWARD, BOW_AIM_S,
              BOW_AIM_H, BOW_LENGTH, out.violin_position, out.violin_rotation, out.bow_position,
              out.bow_rotation, out.violin, out.bow)
    return out


def estimate_from_joints(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The violin and the bow of a pose that came without them (a stream), from the joints alone: the points
    of :func:`props`.

    The endpin under the jaw (the neck joint, at the left shoulder's height less 1 cm, 2 cm forward), the
    long axis towards the left index knuckle, rolled 25° G side up; the bow from the frog between the right
    thumb and index knuckle through the string line between bridge and fingerboard (:data:`BOW_AIM_S`,
    :data:`BOW_AIM_H`).

    joints (T, 75, 3) m native frame → violin points (T, 4, 3) (scroll, nut, bridge, endpin) and bow points
    (T, 2, 3) (frog, tip), float32.
    """
    j = np.asarray(joints)
    if j.ndim != 3 or j.shape[2] != 3:
        raise ValueError(f"expected joints of shape (T, 75, 3), got {j.shape}")
    p = props(j)
    return p.violin.astype(np.float32), p.bow.astype(np.float32)
