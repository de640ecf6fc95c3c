"""Audio sources for the engine: file replay (paced or as fast as possible) and live input.

Every source yields :class:`Chunk` objects: mono float32 at the model rate
(:data:`models.features.SAMPLE_RATE`, 24 kHz) with the time each was handed over, so the engine
measures latency the same way for live and replayed audio (DESIGN.md §10). Paced replay goes through
the same :class:`~realtime.ring.BlockRing` path as live input: a replay thread writes blocks at
wall-clock pace, the way a PortAudio callback would.

Conversions on the consumer side, in order: channel selection or mean (:func:`to_mono`), NaN/inf → 0
(counted in ``sanitized_samples``), clip to [-1, 1] (|x| ≥ 1 counted in ``clipped_samples``),
streaming resampling (:class:`Resampler`).

sounddevice (PortAudio) is imported only where a device is used, with a message naming the system
package when PortAudio is missing.
"""

from __future__ import annotations

import atexit
import os
import queue
import struct
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models.features import SAMPLE_RATE
from realtime.errors import EngineError
from realtime.ring import BlockRing, RingBlock

MAX_CHANNELS = 64  # more channels than this in a file or request is refused
RING_SECONDS = 2.0  # default ring capacity, s of source audio
STALL_SECONDS = 2.0  # live input: no callback for this long is reported as a stall
FILE_FORMATS = "wav, flac, ogg (vorbis/opus) or mp3"
DEVICES_HINT = "see `syncviolin devices` for the devices PortAudio sees"


#: the device worker's messages (:mod:`realtime.device_worker`): kind (1 byte) + payload bytes, and a
#: chunk's head (t_handover, media_time, overflow, device_overflow, sanitized, clipped) before its samples
HEADER = struct.Struct("<cI")
CHUNK_HEAD = struct.Struct("<ddIIII")


class SourceError(EngineError):
    """A file or device that cannot be used as an audio source; the message says what was expected."""


@dataclass
class Chunk:
    """One piece of source audio at the model rate."""

    samples: np.ndarray  # (n,) float32 mono at SAMPLE_RATE; n may be 0
    t_handover: float  # time.perf_counter() when the last source sample of this chunk was handed over, s
    media_time: float  # s of source media at the end of this chunk's model-rate samples (start offset,
    #                    loops and dropped audio included; the resampler's delay taken off)
    overflow: int = 0  # source blocks lost to ring overflow since the previous chunk
    device_overflow: int = 0  # live only: input overflows PortAudio reported since the previous chunk
    new_stream: bool = False  # the first chunk of a new stream after the input was lost (--reconnect)


# ---- conversions ---------------------------------------------------------------------------------------


def to_mono(block: np.ndarray, channel: int | None = None) -> np.ndarray:
    """Mono signal of ``block``.

    Args:
        block: (n, ch) float32 samples.
        channel: 0-based channel to take; None: the mean of all channels.

    Returns:
        (n,) float32, contiguous, a new array (never a view of ``block``).
    """
    if block.ndim != 2:
        raise ValueError(f"expected a block of shape (n, channels), got {block.shape}")
    if channel is None and block.shape[1] > 1:
        return block.mean(axis=1, dtype=np.float32)
    channel = 0 if channel is None else channel
    if not 0 <= channel < block.shape[1]:
        raise ValueError(f"channel {channel} out of range for {block.shape[1]} channels (0-based)")
    return np.array(block[:, channel], dtype=np.float32, order="C", copy=True)


class Resampler:
    """Streaming resampler to the model rate, mono float32; passthrough when the rates are equal.

    ``low_latency=True`` (default) runs soxr's HQ filter in its variable-rate engine, which returns
    output for every input block with a constant delay (5.0 ms from 48 kHz, 5.5 ms from 44.1 kHz,
    15 ms from 16 kHz). ``low_latency=False`` runs soxr's fixed-rate HQ engine: output identical to
    one-shot ``soxr.resample(x, in_rate, out_rate, "HQ")`` (the offline data path), but returned in
    bursts of about 1500 input samples, so it holds back 4–39 ms of audio (21 ms on average).

    Args:
        in_rate: source rate, Hz (any positive value; a device may run at a non-integer rate).
        out_rate: target rate, Hz.
        low_latency: pick the engine (see above).
    """

    def __init__(self, in_rate: float, out_rate: int = SAMPLE_RATE, *, low_latency: bool = True) -> None:
        if not in_rate > 0 or not out_rate > 0:
            raise SourceError(f"expected positive sample rates, got {in_rate} Hz → {out_rate} Hz")
        self.in_rate = float(in_rate)
        self.out_rate = int(out_rate)
        self.low_latency = low_latency
        self.passthrough = self.in_rate == self.out_rate
        self._stream: Any = None
        self._in = 0  # source samples consumed
        self._out = 0  # output samples produced
        self.reset()

    def reset(self) -> None:
        """Forget the filter state and the sample counts (a new stream)."""
        self._in = self._out = 0
        if not self.passthrough:
            import soxr

            self._stream = soxr.ResampleStream(
                self.in_rate, self.out_rate, 1, dtype="float32", quality="HQ", vr=self.low_latency
            )

    def __call__(self, x: np.ndarray, last: bool = False) -> np.ndarray:
        """Resample the next piece of the stream.

        Args:
            x: (n,) float32 at ``in_rate``; n may be 0.
            last: end of stream: also return what the filter still holds.

        Returns:
            (m,) float32 at ``out_rate``; m varies from call to call.
        """
        x = np.ascontiguousarray(x, dtype=np.float32)
        self._in += x.shape[0]
        if self.passthrough:
            y = x
        else:
            y = self._stream.resample_chunk(x, last=last)
        self._out += y.shape[0]
        return y

    @property
    def lag_samples(self) -> float:
        """Output samples the input so far implies but that are not out yet (the current delay)."""
        return self._in * self.out_rate / self.in_rate - self._out


# ---- files ---------------------------------------------------------------------------------------------


READ_AHEAD = 8192  # frames a file reader takes from libsndfile at once


