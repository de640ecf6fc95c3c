"""Standing body: legs, pelvis, spine, neck and head, the collars, and the violin held at the jaw.

Built by forward kinematics from the feet up, so every bone keeps its length:
the feet stay planted, the pelvis drifts with slow weight shifts (knees by
two-bone IK), the spine bends and twists with phrase sway, dynamics and the
bow, the chest breathes. The head is tilted and turned to the left, and the
violin is placed so that its chin cup lies under the jaw, with the hold
angles of the performer's style relative to the chest — so it moves rigidly
with the upper body. Frame axes: x right, y forward, z up (DESIGN.md §5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import instrument as V
from . import kinematics as K
from .performers import Performer
from .timeline import NoteTable, keyframes, smooth_noise

# ------------------------------------------------------------- geometry, × H ---
KNEE_REACH = 0.988  # hip–ankle distance / (thigh + shank) at the mean stance: knees nearly straight
HIP_DROP = 0.012  # hips below the pelvis joint
SPINE_SEGMENTS = (  # child joint offset from its parent in the parent's frame (x, y, z) × H
    ("spine_lower", (0.0, 0.004, 0.062)),
    ("spine_middle", (0.0, 0.006, 0.060)),
    ("spine_upper", (0.0, -0.004, 0.060)),
    ("chest", (0.0, -0.006, 0.058)),
    ("neck_base", (0.0, -0.010, 0.062)),
)
SPINE_BEND_SHARE = np.array([0.12, 0.18, 0.24, 0.26, 0.20])  # how a torso angle is shared along the spine
NECK_OFFSET = (0.0, 0.014, 0.044)  # neck_base → neck, in the neck frame × H
HEAD_OFFSET = (0.0, 0.010, 0.040)  # neck → head (skull base), in the head frame × H
HEAD_TOP_OFFSET = (0.0, 0.018, 0.088)  # head → head_top, in the head frame × H
JAW_LOCAL = (-0.024, 0.030, -0.044)  # left jaw line, where it meets the chin cup, in the head frame × H
COLLAR_LOCAL_X, COLLAR_LOCAL_Y, COLLAR_DROP = 0.012, 0.024, 0.008  # collar joint: beside, ahead of and
# below the shoulder line, × H
FOOT = {  # from the ankle in the foot's own frame (x, y, z) × H: heel, ball of the foot, toe
    "heel": (0.0, -0.040, -0.036), "ball": (0.004, 0.100, -0.030), "toe": (0.002, 0.040, 0.004),
}
STANCE_HALF_WIDTH = 0.075  # ankles from the midline, × H
LEFT_FOOT_AHEAD = 0.030  # the left foot a little forward, × H
FOOT_TURN_OUT = (np.deg2rad(14.0), np.deg2rad(20.0))  # left, right toes turned outwards
KNEE_POLE = np.array([0.0, 1.0, 0.0])  # knees bend forwards

# ------------------------------------------------------------- motion ranges ---
WEIGHT_SHIFT_M = 0.012  # pelvis side-to-side, per unit style.weight_shift, scaled by H / 1.75 m
WEIGHT_SHIFT_HZ = (0.025, 0.07)
PELVIS_ROLL_PER_M = 1.2  # rad per metre of weight shift: the unloaded hip drops
SWAY_PITCH_RAD = 0.022  # torso forward/back sway per unit style.sway
SWAY_ROLL_RAD = 0.016
SWAY_YAW_RAD = 0.018
DYNAMICS_LEAN_RAD = 0.05  # extra forward lean from pp to ff while playing
BOW_TWIST_RAD = 0.05  # torso turn from frog to tip (the right shoulder follows the bow arm)
PHRASE_GESTURE_RAD = 0.035  # lean back before a phrase starts, then into it
PHRASE_REST_S = 0.8  # a silence this long before a note makes it a phrase start
PHRASE_PREP_S, PHRASE_PREP_WIDTH_S = 0.25, 0.22
PHRASE_INTO_S, PHRASE_INTO_WIDTH_S = 0.35, 0.45
ACTIVITY_TIME_S = 0.6  # how fast the dynamics lean follows playing/silence
BREATH_PITCH_RAD = 0.012  # chest extension per breath (a few mm at the sternum)
BREATH_COLLAR_RAD = 0.02  # shoulders rise per breath (≈ 2–3 mm)
BREATH_HZ_SPREAD = 0.15  # ± fraction: the breath rate drifts
HEAD_NOD_RAD = np.deg2rad(10.0)  # head pitched down onto the violin
HEAD_MOTION_RAD = 0.012  # small independent head motion
VIOLIN_MOTION_RAD = np.deg2rad(1.8)  # scroll rises and falls with the phrase


@dataclass
class BodyPose:
    """Torso, legs and head joints plus the frames the arms and the violin hang from (T frames).

    joints: name → (T, 3) m for every joint from pelvis to head_top, the collars and the legs.
    chest_R: (T, 3, 3) orientation of the chest (columns: its x right, y forward, z up).
    clavicle: side "r"/"l" → (3,) collar → shoulder vector in the chest frame at rest (m).
    """

    joints: dict[str, np.ndarray]
    chest_R: np.ndarray
    clavicle: dict[str, np.ndarray]
    breath: np.ndarray  # (T,) −1..1 breathing phase signal
    violin: V.ViolinPose

    def subset(self, idx: np.ndarray) -> BodyPose:
        """The same body at the frames ``idx`` only."""
        return BodyPose(joints={n: p[idx] for n, p in self.joints.items()}, chest_R=self.chest_R[idx],
                        clavicle=self.clavicle, breath=self.breath[idx],
                        violin=V.ViolinPose(self.violin.origin[idx], self.violin.R[idx]))

    def shoulder(self, side: str, protraction: np.ndarray | float = 0.0,
                 elevation: np.ndarray | float = 0.0) -> np.ndarray:
        """Shoulder joint (T, 3) m for clavicle protraction (forward) and elevation (up), rad, (T,) or ()."""
        T = self.chest_R.shape[0]
        sgn = 1.0 if side == "r" else -1.0
        pro = np.broadcast_to(np.asarray(protraction, dtype=np.float64), (T,))
        ele = np.broadcast_to(np.asarray(elevation, dtype=np.float64), (T,))
        ele = ele + BREATH_COLLAR_RAD * 0.5 * (1.0 + self.breath)
        R = K.rot_z(sgn * pro) @ K.rot_y(-sgn * ele)
        v = K.apply(self.chest_R @ R, self.clavicle[side])
        return self.joints[f"{side}_collar"] + v


def _phrase_starts(tab: NoteTable) -> np.ndarray:
    if tab.n == 0:
        return np.zeros(0)
    ends = np.maximum.accumulate(tab.end)
    prev_end = np.concatenate([[-np.inf], ends[:-1]])
    is_start = (tab.start - prev_end) >= PHRASE_REST_S
    return np.unique(tab.start[is_start])


def _activity(t: np.ndarray, tab: NoteTable) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed 'playing' (0..1) and the loudness of what is played (velocity, held through rests)."""
    if tab.n == 0:
        return np.zeros_like(t), np.full_like(t, 0.5)
    order = np.argsort(tab.start)
    st, en, vel = tab.start[order], np.maximum.accumulate(tab.end[order]), tab.velocity[order]
    keys, vals = [], []
    for i in range(st.size):
        gap_before = st[i] - (en[i - 1] if i else -np.inf)
        if gap_before >= PHRASE_REST_S or i == 0:
            keys.append(st[i])
            vals.append(1.0)
        nxt = st[i + 1] if i + 1 < st.size else np.inf
        if nxt - en[i] >= PHRASE_REST_S:
            keys.append(en[i] + ACTIVITY_TIME_S)
            vals.append(0.0)
    act = keyframes(t, np.array(keys), np.array(vals), np.full(len(keys), ACTIVITY_TIME_S), 0.0)
    loud = keyframes(t, st, vel, np.full(st.size, ACTIVITY_TIME_S), vel[0])
    return act, loud


