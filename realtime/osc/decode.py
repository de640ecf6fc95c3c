"""OSC input (what ``syncviolin listen`` and ``syncviolin view`` receive): :func:`decode_datagram` (one
datagram read strictly), :func:`check_message` (a message on one of the engine's addresses against its type
tags and values), :class:`BadDatagrams` (what either rejects, counted, the first few reasons logged)."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any, NamedTuple

from models.labels import CLASSES, HEADS
from models.skeleton import N_JOINTS

from .encode import (
    _BUNDLE_HEAD,
    _N_CODES,
    ADDR_BOW,
    ADDR_EVENT_BOW,
    ADDR_EVENT_NOTE,
    ADDR_EVENT_STRING,
    ADDR_JOINT,
    ADDR_JOINTS,
    ADDR_PITCH,
    ADDR_PLAYING,
    ADDR_STATUS,
    ADDR_VIOLIN,
)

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
    """Check a message on one of the engine's addresses (:mod:`realtime.osc`) against what it must carry.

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
