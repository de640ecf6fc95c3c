"""The viewer's web server: the page, its assets, the skeleton, and the live state as Server-Sent Events.

Standard library only (``http.server`` + ``threading``). Routes:

- ``/`` — the page (``static/index.html``); ``/static/<file>`` — its script and style, nothing fetched
  from elsewhere (only the files in ``static/`` by name: a path that tries to leave it — ``..``, an encoded
  ``/`` or ``\\``, a NUL — is refused with 403, any other path 404);
- ``/skeleton.json`` — joint names and parents (``models.skeleton``), the label heads and class names
  (``models.labels``), so the page knows the bones and can name the codes;
- ``/state.json`` — the newest state once, for scripts and checks;
- ``/events`` — ``text/event-stream``: the newest state as one JSON ``data:`` line per event.

Bound beyond the loopback (:func:`exposure_warning`), the page is open to anyone who can reach the port;
the commands print that warning once. A request the server cannot answer (bytes that are not HTTP, a
browser gone mid-answer) is answered 400 or dropped, counted in ``http_errors``, never a traceback.

The engine never waits on a browser: :meth:`ViewerServer.publish` (and the engine sink
:meth:`ViewerServer.sink`) only store the newest message and bump a sequence number. Each browser has its
own thread that wakes on a new message, encodes it (once per message, shared by all browsers) and sends
it, at most :data:`MAX_RATE_HZ` times a second. Frames that arrive in between are skipped, never queued,
so a slow or vanished browser costs one blocked thread (cut off after :data:`SEND_TIMEOUT_S`), not memory.

An event's JSON::

    {"seq": 812,                      # increases with every published frame (0: none yet)
     "notes": 96,                     # frames published with onset true so far (none lost when the page
                                      # skips frames: it flashes when this grows)
     "frame": {"index": 811, "time_s": 13.52, "joints": [[x, y, z] × 75],  # metres, native frame
               "violin": {"position": [x, y, z], "quaternion": [x, y, z, w],  # the props, estimated
                          "points": [[x, y, z] × 4]},  # (models.instrument.props): scroll, nut,
               "bow": {"position": …, "quaternion": …,  # bridge, endpin
                       "points": [[x, y, z] × 2]},  # frog, tip
               "codes": [bow, string, finger, position], "confidence": [c × 4], "onset": false,
               "pitch_hz": 440.2, "pitch_confidence": 0.93,  # heard f0 (0: unvoiced; null: none heard)
               "latency_ms": 3.1} | null,
     "status": {"fps": 60.0, "p50_ms": 3.0, "p99_ms": 6.2, "dropped": 0, "uptime_s": 12.0,
                "input": "running", "bad_blocks": 0, "osc_errors": 0, "failing": 0,
                "destinations": "127.0.0.1:9000=0"} | null,
     "bad_datagrams": 0}              # OSC datagrams rejected by `syncviolin view` (null in the engine)
"""

from __future__ import annotations

import errno
import ipaddress
import json
import math
import mimetypes
import socket
import threading
import time
import urllib.parse
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from models import instrument as INS
from models import labels as L
from models import skeleton as S

from ..errors import EngineError

STATIC = Path(__file__).resolve().parent / "static"
ASSETS = frozenset(p.name for p in STATIC.iterdir() if p.is_file())  # what /static/ serves, by name
MAX_RATE_HZ = 30.0  # most events per second to one browser
KEEPALIVE_S = 10.0  # an SSE comment line when nothing new arrives for this long
SEND_TIMEOUT_S = 5.0  # a browser that takes no bytes for this long is cut off
JOINT_DECIMALS = 4  # 0.1 mm: joints are rounded on the wire to keep events small (~6 KB)


def skeleton_info(hint: str = "") -> dict[str, Any]:
    """What the page needs to draw and label: joint names and parents (-1: root), heads and classes.

    ``hint``: the line the page shows under "waiting for stream" (where the frames should come from).
    """
    return {"skeleton": S.SKELETON_ID, "names": list(S.NAMES), "parents": [int(p) for p in S.PARENTS],
            "heads": list(L.HEADS), "classes": {h: list(c) for h, c in L.CLASSES.items()}, "hint": hint}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        if o.dtype.kind == "f":
            a = np.round(o.astype(np.float64), JOINT_DECIMALS)
            if not np.isfinite(a).all():  # JSON has no NaN: a missing coordinate is null
                out = a.astype(object)
                out[~np.isfinite(a)] = None
                return out.tolist()
            return a.tolist()
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"expected JSON-able values (numbers, lists, numpy arrays), got {type(o).__name__}")


