"""Violin and bow geometry (DESIGN.md §8 reference numbers) and the string coordinates on them.

The violin's own frame, in metres: origin at the endpin (bottom of the body on
its centre line, at the level of the top's rim); local axes, right-handed:
``x`` = ``b`` across the strings from the G side to the E side, ``y`` = ``a``
from the endpin towards the scroll, ``z`` = ``n`` out of the top (the side the
strings face). Local coordinates are ``(l, s, h)``; the identity rotation is a
violin pointing straight ahead (+y) with its top up and the E string on the
right. ``R`` of a :class:`ViolinPose` has the columns b, a, n.

Strings are addressed by a continuous *string level* σ: 0 = E, 1 = A, 2 = D,
3 = G (the label codes); fractional σ lie between strings (a double stop or a
bow on two strings). At the bridge and at the nut the strings lie on an arc;
the angle between adjacent strings seen from the arc's centre is
:data:`BOW_PLANE_STEP_RAD`, which is also how far the bow's plane turns about
the string axis from one string to the next. Position along a string is ``x``,
the distance from the nut (0 … :data:`STRING_LENGTH` at the bridge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.fingering import FINGER_SPANS_ST, INDEX_NOMINAL_ST
from models.instrument import (  # noqa: F401  (re-exported: the estimate and the numbers it shares)
    BODY_LENGTH,
    BOW_AIM_H,
    BOW_AIM_S,
    BOW_LENGTH,
    BOW_POINT_NAMES,
    BRIDGE_S,
    ESTIMATE_CHIN_DROP,
    ESTIMATE_CHIN_FORWARD,
    ESTIMATE_ROLL_RAD,
    NUT_S,
    STOP_LENGTH,
    STRING_HEIGHT_BRIDGE,
    STRING_HEIGHT_NUT,
    STRING_LENGTH,
    VIOLIN_LENGTH,
    VIOLIN_POINT_NAMES,
    VIOLIN_POINTS_LOCAL,
    estimate_from_joints,
)

from . import kinematics as K

# ----------------------------------------------------------------- violin, m ---
NECK_HEEL_X = NUT_S - BODY_LENGTH  # 0.133: the neck meets the body, distance from the nut
FINGERBOARD_LENGTH = 0.270  # from the nut; its end is 58 mm before the bridge
STRING_SPACING_BRIDGE = 0.011  # adjacent strings at the bridge (E to G 33 mm)
STRING_SPACING_NUT = 0.0055  # adjacent strings at the nut (E to G 16.5 mm)
BOW_PLANE_STEP_RAD = np.deg2rad(13.0)  # bow-plane rotation between adjacent strings (12–15°)
NECK_HALF_WIDTH_NUT = 0.0118  # half the neck's width at the nut (23.5 mm) …
NECK_HALF_WIDTH_HEEL = 0.0135  # … and where it meets the body (27 mm)
NECK_DEPTH_NUT = 0.019  # fingerboard surface to the back of the neck, at the nut …
NECK_DEPTH_HEEL = 0.023  # … and at the heel
FINGERBOARD_HALF_WIDTH_END = 0.021  # the fingerboard widens to 42 mm at its end …
FINGERBOARD_THICKNESS = 0.006  # … where it stands free over the body
STRING_CLEARANCE_NUT, STRING_CLEARANCE_END = 0.0005, 0.005  # string above the fingerboard
TOP_ARCH = 0.012  # the top's arching above the rim plane
RIB_HEIGHT = 0.031  # depth of the body from the top's rim to the back's rim
BODY_OUTLINE = np.array([  # (distance from the endpin along the body, half width), m
    (0.0, 0.0), (0.015, 0.068), (0.065, 0.101), (0.125, 0.094), (0.152, 0.070), (0.185, 0.055),
    (0.218, 0.072), (0.280, 0.083), (0.328, 0.064), (0.356, 0.0),
])
CHINREST_LOCAL = np.array([-0.045, 0.040, 0.030])  # chin cup centre (l, s, h): lower bout, G side
N_STRINGS = 4

# ------------------------------------------------------------------- bow, m ---
BOW_HAIR_LENGTH = 0.65  # frog end of the hair → tip end
FROG_STICK_HEIGHT = 0.019  # hair → stick axis at the frog

# --------------------------------------------------- left hand positions, semitones ---
# index finger of position 1st..12th above the open string: the fingering planner's table
POSITION_INDEX_ST = np.asarray(INDEX_NOMINAL_ST, dtype=np.float64)
# where fingers 0..4 stand above the index in a position, semitones (middle of the planner's spans)
FINGER_NOMINAL_ST = np.array([0.0] + [float(np.mean(list(FINGER_SPANS_ST[f]))) for f in (1, 2, 3, 4)])


def stop_distance(semitones: np.ndarray | float) -> np.ndarray:
    """Distance (m) from the nut of the stop ``semitones`` above the open string: L·(1 − 2^(−n/12))."""
    return STRING_LENGTH * (1.0 - np.power(2.0, -np.asarray(semitones, dtype=np.float64) / 12.0))


def semitones_at(x: np.ndarray | float) -> np.ndarray:
    """Inverse of :func:`stop_distance`: semitones above the open string of a stop x m from the nut."""
    xx = np.clip(np.asarray(x, dtype=np.float64), 0.0, STRING_LENGTH * 0.999)
    return -12.0 * np.log2(1.0 - xx / STRING_LENGTH)


def metres_per_semitone(x: np.ndarray | float) -> np.ndarray:
    """d(stop distance)/d(semitones) at x m from the nut, m per semitone (≈ 18 mm at the nut)."""
    return (STRING_LENGTH - np.asarray(x, dtype=np.float64)) * np.log(2.0) / 12.0


def position_index_semitones(position: np.ndarray | int) -> np.ndarray:
    """Position code 0..11 (1st..12th) → semitones of the index finger above the open string."""
    p = np.asarray(position)
    if np.any((p < 0) | (p >= POSITION_INDEX_ST.size)):
        raise ValueError(f"position codes must be 0..{POSITION_INDEX_ST.size - 1}, got {p}")
    return POSITION_INDEX_ST[p]


def string_spacing(x: np.ndarray) -> np.ndarray:
    """Distance (m) between adjacent strings at x (m from the nut)."""
    f = np.clip(x / STRING_LENGTH, 0.0, 1.0)
    return STRING_SPACING_NUT + (STRING_SPACING_BRIDGE - STRING_SPACING_NUT) * f


def _string_height(x: np.ndarray) -> np.ndarray:
    f = np.clip(x / STRING_LENGTH, 0.0, 1.0)
    return STRING_HEIGHT_NUT + (STRING_HEIGHT_BRIDGE - STRING_HEIGHT_NUT) * f


def neck_half_width(x: np.ndarray | float) -> np.ndarray:
    """Half the neck's width (m) at x m from the nut (constant beyond the heel)."""
    f = np.clip(np.asarray(x, dtype=np.float64) / NECK_HEEL_X, 0.0, 1.0)
    return NECK_HALF_WIDTH_NUT + (NECK_HALF_WIDTH_HEEL - NECK_HALF_WIDTH_NUT) * f


