"""The ``vmc`` profile (the VMC protocol, for humanoid avatars; :mod:`realtime.osc` gives its messages):
:class:`VmcEncoder` and its compiled kernel."""

from __future__ import annotations

import struct

import numba
import numpy as np

from models import humanoid as HU
from models import instrument as INS

from .encode import (
    _BUNDLE_HEAD,
    ADDR_VMC_BONE,
    ADDR_VMC_OK,
    ADDR_VMC_ROOT,
    ADDR_VMC_TIME,
    ADDR_VMC_TRACKER,
    VMC_TRACKERS,
    encode_message,
    pack_bundles,
)


@numba.njit(cache=True, nogil=True)
def _vmc_fill(pos, rot, vpos, vrot, bpos, brot, prev, f32, u32, buf, at, time_s, time_at):  # pragma: no cover
    """The floats of one VMC frame into ``buf`` (the 4 bundles, concatenated), big-endian: row r of
    :attr:`VmcEncoder.names` at byte ``at[r]`` (the root, row 0, stays as laid out), the bones' local
    positions and rotations ``pos``, ``rot`` (52, 3), (52, 4) and the props' (3,), (4,), native frame →
    Unity axes: positions (x, y, z) → (x, z, y), quaternions (x, y, z, w) → (−x, −z, −y, w)
    (``models.skeleton.convert_coords`` / ``convert_rotation`` preset ``unity``), each quaternion's sign
    chosen on the side of ``prev`` (the last frame's, updated); then the media time at ``time_at``.
    ``f32`` (8,) float32 and ``u32`` its uint32 view: the scratch that gives a float's bytes."""
    nb = pos.shape[0]
    for r in range(1, nb + 3):
        if r <= nb:
            p, q = pos[r - 1], rot[r - 1]
        elif r == nb + 1:
            p, q = vpos, vrot
        else:
            p, q = bpos, brot
        qx, qy, qz, qw = -q[0], -q[2], -q[1], q[3]
        if qx * prev[r, 0] + qy * prev[r, 1] + qz * prev[r, 2] + qw * prev[r, 3] < 0.0:
            qx, qy, qz, qw = -qx, -qy, -qz, -qw
        prev[r, 0], prev[r, 1], prev[r, 2], prev[r, 3] = qx, qy, qz, qw
        f32[0], f32[1], f32[2], f32[3], f32[4], f32[5], f32[6] = p[0], p[2], p[1], qx, qy, qz, qw
        o = at[r]
        for k in range(7):
            _put_be(buf, o + 4 * k, u32[k])
    f32[7] = time_s
    _put_be(buf, time_at, u32[7])


@numba.njit(cache=True, nogil=True)
def _put_be(buf, o, v):  # pragma: no cover - compiled
    """The 4 bytes of ``v`` (uint32) at ``buf[o]``, most significant first (OSC's byte order)."""
    buf[o], buf[o + 1], buf[o + 2], buf[o + 3] = (v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF


class VmcEncoder:
    """The per-frame datagrams of the ``vmc`` profile (:mod:`realtime.osc`), their layout fixed once: bundles
    of ``/VMC/Ext/Root/Pos``, the 52 ``/VMC/Ext/Bone/Pos``, the two ``/VMC/Ext/Tra/Pos`` (violin, bow), then
    ``/VMC/Ext/OK`` and ``/VMC/Ext/T``, each bundle ≤ :data:`MAX_DATAGRAM` bytes; per frame only the floats
    change. Unity axes (``models.skeleton.convert_coords`` / ``convert_rotation`` preset ``unity``:
    left-handed, y up, z forward, metres). Quaternion signs are kept continuous from frame to frame (the same
    rotations; a receiver that interpolates takes the short way)."""

    names: tuple[str, ...] = ("root", *HU.BONE_NAMES, *VMC_TRACKERS)

    def __init__(self) -> None:
        heads = [(ADDR_VMC_ROOT, "root")] + [(ADDR_VMC_BONE, n) for n in HU.BONE_NAMES] + \
            [(ADDR_VMC_TRACKER, n) for n in VMC_TRACKERS]
        placeholders = [encode_message(a, [n, *[0.0] * 7]) for a, n in heads]
        placeholders += [encode_message(ADDR_VMC_OK, [1]), encode_message(ADDR_VMC_TIME, [0.0])]
        bundles = pack_bundles(placeholders)
        dst: list[int] = []  # byte offsets of the 7 floats of each pose message, in order
        self._ends: list[int] = []
        k, off = 0, 0
        for b in bundles:
            pos = len(_BUNDLE_HEAD) + 8
            while pos < len(b):
                n = struct.unpack(">i", b[pos:pos + 4])[0]
                end = off + pos + 4 + n  # the message's end: its floats are its last bytes
                if k < len(heads):
                    dst.extend(range(end - 28, end))
                elif k == len(heads) + 1:
                    self._time_at = end - 4
                k += 1
                pos += 4 + n
            off += len(b)
            self._ends.append(off)
        # one buffer of the concatenated bundles, its floats overwritten each frame (the root's stay: at
        # the origin, not turned)
        self._buf = np.frombuffer(bytearray(b"".join(bundles)), dtype=np.uint8)
        self._at = np.array(dst[::28], dtype=np.int64)  # where each pose message's 7 floats start
        self._buf[self._at[0] + 24:self._at[0] + 28] = np.frombuffer(struct.pack(">f", 1.0), np.uint8)
        self._prev = np.zeros((len(heads), 4))
        self._f32 = np.zeros(8, np.float32)
        self._u32 = self._f32.view(np.uint32)
        self._starts = [0] + self._ends[:-1]
        self.sizes = [len(b) for b in bundles]

    def reset(self) -> None:
        """A new stream: quaternion signs start again from w ≥ 0."""
        self._prev[:] = 0.0

    def warm_up(self) -> None:
        """Encode the rest skeleton once and forget it: the retargeting's, the props' and this encoder's
        compiled kernels are compiled (a fresh checkout) or loaded from numba's cache now, not on a frame."""
        self.encode_joints(0.0, HU.rest_skeleton().positions)
        self.reset()

    def encode(self, time_s: float, bones: HU.BoneLocals, props: INS.Props) -> list[bytes]:
        """The bundles of one frame: ``bones`` of :func:`models.humanoid.bone_locals` and ``props`` of
        :func:`models.instrument.props` (frame 0 of each, native frame), ``time_s`` the media time."""
        _vmc_fill(bones.positions[0], bones.rotations[0], props.violin_position[0], props.violin_rotation[0],
                  props.bow_position[0], props.bow_rotation[0], self._prev, self._f32, self._u32, self._buf,
                  self._at, float(time_s), self._time_at)
        data = self._buf.tobytes()
        return [data[s:e] for s, e in zip(self._starts, self._ends, strict=True)]

    def encode_joints(self, time_s: float, joints: np.ndarray) -> list[bytes]:
        """:meth:`encode` from one frame's joints (75, 3) native metres: retargeted, the props estimated."""
        return self.encode(time_s, HU.bone_locals(joints), INS.props(joints))
