"""OSC destinations: ``HOST:PORT/PROFILE`` (:class:`Destination`), each one's socket and books
(:class:`DestinationLink`: send errors counted by kind, failing or not), :class:`OscOutput` (every frame to
every destination, in its profile) and :class:`OscSink` (the engine's frames → an output)."""

from __future__ import annotations

import errno
import ipaddress
import math
import socket
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from models import humanoid as HU
from models import instrument as INS

from .encode import (
    ALL_PROFILES,
    MAX_DATAGRAM,
    PROFILES,
    VMC_PORT,
    FrameEncoder,
    OscError,
    _check_frame,
    event_datagrams,
    note_datagram,
    pitch_datagram,
    status_datagram,
)
from .vmc import VmcEncoder

RESOLVE_PERIOD_S = 10.0  # s, how often hostname destinations are resolved again (and failed connects retried)
FAILING_S = 2.0  # s, a destination with a send error this recently is failing; this long without one: healthy


def getaddrinfo(host: str, port: int) -> list:
    """The resolver the destinations use (``socket.getaddrinfo`` for UDP; a test may replace it: here, in
    ``realtime.osc.destinations``, where :meth:`Destination.resolve` looks it up)."""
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
    (:func:`models.humanoid.bone_locals`) and its props (:func:`models.instrument.props`) estimated once
    when a destination is vmc, never otherwise (both kernels are run once here, so their compiling or cache
    loading never lands on the first frame); the frame profile estimates the props inside its compiled
    encoder (:func:`realtime.osc.encode._frame_profile_nb`, compiled at import). vmc destinations get only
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
            self.vmc.warm_up()  # the kernels compiled or loaded now, not on the first frame …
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
                assert self.vmc is not None
                datagrams = self.vmc.encode(time_s, HU.bone_locals(joints), INS.props(joints))  # once a frame
            else:
                datagrams = self.encoders[profile].encode_checked(frame, time_s, joints, c, p) + extra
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
