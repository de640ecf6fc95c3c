"""``syncviolin bench``: the engine's speed and latency on this machine, measured.

Prints and writes ``bench.json`` and ``latency_histogram.png`` to ``--out``. Every run measures the pitch
tracker's, the fingering decoder's and the vmc profile's own cost per frame (``vmc``: retargeting, the
props and encoding the VMC bundles, p50/p99 µs and the share of real time), then:

1. *step cost*: the model alone, one frame per call, one onnxruntime thread
   (p50/p99 per frame);
2. *end-to-end replay latency* (DESIGN.md §10) over ``--seconds`` of paced
   replay of the shipped demo (looped), OSC sent to a local receiver: p50,
   p95, p99, max, and the per-frame compute p50/p99 of the same run, with the
   dropped frames;
3. *real-time factor on one core*: the whole engine unpaced (features, model,
   smoothing, OSC encoding and sending) pinned to one CPU, wall time / audio
   time, with the OSC going to a local receiver that sleeps between
   datagrams (as Unity's, TouchDesigner's and Pd's do); beside it, passes
   taken in turn with the same one sent to a receiver that polls (never
   sleeps), with no OSC at all, and with a vmc destination beside the frame
   one (what driving an avatar adds). Waking a sleeping process on another
   CPU is work the sender's CPU does once per frame (on a virtual machine an
   expensive one); the difference between the first two passes is that cost;
4. *concurrent streams*: N independent engine processes (one thread each),
   loaded first and then replaying in real time together; N is doubled,
   then refined, up to
   ``--max-streams``; a stream keeps real time when it answers and sends
   every frame of its replay and skips none to catch up (its worst p99
   latency is printed beside);
5. *the machine's floor*: a bare loop that sleeps to each 1/60 s tick and
   does nothing else, over ``--floor-seconds``: how late it wakes (p50, p95,
   p99, max, share of ticks more than 5 ms late). No engine can answer a
   frame sooner than its process is woken; on a shared virtual machine this
   floor, not the engine, sets the latency tail;
6. *response latency*: on the demo, whose bowing and notes are known, the
   media-time delay from each true bow change and note onset to the first
   streamed frame that shows it (within 0.5 s; a bow change the stream
   already showed the frame before is counted apart, not as 0 ms), to which
   the engine's end-to-end latency adds; and the other side, how many bow
   changes the stream sent, and its note events matched one to one with the
   true onsets within ±50 ms (precision, recall, F1), since a stream that
   fired on every frame would "detect" every change.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from models import labels as L

from . import events as EV
from . import onsets as ON
from .fingering import fingering_row
from .pitch import PitchStream
from .stats import Histogram

DEMO = Path(__file__).resolve().parent / "demo"
DEMO_AUDIO = DEMO / "demo.ogg"
DEMO_TRUTH = DEMO / "demo_truth.npz"
RESPONSE_WINDOW_S = 0.5
STARTUP_TIMEOUT_S = 120.0  # s, the concurrent-streams bench waits this long for its processes to load


_DRAIN_CODE = """
import socket, sys, threading
POLL = {poll}
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
s.bind(("127.0.0.1", 0))
s.setblocking(False) if POLL else s.settimeout(0.2)
print(s.getsockname()[1], flush=True)
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
n = nbytes = 0
while not stop.is_set():
    try:
        nbytes += len(s.recv(65536))
        n += 1
    except OSError:  # nothing yet (a timeout, or nothing to read when polling)
        pass
