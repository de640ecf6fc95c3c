"""Virtual performers: body proportions and playing style.

Segment lengths are fractions of body height H (Drillis & Contini, DESIGN.md
§8) with individual variation of a few per cent; the style fields are the
habits a teacher would name (how much bow, where in the bow, how high the
right elbow, how much the body sways). Five performers of 1.55–1.90 m give a
cross-performer split; ``offline_train.dataset.build`` holds out the last by
name ("emil", of middle height, so the held-out player is no extrapolation).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

HEIGHT_RANGE_M = (1.40, 2.10)  # heights a Performer accepts


@dataclass(frozen=True)
class Proportions:
    """Segment lengths and landmark heights as fractions of body height H."""

    upper_arm: float = 0.186
    forearm: float = 0.146
    hand: float = 0.108  # wrist to the middle fingertip
    shoulder_breadth: float = 0.259  # between the shoulder joints
    hip_width: float = 0.191  # between the hip joints
    thigh: float = 0.245
    shank: float = 0.246
    ankle_height: float = 0.039
    foot_length: float = 0.152
    shoulder_height: float = 0.818  # shoulder joints above the floor
    neck_base_height: float = 0.826  # base of the neck (C7) above the floor
    head_height: float = 0.912  # head joint (skull base, between the ears)
    head_top: float = 1.0
    clavicle: float = 0.105  # collar (sternoclavicular) joint → shoulder joint
    torso_depth: float = 0.11  # front of the chest ahead of the spine line

    def scaled(self, **factors: float) -> Proportions:
        """A copy with some fields multiplied by the given factors."""
        return Proportions(**{f.name: getattr(self, f.name) * factors.get(f.name, 1.0) for f in fields(self)})


@dataclass(frozen=True)
class Style:
    """Playing and posture habits; angles in radians, lengths in metres, rates in Hz."""

    bow_usage: float = 1.0  # scale of the bow length a note uses (long notes take most of the bow)
    bow_home: float = 0.5  # where short strokes sit in the usable bow: 0 frog … 1 tip
    bow_speed: float = 1.0  # scale of the bow speed of short notes
    sounding_point: float = 0.0  # m added to the contact point's distance from the bridge
    stick_tilt: float = np.deg2rad(15.0)  # stick tilted towards the fingerboard about the hair
    elbow_height: float = 0.0  # extra right-elbow elevation (swivel about shoulder–wrist)
    elbow_string_gain: float = np.deg2rad(9.0)  # right-elbow swivel per string towards G
    left_elbow_swing: float = np.deg2rad(7.0)  # left-elbow swing to the right per string towards G
    sway: float = 1.0  # amount of upper-body sway
    sway_hz: float = 0.18  # typical frequency of sway
    weight_shift: float = 1.0  # amount of slow weight shifts between the legs
    breath_hz: float = 0.25
    lean: float = np.deg2rad(4.0)  # forward lean of the torso
    violin_yaw: float = np.deg2rad(38.0)  # neck left of straight ahead (30–45°)
    violin_roll: float = np.deg2rad(24.0)  # about the long axis, G side up (20–35°)
    violin_pitch: float = np.deg2rad(6.0)  # scroll up from horizontal
    head_tilt: float = np.deg2rad(17.0)  # head tilted to the left onto the chinrest
    head_turn: float = np.deg2rad(22.0)  # head turned to the left, along the violin
    vibrato_width: float = 1.0  # the hand's vibrato swing / the fingertip's (which follows the pitch exactly)
    shift_time: float = 1.0  # scale of shift durations
    stance: float = 1.0  # scale of the distance between the feet


@dataclass(frozen=True)
class Performer:
    """A virtual violinist: ``name``, ``height_m`` (m), ``proportions``, ``style``."""

    name: str
    height_m: float
    proportions: Proportions = field(default_factory=Proportions)
    style: Style = field(default_factory=Style)

    def __post_init__(self) -> None:
        lo, hi = HEIGHT_RANGE_M
        if not lo <= self.height_m <= hi:
            raise ValueError(f"performer {self.name!r}: height {self.height_m} m outside {lo}–{hi} m")
        for f in fields(self.proportions):
            if not getattr(self.proportions, f.name) > 0:
                raise ValueError(f"performer {self.name!r}: proportion {f.name} must be positive")

    def length(self, segment: str) -> float:
        """A segment length or landmark height in metres (a field of :class:`Proportions` × H)."""
        return float(getattr(self.proportions, segment)) * self.height_m


_P = Proportions()

PERFORMERS: dict[str, Performer] = {
    "anna": Performer(
        "anna", 1.63,
        _P.scaled(upper_arm=0.98, forearm=1.02, hand=0.97, shoulder_breadth=0.95, hip_width=1.04, thigh=1.01),
        Style(bow_usage=0.95, bow_home=0.55, sway=1.3, sway_hz=0.2, elbow_height=np.deg2rad(3.0),
              violin_yaw=np.deg2rad(40.0), violin_roll=np.deg2rad(25.0), violin_pitch=np.deg2rad(7.0),
              head_tilt=np.deg2rad(19.0), vibrato_width=1.15, lean=np.deg2rad(3.0), breath_hz=0.27),
    ),
    "ben": Performer(
        "ben", 1.90,
        _P.scaled(upper_arm=1.02, forearm=0.99, hand=1.02, shoulder_breadth=1.04, hip_width=0.96, shank=1.01),
        Style(bow_usage=1.0, bow_home=0.45, bow_speed=1.1, sway=0.7, sway_hz=0.14,
              elbow_height=np.deg2rad(-4.0),
              violin_yaw=np.deg2rad(34.0), violin_roll=np.deg2rad(21.0), violin_pitch=np.deg2rad(4.0),
              head_tilt=np.deg2rad(15.0), head_turn=np.deg2rad(20.0), vibrato_width=0.9,
              lean=np.deg2rad(6.0), weight_shift=0.7, breath_hz=0.22, stance=1.1),
    ),
    "chen": Performer(
        "chen", 1.76,
        _P.scaled(upper_arm=1.0, forearm=1.01, hand=1.0, shoulder_breadth=1.0, clavicle=1.03, thigh=0.99),
        Style(bow_usage=0.9, bow_home=0.6, bow_speed=0.95, sway=1.0, sway_hz=0.18,
              elbow_height=np.deg2rad(6.0), elbow_string_gain=np.deg2rad(11.0),
              violin_yaw=np.deg2rad(42.0), violin_roll=np.deg2rad(27.0), violin_pitch=np.deg2rad(8.0),
              head_tilt=np.deg2rad(18.0), vibrato_width=1.0, lean=np.deg2rad(2.0),
              stick_tilt=np.deg2rad(20.0)),
    ),
    "dara": Performer(
        "dara", 1.55,
        _P.scaled(upper_arm=1.01, forearm=0.98, hand=0.98, shoulder_breadth=0.97, hip_width=1.02, shank=0.99),
        Style(bow_usage=0.85, bow_home=0.5, bow_speed=1.05, sway=1.6, sway_hz=0.24,
              elbow_height=np.deg2rad(0.0), violin_yaw=np.deg2rad(36.0), violin_roll=np.deg2rad(22.0),
              violin_pitch=np.deg2rad(5.0), head_tilt=np.deg2rad(20.0), vibrato_width=1.25,
              lean=np.deg2rad(5.0), weight_shift=1.4, breath_hz=0.28, stance=0.9, shift_time=0.85),
    ),
    "emil": Performer(
        "emil", 1.69,
        _P.scaled(upper_arm=0.99, forearm=1.0, hand=1.01, shoulder_breadth=1.02, thigh=1.0, clavicle=0.97),
        Style(bow_usage=0.95, bow_home=0.5, sway=0.9, sway_hz=0.16, elbow_height=np.deg2rad(2.0),
              elbow_string_gain=np.deg2rad(8.0), violin_yaw=np.deg2rad(38.0), violin_roll=np.deg2rad(23.0),
              violin_pitch=np.deg2rad(6.0), head_tilt=np.deg2rad(16.0), vibrato_width=1.05,
              lean=np.deg2rad(4.0), breath_hz=0.24, shift_time=1.15),
    ),
}
