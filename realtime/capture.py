"""``syncviolin listen``: receive the engine's ``frame`` profile over OSC and keep what arrived.

A receiver like any other (a UDP socket; :func:`realtime.osc.decode_datagram` reads each datagram
strictly): it checks the stream end to end and records exactly what was streamed into a dataset-layout
``.npz`` that ``python -m offline_train.preview`` draws — ``joints`` (T, 75, 3)
native metres (converted back from ``--coords``), ``labels`` (T, 4) from
``/syncviolin/playing``, ``pitch_hz`` and ``pitch_confidence`` (T,) float32
from ``/syncviolin/pitch`` (the heard f0, 0 when unvoiced, and the tracker's
confidence, as the ``infer`` npz has them), ``frame``/``time`` as received,
``received`` (T,) bool (False where a frame's joints were missing and the
previous frame's are repeated; labels and pitch likewise repeat the last
received, and are the none codes and 0 Hz / 0 before the first), and,
with ``--audio FILE``, the file's audio and log-mel for the preview's sound
strip. It stops after ``--idle`` seconds without datagrams once the stream has
begun, after ``--wait`` seconds if nothing ever arrives (an error), on
Ctrl-C or SIGTERM.

The props of the frame profile (``/syncviolin/violin``, ``/syncviolin/bow``) are checked and counted like
every message of ours, not recorded: the recorded joints give them back (``models.instrument.props``).

Bad input never stops it: a datagram that does not decode, or a message on one of the engine's addresses
with other arguments (:func:`realtime.osc.check_message`), is counted (``bad_datagrams``) and its reason
logged for the first few; the good messages of a bundle are kept. Frame numbers are grouped into runs
(numbers at most ``max_gap`` apart); the stream is the run with the most messages, and a message in
another run (a frame number far from the stream's, e.g. 2 147 483 647) is counted bad and not written, so
the gap is never allocated. :class:`Writer` writes the npz atomically, every ``--checkpoint`` seconds in
a background thread and once at the end, whatever ends the recording.
"""

from __future__ import annotations

import bisect
import copy
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import SAMPLE_RATE, FeatureConfig, logmel

from .errors import EngineError
from .osc import (
    ADDR_JOINTS,
    ADDR_PITCH,
    ADDR_PLAYING,
    BadDatagrams,
    OscDecodeError,
    check_message,
    decode_datagram,
)

MAX_ADDRESSES = 32  # distinct foreign addresses counted by name; more are counted together


class _Run:
    """Frame numbers ``lo``…``hi`` (each at most the gap from the next): ``n`` messages, ``nj`` frames with
    joints, the first and last of those ``jlo``…``jhi``."""

    __slots__ = ("lo", "hi", "n", "nj", "jlo", "jhi")

    def __init__(self, f: int) -> None:
        self.lo = self.hi = f
        self.n = self.nj = 0
        self.jlo: int | None = None
        self.jhi: int | None = None

    def key(self) -> tuple[bool, int, int]:
        """The stream is the run with joints and the most messages (the earliest on a tie)."""
        return self.jlo is not None, self.n, -self.lo


class _Runs:
    """Frame numbers grouped as they come: a number within ``gap`` of a run joins it (bridging two merges)."""

    def __init__(self, gap: int) -> None:
        self.gap = gap
        self.runs: list[_Run] = []  # sorted by lo, disjoint, more than gap apart
        self._los: list[int] = []

    def add(self, f: int, joints: bool, new_joints: bool) -> tuple[_Run, _Run | None]:
        """Count a message of frame ``f`` (``joints``: a joints message, ``new_joints``: of a frame that had
        none yet); returns its run and the run merged away into it (or None)."""
        runs, los, gap = self.runs, self._los, self.gap
        i = bisect.bisect_right(los, f) - 1
        run = merged = None
        if i >= 0 and f <= runs[i].hi + gap:
            run = runs[i]
            run.hi = max(run.hi, f)
        if i + 1 < len(runs) and f >= runs[i + 1].lo - gap:
            nxt = runs[i + 1]
            if run is None:
                run, nxt.lo, los[i + 1] = nxt, min(nxt.lo, f), min(nxt.lo, f)
            else:  # f bridges two runs: one run
                run.hi, run.n, run.nj = nxt.hi, run.n + nxt.n, run.nj + nxt.nj
                if nxt.jlo is not None:
                    run.jlo = nxt.jlo if run.jlo is None else run.jlo
                    run.jhi = nxt.jhi
                del runs[i + 1], los[i + 1]
                merged = nxt
        if run is None:
            run = _Run(f)
            runs.insert(i + 1, run)
            los.insert(i + 1, f)
        run.n += 1
        run.nj += int(new_joints)
        if joints:
            run.jlo = f if run.jlo is None else min(run.jlo, f)
            run.jhi = f if run.jhi is None else max(run.jhi, f)
        return run, merged