class _Reader:
    """Sequential reader of one segment of a file: ``read(n)`` → (m ≤ n, ch) float32, m == 0 at the end.

    Formats libsndfile reads piecewise (wav, flac, ogg) stream from disk; MP3 and the librosa fallback
    are decoded into memory first.
    """

    samplerate: int
    channels: int
    frames: int  # frames in the segment

    def read(self, n: int) -> np.ndarray:
        raise NotImplementedError

    def rewind(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class _SoundFileReader(_Reader):
    """Reads ahead :data:`READ_AHEAD` frames at a time (one libsndfile call, not one per block)."""

    def __init__(self, f: Any, first: int, frames: int) -> None:
        self._f = f
        self.samplerate = int(f.samplerate)
        self.channels = int(f.channels)
        self._first = first
        self.frames = frames
        self._left = frames
        self._ahead: np.ndarray = np.zeros((0, self.channels), np.float32)  # read, not yet handed out
        self._pos = 0
        self.rewind()

    def read(self, n: int) -> np.ndarray:
        have = len(self._ahead) - self._pos
        if have < n and self._left > 0:  # top up: a block is whole unless the segment ends
            m = min(max(n, READ_AHEAD), self._left)
            data = self._f.read(m, dtype="float32", always_2d=True)
            self._left = self._left - data.shape[0] if data.shape[0] else 0
            self._ahead = np.concatenate([self._ahead[self._pos :], data]) if have else data
            self._pos = 0
        out = self._ahead[self._pos : self._pos + n]
        self._pos += out.shape[0]
        return out

    def rewind(self) -> None:
        self._f.seek(self._first)
        self._left = self.frames
        self._ahead, self._pos = np.zeros((0, self.channels), np.float32), 0

    def close(self) -> None:
        self._f.close()


class _ArrayReader(_Reader):
    def __init__(self, data: np.ndarray, samplerate: int) -> None:
        self._data = data
        self.samplerate = samplerate
        self.channels = data.shape[1]
        self.frames = data.shape[0]
        self._pos = 0

    def read(self, n: int) -> np.ndarray:
        out = self._data[self._pos : self._pos + n]
        self._pos += out.shape[0]
        return out

    def rewind(self) -> None:
        self._pos = 0


def _segment(path: Path, sr: int, total: int, start: float, duration: float | None) -> tuple[int, int]:
    """First frame and frame count of the [start, start + duration) segment of a file of ``total`` frames."""
    first = int(round(start * sr))
    if first >= total:
        raise SourceError(f"start {start:g} s is at or beyond the end of {path} ({total / sr:.3f} s long)")
    frames = total - first if duration is None else min(total - first, int(round(duration * sr)))
    if frames <= 0:
        raise SourceError(f"duration {duration:g} s selects no samples of {path} at {sr} Hz")
    return first, frames


def _open_reader(path: str | Path, start: float = 0.0, duration: float | None = None) -> _Reader:
    """Open ``path`` for reading the segment [start, start + duration) s; SourceError when unusable."""
    p = Path(path)
    if start < 0:
        raise SourceError(f"expected start >= 0 s, got {start:g}")
    if duration is not None and not duration > 0:
        raise SourceError(f"expected a duration > 0 s (or none: to the end), got {duration:g}")
    if not p.exists():
        raise SourceError(f"audio file not found: {p}")
    if p.is_dir():
        raise SourceError(f"{p} is a directory; expected an audio file ({FILE_FORMATS})")
    if p.stat().st_size == 0:
        raise SourceError(f"{p} is empty (0 bytes); expected an audio file ({FILE_FORMATS})")
    import soundfile as sf

    reader: _Reader
    try:
        f = sf.SoundFile(str(p))
    except (sf.LibsndfileError, RuntimeError, TypeError) as e:
        reader = _open_fallback(p, start, duration, first_error=e)
    else:
        try:
            _check_channels(p, f.channels)
            if f.frames <= 0:
                raise SourceError(f"{p} contains no audio samples; expected a non-empty audio file")
            first, frames = _segment(p, f.samplerate, f.frames, start, duration)
            if f.format == "MP3":
                # libsndfile's MP3 decoder returns silence after a few piecewise reads or a seek on some
                # files (1.2.2); one read from the start is right, so the segment is decoded into memory.
                data = f.read(first + frames, dtype="float32", always_2d=True)[first:]
                f.close()
                if data.shape[0] == 0:
                    raise SourceError(f"{p} contains no readable audio samples (corrupt?)")
                reader = _ArrayReader(np.ascontiguousarray(data), int(f.samplerate))
            else:
                reader = _SoundFileReader(f, first, frames)
        except BaseException:
            f.close()
            raise
    return reader


def _open_fallback(p: Path, start: float, duration: float | None, first_error: Exception) -> _Reader:
    """Decode what libsndfile cannot read (e.g. m4a/aac) with librosa/audioread into memory."""
    import librosa
    import soundfile as sf

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            y, sr = librosa.load(
                str(p), sr=None, mono=False, offset=start, duration=duration, dtype=np.float32
            )
    except Exception as e:  # audioread raises its own types, and several of them
        raise SourceError(
            f"could not read {p} as audio: {first_error}; expected {FILE_FORMATS} "
            f"(libsndfile {sf.__libsndfile_version__}) or a format ffmpeg decodes ({type(e).__name__}: {e})"
        ) from e
    data = np.ascontiguousarray(np.atleast_2d(y).T, dtype=np.float32)  # (N, ch)
    _check_channels(p, data.shape[1])
    if data.shape[0] == 0:
        if start > 0:
            raise SourceError(f"start {start:g} s is at or beyond the end of {p}, or {p} holds no samples")
        raise SourceError(f"{p} contains no audio samples; expected a non-empty audio file")
    return _ArrayReader(data, int(sr))


def _check_channels(p: Path, channels: int) -> None:
    if not 1 <= channels <= MAX_CHANNELS:
        raise SourceError(f"{p} has {channels} channels; expected 1 to {MAX_CHANNELS}")


def decode_file(
    path: str | Path, start: float = 0.0, duration: float | None = None
) -> tuple[np.ndarray, int]:
    """Decode the segment [start, start + duration) s of an audio file.

    wav, flac, ogg (vorbis, opus) and mp3 through libsndfile; other formats through librosa/audioread
    (ffmpeg). NaN/inf samples are kept here (the sources replace and count them).

    Returns:
        (samples (N, ch) float32, sample rate in Hz).

    Raises:
        SourceError: missing path, a directory, not audio or corrupt, no samples, 0 or more than
            :data:`MAX_CHANNELS` channels, a start beyond the end.
    """
    reader = _open_reader(path, start, duration)
    try:
        data = reader.read(reader.frames)
    finally:
        reader.close()
    if data.shape[0] == 0:
        raise SourceError(f"{path} contains no readable audio samples (corrupt?)")
    return data, reader.samplerate


# ---- shared consumer side ------------------------------------------------------------------------------


class _Source:
    """Counters and conversions shared by the sources."""

    samplerate: float  # source rate, Hz
    channel: int | None

    def __init__(self) -> None:
        self.sanitized_samples = 0  # NaN/inf source samples replaced by 0
        self.clipped_samples = 0  # source samples with |x| >= 1, clipped to [-1, 1]
        self.dropped_samples = 0  # source frames discarded by drop_pending()
        self.error: str | None = None  # why the stream ended early; None while fine
        self._ring: BlockRing | None = None
        self._resampler: Resampler | None = None
        self._overflows_reported = 0

    def _mono(self, block: np.ndarray) -> np.ndarray:
        """(n, ch) source block → (n,) mono, finite, within [-1, 1]; counts what it changes."""
        x = to_mono(block, self.channel)
        if not x.size or np.abs(x).max() < 1.0:  # the common case in one pass (a NaN fails the comparison)
            return x
        finite = np.isfinite(x)
        if not finite.all():
            self.sanitized_samples += int(x.size - np.count_nonzero(finite))
            x = np.where(finite, x, np.float32(0.0))
        over = np.abs(x) >= 1.0
        if over.any():
            self.clipped_samples += int(np.count_nonzero(over))
            x = np.clip(x, -1.0, 1.0)
        return x

    def _ring_chunks(self, blocks: list[RingBlock], media_offset: float) -> Iterator[Chunk]:
        assert self._ring is not None and self._resampler is not None
        overflow = self._ring.overflows - self._overflows_reported
        self._overflows_reported = self._ring.overflows
        for b in blocks:
            y = self._resampler(self._mono(b.samples))
            media = self._out_time(media_offset + b.end_frame / self.samplerate)
            yield Chunk(y, b.t_handover, media, overflow)
            overflow = 0

    def _out_time(self, media_in: float) -> float:
        """Media time of the newest resampled sample, given that of the newest source sample."""
        lag = self._resampler.lag_samples if self._resampler is not None else 0.0
        return media_in - max(0.0, lag) / SAMPLE_RATE

    def drop_pending(self) -> int:
        """Discard the audio waiting in the ring (the engine fell behind); returns source frames dropped."""
        if self._ring is None:
            return 0
        n = self._ring.drop_all()
        self.dropped_samples += n
        return n

    @property
    def pending_seconds(self) -> float:
        """Source audio waiting in the ring, s."""
        return 0.0 if self._ring is None else self._ring.pending_samples / self.samplerate

    @property
    def ring_overflows(self) -> int:
        """Source blocks lost so far because the ring was full."""
        return 0 if self._ring is None else self._ring.overflows

    def __enter__(self) -> _Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


UNPACED_READ_BLOCKS = 16  # blocks decoded at once in unpaced replay (then handed over one by one)


class FileSource(_Source):
    """Replay of an audio file, paced at wall-clock speed (like live input) or as fast as possible.

    Args:
        path: the file (see :func:`decode_file` for the formats).
        paced: True: a replay thread hands blocks over at wall-clock pace through a ring;
            False: blocks are handed over on demand, as fast as the consumer takes them (decoded
            :data:`UNPACED_READ_BLOCKS` at a time).
        block: source frames per block.
        loop: start again at ``start`` at the end of the segment, forever (media time keeps counting).
        start: s into the file where replay begins.
        duration: s of the file to replay; None: to the end.
        channel: 0-based channel to use; None: the mean of all channels.
        monitor: also play the mono signal through the default output device (paced only).
        realtime_factor: replay speed in paced mode (2.0: twice as fast as real time).
        ring_seconds: ring capacity in s of source audio (paced mode).
        low_latency: resampler engine (see :class:`Resampler`).

    Attributes:
        t_start: ``time.perf_counter()`` when paced replay began; block k ending ``d`` s of media after
            ``start`` is due at ``t_start + d / realtime_factor``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        paced: bool = True,
        block: int = 256,
        loop: bool = False,
        start: float = 0.0,
        duration: float | None = None,
        channel: int | None = None,
        monitor: bool = False,
        realtime_factor: float = 1.0,
        ring_seconds: float = RING_SECONDS,
        low_latency: bool = True,
    ) -> None:
        super().__init__()
        if block < 1:
            raise SourceError(f"expected a block of at least 1 frame, got {block}")
        if not realtime_factor > 0:
            raise SourceError(f"expected a realtime factor > 0, got {realtime_factor:g}")
        if monitor and not paced:
            raise SourceError("monitor playback needs paced replay (drop the unpaced option or the monitor)")
        self.path = Path(path)
        self._reader = _open_reader(path, start, duration)
        self.samplerate = float(self._reader.samplerate)
        self.channels = self._reader.channels
        if channel is not None and not 0 <= channel < self.channels:
            self._reader.close()
            raise SourceError(
                f"channel {channel} does not exist: {self.path} has {self.channels} channel(s) "
                f"(0-based: 0..{self.channels - 1})"
            )
        self.channel = channel
        self.paced = paced
        self.block = int(block)
        self.loop = loop
        self.start = float(start)
        self.duration = self._reader.frames / self.samplerate  # s of media in one pass
        self.realtime_factor = float(realtime_factor)
        self._ring_frames = max(int(ring_seconds * self.samplerate), 2 * self.block)
        self._low_latency = low_latency
        self._stop = threading.Event()
        self._read_lock = threading.Lock()  # the reader, between a read and close()
        self._thread: threading.Thread | None = None
        try:
            self._monitor: _Monitor | None = _Monitor(self.samplerate) if monitor else None
        except SourceError:
            self._reader.close()
            raise
        self._frames_read = 0  # frames handed over, all passes
        self.t_start: float | None = None

    def describe(self) -> str:
        """One line for the engine's banner."""
        ch = "mean of channels" if self.channel is None else f"channel {self.channel}"
        mode = f"paced x{self.realtime_factor:g}" if self.paced else "unpaced"
        return (
            f"file {self.path} ({self.samplerate:g} Hz, {self.channels} ch, {ch}, {self.duration:.2f} s"
            f"{', loop' if self.loop else ''}, {mode})"
        )

    def _next_block(self, frames: int | None = None) -> np.ndarray:
        """The next ``frames`` (default one block) of the segment, looping if asked; (0, ch) at the end
        or when stopped."""
        n = frames or self.block
        with self._read_lock:  # close() from another thread waits for a read in progress
            if self._stop.is_set():
                return np.zeros((0, self.channels), np.float32)
            data = self._reader.read(n)
            if data.shape[0] == 0 and self.loop and not self._stop.is_set():
                self._reader.rewind()
                data = self._reader.read(n)
        self._frames_read += data.shape[0]
        return data

    def chunks(self) -> Iterator[Chunk]:
        """Chunks at the model rate until the segment ends (never, with ``loop``) or :meth:`close`."""
        self._resampler = Resampler(self.samplerate, low_latency=self._low_latency)
        if self.paced:
            yield from self._paced_chunks()
        else:
            yield from self._unpaced_chunks()

    def _unpaced_chunks(self) -> Iterator[Chunk]:
        """Chunks of ``block`` source frames (at the model rate), as live input gives them; decoded,
        mixed to mono and resampled :data:`UNPACED_READ_BLOCKS` blocks at a time (one decoder and
        resampler call instead of one per block: the same samples)."""
        assert self._resampler is not None
        t = time.perf_counter()
        block = self.block
        step = max(1, round(block * SAMPLE_RATE / self.samplerate))  # a block at the model rate
        while not self._stop.is_set():
            data = self._next_block(block * UNPACED_READ_BLOCKS)
            t = time.perf_counter()
            if data.shape[0] == 0:
                break
            y = self._resampler(self._mono(data))
            end = self._out_time(self.start + self._frames_read / self.samplerate)  # of y's last sample
            n = len(y)
            for s in range(0, n, step):
                if self._stop.is_set():
                    break  # and the outer loop ends too, as for a stop between reads
                e = min(n, s + step)
                yield Chunk(y[s:e], time.perf_counter(), end - (n - e) / SAMPLE_RATE)
        tail = self._resampler(np.zeros(0, np.float32), last=True)
        if tail.size:
            yield Chunk(tail, t, self._out_time(self.start + self._frames_read / self.samplerate))

    def _paced_chunks(self) -> Iterator[Chunk]:
        assert self._resampler is not None
        self._ring = BlockRing(self._ring_frames, self.channels, self._ring_frames // self.block + 16)
        if self._monitor is not None:
            self._monitor.start()
        self.t_start = time.perf_counter()
        self._thread = threading.Thread(target=self._replay, name="syncviolin-replay", daemon=True)
        self._thread.start()
        last_t, last_media = self.t_start, self.start
        while True:
            blocks = self._ring.read(timeout=0.5)
            for c in self._ring_chunks(blocks, self.start):
                last_t, last_media = c.t_handover, c.media_time
                yield c
            if self._ring.exhausted:
                break
        if self.error is None and not self._stop.is_set():
            tail = self._resampler(np.zeros(0, np.float32), last=True)
            if tail.size:
                yield Chunk(tail, last_t, last_media + tail.size / SAMPLE_RATE)

    def _replay(self) -> None:
        """Replay thread: hand blocks to the ring when they are due (scheduled from ``t_start``)."""
        assert self._ring is not None and self.t_start is not None
        ring, stop, monitor = self._ring, self._stop, self._monitor
        scale = 1.0 / (self.samplerate * self.realtime_factor)  # s of wall clock per frame
        try:
            while not stop.is_set():
                data = self._next_block()
                if data.shape[0] == 0:
                    break
                due = self.t_start + self._frames_read * scale
                wait = due - time.perf_counter()
                if wait > 0 and stop.wait(wait):
                    break
                ring.write(data, time.perf_counter())
                if monitor is not None:
                    monitor.write(self._monitor_mono(data))
        except Exception as e:  # a read error in the middle of the file ends the stream with a message
            self.error = f"reading {self.path} failed: {type(e).__name__}: {e}"
        finally:
            ring.close()

    def _monitor_mono(self, data: np.ndarray) -> np.ndarray:
        x = to_mono(data, self.channel)
        return np.clip(np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)

    def close(self) -> None:
        """Stop replay, wake the consumer, close the file and the monitor."""
        self._stop.set()
        if self._ring is not None:
            self._ring.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self._monitor is not None:
            self._monitor.close()
        with self._read_lock:  # never under a read: unpaced, the engine's thread reads (a crash before)
            self._reader.close()


# ---- PortAudio -----------------------------------------------------------------------------------------


def _sounddevice() -> Any:
    """Import sounddevice; SourceError naming the system package when PortAudio is missing."""
    try:
        import sounddevice as sd
    except ImportError as e:
        raise SourceError(f"the Python package sounddevice is missing ({e}); pip install sounddevice") from e
    except OSError as e:
        raise SourceError(
            f"PortAudio is not installed ({e}); install the system package libportaudio2 "
            "(Debian/Ubuntu: apt install libportaudio2; macOS: brew install portaudio)"
        ) from e
    return sd


def _close_stream(stream: Any, sd: Any, timeout: float = 1.0) -> bool:
    """Stop and close a PortAudio stream without letting a dead audio server hang the caller.

    PortAudio's JACK host API blocks in ``Pa_CloseStream`` once the JACK server has gone, and then hangs
    or aborts (assertion in ``Terminate``) in sounddevice's exit handler. The close runs in a daemon
    thread; if it does not finish in ``timeout`` s the stream is abandoned and the exit handler is
    unregistered, so the process can still exit. Returns True if the stream closed.
    """
    th = threading.Thread(target=stream.close, kwargs={"ignore_errors": True}, daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        handler = getattr(sd, "_exit_handler", None)
        if handler is not None:
            atexit.unregister(handler)
        return False
    return True


def _device_label(info: dict[str, Any], sd: Any) -> str:
    api = sd.query_hostapis(info["hostapi"])["name"]
    return f"{info['index']} '{info['name']}' ({api})"


class _Monitor:
    """Plays a mono signal through the default output device, from a preallocated sample FIFO."""

    def __init__(self, samplerate: float, seconds: float = 1.0) -> None:
        sd = _sounddevice()
        try:
            info = sd.query_devices(kind="output")
        except (sd.PortAudioError, ValueError) as e:
            raise SourceError(f"no default output device for monitor playback ({e}); {DEVICES_HINT}") from e
        self._sd = sd
        self._channels = min(2, int(info["max_output_channels"]))
        self._samplerate = samplerate
        self._buf = np.zeros(int(seconds * samplerate), np.float32)
        self._w = 0
        self._r = 0
        self.underflow_samples = 0  # output asked for samples that had not arrived
        self.overflow_samples = 0  # samples dropped because the FIFO was full
        self._stream: Any = None

    def start(self) -> None:
        sd = self._sd
        try:
            self._stream = sd.OutputStream(
                samplerate=self._samplerate, channels=self._channels, dtype="float32",
                latency="low", callback=self._callback,
            )
            self._stream.start()
        except (sd.PortAudioError, ValueError) as e:
            raise SourceError(
                f"cannot open the default output for monitor playback: {e}; {DEVICES_HINT}"
            ) from e

    def write(self, x: np.ndarray) -> None:
        n, size = x.shape[0], self._buf.shape[0]
        if n > size - (self._w - self._r):
            self.overflow_samples += n
            return
        i = self._w % size
        first = min(n, size - i)
        self._buf[i : i + first] = x[:first]
        self._buf[: n - first] = x[first:]
        self._w += n

    def _callback(self, outdata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        size = self._buf.shape[0]
        n = min(frames, self._w - self._r)
        i = self._r % size
        first = min(n, size - i)
        outdata[:first] = self._buf[i : i + first, None]
        outdata[first:n] = self._buf[: n - first, None]
        outdata[n:] = 0.0
        self._r += n
        self.underflow_samples += frames - n

    def close(self) -> None:
        if self._stream is not None:
            _close_stream(self._stream, self._sd)
            self._stream = None


class LiveSource(_Source):
    """Live input from a sound card through PortAudio (sounddevice).

    The callback only copies the input into a :class:`~realtime.ring.BlockRing` and counts PortAudio's
    input-overflow flags; conversion and resampling to the model rate happen in :meth:`chunks`, on the
    consumer's thread.

    Args:
        device: PortAudio device index, or a substring of its name; None: the default input.
        channel: 0-based input channel; None: the mean of the first two channels (one on a mono device).
        samplerate: device rate, Hz; None: the device's default rate.
        blocksize: frames per callback; 0: PortAudio chooses (lowest latency it can).
        latency: PortAudio's suggested latency: "low", "high", or seconds.
        ring_seconds: ring capacity, s of device audio.
        stall_seconds: no callback for this long ends the stream with ``error`` set.
        low_latency: resampler engine (see :class:`Resampler`).

    Raises:
        SourceError: PortAudio missing, no such device, no input channels, channel out of range,
            an unsupported rate.

    Attributes:
        error: None while fine; after the device vanished, stopped or stalled, a message, and
            :meth:`chunks` yields no more.
        device_overflows: callbacks whose status reported an input overflow.
        t_start: ``time.perf_counter()`` when the stream started.
    """

    def __init__(
        self,
        device: int | str | None = None,
        channel: int | None = None,
        samplerate: float | None = None,
        blocksize: int = 0,
        latency: str | float = "low",
        *,
        ring_seconds: float = RING_SECONDS,
        stall_seconds: float = STALL_SECONDS,
        low_latency: bool = True,
    ) -> None:
        super().__init__()
        sd = self._sd = _sounddevice()
        if isinstance(device, str) and device.strip().isdigit():
            device = int(device)
        try:
            # a name is matched among input devices; an index is checked for inputs below
            info = sd.query_devices(device, kind=None if isinstance(device, int) else "input")
        except (sd.PortAudioError, ValueError) as e:
            what = "no default input device" if device is None else f"no audio device {device!r}"
            raise SourceError(f"{what} ({e}); {DEVICES_HINT}") from e
        self.device_index = int(info["index"])
        self.device_name = str(info["name"])
        self.hostapi = str(sd.query_hostapis(info["hostapi"])["name"])
        label = _device_label(info, sd)
        max_in = int(info["max_input_channels"])
        if max_in < 1:
            raise SourceError(f"device {label} has no input channels; pick an input device ({DEVICES_HINT})")
        if channel is not None and not 0 <= channel < max_in:
            raise SourceError(
                f"channel {channel} does not exist: device {label} has {max_in} input channel(s) "
                f"(0-based: 0..{max_in - 1}); {DEVICES_HINT}"
            )
        if blocksize < 0:
            raise SourceError(f"expected a blocksize >= 0 frames (0: PortAudio chooses), got {blocksize}")
        self.channel = channel
        self.channels = channel + 1 if channel is not None else min(2, max_in)
        self.samplerate = float(samplerate if samplerate is not None else info["default_samplerate"])
        try:
            sd.check_input_settings(
                device=self.device_index, channels=self.channels, dtype="float32", samplerate=self.samplerate
            )
        except (sd.PortAudioError, ValueError) as e:
            raise SourceError(
                f"device {label} does not accept {self.samplerate:g} Hz with {self.channels} channel(s) "
                f"(its default rate is {info['default_samplerate']:g} Hz): {e}; {DEVICES_HINT}"
            ) from e
        self.label = label
        self.blocksize = int(blocksize)
        self.latency = latency
        self.stall_seconds = float(stall_seconds)
        self._ring_frames = max(int(ring_seconds * self.samplerate), 4096)
        self._low_latency = low_latency
        self.device_overflows = 0
        self._device_overflows_reported = 0
        self._callback_error: str | None = None
        self._last_callback = 0.0
        self._stream: Any = None
        self._closing = False
        self.t_start: float | None = None

    def describe(self) -> str:
        """One line for the engine's banner."""
        if self.channel is None and self.channels == 2:
            ch = "mean of channels 0-1"
        else:
            ch = f"channel {self.channel or 0}"
        return f"device {self.label} ({self.samplerate:g} Hz, {ch})"

    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        """PortAudio callback: copy into the ring and count overflows; nothing else."""
        now = time.perf_counter()
        self._last_callback = now
        try:
            if status and status.input_overflow:
                self.device_overflows += 1
            self._ring.write(indata, now)  # type: ignore[union-attr]
        except Exception as e:  # never let an exception stop the audio thread; reported by chunks()
            self._callback_error = f"{type(e).__name__}: {e}"

    def start(self) -> None:
        """Open and start the input stream (chunks() calls it if needed)."""
        if self._stream is not None:
            return
        sd = self._sd
        self._ring = BlockRing(self._ring_frames, self.channels, self._ring_frames // 32 + 16)
        self._resampler = Resampler(self.samplerate, low_latency=self._low_latency)
        try:
            self._stream = sd.InputStream(
                device=self.device_index, channels=self.channels, samplerate=self.samplerate,
                blocksize=self.blocksize, dtype="float32", latency=self.latency, callback=self._callback,
            )
            self.t_start = self._last_callback = time.perf_counter()
            self._stream.start()
        except (sd.PortAudioError, ValueError) as e:
            raise SourceError(f"cannot start input from device {self.label}: {e}; {DEVICES_HINT}") from e

    def chunks(self) -> Iterator[Chunk]:
        """Chunks at the model rate until :meth:`close`, or until the device fails (``error`` set)."""
        self.start()
        ring, stream = self._ring, self._stream
        assert ring is not None
        while not self._closing:
            blocks = ring.read(timeout=0.1)
            for c in self._ring_chunks(blocks, 0.0):
                c.device_overflow = self.device_overflows - self._device_overflows_reported
                self._device_overflows_reported = self.device_overflows
                yield c
            if self._closing:
                break
            if self._callback_error is not None:
                self.error = f"input from device {self.label} failed in the callback: {self._callback_error}"
            elif not blocks and not stream.active:
                self.error = (
                    f"input stream of device {self.label} stopped (device disconnected, or its server gone?)"
                )
            elif not blocks and time.perf_counter() - self._last_callback > self.stall_seconds:
                self.error = (
                    f"no audio from device {self.label} for {self.stall_seconds:g} s "
                    "(device disconnected, or held by another program?)"
                )
            if self.error is not None:
                break

    def close(self) -> None:
        """Stop the stream and wake the consumer; safe to call from any thread, and more than once."""
        self._closing = True
        if self._ring is not None:
            self._ring.close()
        if self._stream is not None:
            _close_stream(self._stream, self._sd)
            self._stream = None


RETRY_SECONDS = 1.0  # --reconnect: a lost device is tried again this often
HEARTBEAT_SECONDS = 0.25  # … and the consumer gets an empty chunk this often meanwhile (its status flows)
READY_SECONDS = 10.0  # a device worker that has not opened the device by then is given up


@dataclass
class InputChange:
    """One change of a :class:`ReconnectingSource`'s state, for the log."""

    state: str  # "lost", "waiting" or "running"
    reason: str  # why (the device's error while lost or waiting; what was found when running again)


class ReconnectingSource(_Source):
    """Live input that survives its device going away: ``syncviolin run --reconnect``.

    Every connection runs in a process of its own (:mod:`realtime.device_worker`: a PortAudio that
    used a JACK server that has gone cannot be reinitialised in the same process). When the device
    fails (the stream stops or stalls, the callback fails, the worker dies) the state becomes
    ``"lost"`` with the reason; ``retry_seconds`` later a waiting worker starts, which looks for the
    device by its name and host API every ``retry_seconds`` (indices change when devices come back;
    state ``"waiting"``; a waiting worker that dies is replaced as long after). Once a new stream
    delivers, the state is ``"running"`` again and the first chunk of the new stream has
    ``new_stream`` set (the engine resets its states and lets the frame numbers jump by the gap).
    While lost, :meth:`chunks` yields an empty chunk every :data:`HEARTBEAT_SECONDS`, so that the
    engine's status keeps flowing; it waits on a queue meanwhile (no busy loop).

    Args:
        device: index or part of a name for the first connection, as for :class:`LiveSource`; the
            retries ask for the name (and host API) that connection found.
        channel, samplerate, blocksize, latency, stall_seconds: as for :class:`LiveSource`.
        retry_seconds: the time between tries while lost.
        on_change: called (on the consumer's thread) with each :class:`InputChange`.
        command: the worker's command line before its JSON argument (tests substitute a fake).

    Raises:
        SourceError: the first connection failed (no such device, bad channel or rate…): the
            device's own message, as :class:`LiveSource` gives it.

    Attributes:
        state: ``"running"``, ``"lost"`` or ``"waiting"``.
        reason: while lost or waiting, why (the loss, then the latest try's words: "no input device
            named … now"); after a return, the last of those.
        last_loss: why the input was last lost ("" before that).
        losses: times the input was lost; reconnects: times it came back.
    """

    def __init__(
        self,
        device: int | str | None = None,
        channel: int | None = None,
        samplerate: float | None = None,
        blocksize: int = 0,
        latency: str | float = "low",
        *,
        stall_seconds: float = STALL_SECONDS,
        retry_seconds: float = RETRY_SECONDS,
        on_change: Callable[[InputChange], None] | None = None,
        command: list[str] | None = None,
    ) -> None:
        super().__init__()
        if not retry_seconds > 0:
            raise SourceError(f"expected a retry interval > 0 s, got {retry_seconds:g}")
        self.channel = channel
        self.stall_seconds = float(stall_seconds)
        self.retry_seconds = float(retry_seconds)
        self.on_change = on_change
        self._command = command or [sys.executable, "-m", "realtime.device_worker"]
        self._args: dict[str, Any] = {"channel": channel, "samplerate": samplerate, "blocksize": blocksize,
                                      "latency": latency, "stall_seconds": stall_seconds}
        self.state = "running"
        self.reason = ""
        self.last_loss = ""
        self.losses = 0
        self.reconnects = 0
        self.ring_overflow_count = 0
        self.device_overflows = 0
        self._closing = False
        self._queue: queue.Queue = queue.Queue()
        self._proc: subprocess.Popen | None = None
        self._media_offset = 0.0  # s added to a connection's media time (the wall-clock time since the first)
        self._t_first: float | None = None
        self._counts = (0, 0)  # this connection's sanitized, clipped samples so far
        self._ready_info: dict | None = None
        ready = self._connect(device, None)
        if ready is None:
            raise SourceError(self.reason)
        self.device_name, self.hostapi = ready["name"], ready["hostapi"]
        self.label, self._describe = ready["label"], ready["describe"]
        self.samplerate = float(ready["samplerate"])
        self.t_start = self._t_first

    def describe(self) -> str:
        """One line for the engine's banner."""
        return f"{self._describe}, reconnecting by name every {self.retry_seconds:g} s"

    # ---- one connection: a worker process and a thread reading its messages
    def _spawn(self, device: int | str | None, hostapi: str | None, wait: bool) -> None:
        """Start a worker for ``device`` (``wait``: it keeps looking until the device is there); its
        messages arrive in a new ``_queue``."""
        import json

        q: queue.Queue = queue.Queue()
        self._queue = q
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        arg = {"device": device, "hostapi": hostapi, **self._args}
        if wait:
            arg["retry_seconds"] = self.retry_seconds
        try:
            proc = subprocess.Popen([*self._command, json.dumps(arg)], stdout=subprocess.PIPE,
                                    stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        except OSError as e:
            q.put((b"E", f"cannot start the device worker {self._command[0]} ({e})".encode()))
            return
        self._proc = proc
        threading.Thread(target=self._read, args=(proc, q), name="syncviolin-input", daemon=True).start()

    def _ready(self, payload: bytes) -> dict:
        """A worker's ready message: the device it opened; this connection's media time starts now."""
        import json

        ready = json.loads(payload)
        now = time.perf_counter()
        if self._t_first is None:
            self._t_first = now
        self._media_offset = now - self._t_first
        self._counts = (0, 0)
        return ready

    def _connect(self, device: int | str | None, hostapi: str | None) -> dict | None:
        """The first connection: its ready message, or None (``reason`` says why)."""
        self._spawn(device, hostapi, wait=False)
        t_end = time.monotonic() + READY_SECONDS
        while not self._closing:
            try:
                kind, payload = self._queue.get(timeout=max(0.0, t_end - time.monotonic()))
            except queue.Empty:
                self.reason = f"the device did not open within {READY_SECONDS:g} s"
                break
            if kind == b"R":
                return self._ready(payload)
            self.reason = payload.decode(errors="replace") if kind == b"E" else "the device worker ended"
            break
        self._end(self._proc)
        return None

    @staticmethod
    def _read(proc: subprocess.Popen, q: queue.Queue) -> None:
        """Reader thread: the worker's messages into ``q``; (b"", b"") at the end of its output."""
        out = proc.stdout
        assert out is not None
        try:
            while True:
                head = out.read(HEADER.size)
                if len(head) < HEADER.size:
                    break
                kind, n = HEADER.unpack(head)
                payload = out.read(n)
                if len(payload) < n:
                    break
                q.put((kind, payload))
        except (OSError, ValueError):
            pass
        q.put((b"", b""))

    def _end(self, proc: subprocess.Popen | None) -> None:
        """Stop a worker (it may hang in a dead server: killed after a moment)."""
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        if self._proc is proc:
            self._proc = None

    def _chunk(self, payload: bytes) -> Chunk:
        t, media, overflow, dev_overflow, sanitized, clipped = CHUNK_HEAD.unpack_from(payload)
        self.sanitized_samples += sanitized - self._counts[0]
        self.clipped_samples += clipped - self._counts[1]
        self._counts = (sanitized, clipped)
        samples = np.frombuffer(payload, np.float32, offset=CHUNK_HEAD.size).copy()
        self.ring_overflow_count += overflow
        self.device_overflows += dev_overflow
        return Chunk(samples, t, media + self._media_offset, overflow, dev_overflow)

    @property
    def ring_overflows(self) -> int:
        """Source blocks lost so far because a worker's ring was full (all connections)."""
        return self.ring_overflow_count

    def _change(self, state: str, reason: str) -> None:
        self.state = state
        if self.on_change is not None:
            self.on_change(InputChange(state, reason))

    # ---- the consumer side
    def _heartbeat(self) -> Chunk:
        """An empty chunk: the consumer's loop (and its status) goes on while the input is lost."""
        return Chunk(np.zeros(0, np.float32), time.perf_counter(), self._last_media())

    def _stream(self, new_stream: bool) -> Iterator[Chunk]:
        """The current connection's chunks until it fails (``reason`` set) or :meth:`close`."""
        last = time.perf_counter()
        limit = self.stall_seconds + 1.0  # the worker reports a stall after stall_seconds; this is a dead one
        while not self._closing:
            try:
                kind, payload = self._queue.get(timeout=HEARTBEAT_SECONDS)
            except queue.Empty:
                if time.perf_counter() - last > limit:
                    self.reason = f"no audio from device {self.label} for {limit:g} s (its worker hangs?)"
                    return
                yield self._heartbeat()  # a stall the worker has not reported yet: the status still flows
                continue
            if kind == b"C":
                last = time.perf_counter()
                c = self._chunk(payload)
                c.new_stream, new_stream = new_stream, False
                yield c
                continue
            self.reason = (payload.decode(errors="replace") if kind == b"E"
                           else f"the device worker for {self.label} ended")
            return

    def _wait(self) -> Iterator[Chunk]:
        """While lost: a heartbeat every :data:`HEARTBEAT_SECONDS`, a waiting worker after ``retry_seconds``
        (another one as long after whenever one ends), until one opens the device (``_ready_info`` set)
        or :meth:`close`. Every wait blocks (a sleep or the queue), none spins."""
        self._ready_info = None
        now = time.monotonic()
        next_spawn, next_beat = now + self.retry_seconds, now + HEARTBEAT_SECONDS
        while not self._closing:
            now = time.monotonic()
            if now >= next_beat:
                next_beat = now + HEARTBEAT_SECONDS
                yield self._heartbeat()
                continue
            if self._proc is None:
                if now < next_spawn:
                    time.sleep(min(next_spawn, next_beat) - now)
                    continue
                if self.state != "waiting":
                    self._change("waiting", self.reason)
                self._spawn(self.device_name, self.hostapi, wait=True)
            try:
                kind, payload = self._queue.get(timeout=max(0.0, next_beat - time.monotonic()))
            except queue.Empty:
                continue
            if kind == b"R":
                self._ready_info = self._ready(payload)
                return
            if kind == b"W":  # not there yet: the worker's own words
                self.reason = payload.decode(errors="replace")
                continue
            if kind == b"E":
                self.reason = payload.decode(errors="replace")
            self._end(self._proc)  # it ended (E, or its output closed): another one after retry_seconds
            next_spawn = time.monotonic() + self.retry_seconds

    def chunks(self) -> Iterator[Chunk]:
        """Chunks at the model rate until :meth:`close`, across losses of the device (see the class). The
        audio that came before the first call (the engine was loading) is dropped, as LiveSource only
        starts its stream then (counted in ``dropped_samples``)."""
        self._drop_early()
        new_stream = False
        while not self._closing:
            yield from self._stream(new_stream)
            self._end(self._proc)
            if self._closing:
                break
            self.losses += 1
            self.last_loss = self.reason
            self._change("lost", self.reason)
            yield from self._wait()
            if self._ready_info is None:
                break
            self.reconnects += 1
            self.label = self._ready_info["label"]
            self._change("running", f"device {self.label} is back (a new stream)")
            new_stream = True

    def _drop_early(self) -> None:
        kept = []
        while True:
            try:
                kind, payload = self._queue.get_nowait()
            except queue.Empty:
                break
            if kind == b"C":
                n = self._chunk(payload).samples.shape[0]  # model-rate samples; counted in source frames
                self.dropped_samples += int(round(n * self.samplerate / SAMPLE_RATE))
            else:
                kept.append((kind, payload))
        for m in kept:
            self._queue.put(m)

    def _last_media(self) -> float:
        return time.perf_counter() - (self._t_first or time.perf_counter())

    def close(self) -> None:
        """Stop the worker and the consumer; safe from any thread, and more than once."""
        self._closing = True
        self._end(self._proc)


def _find_input(device: int | str | None, hostapi: str | None = None) -> int | str | None:
    """The index of the input device named exactly ``device`` (of host API ``hostapi`` when given); an
    index, None or a name that no device has exactly are returned as they are (LiveSource matches a part
    of a name, and says what it found)."""
    if not isinstance(device, str) or device.strip().isdigit():
        return device
    sd = _sounddevice()
    for d in sd.query_devices():
        api = str(sd.query_hostapis(d["hostapi"])["name"])
        if d["name"] == device and d["max_input_channels"] > 0 and hostapi in (None, api):
            return int(d["index"])
    if hostapi is not None:
        raise SourceError(f"no input device named {device!r} of {hostapi} now; {DEVICES_HINT}")
    return device


# ---- device list ---------------------------------------------------------------------------------------


def list_devices() -> str:
    """Human-readable table of PortAudio devices: index, name, host API, in/out channels, default rate.

    ``>`` marks the default input, ``<`` the default output. Raises SourceError if PortAudio is missing.
    """
    sd = _sounddevice()
    devices = sd.query_devices()
    apis = sd.query_hostapis()
    default_in, default_out = (int(d) for d in sd.default.device)
    if len(devices) == 0:
        names = ", ".join(a["name"] for a in apis) or "none"
        return (
            f"no audio devices found (PortAudio host APIs: {names}). For JACK, start the server before the "
            "engine (and set JACK_DEFAULT_SERVER for a named server)."
        )
    rows = [("", "idx", "name", "host API", "in", "out", "default Hz")]
    for d in devices:
        i = int(d["index"])
        mark = (">" if i == default_in else " ") + ("<" if i == default_out else " ")
        rows.append(
            (mark, str(i), str(d["name"]), apis[d["hostapi"]]["name"], str(d["max_input_channels"]),
             str(d["max_output_channels"]), f"{d['default_samplerate']:g}")
        )
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    left = (0, 2, 3)  # columns aligned left; the numbers align right
    lines = []
    for r in rows:
        cells = zip(r, widths, strict=True)
        lines.append("  ".join(c.ljust(w) if k in left else c.rjust(w) for k, (c, w) in enumerate(cells)))
    lines.append("> default input, < default output; pick an input with --device INDEX or a part of its name")
    return "\n".join(line.rstrip() for line in lines)
