"""Left hand and arm: hand position along the neck, fingers on the strings, vibrato, shifts.

The hand frame is placed from the position label: the base of the index finger
touches the E-side edge of the neck at the position's place (the index stop of
the fingering planner's table, :data:`instrument.POSITION_INDEX_ST`), and the
hand turns over the violin's shoulder in high positions. Every finger is
solved by IK to a target: the pressed finger's pad on the string at the note's
stop ``L·(1 − 2^(−n/12))``, the others hovering over their places in the
position. Shifts are min-jerk moves of 50–200 ms that arrive on the new note
(using the gap before it and at most 50 ms + 10 ms per semitone of the note
before; 30 ms where fast notes leave no more). Vibrato moves the pressed
fingertip along the string by exactly the note's pitch deviation in metres,
``depth · w(t) · sin(2π · rate · (t − start − vibrato_onset))`` semitones
(+ sharper, towards the bridge; ``w`` the audio renderer's envelope), and the
hand and wrist with it, scaled by the performer's vibrato width. The elbow
(two-bone IK) swings to the right under the violin for lower strings and higher
positions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from models import labels as L
from offline_train.dataset.planner import (
    ARTIFICIAL_HARMONIC_ST,
    ARTIFICIAL_TOUCH_ST,
    NATURAL_HARMONIC_TOUCH_ST,
)
from offline_train.dataset.render import VIBRATO_FADE_IN_S, VIBRATO_FADE_OUT_S

from . import hands
from . import instrument as V
from . import kinematics as K
from .body import BodyPose
from .performers import Performer
from .timeline import NoteTable, keyframes, min_jerk

OPEN_MIDI = np.array([L.OPEN_STRING_MIDI[s] for s in range(V.N_STRINGS)])
MIN_STOP_ST = 0.5  # a stop is at least this far above the open string (annotation slips)
MAX_STOP_ST = 31.0
HAND_SLACK_ST = 2.0  # the hand follows the note when it lies further than this from the position's frame

# ---------------------------------------------------------------- timing, s ---
SHIFT_BASE_S, SHIFT_PER_ST_S = 0.06, 0.012  # shift duration = base + per semitone …
SHIFT_MIN_S, SHIFT_MAX_S = 0.05, 0.20  # … within these bounds (DESIGN.md §8)
SHIFT_FLOOR_S = 0.03  # when the notes leave less time than SHIFT_MIN_S …
SHIFT_PEAK_MPS = 1.2  # … but no shift peaks faster than this (a long shift then leaves its note earlier)
SHIFT_SHARE = 0.5  # a shift takes the gap before the note plus at most this share of the previous note …
SHIFT_STEAL_S, SHIFT_STEAL_PER_ST_S = 0.05, 0.01  # … and at most this long of it (+ per semitone)
STRING_MOVE_S = 0.10  # the hand's turn towards another string
FINGER_DROP_S, FINGER_LIFT_S = 0.045, 0.05
FINGER_HOLD_GAP_S = 0.06  # the same finger on the same stop again within this stays down
FINGER_HOP_DEPTH = 0.55  # the same finger to another string without a gap: lifts to this press weight
# a finger goes down to the string or up from it at most this fast, m/s (the way between its hovering and
# its pressed place): where the notes leave a drop, a lift or a hop less time than its way needs (fast
# passages, crossings of several strings), the finger lands late instead of crossing in one frame (where its
# bones turned by up to 100° from one frame to the next)
FINGER_SPEED_MPS = 0.35
THUMB_SPEED_MPS = 1.2  # the thumb along its path beside and under the neck
# the hand's turn over the violin's shoulder (38° from the low positions to the high ones) and the knuckles'
# rise over the bout (44 mm) go at most this share of their way a second: a fast shift through them no
# longer turns the hand by 20° or lifts the knuckles by 1 cm in one frame
HAND_TURN_RATE = 12.0
# metres per unit of the fingertip's string coordinates (string level, distance from the nut, lift) for its
# speed limit: a string level counts as the strings' spacing where the hand mostly plays (a constant, so
# that a shift alone does not move a finger's string level)
_STRING_METRIC = np.array([0.0065, 1.0, 1.0])
# vibrato: the audio renderer's fades (offline_train.dataset.render), so the fingertip follows the
# sounding pitch

# ------------------------------------------------------------- geometry, m ---
PAD_LIFT = 0.004  # fingertip joint above the free string when pressing (pad thickness − string travel)
HOVER_LIFT = 0.013  # idle fingers above the strings
ANCHOR_OUT = 0.0220  # index knuckle outside the neck's E edge
ANCHOR_BACK = 0.0126  # index knuckle towards the nut from the index stop
ANCHOR_BELOW = 0.0  # index knuckle below the string plane
ANCHOR_STRING_UP = 0.0003  # index knuckle rises per string towards G (the hand wraps further over)
# high positions (distances of the hand from the nut, m): the hand first turns so the wrist swings out round
# the upper bout's rib, then the knuckles rise over the bout
TURN_START_X, TURN_END_X = 0.030, 0.109
RISE_START_X, RISE_END_X = 0.068, 0.135
HIGH_ANCHOR_UP = 0.040  # the knuckles rise over the fingerboard in high positions
HIGH_ANCHOR_OUT = 0.0
# hand orientation in violin-local (l, s, h) coordinates: finger direction and the knuckle line
# (pinky → index) before the lean below. These, the anchor offsets and the high-position ranges above were
# fitted together so that, for 1.55–1.90 m performers in every position and on every string, the fingers
# reach their stops at 0.27–0.97 of their length, the wrist deviates < 20° and bends < 38°, no joint enters
# the neck, the palm meets the upper bout's rib by ≈ 1 cm at most in high positions, and the wrist comes
# ≥ 6 mm closer to the shoulder with every position up to the 9th.
HAND_F_LOW, HAND_R_LOW = np.array([-0.363, 0.20, 0.95]), np.array([0.0, 1.0, 0.0])
HAND_F_HIGH, HAND_R_HIGH = np.array([-1.100, 0.10, 0.70]), np.array([0.0, 1.0, 0.0])
# fingers leaned towards the scroll in the palm's plane, in line with the forearm that comes up from
# under the violin (the wrist stays nearly straight)
HAND_LEAN_LOW_RAD, HAND_LEAN_HIGH_RAD = np.deg2rad(33.2), np.deg2rad(48.8)
HAND_STRING_TURN_RAD = np.deg2rad(3.0)  # hand turns about the neck per string towards G
THUMB_BELOW = 0.013  # thumb tip below the string plane, on the G side of the neck …
THUMB_PAD = 0.007  # … its joint this far off the neck's side (the pad between)
THUMB_AHEAD = 0.004  # thumb tip towards the scroll from the index knuckle
THUMB_HIGH = np.array([-0.006, 0.0, -0.038])  # high positions: under the neck at the heel (l, Δs, h)
DIP_FLEX = {"index": 0.35, "middle": 0.35, "ring": 0.35, "pinky": 0.30}
THUMB_POLE = np.array([-0.8, 0.3, 0.3])  # in hand-frame (f, r, k) coordinates

# ------------------------------------------------------------------ elbow ---
ELBOW_BASE_RAD = np.deg2rad(20.0)  # left elbow swivel from straight down towards the right
ELBOW_HIGH_RAD = np.deg2rad(16.0)  # extra swing in high positions
SHOULDER_RAISE_RAD = np.deg2rad(6.0)  # left shoulder lifted under the violin
SHOULDER_FORWARD_RAD = np.deg2rad(8.0)


@dataclass
class LeftPlan:
    """Left-hand plan at frame times (T frames)."""

    hand_st: np.ndarray  # (T,) index-finger place of the hand, semitones above the open string
    hand_sigma: np.ndarray  # (T,) string level the hand is turned to
    press: np.ndarray  # (T, 4) press weight of fingers 1..4 (1 = on the string)
    loc_st: np.ndarray  # (T, 4) where each finger presses, semitones above the open string
    loc_sigma: np.ndarray  # (T, 4) on which string level
    vib_m: np.ndarray  # (T,) the pressed fingertip's vibrato along the string, m (+ towards the bridge)
    t: np.ndarray  # (T,) the frame times, s


def _raised_cosine(u: np.ndarray) -> np.ndarray:
    x = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def stop_semitones(tab: NoteTable) -> np.ndarray:
    """(N,) semitones above the open string where each note's finger touches (stopped or harmonic)."""
    semis = (tab.pitch - OPEN_MIDI[tab.string]).astype(np.float64)
    nominal = V.POSITION_INDEX_ST[tab.position] + V.FINGER_NOMINAL_ST[tab.finger]
    out = semis.copy()
    for i in np.flatnonzero(tab.harmonic == 1):
        touches = NATURAL_HARMONIC_TOUCH_ST.get(int(semis[i]))
        out[i] = nominal[i] if not touches else min(touches, key=lambda x: abs(x - nominal[i]))
    art = tab.harmonic == 2
    base = semis - ARTIFICIAL_HARMONIC_ST
    out[art] = np.where(tab.finger[art] <= 1, base[art], base[art] + ARTIFICIAL_TOUCH_ST)
    return np.clip(out, MIN_STOP_ST, MAX_STOP_ST)


