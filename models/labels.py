"""Bowing/fingering label codes (DESIGN.md §4), numpy only.

Four heads, one class per frame; the last class of every head is "none"
(silence / not playing). Frame labels are stored as ``(T, 4)`` int8 in the
order of :data:`HEADS` (bow, string, finger, position). The concatenated
one-hot is 27-dim in the same order (3 + 5 + 6 + 13).

The authors' files store the one-hot as ``(27, T)`` in the group order
string, finger, position, bow: :func:`from_authors_onehot` and
:func:`to_authors_onehot` are the only converters.
"""

from __future__ import annotations

import numpy as np

HEADS = ("bow", "string", "finger", "position")

CLASSES: dict[str, tuple[str, ...]] = {
    "bow": ("up", "down", "none"),
    "string": ("E", "A", "D", "G", "none"),
    "finger": ("open", "index", "middle", "ring", "pinky", "none"),
    "position": tuple(f"{i}" for i in range(1, 13)) + ("none",),
}
N_CLASSES = {h: len(c) for h, c in CLASSES.items()}  # bow 3, string 5, finger 6, position 13
NONE = {h: n - 1 for h, n in N_CLASSES.items()}  # code of "none" per head
NONE_ROW = np.array([NONE[h] for h in HEADS], dtype=np.int8)  # a silent frame
ONEHOT_DIM = sum(N_CLASSES.values())  # 27
AUTHORS_GROUP_ORDER = ("string", "finger", "position", "bow")

# codes of the playing heads
UP, DOWN = 0, 1
E, A, D, G = 0, 1, 2, 3
OPEN = 0
N_POSITIONS = 12

# open-string pitch per string code (MIDI): E5, A4, D4, G3
OPEN_STRING_MIDI = {E: 76, A: 69, D: 62, G: 55}
VIOLIN_LOWEST_MIDI = 55  # open G
VIOLIN_HIGHEST_MIDI = 103  # G7, top of the fingerboard on E


class LabelError(ValueError):
    """Label codes outside the §4 contract."""


def _offsets(order: tuple[str, ...]) -> dict[str, int]:
    out, o = {}, 0
    for h in order:
        out[h] = o
        o += N_CLASSES[h]
    return out


def check_labels(labels: np.ndarray) -> np.ndarray:
    """Validate (T, 4) integer codes; returns them as int8."""
    lab = np.asarray(labels)
    if lab.ndim != 2 or lab.shape[1] != len(HEADS):
        raise LabelError(f"expected labels of shape (T, 4) in order {HEADS}, got {lab.shape}")
    for i, h in enumerate(HEADS):
        col = lab[:, i]
        if col.size and (col.min() < 0 or col.max() >= N_CLASSES[h]):
            raise LabelError(f"{h} codes must be in 0..{N_CLASSES[h] - 1}, got {col.min()}..{col.max()}")
    return lab.astype(np.int8)


def to_onehot(labels: np.ndarray, order: tuple[str, ...] = HEADS) -> np.ndarray:
    """(T, 4) codes (order :data:`HEADS`) → (T, 27) float32 one-hot in ``order``."""
    lab = check_labels(labels).astype(np.int64)
    out = np.zeros((len(lab), ONEHOT_DIM), dtype=np.float32)
    offs = _offsets(order)
    rows = np.arange(len(lab))
    for i, h in enumerate(HEADS):
        out[rows, offs[h] + lab[:, i]] = 1.0
    return out


def from_onehot(onehot: np.ndarray, order: tuple[str, ...] = HEADS) -> np.ndarray:
    """(T, 27) one-hot or posteriors in ``order`` → (T, 4) int8 codes (argmax per head)."""
    oh = np.asarray(onehot)
    if oh.ndim != 2 or oh.shape[1] != ONEHOT_DIM:
        raise LabelError(f"expected (T, {ONEHOT_DIM}) one-hot, got {oh.shape}")
    offs = _offsets(order)
    cols = [np.argmax(oh[:, offs[h] : offs[h] + N_CLASSES[h]], axis=1) for h in HEADS]
    return np.stack(cols, axis=1).astype(np.int8)


def from_authors_onehot(arr: np.ndarray) -> np.ndarray:
    """The authors' (27, T) one-hot (string, finger, position, bow) → (T, 4) codes."""
    a = np.asarray(arr)
    if a.ndim != 2 or a.shape[0] != ONEHOT_DIM:
        raise LabelError(f"expected the authors' one-hot of shape (27, T), got {a.shape}")
    return from_onehot(a.T, AUTHORS_GROUP_ORDER)


def to_authors_onehot(labels: np.ndarray) -> np.ndarray:
    """(T, 4) codes → the authors' (27, T) float32 one-hot."""
    return to_onehot(labels, AUTHORS_GROUP_ORDER).T.copy()


def names(labels_row: np.ndarray) -> dict[str, str]:
    """One frame's codes → class names, e.g. {"bow": "down", "string": "A", ...}."""
    return {h: CLASSES[h][int(c)] for h, c in zip(HEADS, labels_row, strict=False)}
