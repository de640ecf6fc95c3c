"""BVH (Biovision hierarchy) for a take's joints: a small writer, and a reader with its forward kinematics.

numpy only. The hierarchy is the skeleton's (:mod:`models.skeleton`): ROOT ``pelvis``, a JOINT for each of
the other 74 joints under its parent, named as in :data:`models.skeleton.NAMES`, and an End Site after each
leaf (head_top, the fingertips, the heels, the toes: a short tail along their bone). Rotations come from
the retargeting (:mod:`models.humanoid`): a joint turns as the humanoid bone that starts at it (a joint no
bone starts at, such as a ``carpal`` metacarpal base, turns with its parent).

Units and axes: centimetres; right-handed, Y up, the performer facing +Z, X to the performer's left —
``(X, Y, Z) = 100 · (−x, z, y)`` of the native frame (metres, z up, x to the performer's right, y forward).
This is the usual motion-capture layout that Blender's BVH importer expects with its defaults (Forward −Z,
Up Y): there a take lands Z up with the performer facing −Y (Blender's front view), ``(−x, −y, z)``
native, in centimetres as Blender units (Scale 0.01 for metres). The frame time is 1 / the take's fps.

Channels: the ROOT ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``; each JOINT the same six
by default (``exact``): its position channels are its offset from its parent in the parent's frame, frame
by frame, so that the file gives back every joint exactly although the model's bone lengths wobble by a
few centimetres frame to frame; with ``exact=False`` only ``Zrotation Xrotation Yrotation``: rigid bones
of the take's median lengths, for tools that retarget rotations. The OFFSETs are the T-pose rest skeleton
of the take's median bone lengths (:func:`models.humanoid.rest_skeleton`), which is the rest pose the
rotations are relative to. Rotation order ZXY: a joint's rotation is Rz · Rx · Ry (degrees, about the
BVH axes, continuous over the frames), applied to its children's offsets after its parent's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from . import humanoid as H
from . import skeleton as S

# native (metres, z up) → BVH (centimetres, Y up): rows give X, Y, Z
BVH_FROM_NATIVE = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
CM_PER_M = 100.0
END_SITE_SHARE = 0.5  # a leaf's End Site: this share of its own bone's rest length further along it
ROTATION_ORDER = "ZXY"


def to_bvh_axes(points: np.ndarray) -> np.ndarray:
    """Native (..., 3) metres → BVH axes, centimetres."""
    return CM_PER_M * np.asarray(points, np.float64) @ BVH_FROM_NATIVE.T


def from_bvh_axes(points: np.ndarray) -> np.ndarray:
    """BVH axes, centimetres (..., 3) → native metres."""
    return np.asarray(points, np.float64) @ BVH_FROM_NATIVE / CM_PER_M


def _children() -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(S.N_JOINTS)]
    for j in range(1, S.N_JOINTS):
        kids[int(S.PARENTS[j])].append(j)
    return kids


_KIDS = _children()


def _file_order() -> list[int]:
    """Joints in the order the hierarchy lists them (depth first, children in index order)."""
    out: list[int] = []

    def visit(j: int) -> None:
        out.append(j)
        for c in _KIDS[j]:
            visit(c)

    visit(0)
    return out


ORDER = np.array(_file_order(), np.int64)  # file position → joint index


def _node_bones() -> np.ndarray:
    """(75,) the humanoid bone whose global rotation each joint's BVH node carries: the carrier of its
    children's offsets (the same for all of them), for a leaf its parent's."""
    out = np.full(S.N_JOINTS, -1, np.int64)
    for j in ORDER:
        if _KIDS[j]:
            carriers = {int(H.CARRIER[c]) for c in _KIDS[j]}
            assert len(carriers) == 1, (S.NAMES[j], carriers)
            out[j] = carriers.pop()
        else:
            out[j] = out[S.PARENTS[j]]
    return out


NODE_BONE = _node_bones()


def euler_zxy(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations → (..., 3) angles (z, x, y) in radians with R = Rz(z) · Rx(x) · Ry(y)."""
    sx = np.clip(R[..., 2, 1], -1.0, 1.0)
    x = np.arcsin(sx)
    cx = np.hypot(R[..., 2, 0], R[..., 2, 2])
    lock = cx < 1e-9  # x = ±90°: only z ± y is defined; y = 0
    z = np.where(lock, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 1], R[..., 1, 1]))
    y = np.where(lock, 0.0, np.arctan2(-R[..., 2, 0], R[..., 2, 2]))
    return np.stack([z, x, y], -1)


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(np.shape(angle) + (3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[..., i, i] = 1.0
    R[..., j, j], R[..., j, k], R[..., k, j], R[..., k, k] = c, -s, s, c
    return R


def rotation_from_channels(axes: str, degrees: np.ndarray) -> np.ndarray:
    """(..., n) angles in the order of ``axes`` (e.g. "ZXY") → (..., 3, 3) R = R_axes[0] · R_axes[1] · …"""
    rad = np.deg2rad(np.asarray(degrees, np.float64))
    R = np.broadcast_to(np.eye(3), rad.shape[:-1] + (3, 3)).copy()
    for i, a in enumerate(axes):
        R = R @ _axis_rotation(a, rad[..., i])
    return R


CHUNK_FRAMES = 1024  # frames retargeted and formatted at a time: memory stays flat on long takes
LENGTH_SAMPLES = 4096  # at most this many frames, evenly spread, give the take's median bone lengths


@dataclass
class Skeleton:
    """The hierarchy's numbers, BVH axes, centimetres, in file order (:data:`ORDER`): ``offsets`` (75, 3)
    the rest skeleton (the root's: its rest position), ``ends`` (75, 3) End Site offsets (zero for joints
    with children)."""

    offsets: np.ndarray
    ends: np.ndarray


def _as_take(joints: np.ndarray) -> np.ndarray:
    j = np.asarray(joints, np.float64)
    if j.ndim != 3 or j.shape[1:] != (S.N_JOINTS, 3):
        raise ValueError(f"expected joints (T, {S.N_JOINTS}, 3), got {j.shape}")
    return j


def skeleton(joints: np.ndarray) -> Skeleton:
    """The T-pose rest skeleton of a take's median bone lengths (the reference body for no frames)."""
    j = _as_take(joints)
    step = max(1, len(j) // LENGTH_SAMPLES)
    rest = H.rest_skeleton(H.model_lengths(j[::step])) if len(j) else H.rest_skeleton()
    offsets = to_bvh_axes(rest.offsets)
    offsets[0] = to_bvh_axes(rest.positions[0])
    ends = np.zeros((S.N_JOINTS, 3))
    for k in range(S.N_JOINTS):
        if not _KIDS[k]:
            ends[k] = END_SITE_SHARE * offsets[k]
    return Skeleton(offsets[ORDER], ends[ORDER])


def channels(joints: np.ndarray, previous: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T, 75, 3) native joints → BVH position channels (T, 75, 3) cm (the root's: where it is; the
    others': their offset from the parent in its frame) and rotation channels (T, 75, 3) in degrees, in
    :data:`ROTATION_ORDER`, both in file order. ``previous`` (75, 3): the last frame's angles, which
    these continue from without a jump of 360°."""
    j = _as_take(joints)
    pose = H.retarget(j)
    C = BVH_FROM_NATIVE
    Gn = pose.global_matrices()[:, NODE_BONE]  # (T, 75, 3, 3) each node's global rotation
    local = np.swapaxes(Gn[:, np.maximum(S.PARENTS, 0)], -1, -2) @ Gn
    local[:, 0] = Gn[:, 0]
    rad = euler_zxy(C @ local @ C.T)[:, ORDER]  # in BVH axes
    if previous is not None:
        rad = np.unwrap(np.concatenate([np.deg2rad(previous)[None], rad]), axis=0)[1:]
    else:
        rad = np.unwrap(rad, axis=0)
    positions = to_bvh_axes(pose.offsets)
    positions[:, 0] = to_bvh_axes(pose.root)
    return positions[:, ORDER], np.rad2deg(rad)


def _hierarchy(sk: Skeleton, exact: bool) -> str:
    lines = ["HIERARCHY"]
    pos = {int(j): i for i, j in enumerate(ORDER)}
    rot = " ".join(f"{a}rotation" for a in ROTATION_ORDER)

    def visit(j: int, depth: int) -> None:
        ind = "\t" * depth
        i = pos[j]
        lines.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {S.NAMES[j]}")
        lines.append(f"{ind}{{")
        o = sk.offsets[i]
        lines.append(f"{ind}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        if j == 0 or exact:
            lines.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition {rot}")
        else:
            lines.append(f"{ind}\tCHANNELS 3 {rot}")
        for c in _KIDS[j]:
            visit(c, depth + 1)
        if not _KIDS[j]:
            e = sk.ends[i]
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{",
                          f"{ind}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}", f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    visit(0, 0)
    return "\n".join(lines) + "\n"


def write_take(out: TextIO, joints: np.ndarray, fps: float, exact: bool = True,
               chunk: int = CHUNK_FRAMES) -> None:
    """Write a take's (T, 75, 3) native joints as BVH text to ``out``, ``chunk`` frames at a time."""
    if not fps > 0:
        raise ValueError(f"expected a frame rate > 0, got {fps}")
    j = _as_take(joints)
    out.write(_hierarchy(skeleton(j), exact))
    T = len(j)
    out.write(f"MOTION\nFrames: {T}\nFrame Time: {1.0 / fps:.12g}\n")
    last = None
    for a in range(0, T, chunk):
        pos, ang = channels(j[a : a + chunk], last)
        last = ang[-1]
        if exact:
            rows = np.concatenate([pos, ang], -1).reshape(len(pos), -1)
        else:
            rows = np.concatenate([pos[:, 0], ang[:, 0], ang[:, 1:].reshape(len(pos), -1)], -1)
        np.savetxt(out, rows, fmt="%.4f", delimiter=" ")


def write_bvh(path: str | Path, joints: np.ndarray, fps: float, exact: bool = True) -> Path:
    """Write a take's (T, 75, 3) native joints as BVH at ``fps`` (module docstring), atomically: a
    reader never sees half a file. Returns the path."""
    path = Path(path)
    j = _as_take(joints)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="ascii", newline="\n") as f:
            write_take(f, j, fps, exact)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---------------------------------------------------------------- reading back
@dataclass
class Bvh:
    """A parsed BVH file: nodes in file order with ``names``, ``parents`` (-1 for the root), ``offsets``
    (N, 3), ``channels`` (each node's channel names), ``ends`` (End Site offsets, None where there is
    none), ``frame_time`` and ``motion`` (F, total channels)."""

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[tuple[float, float, float]] = field(default_factory=list)
    channels: list[list[str]] = field(default_factory=list)
    ends: list[tuple[float, float, float] | None] = field(default_factory=list)
    frame_time: float = 0.0
    motion: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


class BvhError(ValueError):
    """A file this reader cannot read as BVH."""


def read_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file (any channels and rotation orders; one root)."""
    words = Path(path).read_text().split()
    b = Bvh()
    i = 0
    stack: list[int] = []

    def take(n: int = 1) -> list[str]:
        nonlocal i
        if i + n > len(words):
            raise BvhError(f"{path}: ends inside the hierarchy")
        out = words[i : i + n]
        i += n
        return out

    if take()[0].upper() != "HIERARCHY":
        raise BvhError(f"{path}: not a BVH file (no HIERARCHY)")
    last = -1
    while True:
        w = take()[0]
        u = w.upper()
        if u in ("ROOT", "JOINT"):
            name = take()[0]
            b.names.append(name)
            b.parents.append(stack[-1] if stack else -1)
            b.ends.append(None)
            last = len(b.names) - 1
            if take()[0] != "{" or take()[0].upper() != "OFFSET":
                raise BvhError(f"{path}: {name}: expected '{{ OFFSET'")
            x, y, z = (float(v) for v in take(3))
            b.offsets.append((x, y, z))
            if take()[0].upper() != "CHANNELS":
                raise BvhError(f"{path}: {name}: expected CHANNELS")
            n = int(take()[0])
            b.channels.append(take(n))
            stack.append(last)
        elif u == "END":
            take()  # Site
            if take()[0] != "{" or take()[0].upper() != "OFFSET":
                raise BvhError(f"{path}: End Site: expected '{{ OFFSET'")
            x, y, z = (float(v) for v in take(3))
            b.ends[stack[-1]] = (x, y, z)
            if take()[0] != "}":
                raise BvhError(f"{path}: End Site: expected '}}'")
        elif w == "}":
            stack.pop()
        elif u == "MOTION":
            break
        else:
            raise BvhError(f"{path}: unexpected {w!r} in the hierarchy")
    if take()[0].upper() != "FRAMES:":
        raise BvhError(f"{path}: expected 'Frames:'")
    frames = int(take()[0])
    if [v.upper() for v in take(2)] != ["FRAME", "TIME:"]:
        raise BvhError(f"{path}: expected 'Frame Time:'")
    b.frame_time = float(take()[0])
    n_ch = sum(len(c) for c in b.channels)
    values = np.array(words[i:], np.float64)
    if values.size != frames * n_ch:
        raise BvhError(f"{path}: {values.size} motion values for {frames} frames of {n_ch} channels")
    b.motion = values.reshape(frames, n_ch)
    return b


def bvh_positions(b: Bvh) -> np.ndarray:
    """(F, N, 3) every node's position by the BVH convention: a node sits at its parent plus the parent's
    global rotation applied to its position channels (where it has them; else its OFFSET), and turns by
    its parent's global rotation times its rotation channels in their listed order."""
    F, N = len(b.motion), len(b.names)
    pos = np.zeros((F, N, 3))
    glob = np.zeros((F, N, 3, 3))
    col = 0
    for k in range(N):
        ch = b.channels[k]
        vals = b.motion[:, col : col + len(ch)]
        col += len(ch)
        local = np.broadcast_to(np.asarray(b.offsets[k], np.float64), (F, 3)).copy()
        rot_axes, rot_cols = "", []
        for c, name in enumerate(ch):
            u = name.lower()
            if u.endswith("position"):
                local[:, "xyz".index(u[0])] = vals[:, c]
            elif u.endswith("rotation"):
                rot_axes += u[0].upper()
                rot_cols.append(c)
        R = rotation_from_channels(rot_axes, vals[:, rot_cols]) if rot_axes else np.broadcast_to(
            np.eye(3), (F, 3, 3))
        p = b.parents[k]
        if p < 0:
            pos[:, k], glob[:, k] = local, R
        else:
            pos[:, k] = pos[:, p] + (glob[:, p] @ local[..., None])[..., 0]
            glob[:, k] = glob[:, p] @ R
    return pos
