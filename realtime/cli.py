"""syncviolin: the real-time violin performance driver's command line.

Commands: ``run`` (live input), ``replay FILE`` (a file paced at wall-clock
time, or ``--fast``), ``infer FILE --out PRED.npz`` (the same engine,
unpaced, frames to a file), ``render TAKE --out VIDEO.mp4`` (a video of a take:
an audio file through the engine as ``infer`` runs it, or an infer, listen or
dataset npz), ``devices``, ``bench``. Errors found before
streaming (a bad file, device, model or OSC target) print one clear message
and exit with status 2; problems while streaming are counted and reported. An
input device that fails or disappears is waited for and reconnected by ``run``
(``--reconnect``, the default: :class:`realtime.sources.ReconnectingSource`);
with ``--no-reconnect`` (and in ``replay``, a file that fails) the input stops
with the error and the command exits with status 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import logging.handlers
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager, nullcontext
from datetime import datetime
from pathlib import Path

from models import labels as L
from models import skeleton as S

from .engine import MAX_LAG_S
from .errors import EngineError
from .events import HoldConfig
from .fingering import DecoderConfig
from .onsets import OnsetConfig
from .osc import VMC_PORT
from .pitch import PitchConfig, PitchStream
from .signals import stop_on_signals

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "pretrained" / "default.onnx"
DEFAULT_OSC = "127.0.0.1:9000"
HEIGHT_RANGE_M = (1.40, 2.20)  # --height: a plausible adult (the model's body and the rest pose are adults')
DEFAULT_HTTP = "127.0.0.1:8765"
RENDER_FPS = 30  # render's video frames per second
PREVIEW_INSTALL = ("pip install 'syncviolinist-rt[preview]' "
                   "(in a clone: .venv/bin/pip install -e '.[preview]')")
LOG_MAX_BYTES = 10 * 2**20  # --log-file's default size before it rotates
LOG_BACKUPS = 5  # … and how many rotated files are kept
LOG_FILE_STATUS_S = 60.0  # s, a status line into --log-file this often (when stderr does not get them)
LOG = logging.getLogger("syncviolin")  # run, replay, infer: stderr (and --log-file)
LOG_FILE = logging.getLogger("syncviolin.file")  # --log-file only (the status lines stderr does not get)


# ---------------------------------------------------------------- options
def _add_model(p: argparse.ArgumentParser, engine: bool = True) -> None:
    """The model options; with ``engine`` also the engine's own (height, smoothing, onsets, event holds)."""
    p.add_argument("--model", type=Path, default=None,
                   help=f"streaming model file (.onnx); default: the shipped {DEFAULT_MODEL.name}")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    if not engine:
        return
    p.add_argument("--height", type=float, default=None, metavar="M",
                   help="the avatar's height in metres (joints are scaled from the model's body)")
    p.add_argument("--no-smooth", action="store_true", help="turn the One Euro smoothing off")
    p.add_argument("--min-cutoff", type=float, default=None, help="One Euro minimum cutoff (Hz)")
    p.add_argument("--beta", type=float, default=None, help="One Euro speed coefficient")
    p.add_argument("--onset-delta", type=float, default=OnsetConfig.delta, metavar="LEVEL",
                   help=f"note-onset threshold above the recent flux, in log-mel units per band (default "
                        f"{OnsetConfig.delta:g}; higher: fewer onsets, for a noisy room)")
    p.add_argument("--bow-hold", type=float, default=HoldConfig.bow_ms, metavar="MS",
                   help=f"a new bow direction must hold this long before its event (default "
                        f"{HoldConfig.bow_ms:g} ms; within {HoldConfig.onset_window_ms:g} ms of a heard note "
                        f"onset {HoldConfig.bow_onset_ms:g} ms, or this if shorter; 0: an event on every "
                        "change of the frame codes)")
    p.add_argument("--string-hold", type=float, default=HoldConfig.string_ms, metavar="MS",
                   help=f"the same for a new string (default {HoldConfig.string_ms:g} ms; near an onset "
                        f"{HoldConfig.string_onset_ms:g} ms)")
    p.add_argument("--pitch-lookahead", type=float, default=PitchConfig.lookahead_ms, metavar="MS",
                   help=f"how far past a frame the pitch tracker may listen (0–50 ms, default "
                        f"{PitchConfig.lookahead_ms:g}; every frame then comes that much later)")
    p.add_argument("--a4", type=float, default=DecoderConfig.a4_hz, metavar="HZ",
                   help=f"the tuning the heard pitch is read against (default {DecoderConfig.a4_hz:g} Hz)")