def penetration(local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How deep violin-local points (..., 3) (l, s, h) lie inside the instrument, m (negative: outside).

    Returns (body, neck): the body as a box under the top's arch within the outline; the neck and the
    fingerboard (the neck down to the heel, the fingerboard on over the body) under the strings.
    """
    q = np.asarray(local, dtype=np.float64)
    l, s, h = q[..., 0], q[..., 1], q[..., 2]
    hw = np.interp(s, BODY_OUTLINE[:, 0], BODY_OUTLINE[:, 1], left=0.0, right=0.0)
    body = np.minimum.reduce([hw - np.abs(l), TOP_ARCH - h, h + RIB_HEIGHT])
    body = np.where((s > 0.0) & (s < BODY_LENGTH), body, -1.0)
    x = NUT_S - s
    xc = np.clip(x, 0.0, STRING_LENGTH)
    f = np.clip(xc / FINGERBOARD_LENGTH, 0.0, 1.0)
    board = _string_height(xc) - (STRING_CLEARANCE_NUT + (STRING_CLEARANCE_END - STRING_CLEARANCE_NUT) * f)
    on_neck = x <= NECK_HEEL_X
    width = np.where(on_neck, neck_half_width(xc),
                     NECK_HALF_WIDTH_HEEL + (FINGERBOARD_HALF_WIDTH_END - NECK_HALF_WIDTH_HEEL)
                     * np.clip((xc - NECK_HEEL_X) / (FINGERBOARD_LENGTH - NECK_HEEL_X), 0.0, 1.0))
    neck_depth = NECK_DEPTH_NUT + (NECK_DEPTH_HEEL - NECK_DEPTH_NUT) * np.clip(xc / NECK_HEEL_X, 0.0, 1.0)
    depth = np.where(on_neck, neck_depth, FINGERBOARD_THICKNESS)
    neck = np.minimum.reduce([width - np.abs(l), board - h, h - (board - depth)])
    neck = np.where((x >= 0.0) & (x <= FINGERBOARD_LENGTH), neck, -1.0)
    return body, neck


def string_angle(sigma: np.ndarray | float) -> np.ndarray:
    """String level σ (0 = E … 3 = G) → angle (rad) on the arc from the top normal towards the E side."""
    return (1.5 - np.asarray(sigma, dtype=np.float64)) * BOW_PLANE_STEP_RAD


def string_local(sigma: np.ndarray | float, x: np.ndarray | float, lift: np.ndarray | float = 0.0
                 ) -> np.ndarray:
    """Point on string level σ at x m from the nut, ``lift`` m off the string along its outward normal.

    sigma, x, lift broadcast to shape S → local (l, s, h) coordinates (S, 3) m.
    """
    sg, xx, lf = np.broadcast_arrays(np.asarray(sigma, dtype=np.float64), np.asarray(x, dtype=np.float64),
                                     np.asarray(lift, dtype=np.float64))
    th = string_angle(sg)
    radius = string_spacing(xx) / BOW_PLANE_STEP_RAD
    h_top = _string_height(xx)
    r = radius + lf
    out = np.empty(sg.shape + (3,))
    out[..., 0] = r * np.sin(th)
    out[..., 1] = NUT_S - xx
    out[..., 2] = h_top - radius + r * np.cos(th)
    return out


def string_normal_local(sigma: np.ndarray) -> np.ndarray:
    """Outward normal of the string arc at level σ (the side a bow or finger comes from), local (S, 3)."""
    th = string_angle(sigma)
    out = np.zeros(np.shape(th) + (3,))
    out[..., 0] = np.sin(th)
    out[..., 2] = np.cos(th)
    return out


def bow_direction_local(sigma: np.ndarray) -> np.ndarray:
    """Bow hair direction frog → tip on string level σ: the arc's tangent towards the G side, local (S, 3)."""
    th = string_angle(sigma)
    out = np.zeros(np.shape(th) + (3,))
    out[..., 0] = -np.cos(th)
    out[..., 2] = np.sin(th)
    return out


@dataclass
class ViolinPose:
    """The violin's frame over time: ``origin`` (T, 3) m (the endpin), ``R`` (T, 3, 3) columns b, a, n."""

    origin: np.ndarray
    R: np.ndarray

    def point(self, local: np.ndarray) -> np.ndarray:
        """Local (T, 3) or (3,) → world (T, 3)."""
        loc = np.broadcast_to(np.asarray(local, dtype=np.float64), self.origin.shape)
        return self.origin + K.apply(self.R, loc)

    def vector(self, local: np.ndarray) -> np.ndarray:
        """Local direction (T, 3) or (3,) → world direction (T, 3)."""
        loc = np.broadcast_to(np.asarray(local, dtype=np.float64), self.origin.shape)
        return K.apply(self.R, loc)

    def points(self) -> np.ndarray:
        """The reported points scroll, nut, bridge, endpin → (T, 4, 3) m."""
        return K.rigid(self.origin, self.R, VIOLIN_POINTS_LOCAL)

    def string_point(self, sigma: np.ndarray, x: np.ndarray, lift: np.ndarray | float = 0.0) -> np.ndarray:
        """World point (T, 3) on string level σ (T,) at x (T,) m from the nut, ``lift`` m above it."""
        return self.point(string_local(sigma, x, lift))


def violin_pose_from_points(points: np.ndarray) -> ViolinPose:
    """The violin frame from reported points (T, 4, 3) (scroll, nut, bridge, endpin), by a rigid fit."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 3):
        raise ValueError(f"expected violin points of shape (T, 4, 3), got {p.shape}")
    origin, R = K.kabsch(VIOLIN_POINTS_LOCAL, p)
    return ViolinPose(origin, R)


def string_point_world(violin_points: np.ndarray, string: np.ndarray, pitch_semitones: np.ndarray
                       ) -> np.ndarray:
    """Where a note is stopped, from reported violin points.

    violin_points (T, 4, 3) m, string (T,) codes, semitones above the open string (T,) → (T, 3) m.
    """
    pose = violin_pose_from_points(violin_points)
    return pose.string_point(np.asarray(string, dtype=np.float64), stop_distance(pitch_semitones))
