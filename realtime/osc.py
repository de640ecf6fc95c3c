"""OSC output (DESIGN.md §9): the datagrams, profiles, events, status and destinations of the engine.

OSC 1.0 encoded here with struct/numpy (a frame's datagrams in about 10 µs, the 227-argument joints message
in under 1 µs once its address and type tags are precomputed; python-osc's builder takes about 0.2 ms for
that message); only ``i`` (int32), ``f`` (float32) and ``s`` (string) arguments;
every datagram at most :data:`MAX_DATAGRAM` = 1200 bytes (checked: :class:`OscError` if one would be larger).
Floats are float32 on the wire: media time keeps 0.25 ms resolution up to 68 minutes, 4 ms up to 18 hours;
the frame number (int32) is exact.

Per frame, in this order (``frame`` = frame number, ``time`` = media time in s):

- profile ``frame`` (default), two plain messages:
  ``/syncviolin/joints i f f×225`` — frame, time, x y z of joints 0…74 (1160 bytes);
  ``/syncviolin/playing i f i i i i f f f f`` — frame, time, bow, string, finger, position codes
  (DESIGN.md §4), then the confidence 0…1 of each head in the same order (72 bytes).
- profile ``joints``: one message per joint, ``/syncviolin/joint/<name> f f f`` (names from
  ``models.skeleton.NAMES``, in index order), packed in order into bundles (time tag 1 = "immediately")
  of at most 1200 bytes each (4 bundles: 1148, 1184, 1200, 700 bytes). ``/syncviolin/playing`` is the
  last element of the last bundle (a bundle of its own only if it did not fit), so a receiver that
  handles bundles atomically sees a frame's joints and playing state together.
  Profile ``frame`` also sends, right after ``/syncviolin/playing``, the violin and the bow as props
  (:func:`models.instrument.props`, one estimate from the joints; that module's docstring gives their
  axes), together in one bundle of 156 bytes (one datagram more a frame, not two):
  ``/syncviolin/violin i f f×7`` and ``/syncviolin/bow i f f×7`` — frame, time, position x y z (the
  endpin; the frog), rotation quaternion x y z w, in the coordinate preset (68 and 64 bytes).
- profile ``vmc`` (the VMC protocol, for humanoid avatars; :class:`VmcEncoder`): ``/VMC/Ext/Root/Pos s f×7``
  ("root" at the origin, not turned), ``/VMC/Ext/Bone/Pos s f×7`` for each of the 52 bones of
  :data:`models.humanoid.BONE_NAMES` (Unity ``HumanBodyBones`` names; the local position of the bone's
  head relative to its parent bone and its local rotation, the Hips relative to the root), the props as
  trackers ``/VMC/Ext/Tra/Pos s f×7`` ("violin", "bow": world position and rotation), ``/VMC/Ext/OK i`` (1:
  loaded) and ``/VMC/Ext/T f`` (the media time); in order, in 4 bundles of 1176, 1188, 1196 and 1000
  bytes; Unity axes whatever ``coords`` (left-handed, y up, z forward, metres; a quaternion (x, y, z, w)
  of the native frame is (−x, −z, −y, w) there: ``models.skeleton.convert_rotation``). Nothing else goes
  to a vmc destination. Its port, when the destination names none: :data:`VMC_PORT` (39539).
- pitch, profiles frame and joints, a plain message after the frame's data (when the caller gives it):
  ``/syncviolin/pitch i f f f`` — frame, time, the heard f0 in Hz (0 when unvoiced), the pitch
  tracker's confidence 0…1 (:mod:`realtime.pitch`; 44 bytes).
- events, profiles frame and joints, plain messages after the frame's data, only when the value changes
  (the engine's held value, :mod:`realtime.events`: a new bow direction or string once it has held a few
  frames):
  ``/syncviolin/event/bow i f s`` — frame, time, "up" | "down" (none when the bow stops);
  ``/syncviolin/event/string i f s`` — frame, time, "E" | "A" | "D" | "G" (none for "none");
  ``/syncviolin/event/note i f`` — frame, time of an onset (sent when the caller says so).
  The first frame of a stream (after :meth:`OscOutput.reset`) counts as a change from nothing.

Once a second (when the caller calls :meth:`OscOutput.send_status`):
``/syncviolin/status f f f i f s i i i s`` — frames per second, latency p50 in ms, latency p99 in ms,
dropped frames, uptime in s, the input's state (``running``; later also ``waiting``, ``lost``: lowercase
letters), bad blocks (audio blocks that failed in the engine), OSC send errors summed over the
destinations, how many destinations fail now (a send error within :data:`FAILING_S`), and the destinations
as one string of space-separated entries ``HOST:PORT=ERRORS``, ``HOST:PORT=ERRORS!KIND:SECONDS`` while
failing (the last error's kind, e.g. ``ECONNREFUSED``, ``ENETUNREACH``, ``unresolved``, and whole seconds
since it began failing); entries that would not fit in the datagram are left out and counted as ``+N``.
The first four arguments are as they were before the others were added.

Joint coordinates follow the coordinate preset (``models.skeleton.convert_coords``): ``zup`` native metres,
``unity`` (x, z, y) metres, ``unreal`` 100·(y, x, z) centimetres; the props' rotations likewise
(``models.skeleton.convert_rotation``: unity (−x, −z, −y, w), unreal (−y, −x, −z, w)).

Destinations: ``HOST:PORT`` or ``HOST:PORT/PROFILE`` (:meth:`Destination.parse`), each with its own profile
or the output's default.

Input (the project's receivers, ``syncviolin listen`` and ``syncviolin view``): :func:`decode_datagram` reads
one datagram strictly (OSC 1.0 messages and bundles, bundles nested at most :data:`MAX_BUNDLE_DEPTH` deep,
the time tags ignored), :func:`check_message` checks a message on one of the addresses above against its
type tags and values, and :class:`BadDatagrams` counts what either rejects and logs the first few reasons.
Every rejection is an :class:`OscDecodeError` whose text says what was expected; nothing else is raised.
"""

from __future__ import annotations

import errno
import ipaddress
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from functools import lru_cache
from typing import Any, NamedTuple

import numba
import numpy as np

from models import humanoid as HU
from models import instrument as INS
from models.labels import CLASSES, HEADS, N_CLASSES, NONE
from models.skeleton import COORD_PRESETS, N_JOINTS, NAMES, convert_coords, convert_rotation

MAX_DATAGRAM = 1200  # bytes, every datagram (DESIGN.md §9)
PROFILES = ("frame", "joints")  # the profiles of the joints (FrameEncoder)
ALL_PROFILES = PROFILES + ("vmc",)  # … and VMC's humanoid bones (VmcEncoder)
VMC_PORT = 39539  # a vmc destination's port when it names none (the VMC protocol's default)
IMMEDIATELY = 1  # OSC time tag "immediately"