def _add_output(p: argparse.ArgumentParser) -> None:
    p.add_argument("--osc", action="append", default=None, metavar="HOST:PORT[/PROFILE]",
                   help=f"OSC destination, repeatable; /frame, /joints or /vmc after it: that destination's "
                        f"own profile (e.g. 127.0.0.1:39539/vmc; a vmc destination may leave the port out: "
                        f"{VMC_PORT}) (default {DEFAULT_OSC}, with --profile vmc 127.0.0.1:{VMC_PORT})")
    p.add_argument("--profile", choices=("frame", "joints", "vmc"), default="frame",
                   help="OSC profile of the destinations that name none (DESIGN.md §9; default frame)")
    p.add_argument("--coords", choices=S.COORD_PRESETS, default=None,
                   help="coordinate preset of the frame and joints destinations (default zup; vmc is always "
                        "Unity axes)")
    p.add_argument("--rate", type=float, default=None, help="frames per second sent (default: the model fps)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--json-stats", type=Path, default=None, metavar="FILE",
                   help="write frames, drops, latency and compute percentiles and the OSC destinations' "
                        "books to FILE at exit")
    p.add_argument("--log-file", type=Path, default=None, metavar="PATH",
                   help="also log to PATH, each line with an ISO 8601 timestamp, rotated by size")
    p.add_argument("--log-max-bytes", type=_positive_int, default=LOG_MAX_BYTES, metavar="BYTES",
                   help=f"rotate --log-file at this size (default {LOG_MAX_BYTES})")
    p.add_argument("--log-backups", type=_count, default=LOG_BACKUPS, metavar="N",
                   help=f"rotated --log-file files kept, PATH.1 … PATH.N (default {LOG_BACKUPS}; 0: PATH is "
                        "emptied instead)")
    p.add_argument("--view", nargs="?", const=DEFAULT_HTTP, default=None, metavar="HOST:PORT",
                   help=f"also serve the live browser view (default {DEFAULT_HTTP})")
    p.add_argument("--stop-after", type=float, default=None, metavar="SECONDS",
                   help="stop after this much wall-clock time (e.g. a timed test of a looped replay)")
    p.add_argument("--max-lag", type=_max_lag, default=MAX_LAG_S, metavar="SECONDS",
                   help=f"skip audio handed over longer ago than this to catch up, counting its frames as "
                        f"dropped, unless the whole backlog takes under 4 frames to answer (after a pause of "
                        f"the machine; counted as caught up) (default {MAX_LAG_S:g}; 'inf': never skip, "
                        "every frame answered however late)")


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0 (or inf), got {text!r}")
    return v