def with_props(frame: Any) -> Any:
    """A published frame with the violin and the bow added, when it has joints and no props yet
    (:func:`models.instrument.props`, the estimate every output shares: the page draws them, it estimates
    nothing). Anything else comes back as it is."""
    if not isinstance(frame, dict) or "violin" in frame or frame.get("joints") is None:
        return frame
    j = np.asarray(frame["joints"], dtype=np.float64)
    if j.shape != (S.N_JOINTS, 3) or not np.isfinite(j).all():
        return frame
    p = INS.props(j)
    return {**frame,
            "violin": {"position": p.violin_position[0], "quaternion": p.violin_rotation[0],
                       "points": p.violin[0]},
            "bow": {"position": p.bow_position[0], "quaternion": p.bow_rotation[0], "points": p.bow[0]}}


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def exposure_warning(host: str, port: int, what: str = "the viewer") -> str | None:
    """One line to print when ``host`` is beyond the loopback (127.0.0.0/8, ::1, localhost), else None."""
    h = host.strip("[]")
    try:
        local = h == "localhost" or ipaddress.ip_address(h).is_loopback
    except ValueError:
        local = False
    if local:
        return None
    shown = f"[{h}]" if ":" in h else (h or "0.0.0.0")
    return (f"syncviolin: warning: {what} is served on {shown}:{port}, beyond this machine's loopback: "
            "anyone who can reach the port sees the stream (no password); use 127.0.0.1 to keep it local")


