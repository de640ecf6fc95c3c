"""The violin and bow of a pose that came without them, estimated from the joints alone.

The violin's reference numbers (DESIGN.md §8) that the estimate needs, and :func:`estimate_from_joints`,
shared by the procedural violinist (``offline_train.dataset.violinist.instrument``, which re-exports
them), the preview and ``syncviolin render`` (``realtime.preview``). The browser viewer draws the same
estimate in JavaScript (``realtime/viewer/static/viewer.js``, ``estimateInstrument``).

The violin's own frame, in metres: origin at the endpin; local axes ``b`` across the strings (G side
→ E side), ``a`` from the endpin towards the scroll, ``n`` out of the top; local coordinates
``(l, s, h)``.
"""

from __future__ import annotations

import numpy as np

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


def estimate_from_joints(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The violin and the bow of a pose that came without them (a stream), from the joints alone.

    The same estimate the browser viewer draws (``realtime/viewer/static/viewer.js``,
    ``estimateInstrument``): the endpin under the jaw (the neck joint, at the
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
