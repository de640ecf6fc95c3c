"""Bow and string change events from the frame codes: a change counts once the new value has held.

The model's frame codes (``/syncviolin/playing``) flicker at a change: a bow
change or a string crossing comes out as a burst of back-and-forth codes, and
one event per code change fired 2–4 times too often (the demo: 205 bow events
for 43 bow changes). :class:`HeldState` keeps, per head, the value the events
follow: a new code replaces it only after it has been the frame's code for
``hold`` frames in a row (``hold`` 1: on its first frame, the raw codes). The
event (``/syncviolin/event/bow``, ``/event/string``) is sent on the frame
where that happens, so it comes ``hold − 1`` frames after the change began;
its frame number and time are those of that frame. The frame codes
themselves are not held back.

The defaults were chosen on the validation takes of the built dataset
(``python -m offline_train.event_eval --data data/full --split validation
--tune``) by F1 against the labels' changes within :data:`TOLERANCE_S`;
``--split test`` scores them, beside the raw codes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models import labels as L

EVENT_HEADS = ("bow", "string")  # the heads whose changes are events (DESIGN.md §9)
TOLERANCE_S = 0.1  # s, an event this close to a change of the labels matches it (scoring)


@dataclass(frozen=True)
class HoldConfig:
    """How long (ms) a new bow direction / string must hold before its event; 0: on its first frame."""

    bow_ms: float = 17.0
    string_ms: float = 33.0

    def __post_init__(self) -> None:
        for name in ("bow_ms", "string_ms"):
            v = getattr(self, name)
            if not np.isfinite(v) or not 0 <= v <= 2000:
                raise ValueError(f"expected the {name[:-3]} event hold in ms within 0…2000, got {v!r}")

    def frames(self, fps: float) -> tuple[int, ...]:
        """Frames (≥ 1) a new code must hold, per head in :data:`models.labels.HEADS` order (1: no hold)."""
        ms = {"bow": self.bow_ms, "string": self.string_ms}
        return tuple(1 + int(round(ms[h] * fps / 1000.0)) if h in ms else 1 for h in L.HEADS)


class HeldState:
    """Per head, the code that has held for its ``holds`` frames; :meth:`push` one frame's (4,) codes.

    Before the first frame the state is "nothing" (-1), so the first held
    value is a change. ``reset()`` starts a new stream.
    """

    def __init__(self, holds: tuple[int, ...]) -> None:
        if len(holds) != len(L.HEADS) or any(int(h) != h or h < 1 for h in holds):
            raise ValueError(f"expected {len(L.HEADS)} whole hold lengths >= 1 (frames), got {holds!r}")
        self.holds = tuple(int(h) for h in holds)
        self.reset()

    def reset(self) -> None:
        n = len(L.HEADS)
        self.state = [-1] * n  # the held code per head
        self._cand = [-1] * n  # the code of the current run of equal frame codes
        self._run = [0] * n  # its length in frames

    def push(self, codes) -> list[int]:
        """One frame's codes (4 ints) → the held codes after it (a new list)."""
        state, cand, run = self.state, self._cand, self._run
        for h, hold in enumerate(self.holds):
            c = int(codes[h])
            if c == cand[h]:
                run[h] += 1
            else:
                cand[h], run[h] = c, 1
            if run[h] >= hold:
                state[h] = c
        return list(state)


def held(codes: np.ndarray, holds: tuple[int, ...]) -> np.ndarray:
    """(T, 4) frame codes → (T, 4) held codes, as :class:`HeldState` streams them (-1 before the first)."""
    hs = HeldState(holds)
    return np.array([hs.push(c) for c in np.asarray(codes)], np.int64).reshape(len(codes), len(L.HEADS))


def changes(codes: np.ndarray, head: str) -> np.ndarray:
    """(T,) bool: the frames where ``head``'s column of (T, 4) codes changes to a value other than none —
    the frames that send its event (the first frame counts as a change from nothing)."""
    c = np.asarray(codes)[:, L.HEADS.index(head)]
    out = np.zeros(len(c), bool)
    if len(c):
        out[0] = True
        out[1:] = c[1:] != c[:-1]
    return out & (c != L.NONE[head]) & (c >= 0)