def _shift_durations(starts: np.ndarray, prev_ends: np.ndarray, prev_starts: np.ndarray, delta_st: np.ndarray,
                     scale: float, from_st: np.ndarray) -> np.ndarray:
    """Shift durations (N,) s for shifts of ``delta_st`` (N,) semitones from ``from_st`` (N,) semitones above
    the open string, arriving at ``starts``."""
    want = np.clip((SHIFT_BASE_S + SHIFT_PER_ST_S * np.abs(delta_st)) * scale, SHIFT_MIN_S, SHIFT_MAX_S)
    gap = np.maximum(starts - prev_ends, 0.0)
    known = np.isfinite(prev_starts)
    prev_dur = np.where(known, np.where(known, prev_ends, 0.0) - np.where(known, prev_starts, 0.0), np.inf)
    steal = np.minimum(SHIFT_STEAL_S + SHIFT_STEAL_PER_ST_S * np.abs(delta_st),
                       SHIFT_SHARE * np.maximum(prev_dur, 0.0))
    way = np.abs(V.stop_distance(from_st + delta_st) - V.stop_distance(from_st))
    # a min-jerk move of D in T peaks at 1.875 D / T
    return np.maximum(np.minimum(want, gap + steal), np.maximum(SHIFT_FLOOR_S, 1.875 * way / SHIFT_PEAK_MPS))


