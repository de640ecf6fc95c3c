"""Bow and bow arm: strokes, bow management, string crossings, pizzicato, right arm and hand.

Planning (:func:`plan_bow`) works on the notes alone. A *stroke* is a run of
bowed notes between ``new_stroke`` boundaries (slurred notes share one; a
change of direction, a pizzicato or a long rest also starts one). Each stroke
gets a bow length from its duration and dynamics (long notes most of the bow,
short détaché a little) and is placed in the bow by a forward pass with
look-ahead, so the bow drifts towards where the next stroke wants to start
and never leaves the hair; long enough rests allow a retake in the air.
Within a stroke the bow speed follows each note's weight with smooth attacks
and releases, so the contact point along the hair is C¹ and stops at every
bow change. String level (bow-plane angle), sounding point (1–5 cm from the
bridge), lift and pizzicato are keyframed signals.

Posing (:func:`pose_right`) turns the plan into the bow's world position on
the violin. The right hand continues the forearm with wrist angles that go from
flexed at the frog to flatter and pronated at the tip, placed so the stick lies
in its grip (:func:`hold_bow`); the fingers are solved by IK onto the stick; the
arm by two-bone IK from the shoulder (protracted when the hand reaches far) with
an elbow swivel that rises from the E to the G string. The furthest contact the
arm can reach on each string bounds the bow planner (:func:`usable_tips`).

Bow frame (columns x, y, z): x along the hair from frog to tip, y towards the
player (the bridge side of the stick), z from the hair towards the stick.
DOWN (code 1) moves the contact towards the tip: the bow, and the hand with
it, travel along −x, which points to the player's right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models import labels as L

from . import hands
from . import instrument as V
from . import kinematics as K
from .body import BodyPose
from .performers import Performer
from .timeline import NoteTable, keyframes, min_jerk

PLAN_RATE_HZ = 480.0  # fine grid on which the bow speed is integrated

# ---------------------------------------------------------- bow amounts, m ---
FROG_MARGIN_M = 0.03  # the contact point never comes closer to the frog …
TIP_LIMIT_M = 0.625  # … nor further towards the tip than this
BOW_SATURATION_S = 0.9  # a stroke of duration D uses ≈ (1 − e^(−D/τ)) of the usable bow
BOW_DYN_BASE, BOW_DYN_GAIN = 0.55, 0.65  # × (base + gain · velocity): loud uses more bow
SHORT_STROKE_S = 0.5  # strokes shorter than this follow style.bow_speed
BOW_SPEED_MIN, BOW_SPEED_MAX = 0.06, 2.8  # m/s, mean speed of a stroke
STROKE_MIN_SHARE, STROKE_MAX_SHARE = 0.45, 1.6  # bow management may shrink/grow a stroke this much
LOOKAHEAD_GAIN = 0.6  # how strongly a stroke aims for the next stroke's ideal start
RETAKE_GAP_S = 0.35  # a rest this long lets the bow be lifted and set down elsewhere
RETAKE_MIN_M = 0.05  # … when it would move it at least this far
LONG_BREAK_S = 1.0  # a gap this long always starts a new stroke
NOTE_WEIGHT_BASE = 0.6  # bow speed weight of a note in a slur: base + velocity

# ------------------------------------------------------ bow speed shape, s ---
ATTACK_S, RELEASE_S = 0.06, 0.07  # bow accelerates from / decelerates to rest at a bow change
RAMP_SHARE = 0.35  # … within at most this share of a short note
GAP_EPS_S = 0.004  # a gap shorter than this is legato (no stop of the bow)

# ------------------------------------------------------------ lift, m and s ---
LIFT_GAP_S = 0.25  # rests shorter than this keep the bow on the string
LIFT_READY_M = 0.02  # bow just above the string, ready
LIFT_REST_M = 0.055  # … in long rests
LONG_REST_S = 2.5
LAND_S, LEAVE_S = 0.12, 0.10  # bow settles onto / leaves the string
REST_SETTLE_S = 0.8
REST_SIGMA = 1.5  # in long rests the bow waits between the A and D strings …
REST_CONTACT_M = 0.30  # … near its balance point (after the last note)

# --------------------------------------------- crossings and sounding point ---
CROSS_BASE_S, CROSS_PER_STRING_S = 0.04, 0.03  # a crossing takes base + per string crossed …
CROSS_MIN_S, CROSS_STEAL_S, CROSS_SHARE = 0.035, 0.08, 0.45  # … within the gap + some of the previous note
CROSS_REST_MAX_S = 0.25  # across a rest
CROSS_HAND_SPEED_MPS = 4.0  # the hand, circling the contact point, is not asked to go faster than this
HAND_RADIUS_M = 0.15  # the hand's far joints beyond the frog, for that speed limit
BRIDGE_FAR_M, BRIDGE_NEAR_M = 0.048, 0.013  # contact from the bridge: soft & fast … loud & slow
SLOW_BOW_MPS = 0.8  # bow speed below which a stroke counts as slow for the sounding point
SOUNDING_MOVE_S = 0.2
BRIDGE_MIN_M, BRIDGE_MAX_M = 0.01, 0.05

# ------------------------------------------------------------- pizzicato ---
PIZZ_X_M = V.FINGERBOARD_LENGTH - 0.012  # pluck point from the nut, near the end of the fingerboard
PLUCK_LEAD_S = 0.04  # the finger is on the string this long before the onset
PIZZ_PREP_S, PIZZ_MIN_PREP_S, PIZZ_RETURN_S = 0.40, 0.30, 0.40  # s; the minimum keeps the hand humanly fast
PIZZ_MERGE_S = 0.8  # pizzicato notes closer than this keep the hand in pizzicato pose
PLUCK_S = 0.05  # the pluck itself
PLUCK_SIDE_M, PLUCK_UP_M = 0.012, 0.010  # finger travel of a pluck, across and off the string
PAD_LIFT_M = 0.004

# --------------------------------------------------------------- the hand ---
# The hand follows the forearm: wrist flexion and deviation (rad) and forearm pronation go from their
# frog values to their tip values along the bow; the hand is placed so that the stick lies in the grip
# and the fingers are solved onto the stick. The initial guess (a hand fixed to the bow) was solved so
# that every finger reaches its place on the stick at 0.5–0.75 of its length.
MID_KNUCKLE_FROG = np.array([-0.004, -0.150, 0.258])  # × hand length, bow frame: the guess's knuckle …
HAND_F_FROG, HAND_K_FROG = np.array([0.37, -0.86, -0.35]), np.array([0.17, -0.31, 0.93])  # … and frame
WRIST_FLEX_FROG, WRIST_FLEX_TIP = np.deg2rad(35.0), np.deg2rad(12.0)  # + towards the palm
WRIST_DEV_FROG, WRIST_DEV_TIP = np.deg2rad(5.0), np.deg2rad(-10.0)  # + radial (towards the thumb)
PRONATION_TIP = np.deg2rad(20.0)  # the hand rolls onto the index finger towards the tip
GRIP_POINT = np.array([0.010, 0.0, V.FROG_STICK_HEIGHT])  # where the stick sits in the hand, bow frame, m
HOLD_ITERATIONS = 2  # hand ↔ elbow: the hand follows the forearm, the arm reaches for the hand
GRIP_TARGETS = {  # fingertips on the stick/frog, bow frame, m
    "thumb": (0.006, 0.007, 0.011), "index": (0.048, -0.010, 0.012), "middle": (0.020, -0.012, 0.006),
    "ring": (-0.004, -0.011, 0.007), "pinky": (-0.026, -0.002, 0.031),
}
GRIP_DIP_FLEX = {"index": 0.5, "middle": 0.45, "ring": 0.45, "pinky": 0.6}
GRIP_POLE = np.array([0.3, 0.0, 1.0])  # finger knuckles bulge (hand frame f, r, k)
THUMB_POLE = np.array([-0.2, 0.7, -0.7])  # thumb bends outwards-down (hand frame)
# pizzicato pose, violin-local (l, s, h)
PIZZ_F, PIZZ_K = np.array([-0.45, -0.30, -0.85]), np.array([0.55, -0.45, 0.70])
PIZZ_INDEX_DIR = np.array([0.94, 0.0, -0.33])  # extended index, hand frame
PIZZ_INDEX_REACH = 0.9  # share of the index length from knuckle to tip
PIZZ_BOW_DIR = np.array([0.35, 0.45, 0.82])  # chest frame: bow held up, out to the right-front, off the head
PIZZ_FROG_IN_HAND = np.array([0.33, -0.05, -0.12])  # frog held in the palm, hand frame × hand length
PIZZ_CURL = {  # the other fingers and the thumb keep holding the frog in the palm, hand frame × hand length
    "thumb": (0.36, 0.10, -0.20), "middle": (0.40, 0.00, -0.24), "ring": (0.37, -0.08, -0.22),
    "pinky": (0.33, -0.15, -0.18),
}

# ---------------------------------------------------------------- the arm ---
ELBOW_BASE_RAD = np.deg2rad(38.0)  # swivel from straight down towards out-and-back
ELBOW_TIP_RAD = np.deg2rad(-10.0)  # the elbow sinks a little towards the tip
ELBOW_OUT = np.array([1.0, -0.35, 0.0])  # "out" direction in the chest frame
SHOULDER_RAISE_RAD = np.deg2rad(2.0)  # clavicle elevation on the E string …
SHOULDER_RAISE_G_RAD = np.deg2rad(7.0)  # … and on the G string
PROTRACT_MAX_RAD = np.deg2rad(22.0)  # shoulder forward when reaching towards the tip
PROTRACT_START, PROTRACT_FULL = 0.80, 1.0  # share of the arm length where protraction starts / is full
REACH_LIMIT = 0.99  # largest usable shoulder–wrist distance / arm length
MIN_USABLE_BOW_M = 0.3  # the bow planner always has at least this much hair
REACH_QUANTILE = 0.98  # share of the frames in which the tip contact must be reachable
REACH_TOLERANCE_M = 0.004  # resolution of the reachable tip contact


@dataclass
class BowPlan:
    """Bow plan at frame times (T frames); lengths in m."""

    contact: np.ndarray  # (T,) contact point along the hair from the frog
    sigma: np.ndarray  # (T,) string level of the bow (0 E … 3 G)
    bridge_dist: np.ndarray  # (T,) contact point from the bridge
    lift: np.ndarray  # (T,) bow above the string
    pizz_w: np.ndarray  # (T,) 0 bowing … 1 pizzicato pose
    pizz_sigma: np.ndarray  # (T,) string being plucked
    pluck: np.ndarray  # (T,) 0 finger on the string … 1 released


def _events(tab: NoteTable) -> dict[str, np.ndarray]:
    first = tab.event_first()
    end = np.zeros(tab.n_events)
    np.maximum.at(end, tab.event, tab.end)
    return {"start": tab.start[first], "end": end, "bow": tab.bow[first], "pizz": tab.pizz[first],
            "new": tab.new_stroke[first], "vel": tab.event_mean(tab.velocity),
            "sigma": tab.event_mean(tab.string)}


def _strokes(bs: np.ndarray, be: np.ndarray, bow: np.ndarray, new: np.ndarray, pizz_between: np.ndarray
             ) -> np.ndarray:
    """Stroke id of each bowed event."""
    brk = np.ones(bs.size, dtype=bool)
    if bs.size > 1:
        brk[1:] = new[1:] | (bow[1:] != bow[:-1]) | pizz_between | (bs[1:] - be[:-1] >= LONG_BREAK_S)
    return np.cumsum(brk) - 1


def _place_strokes(dur: np.ndarray, vel: np.ndarray, direction: np.ndarray, gap_before: np.ndarray,
                   c_min: float, c_max: np.ndarray, performer: Performer) -> tuple[np.ndarray, np.ndarray]:
    """Bow management: start contact and bow length (m) of every stroke.

    c_max: (n,) furthest reachable contact on each stroke's strings. A stroke
    ends where the next can start without a retake (within both limits).
    """
    st = performer.style
    n = dur.size
    U = c_max - c_min
    want = st.bow_usage * U * (1.0 - np.exp(-dur / BOW_SATURATION_S)) * (BOW_DYN_BASE + BOW_DYN_GAIN * vel)
    want = np.where(dur < SHORT_STROKE_S, want * st.bow_speed, want)
    want = np.clip(want, BOW_SPEED_MIN * dur, np.minimum(BOW_SPEED_MAX * dur, U))

    def ideal_start(k: int) -> float:
        B = want[k]
        centre = c_min + 0.5 * B + (U[k] - B) * st.bow_home
        return centre - direction[k] * 0.5 * B

    c0 = np.zeros(n)
    length = np.zeros(n)
    c = ideal_start(0) if n else c_min
    for k in range(n):
        start = min(c, c_max[k])
        if k == 0 or (gap_before[k] >= RETAKE_GAP_S and abs(c - ideal_start(k)) > RETAKE_MIN_M):
            start = ideal_start(k)
        dk = direction[k]
        chained = k + 1 < n and gap_before[k + 1] < RETAKE_GAP_S
        top = min(c_max[k], c_max[k + 1]) if chained else c_max[k]
        room = max((top - start) if dk > 0 else (start - c_min), 0.0)
        if chained:
            target = ideal_start(k + 1)
            beta = LOOKAHEAD_GAIN * want[k + 1] / (want[k] + want[k + 1])
        else:
            target = start + dk * want[k]
            beta = 0.0
        aim = np.clip(dk * (target - start), STROKE_MIN_SHARE * want[k], STROKE_MAX_SHARE * want[k])
        B = (1.0 - beta) * want[k] + beta * aim
        B = float(np.clip(B, min(max(STROKE_MIN_SHARE * want[k], BOW_SPEED_MIN * dur[k]), room), room))
        c0[k], length[k] = start, B
        c = start + dk * B
    return c0, length


def plan_bow(t: np.ndarray, tab: NoteTable, performer: Performer,
             tips: np.ndarray | float = TIP_LIMIT_M) -> BowPlan:
    """Plan the bow at frame times ``t`` (T,) s.

    tips: furthest usable contact from the frog (m) on each string E, A, D, G
    (4,) or one value for all (see :func:`usable_tips`).
    """
    T = t.size
    ev = _events(tab)
    bowed = np.flatnonzero(~ev["pizz"])
    pz = np.flatnonzero(ev["pizz"])
    c_min = FROG_MARGIN_M
    tip_by_string = np.clip(np.broadcast_to(np.asarray(tips, dtype=np.float64), (V.N_STRINGS,)),
                            c_min + MIN_USABLE_BOW_M, TIP_LIMIT_M)
    st = performer.style

    if bowed.size == 0:
        contact = np.full(T, 0.5 * (c_min + tip_by_string.min()))
        sigma = np.full(T, 1.5 if tab.n == 0 else float(ev["sigma"][0]))
        bridge = np.full(T, 0.5 * (BRIDGE_FAR_M + BRIDGE_NEAR_M))
        lift = np.full(T, LIFT_READY_M)
    else:
        bs, be = ev["start"][bowed], ev["end"][bowed].copy()
        be[:-1] = np.minimum(be[:-1], bs[1:])
        be = np.maximum(be, bs + 1e-3)
        bow = ev["bow"][bowed]
        pizz_starts = ev["start"][pz]
        n_pizz_before = np.searchsorted(pizz_starts, bs)
        pizz_between = np.diff(n_pizz_before) > 0
        sid = _strokes(bs, be, bow, ev["new"][bowed], pizz_between)
        n_st = int(sid[-1]) + 1
        first = np.searchsorted(sid, np.arange(n_st), side="left")
        last = np.searchsorted(sid, np.arange(n_st), side="right") - 1
        s_start, s_end = bs[first], be[last]
        edur = be - bs
        dur = np.bincount(sid, weights=edur, minlength=n_st)
        vel = np.bincount(sid, weights=edur * ev["vel"][bowed], minlength=n_st) / np.maximum(dur, 1e-9)
        direction = np.where(bow[first] == L.DOWN, 1.0, -1.0)
        gap_before = np.concatenate([[np.inf], s_start[1:] - s_end[:-1]])
        # a stroke's limit: the nearest tip over the strings its notes touch (a double stop: both)
        notes_ev = np.flatnonzero(~tab.pizz)
        lo = np.full(tab.n_events, np.inf)
        np.minimum.at(lo, tab.event[notes_ev], tip_by_string[tab.string[notes_ev]])
        ev_tip = lo[bowed]
        s_tip = np.full(n_st, np.inf)
        np.minimum.at(s_tip, sid, ev_tip)
        c0, blen = _place_strokes(dur, vel, direction, gap_before, c_min, s_tip, performer)
        c1 = c0 + direction * blen

        # --- bow speed envelope on a fine grid, integrated per stroke
        g = np.arange(0.0, max(t[-1], be[-1]) + 0.5, 1.0 / PLAN_RATE_HZ)
        k = np.searchsorted(bs, g, side="right") - 1
        kk = np.maximum(k, 0)
        active = (k >= 0) & (g < be[kk])
        gap_prev = np.concatenate([[np.inf], bs[1:] - be[:-1]])
        gap_next = np.concatenate([bs[1:] - be[:-1], [np.inf]])
        starts_stroke = np.concatenate([[True], sid[1:] != sid[:-1]])
        ends_stroke = np.concatenate([sid[1:] != sid[:-1], [True]])
        attack = np.where(starts_stroke | (gap_prev > GAP_EPS_S), np.minimum(ATTACK_S, RAMP_SHARE * edur),
                          0.0)
        release = np.where(ends_stroke | (gap_next > GAP_EPS_S), np.minimum(RELEASE_S, RAMP_SHARE * edur),
                           0.0)
        u_in = np.where(attack[kk] > 0, (g - bs[kk]) / np.maximum(attack[kk], 1e-9), 1.0)
        u_out = np.where(release[kk] > 0, (be[kk] - g) / np.maximum(release[kk], 1e-9), 1.0)
        weight = NOTE_WEIGHT_BASE + ev["vel"][bowed]
        env = np.where(active, weight[kk] * min_jerk(u_in) * min_jerk(u_out), 0.0)
        E = np.cumsum(env) / PLAN_RATE_HZ
        E0, E1 = np.interp(s_start, g, E), np.interp(s_end, g, E)
        sk = np.searchsorted(s_start, g, side="right") - 1
        skk = np.maximum(sk, 0)
        prog = np.clip((E - E0[skk]) / np.maximum(E1[skk] - E0[skk], 1e-12), 0.0, 1.0)
        c_fine = c0[skk] + direction[skk] * blen[skk] * prog
        # between strokes: held, or moved in the air during a retake (middle of the rest)
        nxt = np.minimum(skk + 1, n_st - 1)
        after = (sk >= 0) & (g >= s_end[skk]) & (skk + 1 < n_st)
        gap = s_start[nxt] - s_end[skk]
        r0, r1 = s_end[skk] + 0.3 * gap, s_start[nxt] - 0.3 * gap
        w_re = min_jerk((g - r0) / np.maximum(r1 - r0, 1e-6))
        c_fine = np.where(after, c1[skk] + (c0[nxt] - c1[skk]) * w_re, c_fine)
        c_fine = np.where(sk < 0, c0[0], c_fine)
        if t[-1] - s_end[-1] >= LONG_REST_S:  # after the last note the bow settles at its balance point
            w_end = min_jerk((g - (s_end[-1] + LEAVE_S)) / REST_SETTLE_S)
            c_fine = np.where(g >= s_end[-1], c1[-1] + (REST_CONTACT_M - c1[-1]) * w_end, c_fine)
        contact = np.interp(t, g, c_fine)

        # --- string level: crossings that arrive on the new note
        d_on = np.concatenate([[np.inf], bs[1:] - bs[:-1]])
        sig_b = ev["sigma"][bowed]
        d_sig = np.abs(np.diff(np.concatenate([[sig_b[0]], sig_b])))
        want_x = CROSS_BASE_S + CROSS_PER_STRING_S * d_sig
        prev_dur = np.concatenate([[np.inf], edur[:-1]])
        room_x = np.maximum(gap_prev, 0.0) + np.minimum(CROSS_STEAL_S, CROSS_SHARE * prev_dur)
        radius = np.interp(bs, t, contact) + HAND_RADIUS_M
        by_speed = 1.875 * d_sig * V.BOW_PLANE_STEP_RAD * radius / CROSS_HAND_SPEED_MPS  # min-jerk peak speed
        cross = np.maximum(np.maximum(np.minimum(want_x, room_x), by_speed), CROSS_MIN_S)
        cross = np.where(gap_prev > CROSS_REST_MAX_S, np.maximum(CROSS_REST_MAX_S, by_speed), cross)
        # long rests: the bow level settles between the middle strings, lifted
        rest_after = np.concatenate([bs[1:] - be[:-1], [t[-1] - be[-1]]]) >= LONG_REST_S
        kt = np.concatenate([bs, be[rest_after] + LEAVE_S + REST_SETTLE_S])
        kv = np.concatenate([sig_b, np.full(int(rest_after.sum()), REST_SIGMA)])
        kd = np.concatenate([cross, np.full(int(rest_after.sum()), REST_SETTLE_S)])
        order = np.argsort(kt, kind="stable")
        sigma = keyframes(t, kt[order], kv[order], kd[order], sig_b[0])

        # --- sounding point: near the bridge for loud and slow strokes
        speed = blen / np.maximum(dur, 1e-9)
        slow = np.clip(1.0 - speed / SLOW_BOW_MPS, 0.0, 1.0)
        db = BRIDGE_FAR_M - (BRIDGE_FAR_M - BRIDGE_NEAR_M) * (0.6 * ev["vel"][bowed] + 0.4 * slow[sid])
        db = np.clip(db + st.sounding_point, BRIDGE_MIN_M, BRIDGE_MAX_M)
        bridge = keyframes(t, bs, db, np.minimum(SOUNDING_MOVE_S, np.maximum(0.5 * d_on, 0.02)), db[0])

        # --- lift: on the string through bowed runs, above it in rests
        on_start, on_end = [bs[0]], []
        for i in range(1, bs.size):
            if gap_prev[i] >= LIFT_GAP_S or pizz_between[i - 1]:
                on_end.append(be[i - 1])
                on_start.append(bs[i])
        on_end.append(be[-1])
        keys, vals, durs = [], [], []
        for j, (a, b) in enumerate(zip(on_start, on_end, strict=True)):
            room_before = a - (on_end[j - 1] if j else -np.inf)
            keys.append(a)
            vals.append(0.0)
            durs.append(min(LAND_S, 0.45 * room_before))
            room_after = (on_start[j + 1] if j + 1 < len(on_start) else np.inf) - b
            leave = min(LEAVE_S, 0.45 * room_after)
            keys.append(b + leave)
            vals.append(LIFT_READY_M)
            durs.append(leave)
            if room_after >= LONG_REST_S:
                keys.append(b + leave + REST_SETTLE_S)
                vals.append(LIFT_REST_M)
                durs.append(REST_SETTLE_S)
                if np.isfinite(room_after):
                    keys.append(on_start[j + 1] - LAND_S - 0.1)
                    vals.append(LIFT_READY_M)
                    durs.append(REST_SETTLE_S)
        init = LIFT_REST_M if on_start[0] >= LONG_REST_S else LIFT_READY_M
        lift = keyframes(t, np.array(keys), np.array(vals), np.array(durs), init)

    # --- pizzicato: hand pose weight, plucked string, pluck motion
    pizz_w = np.zeros(T)
    pizz_sigma = np.full(T, 1.5)
    pluck = np.ones(T)
    if pz.size:
        ps = ev["start"][pz]
        b_starts = ev["start"][bowed]
        b_ends = ev["end"][bowed]
        runs: list[list[int]] = [[0]]
        for i in range(1, ps.size):
            bowed_between = np.any((b_starts > ps[i - 1]) & (b_starts < ps[i]))
            if ps[i] - ps[i - 1] < PIZZ_MERGE_S and not bowed_between:
                runs[-1].append(i)
            else:
                runs.append([i])
        keys, vals, durs = [], [], []
        last_key = -np.inf
        for r in runs:
            a, b = ps[r[0]], ps[r[-1]]
            prev_bowed = b_ends[b_ends <= a + 1e-9]
            pe = prev_bowed.max() if prev_bowed.size else -np.inf
            next_bowed = b_starts[b_starts > b]
            nb = next_bowed.min() if next_bowed.size else np.inf
            t_in = max(a - PLUCK_LEAD_S, last_key + 1e-3)
            tau_in = float(np.clip(t_in - pe, PIZZ_MIN_PREP_S, PIZZ_PREP_S))
            keys.append(t_in)
            vals.append(1.0)
            durs.append(tau_in)
            tau_out = float(np.clip(nb - b - LAND_S, PIZZ_MIN_PREP_S, PIZZ_RETURN_S))
            t_out = max(b + PLUCK_S + tau_out, t_in + 1e-3)
            keys.append(t_out)
            vals.append(0.0)
            durs.append(tau_out)
            last_key = t_out
        pizz_w = np.clip(keyframes(t, np.array(keys), np.array(vals), np.array(durs), 0.0), 0.0, 1.0)
        d_on = np.concatenate([[np.inf], np.diff(ps)])
        pre = np.minimum(0.12, 0.5 * d_on)
        k_times = np.ravel(np.column_stack([ps - 0.005, ps + PLUCK_S]))
        k_vals = np.ravel(np.column_stack([np.zeros(ps.size), np.ones(ps.size)]))
        k_durs = np.ravel(np.column_stack([pre, np.full(ps.size, PLUCK_S)]))
        order = np.argsort(k_times, kind="stable")
        pluck = keyframes(t, k_times[order], k_vals[order], k_durs[order], 1.0)
        pizz_sigma = keyframes(t, ps - 0.005, ev["sigma"][pz], pre, ev["sigma"][pz][0])
    return BowPlan(contact=contact, sigma=sigma, bridge_dist=bridge, lift=lift, pizz_w=pizz_w,
                   pizz_sigma=pizz_sigma, pluck=pluck)


def bow_frame(vio: V.ViolinPose, sigma: np.ndarray, bridge_dist: np.ndarray, lift: np.ndarray,
              contact: np.ndarray, stick_tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """The bow on the strings: frog position (T, 3) m and bow frame (T, 3, 3) (columns: x towards the tip,
    y towards the player, z towards the stick)."""
    x_contact = V.STRING_LENGTH - bridge_dist
    n_s = vio.vector(V.string_normal_local(sigma))
    d = vio.vector(V.bow_direction_local(sigma))
    u = K.apply(K.axis_angle(d, np.full(sigma.shape, stick_tilt)), n_s)
    point = vio.string_point(sigma, x_contact) + lift[:, None] * n_s
    frog = point - contact[:, None] * d
    return frog, K.frame(d, u, "xz")


def hand_on_bow(frog: np.ndarray, R_bow: np.ndarray, hand_length: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """First guess of the right hand holding the frog: wrist (T, 3) m and hand frame (T, 3, 3)."""
    T = frog.shape[0]
    R_local = hands.hand_frame(np.broadcast_to(K.normalize(HAND_F_FROG), (T, 3)),
                               np.broadcast_to(K.normalize(HAND_K_FROG), (T, 3)), "r")
    R = R_bow @ R_local
    mid = frog + K.apply(R_bow, MID_KNUCKLE_FROG * hand_length)
    wrist = mid - K.apply(R, hands.knuckle_local("middle", hand_length))
    return wrist, R


def _grip_local(hand_length: float) -> np.ndarray:
    """(3,) the stick's place in the hand frame, from the first-guess hold."""
    wrist, R = hand_on_bow(np.zeros((1, 3)), np.eye(3)[None], hand_length)
    return K.to_local(wrist, R, GRIP_POINT[None])[0]


