"""OSC encoding (the wire format: :mod:`realtime.osc`): messages and bundles, the addresses, and the datagrams
of the ``frame`` and ``joints`` profiles (:class:`FrameEncoder`), of pitch, events and status.

The ``frame`` profile's datagrams are one compiled pass (numba, :func:`_frame_profile_nb`: the coordinates,
codes and props written big-endian into a template whose addresses and type tags are fixed; about 4 µs a
frame); the rest is struct/numpy (python-osc's builder takes about 0.2 ms for the 227-argument joints
message alone).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from functools import lru_cache

import numba
import numpy as np

from models import instrument as INS
from models.features import FLOAT_DTYPES
from models.labels import CLASSES, HEADS, N_CLASSES, NONE
from models.skeleton import COORD_PRESETS, N_JOINTS, NAMES, axis_map, convert_coords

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


#: the frame profile's 32-bit words (:func:`_frame_profile_nb`), in order: the joints message's frame, time
#: and coordinates, then ``/syncviolin/playing``'s frame, time, 4 codes and 4 confidences, then the violin's
#: and the bow's frame, time, position and quaternion; where each message's words start
_W_PLAYING = 2 + 3 * N_JOINTS
_W_VIOLIN = _W_PLAYING + 10
_W_BOW = _W_VIOLIN + 9
_W_END = _W_BOW + 9


def _frame_layout() -> tuple[bytes, tuple[int, int, int], np.ndarray]:
    """The ``frame`` profile's three datagrams as one template (addresses, type tags and the props bundle's
    head written, every word zero), where each datagram ends in it, and the byte offset there of each
    32-bit word :func:`_frame_profile_nb` writes. The same for every coordinate preset."""
    heads = [_osc_string(a, "address") + _pad(tags) for a, tags in (
        (ADDR_JOINTS, b",if" + b"f" * (3 * N_JOINTS)), (ADDR_PLAYING, b",ifiiiiffff"),
        (ADDR_VIOLIN, b",if" + b"f" * 7), (ADDR_BOW, b",if" + b"f" * 7))]
    words = (_W_PLAYING, _W_VIOLIN - _W_PLAYING, _W_BOW - _W_VIOLIN, _W_END - _W_BOW)
    joints, playing, violin, bow = (h + bytes(4 * n) for h, n in zip(heads, words, strict=True))
    props = (_BUNDLE_HEAD + struct.pack(">Qi", IMMEDIATELY, len(violin)) + violin
             + struct.pack(">i", len(bow)) + bow)
    template = joints + playing + props
    ends = (len(joints), len(joints) + len(playing), len(template))
    starts = (len(heads[0]), ends[0] + len(heads[1]), ends[1] + len(_BUNDLE_HEAD) + 12 + len(heads[2]),
              len(template) - len(bow) + len(heads[3]))
    at = np.concatenate([s + 4 * np.arange(n) for s, n in zip(starts, words, strict=True)]).astype(np.int64)
    _check_size(joints, "OSC message /syncviolin/joints")
    return template, ends, at


_FRAME_TEMPLATE, _FRAME_ENDS, _FRAME_AT = _frame_layout()  # _FRAME_AT: a constant of the compiled encoder
#: per coordinate preset (:data:`COORD_PRESETS` order): its three axes, unit and determinant
#: (:func:`models.skeleton.axis_map`), a constant of the compiled encoder
_FRAME_PRESETS = np.array([[*axis_map(c)[0], axis_map(c)[1], axis_map(c)[2]] for c in COORD_PRESETS])
_FRAME_SIGNATURES = [numba.void(numba.types.Array(t, 2, "C", readonly=True), numba.int64, numba.float64,
                                numba.int64[::1], numba.float64[::1], numba.int64, numba.uint8[::1])
                     for t in (numba.float32, numba.float64)]


@numba.njit(_FRAME_SIGNATURES, cache=True, nogil=True)
def _frame_profile_nb(joints, frame, time_s, codes, conf, preset, out):  # pragma: no cover - compiled
    """The variable 32-bit words of a ``frame``-profile frame, written big-endian into ``out`` (the template
    of :class:`FrameEncoder`) at :data:`_FRAME_AT`: the joints message (frame, time, 225 coordinates),
    ``/syncviolin/playing`` (frame, time, 4 codes, 4 confidences), the violin and the bow (frame, time,
    position, quaternion), their pose estimated here (:func:`models.instrument.props_frame_nb`). ``preset``:
    the coordinate preset's number in :data:`COORD_PRESETS` (:data:`_FRAME_PRESETS`), with the arithmetic of
    :func:`models.skeleton.convert_coords` and ``convert_rotation``."""
    m = _FRAME_PRESETS[preset]
    a0, a1, a2, unit, det = int(m[0]), int(m[1]), int(m[2]), m[3], m[4]
    at = _FRAME_AT
    words = np.empty(at.shape[0], np.float32)
    u = words.view(np.uint32)
    for base in (0, _W_PLAYING, _W_VIOLIN, _W_BOW):  # each message starts with the frame number and time
        u[base] = np.uint32(frame)
        words[base + 1] = np.float32(time_s)
    for j in range(joints.shape[0]):
        words[2 + 3 * j] = np.float32(unit * joints[j, a0])
        words[3 + 3 * j] = np.float32(unit * joints[j, a1])
        words[4 + 3 * j] = np.float32(unit * joints[j, a2])
    for h in range(4):
        u[_W_PLAYING + 2 + h] = np.uint32(codes[h])
        words[_W_PLAYING + 6 + h] = np.float32(conf[h])
    used = INS.USED_INDEX
    J = np.empty((1, used.shape[0], 3))
    for i in range(used.shape[0]):
        for c in range(3):
            J[0, i, c] = joints[used[i], c]
    vpos, vrot, bpos, brot = np.empty((1, 3)), np.empty((1, 4)), np.empty((1, 3)), np.empty((1, 4))
    INS.props_frame_nb(J, vpos, vrot, bpos, brot, np.empty((1, INS.VIOLIN_POINTS_LOCAL.shape[0], 3)),
                       np.empty((1, 2, 3)))
    for base, pos, rot in ((_W_VIOLIN + 2, vpos, vrot), (_W_BOW + 2, bpos, brot)):
        words[base] = np.float32(unit * pos[0, a0])
        words[base + 1] = np.float32(unit * pos[0, a1])
        words[base + 2] = np.float32(unit * pos[0, a2])
        words[base + 3] = np.float32(det * rot[0, a0])
        words[base + 4] = np.float32(det * rot[0, a1])
        words[base + 5] = np.float32(det * rot[0, a2])
        words[base + 6] = np.float32(rot[0, 3])
    for k in range(u.shape[0]):
        v, o = u[k], at[k]
        out[o] = (v >> 24) & 255
        out[o + 1] = (v >> 16) & 255
        out[o + 2] = (v >> 8) & 255
        out[o + 3] = v & 255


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
        if profile == "joints":
            self._vals = np.zeros((N_JOINTS, 3), ">f4")  # a frame's coordinates, big-endian float32
            self._layout_joint_bundles()
        else:
            self._layout_frame()

    def _layout_frame(self) -> None:
        """The ``frame`` profile's template (:func:`_frame_layout`), this encoder's own copy:
        :func:`_frame_profile_nb` writes each frame's words into it."""
        self._frame_template = np.frombuffer(_FRAME_TEMPLATE, np.uint8).copy()
        self._frame_preset = COORD_PRESETS.index(self.coords)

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

    def encode_checked(self, frame: int, time_s: float, joints: np.ndarray, c: list[int],
                       p: list[float]) -> list[bytes]:
        """:meth:`encode` of a frame already checked by ``_check_frame`` (codes and confidences as lists).
        The ``frame`` profile's datagrams, the props (:func:`models.instrument.props`) included, are one
        compiled pass (:func:`_frame_profile_nb`), about 4 µs a frame."""
        if self.profile == "frame":
            j = joints if joints.dtype in FLOAT_DTYPES and joints.flags.c_contiguous \
                else np.ascontiguousarray(joints, np.float64)
            if not 0 <= frame <= _INT32_MAX:
                raise OscError(f"expected a frame number in 0..{_INT32_MAX}, got {frame}")
            buf = self._frame_template
            _frame_profile_nb(j, frame, time_s, np.array(c, np.int64), np.array(p, np.float64),
                              self._frame_preset, buf)
            data = buf.tobytes()
            a, b, _ = _FRAME_ENDS
            return [data[:a], data[a:b], data[b:]]  # the joints, playing, one bundle: violin, bow
        vals = self._vals
        vals[...] = convert_coords(joints, self.coords)
        playing = self.playing(frame, time_s, c, p)
        buf = self._template.copy()
        buf[self._dst] = np.frombuffer(vals.tobytes(), dtype=np.uint8)
        buf[self._playing_at:self._playing_at + len(playing)] = np.frombuffer(playing, dtype=np.uint8)
        data = buf.tobytes()
        starts = [0] + self._ends[:-1]
        return [data[s:e] for s, e in zip(starts, self._ends, strict=True)]