def plan_left(t: np.ndarray, tab: NoteTable, performer: Performer) -> LeftPlan:
    """Plan the left hand at frame times ``t`` (T,) s from the notes (pizzicato notes are stopped too)."""
    T = t.size
    st = performer.style
    stopped = tab.finger > 0
    stop_st = stop_semitones(tab)
    # --- hand place per stopped event (mean over a double stop's stopped notes)
    fit = stop_st - V.FINGER_NOMINAL_ST[tab.finger]
    nominal = V.POSITION_INDEX_ST[tab.position].astype(np.float64)
    hand_note = np.clip(nominal, fit - HAND_SLACK_ST, fit + HAND_SLACK_ST)
    ev = tab.event
    w = stopped.astype(np.float64)
    cnt = np.bincount(ev, weights=w, minlength=tab.n_events)
    has = cnt > 0
    ev_hand = np.bincount(ev, weights=w * hand_note, minlength=tab.n_events)[has] / cnt[has]
    ev_sigma = np.bincount(ev, weights=w * tab.string, minlength=tab.n_events)[has] / cnt[has]
    first = tab.event_first()[has]
    ev_start = tab.start[first]
    ev_end = np.array([tab.end[ev == e].max() for e in np.flatnonzero(has)]) if has.any() else np.zeros(0)
    if ev_hand.size:
        prev_end = np.concatenate([[-np.inf], ev_end[:-1]])
        prev_start = np.concatenate([[-np.inf], ev_start[:-1]])
        d_st = np.diff(np.concatenate([[ev_hand[0]], ev_hand]))
        dur = _shift_durations(ev_start, prev_end, prev_start, d_st, st.shift_time, ev_hand - d_st)
        hand_st = keyframes(t, ev_start, ev_hand, dur, ev_hand[0])
        dur_s = np.minimum(STRING_MOVE_S, np.maximum(SHIFT_SHARE * (ev_start - prev_start), SHIFT_FLOOR_S))
        hand_sigma = keyframes(t, ev_start, ev_sigma, dur_s, ev_sigma[0])
    else:
        init = float(V.POSITION_INDEX_ST[tab.position[0]]) if tab.n else float(V.POSITION_INDEX_ST[0])
        hand_st = np.full(T, init)
        hand_sigma = np.full(T, 1.5)

    # --- fingers 1..4: press weight and place
    press = np.zeros((T, 4))
    loc_st = np.zeros((T, 4))
    loc_sigma = np.zeros((T, 4))
    for f in range(1, 5):
        idx = np.flatnonzero(tab.finger == f)
        if idx.size == 0:
            loc_st[:, f - 1] = hand_st + V.FINGER_NOMINAL_ST[f]
            loc_sigma[:, f - 1] = hand_sigma
            continue
        s0, e0 = tab.start[idx], tab.end[idx]
        sg, ns = tab.string[idx].astype(np.float64), stop_st[idx]
        if idx.size > 1:  # a double stop with one finger on two strings: one press across both
            same = np.concatenate([[False], np.abs(s0[1:] - s0[:-1]) < 1e-6])
            keep = ~same
            for q in np.flatnonzero(same):
                k = q - 1
                while same[k]:
                    k -= 1
                sg[k] = 0.5 * (sg[k] + sg[q])
            s0, e0, sg, ns = s0[keep], np.maximum.reduceat(e0, np.flatnonzero(keep)), sg[keep], ns[keep]
        keys, vals, durs = [], [], []
        lk, lv, ld = [], [], []
        f_end, f_start = -np.inf, -np.inf
        for j in range(s0.size):
            gap = s0[j] - f_end
            moved = j > 0 and (abs(sg[j] - sg[j - 1]) > 1e-6 or abs(ns[j] - ns[j - 1]) > 1e-6)
            if j == 0 or gap >= FINGER_HOLD_GAP_S:
                if j > 0:  # release the previous press
                    tl = min(FINGER_LIFT_S, 0.5 * gap)
                    keys.append(f_end + tl)
                    vals.append(0.0)
                    durs.append(tl)
                td = min(FINGER_DROP_S, 0.5 * gap) if j else FINGER_DROP_S
                keys.append(s0[j])
                vals.append(1.0)
                durs.append(td)
                mv = min(SHIFT_MAX_S, max(gap - 0.5 * td, SHIFT_FLOOR_S)) if j else SHIFT_FLOOR_S
            else:
                room = max(gap, SHIFT_SHARE * (s0[j] - f_start))
                if abs(sg[j] - sg[j - 1]) > 0.5:  # hop to another string: a quick lift and drop
                    th = max(min(FINGER_DROP_S, 0.5 * room), SHIFT_FLOOR_S / 2)
                    keys += [s0[j] - th, s0[j]]
                    vals += [FINGER_HOP_DEPTH, 1.0]
                    durs += [th, th]
                mv = float(_shift_durations(np.array([s0[j]]), np.array([f_end]), np.array([f_start]),
                                            np.array([ns[j] - ns[j - 1]]), st.shift_time,
                                            np.array([ns[j - 1]]))[0])
            if j == 0 or moved:
                lk.append(s0[j])
                lv.append((ns[j], sg[j]))
                ld.append(mv)
            f_end, f_start = e0[j], s0[j]
        keys.append(f_end + FINGER_LIFT_S)
        vals.append(0.0)
        durs.append(FINGER_LIFT_S)
        order = np.argsort(np.array(keys), kind="stable")
        press[:, f - 1] = np.clip(keyframes(t, np.array(keys)[order], np.array(vals)[order],
                                             np.array(durs)[order], 0.0), 0.0, 1.0)
        loc = keyframes(t, np.array(lk), np.array(lv), np.array(ld), np.array(lv[0]))
        loc_st[:, f - 1], loc_sigma[:, f - 1] = loc[:, 0], loc[:, 1]

    # --- vibrato: pitch deviation of the sounding vibrated note, in metres along the string
    vib_m = np.zeros(T)
    vib = np.flatnonzero((tab.vib_rate > 0) & (tab.vib_depth > 0) & stopped)
    for i in vib:  # notes are few compared with frames; each touches only its own frames
        a, b = np.searchsorted(t, [tab.start[i] + tab.vib_onset[i], tab.end[i]])
        if b <= a:
            continue
        tt = t[a:b] - tab.start[i] - tab.vib_onset[i]
        env = _raised_cosine(tt / VIBRATO_FADE_IN_S)
        env *= _raised_cosine((tab.end[i] - t[a:b]) / VIBRATO_FADE_OUT_S)
        dev_st = tab.vib_depth[i] * env * np.sin(2.0 * np.pi * tab.vib_rate[i] * tt)
        m = dev_st * V.metres_per_semitone(V.stop_distance(stop_st[i]))
        vib_m[a:b] = np.where(np.abs(m) > np.abs(vib_m[a:b]), m, vib_m[a:b])
    return LeftPlan(hand_st=hand_st, hand_sigma=hand_sigma, press=press, loc_st=loc_st, loc_sigma=loc_sigma,
                    vib_m=vib_m, t=t)


