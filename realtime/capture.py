"""``syncviolin listen``: receive the engine's ``frame`` profile over OSC and keep what arrived.

A receiver like any other (a UDP socket, python-osc's parser): it checks the
stream end to end and records exactly what was streamed into a dataset-layout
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
begun, after ``--wait`` seconds if nothing ever arrives (an error), or on
Ctrl-C.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import SAMPLE_RATE, FeatureConfig, logmel

from .errors import EngineError
from .osc import ADDR_JOINTS, ADDR_PITCH, ADDR_PLAYING


def parse(data: bytes) -> list[tuple[str, list]]:
    """One datagram (message or bundle) → [(address, arguments)]; [] for what is not OSC."""
    from pythonosc.osc_packet import OscPacket, ParseError

    try:
        return [(m.message.address, list(m.message.params)) for m in OscPacket(data).messages]
    except (ParseError, ValueError, IndexError, TypeError):
        return []


@dataclass
class Capture:
    coords: str = "zup"
    joints: dict[int, np.ndarray] = field(default_factory=dict)
    times: dict[int, float] = field(default_factory=dict)
    playing: dict[int, np.ndarray] = field(default_factory=dict)
    pitch: dict[int, tuple[float, float]] = field(default_factory=dict)  # frame → (f0 Hz, confidence)
    counts: dict[str, int] = field(default_factory=dict)
    datagrams: int = 0
    bad: int = 0

    def feed(self, data: bytes) -> None:
        self.datagrams += 1
        msgs = parse(data)
        if not msgs:
            self.bad += 1
        for address, args in msgs:
            self.counts[address] = self.counts.get(address, 0) + 1
            if address == ADDR_JOINTS and len(args) == 2 + 3 * S.N_JOINTS:
                f = int(args[0])
                self.times[f] = float(args[1])
                xyz = np.asarray(args[2:], np.float32).reshape(S.N_JOINTS, 3)
                self.joints[f] = S.native_coords(xyz, self.coords).astype(np.float32)
            elif address == ADDR_PLAYING and len(args) == 10:
                self.playing[int(args[0])] = np.asarray(args[2:6], np.int8)
            elif address == ADDR_PITCH and len(args) == 4:
                self.pitch[int(args[0])] = (float(args[2]), float(args[3]))

    def arrays(self, fps: int, audio: np.ndarray | None = None) -> dict[str, Any]:
        if not self.joints:
            raise EngineError("no /syncviolin/joints frames were received")
        frames = sorted(self.joints)
        f0, f1 = frames[0], frames[-1]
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
        if audio is None:
            audio = np.zeros(T * hop, np.float32)
        else:  # the span of the received frames: frame f ends at sample (f + 1) · hop
            audio = np.asarray(audio, np.float32)[f0 * hop : (f1 + 1) * hop]
            audio = np.pad(audio, (0, T * hop - len(audio)))
        out["audio"], out["sr"] = audio, np.int64(SAMPLE_RATE)
        out["mel"] = logmel(audio.astype(np.float64), FeatureConfig(fps=fps))
        return out


def listen(port: int, *, host: str = "127.0.0.1", coords: str = "zup", idle_s: float = 2.0,
           wait_s: float = 30.0, log=None) -> Capture:
    """Receive until the stream has been idle for ``idle_s`` (or nothing came for ``wait_s``)."""
    cap = Capture(coords)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        sock.bind((host, port))
    except OSError as e:
        raise EngineError(f"cannot listen on {host}:{port} ({e.strerror}); is another receiver using the "
                          "port? Pick another with --port") from e
    sock.settimeout(0.1)
    t_start = t_last = time.monotonic()
    try:
        while True:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                now = time.monotonic()
                if cap.datagrams and now - t_last > idle_s:
                    break
                if not cap.datagrams and now - t_start > wait_s:
                    raise EngineError(f"nothing arrived on {host}:{port} within {wait_s:.0f} s") from None
                continue
            t_last = time.monotonic()
            cap.feed(data)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    if log:
        log(f"syncviolin listen: {cap.datagrams} datagrams, {len(cap.joints)} frames, "
            f"{cap.bad} not OSC; addresses {dict(sorted(cap.counts.items()))}")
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
    from .record import save_npz

    audio = None if audio_file is None else model_rate_audio(audio_file)
    return save_npz(out, cap.arrays(fps, audio))