def _whole_number(least: int) -> Callable[[str], int]:
    """An argparse type: a whole number ≥ ``least``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = least - 1
        if v < least:
            raise argparse.ArgumentTypeError(f"expected a whole number ≥ {least}, got {text!r}")
        return v
    return parse


_positive_int, _count = _whole_number(1), _whole_number(0)


def _max_lag(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number of seconds > 0 (or inf), got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="syncviolin", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="live input from a sound card")
    _add_model(p)
    _add_output(p)
    p.add_argument("--device", default=None, help="input device index or name (see `syncviolin devices`)")
    p.add_argument("--channel", type=int, default=None, help="input channel, 0-based (default: mix all)")
    p.add_argument("--samplerate", type=float, default=None, help="device rate (default: the device's)")
    p.add_argument("--blocksize", type=int, default=0, help="device block size (0: PortAudio chooses)")
    p.add_argument("--reconnect", action=argparse.BooleanOptionalAction, default=True,
                   help="when the input device fails or disappears, keep the engine running, report the "
                        "input as lost/waiting in /syncviolin/status and try the device again by name every "
                        "second, resuming with a new stream (default); --no-reconnect: the run ends with the "
                        "error, exit status 1")
    p = sub.add_parser("replay", help="replay a file at wall-clock pace (or --fast)")
    p.add_argument("file", type=Path)
    _add_model(p)
    _add_output(p)
    _add_file_options(p)
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--monitor", action="store_true", help="play the file through the sound card too")
    p.add_argument("--fast", action="store_true", help="unpaced: as fast as the machine goes")
    p = sub.add_parser("infer", help="the engine unpaced over a file → PRED.npz")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, required=True, metavar="PRED.npz")
    p.add_argument("--bvh", type=Path, default=None, metavar="TAKE.bvh",
                   help="also write the take as BVH (humanoid rotations, model fps, centimetres, Y up; "
                        "Blender: File > Import > Motion Capture)")
    _add_model(p)
    _add_file_options(p)
    p.add_argument("--quiet", action="store_true")
    p = sub.add_parser("render", help="a video of a take (audio file, or infer/listen/dataset .npz) → MP4")
    p.add_argument("file", type=Path, metavar="TAKE",
                   help="an audio file (run through the engine unpaced, as infer does) or an .npz that "
                        "infer, listen or the dataset builder wrote")
    p.add_argument("--out", type=Path, required=True, metavar="VIDEO.mp4")
    p.add_argument("--audio", type=Path, default=None, metavar="FILE",
                   help="the take's audio for an .npz (default: the sound in the file, or the audio file an "
                        "infer file names)")
    _add_model(p)
    _add_file_options(p)
    p.add_argument("--fps", type=float, default=None,
                   help=f"video frames per second (default {RENDER_FPS})")
    p.add_argument("--scale", type=float, default=1.0, help="resolution factor (1 = 1280x720 px)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    sub.add_parser("devices", help="list audio devices")
    p = sub.add_parser("view", help="draw the engine's OSC stream live in the browser")
    p.add_argument("--listen", default=DEFAULT_OSC, metavar="HOST:PORT",
                   help=f"OSC in, UDP (default {DEFAULT_OSC})")
    p.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help=f"the page (default {DEFAULT_HTTP}; 0.0.0.0:PORT lets other machines in)")
    p.add_argument("--coords", choices=S.COORD_PRESETS, default="zup", help="the sender's coordinate preset")
    p = sub.add_parser("listen", help="receive the OSC stream and record what arrived (.npz for the preview)")
    p.add_argument("--port", type=int, default=9000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--coords", choices=S.COORD_PRESETS, default="zup", help="the sender's coordinate preset")
    p.add_argument("--out", type=Path, required=True, metavar="STREAMED.npz")
    p.add_argument("--bvh", type=Path, default=None, metavar="TAKE.bvh",
                   help="also write what arrived as BVH at the end (the npz's frames, at --fps)")
    p.add_argument("--audio", type=Path, default=None, help="the replayed file (the preview's sound strip)")
    p.add_argument("--fps", type=int, default=60, help="the stream's frame rate")
    p.add_argument("--idle", type=_seconds, default=2.0,
                   help="stop after this long without datagrams (s; 'inf': only Ctrl-C or SIGTERM stop it)")
    p.add_argument("--wait", type=_seconds, default=60.0, help="give up if nothing arrives for this long (s)")
    p.add_argument("--checkpoint", type=_seconds, default=None, metavar="SECONDS",
                   help="also write the npz every SECONDS while recording (atomically: a kill leaves the "
                        "last checkpoint); it is always written at the end, on Ctrl-C, SIGTERM or an error")
    p.add_argument("--max-gap", type=_seconds, default=60.0, metavar="SECONDS",
                   help="frame numbers further than this from the stream's (in frames at --fps) are counted "
                        "as bad datagrams and not recorded (default 60)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--json-stats", type=Path, default=None, metavar="FILE",
                   help="write datagrams, frames, bad_datagrams and their first reasons to FILE at exit")
    p = sub.add_parser("bench", help="measure compute, latency, real-time factor and concurrent streams")
    _add_model(p, engine=False)  # bench measures the default engine settings
    p.add_argument("--seconds", type=float, default=60.0, help="paced replay length for the latency test")
    p.add_argument("--max-streams", type=int, default=32, help="most concurrent streams to try")
    p.add_argument("--stream-seconds", type=float, default=20.0, help="replay length of each parallel stream")
    p.add_argument("--floor-seconds", type=float, default=30.0,
                   help="how long to measure the machine's wake-up floor (a bare loop at 60 Hz)")
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="folder for bench.json and the PNG")
    p.add_argument("--only", default=None, metavar="PART,…",
                   help="run only these measurements: step, replay, rtf, streams, floor, response "
                        "(comma-separated; default: all)")
    return ap


def _add_file_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--start", type=float, default=0.0, help="start at this time in the file (s)")
    p.add_argument("--duration", type=float, default=None, help="play this many seconds")
    p.add_argument("--channel", type=int, default=None, help="file channel, 0-based (default: mix all)")


# ---------------------------------------------------------------- building blocks
def model_path(arg: Path | None) -> Path:
    if arg is not None:
        return arg
    if not DEFAULT_MODEL.is_file():
        raise EngineError(f"no default model at {DEFAULT_MODEL}; pass --model FILE.onnx "
                          "(export one with `python -m offline_train.training.export RUN --out FILE.onnx`)")
    return DEFAULT_MODEL


def make_engine(a, sinks, *, max_lag_s, on_status=None):
    from .engine import Engine
    from .smoothing import joint_filter
    from .stepper import Stepper

    if a.threads < 1:
        raise EngineError(f"--threads must be at least 1, got {a.threads}")
    check_height(a.height)
    stepper = Stepper(model_path(a.model), threads=a.threads)
    smoother = None
    if not a.no_smooth:
        try:
            smoother = joint_filter(stepper.fps, min_cutoff=a.min_cutoff, beta=a.beta)
        except ValueError as e:
            raise EngineError(str(e)) from e
    rate = getattr(a, "rate", None)
    if rate is not None and not 0 < rate <= stepper.fps:
        raise EngineError(f"--rate must be in (0, {stepper.fps}] frames/s, got {rate}")
    try:
        onsets = OnsetConfig(delta=a.onset_delta)
    except ValueError as e:
        raise EngineError(f"--onset-delta: {e}") from e
    try:
        hold = HoldConfig(bow_ms=a.bow_hold, string_ms=a.string_hold)
    except ValueError as e:
        raise EngineError(f"--bow-hold/--string-hold: {e}") from e
    try:
        pitch = PitchStream(stepper.info.features, PitchConfig(lookahead_ms=a.pitch_lookahead))
        decoder = DecoderConfig(a4_hz=a.a4)
    except ValueError as e:
        raise EngineError(f"--pitch-lookahead/--a4: {e}") from e
    return Engine(stepper, sinks, rate=rate, height_m=a.height, smoother=smoother, onsets=onsets,
                  event_hold=hold, max_lag_s=max_lag_s, pitch=pitch, decoder=decoder, on_status=on_status)


def check_height(height: float | None) -> None:
    """EngineError unless ``height`` (``--height``, metres) is a plausible adult's: :data:`HEIGHT_RANGE_M`."""
    lo, hi = HEIGHT_RANGE_M
    if height is not None and not lo <= height <= hi:
        raise EngineError(f"--height is the avatar's height in metres, an adult's {lo:.2f}–{hi:.2f}, got "
                          f"{height:g}" + (" (centimetres? give metres, e.g. 1.75)" if height > 100 * lo
                                           else ""))