@numba.njit(numba.float64[:, :](numba.float64[:, :], numba.float64[:]), cache=True)
def _slew_nb(x, step):  # pragma: no cover - compiled
    y = x.copy()
    for i in range(1, y.shape[0]):
        n = 0.0
        for k in range(y.shape[1]):
            n += (y[i, k] - y[i - 1, k]) ** 2
        n = np.sqrt(n)
        if n > step[i]:
            for k in range(y.shape[1]):
                y[i, k] = y[i - 1, k] + (y[i, k] - y[i - 1, k]) * (step[i] / n)
    return y


def slew_limit(x: np.ndarray, step: np.ndarray) -> np.ndarray:
    """(T, k) points ``x`` followed causally by a point that moves by at most ``step[i]`` (T,) into frame i:
    equal to ``x`` wherever it can keep up."""
    return _slew_nb(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(step, dtype=np.float64))


def turn_weight(x_hand: np.ndarray) -> np.ndarray:
    """(T,) how far the hand has turned over the violin's shoulder at hand place x (T,) m from the nut: 0 in
    the low positions, 1 in the high ones."""
    return min_jerk((x_hand - TURN_START_X) / (TURN_END_X - TURN_START_X))


def thumb_local(x_hand: np.ndarray) -> np.ndarray:
    """(T, 3) the thumb's target in violin-local coordinates for the hand place x (T,) m from the nut: the
    thumb slides down the neck's side first, then in under it, so its path stays off the neck."""
    hp = turn_weight(x_hand)
    x_t = np.clip(x_hand, 0.0, V.STRING_LENGTH)
    low = np.stack([
        -V.neck_half_width(x_t) - THUMB_PAD,
        V.NUT_S - x_t + ANCHOR_BACK + THUMB_AHEAD,
        V.string_local(1.5, x_t)[..., 2] - THUMB_BELOW,
    ], axis=-1)
    heel_s = V.NUT_S - V.NECK_HEEL_X
    heel_h = V.string_local(1.5, np.full_like(x_t, V.NECK_HEEL_X))[..., 2]
    high = np.stack([np.full_like(x_t, THUMB_HIGH[0]), np.full_like(x_t, heel_s + 0.012),
                     heel_h + THUMB_HIGH[2]], axis=-1)
    w = np.stack([min_jerk(2.0 * hp - 1.0), hp, min_jerk(2.0 * hp)], axis=-1)
    return low + w * (high - low)


