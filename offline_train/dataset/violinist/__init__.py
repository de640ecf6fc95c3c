"""The procedural violinist: a kinematic model that plays a Performance (DESIGN.md §8).

:func:`perform` turns the played notes into the 75 joints of DESIGN.md §5 plus
the violin's and the bow's points, frame by frame::

    from offline_train.dataset.violinist import PERFORMERS, perform
    motion = perform(perf, PERFORMERS["anna"], n_frames=T, fps=60, seed=take_seed)
    motion.joints  # (T, 75, 3) float32, metres, native frame (x right, y forward, z up)

Frame ``t`` shows the pose at ``models.features.frame_times(T, fps)[t]`` =
``(t + 1) / fps`` s, the instant of the frame's last audio sample. Modules:
:mod:`.performers` (who plays), :mod:`.instrument` (violin and bow geometry),
:mod:`.kinematics` (rotations, IK), :mod:`.timeline` (note table, keyframed
signals), :mod:`.body`, :mod:`.bow_arm`, :mod:`.left_hand`, :mod:`.hands`,
:mod:`.sketch` (PNG of a few poses for checking by eye).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from models import skeleton as S
from models.features import SUPPORTED_FPS, frame_times
from offline_train.dataset.score import Performance

from . import instrument
from .body import pose_body
from .bow_arm import plan_bow, pose_right, usable_tips
from .left_hand import plan_left, pose_left
from .performers import PERFORMERS, Performer, Proportions, Style
from .timeline import ViolinistError, note_table

__all__ = ["Motion", "PERFORMERS", "Performer", "Proportions", "Style", "ViolinistError", "instrument",
           "perform"]

MAX_FRAMES = 60 * 60 * 60  # one hour at 60 fps: a guard against a mistaken frame count


@dataclass
class Motion:
    """The violinist's motion, T frames, metres, native frame (DESIGN.md §5).

    joints: (T, 75, 3) float32 in :data:`models.skeleton.NAMES` order.
    violin: (T, 4, 3) float32 points scroll, nut, bridge, endpin (:data:`instrument.VIOLIN_POINT_NAMES`).
    bow: (T, 2, 3) float32 points frog, tip: the two ends of the hair (0.65 m apart).
    contact: (T,) float32 contact point along the hair from the frog, m (0..0.65); in rests
    and pizzicato the point of the hair over the string's contact place.
    """

    joints: np.ndarray
    violin: np.ndarray
    bow: np.ndarray
    contact: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.joints.shape[0])


def _seed(seed: int, *names: str) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF] + [zlib.crc32(n.encode()) for n in names])


def perform(perf: Performance, performer: Performer, n_frames: int, fps: int = 60, seed: int = 0) -> Motion:
    """Play ``perf`` as ``performer``: the motion at ``n_frames`` frame times ``(t + 1) / fps`` s.

    Deterministic for the same (perf, performer, seed); different seeds give
    different sway, breathing and weight shifts. Frames past the last note show
    the player at rest, ready (bow above the string, violin held). Raises
    :class:`ViolinistError` for an unplayable Performance or bad arguments.
    """
    if not isinstance(performer, Performer):
        raise ViolinistError(f"expected a Performer (see PERFORMERS), got {type(performer).__name__}")
    if fps not in SUPPORTED_FPS:
        raise ViolinistError(f"fps must be one of {SUPPORTED_FPS}, got {fps}")
    if not (isinstance(n_frames, (int, np.integer)) and 0 < n_frames <= MAX_FRAMES):
        raise ViolinistError(f"n_frames must be an integer in 1..{MAX_FRAMES}, got {n_frames!r}")
    tab = note_table(perf)
    t = frame_times(int(n_frames), fps)
    body_seed = _seed(seed, performer.name, perf.name)

    # the bow arm's reach decides how far towards the tip the bow may go
    still = pose_body(t, tab, performer, np.full(t.size, 0.5), np.random.default_rng(body_seed))
    bplan = plan_bow(t, tab, performer, usable_tips(still, performer))
    body = pose_body(t, tab, performer, bplan.contact / instrument.BOW_HAIR_LENGTH,
                     np.random.default_rng(body_seed))
    right, bow = pose_right(bplan, body, performer)
    left = pose_left(plan_left(t, tab, performer), body, performer)

    parts = {**body.joints, **right, **left}
    missing = [n for n in S.NAMES if n not in parts]
    if missing:
        raise AssertionError(f"the violinist left joints unposed: {missing}")
    joints = np.stack([parts[n] for n in S.NAMES], axis=1)
    return Motion(joints=joints.astype(np.float32), violin=body.violin.points().astype(np.float32),
                  bow=bow.astype(np.float32), contact=bplan.contact.astype(np.float32))