ADDR_JOINTS = "/syncviolin/joints"
ADDR_PLAYING = "/syncviolin/playing"
ADDR_JOINT = "/syncviolin/joint/"  # + joint name
ADDR_EVENT = "/syncviolin/event/"  # + bow | string | note
ADDR_EVENT_BOW = "/syncviolin/event/bow"
ADDR_EVENT_STRING = "/syncviolin/event/string"
ADDR_EVENT_NOTE = "/syncviolin/event/note"
ADDR_STATUS = "/syncviolin/status"
ADDR_PITCH = "/syncviolin/pitch"
ADDR_VIOLIN = "/syncviolin/violin"
ADDR_BOW = "/syncviolin/bow"
ADDR_VMC_ROOT = "/VMC/Ext/Root/Pos"
ADDR_VMC_BONE = "/VMC/Ext/Bone/Pos"
ADDR_VMC_TRACKER = "/VMC/Ext/Tra/Pos"
ADDR_VMC_OK = "/VMC/Ext/OK"
ADDR_VMC_TIME = "/VMC/Ext/T"
VMC_TRACKERS = ("violin", "bow")  # the props' tracker names, in the order sent

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_BUNDLE_HEAD = b"#bundle\0"
_BOW, _STRING = HEADS.index("bow"), HEADS.index("string")
_N_CODES = tuple(N_CLASSES[h] for h in HEADS)


class OscError(ValueError):
    """An OSC destination, option or message outside what the output supports."""


def _pad(b: bytes) -> bytes:
    """An OSC string: the bytes, a NUL, then NULs up to a multiple of 4."""
    return b + b"\0" * (4 - len(b) % 4)


def _osc_string(s: str, what: str) -> bytes:
    if "\0" in s:
        raise OscError(f"expected an OSC {what} without NUL characters, got {s!r}")
    return _pad(s.encode("utf-8"))


def _check_size(data: bytes, what: str) -> bytes:
    if len(data) > MAX_DATAGRAM:
        raise OscError(f"{what} would be {len(data)} bytes; expected at most {MAX_DATAGRAM} per datagram")
    return data


def encode_message(address: str, args: Sequence[int | float | str]) -> bytes:
    """One OSC message: ``address`` (starts with "/") and ``int`` → i, ``float`` → f, ``str`` → s arguments.

    numpy integers and floats count as int and float. Raises :class:`OscError` for another argument type,
    an int outside int32, a float too large for float32, or a message over :data:`MAX_DATAGRAM` bytes.
    """
    if not address.startswith("/"):
        raise OscError(f"expected an OSC address starting with '/', got {address!r}")
    tags = [","]
    payload = []
    for a in args:
        if isinstance(a, str):
            tags.append("s")
            payload.append(_osc_string(a, "string argument"))
        elif isinstance(a, (int, np.integer)):
            v = int(a)
            if not _INT32_MIN <= v <= _INT32_MAX:
                raise OscError(f"expected an int32 argument, got {v} (outside {_INT32_MIN}..{_INT32_MAX})")
            tags.append("i")
            payload.append(struct.pack(">i", v))
        elif isinstance(a, (float, np.floating)):
            try:
                payload.append(struct.pack(">f", float(a)))
            except OverflowError:
                raise OscError(f"expected a float32 argument, got {a!r} (too large)") from None
            tags.append("f")
        else:
            raise OscError(f"expected int, float or str OSC arguments (types i, f, s), "
                           f"got {type(a).__name__}")
    data = _osc_string(address, "address") + _pad("".join(tags).encode("ascii")) + b"".join(payload)
    return _check_size(data, f"OSC message {address}")


def encode_bundle(messages: Sequence[bytes], timetag: int = IMMEDIATELY) -> bytes:
    """One OSC bundle of encoded ``messages`` (64-bit NTP time tag, default 1 = immediately), ≤ 1200 bytes."""
    parts = [_BUNDLE_HEAD, struct.pack(">Q", timetag)]
    for m in messages:
        parts += [struct.pack(">i", len(m)), m]
    return _check_size(b"".join(parts), f"OSC bundle of {len(messages)} messages")


def pack_bundles(messages: Sequence[bytes], timetag: int = IMMEDIATELY) -> list[bytes]:
    """Encoded messages → as few bundles as keep their order and each stay ≤ :data:`MAX_DATAGRAM` bytes."""
    bundles: list[bytes] = []
    group: list[bytes] = []
    size = len(_BUNDLE_HEAD) + 8
    for m in messages:
        if 16 + 4 + len(m) > MAX_DATAGRAM:
            raise OscError(f"an OSC message of {len(m)} bytes does not fit a bundle of {MAX_DATAGRAM} bytes")
        if group and size + 4 + len(m) > MAX_DATAGRAM:
            bundles.append(encode_bundle(group, timetag))
            group, size = [], len(_BUNDLE_HEAD) + 8
        group.append(m)
        size += 4 + len(m)
    if group:
        bundles.append(encode_bundle(group, timetag))
    return bundles


def _check_frame(joints: np.ndarray, codes: np.ndarray, confidence: np.ndarray) -> tuple[list, list]:
    """The frame's codes and confidences as plain lists, after checking all three (ValueError if wrong)."""
    if np.shape(joints) != (N_JOINTS, 3):
        raise ValueError(f"expected joints of shape ({N_JOINTS}, 3), got {np.shape(joints)}")
    c = np.asarray(codes)
    if c.shape != (len(HEADS),) or c.dtype.kind not in "iu":
        raise ValueError(f"expected integer codes of shape (4,) in order {HEADS}, got {c.dtype} {c.shape}")
    cl = c.tolist()
    if not all(0 <= v < n for v, n in zip(cl, _N_CODES, strict=True)):
        raise ValueError(f"expected codes in 0..{[n - 1 for n in _N_CODES]} for {HEADS}, got {cl}")
    p = np.asarray(confidence)
    if p.shape != (len(HEADS),):
        raise ValueError(f"expected confidence of shape (4,) in order {HEADS}, got {p.shape}")
    return cl, p.tolist()