def path_follow(x: np.ndarray, dt: np.ndarray, path: Callable[[np.ndarray], np.ndarray], speed: float
                ) -> np.ndarray:
    """(T,) a place that follows ``x`` (T,) causally along the curve ``path(x)`` (x (N,) → (N, 3) m) at most
    ``speed`` m/s along the curve, ``dt`` (T,) s into each frame: equal to ``x`` wherever it can keep up."""
    grid = np.linspace(min(float(x.min()), 0.0) - 0.01, float(x.max()) + 0.01, 2048)
    pts = path(grid)
    slope = np.linalg.norm(np.diff(pts, axis=0), axis=-1) / np.diff(grid)  # m of path per m of x
    slope = np.maximum(np.concatenate([slope, slope[-1:]]), 1e-3)
    return _follow_nb(np.ascontiguousarray(x, dtype=np.float64), speed * dt, grid, slope)


_VEC = numba.float64[:]


@numba.njit(_VEC(_VEC, _VEC, _VEC, _VEC), cache=True)
def _follow_nb(x, way, grid, slope):  # pragma: no cover - compiled
    y = x.copy()
    for i in range(1, y.shape[0]):
        step = way[i] / np.interp(y[i - 1], grid, slope)
        y[i] = y[i - 1] + min(max(x[i] - y[i - 1], -step), step)
    return y


