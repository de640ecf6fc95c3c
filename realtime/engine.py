"""The engine loop: chunks of model-rate audio in, smoothed joints and playing state out.

One :class:`Engine` serves live input, paced replay and unpaced inference
alike — only the chunk iterator differs (:mod:`realtime.sources`). Per chunk:
streaming log-mel (:class:`models.features.StreamingLogMel`, the training
features exactly) and the heard pitch (:mod:`realtime.pitch`, on the same
samples), then per frame: the fingering that plays the heard note
(:mod:`realtime.fingering`, from the pitch and the network's posteriors of the
frame before), one :meth:`realtime.stepper.Stepper.step` (the motion network
plays that fingering), One Euro smoothing, scaling to the avatar's height,
note onsets (:mod:`realtime.onsets`, spectral flux on the same log-mel), the
held bow and string that their change events follow (:mod:`realtime.events`),
the frame's sinks (OSC outputs, the npz recorder, the viewer) and the latency
books (DESIGN.md §10):

- *latency*: from the chunk's hand-over (``Chunk.t_handover``: the audio
  callback's time, or when the replayer released it) to the frame's send;
- *compute*: from the moment the engine took the chunk to the frame's send.

Falling behind: a chunk handed over more than ``max_lag_s`` ago is skipped
unprocessed (its frames are counted as dropped and frame numbers jump), so
the engine always answers the newest audio — unless the whole backlog can be
answered within :data:`CATCH_UP_FRAMES` frame periods at the engine's recent
pace (the median compute time per second of audio of the last
:data:`LOAD_WINDOW` chunks, measured as paced, so an over-estimate of an
unpaced catch-up). That is the case after a pause of the machine:
the engine is fast but everything waited, and answering the backlog costs a
few milliseconds, where skipping it would lose frames for nothing. Those
frames are counted as ``caught_up`` (their latency counts as it was). Stale
chunks are answered so for :data:`CATCH_UP_FRAMES` frame periods at most
after the first: under a lasting overload (a CPU hog) the pace misleads —
the chunks between preemptions are quick — and the engine then skips stale
audio until a chunk is fresh again (``docs/overload.py`` measures it). A chunk
that fails (bad samples, a runtime error) is counted and reported; the loop
goes on.
"""

from __future__ import annotations

import gc
import math
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from models import labels as L
from models.features import StreamingLogMel, all_finite, check_mono

from .events import HeldState, HoldConfig
from .fingering import DecoderConfig, FingeringDecoder, fingering_row
from .onsets import OnsetConfig, OnsetDetector
from .pitch import PitchStream
from .smoothing import OneEuro
from .stats import Histogram, Window
from .stepper import HEAD_WIDTH, Stepper, head_views

STATUS_PERIOD_S = 1.0
MAX_LAG_S = 0.25  # s, the default age after which a chunk is skipped (the engine answers the newest audio)
CATCH_UP_FRAMES = 4.0  # a stale backlog is still answered when that takes at most this many frame periods
LOAD_WINDOW = 64  # chunks whose compute time per audio second give the engine's recent pace
SWITCH_INTERVAL_S = 0.001  # s, the interpreter's thread switch interval while streaming (default 5 ms)
SILENCE_LOG = math.log(1e-6)  # the log-mel of digital silence (models.features LOG_FLOOR)


def prepare_for_realtime(switch_interval_s: float | None = SWITCH_INTERVAL_S) -> None:
    """Call once everything is loaded, just before a real-time loop starts.

    * ``gc.freeze()`` after a full collection: the ~10⁵ objects alive now
      (imports, the model session, buffers) leave the garbage collector's
      reach, so the collections that still run inside the loop walk only what
      the loop itself made — a full collection of the whole heap takes tens of
      milliseconds here and every frame waiting behind it is late by as much.
      Collection stays on: reference cycles made while streaming (an
      exception's traceback) are still freed on stage runs of hours.
    * a thread switch interval of ``switch_interval_s`` (default 1 ms instead
      of 5): the thread handing over audio (the PortAudio callback, the file
      replay) gets the interpreter sooner while the engine thread computes.
    """
    gc.collect()
    gc.freeze()
    if switch_interval_s:
        sys.setswitchinterval(switch_interval_s)