print(n, nbytes, flush=True)
"""


class Drain:
    """A local UDP receiver in its own process that counts datagrams (the far end of the bench's OSC).

    A process of its own, as a real receiver (Unity, TouchDesigner) is: a
    receiving thread inside the engine's interpreter would compete with it for
    the GIL and add its waits to the measured latency.

    ``polling``: the receiver never sleeps (a non-blocking receive in a busy
    loop, one CPU at 100 %), so a datagram never has to wake it.
    """

    def __init__(self, polling: bool = False) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", _DRAIN_CODE.format(poll=bool(polling))],
                                     stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.port = int(self.proc.stdout.readline())
        self.count = 0
        self.bytes = 0

    def close(self) -> None:
        """Stop the receiver and read its counts."""
        if self.proc.poll() is not None:
            return
        out, _ = self.proc.communicate("", timeout=10)
        parts = out.split()
        if len(parts) >= 2:
            self.count, self.bytes = int(parts[0]), int(parts[1])


def _engine(model: Path, sinks, *, threads: int, max_lag_s):
    from .engine import Engine
    from .smoothing import joint_filter
    from .stepper import Stepper

    st = Stepper(model, threads=threads)
    return Engine(st, sinks, smoother=joint_filter(st.fps), max_lag_s=max_lag_s)


def _osc_sink(port: int, vmc: bool = False):
    """The frame profile to the local receiver on ``port`` (with ``vmc``: and the vmc profile to it too)."""
    from .osc import Destination, OscOutput, OscSink

    dests = [Destination.parse(f"127.0.0.1:{port}")] + ([Destination.parse(f"127.0.0.1:{port}/vmc")] if vmc
                                                        else [])
    out = OscOutput(dests, profile="frame", coords="zup")
    return out, OscSink(out)


def step_cost(model: Path, frames: int = 3000, threads: int = 1, stepper=None) -> dict:
    from models.features import logmel

    from .capture import model_rate_audio
    from .stepper import Stepper

    st = stepper if stepper is not None else Stepper(model, threads=threads)
    mel = logmel(model_rate_audio(DEMO_AUDIO).astype(np.float64), st.info.features)
    mel = np.concatenate([mel] * (frames // len(mel) + 1))[:frames]
    h = Histogram()
    none = fingering_row(L.NONE["string"], L.NONE["position"], L.NONE["finger"])[None]
    for i in range(frames):
        t0 = time.perf_counter()
        st.step(mel[i : i + 1], none)
        h.add(1000 * (time.perf_counter() - t0))
    return h.summary()


def pitch_cost(pitch: PitchStream, seconds: float = 10.0) -> dict:
    """µs per frame of the pitch tracker on the demo's audio, one frame at a time (p50, p99)."""
    from .capture import model_rate_audio

    x = model_rate_audio(DEMO_AUDIO)[: int(seconds * pitch.sample_rate)]
    pitch.reset()
    us = []
    for i in range(0, len(x) - pitch.hop + 1, pitch.hop):
        t0 = time.perf_counter()
        pitch.push(x[i : i + pitch.hop])
        us.append(1e6 * (time.perf_counter() - t0))
    return {"p50": round(float(np.percentile(us, 50)), 1), "p99": round(float(np.percentile(us, 99)), 1)}


def decoder_cost(stepper, seconds: float = 10.0) -> dict:
    """µs per frame of the fingering decoder (the engine's settings) on what the engine hears in the demo's
    first ``seconds``: its pitch and the model's posteriors, recorded once, then decoded frame by frame."""
    from .capture import model_rate_audio
    from .engine import Engine
    from .fingering import FingeringDecoder
    from .record import Recorder
    from .sources import Chunk

    rate, hop = stepper.info.sample_rate, stepper.info.features.hop
    x = model_rate_audio(DEMO_AUDIO)[: int(seconds * rate)]
    rec = Recorder()
    Engine(stepper, [rec], max_lag_s=None).run(
        (Chunk(x[i : i + hop], 0.0, (i + hop) / rate) for i in range(0, len(x) - hop + 1, hop)), flush=True)
    a = rec.arrays(stepper.fps)
    post = [{h: a[f"post_{h}"][t] for h in L.HEADS} for t in range(len(a["pitch_hz"]))]
    dec = FingeringDecoder(stepper.fps)
    us = []
    for t in range(1, len(post)):
        f0, conf, p = float(a["pitch_hz"][t]), float(a["pitch_confidence"][t]), post[t - 1]
        t0 = time.perf_counter()
        dec.push(f0, conf, p)
        us.append(1e6 * (time.perf_counter() - t0))
    return {"p50": round(float(np.percentile(us, 50)), 1), "p99": round(float(np.percentile(us, 99)), 1),
            "decoded_share": round(dec.decoded / max(len(us), 1), 3)}


def vmc_cost(stepper, seconds: float = 10.0) -> dict:
    """µs per frame of what a vmc destination adds (p50, p99 over the frames the engine gives for the demo's
    first ``seconds``, one frame at a time as the OSC output calls them): the retargeting
    (:func:`models.humanoid.bone_locals`), the props (:func:`models.instrument.props`, which the frame
    profile needs too) and the encoding of the 4 VMC bundles, each and in all."""
    from models import humanoid as HU
    from models import instrument as INS

    from .capture import model_rate_audio
    from .engine import Engine
    from .osc import VmcEncoder
    from .record import Recorder
    from .sources import Chunk

    rate, hop = stepper.info.sample_rate, stepper.info.features.hop
    x = model_rate_audio(DEMO_AUDIO)[: int(seconds * rate)]
    rec = Recorder()
    stepper.reset()
    Engine(stepper, [rec], max_lag_s=None).run(
        (Chunk(x[i : i + hop], 0.0, (i + hop) / rate) for i in range(0, len(x) - hop + 1, hop)), flush=True)
    joints = np.asarray(rec.arrays(stepper.fps)["joints"], np.float64)
    enc = VmcEncoder()
    HU.warm_up()
    INS.props(joints[0])
    us: dict[str, list[float]] = {"retarget": [], "props": [], "encode": [], "all": []}
    for t, j in enumerate(joints):
        t0 = time.perf_counter()
        bones = HU.bone_locals(j)
        t1 = time.perf_counter()
        props = INS.props(j)
        t2 = time.perf_counter()
        enc.encode((t + 1) / stepper.fps, bones, props)
        t3 = time.perf_counter()
        for k, v in (("retarget", t1 - t0), ("props", t2 - t1), ("encode", t3 - t2), ("all", t3 - t0)):
            us[k].append(1e6 * v)
    out: dict[str, Any] = {k: {"p50": round(float(np.percentile(v, 50)), 1),
                               "p99": round(float(np.percentile(v, 99)), 1)} for k, v in us.items()}
    out["frames"] = len(joints)
    out["share_of_real_time"] = round(out["all"]["p50"] * 1e-6 * stepper.fps, 4)  # p50 µs × fps
    return out


def paced_replay(model: Path, seconds: float, threads: int = 1, ready: Callable[[], None] | None = None,
                 port: int | None = None) -> tuple[dict, np.ndarray]:
    """Paced replay of the looped demo for ``seconds``; returns the stats and the per-frame latencies (ms).

    ``ready``: called once the engine is loaded and warmed up, just before the
    replay's clock starts (the concurrent-streams bench waits there for all).
    ``port``: send the OSC to this local receiver (default: a :class:`Drain` of
    its own, whose count is returned as ``received_datagrams``).
    """
    from .engine import prepare_for_realtime
    from .sources import FileSource

    drain = Drain() if port is None else None
    out, sink = _osc_sink(drain.port if drain is not None else int(port or 0))
    lat: list[float] = []

    class Probe:
        __name__ = "probe"

        def __call__(self, frame) -> None:
            lat.append(1000 * (time.perf_counter() - frame.t_handover))

    eng = _engine(model, [sink, Probe()], threads=threads, max_lag_s=0.25)
    src = FileSource(DEMO_AUDIO, paced=True, loop=True, duration=None)
    if ready is not None:
        ready()
    prepare_for_realtime()
    stop = threading.Timer(seconds, eng.stop)
    stop.start()
    try:
        eng.run(src.chunks())
    finally:
        stop.cancel()
        src.close()
        out.close()
        if drain is not None:
            time.sleep(0.3)
            drain.close()
    st = eng.stats.to_json()
    st["received_datagrams"] = drain.count if drain is not None else None
    st["seconds"] = seconds
    return st, np.array(lat)


# realtime_factor's far ends; the first gives `rtf`; "vmc": the sleeping one gets the vmc profile too
RTF_RECEIVERS = ("sleeping", "polling", "none", "vmc")
RTF_WARM_UP_S = 5.0  # s of audio streamed, untimed, before each timed pass


def _pin(pid: int, cpus: set[int]) -> None:
    if hasattr(os, "sched_setaffinity") and cpus:
        try:
            os.sched_setaffinity(pid, cpus)
        except OSError:
            pass


def _cpu_times(cpu: int) -> list[int] | None:
    """The kernel's time counters of one CPU (/proc/stat, USER_HZ ticks: user nice system idle iowait irq
    softirq steal …), or None where there is no /proc/stat."""
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith(f"cpu{cpu} "):
                    return [int(v) for v in line.split()[1:]]
    except OSError:
        pass
    return None


SOFTIRQ = 6  # index of the softirq counter in a /proc/stat cpu line


def realtime_factor(model: Path, repeats: int = 5, threads: int = 1) -> dict:
    """Unpaced engine over the demo ``repeats`` times per far end, pinned to one CPU: wall / audio time.

    Passes are taken in turn for each of :data:`RTF_RECEIVERS`: OSC to a
    local receiver that sleeps between datagrams, the same OSC to one that
    polls, no OSC, and the OSC to the sleeping receiver with the vmc profile
    beside it (a second destination on the same receiver: what driving an
    avatar adds). ``rtf`` is the median pass of the first (a pass is ~2 s,
    so one pause of the virtual machine moves a single pass, not the figure)
    with its ``passes``; ``by_receiver`` has every far end's median and passes,
    and the share of the engine's CPU that the kernel spent in software
    interrupts during them (``softirq_share``, from /proc/stat; None where
    not pinned or not Linux): on the loopback interface a datagram is
    delivered, and a sleeping receiver woken, there.
    The receivers run on the other CPUs.
    """
    from .engine import prepare_for_realtime
    from .sources import FileSource

    sleeping = Drain()  # started before pinning: the receiver is another program, on another core
    old = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    _pin(0, {min(old)} if old else set())
    pinned = bool(old) and os.sched_getaffinity(0) == {min(old)}
    others = old - {min(old)} if len(old) > 1 else old
    _pin(sleeping.proc.pid, others)
    sleeping_out, sleeping_sink = _osc_sink(sleeping.port)
    vmc_out, vmc_sink = _osc_sink(sleeping.port, vmc=True)
    eng = _engine(model, [], threads=threads, max_lag_s=None)
    prepare_for_realtime()  # as the command line streams
    passes: dict[str, list[float]] = {r: [] for r in RTF_RECEIVERS}
    cpu = min(old) if pinned else -1  # not pinned: no CPU's counters (_cpu_times gives None)
    ticks: dict[str, list[int]] = {r: [0, 0] for r in RTF_RECEIVERS}  # softirq, all
    audio_s, wall = 0.0, 0.0
    polling = polling_out = None
    try:
        for _ in range(repeats):
            for receiver in RTF_RECEIVERS:
                eng.sinks = {"sleeping": [sleeping_sink], "vmc": [vmc_sink]}.get(receiver, [])
                if receiver == "polling":
                    polling = Drain(polling=True)
                    _pin(polling.proc.pid, others)
                    polling_out, polling_sink = _osc_sink(polling.port)
                    eng.sinks = [polling_sink]
                eng.reset()  # a few seconds first: the far end and the machine settle to this pass
                warm = FileSource(DEMO_AUDIO, paced=False, duration=RTF_WARM_UP_S)
                eng.run(warm.chunks())
                warm.close()
                eng.reset()
                src = FileSource(DEMO_AUDIO, paced=False)
                c0 = _cpu_times(cpu)
                t0 = time.perf_counter()
                eng.run(src.chunks(), flush=True)
                took = time.perf_counter() - t0
                c1 = _cpu_times(cpu)
                if c0 is not None and c1 is not None:
                    ticks[receiver][0] += c1[SOFTIRQ] - c0[SOFTIRQ]
                    ticks[receiver][1] += sum(c1) - sum(c0)
                src.close()
                if polling is not None and polling_out is not None:
                    polling_out.close()
                    polling.close()
                    polling = polling_out = None
                audio = eng.stats.frames / eng.fps
                passes[receiver].append(took / audio)
                if receiver == RTF_RECEIVERS[0]:
                    wall += took
                    audio_s += audio
    finally:
        sleeping_out.close()
        vmc_out.close()
        sleeping.close()
        if polling_out is not None:  # a pass that raised midway: its receiver too
            polling_out.close()
        if polling is not None:
            polling.close()
        if pinned:
            _pin(0, old)
    by = {r: {"rtf": float(np.median(v)), "passes": v,
              "softirq_share": round(ticks[r][0] / ticks[r][1], 3) if ticks[r][1] else None}
          for r, v in passes.items()}
    return {"rtf": by[RTF_RECEIVERS[0]]["rtf"], "passes": passes[RTF_RECEIVERS[0]], "audio_s": audio_s,
            "wall_s": wall, "pinned_to_one_cpu": pinned, "by_receiver": by,
            "received_datagrams": sleeping.count}


def _stream_worker(model: str, seconds: float, result: str, go: str, port: int) -> None:
    """One stream of :func:`streams_ok`: load, say so (``result``.ready), wait for the ``go`` file, replay."""
    def ready() -> None:
        Path(result + ".ready").touch()
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not Path(go).exists() and time.monotonic() < deadline:
            time.sleep(0.01)

    st, _ = paced_replay(Path(model), seconds, ready=ready, port=port)
    Path(result).write_text(json.dumps(st))


def streams_ok(model: Path, n: int, seconds: float) -> tuple[bool, list[dict]]:
    """n engine processes replaying at once; True when every one answered every frame and dropped none.

    The processes load (imports, model, warm-up) first and start their
    replays together once all are loaded, so what is measured is n streams
    running side by side, not n interpreters starting at once. All send to
    one receiver process (as to one Unity or TouchDesigner instance).
    """
    drain = Drain()
    with tempfile.TemporaryDirectory() as tmp:
        procs = []
        go = Path(tmp) / "go"
        for i in range(n):
            res = Path(tmp) / f"{i}.json"
            code = ("import sys; from realtime.bench import _stream_worker; "
                    f"_stream_worker({str(model)!r}, {seconds}, {str(res)!r}, {str(go)!r}, {drain.port})")
            procs.append((subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.PIPE), res))
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline and not all(
                Path(str(res) + ".ready").exists() or p.poll() is not None for p, res in procs):
            time.sleep(0.05)
        time.sleep(0.5)  # the last loaded ones leave their warm-up
        go.touch()
        out: list[dict] = []
        for p, res in procs:
            _, err = p.communicate(timeout=seconds + STARTUP_TIMEOUT_S)
            if p.returncode or not res.exists():
                out.append({"error": err.decode(errors="replace")[-500:]})
            else:
                out.append(json.loads(res.read_text()))
    drain.close()
    # real time: every frame of the replay answered and sent, none skipped to catch up
    expect = int(seconds * 60) - 2
    ok = all("error" not in r and r["dropped"] == 0 and r["frames"] >= expect for r in out)
    return ok, out