@dataclass
class Capture:
    """What arrived, by frame number. ``max_gap``: frames further apart than this are not one stream.

    ``bad`` counts datagrams that do not decode or carry wrong arguments on the engine's addresses (reasons
    logged with ``log``); :attr:`bad_datagrams` adds the messages far from the stream (module docstring).
    """

    coords: str = "zup"
    max_gap: int = 3600
    log: Callable[[str], None] | None = None
    joints: dict[int, np.ndarray] = field(default_factory=dict)
    times: dict[int, float] = field(default_factory=dict)
    playing: dict[int, np.ndarray] = field(default_factory=dict)
    pitch: dict[int, tuple[float, float]] = field(default_factory=dict)  # frame → (f0 Hz, confidence)
    counts: dict[str, int] = field(default_factory=dict)
    datagrams: int = 0
    bad: BadDatagrams = field(init=False)

    def __post_init__(self) -> None:
        if self.coords not in S.COORD_PRESETS:
            raise EngineError(f"unknown coordinate preset {self.coords!r}; expected one of {S.COORD_PRESETS}")
        if not self.max_gap >= 1:
            raise EngineError(f"expected a largest frame gap of at least 1 frame, got {self.max_gap}")
        self.bad = BadDatagrams(self.log, "syncviolin listen")
        self._runs = _Runs(int(self.max_gap))
        self._main: _Run | None = None  # the stream: the run with joints and the most messages
        self._framed = 0  # messages with a frame number (joints, playing, pitch), every run

    # ------------------------------------------------------------ in
    def feed(self, data: bytes) -> None:
        """One datagram: its good messages kept, the datagram counted bad (once) if anything in it is not."""
        self.datagrams += 1
        try:
            msgs = decode_datagram(data)
        except OscDecodeError as e:
            self.bad.add(str(e))
            return
        reason = None
        for m in msgs:
            try:
                ours = check_message(m)
            except OscDecodeError as e:
                reason = reason or str(e)
                continue
            # our own addresses are always counted by name; others up to MAX_ADDRESSES of them
            named = ours or m.address in self.counts or len(self.counts) < MAX_ADDRESSES
            key = m.address if named else "(others)"
            self.counts[key] = self.counts.get(key, 0) + 1
            if ours and m.address in (ADDR_JOINTS, ADDR_PLAYING, ADDR_PITCH):
                try:
                    self._store(m.address, m.args)
                except Exception as e:  # never expected after the checks: a bad datagram, not a lost take
                    reason = reason or f"{m.address}: could not be recorded ({type(e).__name__}: {e})"
        if reason is not None:
            self.bad.add(reason)

    def _store(self, address: str, args: tuple) -> None:
        f = int(args[0])
        new_joints = address == ADDR_JOINTS and f not in self.joints
        if address == ADDR_JOINTS:
            xyz = np.asarray(args[2:], np.float32).reshape(S.N_JOINTS, 3)
            self.joints[f] = S.native_coords(xyz, self.coords).astype(np.float32)
            self.times[f] = float(args[1])
        elif address == ADDR_PLAYING:
            self.playing[f] = np.asarray(args[2:6], np.int8)
        else:
            self.pitch[f] = (float(args[2]), float(args[3]))
        run, merged = self._runs.add(f, address == ADDR_JOINTS, new_joints)
        self._framed += 1
        main = self._main
        if main is None or merged is main or (run is not main and run.key() > main.key()):
            self._main = run
            if main is not None and merged is not main and main.jlo is not None:  # the stream is elsewhere
                self.bad.add(f"frames {main.lo}…{main.hi}: more than {self.max_gap} frames from the "
                             f"stream's frames {run.lo}…{run.hi} (expected within --max-gap); counted, "
                             "not recorded", count=False)
        elif run is not main and run.n == 1:  # a new run, away from the stream: say why once
            self.bad.add(f"{address} frame {f}: more than {self.max_gap} frames from the stream's frames "
                         f"{main.lo}…{main.hi} (expected within --max-gap); counted, not recorded",
                         count=False)

    # ------------------------------------------------------------ counts
    @property
    def far(self) -> int:
        """Messages with a frame number outside the stream's run (not recorded)."""
        return self._framed - (self._main.n if self._main is not None else 0)

    @property
    def bad_datagrams(self) -> int:
        """Datagrams rejected: not decodable or wrong on an address of ours; messages far from the stream."""
        return self.bad.count + self.far

    def span(self) -> tuple[int, int] | None:
        """The first and last frame of the stream's joints, or None before any joints arrived."""
        m = self._main
        if m is None or m.jlo is None or m.jhi is None:
            return None
        return m.jlo, m.jhi

    def frames(self) -> int:
        """Frames of the stream whose joints arrived."""
        return 0 if self._main is None else self._main.nj

    def stats(self) -> dict[str, Any]:
        """``datagrams``, ``frames``, ``first_frame``/``last_frame``, ``bad_datagrams`` (= ``unreadable`` +
        ``far_from_stream``), ``bad_reasons`` (the first few), ``addresses`` (messages per address)."""
        sp = self.span()
        return {"datagrams": self.datagrams, "frames": self.frames(),
                "first_frame": None if sp is None else sp[0], "last_frame": None if sp is None else sp[1],
                "bad_datagrams": self.bad_datagrams, "unreadable": self.bad.count,
                "far_from_stream": self.far,
                "bad_reasons": list(self.bad.reasons), "addresses": dict(sorted(self.counts.items()))}

    def status_text(self) -> str:
        """The live status: frames, datagrams, bad datagrams."""
        return f"{self.frames()} frames, {self.datagrams} datagrams, bad_datagrams {self.bad_datagrams}"

    def snapshot(self) -> Capture:
        """A copy to write from another thread while this one keeps receiving (the arrays are shared, never
        changed: a frame that arrives again replaces its entry)."""
        c = copy.copy(self)
        c.joints, c.times = dict(self.joints), dict(self.times)
        c.playing, c.pitch = dict(self.playing), dict(self.pitch)
        c._main = copy.copy(self._main)
        return c

    # ------------------------------------------------------------ out
    def arrays(self, fps: int, audio: np.ndarray | None = None) -> dict[str, Any]:
        sp = self.span()
        if sp is None:
            raise EngineError("no /syncviolin/joints frames were received")
        f0, f1 = sp
        T = f1 - f0 + 1
        joints = np.zeros((T, S.N_JOINTS, 3), np.float32)
        labels = np.tile(L.NONE_ROW, (T, 1)).astype(np.int8)
        pitch_hz = np.zeros(T, np.float32)  # unvoiced (0 Hz, confidence 0) until the first pitch arrives
        pitch_conf = np.zeros(T, np.float32)
        received = np.zeros(T, bool)
        last_j, last_l, last_p = self.joints[f0], L.NONE_ROW, (0.0, 0.0)
        for i, f in enumerate(range(f0, f1 + 1)):
            if f in self.joints:
                last_j, received[i] = self.joints[f], True
            if f in self.playing:
                last_l = self.playing[f]
            if f in self.pitch:
                last_p = self.pitch[f]
            joints[i], labels[i] = last_j, last_l
            pitch_hz[i], pitch_conf[i] = last_p
        out = {"fps": np.int64(fps), "frame": np.arange(f0, f1 + 1), "received": received,
               "time": np.array([self.times.get(f, np.nan) for f in range(f0, f1 + 1)]),
               "joints": joints, "labels": labels, "pitch_hz": pitch_hz, "pitch_confidence": pitch_conf,
               "parents": S.PARENTS, "performer": np.str_("streamed"),
               "source": np.str_("osc"), "name": np.str_("streamed over OSC")}
        hop = SAMPLE_RATE // fps
        cfg = FeatureConfig(fps=fps)
        if audio is None:  # silence: its log-mel is one row, repeated (not computed over the whole take)
            out["audio"] = np.zeros(T * hop, np.float32)
            out["mel"] = np.repeat(logmel(np.zeros(hop, np.float64), cfg)[:1], T, axis=0)
        else:  # the span of the received frames: frame f ends at sample (f + 1) · hop
            audio = np.asarray(audio, np.float32)[f0 * hop : (f1 + 1) * hop]
            audio = np.pad(audio, (0, T * hop - len(audio)))
            out["audio"], out["mel"] = audio, logmel(audio.astype(np.float64), cfg)
        out["sr"] = np.int64(SAMPLE_RATE)
        return out