@dataclass(slots=True)
class Frame:
    """One answered frame as the sinks get it; joints (75, 3) m native frame, smoothed and height-scaled."""

    index: int
    time_s: float  # media time of the frame's last sample
    joints: np.ndarray
    codes: np.ndarray  # (4,) int8, DESIGN.md §4
    confidence: np.ndarray  # (4,) float32
    heads: np.ndarray  # (4, HEAD_WIDTH) float32: the posteriors side by side (realtime.stepper.StepOutput)
    onset: bool
    t_handover: float  # perf_counter of the hand-over of its last sample
    held: list[int] | None = None  # (4,) the held codes the bow/string events follow (-1: none yet)
    pitch_hz: float = 0.0  # the heard f0 (0: unvoiced)
    pitch_confidence: float = 0.0  # the pitch tracker's voicing confidence

    @property
    def posteriors(self) -> dict[str, np.ndarray]:
        """Each head's posteriors (C,), by head name."""
        return head_views(self.heads)


Sink = Callable[[Frame], None]


@dataclass
class EngineStats:
    frames: int = 0  # frames answered
    sent: int = 0  # frames handed to the sinks after decimation
    dropped: int = 0  # frames skipped to catch up with the newest audio
    caught_up: int = 0  # frames older than max_lag_s answered anyway (the backlog was quick to answer)
    chunks: int = 0
    chunk_errors: int = 0
    sink_errors: int = 0
    source_overflows: int = 0
    input_restarts: int = 0  # new streams after the input was lost (Engine.restart)
    input_gap_frames: int = 0  # frame numbers skipped over those losses
    last_error: str = ""  # the newest problem of any kind
    last_chunk_error: str = ""
    latency: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)
    recent_latency: Window = field(default_factory=Window)
    started: float = field(default_factory=time.perf_counter)

    def to_json(self) -> dict:
        return {"frames": self.frames, "dropped": self.dropped, "caught_up": self.caught_up,
                "latency_ms": self.latency.summary(), "compute_ms": self.compute.summary(),
                "sent": self.sent, "chunks": self.chunks, "chunk_errors": self.chunk_errors,
                "sink_errors": self.sink_errors, "source_overflows": self.source_overflows,
                "input_restarts": self.input_restarts, "input_gap_frames": self.input_gap_frames,
                "last_error": self.last_error, "last_chunk_error": self.last_chunk_error,
                "wall_s": round(time.perf_counter() - self.started, 3)}