def hand_from_forearm(elbow: np.ndarray, wrist: np.ndarray, R_bow: np.ndarray, progress: np.ndarray
                      ) -> np.ndarray:
    """Right hand frame (T, 3, 3) continuing the forearm elbow → wrist with the wrist angles for
    ``progress`` (T,) 0 frog … 1 tip; the back of the hand faces away from the stick."""
    p = np.clip(progress, 0.0, 1.0)[:, None]
    u = K.normalize(wrist - elbow)
    k_ref = R_bow[:, :, 2]
    k0 = K.normalize(k_ref - K.dot(k_ref, u)[:, None] * u)
    r0 = np.cross(k0, u)
    pron = PRONATION_TIP * p
    k0, r0 = np.cos(pron) * k0 + np.sin(pron) * r0, -np.sin(pron) * k0 + np.cos(pron) * r0
    flex = WRIST_FLEX_FROG + (WRIST_FLEX_TIP - WRIST_FLEX_FROG) * p
    f1 = np.cos(flex) * u - np.sin(flex) * k0
    k1 = np.sin(flex) * u + np.cos(flex) * k0
    dev = WRIST_DEV_FROG + (WRIST_DEV_TIP - WRIST_DEV_FROG) * p
    f2 = np.cos(dev) * f1 + np.sin(dev) * r0
    r2 = -np.sin(dev) * f1 + np.cos(dev) * r0
    return np.stack([f2, r2, k1], axis=-1)


