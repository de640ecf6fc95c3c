"""The viewer's OSC input: the engine's datagrams (DESIGN.md §9) back into frames for :class:`ViewerServer`.

Understood (python-osc's UDP server, bundles included; handled one datagram at a time, in order):

- profile ``frame``: ``/syncviolin/joints i f f×225`` (frame, media time, joints) then
  ``/syncviolin/playing i f i i i i f f f f`` (frame, time, 4 codes, 4 confidences) — published together
  when the playing message of the same frame arrives (a joints message whose playing message never comes
  is published when the next joints message arrives);
- profile ``joints``: ``/syncviolin/joint/<name> f f f`` per joint, then ``/syncviolin/playing`` —
  published with the playing message;
- ``/syncviolin/pitch i f f f`` (frame, time, heard f0 Hz — 0 when unvoiced —, confidence), sent after
  the frame's other data: put into the published frame of that number (``pitch_hz``,
  ``pitch_confidence``; :meth:`ViewerServer.set_pitch`); a frame is published with the last pitch heard
  until its own arrives (none before the first: ``null``);
- ``/syncviolin/event/note i f`` — the next published frame carries ``onset: true``;
- ``/syncviolin/status f f f i f s i i i s`` — fps, latency p50 ms, latency p99 ms, dropped frames, uptime s,
  input state, bad blocks, OSC send errors, failing destinations, destinations (:mod:`realtime.osc`).

Each datagram is read by :func:`realtime.osc.decode_datagram` and each message on the engine's addresses
checked by :func:`realtime.osc.check_message`: a datagram that does not decode, or holds a message with
other arguments (count, types, NaN, a code out of range), is counted in :attr:`OscListener.bad_datagrams`
(the first few reasons passed to ``log``; the good messages of a bundle are still used), never raised, and
the frames around it are drawn as if it had not come. Other addresses are counted (``ignored``).
Joints arrive in the sender's ``--coords`` preset and are turned back into the native frame
(:func:`to_native`, the inverse of ``models.skeleton.convert_coords``).
"""

from __future__ import annotations

import errno
import socket
import threading
from collections.abc import Callable

import numpy as np

from models.labels import HEADS
from models.skeleton import COORD_PRESETS, INDEX, N_JOINTS, native_coords

from ..errors import EngineError
from ..osc import (
    ADDR_EVENT,
    ADDR_JOINT,
    ADDR_JOINTS,
    ADDR_PITCH,
    ADDR_PLAYING,
    ADDR_STATUS,
    BadDatagrams,
    OscDecodeError,
    check_message,
    decode_datagram,
)
from ..osc import ADDR_EVENT_NOTE as ADDR_NOTE
from .server import ViewerServer


def to_native(joints: np.ndarray, preset: str) -> np.ndarray:
    """Joints (..., 3) in a coordinate preset → native metres (:func:`models.skeleton.native_coords`)."""
    j = np.asarray(joints, dtype=np.float64)
    if j.shape[-1] != 3:
        raise ValueError(f"expected (..., 3) coordinates, got shape {j.shape}")
    return native_coords(j, preset)