class Engine:
    """Stream chunks through features, the stepper, smoothing and sinks.

    ``rate``: frames per second handed to the sinks (decimation; default the
    model fps). ``height_m``: the avatar's height (joints are scaled from the
    model's body height). ``smoother``: a One Euro filter for the joints, or
    None. ``onsets``: the note-onset detector's settings (default
    :class:`realtime.onsets.OnsetConfig`). ``event_hold``: how long a new bow
    direction or string must hold before its change event, in general and
    after a heard onset (default :class:`realtime.events.HoldConfig`).
    ``max_lag_s``: how stale a chunk may be before it is skipped, unless the
    backlog can be answered within a few frames (see the module docstring;
    None: never skip, for unpaced inference). ``pitch``: the pitch tracker
    (default :class:`realtime.pitch.PitchStream` at its default look-ahead);
    ``decoder``: the fingering decoder's settings (default
    :class:`realtime.fingering.DecoderConfig`).
    ``on_status``: called about once a second with this engine (the CLI's
    status line and the OSC status message).
    """

    def __init__(self, stepper: Stepper, sinks: Iterable[Sink] = (), *, rate: float | None = None,
                 height_m: float | None = None, smoother: OneEuro | None = None,
                 onsets: OnsetConfig | None = None, event_hold: HoldConfig | None = None,
                 max_lag_s: float | None = MAX_LAG_S, pitch: PitchStream | None = None,
                 decoder: DecoderConfig | None = None,
                 on_status: Callable[[Engine], None] | None = None) -> None:
        self.stepper = stepper
        self.fps = stepper.fps
        self.sinks = list(sinks)
        rate = float(rate or self.fps)
        if not 0 < rate <= self.fps:
            raise ValueError(f"output rate must be in (0, {self.fps}] frames/s, got {rate}")
        self.rate = rate
        self.scale = float(height_m or stepper.info.body_height_m) / stepper.info.body_height_m
        self.smoother = smoother
        self.max_lag_s = max_lag_s
        self.on_status = on_status
        self.features = StreamingLogMel(stepper.info.features)
        self.hop = stepper.info.features.hop
        self.sr = stepper.info.features.sample_rate
        self.stop_event = threading.Event()
        self.onsets = OnsetDetector(self.fps, onsets)
        self.held = HeldState(*(event_hold or HoldConfig()).frames(self.fps))
        self.pitch = pitch or PitchStream(stepper.info.features)
        if self.pitch.hop != self.hop or self.pitch.sample_rate != self.sr:
            raise ValueError(f"pitch tracker frames ({self.pitch.sample_rate} Hz, hop {self.pitch.hop}) "
                             f"differ from the model's ({self.sr} Hz, hop {self.hop})")
        self.decoder = FingeringDecoder(self.fps, decoder)
        self._fingering = np.zeros((1, 24), np.float32)
        self.warm_up()
        self.reset()

    def warm_up(self) -> None:
        """Build the mel filterbank and run the model once, so the first real frame is not late."""
        self.features.push(np.zeros(self.stepper.info.features.n_fft, np.float32))
        self.pitch.warm_up()
        self.stepper.step(np.full((1, self.stepper.info.features.n_mels), SILENCE_LOG, np.float32),
                          fingering_row(L.NONE["string"], L.NONE["position"], L.NONE["finger"])[None])

    def reset(self) -> None:
        """A new stream: states, features, smoothing and frame numbering start again."""
        self._reset_states()
        self.frame_offset = 0  # frames skipped so far (frame numbers jump by them)
        self._last_sent_slot = -1
        self._last_media: float | None = None  # media time of the newest chunk with samples
        self.stats = EngineStats()
        self._next_status = time.perf_counter() + STATUS_PERIOD_S
        self.current: Frame | None = None

    def _reset_states(self) -> None:
        """Everything a stream carries from frame to frame: the model's recurrent states, the features,
        smoothing, onsets, held codes, the pitch tracker and the fingering decoder."""
        self.stepper.reset()
        self.features.reset()
        if self.smoother is not None:
            self.smoother.reset()
        self.onsets.reset()
        self.held.reset()
        self.pitch.reset()
        self.decoder.reset()
        self._onset_ring = [False] * (self.stepper.lookahead + 1)  # the last k + 1 input frames' decisions
        self._pitch_ring = [(0.0, 0.0)] * (self.stepper.lookahead + 1)  # … and their heard pitches
        self._mel_wait: list[np.ndarray] = []  # mel frames whose pitch (look-ahead) has not come yet
        self._pitch_wait: list[tuple[float, float]] = []  # pitches whose mel frame has not come yet
        self._frames_in = 0  # input frames answered in this stream
        self._prev_heads = np.full((len(L.HEADS), HEAD_WIDTH), -1.0, np.float32)  # the frame before's
        for j, h in enumerate(L.HEADS):
            self._prev_heads[j, : L.N_CLASSES[h]] = np.eye(L.N_CLASSES[h])[L.NONE[h]]
        self._prev_views = head_views(self._prev_heads)  # by head: views of it, valid while it lives
        self._onset_pending = False  # an onset in a frame decimation did not send: the next sent one has it
        self._catching_up_since: float | None = None  # when the stale chunks answered since a fresh one began
        self._load = Window(LOAD_WINDOW)  # compute s per audio s of the last chunks (the engine's pace)

    def restart(self, gap_s: float = 0.0) -> None:
        """The input came back with a new stream after a loss (``Chunk.new_stream``): the stream's states
        start again (:meth:`_reset_states`), the counts and the frame numbering go on. The frame numbers
        jump past the frames this stream still held back (the look-ahead) and the ``gap_s`` seconds of
        media without input, so that they keep counting the time; the jump is counted in
        ``stats.input_gap_frames``, not as dropped."""
        nxt = self.frame_offset + self._frames_in  # past this stream's input frames, answered or not
        jump = max(0, int(round(gap_s * self.fps)))
        self._reset_states()
        self.frame_offset = nxt + jump
        self.stats.input_restarts += 1
        self.stats.input_gap_frames += jump

    # ------------------------------------------------------------ loop
    def run(self, chunks: Iterable, *, flush: bool = False) -> EngineStats:
        """Process ``chunks`` (:class:`realtime.sources.Chunk`) until they end or :meth:`stop` is called.

        ``flush``: at the end, feed look-ahead frames of silence so that the
        last frames of a finite file are answered too.
        """
        for chunk in chunks:
            if self.stop_event.is_set():
                break
            self.process(chunk)
        if flush and not self.stop_event.is_set():
            self.flush()
        return self.stats

    def stop(self) -> None:
        self.stop_event.set()

    def process(self, chunk) -> None:
        """One chunk; never raises for a bad chunk (counted in ``stats.chunk_errors``)."""
        st = self.stats
        t_took = time.perf_counter()
        st.chunks += 1
        st.source_overflows += int(getattr(chunk, "overflow", 0) or 0)
        try:
            samples = np.asarray(chunk.samples, dtype=np.float32)
            if getattr(chunk, "new_stream", False):
                start = float(chunk.media_time) - len(samples) / self.sr
                self.restart(0.0 if self._last_media is None else start - self._last_media)
            if len(samples):
                self._last_media = float(chunk.media_time)
            stale = self.max_lag_s is not None and t_took - chunk.t_handover > self.max_lag_s
            if not stale:
                self._catching_up_since = None
            if stale and not self._can_catch_up(t_took - chunk.t_handover, t_took):
                self._skip(len(samples))
            elif len(samples):
                check_mono(samples, "chunk")
                if not all_finite(samples):  # sources clean samples; this guards against any that do not
                    samples = np.where(np.isfinite(samples), samples, np.float32(0.0))
                frames_before = st.frames
                self._queue(self.features.push_finite(samples), self.pitch.push(samples))
                if self._ready():
                    self._answer(chunk, t_took, self.features.pending_samples)
                if stale:
                    st.caught_up += st.frames - frames_before
                self._load.add((time.perf_counter() - t_took) * self.sr / len(samples))
        except Exception as e:  # one bad chunk must not end the stream
            st.chunk_errors += 1
            st.last_error = st.last_chunk_error = f"chunk {st.chunks}: {type(e).__name__}: {e}"
        self._maybe_status()

    def flush(self) -> None:
        """The end of a finite stream: the frames still waiting for the pitch tracker's look-ahead and the
        model's are answered (silence after the end)."""
        k = self.stepper.lookahead
        self._queue(np.zeros((0, self.stepper.info.features.n_mels), np.float32), self.pitch.flush())
        if k:
            sil = np.full((k, self.stepper.info.features.n_mels), SILENCE_LOG, np.float32)
            self._queue(sil, [(0.0, 0.0)] * k)
        if self._ready():
            self._answer(None, time.perf_counter(), 0)

    def _queue(self, mel: np.ndarray, pitches: list[tuple[float, float]]) -> None:
        self._mel_wait.extend(mel)
        self._pitch_wait.extend(pitches)

    def _ready(self) -> int:
        return min(len(self._mel_wait), len(self._pitch_wait))

    def _can_catch_up(self, lag_s: float, t_took: float) -> bool:
        """Whether a backlog of ``lag_s`` seconds is answered within CATCH_UP_FRAMES frame periods at the
        recent pace (False before any chunk was timed), and the stale chunks answered since the last fresh
        one took no longer than that: under a lasting overload the pace misleads (the chunks between
        preemptions are quick), and the engine then skips to the newest audio instead of staying behind."""
        pace = self._load.percentile(50)  # the median: a chunk that a pause of the machine hit does not count
        budget = CATCH_UP_FRAMES / self.fps
        if not (math.isfinite(pace) and lag_s * pace <= budget):
            return False
        if self._catching_up_since is None:
            self._catching_up_since = t_took
        return t_took - self._catching_up_since <= budget

    def _skip(self, n_samples: int) -> None:
        n = int(round(n_samples / self.hop))
        self.frame_offset += n
        self.stats.dropped += n
        self.onsets.gap()

    # ------------------------------------------------------------ per frame
    def _answer(self, chunk, t_took: float, tail_samples: int) -> None:
        """Answer the waiting frames that have both their mel frame and their pitch, one step each."""
        n = self._ready()
        mel, pitches = self._mel_wait[:n], self._pitch_wait[:n]
        del self._mel_wait[:n], self._pitch_wait[:n]
        waiting = len(self._mel_wait)  # mel frames after these (the pitch tracker's look-ahead)
        k, hop = self.stepper.lookahead, self.hop
        if chunk is not None:
            end_s, t_hand = float(chunk.media_time), float(chunk.t_handover)
        stats, smoother, scale = self.stats, self.smoother, self.scale
        detect, ring, hold, pring = self.onsets.push, self._onset_ring, self.held.push, self._pitch_ring
        decode, step, row = self.decoder.push, self.stepper.step_frame, self._fingering
        prev, prev_views = self._prev_heads, self._prev_views
        none_s, none_p, none_f = L.NONE["string"], L.NONE["position"], L.NONE["finger"]
        n_bow = L.N_CLASSES["bow"]
        for i in range(n):
            f_in = self._frames_in  # input frame of this step
            self._frames_in += 1
            slot = f_in % (k + 1)
            ring[slot] = detect(mel[i])
            pring[slot] = pitches[i]
            f0, conf = pring[(f_in - k) % (k + 1)]  # the pitch of the frame the step describes: k frames ago
            if f_in < k:
                s_code, p_code, f_code = none_s, none_p, none_f
            else:
                s_code, p_code, f_code = decode(f0, conf, prev_views)
            fingering_row(s_code, p_code, f_code, row[0])
            joints, heads = step(mel[i], row)
            prev[...] = heads
            if f_in < k:
                continue
            f = f_in - k + self.frame_offset  # the frame it describes, in stream numbering
            if chunk is not None:
                # media time of the frame's last sample: the chunk's end minus what came after it
                time_s = end_s - (tail_samples + (waiting + n - 1 - i + k) * hop) / self.sr
            else:  # flushed frames of a finished file
                time_s, t_hand = (f + 1) / self.fps, t_took
            if smoother is not None:
                joints = smoother(joints, time_s)
            if scale != 1.0:
                joints = joints * scale
            bow = int(heads[0, :n_bow].argmax())
            code_rows = [bow, s_code, f_code, p_code]
            codes = np.array(code_rows, np.int8)
            conf4 = np.array([heads[0, bow], heads[1, s_code], heads[2, f_code], heads[3, p_code]],
                             np.float32)
            heard = ring[(f_in - k) % (k + 1)]  # the onset decision of the frame it describes: k frames ago
            onset = heard or self._onset_pending
            frame = Frame(f, time_s, joints, codes, conf4, heads, onset, t_hand, hold(code_rows, heard),
                          float(f0), float(conf))
            self.current = frame
            stats.frames += 1
            slot = int(math.floor(f * self.rate / self.fps + 1e-9))
            if slot != self._last_sent_slot:
                self._last_sent_slot = slot
                self._onset_pending = False
                self._emit(frame)
            else:
                self._onset_pending = onset
            t_sent = time.perf_counter()
            latency = 1000.0 * (t_sent - t_hand)
            stats.latency.add(latency)
            stats.compute.add(1000.0 * (t_sent - t_took))
            stats.recent_latency.add(latency)

    def _emit(self, frame: Frame) -> None:
        self.stats.sent += 1
        for sink in self.sinks:
            try:
                sink(frame)
            except Exception as e:  # a sink's failure is counted, the others still get the frame
                self.stats.sink_errors += 1
                self.stats.last_error = f"sink {getattr(sink, '__name__', type(sink).__name__)}: " \
                                        f"{type(e).__name__}: {e}"

    def _maybe_status(self) -> None:
        now = time.perf_counter()
        if now >= self._next_status:
            self._next_status = now + STATUS_PERIOD_S
            if self.on_status is not None:
                try:
                    self.on_status(self)
                except Exception as e:
                    self.stats.sink_errors += 1
                    self.stats.last_error = f"status: {type(e).__name__}: {e}"

    # ------------------------------------------------------------ reports
    def fps_now(self) -> float:
        el = time.perf_counter() - self.stats.started
        return self.stats.frames / el if el > 0 else 0.0
