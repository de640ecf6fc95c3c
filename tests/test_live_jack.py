"""LiveSource through PortAudio's JACK host API, against a dummy JACK server (no sound card needed).

A ``jackd -d dummy`` server with a unique name runs per test group; ``jack_metro`` plays a click track
into it and is wired to the PortAudio client's input. PortAudio enumerates JACK only if the server is
up when it initialises, and the server is found by ``JACK_DEFAULT_SERVER``, so every live part runs in
a fresh subprocess (this file, run as a script) that prints one JSON line of results.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import pytest
from conftest import stop_process

REPO = Path(__file__).resolve().parents[1]
JACK_API = "JACK Audio Connection Kit"
RATE = 48000  # JACK server rate, Hz
PERIOD = 256  # JACK period, frames
BPM = 240  # metronome: a click every 0.25 s
CLICK_HZ = 1000.0
_names = itertools.count()

pytestmark = pytest.mark.integration


@dataclass
class Jack:
    name: str
    env: dict[str, str]
    proc: subprocess.Popen
    log: IO[str]


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} not installed (Debian/Ubuntu: apt install jackd2); the JACK test needs it")
    return path


def _ports(env: dict[str, str]) -> list[str]:
    """The server's ports; none while ``jack_lsp`` cannot get an answer (this machine pauses: try again)."""
    try:
        out = subprocess.run([_tool("jack_lsp")], env=env, capture_output=True, text=True, timeout=5)
    except subprocess.TimeoutExpired:
        return []
    return out.stdout.split("\n")


def _wait_port(env: dict[str, str], port: str, timeout: float = 20.0) -> None:
    t_end = time.monotonic() + timeout
    while port not in _ports(env):
        if time.monotonic() > t_end:
            raise TimeoutError(f"JACK port {port} did not appear in {timeout} s")
        time.sleep(0.05)


def _start_jack(tmp_path: Path) -> Jack:
    jackd = _tool("jackd")
    name = f"syncviolin-test-{os.getpid()}-{next(_names)}"
    env = dict(os.environ, JACK_DEFAULT_SERVER=name, JACK_NO_AUDIO_RESERVATION="1", PYTHONPATH=str(REPO))
    log = open(tmp_path / f"{name}.log", "w")  # lives as long as the server; closed by _stop_jack
    proc = subprocess.Popen(
        [jackd, "-n", name, "--no-realtime", "-d", "dummy", "-r", str(RATE), "-p", str(PERIOD)],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        _wait_port(env, "system:capture_1", timeout=20.0)
    except TimeoutError:
        proc.kill()
        proc.wait()
        log.close()
        text = (tmp_path / f"{name}.log").read_text()
        raise RuntimeError(f"jackd did not start; its log:\n{text}") from None
    return Jack(name, env, proc, log)


def _stop_jack(server: Jack) -> None:
    _stop(server.proc)
    server.log.close()


_stop = stop_process


@pytest.fixture(scope="module")
def jack(tmp_path_factory) -> Iterator[Jack]:
    server = _start_jack(tmp_path_factory.mktemp("jack"))
    metro = subprocess.Popen(
        [_tool("jack_metro"), "-n", "metro", "-b", str(BPM), "-f", str(CLICK_HZ), "-D", "20", "-A", "0.5"],
        env=server.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        _wait_port(server.env, f"metro:{BPM}_bpm")
        yield server
    finally:
        _stop(metro)
        _stop_jack(server)


def _child(jack: Jack, *args: str, timeout: float = 20.0) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, *args],
        env=jack.env, capture_output=True, text=True, timeout=timeout, cwd=REPO,
    )
    assert out.returncode == 0, f"child {args} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}"
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_capture_metronome(jack):
    """Clicks played into JACK arrive at 24 kHz, at wall-clock pace, with their period and pitch.

    The dummy server runs without real-time priority: on a loaded machine clients miss whole periods
    (xruns, which PortAudio flags as input overflows), so a click may come early and the rate may
    fall short, never exceed; with no xrun flagged both are exact.
    """
    r = _child(jack, "capture", f"metro:{BPM}_bpm", "2.5")
    assert r["error"] is None and r["samplerate"] == RATE
    assert abs(r["media_time"] * 24000 - r["n_out"]) < 300  # media time tracks the samples (resampler lag)
    assert r["median_handover_gap"] == pytest.approx(PERIOD / RATE, rel=0.25)
    period = 24000 * 60 // BPM
    gaps = np.array(r["click_gaps"])
    assert len(gaps) >= 5 and np.all(gaps <= period + 2), gaps  # nothing is ever added to a gap
    # a lost server period (an xrun: this machine pauses) shortens a gap by whole periods, nothing else
    per = PERIOD * 24000 // RATE
    lost = period - gaps
    assert np.all(np.abs(lost - per * np.round(lost / per)) <= 2), gaps
    assert np.any(np.abs(gaps - period) <= 2), gaps
    # model-rate samples per second of wall clock keep up with the frames the server delivered
    assert r["rate_out"] == pytest.approx(r["rate_in"] * 24000 / RATE, rel=0.01)
    assert 0.5 * 24000 < r["rate_out"] < 1.03 * 24000
    if r["device_overflows"] == 0:
        assert r["rate_out"] == pytest.approx(24000, rel=0.01) and np.all(gaps == period), r
    assert r["click_hz"] == pytest.approx(CLICK_HZ, abs=30)
    # the click's sharp onset rings through the band-limited resampler a little above its 0.5 (up to 0.554
    # measured here); a lost period cuts a click off, and that step rings more
    assert 0.45 <= r["peak"] <= (0.6 if r["device_overflows"] == 0 else 0.65), r
    assert r["ring_overflows"] == 0