def concurrent_streams(model: Path, max_streams: int, seconds: float = 20.0, log=print) -> dict:
    tried: dict[int, bool] = {}
    n, best = 1, 0
    while n <= max_streams:
        ok, res = streams_ok(model, n, seconds)
        tried[n] = ok
        worst = max((r.get("latency_ms", {}).get("p99") or 0) for r in res)
        drops = sum(r.get("dropped", 0) for r in res)
        log(f"bench: {n:>3} streams at once: {'real time' if ok else 'NOT real time'} "
            f"(worst p99 {worst:.2f} ms, dropped {drops})")
        if not ok:
            break
        best = n
        n = n * 2 if n < 16 else n + 8
    if best and n <= max_streams and not tried.get(n, True) and n - best > 1:
        # refine between the last success and the first failure
        lo, hi = best, n
        while hi - lo > max(1, lo // 8):
            mid = (lo + hi) // 2
            ok, _ = streams_ok(model, mid, seconds)
            log(f"bench: {mid:>3} streams at once: {'real time' if ok else 'NOT real time'}")
            lo, hi = (mid, hi) if ok else (lo, mid)
        best = lo
    return {"max_realtime_streams": best, "tried": tried, "seconds_each": seconds,
            "limit": max_streams, "cpus": os.cpu_count()}


def response_latency(model: Path) -> dict:
    """Delay (ms of media time) from true bow changes and note onsets in the demo to the streamed labels."""
    from .record import Recorder
    from .sources import FileSource

    rec = Recorder()
    eng = _engine(model, [rec], threads=1, max_lag_s=None)
    src = FileSource(DEMO_AUDIO, paced=False)
    eng.run(src.chunks(), flush=True)
    src.close()
    got = rec.arrays(eng.fps)
    with np.load(DEMO_TRUTH) as z:
        lab, fps = z["labels"], int(z["fps"])
        notes, cols = z["notes"], [str(c) for c in z["note_columns"]]
    T = min(len(lab), len(got["frame"]))
    win = int(RESPONSE_WINDOW_S * fps)
    bow_true = lab[:T, L.HEADS.index("bow")]
    bow_got = got["bow"][:T]
    none_bow = L.NONE["bow"]
    delays_bow = []
    n_bow = already = 0
    for t in range(1, T):
        if bow_true[t] != bow_true[t - 1] and bow_true[t] != none_bow and bow_true[t - 1] != none_bow:
            n_bow += 1
            if bow_got[t - 1] == bow_true[t]:  # the stream showed the new direction before it came
                already += 1
                continue
            # the first streamed change to the new direction
            hit = np.nonzero(bow_got[t : t + win] == bow_true[t])[0]
            if len(hit):
                delays_bow.append(1000 * hit[0] / fps)
    starts = notes[:, cols.index("start_s")]
    onset_frames = sorted({int(s * fps) for s in starts})  # frame t ends at (t + 1) / fps
    delays_on = []
    for f in onset_frames:
        if f >= T:
            continue
        hit = np.nonzero(got["onset"][f : f + win])[0]
        if len(hit):
            delays_on.append(1000 * hit[0] / fps)

    # the other side: the note events sent, matched one to one with the true onsets (±50 ms)
    on = ON.score([got["onset"][:T]], [ON.true_onsets(starts[starts < T / fps])], fps)

    def summ(d, n):
        return {"events": n, "detected": len(d), "median_ms": float(np.median(d)) if d else None,
                "p90_ms": float(np.percentile(d, 90)) if d else None}

    # the bow events sent (changes of the held bow), matched one to one with the labels' changes (±0.1 s)
    bow_ev = ON.score([EV.changes(got["held"][:T], "bow")], [EV.change_times(lab[:T], "bow", fps)], fps,
                      tol=EV.TOLERANCE_S)
    codes = np.stack([got[h] for h in L.HEADS], axis=1)[:T]
    bow_sent = int(EV.changes(codes, "bow")[1:].sum())  # changes of the frame codes after the first frame
    return {"bow_change": {**summ(delays_bow, n_bow), "shown_before": already, "changes_sent": bow_sent,
                           "events_sent": bow_ev["events"], "labelled_changes": bow_ev["true_onsets"],
                           "precision": bow_ev["precision"], "recall": bow_ev["recall"], "f1": bow_ev["f1"],
                           "tolerance_s": EV.TOLERANCE_S},
            "note_onset": {**summ(delays_on, len(onset_frames)), "events_sent": on["events"],
                           "precision": on["precision"], "recall": on["recall"], "f1": on["f1"],
                           "tolerance_s": ON.TOLERANCE_S},
            "window_s": RESPONSE_WINDOW_S, "lookahead_frames": eng.stepper.lookahead}


def wakeup_floor(seconds: float, fps: int = 60) -> tuple[dict, np.ndarray]:
    """Lateness (ms) of a bare loop woken at every 1/fps tick: what the OS and the machine add to any frame.

    Returns the summary and the per-tick lateness (ms).
    """
    late: list[float] = []
    t0 = time.perf_counter()
    for i in range(1, int(seconds * fps)):
        due = t0 + i / fps
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        late.append(1000 * (time.perf_counter() - due))
    ms = np.array(late)
    h = Histogram()
    h.add_many(ms)
    summary = {**h.summary(), "ticks": len(ms), "late_over_5ms": float(np.mean(ms > 5.0)) if len(ms) else 0.0,
               "seconds": seconds}
    return summary, ms


def plot_histogram(lat_ms: np.ndarray, path: Path, title: str, floor_ms: np.ndarray | None = None) -> bool:
    """The replay's per-frame latency; with ``floor_ms``, the bare loop's wake-up lateness beside it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(8, 4))
    top = max(2.0, float(np.percentile(lat_ms, 99.9)) * 1.2)
    bins = np.linspace(0, top, 80).tolist()
    ax.hist(lat_ms, bins=bins, color="#3b6ea5", label="engine: hand-over → sent, per frame")
    if floor_ms is not None and len(floor_ms):
        ax.hist(np.clip(floor_ms, 0, top), bins=bins, histtype="step", color="#e07b00", linewidth=1.5,
                label="machine floor: a bare loop's wake-up lateness, per tick")
    for q, c in ((50, "green"), (99, "red")):
        v = float(np.percentile(lat_ms, q))
        ax.axvline(v, color=c, ls="--", label=f"p{q} {v:.2f} ms")
    ax.set_xlabel("end-to-end latency per frame (ms): hand-over of the last sample → datagrams sent")
    ax.set_ylabel("frames")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


PARTS = ("step", "replay", "rtf", "streams", "floor", "response")  # run_bench's measurements, in order


class BenchPartsError(ValueError):
    """``only`` names no measurement, or one that :func:`run_bench` does not have."""


def run_bench(model: Path, *, seconds: float = 60.0, max_streams: int = 32, out: Path = Path("out/bench"),
              threads: int = 1, stream_seconds: float = 20.0, floor_seconds: float = 30.0, log=print,
              only: set[str] | None = None) -> dict:
    """Every measurement of :data:`PARTS` (or those in ``only``); prints them, writes bench.json (and the
    histogram when the replay ran)."""
    todo = set(PARTS) if only is None else set(only)
    if not todo or todo - set(PARTS):
        raise BenchPartsError(f"expected a comma-separated list of {', '.join(PARTS)}")
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"model": str(model), "machine": {"cpus": os.cpu_count()}}
    from .stepper import Stepper

    stepper = Stepper(model, threads=threads)
    res["weights"] = stepper.info.weights
    pitch = PitchStream(stepper.info.features)
    res["pitch"] = {"tracker": "YIN, causal (realtime.pitch)", "lookahead_ms": pitch.cfg.lookahead_ms,
                    "window_ms": 1000 * pitch.window / pitch.sample_rate, "cost_us": pitch_cost(pitch)}
    res["decoder"] = {"cost_us": decoder_cost(stepper)}
    res["vmc"] = {"cost_us": vmc_cost(stepper)}
    stepper.reset()
    hop, sr = stepper.info.features.hop, stepper.info.sample_rate
    res["algorithmic_latency_ms"] = 1000 * (hop + pitch.lookahead + stepper.lookahead * hop) / sr
    log(f"bench: model {model} ({res['weights']} weights); the pitch tracker looks "
        f"{pitch.cfg.lookahead_ms:g} ms past a frame ({res['pitch']['window_ms']:.0f} ms window, "
        f"{res['pitch']['cost_us']['p50']:.0f} µs a frame p50); algorithmic latency "
        f"{res['algorithmic_latency_ms']:.1f} ms (a hop, the pitch's and the model's look-ahead)")
    dc = res["decoder"]["cost_us"]
    log(f"bench: the fingering decoder: {dc['p50']:.0f} µs a frame p50, p99 {dc['p99']:.0f} "
        f"({100 * dc['decoded_share']:.0f} % of the demo's frames decoded among a heard note's placements)")
    vc = res["vmc"]["cost_us"]
    log(f"bench: the vmc profile, a frame: {vc['all']['p50']:.0f} µs p50, p99 {vc['all']['p99']:.0f} "
        f"(retarget {vc['retarget']['p50']:.0f}, props {vc['props']['p50']:.0f}, encoding the 4 bundles "
        f"{vc['encode']['p50']:.0f} µs p50): {vc['share_of_real_time']:.4f} of real time at "
        f"{stepper.fps} frames/s, before sending")
    if "step" in todo:
        res["step_ms"] = step_cost(model, threads=threads, stepper=stepper)
        log(f"bench: step cost (1 frame/call, {threads} thread): p50 {res['step_ms']['p50']:.3f} ms, "
            f"p99 {res['step_ms']['p99']:.3f} ms")
    lat = np.zeros(0)
    if "replay" in todo:
        log(f"bench: paced replay for {seconds:.0f} s …")
        st, lat = paced_replay(model, seconds, threads)
        res["replay"] = st
        L_ = st["latency_ms"]
        C_ = st["compute_ms"]
        log(f"bench: replay latency p50 {L_['p50']:.2f} p95 {L_['p95']:.2f} p99 {L_['p99']:.2f} "
            f"max {L_['max']:.2f} ms; compute per frame p50 {C_['p50']:.3f} p99 {C_['p99']:.3f} ms; "
            f"{st['frames']} frames, "
            f"{st['dropped']} dropped, {st['received_datagrams']} datagrams received")
    if "rtf" in todo:
        rf = res["realtime_factor"] = realtime_factor(model, threads=threads)
        by = rf["by_receiver"]
        log(f"bench: real-time factor on one core {rf['rtf']:.4f}, OSC to a sleeping local receiver (median "
            f"of {len(rf['passes'])} passes over the demo: {' '.join(f'{v:.4f}' for v in rf['passes'])}); "
            f"in turn with it: {by['polling']['rtf']:.4f} to a polling receiver, {by['none']['rtf']:.4f} "
            f"without OSC, {by['vmc']['rtf']:.4f} with a vmc destination beside the frame one (passes "
            f"{' '.join(f'{v:.4f}' for v in by['vmc']['passes'])})")
        if all(v["softirq_share"] is not None for v in by.values()):
            log("bench:   the engine's CPU in the kernel's software interrupts (loopback delivery, waking "
                "the receiver): " + ", ".join(f"{by[r]['softirq_share']:.1%} {r}" for r in RTF_RECEIVERS))
    if "streams" in todo:
        res["streams"] = concurrent_streams(model, max_streams, stream_seconds, log=log)
        log(f"bench: {res['streams']['max_realtime_streams']} streams in real time at once "
            f"(tried up to {max_streams})")
    floor_ticks = None
    if "floor" in todo:
        wf, floor_ticks = wakeup_floor(floor_seconds)
        res["wakeup_floor_ms"] = wf
        log(f"bench: the machine's floor, a bare loop woken every 1/60 s for {floor_seconds:.0f} s: "
            f"late by p50 "
            f"{wf['p50']:.2f} p95 {wf['p95']:.2f} p99 {wf['p99']:.2f} max {wf['max']:.1f} ms; "
            f"{100 * wf['late_over_5ms']:.1f} % of ticks more than 5 ms late")
    png = out / "latency_histogram.png"
    floor_title = f"; bare loop, {floor_seconds:.0f} s" if floor_ticks is not None else ""
    if len(lat) and plot_histogram(lat, png, f"paced replay, {seconds:.0f} s, {res['replay']['frames']} "
                                   f"frames{floor_title}", floor_ticks):
        res["histogram_png"] = str(png)
    if "response" in todo:
        res["response"] = response_latency(model)
        rb, ro = res["response"]["bow_change"], res["response"]["note_onset"]
        fmt = lambda v: "—" if v is None else f"{v:.0f}"  # noqa: E731
        log(f"bench: response to a bow change: median {fmt(rb['median_ms'])} ms media time "
            f"({rb['detected']}/{rb['events']} seen within {RESPONSE_WINDOW_S} s, "
            f"{rb['shown_before']} shown before they came; "
            f"{rb['changes_sent']} changes of the frame codes, {rb['events_sent']} bow events for "
            f"{rb['labelled_changes']} labelled changes, one to one within ±{1000 * EV.TOLERANCE_S:.0f} ms: "
            f"precision {rb['precision']:.2f}, recall {rb['recall']:.2f}); "
            f"to a note onset: median {fmt(ro['median_ms'])} ms ({ro['detected']}/{ro['events']}; "
            f"{ro['events_sent']} note events sent; one to one within ±{1000 * ON.TOLERANCE_S:.0f} ms: "
            f"precision {ro['precision']:.2f}, recall {ro['recall']:.2f}, F1 {ro['f1']:.2f})")
    (out / "bench.json").write_text(json.dumps(res, indent=2))
    log(f"bench: {out / 'bench.json'}" + (f", {png}" if "histogram_png" in res else ""))
    return res