class Writer:
    """Writes a capture's npz to ``out`` atomically (:func:`realtime.record.save_npz`): checkpoints in a
    background thread (:meth:`checkpoint`, skipped while one is being written) and the last one at the end
    (:meth:`final`, after the running checkpoint). ``audio_file`` is read once, at the first write (one
    that cannot be read is said once and left out: the recording is written without its sound). With
    ``bvh``, :meth:`final` also writes the take as BVH (:mod:`models.bvh`) from the npz's joints."""

    def __init__(self, out: str | Path, fps: int, audio_file: str | Path | None = None,
                 log: Callable[[str], None] | None = None, bvh: str | Path | None = None) -> None:
        self.out, self.fps, self.audio_file, self.log = Path(out), int(fps), audio_file, log
        self.bvh = None if bvh is None else Path(bvh)
        self.checkpoints = 0  # written
        self.last_error = ""
        self._audio: np.ndarray | None = None
        self._lock = threading.Lock()  # one write at a time
        self._thread: threading.Thread | None = None

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _write(self, cap: Capture) -> Path:
        return self._write_arrays(cap)[0]

    def _write_arrays(self, cap: Capture) -> tuple[Path, dict[str, Any]]:
        from .record import save_npz

        with self._lock:
            if self.audio_file is not None and self._audio is None:
                try:
                    self._audio = model_rate_audio(self.audio_file)
                except Exception as e:  # the recording matters more than its sound strip
                    if self.log is not None:
                        self.log(f"syncviolin listen: cannot read --audio {self.audio_file} ({e}); "
                                 "writing the recording without it")
                    self.audio_file = None
            arrays = cap.arrays(self.fps, self._audio)
            return save_npz(self.out, arrays), arrays

    def _checkpoint(self, cap: Capture) -> None:
        try:
            self._write(cap)
        except Exception as e:  # a full disk or a bad path must not end the recording; said once per kind
            text = f"{type(e).__name__}: {e}"
            if text != self.last_error and self.log is not None:
                self.log(f"syncviolin listen: checkpoint to {self.out} failed ({text}); still recording")
            self.last_error = text
        else:
            self.checkpoints += 1
            self.last_error = ""

    def checkpoint(self, cap: Capture) -> bool:
        """Write a snapshot of ``cap`` in the background; False (nothing done) while the last is running or
        before any joints arrived."""
        if self.busy or cap.span() is None:
            return False
        self._thread = threading.Thread(target=self._checkpoint, args=(cap.snapshot(),),
                                        name="syncviolin-listen-checkpoint", daemon=True)
        self._thread.start()
        return True

    def final(self, cap: Capture) -> Path:
        """Wait for a running checkpoint, then write everything, and the BVH (EngineError when it cannot be
        written)."""
        if self._thread is not None:
            self._thread.join()
        try:
            path, arrays = self._write_arrays(cap)
        except OSError as e:
            raise EngineError(f"cannot write {self.out} ({e.strerror or e}); expected a writable path") from e
        if self.bvh is not None:
            write_take_bvh(self.bvh, arrays["joints"], self.fps)
        return path