def _arm(wrist: np.ndarray, sigma: np.ndarray, progress: np.ndarray, body: BodyPose, performer: Performer
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right shoulder, elbow and reached wrist (T, 3) m for a wrist target: the clavicle is raised for the
    G string and protracted when the hand reaches far; the elbow's swivel rises from E to G."""
    H = performer.height_m
    P = performer.proportions
    st = performer.style
    arm = (P.upper_arm + P.forearm) * H
    elev = SHOULDER_RAISE_RAD + (SHOULDER_RAISE_G_RAD - SHOULDER_RAISE_RAD) * sigma / 3.0
    s0 = body.shoulder("r", 0.0, elev)
    need = (K.norm(wrist - s0) / arm - PROTRACT_START) / (PROTRACT_FULL - PROTRACT_START)
    shoulder = body.shoulder("r", PROTRACT_MAX_RAD * min_jerk(need), elev)
    axis = K.normalize(wrist - shoulder)
    down = np.array([0.0, 0.0, -1.0])
    out = K.apply(body.chest_R, K.normalize(ELBOW_OUT))
    d_perp = K.normalize(down - K.dot(down, axis)[:, None] * axis)
    o_perp = out - K.dot(out, axis)[:, None] * axis
    o_perp = K.normalize(o_perp - K.dot(o_perp, d_perp)[:, None] * d_perp)
    swivel = (ELBOW_BASE_RAD + st.elbow_height + st.elbow_string_gain * sigma
              + ELBOW_TIP_RAD * np.clip(progress, 0.0, 1.0))
    pole = np.cos(swivel)[:, None] * d_perp + np.sin(swivel)[:, None] * o_perp
    elbow, reached = K.two_bone_ik(shoulder, wrist, P.upper_arm * H, P.forearm * H, pole)
    return shoulder, elbow, reached


def hold_bow(frog: np.ndarray, R_bow: np.ndarray, sigma: np.ndarray, progress: np.ndarray, body: BodyPose,
             performer: Performer) -> tuple[np.ndarray, np.ndarray]:
    """Right wrist target (T, 3) m and hand frame (T, 3, 3) holding the bow at ``frog`` / ``R_bow``.

    The hand continues the forearm (:func:`hand_from_forearm`) and is placed so that the stick lies in
    its grip; since the forearm depends on where the hand is, hand and arm are solved in turn.
    """
    hl = performer.proportions.hand * performer.height_m
    grip_world = frog + K.apply(R_bow, GRIP_POINT)
    grip_local = _grip_local(hl)
    wrist, R = hand_on_bow(frog, R_bow, hl)
    for _ in range(HOLD_ITERATIONS):
        _, elbow, reached = _arm(wrist, sigma, progress, body, performer)
        R = hand_from_forearm(elbow, reached, R_bow, progress)
        wrist = grip_world - K.apply(R, grip_local)
    return wrist, R


def usable_tips(body: BodyPose, performer: Performer, step: int = 8) -> np.ndarray:
    """(4,) furthest contact from the frog (m) the bow arm reaches on strings E, A, D, G.

    Checked with the shoulder fully protracted, every ``step``-th frame of the
    body's motion; the :data:`REACH_QUANTILE` quantile of the needed reach must stay
    within :data:`REACH_LIMIT` of the arm's length (bisection to :data:`REACH_TOLERANCE_M`).
    """
    H = performer.height_m
    P = performer.proportions
    arm = (P.upper_arm + P.forearm) * H
    idx = np.arange(0, body.chest_R.shape[0], step)
    n = idx.size
    sub = body.subset(idx)
    out = np.zeros(V.N_STRINGS)
    for sg in range(V.N_STRINGS):
        elev = SHOULDER_RAISE_RAD + (SHOULDER_RAISE_G_RAD - SHOULDER_RAISE_RAD) * sg / 3.0
        shoulder = sub.shoulder("r", PROTRACT_MAX_RAD, elev)
        sig = np.full(n, float(sg))

        def reachable(c: float, sig: np.ndarray = sig, shoulder: np.ndarray = shoulder) -> bool:
            frog, Rb = bow_frame(sub.violin, sig, np.full(n, BRIDGE_NEAR_M), np.zeros(n), np.full(n, c),
                                 performer.style.stick_tilt)
            wrist, _ = hold_bow(frog, Rb, sig, np.full(n, c / V.BOW_HAIR_LENGTH), sub, performer)
            return bool(np.quantile(K.norm(wrist - shoulder), REACH_QUANTILE) <= REACH_LIMIT * arm)

        lo, hi = FROG_MARGIN_M + MIN_USABLE_BOW_M, TIP_LIMIT_M  # the needed reach grows towards the tip
        if reachable(hi):
            lo = hi
        while hi - lo > REACH_TOLERANCE_M:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if reachable(mid) else (lo, mid)
        out[sg] = lo
    return out


def pose_right(plan: BowPlan, body: BodyPose, performer: Performer
               ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Right arm and hand joints (T, 3) m by skeleton name, and the bow points (T, 2, 3) (frog, tip)."""
    H = performer.height_m
    P = performer.proportions
    st = performer.style
    hl = P.hand * H
    vio = body.violin
    T = plan.contact.size
    progress = plan.contact / V.BOW_HAIR_LENGTH
    frog, Rb = bow_frame(vio, plan.sigma, plan.bridge_dist, plan.lift, plan.contact, st.stick_tilt)
    wrist, Rh = hold_bow(frog, Rb, plan.sigma, progress, body, performer)
    # fingertip targets in the hand's own frame: blended there, they move with the hand
    grip = {f: K.to_local(wrist, Rh, frog + K.apply(Rb, np.array(v))) for f, v in GRIP_TARGETS.items()}
    d_bow = Rb[:, :, 0]
    local = grip

    w = plan.pizz_w
    if np.any(w > 0):
        n_s = vio.vector(V.string_normal_local(plan.pizz_sigma))
        side = vio.vector(np.array([1.0, 0.0, 0.0]))
        pluck_pt = (vio.string_point(plan.pizz_sigma, np.full(T, PIZZ_X_M), PAD_LIFT_M)
                    + plan.pluck[:, None] * (PLUCK_SIDE_M * side + PLUCK_UP_M * n_s))
        Rp = hands.hand_frame(vio.vector(K.normalize(PIZZ_F)), vio.vector(K.normalize(PIZZ_K)), "r")
        idx_mcp = hands.knuckle_local("index", hl)
        idx_tip = idx_mcp + PIZZ_INDEX_REACH * hands.finger_length("index", hl) * K.normalize(PIZZ_INDEX_DIR)
        wrist_p = pluck_pt - K.apply(Rp, idx_tip)
        frog_p = wrist_p + K.apply(Rp, PIZZ_FROG_IN_HAND * hl)
        d_p = K.apply(body.chest_R, K.normalize(PIZZ_BOW_DIR))
        ww = w[:, None]
        wrist = (1.0 - ww) * wrist + ww * wrist_p
        Rh = K.slerp_frames(Rh, Rp, w)  # bow grip → pizzicato hand: a large turn
        frog = (1.0 - ww) * frog + ww * frog_p
        d_bow = K.normalize((1.0 - ww) * d_bow + ww * d_p)
        pizz_local = {"index": K.to_local(wrist, Rh, pluck_pt)}
        for f, loc in PIZZ_CURL.items():
            pizz_local[f] = np.broadcast_to(np.array(loc) * hl, (T, 3))
        local = {f: (1.0 - ww) * grip[f] + ww * pizz_local[f] for f in grip}
    targets = {f: wrist + K.apply(Rh, v) for f, v in local.items()}
    tip = frog + V.BOW_HAIR_LENGTH * d_bow
    bow = np.stack([frog, tip], axis=1)

    poles = {f: K.apply(Rh, GRIP_POLE) for f in ("index", "middle", "ring", "pinky")}
    poles["thumb"] = K.apply(Rh, THUMB_POLE)

    shoulder, elbow, wrist_reached = _arm(wrist, plan.sigma, progress, body, performer)
    offset = wrist_reached - wrist
    # in the pizzicato pose the fingers curl into the palm: there they flex anatomically (hands.flexion_pole;
    # the grip's pole let their bend plane swing round, turning a bone by up to 58° in one frame)
    J = hands.pose_hand("r", wrist_reached, Rh, hl, {f: v + offset for f, v in targets.items()}, poles,
                        GRIP_DIP_FLEX, flexion=plan.pizz_w)
    J["r_shoulder"], J["r_elbow"], J["r_wrist"] = shoulder, elbow, wrist_reached
    return J, bow