def _phrase_gesture(t: np.ndarray, starts: np.ndarray) -> np.ndarray:
    out = np.zeros_like(t)
    for s0 in starts:
        u1 = (t - (s0 - PHRASE_PREP_S)) / PHRASE_PREP_WIDTH_S
        u2 = (t - (s0 + PHRASE_INTO_S)) / PHRASE_INTO_WIDTH_S
        out += -np.exp(-u1 * u1) + 0.7 * np.exp(-u2 * u2)
    return out


def _euler(pitch: np.ndarray, roll: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Body-frame turn: yaw about z, then roll about y (+ to the right), then pitch about x (+ forward)."""
    return K.rot_z(yaw) @ K.rot_y(roll) @ K.rot_x(-pitch)


def pose_body(t: np.ndarray, tab: NoteTable, performer: Performer, bow_progress: np.ndarray,
              rng: np.random.Generator) -> BodyPose:
    """Body joints and the violin's pose at frame times ``t`` (T,) s.

    bow_progress: (T,) 0 at the frog … 1 at the tip (the contact point along the
    hair), for the torso's small turn with the bow arm. Deterministic given ``rng``.
    """
    H = performer.height_m
    P = performer.proportions
    st = performer.style
    T = t.size
    scale = H / 1.75
    J: dict[str, np.ndarray] = {}

    # ---- slow signals
    ws = smooth_noise(t, rng, *WEIGHT_SHIFT_HZ, n=3)
    sway_p = smooth_noise(t, rng, 0.6 * st.sway_hz, 1.6 * st.sway_hz)
    sway_r = smooth_noise(t, rng, 0.5 * st.sway_hz, 1.4 * st.sway_hz)
    sway_y = smooth_noise(t, rng, 0.5 * st.sway_hz, 1.5 * st.sway_hz)
    head_n = smooth_noise(t, rng, 0.2, 0.6, n=4)
    vio_n = smooth_noise(t, rng, 0.5 * st.sway_hz, 1.5 * st.sway_hz, n=4)
    f_b = st.breath_hz * (1.0 + BREATH_HZ_SPREAD * smooth_noise(t, rng, 0.01, 0.04, n=2) / np.sqrt(2.0))
    dt = np.diff(t, prepend=t[0] - (t[1] - t[0] if T > 1 else 1.0))
    breath = np.sin(2.0 * np.pi * np.cumsum(f_b * dt) + rng.uniform(0, 2 * np.pi))
    act, loud = _activity(t, tab)
    gesture = _phrase_gesture(t, _phrase_starts(tab))

    # ---- legs and pelvis: feet planted, pelvis drifts, knees by IK
    l_th, l_sh = P.thigh * H, P.shank * H
    ankle_h = P.ankle_height * H
    hw = 0.5 * P.hip_width * H
    sx = STANCE_HALF_WIDTH * H * st.stance
    ankles = {"l": np.array([-sx, LEFT_FOOT_AHEAD * H, ankle_h]), "r": np.array([sx, 0.0, ankle_h])}
    shift = WEIGHT_SHIFT_M * st.weight_shift * scale * ws
    pelvis_xy = np.stack([shift, 0.5 * LEFT_FOOT_AHEAD * H + 0.004 * scale * sway_p], axis=1)
    reach = KNEE_REACH * (l_th + l_sh)
    dx = abs(hw - sx)
    dy = 0.5 * LEFT_FOOT_AHEAD * H
    z_hip = ankle_h + np.sqrt(max(reach * reach - dx * dx - dy * dy, 0.25 * reach ** 2))
    pelvis = np.column_stack([pelvis_xy, np.full(T, z_hip + HIP_DROP * H)])
    pelvis[:, 2] -= 0.5 * np.abs(shift) * 0.25  # a shifted pelvis sits a hair lower
    pelvis_R = _euler(0.3 * st.lean + 0.004 * sway_p, PELVIS_ROLL_PER_M * shift, 0.3 * SWAY_YAW_RAD * sway_y)
    J["pelvis"] = pelvis
    for side, sgn in (("l", -1.0), ("r", 1.0)):
        hip = pelvis + K.apply(pelvis_R, np.array([sgn * hw, 0.0, -HIP_DROP * H]))
        ankle = np.broadcast_to(ankles[side], (T, 3))
        knee, ankle_reached = K.two_bone_ik(hip, ankle, l_th, l_sh, KNEE_POLE + np.array([sgn * 0.15, 0, 0]))
        J[f"{side}_hip"], J[f"{side}_knee"], J[f"{side}_ankle"] = hip, knee, ankle_reached
        turn = FOOT_TURN_OUT[0] if side == "l" else -FOOT_TURN_OUT[1]
        Rf = K.rot_z(turn)
        heel = ankle_reached + Rf @ (np.array(FOOT["heel"]) * H)
        ball = ankle_reached + Rf @ (np.array(FOOT["ball"]) * H)
        J[f"{side}_heel"], J[f"{side}_ball"] = heel, ball
        J[f"{side}_toe"] = ball + Rf @ (np.array(FOOT["toe"]) * H)

    # ---- spine: the torso's angles shared along the chain
    pitch = (st.lean + st.sway * SWAY_PITCH_RAD * sway_p + DYNAMICS_LEAN_RAD * act * (loud - 0.6)
             + PHRASE_GESTURE_RAD * gesture - BREATH_PITCH_RAD * breath)
    roll = st.sway * SWAY_ROLL_RAD * sway_r - PELVIS_ROLL_PER_M * shift * 0.8
    yaw = st.sway * SWAY_YAW_RAD * sway_y + BOW_TWIST_RAD * act * (bow_progress - 0.5)
    pitch_rel = pitch - (0.3 * st.lean + 0.004 * sway_p)
    R = pelvis_R
    pos = pelvis
    for (name, off), share in zip(SPINE_SEGMENTS, SPINE_BEND_SHARE, strict=True):
        pos = pos + K.apply(R, np.array(off) * H)
        J[name] = pos
        if name != "neck_base":
            R = R @ _euler(share * pitch_rel / (1.0 - SPINE_BEND_SHARE[-1]), share * roll, share * yaw)
        if name == "chest":
            chest_R = R
    # neck and head: turned and tilted to the left, nodding onto the violin
    head_R = chest_R @ K.rot_z(st.head_turn + HEAD_MOTION_RAD * head_n) @ K.rot_y(-st.head_tilt) @ \
        K.rot_x(-HEAD_NOD_RAD - 0.5 * HEAD_MOTION_RAD * head_n)
    neck_R = K.blend_frames(chest_R, head_R, np.full(T, 0.5))
    J["neck"] = J["neck_base"] + K.apply(neck_R, np.array(NECK_OFFSET) * H)
    J["head"] = J["neck"] + K.apply(head_R, np.array(HEAD_OFFSET) * H)
    J["head_top"] = J["head"] + K.apply(head_R, np.array(HEAD_TOP_OFFSET) * H)

    # ---- collars; the clavicle vectors at rest, in the chest frame
    chest_z = sum(o[2] for _, o in SPINE_SEGMENTS[:4]) * H  # chest joint above the pelvis, at rest
    pelvis_z = z_hip + HIP_DROP * H
    sh_local_z = P.shoulder_height * H - pelvis_z - chest_z
    clav: dict[str, np.ndarray] = {}
    for side, sgn in (("l", -1.0), ("r", 1.0)):
        collar_local = np.array([sgn * COLLAR_LOCAL_X * H, COLLAR_LOCAL_Y * H, sh_local_z - COLLAR_DROP * H])
        J[f"{side}_collar"] = J["chest"] + K.apply(chest_R, collar_local)
        shoulder_local = np.array([sgn * 0.5 * P.shoulder_breadth * H, -0.004 * H, sh_local_z])
        clav[side] = shoulder_local - collar_local

    # ---- the violin: hold angles relative to the chest, chin cup under the jaw
    hold = K.rot_z(st.violin_yaw + 0.5 * VIOLIN_MOTION_RAD * vio_n) @ \
        K.rot_x(st.violin_pitch + VIOLIN_MOTION_RAD * (vio_n + 0.5 * gesture)) @ K.rot_y(st.violin_roll)
    Rv = chest_R @ hold
    jaw = J["head"] + K.apply(head_R, np.array(JAW_LOCAL) * H)
    origin = jaw - K.apply(Rv, V.CHINREST_LOCAL)
    violin = V.ViolinPose(origin=origin, R=Rv)
    return BodyPose(joints=J, chest_R=chest_R, clavicle=clav, breath=breath, violin=violin)