class _Http(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    allow_reuse_address = True
    viewer: ViewerServer

    def handle_error(self, request, client_address) -> None:
        """A request that failed (the browser went away, …): counted, never a traceback."""
        self.viewer.http_errors += 1


class _Http6(_Http):
    address_family = socket.AF_INET6


class ViewerServer:
    """Serve the viewer page on ``host:port`` (port 0: a free one) and push the newest state to browsers.

    Use: ``start()``; then ``publish(msg)`` / ``sink(frame)`` from the engine and ``set_status(...)``
    about once a second; ``close()`` at the end (also a context manager). ``hint``: the line the page
    shows while waiting for frames (e.g. where it listens for them).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, hint: str = "") -> None:
        if not 0 <= int(port) <= 65535:
            raise EngineError(f"expected an HTTP port 0–65535 for the viewer, got {port}")
        self.host, self.port = host, int(port)
        self.hint = hint  # shown under "waiting for stream"; "" → the page's own line
        self._cond = threading.Condition()
        self._seq = 0
        self._notes = 0  # published frames with an onset
        self._frame: dict | None = None
        self._status: dict | None = None
        self._version = 0  # bumped by frames and status alike
        self._encoded: tuple[int, bytes] = (-1, b"")
        self._closing = threading.Event()
        self._httpd: _Http | None = None
        self._thread: threading.Thread | None = None
        self.clients = 0  # browsers connected to /events now
        self.send_errors = 0  # events that could not be sent (the browser went away)
        self.http_errors = 0  # requests that failed while being answered
        self._bad: int | None = None  # bad OSC datagrams (syncviolin view); None in the engine

    # ------------------------------------------------------------ life
    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8765/`` (the real port once started)."""
        host = self.host if self.host not in ("", "0.0.0.0", "::") else "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def start(self) -> None:
        """Bind and serve in a background thread. EngineError when the port is taken or the host is bad."""
        if self._httpd is not None:
            return
        try:
            httpd = (_Http6 if ":" in self.host else _Http)((self.host, self.port), _Handler)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise EngineError(f"port {self.port} is in use; pick another with --http HOST:PORT") from e
            if e.errno in (errno.EACCES, errno.EPERM):
                raise EngineError(f"no permission to listen on port {self.port}; pick one above 1023 "
                                  "with --http HOST:PORT") from e
            raise EngineError(f"cannot listen on {self.host}:{self.port} for the viewer ({e.strerror or e}); "
                              "expected a local address such as 127.0.0.1:8765") from e
        httpd.viewer = self
        self._httpd = httpd
        self.port = httpd.server_address[1]
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="syncviolin-viewer", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving; connected browsers see the stream end (and show "waiting")."""
        self._closing.set()
        with self._cond:
            self._cond.notify_all()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> ViewerServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ state in (engine side; never blocks)
    def publish(self, msg: dict) -> None:
        """Store ``msg`` (one frame, JSON-able; numpy arrays allowed) as the newest state.

        Keys the page reads: ``index`` (int), ``time_s`` (media time, s), ``joints`` (75 × 3, metres,
        native frame), ``codes`` (4 ints, DESIGN.md §4), ``confidence`` (4 floats 0…1), ``onset`` (bool),
        ``pitch_hz`` (the heard f0, 0: unvoiced) and ``pitch_confidence`` (0…1) (optional: none shown),
        ``latency_ms`` (optional). The dict is kept, not copied: do not change it afterwards.
        """
        with self._cond:
            self._seq += 1
            self._notes += bool(msg.get("onset")) if isinstance(msg, dict) else 0
            self._frame = msg
            self._version += 1
            self._cond.notify_all()

    def sink(self, frame) -> None:
        """An engine sink: a :class:`realtime.engine.Frame` → :meth:`publish` (arrays copied, not encoded)."""
        self.publish({
            "index": int(frame.index), "time_s": float(frame.time_s),
            "joints": np.array(frame.joints, dtype=np.float32),  # (75, 3) m, a copy
            "codes": [int(c) for c in frame.codes], "confidence": [float(c) for c in frame.confidence],
            "onset": bool(frame.onset),
            "pitch_hz": _finite(frame.pitch_hz), "pitch_confidence": _finite(frame.pitch_confidence),
            "latency_ms": 1000.0 * (time.perf_counter() - float(frame.t_handover)),
        })

    def set_pitch(self, index: int, f0_hz: float, confidence: float) -> bool:
        """The heard pitch of frame ``index`` (``/syncviolin/pitch``, which comes after the frame's other
        messages): put into the newest frame if it is that frame (a new dict; the frame count and the notes
        stay). Returns whether it was."""
        with self._cond:
            frame = self._frame
            if not isinstance(frame, dict) or frame.get("index") != int(index):
                return False
            self._frame = {**frame, "pitch_hz": _finite(f0_hz), "pitch_confidence": _finite(confidence)}
            self._version += 1
            self._cond.notify_all()
        return True

    def set_status(self, fps: float, p50_ms: float, p99_ms: float, dropped: int, *, uptime_s: float = 0.0,
                   input_state: str = "running", bad_blocks: int = 0, osc_errors: int = 0, failing: int = 0,
                   destinations: str = "") -> None:
        """The engine's status as sent (frames/s, end-to-end latency p50/p99 in ms, dropped frames, uptime in
        s, the input's state, bad blocks, OSC send errors, failing destinations and the destinations' compact
        text: ``/syncviolin/status`` in :mod:`realtime.osc`)."""
        status = {"fps": _finite(fps), "p50_ms": _finite(p50_ms), "p99_ms": _finite(p99_ms),
                  "dropped": int(dropped), "uptime_s": _finite(uptime_s), "input": str(input_state),
                  "bad_blocks": int(bad_blocks), "osc_errors": int(osc_errors), "failing": int(failing),
                  "destinations": str(destinations)}
        with self._cond:
            self._status = status
            self._version += 1
            self._cond.notify_all()

    def set_bad_datagrams(self, n: int) -> None:
        """The count of OSC datagrams the viewer's listener rejected (``bad_datagrams`` in the state)."""
        with self._cond:
            self._bad = int(n)
            self._version += 1
            self._cond.notify_all()

    # ------------------------------------------------------------ state out (browser side)
    def encoded(self) -> tuple[int, bytes]:
        """(version, JSON bytes) of the newest state; encoded once per version."""
        with self._cond:
            version, frame, status = self._version, self._frame, self._status
            seq, notes, bad = self._seq, self._notes, self._bad
            if self._encoded[0] == version:
                return self._encoded
        frame = with_props(frame)  # here, in a browser's thread: the engine's publish stays a store
        try:
            data = json.dumps({"seq": seq, "notes": notes, "frame": frame, "status": status,
                               "bad_datagrams": bad},
                              default=_json_default, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as e:  # a message that is not JSON-able: say so on the page
            data = json.dumps({"seq": seq, "notes": notes, "frame": None, "status": status,
                               "bad_datagrams": bad,
                               "error": f"the published frame is not JSON-able: {e}"}).encode()
        with self._cond:
            if version > self._encoded[0]:
                self._encoded = (version, data)
        return version, data

    def wait_newer(self, version: int, timeout: float) -> int:
        """Block (a browser's thread) until the state is newer than ``version``, closing, or ``timeout``."""
        with self._cond:
            if self._version <= version and not self._closing.is_set():
                self._cond.wait(timeout)
            return self._version

    def count_client(self, delta: int, error: bool = False) -> None:
        with self._cond:
            self.clients += delta
            self.send_errors += int(error)

    @property
    def closing(self) -> bool:
        return self._closing.is_set()


def _escapes(name: str) -> bool:
    """Whether a decoded request path tries to step out of a folder (a ``..`` part, a ``\\``, a NUL)."""
    return ".." in name.split("/") or "\\" in name or "\0" in name


class _Handler(BaseHTTPRequestHandler):
    server: _Http
    protocol_version = "HTTP/1.1"
    server_version = "syncviolin-viewer"

    def log_message(self, format: str, *args) -> None:
        """Quiet: the command prints the page's address once."""

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0].split("#", 1)[0]
        if path in ("/", "/index.html"):
            self._file(STATIC / "index.html")
        elif path.startswith("/static/"):
            name = urllib.parse.unquote(path[len("/static/"):], errors="replace")
            if name in ASSETS:  # by name only: nothing outside static/ can be named
                self._file(STATIC / name)
            elif _escapes(name):
                self._send(HTTPStatus.FORBIDDEN, b"forbidden\n", "text/plain; charset=utf-8")
            else:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8")
        elif path == "/skeleton.json":
            info = skeleton_info(self.server.viewer.hint)
            self._send(HTTPStatus.OK, json.dumps(info).encode(), "application/json")
        elif path == "/state.json":
            self._send(HTTPStatus.OK, self.server.viewer.encoded()[1], "application/json")
        elif path == "/events":
            self._events()
        elif _escapes(urllib.parse.unquote(path, errors="replace")):
            self._send(HTTPStatus.FORBIDDEN, b"forbidden\n", "text/plain; charset=utf-8")
        else:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8")

    def _file(self, p: Path) -> None:
        ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        self._send(HTTPStatus.OK, p.read_bytes(), ctype)

    def _send(self, code: HTTPStatus, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _events(self) -> None:
        viewer = self.server.viewer
        self.close_connection = True
        self.connection.settimeout(SEND_TIMEOUT_S)
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.end_headers()
        period = 1.0 / MAX_RATE_HZ
        sent_version = -1
        viewer.count_client(+1)
        error = False
        try:
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            next_send = 0.0
            last_write = time.monotonic()
            while not viewer.closing:
                version = viewer.wait_newer(sent_version, KEEPALIVE_S)
                if viewer.closing:
                    break
                now = time.monotonic()
                if version > sent_version:
                    if now < next_send:  # at most MAX_RATE_HZ; whatever arrives meanwhile is merged
                        time.sleep(next_send - now)
                    t_send = time.monotonic()
                    sent_version, data = viewer.encoded()
                    self.wfile.write(b"data: " + data + b"\n\n")
                    self.wfile.flush()
                    next_send = max(next_send, t_send) + period
                    last_write = time.monotonic()
                elif now - last_write >= KEEPALIVE_S:
                    self.wfile.write(b": keep-alive\n\n")
                    self.wfile.flush()
                    last_write = now
        except OSError:  # the browser went away or stopped reading
            error = True
        finally:
            viewer.count_client(-1, error=error)  # one step: no reader sees the leave without its error