def test_syncviolin_run_streams_live_input(jack, test_models, tmp_path):
    """The whole live path: PortAudio (JACK) → ring → features → model → OSC, from the command line."""
    r = _child(jack, "engine", f"metro:{BPM}_bpm", str(test_models[0]), str(tmp_path / "s.json"), "3",
               timeout=40)
    st = r["stats"]
    assert r["rc"] == 0, r
    assert 120 <= st["frames"] + st["dropped"] <= 190  # about 3 s at 60 fps
    assert st["chunk_errors"] == 0 and st["sink_errors"] == 0 and not st.get("source_error")
    assert r["joints"] >= st["sent"] - 5 and st["sent"] > 100
    assert 0 < st["latency_ms"]["p50"] < 50


def test_device_errors(jack):
    """Bad index, channel, rate and name are refused at start with a message pointing at the device list."""
    r = _child(jack, "errors")
    assert "no audio device 99" in r["index"]
    assert "channel 5 does not exist" in r["channel"] and "2 input channel" in r["channel"]
    assert "44100 Hz" in r["rate"] and "48000 Hz" in r["rate"]
    assert "no audio device" in r["name"]
    for key in ("index", "channel", "rate", "name"):
        assert "syncviolin devices" in r[key]
    assert JACK_API in r["devices"] and "system" in r["devices"]


def test_monitor_plays_what_the_engine_hears(jack, tmp_path):
    """File replay with monitor: its output, wired back into a live input, carries the file's tone."""
    r = _child(jack, "monitor", str(tmp_path / "tone.wav"))
    assert r["error"] is None
    assert r["tone_hz"] == pytest.approx(440.0, abs=2.0)
    assert r["tone_amp"] == pytest.approx(0.3, abs=0.03)