def make_outputs(a):
    """The OSC output of ``--osc``: a hostname that does not resolve now is an error when it is the only
    destination (or all are such), else a warning, and it is resolved again every 10 s. Each destination
    has its own profile (``HOST:PORT/PROFILE``) or ``--profile``; ``--coords`` applies to the frame and
    joints destinations, so with vmc destinations only (always Unity axes) a ``--coords`` other than unity
    is an error, not silently ignored."""
    from .osc import RESOLVE_PERIOD_S, Destination, OscError, OscOutput

    default = f"127.0.0.1:{VMC_PORT}" if a.profile == "vmc" else DEFAULT_OSC
    try:
        dests = [Destination.parse(s, resolve=False, profile=a.profile) for s in (a.osc or [default])]
    except OscError as e:
        raise EngineError(str(e)) from e
    coords = getattr(a, "coords", None)
    if coords not in (None, "unity") and all((d.profile or a.profile) == "vmc" for d in dests):
        raise EngineError(f"--coords {coords}: VMC is always in Unity axes (left-handed, y up, z forward, "
                          "metres) and every destination here is vmc; leave --coords out (or give a frame or "
                          "joints destination beside it for the preset to apply to)")
    late = [d for d in dests if not d.resolved]
    if late and len(late) == len(dests):
        try:
            late[0].resolve()
        except OscError as e:  # the resolver's own words
            raise EngineError(f"{e}; expected a host that resolves (or another --osc destination "
                              "beside it)") from e
    for d in late:
        LOG.warning(f"OSC destination {d} does not resolve now; trying again every {RESOLVE_PERIOD_S:g} s "
                    "(the other destinations get every frame meanwhile)")
    return OscOutput(dests, profile=a.profile, coords=coords or "zup")


def make_viewer(a):
    """The in-engine browser view of --view, started (or None)."""
    if getattr(a, "view", None) is None:
        return None
    from .viewer import ViewerServer, exposure_warning, parse_hostport

    v = ViewerServer(*parse_hostport(a.view, "--view"),
                     hint="no frames from the engine (file ended? input stopped?)")
    v.start()
    LOG.info(f"view at {v.url}")
    warning = exposure_warning(v.host, v.port)
    if warning:
        LOG.warning(warning.removeprefix("syncviolin: ").removeprefix("warning: "))
    return v


# ---------------------------------------------------------------- logging
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class PlainFormatter(logging.Formatter):
    """stderr: ``syncviolin: [warning: |error: ]message``, one plain line (no time: a terminal does not need
    it, journald adds its own). Under systemd with stderr on the journal (``JOURNAL_STREAM``), each line
    starts with its sd-daemon priority (``<4>`` a warning, ``<3>`` an error), which journald reads."""

    def __init__(self, journal: bool = False) -> None:
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        kind = {logging.WARNING: "warning: ", logging.ERROR: "error: ", logging.CRITICAL: "error: "}
        line = f"syncviolin: {kind.get(record.levelno, '')}{record.getMessage()}"
        return f"<{_PRIORITY.get(record.levelno, 6)}>{line}" if self.journal else line


class IsoFormatter(logging.Formatter):
    """--log-file: ``2026-12-20T13:05:01.123+00:00 WARNING message`` (local time with its UTC offset)."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(message)s")

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:
        return datetime.fromtimestamp(record.created).astimezone().isoformat(timespec="milliseconds")


def _stderr_on_journal() -> bool:
    """Whether stderr is the journal's stream (systemd sets JOURNAL_STREAM to its ``device:inode``)."""
    want = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return want == f"{st.st_dev}:{st.st_ino}"


@contextmanager
def engine_logging(a):
    """The log of run, replay and infer: plain lines on stderr, and with ``--log-file`` the same lines with
    ISO 8601 timestamps in a file rotated at ``--log-max-bytes`` keeping ``--log-backups`` old ones
    (EngineError if it cannot be opened). Everything is taken down again at the end."""
    handlers: list[logging.Handler] = []
    err = logging.StreamHandler(sys.stderr)
    err.setFormatter(PlainFormatter(journal=_stderr_on_journal()))
    path = getattr(a, "log_file", None)
    file_handler = None
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            file_handler = logging.handlers.RotatingFileHandler(path, maxBytes=a.log_max_bytes,
                                                                backupCount=a.log_backups, encoding="utf-8")
        except OSError as e:
            raise EngineError(f"--log-file {path}: cannot open it for writing ({e.strerror or e}); expected "
                              "a file path in a writable directory") from e
        file_handler.setFormatter(IsoFormatter())
    old = (LOG.level, LOG.propagate, LOG_FILE.level, LOG_FILE.propagate)
    LOG.setLevel(logging.INFO)
    LOG_FILE.setLevel(logging.INFO)
    LOG.propagate = LOG_FILE.propagate = False
    handlers = [(LOG, err)] + ([(LOG, file_handler), (LOG_FILE, file_handler)] if file_handler else [])
    for logger, h in handlers:
        logger.addHandler(h)
    try:
        yield
    finally:
        for logger, h in handlers:
            logger.removeHandler(h)
        if file_handler is not None:
            file_handler.close()
        LOG.level, LOG.propagate, LOG_FILE.level, LOG_FILE.propagate = old