@lru_cache(maxsize=8)
def _encoder(profile: str, coords: str) -> FrameEncoder:
    return FrameEncoder(profile, coords)


def datagrams_for_frame(frame: int, time_s: float, joints: np.ndarray, codes: np.ndarray,
                        confidence: np.ndarray, profile: str = "frame", coords: str = "zup") -> list[bytes]:
    """The datagrams of one frame without its events (:mod:`realtime.osc` gives their layout)."""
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


STATUS_TAGS = ",fffifsiiis"  # the status message's type tags (:mod:`realtime.osc`)


def status_datagram(fps: float, p50_ms: float, p99_ms: float, dropped: int, uptime_s: float = 0.0,
                    input_state: str = "running", bad_blocks: int = 0, osc_errors: int = 0,
                    failing: int = 0, destinations: Sequence[str] = ()) -> bytes:
    """``/syncviolin/status f f f i f s i i i s`` (:mod:`realtime.osc`): fps, latency p50 and p99 in ms,
    dropped frames, uptime s, input state, bad blocks, OSC send errors, failing destinations, then
    ``destinations`` (one compact entry each, :meth:`DestinationLink.compact`) joined by spaces — as many as
    fit in :data:`MAX_DATAGRAM` bytes, the rest as ``+N`` (how many were left out)."""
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
