"""Faults on purpose: what the fuzz tests, the overload measurement and the soak (``docs/soak.sh``) inject,
and what they watch.

- :func:`bad_datagrams`: one datagram of every class of bad OSC input the receivers must survive (random
  bytes, truncated and oversized datagrams, wrong type tags, counts and types on our addresses, NaN/inf,
  huge strings, bundles nested too deep or with bad sizes, frame numbers far from the stream);
- :class:`CpuHog`: busy processes, one or more per core, that end by themselves after a bounded time;
- :class:`FrameWatch`: a UDP receiver that notes when each frame arrived, so that lateness against the
  media clock (how far behind real time the stream is) and recovery after a fault can be measured;
- :func:`measure_overload`: a paced replay of the demo in its own process, a CPU hog in the middle,
  and what the engine did about it (``docs/overload.py`` prints it; a test runs it briefly).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models import skeleton as S

from .osc import (
    ADDR_JOINTS,
    ADDR_STATUS,
    MAX_BUNDLE_DEPTH,
    OscDecodeError,
    decode_datagram,
    encode_bundle,
    encode_message,
    status_datagram,
)

INT32_MAX = 2**31 - 1
REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "realtime" / "demo" / "demo.ogg"


# ---------------------------------------------------------------- bad OSC input
def pose(f: int) -> np.ndarray:
    """A pose that differs in every frame (so a frame recorded in another's place is seen), (75, 3)."""
    return np.random.default_rng(abs(f)).uniform(-1.0, 2.0, (S.N_JOINTS, 3)).astype(np.float32)


def raw_message(address: str, tags: str, payload: bytes) -> bytes:
    """A message written byte by byte (any type tags, any payload), for what the encoder refuses."""
    pad = lambda b: b + b"\0" * (4 - len(b) % 4)  # noqa: E731
    return pad(address.encode()) + pad(tags.encode()) + payload


def joints_message(f: int, xyz=None, time_s: float = 0.5) -> bytes:
    """``/syncviolin/joints`` of frame ``f`` written by hand (``xyz``: (75, 3), default :func:`pose`)."""
    xyz = pose(f) if xyz is None else xyz
    return raw_message(ADDR_JOINTS, ",if" + "f" * 225, struct.pack(">if225f", f, time_s, *np.ravel(xyz)))


def nested(msg: bytes, depth: int) -> bytes:
    """``msg`` inside ``depth`` bundles."""
    for _ in range(depth):
        msg = b"#bundle\0" + struct.pack(">Q", 1) + struct.pack(">i", len(msg)) + msg
    return msg


def bad_datagrams(rng: np.random.Generator, far: bool = True) -> list[tuple[str, bytes]]:
    """One of every class of bad datagram (name, bytes); ``far``: with frame numbers far from the stream."""
    j = joints_message(3)
    nan_xyz = pose(3).copy()
    nan_xyz[7, 1] = np.nan
    inf_xyz = pose(3).copy()
    inf_xyz[0, 0] = np.inf
    rnd = lambda n: rng.integers(0, 256, n, dtype=np.uint8).tobytes()  # noqa: E731
    out = [
        ("empty", b""),
        ("random bytes", b"\x01" + rnd(int(rng.integers(1, 1500)))),
        ("random bytes, not OSC", b"\xff" + rnd(63)),
        ("random after our address", raw_message(ADDR_JOINTS, "", b"")[:20] + rnd(900)),
        ("truncated joints", j[:int(rng.integers(1, len(j)))]),
        ("truncated in the address", j[:5]),
        ("oversized joints (bytes left over)", j + rnd(8)),
        ("oversized: 60000 bytes on our address", raw_message(ADDR_JOINTS, ",if", b"\0" * 8) + rnd(60000)),
        ("the string first argument (the old crash)", encode_message(ADDR_JOINTS, ["x", 1.0, *[0.0] * 225])),
        ("joints, too few arguments", encode_message(ADDR_JOINTS, [1, 2.0])),
        ("joints, one float too many", encode_message(ADDR_JOINTS, [1, 2.0] + [0.0] * 226)),
        ("joints as doubles", raw_message(ADDR_JOINTS, ",id" + "d" * 225, struct.pack(">id225d", 1, 0.5,
                                                                                       *np.ravel(pose(1))))),
        ("joints with a NaN", joints_message(3, nan_xyz)),
        ("joints with an infinity", joints_message(3, inf_xyz)),
        ("joints with an infinite time", joints_message(3, time_s=math.inf)),
        ("joints of a negative frame", joints_message(-5)),
        ("playing, wrong count", encode_message("/syncviolin/playing", [1, 0.5, 0, 1, 2, 3, 0.5, 0.5, 0.5])),
        ("playing, code out of range", encode_message("/syncviolin/playing",
                                                      [1, 0.5, 0, 9, 2, 3, 0.5, 0.5, 0.5, 0.5])),
        ("playing, a NaN confidence", encode_message("/syncviolin/playing",
                                                     [1, 0.5, 0, 1, 2, 3, math.nan, 0.5, 0.5, 0.5])),
        ("pitch, NaN f0", raw_message("/syncviolin/pitch", ",ifff", struct.pack(">ifff", 1, 0.5, math.nan,
                                                                               0.5))),
        ("pitch, two arguments", encode_message("/syncviolin/pitch", [5, 0.25])),
        ("status as strings", encode_message("/syncviolin/status", ["60", "1", "2", "0"])),
        ("status of four arguments (before uptime, input and errors)",
         encode_message("/syncviolin/status", [60.0, 1.0, 2.0, 0])),
        ("status, negative bad blocks", encode_message("/syncviolin/status",
                                                       [60.0, 1.0, 2.0, 0, 5.0, "running", -1, 0, 0, ""])),
        ("status, NaN uptime", encode_message("/syncviolin/status",
                                              [60.0, 1.0, 2.0, 0, math.nan, "running", 0, 0, 0, ""])),
        ("status, terminal escapes as the input state", encode_message(
            "/syncviolin/status", [60.0, 1.0, 2.0, 0, 5.0, "\x1b[2Jrunning", 0, 0, 0, ""])),
        ("violin, too few arguments", encode_message("/syncviolin/violin", [1, 0.5, 0.0, 0.0, 1.0])),
        ("violin, a NaN position", encode_message("/syncviolin/violin",
                                                  [1, 0.5, math.nan, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])),
        ("bow, not a unit quaternion", encode_message("/syncviolin/bow",
                                                      [1, 0.5, 0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 2.0])),
        ("bow, the frame as a float", encode_message("/syncviolin/bow",
                                                     [1.0, 0.5, 0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0])),
        ("event, unknown value", encode_message("/syncviolin/event/bow", [1, 0.5, "sideways"])),
        ("event, huge string", raw_message("/syncviolin/event/bow", ",ifs",
                                           struct.pack(">if", 1, 0.5) + b"u" * 60001 + b"\0\0\0")),
        ("huge address, no NUL", b"/" + b"a" * 65000),
        ("unknown type tag", raw_message("/syncviolin/joint/pelvis", ",fxf", bytes(12))),
        ("terminal escapes in an address", encode_message("/syncviolin/joint/\x1b[2J\x1b]0;x\x07", [1])),
        ("terminal escapes in an event", encode_message("/syncviolin/event/string", [1, 0.5, "\x1b[31mE"])),
        ("type tags without a comma", raw_message("/syncviolin/pitch", "ifff", bytes(16))),
        ("string not NUL-terminated", b"/syncviolin/event/bow\0\0\0,ifs\0\0\0\0" + bytes(8) + b"upup"),
        ("blob of a negative size", raw_message("/x", ",b", struct.pack(">i", -8))),
        ("blob larger than the datagram", raw_message("/x", ",b", struct.pack(">i", 4000) + bytes(8))),
        ("unbalanced array", raw_message("/x", ",[i", bytes(4))),
        ("bundle, truncated time tag", b"#bundle\0\0\0\0"),
        ("bundle, element size negative", b"#bundle\0" + bytes(8) + struct.pack(">i", -4) + j),
        ("bundle, element size too large", b"#bundle\0" + bytes(8) + struct.pack(">i", len(j) + 400) + j),
        ("bundle, element size zero", b"#bundle\0" + bytes(8) + struct.pack(">i", 0) + j),
        ("bundle, element size not a multiple of 4", b"#bundle\0" + bytes(8) + struct.pack(">i", 7) + j),
        ("bundle, size field cut", b"#bundle\0" + bytes(8) + b"\0\0"),
        ("bundle, element not OSC", b"#bundle\0" + bytes(8) + struct.pack(">i", 8) + b"garbage!"),
        ("bundles nested too deep", nested(encode_message("/syncviolin/event/note", [1, 0.5]),
                                           MAX_BUNDLE_DEPTH + 1)),
        ("bundles nested 2000 deep", nested(b"/x\0\0", 2000)),
        ("bundle, a bad message beside a good one", encode_bundle([
            status_datagram(60.0, 1.0, 2.0, 0, 5.0, "running", 0, 1, 1, ["127.0.0.1:9000=1!ECONNREFUSED:3"]),
            encode_message(ADDR_JOINTS, ["x"])])),
    ]
    if far:
        out += [("joints of frame 2147483647", joints_message(INT32_MAX)),
                ("playing of frame 2147483647",
                 encode_message("/syncviolin/playing", [INT32_MAX, 0.5, 0, 1, 2, 3, 0.5, 0.5, 0.5, 0.5])),
                ("joints of a far frame", joints_message(int(rng.integers(10**6, INT32_MAX))))]
    return out


# ---------------------------------------------------------------- load
_HOG = "import sys, time\nt = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < t:\n    pass\n"


class CpuHog:
    """``per_core`` busy processes for every CPU this process may use, each ending by itself after
    ``seconds`` (bounded even when the caller dies first). ``start()``, then ``wait()`` or ``stop()``; also
    a context manager. ``t_start``/``t_end``: ``time.monotonic()`` when the first one was started and when
    the last one ended."""

    def __init__(self, seconds: float, per_core: int = 1) -> None:
        if not seconds > 0 or per_core < 1:
            raise ValueError(f"expected a positive time and at least one process per core, got {seconds} s, "
                             f"{per_core}")
        self.seconds, self.per_core = float(seconds), int(per_core)
        self.processes = self.per_core * len(os.sched_getaffinity(0))
        self._procs: list[subprocess.Popen] = []
        self.t_start = self.t_end = math.nan

    def start(self) -> CpuHog:
        self.t_start = time.monotonic()
        self._procs = [subprocess.Popen([sys.executable, "-c", _HOG, str(self.seconds)])
                       for _ in range(self.processes)]
        return self

    def wait(self) -> float:
        for p in self._procs:
            p.wait()
        self.t_end = time.monotonic()
        return self.t_end

    def stop(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                p.kill()
        self.wait()

    def __enter__(self) -> CpuHog:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def rss_kb(pid: int) -> int | None:
    """Resident memory of process ``pid`` in KiB (``VmRSS``), None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


# ---------------------------------------------------------------- watching a stream
@dataclass
class FrameWatch:
    """A UDP receiver on ``127.0.0.1`` (``port`` 0: a free one) that notes, per ``/syncviolin/joints``,
    ``(arrival time.monotonic(), frame, media time)``, and per ``/syncviolin/status`` its arrival and
    arguments. :meth:`away` closes the port (a destination that refuses: ICMP port unreachable) and
    :meth:`back` opens it again; datagrams it cannot decode are counted in ``bad``."""

    port: int = 0
    rows: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    bad: int = 0

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._open()
        self._thread = threading.Thread(target=self._run, name="syncviolin-framewatch", daemon=True)
        self._thread.start()

    def _open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", self.port))
        s.settimeout(0.05)
        self.port = s.getsockname()[1]
        with self._lock:
            self._sock = s

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                s = self._sock
            if s is None:
                self._stop.wait(0.05)
                continue
            try:
                data = s.recv(65536)
            except (TimeoutError, OSError):
                continue
            t = time.monotonic()
            try:
                messages = decode_datagram(data)
            except OscDecodeError:
                self.bad += 1
                continue
            for m in messages:
                if m.address == ADDR_JOINTS:
                    self.rows.append((t, int(m.args[0]), float(m.args[1])))
                elif m.address == ADDR_STATUS:
                    self.statuses.append((t, tuple(m.args)))

    def away(self) -> None:
        with self._lock:
            s, self._sock = self._sock, None
        if s is not None:
            s.close()

    def back(self) -> None:
        if self._sock is None:
            self._open()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.away()

    def table(self) -> np.ndarray:
        """(n, 3) arrival, frame, media time of every joints message so far."""
        return np.array(self.rows, dtype=np.float64).reshape(-1, 3)


def lateness(table: np.ndarray, baseline_frames: int = 120) -> np.ndarray:
    """How far behind real time each frame arrived, s: (arrival − media time), less its median over the
    first ``baseline_frames`` frames (the stream's start and the engine's usual latency)."""
    offset = table[:, 0] - table[:, 2]
    return offset - np.median(offset[:baseline_frames])


def back_to_real_time(t: np.ndarray, late: np.ndarray, t_fault_end: float, tol_s: float = 0.05,
                      horizon_s: float = 3.0) -> float | None:
    """Seconds after ``t_fault_end`` until every frame that arrives (within ``horizon_s``) is less than
    ``tol_s`` late: 0 when none is late after the fault; None when frames are still late at the horizon or
    none arrived."""
    sel = (t >= t_fault_end) & (t < t_fault_end + horizon_s)
    if not sel.any():
        return None
    ts, ls = t[sel], late[sel]
    bad = np.flatnonzero(ls >= tol_s)
    if not bad.size:
        return 0.0
    if bad[-1] == len(ts) - 1:
        return None
    return float(ts[bad[-1] + 1] - t_fault_end)


def window_figures(t: np.ndarray, late: np.ndarray, a: float, b: float) -> dict:
    """Frames that arrived in [a, b) and their lateness (ms: p50, p99, max)."""
    s = (t >= a) & (t < b)
    if not s.any():
        return {"frames": 0}
    ms = 1e3 * late[s]
    return {"frames": int(s.sum()), "late_ms_p50": round(float(np.median(ms)), 2),
            "late_ms_p99": round(float(np.percentile(ms, 99)), 2), "late_ms_max": round(float(ms.max()), 2)}


# ---------------------------------------------------------------- overload
def measure_overload(model: str | Path | None = None, *, before_s: float = 5.0, hog_s: float = 5.0,
                     after_s: float = 5.0, per_core: int = 16, tol_s: float = 0.05,
                     audio: str | Path = DEMO, log=None) -> dict:
    """A paced ``syncviolin replay --loop`` of ``audio`` in its own process to a :class:`FrameWatch`;
    after ``before_s`` a :class:`CpuHog` of ``per_core`` processes per core for ``hog_s``; then
    ``after_s`` more, and SIGTERM. Returns the engine's stats (frames, sent, dropped, caught up, source
    overflows, latency), the lateness before, during, 0–1 s after and later, the recovery time
    (:func:`back_to_real_time`), the engine's resident memory (MiB: before the hog, its peak, at the end),
    and whether every frame sent arrived with frame numbers that jump only by the frames dropped."""
    import tempfile

    say = log or (lambda m: None)
    watch = FrameWatch()
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        cmd = [sys.executable, "-m", "realtime", "replay", str(audio), "--loop", "--quiet",
               "--osc", f"127.0.0.1:{watch.port}", "--json-stats", str(stats_path)]
        if model is not None:
            cmd += ["--model", str(model)]
        engine = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
        rss: list[tuple[float, int]] = []
        sampling = threading.Event()

        def sample() -> None:
            while not sampling.wait(0.2):
                kb = rss_kb(engine.pid)
                if kb is not None:
                    rss.append((time.monotonic(), kb))

        sampler = threading.Thread(target=sample, daemon=True)
        try:
            t_end = time.monotonic() + 60
            while not watch.rows and engine.poll() is None and time.monotonic() < t_end:
                time.sleep(0.02)
            if not watch.rows:
                err = engine.stderr.read() if engine.poll() is not None and engine.stderr else ""
                raise RuntimeError(f"the engine sent no frame within 60 s{': ' + err if err else ''}")
            sampler.start()
            say(f"streaming; hog of {per_core} busy process(es) per core in {before_s:g} s, for {hog_s:g} s")
            time.sleep(before_s)
            hog = CpuHog(hog_s, per_core).start()
            hog.wait()
            say(f"hog ended; {after_s:g} s more")
            time.sleep(after_s)
            engine.send_signal(signal.SIGTERM)
            rc = engine.wait(60)
            err = engine.stderr.read() if engine.stderr else ""
        finally:
            sampling.set()
            if engine.poll() is None:
                engine.kill()
                engine.wait()
            watch.close()
        if rc != 0:
            raise RuntimeError(f"the engine exited with {rc}: {err[-2000:]}")
        st = json.loads(stats_path.read_text())
    table = watch.table()
    t, late = table[:, 0], lateness(table)
    frames = table[:, 1].astype(np.int64)
    jumps = np.diff(frames) - 1
    r = np.array(rss, dtype=np.float64).reshape(-1, 2)
    before = r[r[:, 0] < hog.t_start, 1]
    mib = lambda kb: round(float(kb) / 1024, 1)  # noqa: E731
    return {
        "hog": {"processes": hog.processes, "per_core": per_core,
                "seconds": round(hog.t_end - hog.t_start, 2)},
        "engine": {k: st[k] for k in ("frames", "sent", "dropped", "caught_up", "source_overflows",
                                      "chunk_errors", "sink_errors")} | {"latency_ms": st["latency_ms"]},
        "received": int(len(frames)),
        "every_frame_arrived": bool(len(frames) == st["sent"]),
        "frame_numbers_jump_by_the_dropped": bool(np.all(jumps >= 0) and int(jumps.sum()) <= st["dropped"]),
        "late": {"before": window_figures(t, late, t[0] + 2.0, hog.t_start),
                 "during": window_figures(t, late, hog.t_start, hog.t_end),
                 "first_second_after": window_figures(t, late, hog.t_end, hog.t_end + 1.0),
                 "later": window_figures(t, late, hog.t_end + 1.0, math.inf)},
        "back_to_real_time_s": back_to_real_time(t, late, hog.t_end, tol_s),
        "tolerance_ms": tol_s * 1e3,
        "rss_mib": {"before": mib(np.median(before[-5:])) if before.size else None,
                    "peak": mib(r[:, 1].max()) if r.size else None,
                    "end": mib(r[-1, 1]) if r.size else None},
    }