class StatusLine:
    """The one-line live status (a terminal: rewritten in place; else a line every 5 s, logged), the
    ``/syncviolin/status`` message and the viewer's status, once a second; a warning when an OSC
    destination starts failing and a line when it receives again; into ``--log-file`` a status line every
    :data:`LOG_FILE_STATUS_S` when stderr does not get them."""

    def __init__(self, quiet: bool, osc=None, source=None, viewer=None) -> None:
        self.quiet = quiet
        self.osc = osc
        self.source = source
        self.viewer = viewer
        self.tty = sys.stderr.isatty()
        self._last_line = 0.0
        self._last_file_line = -math.inf
        self.started = time.monotonic()
        self._failing: set[str] = set()  # the destinations failing at the last call
        self._on_screen = False  # a terminal line rewritten in place is showing (a log line goes below it)
        self._lost_unreported = False  # the input was lost since the last status (shown in the next one)

    def _log(self, level: int, message: str) -> None:
        if self._on_screen:
            print(file=sys.stderr)
            self._on_screen = False
        LOG.log(level, message)

    def input_state(self) -> str:
        """The source's state (``running``; a source may say ``waiting`` or ``lost``)."""
        return str(getattr(self.source, "state", "running") or "running")

    def input_changed(self, change) -> None:
        """A :class:`realtime.sources.InputChange` of ``run --reconnect``: one log line (a warning when the
        input is lost)."""
        if change.state == "lost":
            self._lost_unreported = True
            self._log(logging.WARNING, f"input lost: {change.reason}; trying again by name every "
                                       f"{getattr(self.source, 'retry_seconds', 1.0):g} s")
        elif change.state == "waiting":
            self._log(logging.INFO, "input waiting: looking for the device again")
        else:
            self._log(logging.INFO, f"input running again: {change.reason}")

    def _destinations(self, now: float) -> list[str]:
        """Log the destinations that started failing or recovered; the failing ones' short text."""
        if self.osc is None:
            return []
        shown = []
        for link in self.osc.links:
            if link.failing(now):
                shown.append(f"{link.name} {link.kind} {now - (link.failing_since or now):.0f} s")
                if link.name not in self._failing:
                    self._failing.add(link.name)
                    self._log(logging.WARNING, f"OSC destination {link.name} fails: {link.last_error} "
                                               "(the other destinations still get every frame)")
            elif link.name in self._failing:
                self._failing.discard(link.name)
                self._log(logging.INFO, f"OSC destination {link.name} receives again ({link.error_count} "
                                        "datagrams not sent so far)")
        return shown

    def __call__(self, engine) -> None:
        st = engine.stats
        p50, p99 = st.recent_latency.percentile(50), st.recent_latency.percentile(99)
        fps = engine.fps_now()
        now = time.monotonic()
        uptime, state = now - self.started, self.input_state()
        sent_state = state  # what the status message and the page say: every loss shows in one, however
        if self._lost_unreported:  # soon the source moved on (to waiting, or running again)
            sent_state, self._lost_unreported = "lost", False
        if self.osc is not None:
            self.osc.send_status(fps, p50, p99, st.dropped, uptime_s=uptime, input_state=sent_state,
                                 bad_blocks=st.chunk_errors)
        failing = self._destinations(now)
        if self.viewer is not None:
            books = {}
            if self.osc is not None:
                books = {"osc_errors": sum(k.error_count for k in self.osc.links), "failing": len(failing),
                         "destinations": " ".join(k.compact(now) for k in self.osc.links)}
            self.viewer.set_status(fps, p50, p99, st.dropped, uptime_s=uptime, input_state=sent_state,
                                   bad_blocks=st.chunk_errors, **books)
        cur = engine.current
        state_text = "—"
        if cur is not None:
            s, pos = int(cur.codes[1]), int(cur.codes[3])
            state_text = f"string {L.CLASSES['string'][s]:>4}  pos {L.CLASSES['position'][pos]:>4}"
        problems = st.chunk_errors + st.sink_errors + st.source_overflows
        osc_err = self.osc.stats["send_errors"] if self.osc is not None else 0
        line = (f"frame {cur.index if cur else 0:>7}  {fps:5.1f} fps  "
                f"latency p50 {p50:5.2f} p99 {p99:5.2f} ms  dropped {st.dropped}  "
                f"problems {problems + osc_err}  {state_text}")
        if state != "running":
            line += f"  input {state}: {getattr(self.source, 'reason', '')}"
        if failing:
            line += "  OSC failing: " + ", ".join(failing)
        if not self.quiet and not self.tty:
            if now - self._last_line >= 5.0:
                self._last_line = now
                LOG.info(line)
            return
        if not self.quiet:
            print("\r" + line, end="", file=sys.stderr, flush=True)
            self._on_screen = True
        if now - self._last_file_line >= LOG_FILE_STATUS_S:
            self._last_file_line = now
            LOG_FILE.info(line)

    def end(self) -> None:
        if not self.quiet and self.tty:
            print(file=sys.stderr)