def hand_frame_local(x_hand: np.ndarray, sigma: np.ndarray, dt: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left-hand frame in violin-local coordinates for hand place x (T,) m from the nut and string level (T,).

    With the time into each frame ``dt`` (T,) s, the hand's turn and rise into the high positions follow at
    most HAND_TURN_RATE. Returns (index knuckle (T, 3) m, hand frame (T, 3, 3), high-position weight (T,)).
    """
    hp = turn_weight(x_hand)
    rise = min_jerk((x_hand - RISE_START_X) / (RISE_END_X - RISE_START_X))
    if dt is not None:
        step = dt * HAND_TURN_RATE
        hp, rise = slew_limit(hp[:, None], step)[:, 0], slew_limit(rise[:, None], step)[:, 0]
    f = (1.0 - hp)[:, None] * K.normalize(HAND_F_LOW) + hp[:, None] * K.normalize(HAND_F_HIGH)
    r = (1.0 - hp)[:, None] * K.normalize(HAND_R_LOW) + hp[:, None] * K.normalize(HAND_R_HIGH)
    turn = K.rot_y(-HAND_STRING_TURN_RAD * (sigma - 1.5))  # about the neck (local y); G: fingers further over
    R = hands.hand_frame_fr(K.apply(turn, f), K.apply(turn, r), "l")
    lean = ((1.0 - hp) * HAND_LEAN_LOW_RAD + hp * HAND_LEAN_HIGH_RAD)[:, None]
    f_l = np.cos(lean) * R[:, :, 0] + np.sin(lean) * R[:, :, 1]
    r_l = -np.sin(lean) * R[:, :, 0] + np.cos(lean) * R[:, :, 1]
    R = np.stack([f_l, r_l, R[:, :, 2]], axis=-1)
    x_stop = np.clip(x_hand, 0.0, V.STRING_LENGTH)
    knuckle = np.stack([
        V.neck_half_width(x_stop) + ANCHOR_OUT + HIGH_ANCHOR_OUT * rise,
        V.NUT_S - x_stop + ANCHOR_BACK,
        (V.string_local(1.5, x_stop)[..., 2] - ANCHOR_BELOW + HIGH_ANCHOR_UP * rise
         + ANCHOR_STRING_UP * (sigma - 1.5)),
    ], axis=-1)
    return knuckle, R, hp


def pose_left(plan: LeftPlan, body: BodyPose, performer: Performer) -> dict[str, np.ndarray]:
    """Left arm and hand joints (T, 3) m by skeleton name, from the plan and the body/violin pose."""
    H = performer.height_m
    P = performer.proportions
    st = performer.style
    hl = P.hand * H
    vio = body.violin
    # the fingertip rolls through exactly the pitch's distance; the hand swings round it by the style's width
    hand_vib = st.vibrato_width * plan.vib_m
    x_hand = V.stop_distance(plan.hand_st) + hand_vib
    dt = np.diff(plan.t, prepend=plan.t[0])  # s into each frame, for the speed limits
    knuckle_l, R_l, hp = hand_frame_local(x_hand, plan.hand_sigma, dt)
    R_world = vio.R @ R_l
    knuckle = vio.point(knuckle_l)
    wrist = knuckle - K.apply(R_world, hands.knuckle_local("index", hl))

    # fingertip targets: pressed place ↔ hovering place, blended by the press weight
    targets: dict[str, np.ndarray] = {}
    poles: dict[str, np.ndarray | None] = {}
    for f, name in enumerate(("index", "middle", "ring", "pinky"), start=1):
        w = plan.press[:, f - 1]
        x_press = V.stop_distance(plan.loc_st[:, f - 1]) + plan.vib_m * (w > 0)
        x_idle = V.stop_distance(plan.hand_st + V.FINGER_NOMINAL_ST[f]) + hand_vib
        # the fingertip's place in string coordinates (string level, distance from the nut, lift off the
        # string), blended between pressed and hovering by the press weight: every place on the way is above
        # the strings. Relative to the hand it moves at most FINGER_SPEED_MPS.
        rel = np.stack([w * plan.loc_sigma[:, f - 1] + (1.0 - w) * plan.hand_sigma,
                        w * x_press + (1.0 - w) * x_idle - x_hand,
                        w * PAD_LIFT + (1.0 - w) * HOVER_LIFT], axis=-1)
        lim = slew_limit(rel * _STRING_METRIC, dt * FINGER_SPEED_MPS)
        lim /= _STRING_METRIC
        targets[name] = vio.string_point(lim[:, 0], x_hand + lim[:, 1], lim[:, 2])
        poles[name] = None  # the anatomical flexion plane (hands.flexion_pole)
    # the thumb keeps to its path along the neck (thumb_local), at most THUMB_SPEED_MPS along it
    targets["thumb"] = vio.point(thumb_local(path_follow(x_hand, dt, thumb_local, THUMB_SPEED_MPS)))
    poles["thumb"] = K.apply(R_world, THUMB_POLE)
    J = hands.pose_hand("l", wrist, R_world, hl, targets, poles, DIP_FLEX)

    # arm: shoulder lifted and brought forward under the violin; elbow by IK, swinging right for G / high
    shoulder = body.shoulder("l", SHOULDER_FORWARD_RAD, SHOULDER_RAISE_RAD)
    axis = K.normalize(wrist - shoulder)
    down = np.array([0.0, 0.0, -1.0])
    right = body.chest_R[:, :, 0]
    d_perp = K.normalize(down - K.dot(down, axis)[:, None] * axis)
    r_perp = K.normalize(right - K.dot(right, axis)[:, None] * axis)
    r_perp = K.normalize(r_perp - K.dot(r_perp, d_perp)[:, None] * d_perp)
    swing = ELBOW_BASE_RAD + st.left_elbow_swing * (plan.hand_sigma - 1.5) + ELBOW_HIGH_RAD * hp
    pole = np.cos(swing)[:, None] * d_perp + np.sin(swing)[:, None] * r_perp
    elbow, wrist_reached = K.two_bone_ik(shoulder, wrist, P.upper_arm * H, P.forearm * H, pole)
    miss = K.norm(wrist_reached - wrist)
    if np.any(miss > 1e-6):
        # out of reach: the whole hand follows the reachable wrist (lengths stay exact)
        off = (wrist_reached - wrist)[:, None, :]
        J = {n: p + off[:, 0] for n, p in J.items()}
    J["l_shoulder"], J["l_elbow"], J["l_wrist"] = shoulder, elbow, wrist_reached
    return J
