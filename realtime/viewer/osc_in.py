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
- ``/syncviolin/status f f f i`` — fps, latency p50 ms, latency p99 ms, dropped frames.

Other addresses and malformed messages are counted (``ignored``, ``malformed``), never raised.
Joints arrive in the sender's ``--coords`` preset and are turned back into the native frame
(:func:`to_native`, the inverse of ``models.skeleton.convert_coords``).
"""

from __future__ import annotations

import errno
import math
import threading
from typing import Any

import numpy as np

from models.labels import HEADS
from models.skeleton import COORD_PRESETS, INDEX, N_JOINTS, native_coords

from ..errors import EngineError
from ..osc import ADDR_EVENT, ADDR_JOINT, ADDR_JOINTS, ADDR_PITCH, ADDR_PLAYING, ADDR_STATUS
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
    a background thread (EngineError when the port is taken); ``close()`` stops.
    """

    def __init__(self, viewer: ViewerServer, host: str = "127.0.0.1", port: int = 9000,
                 coords: str = "zup") -> None:
        if coords not in COORD_PRESETS:
            raise EngineError(f"unknown coordinate preset {coords!r}; expected one of {COORD_PRESETS}")
        if not 0 <= int(port) <= 65535:
            raise EngineError(f"expected a UDP port 0–65535 to listen on, got {port}")
        self.viewer, self.host, self.port, self.coords = viewer, host, int(port), coords
        self._server: Any = None  # pythonosc's BlockingOSCUDPServer, imported when started
        self._thread: threading.Thread | None = None
        self._pending: dict | None = None  # a joints message waiting for its playing message
        self._last_joints: np.ndarray | None = None
        self._per_joint = np.full((N_JOINTS, 3), np.nan)  # the joints profile, filled joint by joint
        self._onset = False
        self._pitch: dict = {"pitch_hz": None, "pitch_confidence": None}  # the last heard
        self.received = 0
        self.published = 0
        self.ignored = 0
        self.malformed = 0
        self.last_error = ""

    def start(self) -> None:
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import BlockingOSCUDPServer

        if self._server is not None:
            return
        d = Dispatcher()
        d.set_default_handler(self._handle)
        try:
            self._server = BlockingOSCUDPServer((self.host, self.port), d)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise EngineError(f"UDP port {self.port} is in use; "
                                  "pick another with --listen HOST:PORT") from e
            raise EngineError(f"cannot listen for OSC on {self.host}:{self.port} ({e.strerror or e}); "
                              "expected a local address such as 127.0.0.1:9000") from e
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="syncviolin-view-osc", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> OscListener:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ messages
    def _handle(self, address: str, *args) -> None:
        self.received += 1
        try:
            if address == ADDR_JOINTS:
                self._joints(args)
            elif address == ADDR_PLAYING:
                self._playing(args)
            elif address == ADDR_PITCH:
                self._pitch_msg(args)
            elif address.startswith(ADDR_JOINT):
                self._joint(address[len(ADDR_JOINT):], args)
            elif address == ADDR_STATUS:
                fps, p50, p99, dropped = args
                self.viewer.set_status(float(fps), float(p50), float(p99), int(dropped))
            elif address == ADDR_NOTE:
                self._onset = True
            elif address.startswith(ADDR_EVENT):
                pass  # bow and string changes are in the playing message too
            else:
                self.ignored += 1
        except (TypeError, ValueError, IndexError) as e:  # wrong count or type of arguments
            self.malformed += 1
            self.last_error = f"{address}: {type(e).__name__}: {e}"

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
        playing = {"codes": [int(c) for c in args[2:2 + n]],
                   "confidence": [float(c) if math.isfinite(float(c)) else 0.0 for c in args[2 + n:]]}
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
        index, f0, conf = int(args[0]), float(args[2]), float(args[3])
        self._pitch = {"pitch_hz": f0 if math.isfinite(f0) else None,
                       "pitch_confidence": conf if math.isfinite(conf) else None}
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