def report(engine, a, source=None, osc=None) -> dict:
    """The exit summary: logged unless --quiet, and written to --json-stats."""
    st = engine.stats.to_json()
    if source is not None:
        for k in ("sanitized_samples", "clipped_samples", "overflows"):
            if hasattr(source, k):
                st[f"source_{k}"] = int(getattr(source, k))
        err = getattr(source, "error", None)
        if err:
            st["source_error"] = str(err)
        if hasattr(source, "losses"):  # run --reconnect
            st["input"] = {"state": source.state, "losses": int(source.losses),
                           "reconnects": int(source.reconnects), "last_loss": source.last_loss,
                           "reason": source.reason}
    if osc is not None:
        st["osc"] = osc.stats
    path = getattr(a, "json_stats", None)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(st, indent=2))
    if not getattr(a, "quiet", False):
        lat = st["latency_ms"]
        fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
        osc_text = f", {st['osc']['send_errors']} OSC" if osc is not None else ""
        LOG.info(f"{st['frames']} frames, {st['dropped']} dropped, {st['caught_up']} caught up, "
                 f"latency p50 {fmt(lat['p50'])} "
                 f"p99 {fmt(lat['p99'])} max {fmt(lat['max'])} ms, problems: {st['chunk_errors']} chunk, "
                 f"{st['sink_errors']} sink, {st['source_overflows']} overflow{osc_text}")
    if osc is not None:
        for d in st["osc"]["destinations"]:
            if d["errors"]:
                kinds = ", ".join(f"{n} {k}" for k, n in sorted(d["errors_by_kind"].items()))
                LOG.warning(f"OSC destination {d['destination']}: {d['sent']} datagrams sent, "
                            f"{d['errors']} not ({kinds}); last: {d['last_error']}")
    if st.get("source_error"):
        LOG.warning(f"the source stopped: {st['source_error']}")
    if st.get("input", {}).get("losses") and not getattr(a, "quiet", False):
        i = st["input"]
        LOG.info(f"input lost {i['losses']} time(s), back {i['reconnects']} time(s), {i['state']} at the end")
    return st


def stream(engine, source, status: StatusLine, *, flush: bool, stop_after: float | None = None) -> None:
    """Run the engine over the source in a worker thread; Ctrl-C, SIGTERM (or ``stop_after`` s) stop it
    cleanly: the engine ends, the source closes and the caller reports."""
    from .engine import prepare_for_realtime

    worker = threading.Thread(target=engine.run, args=(source.chunks(),), kwargs={"flush": flush},
                              name="syncviolin-engine", daemon=True)
    prepare_for_realtime()
    deadline = None if stop_after is None else time.perf_counter() + stop_after
    with stop_on_signals(threading.Event()) as stop:
        worker.start()
        try:
            while worker.is_alive() and not stop.is_set():
                worker.join(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.perf_counter())))
                if deadline is not None and time.perf_counter() >= deadline:
                    break
        except KeyboardInterrupt:  # a second signal while stopping (or one outside the main thread)
            pass
        finally:
            if worker.is_alive():
                engine.stop()
                source.close()
                worker.join(2.0)
            status.end()


# ---------------------------------------------------------------- commands
def serve(a, source, *, max_lag_s: float | None, flush: bool) -> int:
    """Stream ``source`` through the engine to the OSC outputs (and the viewer); report at the end."""
    from .osc import OscSink

    osc = None
    viewer = None
    try:
        osc = make_outputs(a)
        viewer = make_viewer(a)
        status = StatusLine(a.quiet, osc, source, viewer)
        if hasattr(source, "on_change"):  # run --reconnect: the input's changes are logged
            source.on_change = status.input_changed
        sinks = [OscSink(osc)] + ([viewer.sink] if viewer else [])
        engine = make_engine(a, sinks, max_lag_s=max_lag_s, on_status=status)
        if a.stop_after is not None and not a.stop_after > 0:
            raise EngineError(f"--stop-after must be a positive number of seconds, got {a.stop_after}")
        stream(engine, source, status, flush=flush, stop_after=a.stop_after)
    finally:
        source.close()
        if osc is not None:
            osc.close()
        if viewer is not None:
            viewer.close()
    st = report(engine, a, source, osc)
    # the input ended by itself with an error (a device that disappeared): exit status 1, so that a
    # supervisor (systemd's Restart=on-failure) starts the engine again
    return 1 if st.get("source_error") else 0


def cmd_replay(a) -> int:
    from .sources import FileSource, SourceError

    try:
        source = FileSource(a.file, paced=not a.fast, loop=a.loop, start=a.start, duration=a.duration,
                            channel=a.channel, monitor=a.monitor)
    except SourceError as e:
        raise EngineError(str(e)) from e
    return serve(a, source, max_lag_s=None if a.fast else a.max_lag, flush=not a.loop)