class FrameEncoder:
    """The per-frame datagrams of one profile and coordinate preset, with their fixed parts precomputed."""

    def __init__(self, profile: str = "frame", coords: str = "zup") -> None:
        if profile not in PROFILES:
            raise OscError(f"unknown OSC profile {profile!r} for the joints; expected one of {PROFILES} "
                           "(vmc: VmcEncoder)")
        if coords not in COORD_PRESETS:
            raise OscError(f"unknown coordinate preset {coords!r}; expected one of {COORD_PRESETS}")
        self.profile, self.coords = profile, coords
        self._playing_head = _osc_string(ADDR_PLAYING, "address") + _pad(b",ifiiiiffff")
        self._joints_head = _osc_string(ADDR_JOINTS, "address") + _pad(b",if" + b"f" * (3 * N_JOINTS))
        _check_size(self._joints_head + bytes(4 * (2 + 3 * N_JOINTS)), "OSC message /syncviolin/joints")
        self._vals = np.zeros((N_JOINTS, 3), ">f4")  # a frame's coordinates, big-endian float32
        self._violin_head = _osc_string(ADDR_VIOLIN, "address") + _pad(b",if" + b"f" * 7)
        self._bow_head = _osc_string(ADDR_BOW, "address") + _pad(b",if" + b"f" * 7)
        n_violin, n_bow = len(self._violin_head) + 36, len(self._bow_head) + 36  # i f f×7: 36 bytes
        self._props_head = _BUNDLE_HEAD + struct.pack(">Qi", IMMEDIATELY, n_violin)
        self._bow_size = struct.pack(">i", n_bow)
        if profile == "joints":
            self._layout_joint_bundles()

    def _layout_joint_bundles(self) -> None:
        """Lay the 75 joint messages and the playing message into bundles, once: only floats change."""
        playing_len = len(self._playing_head) + 40
        heads = [_osc_string(ADDR_JOINT + n, "address") + _pad(b",fff") for n in NAMES]
        placeholders = [h + bytes(12) for h in heads] + [bytes(playing_len)]
        bundles = pack_bundles(placeholders)  # the sizes are fixed: this is the layout of every frame
        dst: list[int] = []  # byte offsets of the joints' floats in the concatenated bundles, in order
        self._ends: list[int] = []  # where each bundle ends in the concatenation
        j, off = 0, 0
        for b in bundles:
            pos = len(_BUNDLE_HEAD) + 8
            while pos < len(b):
                at = off + pos + 4  # the element's message
                if j < N_JOINTS:
                    dst.extend(range(at + len(heads[j]), at + len(heads[j]) + 12))
                    j += 1
                else:
                    self._playing_at = at
                pos += 4 + struct.unpack(">i", b[pos:pos + 4])[0]
            off += len(b)
            self._ends.append(off)
        self._template = np.frombuffer(b"".join(bundles), dtype=np.uint8)
        self._dst = np.array(dst, dtype=np.intp)

    def playing(self, frame: int, time_s: float, codes: list[int], confidence: list[float]) -> bytes:
        """``/syncviolin/playing i f i i i i f f f f`` from plain-int codes and float confidences."""
        return self._playing_head + struct.pack(">if4i4f", frame, time_s, *codes, *confidence)

    def encode(self, frame: int, time_s: float, joints: np.ndarray, codes: np.ndarray,
               confidence: np.ndarray) -> list[bytes]:
        """The datagrams of one frame: joints (75, 3) native metres, codes (4,) int, confidence (4,) 0…1."""
        c, p = _check_frame(joints, codes, confidence)
        return self.encode_checked(frame, time_s, joints, c, p)

    def props(self, frame: int, time_s: float, props: INS.Props) -> list[bytes]:
        """``/syncviolin/violin i f f×7`` and ``/syncviolin/bow i f f×7`` of frame 0 of ``props``: frame,
        time, position x y z, rotation quaternion x y z w, in this encoder's coordinate preset."""
        out = []
        for head, pos, rot in ((self._violin_head, props.violin_position, props.violin_rotation),
                               (self._bow_head, props.bow_position, props.bow_rotation)):
            xyz = convert_coords(pos[0], self.coords)  # unreal: centimetres
            q = convert_rotation(rot[0], self.coords)
            out.append(head + struct.pack(">if7f", frame, time_s, *xyz.tolist(), *q.tolist()))
        return out

    def encode_checked(self, frame: int, time_s: float, joints: np.ndarray, c: list[int],
                       p: list[float], props: INS.Props | None = None) -> list[bytes]:
        """:meth:`encode` of a frame already checked by ``_check_frame`` (codes and confidences as lists);
        ``props``: the frame's :func:`models.instrument.props` (estimated here when not given; the frame
        profile sends them)."""
        vals = self._vals
        vals[...] = convert_coords(joints, self.coords)
        playing = self.playing(frame, time_s, c, p)
        if self.profile == "frame":
            violin, bow = self.props(frame, time_s, INS.props(joints) if props is None else props)
            return [self._joints_head + struct.pack(">if", frame, time_s) + vals.tobytes(), playing,
                    self._props_head + violin + self._bow_size + bow]  # one bundle: violin, bow
        buf = self._template.copy()
        buf[self._dst] = np.frombuffer(vals.tobytes(), dtype=np.uint8)
        buf[self._playing_at:self._playing_at + len(playing)] = np.frombuffer(playing, dtype=np.uint8)
        data = buf.tobytes()
        starts = [0] + self._ends[:-1]
        return [data[s:e] for s, e in zip(starts, self._ends, strict=True)]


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
    """The per-frame datagrams of the ``vmc`` profile (module docstring), their layout fixed once: bundles of
    ``/VMC/Ext/Root/Pos``, the 52 ``/VMC/Ext/Bone/Pos``, the two ``/VMC/Ext/Tra/Pos`` (violin, bow), then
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


@lru_cache(maxsize=8)
def _encoder(profile: str, coords: str) -> FrameEncoder:
    return FrameEncoder(profile, coords)


def datagrams_for_frame(frame: int, time_s: float, joints: np.ndarray, codes: np.ndarray,
                        confidence: np.ndarray, profile: str = "frame", coords: str = "zup") -> list[bytes]:
    """The datagrams of one frame without its events (see the module docstring for their layout)."""
    return _encoder(profile, coords).encode(frame, time_s, joints, codes, confidence)


def event_datagrams(prev_codes: Sequence[int] | None, codes: Sequence[int], frame: int,
                    time_s: float) -> list[bytes]:
    """Bow and string change events between the previous frame's codes (None: no previous) and ``codes``
    (a code of -1, "nothing held yet" (:mod:`realtime.events`), sends nothing)."""
    out = []
    for head, i, addr in (("bow", _BOW, ADDR_EVENT_BOW), ("string", _STRING, ADDR_EVENT_STRING)):
        code = int(codes[i])
        if (prev_codes is None or int(prev_codes[i]) != code) and code != NONE[head] and code >= 0:
            out.append(encode_message(addr, [int(frame), float(time_s), CLASSES[head][code]]))
    return out


_PITCH_HEAD = _pad(ADDR_PITCH.encode()) + _pad(b",ifff")


def pitch_datagram(frame: int, time_s: float, f0_hz: float, confidence: float) -> bytes:
    """``/syncviolin/pitch i f f f``: frame, media time, heard f0 in Hz (0: unvoiced), confidence (0…1; an f0
    that is not a finite number within float32 goes out as 0, unvoiced)."""
    f0 = float(f0_hz)
    if not (math.isfinite(f0) and 0.0 <= f0 < 1e6):
        f0, confidence = 0.0, 0.0
    c = min(max(float(confidence), 0.0), 1.0) if math.isfinite(confidence) else 0.0
    return _PITCH_HEAD + struct.pack(">ifff", int(frame), float(time_s), f0, c)


def note_datagram(frame: int, time_s: float) -> bytes:
    """``/syncviolin/event/note i f``: a note onset at ``frame``, media time ``time_s`` s."""
    return encode_message(ADDR_EVENT_NOTE, [int(frame), float(time_s)])


STATUS_TAGS = ",fffifsiiis"  # the status message's type tags (module docstring)
RESOLVE_PERIOD_S = 10.0  # s, how often hostname destinations are resolved again (and failed connects retried)
FAILING_S = 2.0  # s, a destination with a send error this recently is failing; this long without one: healthy


def status_datagram(fps: float, p50_ms: float, p99_ms: float, dropped: int, uptime_s: float = 0.0,
                    input_state: str = "running", bad_blocks: int = 0, osc_errors: int = 0,
                    failing: int = 0, destinations: Sequence[str] = ()) -> bytes:
    """``/syncviolin/status f f f i f s i i i s`` (module docstring): fps, latency p50 and p99 in ms, dropped
    frames, uptime s, input state, bad blocks, OSC send errors, failing destinations, then ``destinations``
    (one compact entry each, :meth:`DestinationLink.compact`) joined by spaces — as many as fit in
    :data:`MAX_DATAGRAM` bytes, the rest as ``+N`` (how many were left out)."""
    if not (input_state.isascii() and input_state.isalpha() and input_state.islower()):
        raise OscError(f"expected an input state of lowercase letters (e.g. 'running'), got {input_state!r}")
    fixed: list[int | float | str] = [float(fps), float(p50_ms), float(p99_ms), int(dropped), float(uptime_s),
                                      input_state, int(bad_blocks), int(osc_errors), int(failing)]
    room = MAX_DATAGRAM - len(encode_message(ADDR_STATUS, [*fixed, ""])) - 8  # 8: "+N" and its padding
    parts: list[str] = []
    used = -1
    for k, entry in enumerate(destinations):
        if used + 1 + len(entry.encode()) > room:
            parts.append(f"+{len(destinations) - k}")
            break
        parts.append(entry)
        used += 1 + len(entry.encode())
    return encode_message(ADDR_STATUS, [*fixed, " ".join(parts)])


def getaddrinfo(host: str, port: int) -> list:
    """The resolver the destinations use (``socket.getaddrinfo`` for UDP; a test may replace it)."""
    return socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)


def _is_literal(host: str) -> bool:
    """Whether ``host`` is an IP address written out (never resolved again) rather than a name."""
    try:
        ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class Destination:
    """A UDP receiver: ``host``, ``port``, address ``family``, the ``sockaddr`` to send to (``family`` 0 and
    ``sockaddr`` ``()`` while a hostname is not resolved: see :meth:`parse`), and the ``profile`` it gets
    (None: the output's default, ``--profile``)."""

    host: str
    port: int
    family: int
    sockaddr: tuple
    profile: str | None = None

    @classmethod
    def parse(cls, spec: str, resolve: bool = True, profile: str | None = None) -> Destination:
        """``"HOST:PORT"`` (IPv6 as ``"[::1]:9000"``), optionally followed by ``/PROFILE`` (``frame``,
        ``joints``, ``vmc``: this destination's profile, e.g. ``127.0.0.1:39539/vmc``, ``[::1]:9000/frame``)
        → a Destination, resolved now. The port may be left out for a vmc destination (``HOST/vmc``, or
        ``HOST`` when ``profile``, the default profile, is vmc): :data:`VMC_PORT`. A hostname never holds a
        "/", so the last "/" always starts the profile. :class:`OscError` if the text is not one, or
        (``resolve``) the host does not resolve. ``resolve`` False: a hostname that does not resolve gives an
        unresolved Destination instead (:attr:`resolved` False), for :class:`OscOutput` to resolve later."""
        text = spec.strip()
        own: str | None = None
        if "/" in text:
            text, _, own = text.rpartition("/")
            if own not in ALL_PROFILES:
                raise OscError(f"expected an OSC destination's profile after '/' to be one of "
                               f"{', '.join(ALL_PROFILES)}, got {own!r} in {spec!r}")
        effective = own or profile
        if (text.startswith("[") and text.endswith("]")) or (text and ":" not in text):
            if effective != "vmc":
                raise OscError(f"expected an OSC destination HOST:PORT (e.g. 127.0.0.1:9000; the port may "
                               f"be left out only for vmc, e.g. 127.0.0.1/vmc), got {spec!r}")
            host, sep, port_text = text, ":", str(VMC_PORT)
        else:
            host, sep, port_text = text.rpartition(":")
        if not sep or not host or not port_text:
            raise OscError(f"expected an OSC destination HOST:PORT or HOST:PORT/PROFILE (e.g. "
                           f"127.0.0.1:9000, 127.0.0.1:39539/vmc), got {spec!r}")
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]
        elif ":" in host:
            raise OscError(f"expected an IPv6 host in brackets, e.g. [::1]:9000, got {spec!r}")
        try:
            port = int(port_text)
        except ValueError:
            raise OscError(f"expected the port of OSC destination {spec!r} to be an integer 1..65535, "
                           f"got {port_text!r}") from None
        if not 1 <= port <= 65535:
            raise OscError(f"expected the port of OSC destination {spec!r} in 1..65535, got {port}")
        try:
            return cls(host, port, 0, (), own).resolve()
        except OscError:
            if resolve or _is_literal(host) or not host.strip():
                raise
            return cls(host, port, 0, (), own)

    def resolve(self) -> Destination:
        """This destination with its host resolved now (a blocking DNS lookup for a hostname);
        :class:`OscError` if it does not resolve to an IPv4 or IPv6 address."""
        try:
            infos = getaddrinfo(self.host, self.port)
        except (socket.gaierror, UnicodeError, OSError) as e:
            raise OscError(f"could not resolve the host of OSC destination {str(self)!r}: {e}") from None
        for family, _, _, _, sockaddr in infos:
            if family in (socket.AF_INET, socket.AF_INET6):
                return Destination(self.host, self.port, int(family), tuple(sockaddr), self.profile)
        raise OscError(f"expected an IPv4 or IPv6 host for OSC destination {str(self)!r}, got {self.host!r}")

    @property
    def resolved(self) -> bool:
        return bool(self.family)

    @property
    def hostname(self) -> bool:
        """Whether the host is a name (resolved again every :data:`RESOLVE_PERIOD_S`), not an address."""
        return not _is_literal(self.host)

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def _error_kind(e: OSError) -> str:
    """The errno name of a send error (``ECONNREFUSED``, ``ENETUNREACH``, …), or its type's name."""
    return errno.errorcode.get(e.errno, type(e).__name__) if e.errno else type(e).__name__


