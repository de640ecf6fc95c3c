"""Bow and string change events from the frame codes: a change counts once the new value has held.

The model's frame codes (``/syncviolin/playing``) flicker at a change: a bow
change or a string crossing comes out as a burst of back-and-forth codes, and
one event per code change fired 2–4 times too often (the demo: 205 bow events
for 44 labelled bow changes). :class:`HeldState` keeps, per head, the value the
events follow: a new code replaces it once it has been the frame's code for
``hold`` frames in a row — or for only ``fast`` frames when a note onset was
heard (:mod:`realtime.onsets`) within the last ``window`` frames, since a real
bow change or string crossing comes with a new note, a flicker in the middle
of one does not. Hold 1: on its first frame, the raw codes. The event
(``/syncviolin/event/bow``, ``/event/string``) is sent on the frame where the
value takes over, with that frame's number and time. The frame codes
themselves are not held back.

The defaults were chosen on the validation takes of the built dataset
(``python -m offline_train.evaluation.event_eval --data data/full --split validation
--tune``) by F1 against the labels' changes within :data:`TOLERANCE_S`, among
holds of at most 117 ms (an event without an onset never comes later than
that); ``--split test`` scores them, beside the raw codes and a plain hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models import labels as L

EVENT_HEADS = ("bow", "string")  # the heads whose changes are events (DESIGN.md §9)
TOLERANCE_S = 0.1  # s, an event this close to a change of the labels matches it (scoring)


@dataclass(frozen=True)
class HoldConfig:
    """How long (ms) a new bow direction / string must hold before its event: ``*_ms`` in general,
    ``*_onset_ms`` within ``onset_window_ms`` after a heard note onset (capped by the first). 0: at once."""

    bow_ms: float = 117.0
    string_ms: float = 117.0
    bow_onset_ms: float = 0.0
    string_onset_ms: float = 33.0
    onset_window_ms: float = 100.0

    def __post_init__(self) -> None:
        for name in ("bow_ms", "string_ms", "bow_onset_ms", "string_onset_ms", "onset_window_ms"):
            v = getattr(self, name)
            if not np.isfinite(v) or not 0 <= v <= 2000:
                raise ValueError(f"expected the event hold {name} in ms within 0…2000, got {v!r}")

    def frames(self, fps: float) -> tuple[tuple[int, ...], tuple[int, ...], int]:
        """(holds, fast holds, window) in frames at ``fps``: per head in :data:`models.labels.HEADS`
        order, each ≥ 1 (1: no hold; heads without events: 1), a fast hold never longer than the hold."""
        def n(ms: float) -> int:
            return 1 + int(round(ms * fps / 1000.0))

        hold = {"bow": n(self.bow_ms), "string": n(self.string_ms)}
        fast = {"bow": min(n(self.bow_onset_ms), hold["bow"]), "string": min(n(self.string_onset_ms),
                                                                              hold["string"])}
        return (tuple(hold.get(h, 1) for h in L.HEADS), tuple(fast.get(h, 1) for h in L.HEADS),
                n(self.onset_window_ms) - 1)


class HeldState:
    """Per head, the code that has held for its ``holds`` frames (``fast`` frames within ``window`` frames
    of a heard onset: the onset's frame and the ``window - 1`` after it; 0: never);
    :meth:`push` one frame's (4,) codes and whether an onset was heard in it.

    Before the first frame the state is "nothing" (-1), so the first held
    value is a change. ``reset()`` starts a new stream.
    """

    def __init__(self, holds: tuple[int, ...], fast: tuple[int, ...] | None = None, window: int = 0) -> None:
        fast = holds if fast is None else fast
        for what, v in (("hold", holds), ("fast hold", fast)):
            if len(v) != len(L.HEADS) or any(int(h) != h or h < 1 for h in v):
                raise ValueError(f"expected {len(L.HEADS)} whole {what} lengths >= 1 (frames), got {v!r}")
        if int(window) != window or window < 0:
            raise ValueError(f"expected a whole onset window >= 0 (frames), got {window!r}")
        self.holds = tuple(int(h) for h in holds)
        self.fast = tuple(min(int(f), h) for f, h in zip(fast, self.holds, strict=True))
        self.window = int(window)
        self.reset()

    def reset(self) -> None:
        n = len(L.HEADS)
        self.state = [-1] * n  # the held code per head
        self._cand = [-1] * n  # the code of the current run of equal frame codes
        self._run = [0] * n  # its length in frames
        self._since_onset = 1 << 30  # frames since the last heard onset (0: this frame)

    def push(self, codes, onset: bool = False) -> list[int]:
        """One frame's codes (4 ints) and whether a note onset was heard in it → the held codes after it
        (a new list)."""
        state, cand, run = self.state, self._cand, self._run
        self._since_onset = 0 if onset else self._since_onset + 1
        need = self.fast if self._since_onset < self.window else self.holds
        for h, hold in enumerate(need):
            c = int(codes[h])
            if c == cand[h]:
                run[h] += 1
            else:
                cand[h], run[h] = c, 1
            if run[h] >= hold:
                state[h] = c
        return list(state)


def held(codes: np.ndarray, holds: tuple[int, ...], fast: tuple[int, ...] | None = None, window: int = 0,
         onsets: np.ndarray | None = None) -> np.ndarray:
    """(T, 4) frame codes (and (T,) bool heard onsets) → (T, 4) held codes, as :class:`HeldState` streams
    them (-1 before the first)."""
    hs = HeldState(holds, fast, window)
    on = np.zeros(len(codes), bool) if onsets is None else np.asarray(onsets, bool)
    return np.array([hs.push(c, bool(o)) for c, o in zip(np.asarray(codes), on, strict=True)],
                    np.int64).reshape(len(codes), len(L.HEADS))
def changes(codes: np.ndarray, head: str) -> np.ndarray:
    """(T,) bool: the frames where ``head``'s column of (T, 4) codes changes to a value other than none —
    the frames that send its event (the first frame counts as a change from nothing)."""
    c = np.asarray(codes)[:, L.HEADS.index(head)]
    out = np.zeros(len(c), bool)
    if len(c):
        out[0] = True
        out[1:] = c[1:] != c[:-1]
    return out & (c != L.NONE[head]) & (c >= 0)


def change_times(codes: np.ndarray, head: str, fps: float) -> np.ndarray:
    """The media times (s, the frame's end: (t + 1) / fps) of :func:`changes` — when its events are sent,
    or, for labels, when the change they score against happened."""
    return (np.nonzero(changes(codes, head))[0] + 1) / fps