def cmd_run(a) -> int:
    from .sources import LiveSource, ReconnectingSource, SourceError

    device = a.device
    if isinstance(device, str) and device.isdigit():
        device = int(device)
    try:
        source: LiveSource | ReconnectingSource
        if a.reconnect:
            source = ReconnectingSource(device=device, channel=a.channel, samplerate=a.samplerate,
                                        blocksize=a.blocksize)
        else:
            source = LiveSource(device=device, channel=a.channel, samplerate=a.samplerate,
                                blocksize=a.blocksize)
    except SourceError as e:
        raise EngineError(str(e)) from e
    return serve(a, source, max_lag_s=a.max_lag, flush=False)


def check_writable(path: Path | None, flag: str, *, make_folder: bool = True) -> None:
    """EngineError now, before any work, when ``path`` cannot be written: a folder, a folder missing
    (made when ``make_folder``), or one where a file cannot be made (os.access says yes to root on a
    read-only mount, so a file is made and removed)."""
    if path is None:
        return
    if path.is_dir():
        raise EngineError(f"{flag} {path}: is a folder; expected a file path")
    folder = path.parent
    try:
        if make_folder:
            folder.mkdir(parents=True, exist_ok=True)
        elif not folder.is_dir():
            raise EngineError(f"{flag} {path}: folder {folder} does not exist")
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".syncviolin-"):
            pass
    except OSError as e:
        raise EngineError(f"{flag} {path}: cannot write it ({e.strerror or e}); expected a file path in a "
                          "writable folder") from e


def infer_file(a):
    """The engine unpaced over ``a.file`` ([--start, --start + --duration), --channel), every frame kept:
    returns (Recorder, engine, source); what ``infer`` and ``render`` of an audio file run."""
    from .record import Recorder
    from .sources import FileSource, SourceError

    try:
        source = FileSource(a.file, paced=False, start=a.start, duration=a.duration, channel=a.channel)
    except SourceError as e:
        raise EngineError(str(e)) from e
    rec = Recorder()
    engine = make_engine(a, [rec], max_lag_s=None)
    try:
        engine.run(source.chunks(), flush=True)
    finally:
        source.close()
    return rec, engine, source


def cmd_infer(a) -> int:
    from .capture import write_take_bvh
    from .record import save_npz

    check_writable(a.bvh, "--bvh")
    rec, engine, source = infer_file(a)
    arrays = rec.arrays(engine.fps, audio_file=a.file)
    path = save_npz(a.out, arrays)
    bvh = None if a.bvh is None else write_take_bvh(a.bvh, arrays["joints"], engine.fps)
    report(engine, a, source)
    if not a.quiet:
        LOG.info(f"{len(rec)} frames → {path}" + ("" if bvh is None else f" and {bvh}"))
    return 0


def _check_render_output(out: Path) -> None:
    """An MP4 path that can be written, checked before any work (EngineError naming what is wrong)."""
    if out.suffix.lower() != ".mp4":
        raise EngineError(f"--out {out}: expected a .mp4 file (for a .png or .gif: python -m "
                          "offline_train.preview)")
    check_writable(out, "--out", make_folder=False)


def _preview_video():
    """realtime.preview.video, with what drawing needs installed (EngineError naming the install)."""
    try:
        import matplotlib  # noqa: F401
        import PIL  # noqa: F401
        import tqdm  # noqa: F401
    except ImportError as e:
        raise EngineError(f"render draws with matplotlib, pillow and tqdm, which are not installed ({e}); "
                          f"install them with: {PREVIEW_INSTALL}") from e
    from .preview import video

    return video


def cmd_render(a) -> int:
    video = _preview_video()
    from .preview.clip import clip_from_arrays, clip_range, load_clip

    if not a.file.is_file():
        raise EngineError(f"{a.file}: no such file; expected an audio file or an .npz from infer, listen or "
                          "the dataset builder")
    if a.audio is not None and not a.audio.is_file():
        raise EngineError(f"--audio {a.audio}: no such file; expected the take's audio file")
    fps = RENDER_FPS if a.fps is None else a.fps
    if not 0 < fps <= 240:
        raise EngineError(f"--fps must be in (0, 240] frames per second, got {a.fps}")
    if not 0 < a.scale <= 4:
        raise EngineError(f"--scale must be in (0, 4] (1 = 1280x720 px), got {a.scale}")
    if a.duration is not None and not a.duration > 0:
        raise EngineError(f"--duration must be positive seconds, got {a.duration}")
    if a.start < 0:
        raise EngineError(f"--start must be >= 0 s, got {a.start}")
    _check_render_output(a.out)
    video._ffmpeg()  # found before any work
    if a.file.suffix.lower() == ".npz":
        clip = load_clip(a.file, a.audio)
        start, duration = a.start, a.duration
    else:  # an audio file: the engine over it, as infer runs it, then the drawing of its frames
        if a.audio is not None:
            raise EngineError("--audio is for an .npz take; an audio file is its own sound")
        rec, engine, source = infer_file(a)
        report(engine, a, source)
        if len(rec) == 0:
            raise EngineError(f"{a.file}: the engine answered no frames (the file is shorter than a frame)")
        clip = clip_from_arrays(rec.arrays(engine.fps, audio_file=a.file), a.file)
        del rec  # the clip holds what the drawing needs
        start, duration = 0.0, None
    start, end = clip_range(clip, start, clip.duration if duration is None else duration)  # end clamped
    if not clip.has_sound:
        LOG.warning(f"{a.file}: no sound ({clip.note}); the video has no audio (give --audio FILE)")
    progress = not a.quiet and sys.stderr.isatty()
    t0 = time.perf_counter()
    r = video.render_mp4(clip, a.out, start, end - start, fps=fps, scale=a.scale, progress=progress)
    took = time.perf_counter() - t0
    if not a.quiet:
        LOG.info(f"{r.n_frames} frames ({r.start:.2f}-{r.end:.2f} s at {fps:g} fps) → {r.path}, drawn and "
                 f"encoded in {took:.1f} s ({r.n_frames / max(took, 1e-9):.1f} frames/s)")
    return 0