class DestinationLink:
    """One destination's socket and books: what was sent, the errors by kind, since when it fails.

    Its own non-blocking UDP socket, *connected* to the destination's address, so that an ICMP "port
    unreachable" from that receiver comes back on a later send to it (``ECONNREFUSED``), and to it only.
    Where connecting fails (no route: ``ENETUNREACH``, ``EHOSTUNREACH``) it sends with ``sendto`` (each
    send then fails with that error, counted) and connecting is tried again by :meth:`OscOutput.refresh`.
    A hostname not resolved (yet) sends nothing: each datagram counts as an ``unresolved`` error.

    ``route``: (socket, None: connected | address for ``sendto``) or None (unresolved), replaced whole by
    the refresh thread, read once per send by the engine's. Counters: ``sent``, ``bytes``, ``errors`` (by
    kind), ``resolve_failures``; ``last_error`` text; failing while the last error is under
    :data:`FAILING_S` old, since ``failing_since`` (:func:`time.monotonic`).
    """

    def __init__(self, dest: Destination) -> None:
        self.dest = dest
        self.name = str(dest)
        self.route: tuple[socket.socket, tuple | None] | None = None
        self.sent = 0
        self.bytes = 0
        self.errors: dict[str, int] = {}
        self.resolve_failures = 0
        self.last_error = ""
        self.kind = ""  # the last send error's kind
        self.failing_since: float | None = None
        self.last_error_at = -math.inf
        self.resolved_at: float | None = None

    # ------------------------------------------------------------ the engine thread
    def failed(self, kind: str, text: str, n: int = 1) -> None:
        """``n`` datagrams not sent for one reason (``kind``: an errno name, or ``unresolved``)."""
        self.errors[kind] = self.errors.get(kind, 0) + n
        now = time.monotonic()
        if now - self.last_error_at > FAILING_S:
            self.failing_since = now
        self.last_error_at = now
        self.last_error, self.kind = text, kind

    # ------------------------------------------------------------ reports
    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    def failing(self, now: float | None = None) -> bool:
        """Whether this destination had a send error within the last :data:`FAILING_S`."""
        return (time.monotonic() if now is None else now) - self.last_error_at <= FAILING_S

    def compact(self, now: float | None = None) -> str:
        """``NAME=ERRORS``, while failing ``NAME=ERRORS!KIND:SECONDS`` (the last error's kind, how long it has
        been failing, whole seconds): one destination in the status message."""
        now = time.monotonic() if now is None else now
        text = f"{self.name}={self.error_count}"
        if self.failing(now) and self.failing_since is not None:
            text += f"!{self.kind}:{int(now - self.failing_since)}"
        return text

    def to_json(self, now: float | None = None) -> dict:
        """This destination's books for ``--json-stats`` (times as ISO 8601 wall-clock, seconds)."""
        now = time.monotonic() if now is None else now
        since_t = self.failing_since
        failing = self.failing(now) and since_t is not None
        since = None
        if failing and since_t is not None:
            wall = datetime.now(timezone.utc) - timedelta(seconds=now - since_t)
            since = wall.isoformat(timespec="seconds")
        route = self.route
        address = None
        if route is not None:
            address = self.dest.sockaddr[0] if route[1] is None else route[1][0]
        return {"destination": self.name, "address": address, "sent": self.sent, "bytes": self.bytes,
                "errors": self.error_count, "errors_by_kind": dict(self.errors),
                "resolve_failures": self.resolve_failures, "last_error": self.last_error,
                "failing": failing, "failing_since": since,
                "failing_s": round(now - since_t, 1) if failing and since_t is not None else None}


