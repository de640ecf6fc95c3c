"""The procedural violinist: invariants on realistic Performances (DESIGN.md §5, §8)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from models import labels as L
from models import skeleton as S
from models.features import frame_times
from offline_train.dataset.performance import frame_labels
from offline_train.dataset.planner import fingering_candidates
from offline_train.dataset.score import Performance, PlayedNote
from offline_train.dataset.violinist import PERFORMERS, Motion, Performer, ViolinistError, instrument, perform
from offline_train.dataset.violinist import kinematics as K
from offline_train.dataset.violinist import timeline as TL

FPS = 60
SPAN_ST = {1: 0, 2: 2, 3: 3, 4: 5}  # semitones above the index, inside the planner's spans
OPEN = {s: L.OPEN_STRING_MIDI[s] for s in range(4)}


class Writer:
    """Appends PlayedNotes on a running clock; pitches follow from (string, position, finger)."""

    def __init__(self, rng: np.random.Generator, t0: float = 0.8) -> None:
        self.rng, self.t, self.notes, self.bow, self.chord = rng, t0, [], L.DOWN, 0

    @staticmethod
    def pitch(string: int, position: int, finger: int) -> int:
        if finger == 0:
            return OPEN[string]
        return OPEN[string] + int(instrument.POSITION_INDEX_ST[position]) + SPAN_ST[finger]

    def note(self, string, position, finger, dur, slur=False, gap=0.03, vel=None, vib=None, pizz=False,
             chord_with=None) -> None:
        if not slur and not pizz:
            self.bow = L.UP if self.bow == L.DOWN else L.DOWN
        vel = float(self.rng.uniform(0.4, 0.9)) if vel is None else vel
        vibrato = (dur >= 0.3 and finger > 0 and not pizz) if vib is None else vib
        kw = dict(vibrato_rate=float(self.rng.uniform(5.2, 6.8)),
                  vibrato_depth=float(self.rng.uniform(0.15, 0.3)), vibrato_onset=0.15) if vibrato else {}
        chord = 0
        if chord_with is not None:
            self.chord += 1
            chord = self.chord
        end = self.t + dur - (0.0 if slur else gap)
        self.notes.append(PlayedNote(self.pitch(string, position, finger), self.t, end, string, position,
                                     finger, None if pizz else self.bow, vel, new_stroke=not slur, pizz=pizz,
                                     chord=chord, **kw))
        if chord_with is not None:
            s2, p2, f2 = chord_with
            self.notes.append(PlayedNote(self.pitch(s2, p2, f2), self.t, end, s2, p2, f2, self.bow, vel,
                                         new_stroke=not slur, chord=chord, **kw))
        self.t += dur

    def rest(self, dur: float) -> None:
        self.t += dur


def make_performance(seed: int = 0, repeats: int = 1) -> Performance:
    """Scales over all strings and positions 1–7, détaché and slurs, long vibrato notes, double stops,
    rests and pizzicato; ``repeats`` copies of the programme for longer takes."""
    rng = np.random.default_rng(seed)
    w = Writer(rng)
    for _ in range(repeats):
        # détaché scale in 1st position from open G up the E string
        for s in (3, 2, 1, 0):
            for f in (0, 1, 2, 3):
                w.note(s, 0, f, 0.25)
        w.note(0, 0, 4, 0.5)
        # slurred groups of four crossing strings, 2nd–4th positions
        for pos in (1, 2, 3):
            for s in (2, 1):
                for j, f in enumerate((1, 2, 3, 4)):
                    w.note(s, pos, f, 0.16, slur=j > 0)
        w.rest(0.6)
        # shifting exercise on the A string, first finger, no vibrato: 1st → 3rd → 5th → 3rd → 1st
        for pos in (0, 2, 4, 2, 0):
            w.note(1, pos, 1, 0.28, vib=False)
        w.rest(0.4)
        # long notes with vibrato and shifts, 1st → 7th position, every string
        for s, pos, f in ((0, 0, 2), (0, 2, 1), (0, 4, 3), (0, 6, 2), (1, 6, 1), (1, 4, 4), (2, 3, 2),
                          (2, 1, 3), (3, 0, 1), (3, 2, 3), (3, 4, 2)):
            w.note(s, pos, f, 1.3, vel=float(rng.uniform(0.5, 1.0)))
        # double stops on neighbouring strings
        for (s1, p1, f1), (s2, p2, f2) in (((1, 0, 1), (0, 0, 3)), ((2, 0, 2), (1, 0, 0)),
                                           ((3, 0, 3), (2, 0, 1)), ((2, 2, 1), (1, 2, 3))):
            w.note(s1, p1, f1, 0.8, chord_with=(s2, p2, f2))
        w.rest(1.6)
        # pizzicato
        w.note(1, 0, 0, 0.45, pizz=True)
        w.note(2, 0, 2, 0.45, pizz=True)
        w.rest(0.7)
        # fast détaché high on the E and A strings
        for pos in (4, 5, 6):
            for f in (1, 2, 3, 4, 3, 2):
                w.note(0 if pos < 6 else 1, pos, f, 0.11, gap=0.02)
        w.note(0, 0, 0, 1.6)
        w.rest(2.8)
    perf = Performance("violinist test programme", "test", w.notes, duration=w.t + 1.0, tempo_bpm=96.0,
                       seed=seed)
    perf.check()
    return perf


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def perf() -> Performance:
    return make_performance(0)


@pytest.fixture(scope="module")
def n_frames(perf) -> int:
    return int(perf.duration * FPS)


@pytest.fixture(scope="module")
def motions(perf, n_frames) -> dict[str, Motion]:
    return {name: perform(perf, p, n_frames, FPS, seed=3) for name, p in PERFORMERS.items()}


@pytest.fixture(scope="module")
def labels(perf, n_frames) -> np.ndarray:
    return frame_labels(perf, n_frames, FPS)


# --------------------------------------------------------------------------- measurements
def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties)."""
    def rank(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return sums[inv] / counts[inv]
    ra, rb = rank(np.asarray(a, float)), rank(np.asarray(b, float))
    return float(np.corrcoef(ra, rb)[0, 1])


def bow_agreement(m: Motion, lab: np.ndarray, min_speed: float = 0.02) -> tuple[float, int]:
    """Share of bowed frames where the right wrist's x velocity has the bow label's sign (DOWN: +x)."""
    vx = np.gradient(m.joints[:, S.INDEX["r_wrist"], 0].astype(np.float64)) * FPS
    bowed = lab[:, 0] != L.NONE["bow"]
    moving = bowed & (np.abs(vx) > min_speed)
    want = np.where(lab[:, 0] == L.DOWN, 1.0, -1.0)
    return float(np.mean(np.sign(vx[moving]) == want[moving])), int(moving.sum())


def elbow_string_rho(m: Motion, lab: np.ndarray) -> float:
    bowed = (lab[:, 0] != L.NONE["bow"]) & (lab[:, 1] != L.NONE["string"])
    return spearman(lab[bowed, 1], m.joints[bowed, S.INDEX["r_elbow"], 2])


def wrist_position_rho(m: Motion, lab: np.ndarray) -> float:
    pressed = (lab[:, 2] != L.OPEN) & (lab[:, 2] != L.NONE["finger"])
    d = np.linalg.norm(m.joints[:, S.INDEX["l_wrist"]] - m.joints[:, S.INDEX["l_shoulder"]], axis=-1)
    return spearman(lab[pressed, 3], d[pressed])


def fingertip_errors(perf: Performance, m: Motion) -> np.ndarray:
    """Distance (m) of the pressing fingertip from its note's stop, every frame of every stopped note."""
    t = frame_times(m.n_frames, FPS)
    tips = {f: S.LEFT_TIPS[f] for f in range(1, 5)}
    out = []
    for n in perf.notes:
        if n.finger == 0 or n.harmonic:
            continue
        fr = np.flatnonzero((t >= n.start) & (t < n.end))
        if fr.size == 0:
            continue
        semis = np.full(fr.size, float(n.pitch - OPEN[n.string]))
        target = instrument.string_point_world(m.violin[fr], np.full(fr.size, n.string), semis)
        out.append(np.linalg.norm(m.joints[fr, tips[n.finger]] - target, axis=-1))
    return np.concatenate(out)


def frog_distance(m: Motion) -> np.ndarray:
    """(T,) distance (m) from the frog to the nearest joint of the right hand."""
    hand = m.joints[:, 13:36]
    return np.min(np.linalg.norm(hand - m.bow[:, :1], axis=-1), axis=1)


def max_speed(m: Motion) -> float:
    return float(np.max(np.linalg.norm(np.diff(m.joints.astype(np.float64), axis=0), axis=-1)) * FPS)


def max_accel(m: Motion) -> float:
    j = m.joints.astype(np.float64)
    return float(np.max(np.linalg.norm(j[2:] - 2 * j[1:-1] + j[:-2], axis=-1)) * FPS * FPS)


def string_level(notes: list[PlayedNote], i: int) -> float:
    """Bow string level of note i: its string, or the mean of its double stop's strings."""
    n = notes[i]
    if not n.chord:
        return float(n.string)
    return float(np.mean([m.string for m in notes if m.chord == n.chord]))


def crossing_allowance(notes: list[PlayedNote], i: int) -> float:
    """Time (s) at the end of note i that a crossing to the next note's string may take."""
    j = i + 1
    while j < len(notes) and notes[j].start == notes[i].start:
        j += 1
    if j >= len(notes) or notes[j].pizz:
        return 0.0
    d = abs(string_level(notes, j) - string_level(notes, i))
    return 0.0 if d == 0 else 0.08 + 0.05 * d


def local_points(m: Motion, idx: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Joints and bow points in the violin's own frame (l, s, h), from the reported violin points."""
    vp = instrument.violin_pose_from_points(m.violin)
    return (K.to_local(vp.origin, vp.R, m.joints.astype(np.float64)),
            K.to_local(vp.origin, vp.R, m.bow.astype(np.float64)))


def contact_local(m: Motion) -> np.ndarray:
    """(T, 3) the hair's contact point (frog + contact · hair direction) in violin coordinates."""
    _, bow = local_points(m)
    d = bow[:, 1] - bow[:, 0]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return bow[:, 0] + m.contact[:, None].astype(np.float64) * d


# --------------------------------------------------------------------------- contract
def test_shapes_dtypes_and_bow_geometry(motions, n_frames):
    for m in motions.values():
        assert m.joints.shape == (n_frames, S.N_JOINTS, 3) and m.joints.dtype == np.float32
        assert m.violin.shape == (n_frames, 4, 3) and m.violin.dtype == np.float32
        assert m.bow.shape == (n_frames, 2, 3) and m.bow.dtype == np.float32
        assert m.contact.shape == (n_frames,) and m.contact.dtype == np.float32
        assert np.all(np.isfinite(m.joints))
        assert 0.0 <= m.contact.min() and m.contact.max() <= instrument.BOW_HAIR_LENGTH
        hair = np.linalg.norm(m.bow[:, 1] - m.bow[:, 0], axis=-1)
        np.testing.assert_allclose(hair, instrument.BOW_HAIR_LENGTH, atol=1e-4)
        # the violin is rigid: nut–bridge is the string length in every frame
        np.testing.assert_allclose(np.linalg.norm(m.violin[:, 1] - m.violin[:, 2], axis=-1),
                                   np.hypot(instrument.STRING_LENGTH, instrument.STRING_HEIGHT_BRIDGE
                                            - instrument.STRING_HEIGHT_NUT), atol=1e-4)


def test_deterministic_and_seeded(perf, n_frames, motions):
    a = perform(perf, PERFORMERS["chen"], n_frames, FPS, seed=3)
    np.testing.assert_array_equal(a.joints, motions["chen"].joints)
    b = perform(perf, PERFORMERS["chen"], n_frames, FPS, seed=4)
    assert np.abs(b.joints - a.joints).max() > 1e-3  # another take sways differently …
    assert np.median(fingertip_errors(perf, b)) < 0.006  # … and still plays the same notes


def test_performers_differ():
    assert len(PERFORMERS) >= 4
    heights = sorted(p.height_m for p in PERFORMERS.values())
    assert heights[0] <= 1.56 and heights[-1] >= 1.89
    props = {(p.proportions.upper_arm, p.proportions.forearm, p.proportions.shoulder_breadth)
             for p in PERFORMERS.values()}
    styles = {(p.style.violin_yaw, p.style.sway, p.style.bow_home) for p in PERFORMERS.values()}
    assert len(props) == len(PERFORMERS) and len(styles) == len(PERFORMERS)
    with pytest.raises(ValueError, match="height"):
        Performer("giant", 2.5)


# --------------------------------------------------------------------------- invariants
def test_body_height_read_off_the_bones(motions):
    """The engine and the datasets scale by a height estimated from bones: within 2 % of the true one."""
    for name, m in motions.items():
        h = S.body_height(m.joints)
        assert abs(h - PERFORMERS[name].height_m) < 0.02 * PERFORMERS[name].height_m, (name, h)
        assert S.body_height(1.1 * m.joints[0]) == pytest.approx(1.1 * S.body_height(m.joints[0]), rel=1e-6)


def test_bone_lengths_constant(motions):
    for name, m in motions.items():
        bl = S.bone_lengths(m.joints.astype(np.float64))
        assert np.abs(bl - bl[0]).max() < 1e-4, name  # 0.1 mm, fingers included
        assert bl.min() > 0.004, name


def test_speed_and_smoothness(motions):
    for name, m in motions.items():
        assert max_speed(m) < 8.0, name  # m/s, any joint
        assert max_accel(m) < 400.0, name  # m/s², no steps between frames
        contact_speed = np.abs(np.diff(m.contact)) * FPS
        assert contact_speed.max() < 3.0, name  # bow speed within what détaché reaches


def _signed_bends(m: Motion, side: str) -> np.ndarray:
    """(4, T) each finger's bend (the sin-weighted normals of its two bends) along its hand's knuckle line
    (pinky → index knuckle)."""
    j = m.joints.astype(np.float64)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    knuckles = unit(j[:, S.INDEX[f"{side}_index_mcp"]] - j[:, S.INDEX[f"{side}_pinky_mcp"]])
    out = []
    for finger in ("index", "middle", "ring", "pinky"):
        a, b, c, d = (j[:, S.INDEX[f"{side}_{finger}_{x}"]] for x in ("mcp", "pip", "dip", "tip"))
        d1, d2, d3 = unit(b - a), unit(c - b), unit(d - c)
        out.append(np.sum((np.cross(d1, d2) + np.cross(d2, d3)) * knuckles, -1))
    return np.array(out)


def test_left_fingers_flex_towards_the_palm(motions):
    """The left fingers bend in their anatomical plane (hands.flexion_pole), so a finger's bend never turns
    round across its knuckle line. With a pole fixed in the hand, a finger reaching to the side bent sideways
    or backwards (a bend of +1.2 along the line, where flexion is −0.2 to −1.3)."""
    for name, m in motions.items():
        bends = _signed_bends(m, "l")
        assert bends.max() < -0.1, (name, bends.max())


def test_no_bone_turns_by_more_than_30_degrees_in_a_frame(motions):
    """Fast shifts, drops and crossings: the hand turns, the fingers move and the thumb slides at bounded
    speeds (left_hand: FINGER_SPEED_MPS, HAND_TURN_RATE, THUMB_SPEED_MPS, SHIFT_PEAK_MPS), so no humanoid
    bone's rotation, local or global, turns by more than 30° between frames at 60 fps (it was up to 177°)."""
    from models import humanoid as H

    for name, m in motions.items():
        turn = H.bone_turns(m.joints.astype(np.float64))  # the larger of the local and the global turn
        assert turn.max() < 30.0, (name, H.BONE_NAMES[turn.max(0).argmax()], turn.max())


def test_bow_direction_follows_the_label(motions, labels):
    for name, m in motions.items():
        share, n = bow_agreement(m, labels)
        assert n > 1000 and share >= 0.9, (name, share, n)


def test_right_elbow_rises_from_e_to_g(motions, labels):
    for name, m in motions.items():
        assert elbow_string_rho(m, labels) >= 0.3, name


def test_left_wrist_nears_the_shoulder_in_high_positions(motions, labels):
    for name, m in motions.items():
        assert wrist_position_rho(m, labels) <= -0.3, name


def shift_allowance(notes: list[PlayedNote], i: int) -> float:
    """Time (s) at the end of note i that a shift (or a finger hop) to the next stopped note may take:
    50 ms + 10 ms per semitone the hand travels."""
    later = [n for n in notes[i + 1:] if n.finger > 0 and n.start > notes[i].start]
    if not later:
        return 0.0
    d = abs(instrument.POSITION_INDEX_ST[later[0].position] - instrument.POSITION_INDEX_ST[notes[i].position])
    return 0.05 + 0.01 * d


def test_pressed_fingertip_on_its_stop(perf, motions):
    """The pressing fingertip is within 1 cm of its note's stop while the note sounds (the note's end
    may already belong to the shift to the next note: :func:`shift_allowance`)."""
    t = frame_times(next(iter(motions.values())).n_frames, FPS)
    notes = sorted(perf.notes, key=lambda n: n.start)
    for name, m in motions.items():
        err = fingertip_errors(perf, m)
        assert np.mean(err < 0.01) >= 0.97, name
        for i, n in enumerate(notes):
            if n.finger == 0:
                continue
            fr = np.flatnonzero((t >= n.start) & (t < n.end - shift_allowance(notes, i)))
            if fr.size == 0:
                continue
            target = instrument.string_point_world(m.violin[fr], np.full(fr.size, n.string),
                                                   np.full(fr.size, float(n.pitch - OPEN[n.string])))
            e = np.linalg.norm(m.joints[fr, S.LEFT_TIPS[n.finger]] - target, axis=-1)
            assert e.max() < 0.01, (name, n)


def test_idle_fingers_hover_and_open_strings_are_free(perf, motions):
    m = motions["anna"]
    loc, _ = local_points(m)
    t = frame_times(m.n_frames, FPS)
    for n in perf.notes:
        if n.finger != 0 or n.pizz or n.chord:
            continue
        fr = np.flatnonzero((t >= n.start + 0.06) & (t < n.end - 0.06))
        for f in range(1, 5):  # no finger touches the open string being played
            tip = loc[fr, S.LEFT_TIPS[f]]
            on = instrument.string_local(float(n.string), np.clip(instrument.NUT_S - tip[:, 1], 0, 0.33))
            assert np.all(tip[:, 2] - on[:, 2] > 0.005), (n, f)


def test_right_hand_holds_the_frog(motions):
    for name, m in motions.items():
        assert frog_distance(m).max() < 0.03, name


def test_bow_on_the_string_between_bridge_and_fingerboard(perf, motions, labels):
    """While a single note sounds the hair touches its string 1–5 cm from the bridge (a crossing to
    the next note's string may take the note's last 80 ms + 50 ms per string crossed)."""
    notes = sorted(perf.notes, key=lambda n: n.start)
    t = frame_times(labels.shape[0], FPS)
    for name, m in motions.items():
        c = contact_local(m)
        for i, n in enumerate(notes):
            if n.chord or n.pizz:
                continue
            fr = np.flatnonzero((t >= n.start + 0.02) & (t < n.end - crossing_allowance(notes, i)))
            if fr.size == 0:
                continue
            x = instrument.NUT_S - c[fr, 1]
            from_bridge = instrument.STRING_LENGTH - x
            assert np.all((from_bridge > 0.009) & (from_bridge < 0.051)), (name, n)
            on = instrument.string_local(float(n.string), x)
            assert np.linalg.norm(c[fr] - on, axis=-1).max() < 0.002, (name, n)


def test_double_stop_bow_between_the_strings(perf, motions):
    m = motions["ben"]
    c = contact_local(m)
    t = frame_times(m.n_frames, FPS)
    notes = sorted(perf.notes, key=lambda n: n.start)
    chords = {}
    for i, n in enumerate(notes):
        if n.chord:
            chords.setdefault(n.chord, []).append((i, n))
    assert len(chords) >= 4
    for members in chords.values():
        ns = [n for _, n in members]
        last = max(i for i, _ in members)
        fr = np.flatnonzero((t >= ns[0].start + 0.02) & (t < ns[0].end - crossing_allowance(notes, last)))
        x = instrument.NUT_S - c[fr, 1]
        lat = [instrument.string_local(float(n.string), x)[:, 0] for n in ns]
        lo, hi = np.minimum(*lat), np.maximum(*lat)
        assert np.all((c[fr, 0] > lo + 0.002) & (c[fr, 0] < hi - 0.002)), ns


def test_violin_hold(motions):
    for name, m in motions.items():
        vp = instrument.violin_pose_from_points(m.violin)
        a, b = vp.R[:, :, 1], vp.R[:, :, 0]  # neck direction, across towards the E side
        yaw_left = np.degrees(np.arctan2(-a[:, 0], a[:, 1]))
        assert np.all((yaw_left > 28) & (yaw_left < 47)), name
        roll = np.degrees(np.arcsin(-b[:, 2]))  # E side down = G side up
        assert np.all((roll > 18) & (roll < 37)), name
        shoulders = 0.5 * (m.joints[:, S.INDEX["l_shoulder"], 2] + m.joints[:, S.INDEX["r_shoulder"], 2])
        assert np.all(np.abs(m.violin[:, 0, 2] - shoulders) < 0.15), name  # scroll near shoulder height
        # chin on the chin rest: the chin cup lies under the head, below the skull base
        cup = vp.point(instrument.CHINREST_LOCAL)
        head = m.joints[:, S.INDEX["head"]]
        assert np.all(np.linalg.norm(head[:, :2] - cup[:, :2], axis=-1) < 0.1), name
        assert np.all((head[:, 2] - cup[:, 2] > 0.05) & (head[:, 2] - cup[:, 2] < 0.14)), name
        # the instrument moves with the upper body: its frame relative to the chest barely changes
        chest = m.joints[:, S.INDEX["chest"]]
        rel = m.violin[:, 3] - chest
        assert np.abs(rel - rel.mean(axis=0)).max() < 0.04, name


def test_nothing_passes_through_the_violin(motions):
    """The hair lies on the strings, never in the wood; the hands touch the instrument but do not enter it
    (joint centres may come a few mm into the outline where the palm rests against the rib)."""
    for name, m in motions.items():
        joints, bow = local_points(m)
        u = np.linspace(0.0, 1.0, 60)
        hair = bow[:, :1] + u[None, :, None] * (bow[:, 1:] - bow[:, :1])
        body, neck = instrument.penetration(hair)
        assert body.max() < 0.001 and neck.max() < 0.001, name
        body, neck = instrument.penetration(joints[:, 12:36])  # right hand
        assert body.max() < 0.002 and neck.max() < 0.002, name
        body, neck = instrument.penetration(joints[:, 39:63])  # left hand
        assert neck.max() < 0.002 and body.max() < 0.008, name


def test_bow_and_bow_hand_keep_off_the_head(motions):
    for name, m in motions.items():
        H = PERFORMERS[name].height_m
        J = m.joints.astype(float)
        head, top = J[:, S.INDEX["head"]], J[:, S.INDEX["head_top"]]
        skull = head + 0.45 * (top - head) + np.array([0.0, 0.02 * H, 0.0])  # middle of the skull
        hand = np.linalg.norm(J[:, 12:36] - skull[:, None], axis=-1).min(axis=1)
        assert hand.min() > 0.15, name
        a, b = m.bow[:, 0].astype(float), m.bow[:, 1].astype(float)
        u = np.clip(K.dot(skull - a, b - a) / K.dot(b - a, b - a), 0.0, 1.0)
        assert np.linalg.norm(a + u[:, None] * (b - a) - skull, axis=-1).min() > 0.11, name


def test_violin_rests_on_the_collarbone(motions):
    """Between jaw and shoulder: the back of the violin lies over the inner half of the left collarbone,
    at most a shoulder rest's height above it."""
    for name, m in motions.items():
        vp = instrument.violin_pose_from_points(m.violin)
        ls, ss = np.meshgrid(np.linspace(-0.1, 0.1, 41), np.linspace(0.0, 0.2, 41))
        back = np.stack([ls.ravel(), ss.ravel(), np.full(ls.size, -instrument.RIB_HEIGHT)], axis=1)
        fr = np.arange(0, m.n_frames, 25)
        pts = K.rigid(vp.origin[fr], vp.R[fr], back)
        collar = m.joints[fr, S.INDEX["l_collar"]].astype(float)
        shoulder = m.joints[fr, S.INDEX["l_shoulder"]].astype(float)
        for u in (0.25, 0.5):
            c = (1 - u) * collar + u * shoulder
            d = np.linalg.norm(pts[:, :, :2] - c[:, None, :2], axis=-1)
            k = d.argmin(axis=1)
            assert np.all(d[np.arange(fr.size), k] < 0.01), name  # the violin is above this point …
            gap = pts[np.arange(fr.size), k, 2] - c[:, 2]
            assert np.all((gap > 0.0) & (gap < 0.07)), (name, u, gap.min(), gap.max())  # … resting on it


def test_standing_body(motions):
    for name, m in motions.items():
        H = PERFORMERS[name].height_m
        pelvis_z = m.joints[:, S.INDEX["pelvis"], 2]
        assert np.all(np.abs(pelvis_z / H - 0.53) < 0.02), name
        for j in ("l_ankle", "r_ankle", "l_toe", "r_toe", "l_heel", "r_heel"):
            assert np.ptp(m.joints[:, S.INDEX[j]], axis=0).max() < 1e-5, (name, j)  # feet planted
        shift = np.ptp(m.joints[:, S.INDEX["pelvis"], 0])
        assert 0.005 < shift < 0.08, name  # slow weight shifts, not a frozen pelvis
        head_top = m.joints[:, S.INDEX["head_top"], 2]
        assert np.all(np.abs(head_top - H) < 0.05 * H), name
        # the head tilts to the left (towards −x) onto the violin
        tilt = m.joints[:, S.INDEX["head_top"], 0] - m.joints[:, S.INDEX["neck"], 0]
        assert np.all(tilt < -0.01), name


def test_breathing_moves_the_shoulders():
    """The left collarbone rises and falls against the upper spine at the performer's breath rate."""
    perf = make_performance(1, repeats=2)
    T = int(perf.duration * FPS)
    for p in PERFORMERS.values():
        m = perform(perf, p, T, FPS, seed=0)
        J = m.joints.astype(float)
        clav = K.normalize(J[:, S.INDEX["l_shoulder"]] - J[:, S.INDEX["l_collar"]])
        spine = K.normalize(J[:, S.INDEX["neck_base"]] - J[:, S.INDEX["chest"]])
        z = np.arccos(np.clip(K.dot(clav, spine), -1, 1))
        assert 0.002 < np.ptp(z) < 0.05, p.name  # small: a few mm at the shoulder
        spec = np.abs(np.fft.rfft((z - z.mean()) * np.hanning(T)))
        f = np.fft.rfftfreq(T, 1 / FPS)
        band = (f > 0.1) & (f < 2.0)
        peak = f[band][np.argmax(spec[band])]
        assert abs(peak - p.style.breath_hz) < 0.06, (p.name, peak)


def test_shifts_take_time_and_arrive_on_the_note(perf, motions):
    m = motions["dara"]
    loc, _ = local_points(m)
    s = loc[:, S.INDEX["l_wrist"], 1]  # along the neck
    t = frame_times(m.n_frames, FPS)
    stopped = [n for n in perf.notes if n.finger > 0 and n.chord == 0 and not n.pizz]
    checked = 0
    for a, b in zip(stopped[:-1], stopped[1:], strict=True):
        d_st = instrument.POSITION_INDEX_ST[b.position] - instrument.POSITION_INDEX_ST[a.position]
        if abs(d_st) < 2 or b.start - a.end > 0.1 or a.vibrato_rate or b.vibrato_rate:
            continue
        i0, i1 = np.searchsorted(t, [a.start + 0.5 * (a.end - a.start), b.start + 0.25 * (b.end - b.start)])
        seg = s[i0:i1]
        s_from, s_to = np.median(s[i0:i0 + 3]), np.median(s[i1 - 3:i1])
        u = (seg - s_from) / (s_to - s_from)
        k05, k95 = np.argmax(u > 0.05), np.argmax(u > 0.95)
        dur = (k95 - k05 + 1) / FPS  # frames from leaving to arriving
        assert 0.03 <= dur <= 0.2, (a, b, dur)
        assert t[i0 + k95] <= b.start + 1.0 / FPS, (a, b)  # arrived when the new note starts
        assert t[i0 + k05] >= a.end - 0.1, (a, b)  # left at the end of the old note, not before
        checked += 1
    assert checked >= 4


def test_vibrato_oscillates_the_fingertip(perf, motions):
    m = motions["emil"]
    loc, _ = local_points(m)
    t = frame_times(m.n_frames, FPS)
    long = [n for n in perf.notes
            if n.vibrato_rate > 0 and n.finger > 0 and n.chord == 0 and n.duration > 1.0]
    assert len(long) >= 5
    width = PERFORMERS["emil"].style.vibrato_width
    for n in long:
        fr = np.flatnonzero((t >= n.start + n.vibrato_onset + 0.3) & (t < n.end - 0.1))
        # the pitch's distance along the string: the fingertip follows it, the hand swings by the width
        stop = instrument.stop_distance(n.pitch - OPEN[n.string])
        want = n.vibrato_depth * instrument.metres_per_semitone(stop)
        for j, scale in ((S.LEFT_TIPS[n.finger], 1.0), (S.INDEX["l_wrist"], width)):
            s = loc[fr, j, 1] - loc[fr, j, 1].mean()
            spec = np.abs(np.fft.rfft(s * np.hanning(s.size), n=8 * s.size))
            f = np.fft.rfftfreq(8 * s.size, 1 / FPS)
            assert abs(f[np.argmax(spec)] - n.vibrato_rate) < 0.5, n
            amp = np.sqrt(2) * s.std()
            assert 0.8 * scale * want < amp < 1.2 * scale * want and 0.0005 < amp < 0.008, (n, j, amp, want)


def test_rests_show_a_ready_pose(perf, motions):
    m = motions["anna"]
    t = frame_times(m.n_frames, FPS)
    last = max(n.end for n in perf.notes)
    tail = t > last + 1.0
    assert tail.sum() > 20
    c = contact_local(m)
    x = instrument.NUT_S - c[:, 1]
    nearest = np.min(np.stack([c[:, 2] - instrument.string_local(float(s), np.clip(x, 0, 0.33))[:, 2]
                               for s in range(4)]), axis=0)
    assert np.all(nearest[tail] > 0.01)  # bow lifted off the strings …
    assert np.all(nearest[tail] < 0.12)  # … but ready above them
    assert frog_distance(m)[tail].max() < 0.03  # still in the hand
    speed = np.linalg.norm(np.diff(m.joints[tail], axis=0), axis=-1).max() * FPS
    assert speed < 0.3  # calm
    first = min(n.start for n in perf.notes)
    lead = t < first - 0.3
    assert np.all(nearest[lead] > 0.008)  # lead-in: bow above the string before the first note


def test_pizzicato_plucks_near_the_fingerboard_end(perf, motions):
    m = motions["chen"]
    loc, _ = local_points(m)
    t = frame_times(m.n_frames, FPS)
    pizz = [n for n in perf.notes if n.pizz]
    assert pizz
    for n in pizz:
        f = int(np.searchsorted(t, n.start)) - 1  # just before the pluck
        tip = loc[f, S.RIGHT_TIPS[1]]
        x = instrument.NUT_S - tip[1]
        assert 0.22 < x < instrument.STRING_LENGTH - 0.03, x  # near the fingerboard's end, off the bridge
        on = instrument.string_local(float(n.string), x)
        assert np.linalg.norm(tip - on) < 0.012
    assert frog_distance(m).max() < 0.03  # the bow stays in the hand


# --------------------------------------------------------------------------- speed, edge cases, errors
def test_three_minutes_in_well_under_ten_seconds():
    perf = make_performance(2, repeats=5)
    assert perf.duration > 180
    T = int(perf.duration * FPS)
    t0 = time.perf_counter()
    m = perform(perf, PERFORMERS["ben"], T, FPS, seed=1)
    elapsed = time.perf_counter() - t0
    assert m.joints.shape[0] == T
    assert elapsed < 10.0, elapsed


def test_thirty_fps_shows_the_same_instants(perf):
    T60 = int(perf.duration * 60)
    a = perform(perf, PERFORMERS["emil"], T60, 60, seed=5)
    b = perform(perf, PERFORMERS["emil"], T60 // 2, 30, seed=5)
    # frame t at 30 fps is the instant (t + 1) / 30 = frame 2t + 1 at 60 fps
    diff = np.linalg.norm(b.joints - a.joints[1::2][: b.n_frames], axis=-1)
    assert np.median(diff) < 0.002 and diff.max() < 0.05


def test_edge_cases_play():
    empty = Performance("silence", "test", [], duration=2.0, tempo_bpm=60.0)
    m = perform(empty, PERFORMERS["anna"], 120)
    assert np.all(np.isfinite(m.joints)) and max_speed(m) < 1.0
    only_pizz = Performance("pizz", "test", [PlayedNote(69, 0.5, 0.9, L.A, 0, 0, None, pizz=True)],
                            duration=2.0, tempo_bpm=60.0)
    m = perform(only_pizz, PERFORMERS["dara"], 120)
    assert np.all(np.isfinite(m.joints)) and frog_distance(m).max() < 0.03
    one = Performance("one", "test", [PlayedNote(72, 0.2, 3.0, L.A, 0, 2, L.DOWN, vibrato_rate=6.0,
                                                 vibrato_depth=0.2)], duration=2.0, tempo_bpm=60.0)
    m = perform(one, PERFORMERS["ben"], 240)  # frames beyond the performance: still held, at rest
    assert m.n_frames == 240 and np.all(np.isfinite(m.joints))


def test_errors_say_what_was_expected(perf):
    with pytest.raises(ViolinistError, match="Performer"):
        perform(perf, "anna", 100)
    with pytest.raises(ViolinistError, match="fps"):
        perform(perf, PERFORMERS["anna"], 100, fps=50)
    with pytest.raises(ViolinistError, match="n_frames"):
        perform(perf, PERFORMERS["anna"], 0)
    bad = Performance("bad", "test", [PlayedNote(69, 0.5, 0.4, L.A, 0, 0, L.DOWN)], duration=1.0,
                      tempo_bpm=60.0)
    with pytest.raises(ViolinistError, match="played note 0"):
        perform(bad, PERFORMERS["anna"], 60)
    bad = Performance("bad", "test", [PlayedNote(69, 0.1, 0.4, 7, 0, 0, L.DOWN)], duration=1.0,
                      tempo_bpm=60.0)
    with pytest.raises(ViolinistError, match="out of range"):
        perform(bad, PERFORMERS["anna"], 60)


# --------------------------------------------------------------------------- building blocks
def test_two_bone_ik_keeps_lengths_and_bends_towards_the_pole():
    rng = np.random.default_rng(0)
    root = rng.normal(size=(200, 3))
    target = root + rng.normal(size=(200, 3)) * 0.4
    pole = np.array([0.0, 0.0, 1.0])
    mid, end = K.two_bone_ik(root, target, 0.3, 0.25, pole)
    np.testing.assert_allclose(np.linalg.norm(mid - root, axis=-1), 0.3, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(end - mid, axis=-1), 0.25, atol=1e-12)
    d = np.linalg.norm(target - root, axis=-1)
    ok = (d < 0.549) & (d > 0.051)
    np.testing.assert_allclose(end[ok], target[ok], atol=1e-9)
    axis = K.normalize(target - root)
    perp = (mid - root) - K.dot(mid - root, axis)[:, None] * axis
    assert np.all(K.dot(perp, pole - K.dot(pole, axis)[:, None] * axis)[ok] > 0)
    # soft reach: never fully straight, exact well inside the reach
    mid_s, end_s = K.two_bone_ik(root, target, 0.3, 0.25, pole, soft_from=0.9)
    inner = d < 0.9 * 0.55
    np.testing.assert_allclose(end_s[inner], target[inner], atol=1e-9)
    assert np.all(np.linalg.norm(end_s - root, axis=-1) <= 0.55 - 1e-6 + 1e-12)


def test_finger_ik_reaches_with_exact_phalanges():
    rng = np.random.default_rng(1)
    mcp = np.zeros((100, 3))
    target = np.column_stack([rng.uniform(0.03, 0.07, 100), rng.uniform(-0.01, 0.01, 100),
                              rng.uniform(-0.04, 0.0, 100)])
    pip, dip, tip = K.finger_ik(mcp, target, (0.045, 0.027, 0.02), 0.35, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(pip - mcp, axis=-1), 0.045, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(dip - pip, axis=-1), 0.027, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tip - dip, axis=-1), 0.02, atol=1e-12)
    np.testing.assert_allclose(tip, target, atol=1e-9)
    # the distal joint is flexed by the asked angle, in the same sense as the middle joint
    m, d = dip - pip, tip - dip
    ang = np.arccos(np.clip(K.dot(K.normalize(m), K.normalize(d)), -1, 1))
    np.testing.assert_allclose(ang, 0.35, atol=1e-9)


def test_keyframes_are_continuous_and_arrive_on_time():
    t = np.linspace(0, 3, 3001)
    keys = np.array([0.5, 1.0, 1.05, 2.0])
    vals = np.array([1.0, -1.0, 2.0, 0.0])
    durs = np.array([0.2, 0.3, 0.3, 0.5])  # the second and third overlap: they add up
    y = TL.keyframes(t, keys, vals, durs, 0.0)
    assert y[0] == 0.0 and abs(y[-1]) < 1e-12
    assert abs(y[np.searchsorted(t, 0.5)] - 1.0) < 1e-9  # reached at its key time
    assert np.abs(np.diff(y)).max() < 0.02  # continuous
    assert y[np.searchsorted(t, 0.29)] == 0.0  # nothing before a transition starts
    with pytest.raises(ViolinistError):
        TL.keyframes(t, keys[::-1], vals, durs, 0.0)


def test_frames_rotations_and_rigid_fit():
    rng = np.random.default_rng(2)
    R = K.frame(rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), "zx")
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(K.rot_z(np.pi / 2) @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)
    o = rng.normal(size=(50, 3))
    world = K.rigid(o, R, instrument.VIOLIN_POINTS_LOCAL)
    o2, R2 = K.kabsch(instrument.VIOLIN_POINTS_LOCAL, world)
    np.testing.assert_allclose(o2, o, atol=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)


def test_stop_distances_and_position_table():
    assert instrument.stop_distance(12) == pytest.approx(instrument.STRING_LENGTH / 2)
    assert instrument.semitones_at(instrument.stop_distance(7.3)) == pytest.approx(7.3)
    st = instrument.POSITION_INDEX_ST
    assert st[0] == 2 and 3 <= st[1] <= 4 and st[2] == 5 and st[3] == 7 and 8 <= st[4] <= 9
    assert np.all(np.diff(st) > 0)
    # every (string, position, finger) of the generator is one the fingering planner accepts
    for n in make_performance(0).notes:
        if n.finger:
            assert (n.string, n.position, n.finger) in fingering_candidates(n.pitch), n


def test_sketch_writes_a_png(tmp_path, motions):
    from offline_train.dataset.violinist.sketch import draw

    m = motions["anna"]
    out = draw(m.joints, m.violin, m.bow, [10, 200], tmp_path / "poses.png", views=("front", "bow_side"))
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_quick_changes_between_arco_and_pizzicato_stay_humanly_fast():
    """Bowed notes right before and after pizzicato (as in the Polonaise): the hand still has to travel."""
    w = Writer(np.random.default_rng(3))
    for gap_before, gap_after in ((0.14, 0.0), (0.05, 0.1), (0.3, 0.02)):
        for f in (1, 2, 3):
            w.note(1, 0, f, 0.15, gap=0.01)
        w.note(1, 0, 3, 0.14, chord_with=(2, 0, 2))  # a bowed double stop, then straight to pizzicato
        w.rest(gap_before)
        w.note(2, 0, 2, 0.28, pizz=True)
        w.note(1, 0, 0, 0.28, pizz=True)
        w.rest(gap_after)
        for f in (3, 2, 1):
            w.note(0, 0, f, 0.15, gap=0.01)
        w.rest(0.5)
    perf = Performance("arco-pizz", "test", w.notes, duration=w.t + 0.5, tempo_bpm=120.0)
    perf.check()
    n = int(perf.duration * FPS)
    for name in sorted(PERFORMERS):
        m = perform(perf, PERFORMERS[name], n_frames=n, fps=FPS)
        assert max_speed(m) <= 8.0, f"{name}: {max_speed(m):.2f} m/s"


def test_slerp_frames_is_exact_at_the_ends_and_continuous_through_a_half_turn():
    from scipy.spatial.transform import Rotation

    from offline_train.dataset.violinist import kinematics as KK

    T = 200
    ang = np.deg2rad(np.linspace(170.0, 190.0, T))  # the target frame turns through a half turn
    R1 = Rotation.from_rotvec(ang[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    R0 = np.broadcast_to(np.eye(3), (T, 3, 3))
    np.testing.assert_allclose(KK.slerp_frames(R0, R1, np.zeros(T)), R0, atol=1e-12)
    np.testing.assert_allclose(KK.slerp_frames(R0, R1, np.ones(T)), R1, atol=1e-9)
    mid = KK.slerp_frames(R0, R1, np.full(T, 0.5))
    steps = Rotation.from_matrix(np.swapaxes(mid[:-1], -1, -2) @ mid[1:]).magnitude()
    assert np.max(steps) < np.deg2rad(1.0)  # no flip from one side to the other
    lin = KK.blend_frames(R0, R1, np.full(T, 0.5))
    lin_steps = Rotation.from_matrix(np.swapaxes(lin[:-1], -1, -2) @ lin[1:]).magnitude()
    assert np.max(lin_steps) > np.deg2rad(30.0)  # what the linear blend does there


def test_instrument_estimated_from_the_joints_is_near_the_true_one(motions):
    """What the viewer (and the preview of a stream) draws without instrument data: close to the truth."""
    def unit(v):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def angle_deg(u, v):
        return np.degrees(np.arccos(np.clip((unit(u) * unit(v)).sum(-1), -1.0, 1.0)))

    for name, m in motions.items():
        violin, bow = instrument.estimate_from_joints(m.joints)
        assert violin.shape == m.violin.shape and bow.shape == m.bow.shape
        assert np.linalg.norm(violin[:, 3] - m.violin[:, 3], axis=-1).mean() < 0.05, name  # endpin
        assert angle_deg(violin[:, 0] - violin[:, 3], m.violin[:, 0] - m.violin[:, 3]).mean() < 10, name
        assert np.linalg.norm(bow[:, 0] - m.bow[:, 0], axis=-1).mean() < 0.05, name  # frog
        bow_err = angle_deg(bow[:, 1] - bow[:, 0], m.bow[:, 1] - m.bow[:, 0])
        assert np.median(bow_err) < 10 and bow_err.mean() < 15, name  # (4–7° mean on built takes)