def cmd_view(a) -> int:
    from .viewer import main_view

    return main_view(a.listen, a.http, a.coords)


def cmd_devices(a) -> int:
    from .sources import SourceError, list_devices

    try:
        print(list_devices())
    except SourceError as e:
        raise EngineError(str(e)) from e
    return 0


class ListenStatus:
    """``listen``'s live status line (a terminal: rewritten in place; else a line every 5 s)."""

    def __init__(self, writer) -> None:
        self.writer = writer
        self.tty = sys.stderr.isatty()
        self._last_line = -math.inf
        self._shown = False

    def __call__(self, cap) -> None:
        now = time.monotonic()
        if not self.tty and now - self._last_line < 5.0:
            return
        self._last_line = now
        line = f"syncviolin listen: {cap.status_text()}, checkpoints {self.writer.checkpoints}"
        print("\r" + line if self.tty else line, end="" if self.tty else "\n", file=sys.stderr, flush=True)
        self._shown = True

    def end(self) -> None:
        if self.tty and self._shown:
            print(file=sys.stderr)


def cmd_listen(a) -> int:
    from .capture import Capture, Writer, listen

    if not 1 <= a.port <= 65535:
        raise EngineError(f"--port must be in 1..65535, got {a.port}")
    if not 1 <= a.fps <= 1000:
        raise EngineError(f"--fps must be a frame rate in 1..1000, got {a.fps}")
    if a.audio is not None and not a.audio.is_file():
        raise EngineError(f"--audio {a.audio}: no such file; expected the replayed audio file")
    check_writable(a.bvh, "--bvh")
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    max_gap = a.max_gap * a.fps
    cap = Capture(a.coords, max_gap=int(min(max_gap, 2**32)), log=log)
    writer = Writer(a.out, a.fps, a.audio, log=log, bvh=a.bvh)
    status = None if a.quiet else ListenStatus(writer)
    failed: BaseException | None = None
    with stop_on_signals(threading.Event()) as stop:
        try:
            listen(a.port, host=a.host, coords=a.coords, idle_s=a.idle, wait_s=a.wait, log=log, cap=cap,
                   writer=writer, checkpoint_s=a.checkpoint, stop=stop, status=status)
        except Exception as e:  # whatever ends the recording, what arrived is written below
            failed = e
        finally:
            if status is not None:
                status.end()
        path = None if cap.span() is None else writer.final(cap)
        if a.json_stats is not None:
            a.json_stats.parent.mkdir(parents=True, exist_ok=True)
            a.json_stats.write_text(json.dumps({**cap.stats(), "checkpoints": writer.checkpoints}, indent=2))
        if path is None:
            if failed is not None:
                raise failed
            raise EngineError("no /syncviolin/joints frames were received; nothing written")
        also = "" if a.bvh is None else f" and {a.bvh}"
        print(f"syncviolin listen: {cap.frames()} frames → {path}{also}", file=sys.stderr)
        if failed is not None:
            print(f"syncviolin listen: stopped by an error; everything received is in {path}",
                  file=sys.stderr)
            raise failed
    return 0


def cmd_bench(a) -> int:
    from .bench import BenchPartsError, run_bench

    if a.seconds < 1 or a.max_streams < 1 or a.stream_seconds < 1 or a.floor_seconds < 1:
        raise EngineError("--seconds, --stream-seconds, --floor-seconds (≥ 1) and --max-streams (≥ 1) "
                          "must be positive")
    only = None if a.only is None else {p.strip() for p in a.only.split(",") if p.strip()}
    try:
        run_bench(model_path(a.model), seconds=a.seconds, max_streams=a.max_streams, out=a.out,
                  threads=a.threads, stream_seconds=a.stream_seconds, floor_seconds=a.floor_seconds,
                  only=only)
    except BenchPartsError as e:
        raise EngineError(f"--only {a.only!r}: {e}") from e
    return 0


COMMANDS = {"run": cmd_run, "replay": cmd_replay, "infer": cmd_infer, "render": cmd_render,
            "devices": cmd_devices, "listen": cmd_listen, "view": cmd_view, "bench": cmd_bench}


LOGGED = ("run", "replay", "infer", "render")  # the commands whose messages go through LOG (engine_logging)


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    logged = a.cmd in LOGGED
    try:
        with engine_logging(a) if logged else nullcontext():
            try:
                return COMMANDS[a.cmd](a)
            except EngineError as e:
                if not logged:
                    raise
                LOG.error(str(e))
                return 2
    except EngineError as e:
        print(f"syncviolin: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