class OscOutput:
    """Sends the engine's OSC to every destination, each on its own connected non-blocking UDP socket
    (:class:`DestinationLink`).

    Errors while sending (a receiver gone: ECONNREFUSED; no route: ENETUNREACH, EHOSTUNREACH; a full
    buffer: EAGAIN; a hostname that does not resolve) are counted per destination and never raised; the
    other destinations still get every datagram. Hostname destinations (and those whose connect failed)
    are resolved (connected) again every ``resolve_period_s`` in a background thread — never in
    the send — so a receiver that comes back under a new address is found again; a hostname that does
    not resolve keeps its last address. ``stats``: ``datagrams`` and ``bytes`` handed to the OS (summed over
    destinations), ``send_errors``, ``max_datagram`` (bytes), ``last_error`` (text, "" if none),
    ``failing`` (how many destinations fail now), ``destinations`` (:meth:`DestinationLink.to_json` each).
    An empty destination list is allowed: nothing is sent. Use as a context manager or call :meth:`close`.

    Profiles: each destination gets its own (:attr:`Destination.profile`), else ``profile``; one run may mix
    them (VMC to an avatar app, ``frame`` to TouchDesigner). ``coords`` is the preset of the ``frame`` and
    ``joints`` destinations; ``vmc`` is always in Unity axes. A frame is retargeted
    (:func:`models.humanoid.bone_locals`) once when a destination is vmc, never otherwise, and the props
    (:func:`models.instrument.props`) estimated once when one is vmc or frame; both kernels are run once
    here, so their compiling or cache loading never lands on the first frame. vmc destinations get only
    the VMC messages (no pitch, events or status).
    """

    def __init__(self, destinations: list[Destination], profile: str = "frame", coords: str = "zup",
                 resolve_period_s: float | None = RESOLVE_PERIOD_S) -> None:
        if profile not in ALL_PROFILES:
            raise OscError(f"unknown OSC profile {profile!r}; expected one of {ALL_PROFILES}")
        self.profile, self.coords = profile, coords
        self.destinations = list(destinations)
        self.links = [DestinationLink(d) for d in self.destinations]
        # the destinations by profile (each destination's own, else ``profile``), in the order first named
        self.groups: dict[str, list[DestinationLink]] = {}
        for link in self.links:
            self.groups.setdefault(link.dest.profile or profile, []).append(link)
        if not self.links:  # nothing to send to: the frames are still encoded (and checked)
            self.groups[profile] = []
        self.encoders: dict[str, FrameEncoder] = {
            p: FrameEncoder(p, coords) for p in self.groups if p in PROFILES}
        self.vmc = VmcEncoder() if "vmc" in self.groups else None
        if self.vmc is not None:
            self.vmc.warm_up()  # the kernels compiled or loaded now, not on the first frame
        if self.vmc is not None or "frame" in self.encoders:
            INS.props(HU.rest_skeleton().positions)  # … and the props' kernel
        self._syncviolin = [k for k in self.links if (k.dest.profile or profile) != "vmc"]
        self._lock = threading.Lock()  # the refresh's: routes are replaced, retired sockets closed
        self._retired: list[socket.socket] = []  # sockets replaced: closed at the next refresh
        self._closed = False
        for link in self.links:
            if link.dest.resolved:
                self._connect(link, link.dest)
        self._prev_codes: list[int] | None = None
        self._max_datagram = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.resolve_period_s = resolve_period_s
        if resolve_period_s is not None and any(self._needs_refresh(k) for k in self.links):
            if not resolve_period_s > 0:
                raise OscError(f"expected a resolve period > 0 s, got {resolve_period_s}")
            self._thread = threading.Thread(target=self._refresh_loop, name="syncviolin-osc-resolve",
                                            daemon=True)
            self._thread.start()

    @staticmethod
    def _needs_refresh(link: DestinationLink) -> bool:
        return link.dest.hostname or link.route is None or link.route[1] is not None

    def _connect(self, link: DestinationLink, dest: Destination) -> None:
        """A new socket for ``link``, connected to ``dest``'s address (or for ``sendto`` where that fails)."""
        sock = socket.socket(dest.family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        if dest.family == socket.AF_INET:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)  # allow x.x.x.255 receivers
        target: tuple | None = None
        try:
            sock.connect(dest.sockaddr)
        except OSError as e:
            target = dest.sockaddr
            link.last_error = f"{_error_kind(e)} {e.strerror or e} (connecting; sending anyway)"
        old = link.route
        link.dest, link.route, link.resolved_at = dest, (sock, target), time.monotonic()
        if old is not None:
            self._retired.append(old[0])

    # ------------------------------------------------------------ the refresh thread
    def refresh(self) -> None:
        """Resolve every hostname destination again and reconnect those whose address changed or whose
        connect failed (blocking DNS, outside the lock: called by the background thread, or by a test)."""
        found: dict[int, Destination | OscError] = {}
        for link in self.links:
            if link.dest.hostname:
                try:
                    found[id(link)] = link.dest.resolve()
                except OscError as e:
                    found[id(link)] = e
        with self._lock:
            if self._closed:
                return
            retired, self._retired = self._retired, []
            for s in retired:  # replaced at least one refresh ago: no send uses them any more
                s.close()
            for link in self.links:
                dest, new = link.dest, found.get(id(link))
                if isinstance(new, OscError):
                    link.resolve_failures += 1
                    kept = f"; sending to its last address {dest.sockaddr[0]}" if dest.resolved else ""
                    link.last_error = f"unresolved {new}{kept}"
                    continue
                if new is not None and (new.sockaddr != dest.sockaddr or link.route is None):
                    self._connect(link, new)
                elif link.route is not None and link.route[1] is not None:
                    self._connect(link, dest)

    def _refresh_loop(self) -> None:
        assert self.resolve_period_s is not None
        while not self._stop.wait(self.resolve_period_s):
            try:
                self.refresh()
            except Exception as e:  # the refresh must never end: the stream goes on with what it has
                for link in self.links:
                    link.last_error = f"refresh {type(e).__name__}: {e}"

    # ------------------------------------------------------------ sending
    def _send(self, datagrams: list[bytes], links: list[DestinationLink]) -> None:
        for d in datagrams:
            n = len(d)
            if n > MAX_DATAGRAM:  # cannot happen by construction; never send one
                raise OscError(f"an OSC datagram of {n} bytes; expected at most {MAX_DATAGRAM}")
            if n > self._max_datagram:
                self._max_datagram = n
        for link in links:
            route = link.route
            if route is None:
                link.failed("unresolved", f"unresolved {link.name}: the host does not resolve (yet)",
                            len(datagrams))
                continue
            sock, addr = route
            for d in datagrams:
                try:
                    if addr is None:
                        sock.send(d)
                    else:
                        sock.sendto(d, addr)
                except OSError as e:
                    kind = _error_kind(e)
                    link.failed(kind, f"{kind} {e.strerror or e}")
                else:
                    link.sent += 1
                    link.bytes += len(d)

    @property
    def stats(self) -> dict:
        """The books of all destinations together, and of each (the class docstring)."""
        now = time.monotonic()
        last = max(self.links, key=lambda k: k.last_error_at, default=None)
        last_text = f"{last.name}: {last.last_error}" if last is not None and last.last_error else ""
        return {"datagrams": sum(k.sent for k in self.links), "bytes": sum(k.bytes for k in self.links),
                "send_errors": sum(k.error_count for k in self.links), "max_datagram": self._max_datagram,
                "last_error": last_text,
                "failing": sum(k.failing(now) for k in self.links),
                "destinations": [k.to_json(now) for k in self.links]}


    def send_frame(self, frame: int, time_s: float, joints: np.ndarray, codes: np.ndarray,
                   confidence: np.ndarray, onset: bool = False, held: list[int] | None = None,
                   pitch: tuple[float, float] | None = None) -> None:
        """Send one frame: joints (75, 3) float metres in the native (zup) frame, codes (4,) int bow, string,
        finger, position, confidence (4,) 0…1; given ``pitch`` (f0 Hz, confidence), ``/syncviolin/pitch``;
        then bow/string events where the codes changed — or, given ``held`` (4 ints, the engine's held
        codes, :mod:`realtime.events`), where those changed — and the note event when ``onset``."""
        c, p = _check_frame(joints, codes, confidence)
        props = INS.props(joints) if self.vmc is not None or "frame" in self.encoders else None
        extra: list[bytes] = []
        if pitch is not None:
            extra.append(pitch_datagram(frame, time_s, *pitch))
        e = c if held is None else held
        if e != self._prev_codes:
            extra += event_datagrams(self._prev_codes, e, frame, time_s)
            self._prev_codes = e
        if onset:
            extra.append(note_datagram(frame, time_s))
        for profile, links in self.groups.items():
            if profile == "vmc":
                assert self.vmc is not None and props is not None
                datagrams = self.vmc.encode(time_s, HU.bone_locals(joints), props)  # retargeted once a frame
            else:
                datagrams = self.encoders[profile].encode_checked(frame, time_s, joints, c, p, props) + extra
            self._send(datagrams, links)

    def send_note_onset(self, frame: int, time_s: float) -> None:
        """Send ``/syncviolin/event/note``: an onset at ``frame``, media time ``time_s`` s."""
        self._send([note_datagram(frame, time_s)], self._syncviolin)

    def send_status(self, fps: float, p50_ms: float, p99_ms: float, dropped: int, *, uptime_s: float = 0.0,
                    input_state: str = "running", bad_blocks: int = 0) -> None:
        """Send ``/syncviolin/status`` (once a second): fps, latency p50 and p99 in ms, dropped frames, uptime
        in s, the input's state, bad blocks, then this output's own books: send errors over all
        destinations, how many fail now, and each one compactly (:meth:`DestinationLink.compact`)."""
        now = time.monotonic()
        self._send([status_datagram(fps, p50_ms, p99_ms, dropped, uptime_s, input_state, bad_blocks,
                                    sum(k.error_count for k in self.links),
                                    sum(k.failing(now) for k in self.links),
                                    [k.compact(now) for k in self.links])], self._syncviolin)

    def reset(self) -> None:
        """Forget the previous frame's codes: the next frame starts a new stream (its events are sent)."""
        self._prev_codes = None
        if self.vmc is not None:
            self.vmc.reset()

    def close(self) -> None:
        """Stop the refresh thread and close the sockets; later sends are counted as errors."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            self._closed = True
            for link in self.links:
                if link.route is not None:
                    link.route[0].close()
            for s in self._retired:
                s.close()
            self._retired = []

    def __enter__(self) -> OscOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class OscSink:
    """Frames → the OSC output (with note-onset events)."""

    __name__ = "osc"

    def __init__(self, out) -> None:
        self.out = out

    def __call__(self, frame) -> None:
        self.out.send_frame(frame.index, frame.time_s, frame.joints, frame.codes, frame.confidence,
                            frame.onset, frame.held, (frame.pitch_hz, frame.pitch_confidence))


# ---------------------------------------------------------------- input: reading datagrams safely
MAX_BUNDLE_DEPTH = 8  # bundles inside bundles, at most (the engine sends none nested)
SHOWN_REASONS = 5  # bad datagrams whose reason a receiver logs; the rest are only counted

# Fixed-size argument types → struct codes (OSC 1.0 and the common 1.1 types); T F N I carry no data.
_FIXED = {"i": "i", "f": "f", "h": "q", "d": "d", "t": "Q", "c": "i", "r": "I", "m": "4s"}
_NO_DATA = {"T": True, "F": False, "N": None, "I": math.inf}


class OscDecodeError(ValueError):
    """A datagram (or a message in it) that a receiver rejects; the text says what was expected."""


class Message(NamedTuple):
    """One decoded OSC message: its address, type tag string (with the leading ","), arguments."""

    address: str
    tags: str
    args: tuple


def _short(text: str, n: int = 60) -> str:
    """``repr`` of a text cut to ``n`` characters (a reason never quotes a huge address or string whole)."""
    return repr(text) if len(text) <= n else repr(text[:n]) + f"… ({len(text)} characters)"


def _addr(address: str) -> str:
    """An address for a reason: as it is when short and printable, else :func:`_short` (quoted, escaped)."""
    return address if len(address) <= 60 and address.isprintable() else _short(address)


def _read_string(data: bytes, pos: int, end: int, what: str) -> tuple[str, int]:
    """An OSC string at ``pos`` (NUL-terminated, padded to 4 bytes, UTF-8) → (text, position after it)."""
    nul = data.find(b"\0", pos, end)
    if nul < 0:
        raise OscDecodeError(f"expected a NUL-terminated {what} at byte {pos}, got {end - pos} bytes "
                             "without a NUL (a truncated datagram?)")
    after = nul + 4 - (nul - pos) % 4
    if after > end:
        raise OscDecodeError(f"expected the {what} at byte {pos} padded to a multiple of 4 bytes; "
                             "the datagram ends first (truncated?)")
    try:
        return data[pos:nul].decode("utf-8"), after
    except UnicodeDecodeError:
        raise OscDecodeError(f"expected the {what} at byte {pos} in UTF-8 (ASCII), got "
                             f"{data[pos:min(nul, pos + 24)]!r}") from None


@lru_cache(maxsize=64)
def _fixed_struct(tags: str) -> struct.Struct | None:
    """The struct of a run of fixed-size argument types, or None when a type has no fixed size."""
    codes = []
    for t in tags:
        if t in _FIXED:
            codes.append(_FIXED[t])
        elif t not in _NO_DATA:
            return None
    return struct.Struct(">" + "".join(codes))


def _convert(t: str, v: Any) -> Any:
    if t == "c":
        return chr(v) if 0 <= v <= 0x10FFFF else v
    if t == "m":
        return tuple(v)
    return v


def _decode_message(data: bytes, pos: int, end: int) -> Message:
    address, pos = _read_string(data, pos, end, "OSC address")
    if not address.startswith("/"):
        raise OscDecodeError(f"expected an OSC address starting with '/', got {_short(address)}")
    if pos == end:  # no type tag string (OSC 1.0 allows it): no arguments
        return Message(address, ",", ())
    tags, pos = _read_string(data, pos, end, "type tag string")
    if not tags.startswith(","):
        raise OscDecodeError(f"{_addr(address)}: expected a type tag string starting with ',', "
                             f"got {_short(tags)}")
    types = tags[1:]
    fixed = _fixed_struct(types) if len(types) <= 512 else None
    if fixed is not None:  # the common case, every argument of a fixed size: one unpack
        if pos + fixed.size > end:
            raise OscDecodeError(f"{_addr(address)}: expected {fixed.size} bytes of arguments for types "
                                 f"{_tags_text(tags)}, got {end - pos} (truncated?)")
        vals = iter(fixed.unpack_from(data, pos))
        pos += fixed.size
        args = tuple(_NO_DATA[t] if t in _NO_DATA else _convert(t, next(vals)) for t in types)
    else:
        out: list[Any] = []
        stack = [out]
        for t in types:
            if t in _NO_DATA:
                stack[-1].append(_NO_DATA[t])
            elif t in _FIXED:
                st = _fixed_struct(t)
                assert st is not None
                if pos + st.size > end:
                    raise OscDecodeError(f"{_addr(address)}: expected a {t!r} argument at byte {pos}; "
                                         "the datagram ends first (truncated?)")
                stack[-1].append(_convert(t, st.unpack_from(data, pos)[0]))
                pos += st.size
            elif t in "sS":
                v, pos = _read_string(data, pos, end, "string argument")
                stack[-1].append(v)
            elif t == "b":
                if pos + 4 > end:
                    raise OscDecodeError(f"{_addr(address)}: expected a blob size at byte {pos}; the "
                                         "datagram ends first (truncated?)")
                n = struct.unpack_from(">i", data, pos)[0]
                stop = pos + 4 + n
                if n < 0 or stop > end:
                    raise OscDecodeError(f"{_addr(address)}: expected a blob of 0…{end - pos - 4} bytes "
                                         f"at byte {pos}, got a size of {n}")
                stack[-1].append(data[pos + 4:stop])
                pos = stop + (-n) % 4
            elif t == "[":
                if len(stack) > MAX_BUNDLE_DEPTH:
                    raise OscDecodeError(f"{_addr(address)}: expected arrays nested at most "
                                         f"{MAX_BUNDLE_DEPTH} deep")
                inner: list[Any] = []
                stack[-1].append(inner)
                stack.append(inner)
            elif t == "]" and len(stack) > 1:
                stack.pop()
            else:
                raise OscDecodeError(f"{_addr(address)}: expected OSC type tags (i f s b h d t T F N I c "
                                     f"r m [ ]), got {t!r} in {_short(tags)}")
        if len(stack) != 1:
            raise OscDecodeError(f"{_addr(address)}: expected a ']' for every '[' in {_short(tags)}")
        args = tuple(out)
    if pos != end:
        raise OscDecodeError(f"{_addr(address)}: expected the message to end after its arguments "
                             f"({_tags_text(tags)}), {end - pos} bytes are left")
    return Message(address, tags, args)


def _decode(data: bytes, pos: int, end: int, depth: int, out: list[Message]) -> None:
    if data.startswith(_BUNDLE_HEAD, pos, end):
        if depth >= MAX_BUNDLE_DEPTH:
            raise OscDecodeError(f"expected bundles nested at most {MAX_BUNDLE_DEPTH} deep")
        pos += len(_BUNDLE_HEAD) + 8  # the time tag: ignored (every message is handled when it arrives)
        if pos > end:
            raise OscDecodeError("expected a bundle's 8-byte time tag; the datagram ends first (truncated?)")
        while pos < end:
            if pos + 4 > end:
                raise OscDecodeError(f"expected a bundle element's 4-byte size at byte {pos}, got "
                                     f"{end - pos} bytes")
            n = struct.unpack_from(">i", data, pos)[0]
            pos += 4
            if n <= 0 or n % 4 or pos + n > end:
                raise OscDecodeError(f"expected a bundle element size that is a positive multiple of 4 "
                                     f"and at most the {end - pos} bytes left, got {n}")
            _decode(data, pos, pos + n, depth + 1, out)
            pos += n
    elif data.startswith(b"/", pos, end):
        out.append(_decode_message(data, pos, end))
    else:
        raise OscDecodeError(f"expected an OSC message ('/…') or bundle ('#bundle'), got "
                             f"{bytes(data[pos:pos + 16])!r}" + (" (empty)" if pos == end else ""))


def decode_datagram(data: bytes) -> list[Message]:
    """One UDP datagram → its messages in order (a bundle's, nested ones included, flattened).

    Strict: strings NUL-terminated and padded, every argument within the datagram, nothing left over,
    bundle element sizes positive multiples of 4 that fit, bundles at most :data:`MAX_BUNDLE_DEPTH` deep.
    Raises :class:`OscDecodeError` (saying what was expected) for anything else; never anything else.
    """
    out: list[Message] = []
    try:
        _decode(bytes(data), 0, len(data), 0, out)
    except OscDecodeError:
        raise
    except (struct.error, ValueError, IndexError, TypeError, OverflowError, RecursionError) as e:
        raise OscDecodeError(f"expected an OSC datagram, got one that does not decode ({e})") from None
    return out


def _tags_text(tags: str) -> str:
    """A type tag string for a reason: ",ifs" → "i f s", a run of more than 3 as "f×226"."""
    parts: list[str] = []
    body = tags[1:] if tags.startswith(",") else tags
    i = 0
    while i < len(body) and len(parts) < 12:
        j = i
        while j < len(body) and body[j] == body[i]:
            j += 1
        parts.append(body[i] if j - i == 1 else (f"{body[i]}×{j - i}" if j - i > 3 else " ".join(body[i:j])))
        i = j
    return (" ".join(parts) + (" …" if i < len(body) else "")) or "no arguments"


_JOINTS_TAGS = ",if" + "f" * (3 * N_JOINTS)
# address → (type tags, as the OSC reference writes them, what they are): what a receiver here reads
EXPECTED: dict[str, tuple[str, str, str]] = {
    ADDR_JOINTS: (_JOINTS_TAGS, f"i f f×{3 * N_JOINTS}", f"frame, time, x y z of {N_JOINTS} joints"),
    ADDR_PLAYING: (",ifiiiiffff", "i f i i i i f f f f", "frame, time, 4 codes, 4 confidences"),
    ADDR_PITCH: (",ifff", "i f f f", "frame, time, f0 Hz, confidence"),
    ADDR_STATUS: (",fffifsiiis", "f f f i f s i i i s",
                  "fps, latency p50 ms, p99 ms, dropped frames, uptime s, input state, bad blocks, "
                  "OSC errors, failing destinations, destinations"),
    ADDR_EVENT_BOW: (",ifs", "i f s", "frame, time, up | down"),
    ADDR_EVENT_STRING: (",ifs", "i f s", "frame, time, E | A | D | G"),
    ADDR_EVENT_NOTE: (",if", "i f", "frame, time"),
    ADDR_VIOLIN: (",if" + "f" * 7, "i f f×7", "frame, time, position x y z, quaternion x y z w"),
    ADDR_BOW: (",if" + "f" * 7, "i f f×7", "frame, time, position x y z, quaternion x y z w"),
}
QUATERNION_TOLERANCE = 1e-3  # a prop's quaternion: unit length within this (float32 on the wire: ~1e-7)
_JOINT_EXPECTED = (",fff", "f f f", "x y z")
_EVENT_VALUES = {ADDR_EVENT_BOW: tuple(c for c in CLASSES["bow"] if c != "none"),
                 ADDR_EVENT_STRING: tuple(c for c in CLASSES["string"] if c != "none")}


def _finite(address: str, vals: Sequence[float], what: str) -> None:
    if not all(math.isfinite(v) for v in vals):
        raise OscDecodeError(f"{_addr(address)}: expected finite {what}, got NaN or infinity")


def _check_status(address: str, args: tuple) -> None:
    dropped, uptime, state, counters = args[3], args[4], args[5], (args[3], *args[6:9])
    if min(counters) < 0:
        raise OscDecodeError(f"{address}: expected dropped frames, bad blocks, OSC errors and failing "
                             f"destinations ≥ 0, got {dropped}, {args[6]}, {args[7]}, {args[8]}")
    if not (math.isfinite(uptime) and uptime >= 0):
        raise OscDecodeError(f"{address}: expected an uptime ≥ 0 s, got {uptime!r}")
    if not (state and state.isalpha() and state.islower() and state.isascii()):
        raise OscDecodeError(f"{address}: expected an input state of lowercase letters (running, …), "
                             f"got {_short(state)}")


def check_message(msg: Message) -> bool:
    """Check a message on one of the engine's addresses (module docstring) against what it must carry.

    Returns True for a message of ours that is right, False for another address (not ours to check: a
    receiver ignores it). Raises :class:`OscDecodeError` for one of ours with other type tags (arguments of
    another count or type), a negative frame number, a time, joint coordinate, prop pose, confidence or
    f0 that is NaN or infinite, a prop's quaternion that is not of unit length, a code outside its head's
    classes, an f0 outside 0…1e6 Hz or a pitch confidence outside 0…1, or an event value that is not one
    of its classes. ``/syncviolin/status`` may carry NaN latencies (none measured yet); its counters must be
    ≥ 0, its uptime finite and ≥ 0, its input state lowercase letters.
    """
    address, tags, args = msg
    if address.startswith(ADDR_JOINT):
        expected = _JOINT_EXPECTED
    elif address in EXPECTED:
        expected = EXPECTED[address]
    else:
        return False
    if tags != expected[0]:
        raise OscDecodeError(f"{_addr(address)}: expected types {expected[1]} ({expected[2]}), "
                             f"got {_tags_text(tags)}")
    if address.startswith(ADDR_JOINT):
        _finite(address, args, "coordinates")
        return True
    if address == ADDR_STATUS:
        _check_status(address, args)
        return True
    if args[0] < 0:
        raise OscDecodeError(f"{_addr(address)}: expected a frame number ≥ 0, got {args[0]}")
    _finite(address, args[1:2], "media time")
    if address == ADDR_JOINTS:
        _finite(address, args[2:], "joint coordinates")
    elif address == ADDR_PLAYING:
        codes = args[2:6]
        if not all(0 <= c < n for c, n in zip(codes, _N_CODES, strict=True)):
            raise OscDecodeError(f"{_addr(address)}: expected codes in 0..{[n - 1 for n in _N_CODES]} for "
                                 f"{HEADS}, got {list(codes)}")
        _finite(address, args[6:], "confidences")
    elif address == ADDR_PITCH:
        f0, conf = args[2], args[3]
        if not (math.isfinite(f0) and 0.0 <= f0 < 1e6 and math.isfinite(conf) and 0.0 <= conf <= 1.0):
            raise OscDecodeError(f"{address}: expected an f0 in 0…1e6 Hz (0: unvoiced) and a confidence "
                                 f"in 0…1, got {f0!r} Hz, {conf!r}")
    elif address in (ADDR_VIOLIN, ADDR_BOW):
        _finite(address, args[2:], "position and quaternion")
        norm = math.sqrt(sum(v * v for v in args[5:9]))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise OscDecodeError(f"{address}: expected a unit quaternion x y z w (length 1 within "
                                 f"{QUATERNION_TOLERANCE:g}), got length {norm:.6g}")
    elif address in _EVENT_VALUES and args[2] not in _EVENT_VALUES[address]:
        raise OscDecodeError(f"{address}: expected one of {_EVENT_VALUES[address]}, got {_short(args[2])}")
    return True


class BadDatagrams:
    """A receiver's rejected datagrams: :attr:`count`, and the first :data:`SHOWN_REASONS` reasons, each
    passed to ``log`` once as it comes (the last with a note that further ones are only counted)."""

    def __init__(self, log: Callable[[str], None] | None = None, prefix: str = "syncviolin",
                 shown: int = SHOWN_REASONS) -> None:
        self.log, self.prefix, self.shown = log, prefix, shown
        self.count = 0
        self.reasons: list[str] = []

    def add(self, reason: str, count: bool = True) -> None:
        """One rejected datagram (``count`` False: only the reason, for one counted elsewhere)."""
        self.count += int(count)
        if len(self.reasons) >= self.shown:
            return
        self.reasons.append(reason)
        if self.log is not None:
            more = "; further ones are counted, not shown" if len(self.reasons) == self.shown else ""
            self.log(f"{self.prefix}: bad datagram: {reason}{more}")