def write_take_bvh(path: str | Path, joints: np.ndarray, fps: float) -> Path:
    """A take's joints as BVH (:mod:`models.bvh`); EngineError when it cannot be written."""
    from models.bvh import write_bvh

    try:
        return write_bvh(path, joints, fps)
    except OSError as e:
        raise EngineError(f"--bvh {path}: cannot write it ({e.strerror or e}); expected a writable "
                          "path") from e


def listen(port: int, *, host: str = "127.0.0.1", coords: str = "zup", idle_s: float = 2.0,
           wait_s: float = 30.0, log: Callable[[str], None] | None = None, cap: Capture | None = None,
           writer: Writer | None = None, checkpoint_s: float | None = None,
           stop: threading.Event | None = None, status: Callable[[Capture], None] | None = None,
           status_s: float = 1.0) -> Capture:
    """Receive until the stream has been idle for ``idle_s`` (or nothing came for ``wait_s``, EngineError),
    ``stop`` is set, or Ctrl-C. Into ``cap`` (a new Capture when None, so that a caller keeps what arrived
    whatever ends this); every ``checkpoint_s`` the ``writer`` writes a checkpoint; ``status(cap)`` every
    ``status_s``. Bad datagrams are counted in ``cap`` and never raise."""
    if cap is None:
        cap = Capture(coords, log=log)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        sock.bind((host, port))
    except (OSError, OverflowError) as e:
        sock.close()
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise EngineError(f"cannot listen on {host}:{port} ({why}); is another receiver using the "
                          "port? Pick another with --port") from e
    sock.settimeout(0.1)
    if log:
        log(f"syncviolin listen: listening on udp {host}:{port} (Ctrl-C or SIGTERM to stop)")
    t_start = t_last = t_status = time.monotonic()
    t_checkpoint = t_start + checkpoint_s if checkpoint_s else math.inf
    saved_at = -1  # cap.datagrams at the last checkpoint: an idle stream is not written again
    try:
        while stop is None or not stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                data = None
            now = time.monotonic()
            if data is not None:
                t_last = now
                cap.feed(data)
            elif cap.datagrams and now - t_last > idle_s:
                break
            elif not cap.datagrams and now - t_start > wait_s:
                raise EngineError(f"nothing arrived on {host}:{port} within {wait_s:.0f} s")
            if writer is not None and now >= t_checkpoint and not writer.busy and cap.datagrams != saved_at:
                if writer.checkpoint(cap):
                    saved_at = cap.datagrams
                t_checkpoint = now + (checkpoint_s or math.inf)
            if status is not None and now - t_status >= status_s:
                status(cap)
                t_status = now
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    if log:
        st = cap.stats()
        log(f"syncviolin listen: {cap.datagrams} datagrams, {st['frames']} frames, "
            f"bad_datagrams {st['bad_datagrams']} ({st['unreadable']} unreadable or wrong, "
            f"{st['far_from_stream']} far from the stream); addresses {st['addresses']}")
    return cap


def model_rate_audio(path: str | Path) -> np.ndarray:
    """A whole file as the engine hears it: mono, 24 kHz, through the sources' streaming resampler."""
    from .sources import FileSource

    src = FileSource(path, paced=False)
    try:
        parts = [c.samples for c in src.chunks()]
    finally:
        src.close()
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def save(cap: Capture, out: Path, fps: int, audio_file: Path | None = None) -> Path:
    """Write everything ``cap`` holds to ``out`` now (:meth:`Writer.final`)."""
    return Writer(out, fps, audio_file).final(cap)