class OscListener:
    """Receive the engine's OSC on ``host:port`` (UDP; port 0: a free one) and publish it to ``viewer``.

    ``coords``: the preset the sender used (``--coords`` of the engine). ``start()`` binds and serves in
    a background thread (EngineError when the port is taken); ``close()`` stops. ``log``: where the first
    few bad datagrams' reasons go (one line each, then only counted).
    """

    def __init__(self, viewer: ViewerServer, host: str = "127.0.0.1", port: int = 9000,
                 coords: str = "zup", log: Callable[[str], None] | None = None) -> None:
        if coords not in COORD_PRESETS:
            raise EngineError(f"unknown coordinate preset {coords!r}; expected one of {COORD_PRESETS}")
        if not 0 <= int(port) <= 65535:
            raise EngineError(f"expected a UDP port 0–65535 to listen on, got {port}")
        self.viewer, self.host, self.port, self.coords = viewer, host, int(port), coords
        self._sock: socket.socket | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending: dict | None = None  # a joints message waiting for its playing message
        self._last_joints: np.ndarray | None = None
        self._per_joint = np.full((N_JOINTS, 3), np.nan)  # the joints profile, filled joint by joint
        self._onset = False
        self._pitch: dict = {"pitch_hz": None, "pitch_confidence": None}  # the last heard
        self.datagrams = 0
        self.received = 0  # messages of good datagrams
        self.published = 0
        self.ignored = 0
        self.bad = BadDatagrams(log, "syncviolin view")

    @property
    def bad_datagrams(self) -> int:
        """Datagrams that did not decode or held a message with wrong arguments."""
        return self.bad.count

    def start(self) -> None:
        if self._sock is not None:
            return
        try:
            family = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)[0][0]
        except (socket.gaierror, UnicodeError, OverflowError) as e:
            raise EngineError(f"cannot listen for OSC on {self.host}:{self.port} ({e}); "
                              "expected a local address such as 127.0.0.1:9000") from e
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            sock.bind((self.host, self.port))
        except OSError as e:
            sock.close()
            if e.errno == errno.EADDRINUSE:
                raise EngineError(f"UDP port {self.port} is in use; "
                                  "pick another with --listen HOST:PORT") from e
            raise EngineError(f"cannot listen for OSC on {self.host}:{self.port} ({e.strerror or e}); "
                              "expected a local address such as 127.0.0.1:9000") from e
        sock.settimeout(0.2)
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._closing.clear()
        self._thread = threading.Thread(target=self._serve, args=(sock,), name="syncviolin-view-osc",
                                        daemon=True)
        self._thread.start()

    def _serve(self, sock: socket.socket) -> None:
        while not self._closing.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:  # closed under us, or a transient error: stop when closing, else go on
                if self._closing.is_set():
                    break
                self._closing.wait(0.01)
                continue
            self.feed(data)

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> OscListener:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ messages
    def feed(self, data: bytes) -> None:
        """One datagram: its good messages handled in order; counted bad (once) if anything in it is not."""
        self.datagrams += 1
        try:
            msgs = decode_datagram(data)
        except OscDecodeError as e:
            self._bad(str(e))
            return
        reason = None
        for m in msgs:
            try:
                check_message(m)
                self._handle(m.address, *m.args)
            except OscDecodeError as e:
                reason = reason or str(e)
            except Exception as e:  # never expected after the checks; a bad datagram, not a dead thread
                reason = reason or f"{m.address!r:.80}: {type(e).__name__}: {e}"
        if reason is not None:
            self._bad(reason)

    def _bad(self, reason: str) -> None:
        self.bad.add(reason)
        self.viewer.set_bad_datagrams(self.bad.count)

    def _handle(self, address: str, *args) -> None:
        self.received += 1
        if address == ADDR_JOINTS:
            self._joints(args)
        elif address == ADDR_PLAYING:
            self._playing(args)
        elif address == ADDR_PITCH:
            self._pitch_msg(args)
        elif address.startswith(ADDR_JOINT):
            self._joint(address[len(ADDR_JOINT):], args)
        elif address == ADDR_STATUS:
            fps, p50, p99, dropped, uptime, state, bad_blocks, osc_errors, failing, destinations = args
            self.viewer.set_status(float(fps), float(p50), float(p99), int(dropped), uptime_s=float(uptime),
                                   input_state=str(state), bad_blocks=int(bad_blocks),
                                   osc_errors=int(osc_errors), failing=int(failing),
                                   destinations=str(destinations))
        elif address == ADDR_NOTE:
            self._onset = True
        elif address.startswith(ADDR_EVENT):
            pass  # bow and string changes are in the playing message too
        else:
            self.ignored += 1

    def _joints(self, args: tuple) -> None:
        if len(args) != 2 + 3 * N_JOINTS:
            raise ValueError(f"expected frame, time and {3 * N_JOINTS} floats, got {len(args)} arguments")
        if self._pending is not None:  # its playing message never came
            self._publish(self._pending, None)
        joints = to_native(np.asarray(args[2:], dtype=np.float64).reshape(N_JOINTS, 3), self.coords)
        self._pending = {"index": int(args[0]), "time_s": float(args[1]), "joints": joints.astype(np.float32)}

    def _joint(self, name: str, args: tuple) -> None:
        j = INDEX.get(name)
        if j is None:
            self.ignored += 1
            return
        x, y, z = (float(a) for a in args)
        self._per_joint[j] = to_native(np.array([x, y, z]), self.coords)

    def _playing(self, args: tuple) -> None:
        n = len(HEADS)
        if len(args) != 2 + 2 * n:
            raise ValueError(f"expected frame, time, {n} codes and {n} confidences, "
                             f"got {len(args)} arguments")
        index, time_s = int(args[0]), float(args[1])
        playing = {"codes": [int(c) for c in args[2:2 + n]], "confidence": [float(c) for c in args[2 + n:]]}
        if self._pending is not None and self._pending["index"] == index:
            frame, self._pending = self._pending, None
        elif np.isfinite(self._per_joint).all():  # the joints profile
            frame = {"index": index, "time_s": time_s, "joints": self._per_joint.astype(np.float32)}
        else:  # no joints with this frame: the labels with the last joints seen (none at first)
            frame = {"index": index, "time_s": time_s, "joints": self._last_joints}
        self._publish(frame, playing)

    def _pitch_msg(self, args: tuple) -> None:
        if len(args) != 4:
            raise ValueError(f"expected frame, time, f0 and confidence, got {len(args)} arguments")
        index, f0, conf = int(args[0]), float(args[2]), float(args[3])  # finite: check_message
        self._pitch = {"pitch_hz": f0, "pitch_confidence": conf}
        self.viewer.set_pitch(index, f0, conf)

    def _publish(self, frame: dict, playing: dict | None) -> None:
        if playing is None:
            playing = {"codes": None, "confidence": None}
        self.viewer.publish({**frame, **playing, **self._pitch, "onset": self._onset})
        self._onset = False
        self.published += 1
        if frame["joints"] is not None:
            self._last_joints = frame["joints"]


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT`` / ``PORT`` for 127.0.0.1; ``[::1]:PORT`` for IPv6) → (host, port)."""
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host, port = "", s
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise EngineError(f"expected {what} as HOST:PORT (e.g. 127.0.0.1:8765), got {text!r}")
    return host, int(port)