def test_server_vanishes(tmp_path):
    """Killing jackd mid-stream ends chunks() with `error` set; the process closes and exits cleanly."""
    server = _start_jack(tmp_path)
    try:
        child = subprocess.Popen(
            [sys.executable, __file__, "vanish"], env=server.env, cwd=REPO,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            line = child.stdout.readline()
            assert line.strip() == "streaming", line + child.stderr.read()
            _stop(server.proc)
            out, err = child.communicate(timeout=15)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
        assert child.returncode == 0, f"{out}\n{err}"
        r = json.loads(out.strip().splitlines()[-1])
        assert r["error"] and ("stopped" in r["error"] or "no audio" in r["error"]), r
        assert r["ended_after"] < 3.0
        assert r["closed_after"] < 2.0
    finally:
        _stop_jack(server)
        # the client could not unregister from the dead server: remove its semaphore (unique name)
        for leftover in Path("/dev/shm").glob(f"jack_sem.*_{server.name}_*"):
            leftover.unlink(missing_ok=True)


def _restart_jack(server: Jack, tmp_path: Path) -> Jack:
    """Start a server of the same name again (the clients find it by ``JACK_DEFAULT_SERVER``)."""
    for leftover in Path("/dev/shm").glob(f"jack_sem.*_{server.name}_*"):  # the dead clients' semaphores
        leftover.unlink(missing_ok=True)
    log = open(tmp_path / f"{server.name}.log", "a")
    proc = subprocess.Popen(
        [_tool("jackd"), "-n", server.name, "--no-realtime", "-d", "dummy", "-r", str(RATE),
         "-p", str(PERIOD)],
        env=server.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    _wait_port(server.env, "system:capture_1", timeout=20.0)
    return Jack(server.name, server.env, proc, log)


def test_run_reconnects_when_the_server_comes_back(test_models, tmp_path):
    """`syncviolin run` (reconnecting, the default) outlives its JACK server going away twice.

    The server is stopped and started again twice within one run. Before, during and after each
    loss the OSC stream is read: frames before; while the server is away /syncviolin/status says
    ``lost`` then ``waiting`` (and no frames come); after each return ``running`` again and frames
    whose numbers continue above the ones before, with finite joints. ``--json-stats`` counts the
    losses and the reconnects.
    """
    server = _start_jack(tmp_path)
    server.env["JACK_NO_START_SERVER"] = "1"
    stats = tmp_path / "s.json"
    child = subprocess.Popen(
        [sys.executable, __file__, "reconnect", str(test_models[0]), str(stats)], env=server.env, cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    marks: dict[str, float] = {}
    try:
        line = child.stdout.readline()
        assert line.strip() == "streaming", line + child.stderr.read()
        for k in (1, 2):
            time.sleep(2.0 if k == 1 else 3.0)
            _stop_jack(server)
            marks[f"stop{k}"] = time.monotonic()
            time.sleep(4.0)
            server = _restart_jack(server, tmp_path)
            marks[f"start{k}"] = time.monotonic()
        time.sleep(4.0)
        marks["end"] = time.monotonic()
        child.send_signal(signal.SIGINT)
        out, err = child.communicate(timeout=60)  # only bounds a hang: under load the exit took over 20 s
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        _stop_jack(server)
        for leftover in Path("/dev/shm").glob(f"jack_sem.*_{server.name}_*"):
            leftover.unlink(missing_ok=True)
    assert child.returncode == 0, f"{out}\n{err}"
    r = json.loads(out.strip().splitlines()[-1])
    assert r["rc"] == 0, err
    frames = [(t, f) for t, f, _ in r["frames"]]
    assert all(ok for _, _, ok in r["frames"]), "joints that are not finite"
    states = r["states"]  # (t, input state) of every /syncviolin/status

    def frames_in(t0: float, t1: float) -> list[int]:
        return [f for t, f in frames if t0 <= t < t1]

    def states_in(t0: float, t1: float) -> set[str]:
        return {s for t, s in states if t0 <= t < t1}

    before = frames_in(0.0, marks["stop1"])
    assert len(before) > 60, len(before)  # about 2 s at 60 fps
    spans = [(marks["stop1"], marks["start1"], marks["stop2"]),
             (marks["stop2"], marks["start2"], marks["end"])]
    last = max(before)
    t_last = max(t for t, _ in frames if t < marks["stop1"])
    for stop, start, nxt in spans:
        # the server is away: a loss is noticed within the stall time (2 s) and the status period (1 s),
        # then no frames, and the status says lost, then waiting
        away = states_in(stop + 3.0, start)
        assert away and away <= {"lost", "waiting"}, states_in(stop, start)
        assert "lost" in states_in(stop, start) and "waiting" in states_in(stop, start + 3.0)
        assert not frames_in(stop + 3.0, start)
        # back: running again, frames numbered above the ones before, in order, the numbers jumping by
        # about the time away (frame numbers keep counting time)
        after = frames_in(start, nxt)
        assert len(after) > 60, (len(after), states_in(start, nxt))
        assert "running" in states_in(start, nxt)
        assert after == sorted(after) and min(after) > last, (min(after), last)
        dt = min(t for t, f in frames if f == min(after)) - t_last
        assert 0.6 * dt * 60 <= min(after) - last <= 1.4 * dt * 60 + 60, (min(after) - last, dt)
        last, t_last = max(after), max(t for t, f in frames if f == max(after))
    st = json.loads(stats.read_text())
    assert st["input"]["losses"] == 2 and st["input"]["reconnects"] == 2, st["input"]
    assert st["input"]["state"] == "running" and "'system'" in st["input"]["last_loss"], st["input"]
    assert st["input_restarts"] == 2
    assert st["chunk_errors"] == 0 and st["sink_errors"] == 0 and not st.get("source_error")
    assert "input lost:" in err and "input running again:" in err, err


def test_run_no_reconnect_ends_when_the_server_goes(test_models, tmp_path):
    """`syncviolin run --no-reconnect`: the server going away ends the run with the error, status 1."""
    server = _start_jack(tmp_path)
    stats = tmp_path / "s.json"
    child = subprocess.Popen(
        [sys.executable, __file__, "reconnect", str(test_models[0]), str(stats), "--no-reconnect"],
        env=server.env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = child.stdout.readline()
        assert line.strip() == "streaming", line + child.stderr.read()
        time.sleep(1.0)
        _stop_jack(server)
        t_stop = time.monotonic()
        out, err = child.communicate(timeout=20)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        _stop_jack(server)
        for leftover in Path("/dev/shm").glob(f"jack_sem.*_{server.name}_*"):
            leftover.unlink(missing_ok=True)
    r = json.loads(out.strip().splitlines()[-1])
    assert r["rc"] == 1, err
    st = json.loads(stats.read_text())
    assert "'system'" in st["source_error"] and "input" not in st, st
    assert {s for _, s in r["states"]} == {"running"}
    assert max(t for t, _, _ in r["frames"]) < t_stop + 3.0


# ---- the live parts, run as a subprocess ---------------------------------------------------------------


def _jack_input(sd) -> int:
    """Index of the JACK input device PortAudio sees."""
    for d in sd.query_devices():
        if sd.query_hostapis(d["hostapi"])["name"] == JACK_API and d["max_input_channels"] > 0:
            return int(d["index"])
    raise RuntimeError(f"PortAudio sees no {JACK_API} input device:\n{sd.query_devices()}")


def _portaudio_ports(kind: str) -> list[str]:
    out = subprocess.run(["jack_lsp"], capture_output=True, text=True, timeout=5).stdout.split("\n")
    return sorted(p for p in out if p.startswith("PortAudio") and p.rsplit(":", 1)[-1].startswith(kind))


def _connect(src: str, dst: str) -> None:
    subprocess.run(["jack_connect", src, dst], check=True, timeout=5)


def _peak_hz(x, sr: float) -> float:
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), 16 * len(x)))
    return float(np.argmax(spec) * sr / (16 * len(x)))


def _capture(source_port: str, seconds: float) -> dict:
    import sounddevice as sd

    from realtime.sources import LiveSource

    src = LiveSource(_jack_input(sd), channel=0)
    src.start()
    _connect(source_port, _portaudio_ports("in")[0])
    chunks = []
    t0 = time.perf_counter()
    for c in src.chunks():
        chunks.append(c)
        if time.perf_counter() - t0 > seconds:
            break
    src.close()
    y = np.concatenate([c.samples for c in chunks])
    t = np.array([c.t_handover for c in chunks])
    n_after_first = sum(len(c.samples) for c in chunks[1:])
    loud = np.abs(y) > 0.05
    onsets = np.flatnonzero(loud[1:] & ~np.convolve(loud, np.ones(480), "full")[: len(loud) - 1].astype(bool))
    onsets = onsets[1:] + 1  # the first may be a click cut by the moment of connection
    first = int(onsets[0]) if len(onsets) else 0
    return {
        "error": src.error,
        "samplerate": src.samplerate,
        "n_out": int(len(y)),
        "rate_out": n_after_first / (t[-1] - t[0]),
        "rate_in": (chunks[-1].media_time - chunks[0].media_time) * src.samplerate / (t[-1] - t[0]),
        "media_time": chunks[-1].media_time,
        "median_handover_gap": float(np.median(np.diff(t))),
        "click_gaps": [int(g) for g in np.diff(onsets)],
        "click_hz": _peak_hz(y[first + 24 : first + 456], 24000.0),
        "peak": float(np.abs(y).max()),
        "ring_overflows": src.ring_overflows,
        "device_overflows": src.device_overflows,
    }


def _engine_run(source_port: str, model: str, stats: str, seconds: str) -> dict:
    """`syncviolin run` on the JACK input (the metronome wired in once the stream is up) to local OSC."""
    import socket
    import threading

    import sounddevice as sd

    from realtime import cli

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    got = []

    def receive():
        t_end = time.monotonic() + float(seconds) + 5
        while time.monotonic() < t_end:
            try:
                got.append(rx.recv(65536))
            except TimeoutError:
                continue

    def wire():
        t_end = time.monotonic() + 5
        while not _portaudio_ports("in") and time.monotonic() < t_end:
            time.sleep(0.05)
        _connect(source_port, _portaudio_ports("in")[0])

    threads = [threading.Thread(target=receive, daemon=True), threading.Thread(target=wire, daemon=True)]
    for t in threads:
        t.start()
    rc = cli.main(["run", "--device", str(_jack_input(sd)), "--channel", "0", "--model", model, "--quiet",
                   "--stop-after", seconds, "--osc", f"127.0.0.1:{rx.getsockname()[1]}",
                   "--json-stats", stats])
    return {"rc": rc, "stats": json.loads(Path(stats).read_text()),
            "joints": sum(1 for d in got if d.startswith(b"/syncviolin/joints\0"))}


def _errors() -> dict:
    import sounddevice as sd

    from realtime.sources import LiveSource, SourceError, list_devices

    idx = _jack_input(sd)
    out: dict = {"devices": list_devices()}
    cases = {
        "index": {"device": 99},
        "channel": {"device": idx, "channel": 5},
        "rate": {"device": idx, "samplerate": 44100},
        "name": {"device": "no such card anywhere"},
    }
    for key, kwargs in cases.items():
        try:
            LiveSource(**kwargs).close()
            out[key] = None
        except SourceError as e:
            out[key] = str(e)
    return out


def _monitor(path: str) -> dict:
    import sounddevice as sd
    import soundfile as sf

    from realtime.sources import FileSource, LiveSource

    t = np.arange(RATE * 3) / RATE
    sf.write(path, (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32), RATE)
    live = LiveSource(_jack_input(sd), channel=0)
    live.start()
    replay = FileSource(path, monitor=True, duration=1.5)
    it = replay.chunks()
    next(it)  # the monitor output is open now
    _connect(_portaudio_ports("out")[0], _portaudio_ports("in")[0])
    got = []
    t_end = time.perf_counter() + 1.2
    for c in live.chunks():
        got.append(c.samples)
        if time.perf_counter() > t_end:
            break
    y = np.concatenate(got)[-12000:]  # the last 0.5 s, well after the connection
    replay.close()
    live.close()
    return {"error": live.error or replay.error, "tone_hz": _peak_hz(y, 24000.0),
            "tone_amp": float(np.sqrt(2 * np.mean(y**2)))}


def _vanish() -> dict:
    import sounddevice as sd

    from realtime.sources import LiveSource

    src = LiveSource(_jack_input(sd), channel=0, stall_seconds=1.0)
    it = src.chunks()
    n = 0
    for c in it:
        n += len(c.samples)
        if n > 4800:
            break
    print("streaming", flush=True)
    t_kill = time.perf_counter()  # the parent stops the server as soon as it reads the line
    for _ in it:
        pass
    ended = time.perf_counter() - t_kill
    t_close = time.perf_counter()
    src.close()
    return {"error": src.error, "ended_after": ended, "closed_after": time.perf_counter() - t_close}


def _reconnect_run(model: str, stats: str, *extra: str) -> dict:
    """`syncviolin run --device system` (reconnecting) to local OSC until SIGINT; what arrived, with
    ``time.monotonic()`` (the parent's clock too): (t, frame, joints finite) and (t, input state)."""
    import socket
    import threading

    from realtime import cli
    from realtime.osc import ADDR_JOINTS, ADDR_STATUS, decode_datagram

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    frames: list = []
    states: list = []
    done = threading.Event()

    def receive():
        while not done.is_set():
            try:
                data = rx.recv(65536)
            except TimeoutError:
                continue
            t = time.monotonic()
            for m in decode_datagram(data):
                if m.address == ADDR_JOINTS:
                    if not frames:
                        print("streaming", flush=True)
                    frames.append((t, int(m.args[0]), bool(np.all(np.isfinite(m.args[2:])))))
                elif m.address == ADDR_STATUS:
                    states.append((t, str(m.args[5])))

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    rc = cli.main(["run", "--device", "system", "--channel", "0", "--model", model, "--quiet",
                   "--stop-after", "60", "--osc", f"127.0.0.1:{rx.getsockname()[1]}", "--json-stats", stats,
                   *extra])
    done.set()
    th.join(1.0)
    return {"rc": rc, "frames": frames, "states": states}


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    mode, *rest = sys.argv[1:]
    if mode == "capture":
        result = _capture(rest[0], float(rest[1]))
    elif mode == "errors":
        result = _errors()
    elif mode == "monitor":
        result = _monitor(rest[0])
    elif mode == "vanish":
        result = _vanish()
    elif mode == "engine":
        result = _engine_run(*rest)
    elif mode == "reconnect":
        result = _reconnect_run(*rest)
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    print(json.dumps(result), flush=True)
