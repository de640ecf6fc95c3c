"""The browser viewer (realtime.viewer): the SSE endpoint, the OSC listener, start errors, and the page
drawn by a real headless Chromium, checked by its pixels.

The browser is driven over the DevTools protocol (``--remote-debugging-port``) with the small websocket
client below (standard library only): ``--screenshot`` with ``--virtual-time-budget`` never finishes
while an EventSource is open, since the stream is a fetch that never ends.
"""

from __future__ import annotations

import base64
import http.client
import io
import json
import math
import os
import shutil
import socket
import struct
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from pythonosc.udp_client import SimpleUDPClient
from test_receivers import PITCHES

from models import instrument
from models import labels as L
from models import skeleton as S
from realtime.errors import EngineError
from realtime.viewer import OscListener, ViewerServer, parse_hostport, to_native

SCREENSHOT = Path(os.environ.get("SYNCVIOLIN_VIEWER_SCREENSHOT", tempfile.gettempdir())) / "viewer_test.png"
BONE_RGB = (0x3C, 0xC8, 0xFF)  # the skeleton's colour in static/viewer.js (nothing else on the page has it)


# ---------------------------------------------------------------- a standing violinist, made here
def standing_pose() -> np.ndarray:
    """(75, 3) m, native frame: a player standing, violin up (left hand forward, high), bow arm out."""
    p: dict[str, tuple[float, float, float]] = {
        "pelvis": (0, 0, 0.95), "spine_lower": (0, 0, 1.03), "spine_middle": (0, 0, 1.12),
        "spine_upper": (0, 0, 1.22), "chest": (0, 0, 1.32), "neck_base": (0, 0, 1.42),
        "neck": (0, 0.01, 1.48),
        "head": (-0.02, 0.03, 1.58), "head_top": (-0.03, 0.04, 1.72),
        "r_collar": (0.04, 0, 1.40), "r_shoulder": (0.19, 0, 1.40), "r_elbow": (0.30, 0.12, 1.16),
        "r_wrist": (0.18, 0.35, 1.12),
        "l_collar": (-0.04, 0, 1.40), "l_shoulder": (-0.19, 0, 1.40), "l_elbow": (-0.26, 0.24, 1.20),
        "l_wrist": (-0.22, 0.44, 1.34),
    }
    for side, sx in (("r", 1.0), ("l", -1.0)):
        p.update({f"{side}_hip": (0.09 * sx, 0, 0.93), f"{side}_knee": (0.10 * sx, 0.02, 0.50),
                  f"{side}_ankle": (0.10 * sx, 0, 0.08), f"{side}_heel": (0.10 * sx, -0.04, 0.02),
                  f"{side}_ball": (0.11 * sx, 0.12, 0.02), f"{side}_toe": (0.11 * sx, 0.18, 0.02)})
    j = np.full((S.N_JOINTS, 3), np.nan)
    for name, xyz in p.items():
        j[S.INDEX[name]] = xyz
    for side in ("r", "l"):  # fingers: chains out of the wrist along the forearm, spread across the hand
        wrist, elbow = j[S.INDEX[f"{side}_wrist"]], j[S.INDEX[f"{side}_elbow"]]
        along = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        across = np.cross(along, [0.0, 0.0, 1.0])
        across /= np.linalg.norm(across)
        for f, finger in enumerate(("thumb", "index", "middle", "ring", "pinky")):
            chain = [n for n in S.NAMES if n.startswith(f"{side}_{finger}_")]
            for k, name in enumerate(chain):
                j[S.INDEX[name]] = wrist + along * (0.025 + 0.022 * k) + across * (f - 2) * 0.016
    assert np.isfinite(j).all()
    return j


POSE = standing_pose()
CODES = [L.DOWN, L.A, 2, 0]  # down bow, A string, middle finger, 1st position
CONF = [0.9, 0.8, 0.6, 0.7]
PITCH = (440.0 * 2 ** (0.12 / 12), 0.93)  # A4, 12 cents sharp; the tracker's confidence
PITCH_TEXT = "A4 +12 c (0.93)"


def frame_msg(index: int, joints: np.ndarray = POSE, onset: bool = False, pitch=PITCH) -> dict:
    return {"index": index, "time_s": index / 60.0, "joints": joints, "codes": CODES, "confidence": CONF,
            "onset": onset, "pitch_hz": pitch[0], "pitch_confidence": pitch[1], "latency_ms": 3.0}


@pytest.fixture
def viewer():
    v = ViewerServer("127.0.0.1", 0)
    v.start()
    yield v
    v.close()


def read_event(resp: http.client.HTTPResponse, timeout: float = 3.0) -> dict:
    """The next ``data:`` event of an SSE response, as JSON."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = resp.readline()
        if not line:
            raise EOFError("the event stream ended")
        if line.startswith(b"data: "):
            return json.loads(line[6:])
    raise TimeoutError("no event")


def open_events(v: ViewerServer) -> tuple[http.client.HTTPConnection, http.client.HTTPResponse]:
    conn = http.client.HTTPConnection("127.0.0.1", v.port, timeout=5)
    conn.request("GET", "/events")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.getheader("Content-Type") == "text/event-stream"
    return conn, resp


# ---------------------------------------------------------------- server
def test_pages_and_skeleton(viewer):
    with urllib.request.urlopen(viewer.url, timeout=5) as r:
        html = r.read().decode()
    assert "/static/viewer.js" in html and "waiting for stream" in html
    assert "http://" not in html.replace(viewer.url, "") and "https://" not in html  # nothing from elsewhere
    for name in ("viewer.js", "style.css"):
        with urllib.request.urlopen(viewer.url + "static/" + name, timeout=5) as r:
            body = r.read().decode()
        assert "https://" not in body and "http://" not in body and "@import" not in body
    with urllib.request.urlopen(viewer.url + "skeleton.json", timeout=5) as r:
        sk = json.load(r)
    assert sk["names"] == list(S.NAMES) and sk["parents"] == S.PARENTS.tolist()
    assert sk["heads"] == list(L.HEADS) and sk["classes"]["string"] == list(L.CLASSES["string"])
    for bad, code in (("static/../server.py", 403), ("static/%2e%2e/server.py", 403), ("nope", 404)):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(viewer.url + bad, timeout=5)
        assert e.value.code == code


def raw_get(port: int, target: str) -> tuple[int, bytes]:
    """GET ``target`` sent as written (no client-side normalising or quoting) → (status, body)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(f"GET {target} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode("latin-1"))
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


# what the traversal attempts could leak: files next to static/, in the repository, and the system's
SECRETS = [Path(__file__).resolve().parents[1] / "realtime" / "viewer" / "server.py",
           Path(__file__).resolve().parents[1] / "pyproject.toml", Path("/etc/passwd")]


@pytest.mark.parametrize("target", [
    "/static/../server.py", "/static/%2e%2e/server.py", "/static/%2E%2E%2Fserver.py",
    "/static/..%2fserver.py", "/static/..%5cserver.py", "/static/%2e%2e%2f%2e%2e%2fpyproject.toml",
    "/%2e%2e/", "/..%2f",
    "/%2e%2e/%2e%2e/pyproject.toml", "/static/%2e%2e/%2e%2e/%2e%2e/pyproject.toml", "/static//etc/passwd",
    "/static/%2fetc%2fpasswd", "//etc/passwd", "/etc/passwd", "/static/viewer.js%00.txt",
    "/static/....//server.py", "/static/.%2e/server.py", "http://127.0.0.1/etc/passwd",
    "/static/%252e%252e/server.py", "/static/..\\server.py", "/static/", "/static/.",
])
def test_http_refuses_paths_outside_its_assets(viewer, target):
    """Encoded and plain ``..``, absolute paths, backslashes, NULs: 403 or 404, and nothing of a file."""
    status, body = raw_get(viewer.port, target)
    assert status in (403, 404), (target, status)
    assert body in (b"forbidden\n", b"not found\n")
    for p in SECRETS:
        if p.is_file():
            assert p.read_bytes()[:64] not in body


def test_http_survives_garbage_and_still_serves(viewer, capfd):
    """Random bytes, a huge request line, a request cut off, a browser gone mid-answer: the next request
    is answered, and nothing is raised in the server."""
    rng = np.random.default_rng(3)
    payloads = [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in (1, 17, 900, 70000)]
    payloads += [b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\n",
                 b"\r\n\r\n", b"GET /static/viewer.js HTTP/1.1\r\n\r\n"]
    for data in payloads:
        with socket.create_connection(("127.0.0.1", viewer.port), timeout=5) as s:
            try:
                s.sendall(data)
                s.shutdown(socket.SHUT_WR)
                s.settimeout(0.5)
                s.recv(10)  # and go away without reading the rest
            except OSError:
                pass
    for _ in range(20):  # a reset (RST) right after asking: the answer meets a closed connection
        s = socket.create_connection(("127.0.0.1", viewer.port), timeout=5)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.sendall(b"GET /static/viewer.js HTTP/1.1\r\nHost: x\r\n\r\n" * 50)
        s.close()
    time.sleep(0.3)
    assert raw_get(viewer.port, "/static/style.css")[0] == 200
    assert raw_get(viewer.port, "/state.json")[0] == 200
    assert "Traceback" not in capfd.readouterr().err


def test_a_warning_when_served_beyond_the_loopback():
    from realtime.viewer import exposure_warning

    for host in ("127.0.0.1", "127.0.1.1", "::1", "[::1]", "localhost"):
        assert exposure_warning(host, 8765) is None
    for host in ("0.0.0.0", "::", "192.168.1.20", "myhost.local"):
        w = exposure_warning(host, 8765)
        assert w is not None and "\n" not in w and "8765" in w and "127.0.0.1" in w, host


def test_sse_sends_the_newest_frame_as_json(viewer):
    conn, resp = open_events(viewer)
    try:
        first = read_event(resp)
        assert first == {"seq": 0, "notes": 0, "frame": None, "status": None,  # nothing published yet
                         "bad_datagrams": None}  # no OSC listener
        viewer.set_status(59.9, 3.25, 7.5, 2)
        viewer.publish(frame_msg(42))
        ev = read_event(resp)
        while ev["seq"] == 0 or ev["status"] is None:  # the two may arrive merged or one by one
            ev = read_event(resp)
        f = ev["frame"]
        assert ev["seq"] == 1 and f["index"] == 42 and f["codes"] == CODES and f["confidence"] == CONF
        assert np.allclose(f["joints"], POSE, atol=1e-4)
        props = instrument.props(POSE)  # the props, by the one estimate, in every frame pushed
        assert set(f["violin"]) == set(f["bow"]) == {"position", "quaternion", "points"}
        np.testing.assert_allclose(f["violin"]["position"], props.violin_position[0], atol=1e-4)
        np.testing.assert_allclose(f["violin"]["quaternion"], props.violin_rotation[0], atol=1e-4)
        np.testing.assert_allclose(f["violin"]["points"], props.violin[0], atol=1e-4)
        np.testing.assert_allclose(f["bow"]["points"], props.bow[0], atol=1e-4)
        np.testing.assert_allclose(f["bow"]["quaternion"], props.bow_rotation[0], atol=1e-4)
        assert ev["status"] == {"fps": 59.9, "p50_ms": 3.25, "p99_ms": 7.5, "dropped": 2, "uptime_s": 0.0,
                                "input": "running", "bad_blocks": 0, "osc_errors": 0, "failing": 0,
                                "destinations": ""}
    finally:
        conn.close()


def test_sse_at_most_30_per_second_and_only_the_newest(viewer):
    conn, resp = open_events(viewer)
    try:
        read_event(resp)
        stop = threading.Event()

        def pump():
            i = 0
            while not stop.is_set():
                i += 1
                viewer.publish(frame_msg(i))
                time.sleep(0.002)  # ~500 frames/s

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        t0, n, seqs = time.monotonic(), 0, []
        while time.monotonic() - t0 < 1.0:
            seqs.append(read_event(resp)["seq"])
            n += 1
        stop.set()
        t.join()
        assert 15 <= n <= 33, f"{n} events in 1 s, expected at most 30"
        assert seqs == sorted(seqs) and seqs[-1] - seqs[0] > 5 * n  # frames in between skipped, not queued
        # the onsets of skipped frames still count: every 7th frame was published with one
        assert json.loads(viewer.encoded()[1])["notes"] == 0
        for j in range(50):
            viewer.publish(frame_msg(j, onset=j % 7 == 0))
        assert json.loads(viewer.encoded()[1])["notes"] == 8
    finally:
        conn.close()


def test_a_stalled_or_gone_browser_never_blocks_publish(viewer):
    stalled = socket.create_connection(("127.0.0.1", viewer.port))  # asks for events, never reads them
    stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    conn, resp = open_events(viewer)
    read_event(resp)
    t_end = time.monotonic() + 10
    while viewer.clients < 2 and time.monotonic() < t_end:  # both handlers are in their event loops
        time.sleep(0.01)
    assert viewer.clients == 2
    resp.close()
    conn.close()  # gone
    big = np.random.default_rng(0).uniform(-1, 1, (S.N_JOINTS, 3))
    t0 = time.perf_counter()
    for i in range(3000):
        viewer.publish(frame_msg(i, big))
    per_publish_ms = 1000 * (time.perf_counter() - t0) / 3000
    assert per_publish_ms < 0.5, f"publish took {per_publish_ms:.3f} ms"
    t_end = time.monotonic() + 10
    while viewer.clients > 1 and time.monotonic() < t_end:  # the gone browser's thread ends at its next send
        viewer.publish(frame_msg(0))
        time.sleep(0.01)
    assert viewer.clients == 1 and viewer.send_errors >= 1
    stalled.close()


def test_engine_sink_and_non_finite_values(viewer):
    class Frame:  # the fields of realtime.engine.Frame the sink reads
        index, time_s, onset = 7, 0.125, True
        joints = POSE.astype(np.float32)
        codes = np.array(CODES, np.int8)
        confidence = np.array(CONF, np.float32)
        posteriors: dict = {}
        t_handover = time.perf_counter()
        pitch_hz, pitch_confidence = np.float32(PITCH[0]), np.float32(PITCH[1])

    viewer.sink(Frame())
    st = json.loads(urllib.request.urlopen(viewer.url + "state.json", timeout=5).read())
    f = st["frame"]
    assert f["index"] == 7 and f["onset"] is True and f["codes"] == CODES and 0 <= f["latency_ms"] < 1000
    assert f["pitch_hz"] == pytest.approx(PITCH[0], rel=1e-6) and f["pitch_confidence"] == pytest.approx(0.93)
    assert viewer.set_pitch(7, float("nan"), 0.5)  # the newest frame's pitch, replaced; NaN → null
    st2 = json.loads(urllib.request.urlopen(viewer.url + "state.json", timeout=5).read())
    assert st2["seq"] == st["seq"] and st2["notes"] == st["notes"]  # not a new frame
    assert st2["frame"]["pitch_hz"] is None and st2["frame"]["pitch_confidence"] == 0.5
    assert not viewer.set_pitch(6, 440.0, 1.0)  # not the newest frame: nothing changes
    assert np.allclose(f["joints"], POSE, atol=1e-4)
    bad = POSE.copy()
    bad[3] = np.nan
    viewer.publish(frame_msg(8, bad))
    viewer.set_status(float("nan"), 1.0, 2.0, 0)
    st = json.loads(urllib.request.urlopen(viewer.url + "state.json", timeout=5).read())
    assert st["frame"]["joints"][3] == [None, None, None] and st["status"]["fps"] is None


def test_the_viewer_as_an_engine_sink(viewer, test_models):
    from realtime.engine import Engine
    from realtime.sources import Chunk
    from realtime.stepper import Stepper

    sr = 24000
    x = (0.1 * np.sin(2 * np.pi * 440 * np.arange(sr) / sr)).astype(np.float32)  # 1 s of A4
    chunks = [Chunk(x[i:i + 2400], time.perf_counter(), (i + 2400) / sr) for i in range(0, sr, 2400)]
    engine = Engine(Stepper(test_models[0]), [viewer.sink], max_lag_s=None)
    engine.run(chunks, flush=True)
    assert engine.stats.sink_errors == 0 and engine.stats.frames == 60
    st = json.loads(urllib.request.urlopen(viewer.url + "state.json", timeout=5).read())
    f = st["frame"]
    assert st["seq"] == 60 and f["index"] == 59 and abs(f["time_s"] - 1.0) < 1e-6
    assert np.array(f["joints"]).shape == (S.N_JOINTS, 3) and len(f["codes"]) == 4
    assert f["pitch_hz"] == pytest.approx(440.0, rel=2e-3) and 0.5 < f["pitch_confidence"] <= 1  # heard A4


def test_port_in_use_is_an_engine_error(viewer):
    with pytest.raises(EngineError, match=f"port {viewer.port} is in use.*--http"):
        ViewerServer("127.0.0.1", viewer.port).start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with pytest.raises(EngineError, match="UDP port .* is in use.*--listen"):
            OscListener(viewer, "127.0.0.1", s.getsockname()[1]).start()
    with pytest.raises(EngineError, match="HOST:PORT"):
        parse_hostport("localhost:http", "--http")
    assert parse_hostport("0.0.0.0:8765", "--http") == ("0.0.0.0", 8765)
    assert parse_hostport(":9001", "--listen") == ("127.0.0.1", 9001)


# ---------------------------------------------------------------- OSC in
@pytest.mark.parametrize("preset", S.COORD_PRESETS)
def test_to_native_inverts_convert_coords(preset):
    assert np.allclose(to_native(S.convert_coords(POSE, preset), preset), POSE)


@pytest.mark.parametrize("profile", ["frame", "joints"])
def test_osc_listener_publishes_frames(viewer, profile):
    from realtime.osc import Destination, OscOutput

    lis = OscListener(viewer, "127.0.0.1", 0, coords="unreal")
    lis.start()
    try:
        out = OscOutput([Destination.parse(f"127.0.0.1:{lis.port}")], profile=profile, coords="unreal")
        try:
            out.send_frame(5, 0.25, POSE, np.array(CODES, np.int8), np.array(CONF), pitch=(587.5, 0.75))
            out.send_status(60.0, 3.5, 8.0, 4, uptime_s=90.5, bad_blocks=1)
        finally:
            out.close()
        client = SimpleUDPClient("127.0.0.1", lis.port)
        client.send_message("/syncviolin/event/note", [6, 0.3])
        client.send_message("/syncviolin/joints", [1, 2.0])  # malformed: counted, not raised
        client.send_message("/syncviolin/pitch", [5, 0.25])  # malformed too
        t_end = time.monotonic() + 3
        while (lis.published < 1 or lis.bad_datagrams < 2 or viewer.encoded()[1].count(b'"dropped":4') == 0) \
                and time.monotonic() < t_end:
            time.sleep(0.02)
        st = json.loads(viewer.encoded()[1])
        f = st["frame"]
        assert lis.published == 1 and lis.bad_datagrams == 2
        assert f["index"] == 5 and f["time_s"] == 0.25 and f["codes"] == CODES
        # the pitch came after the frame (its playing message): put into that frame, not a new one
        assert st["seq"] == 1 and f["pitch_hz"] == 587.5 and f["pitch_confidence"] == 0.75
        assert np.allclose(f["confidence"], CONF, atol=1e-6)
        assert np.allclose(f["joints"], POSE, atol=1e-4)  # back in the native frame
        assert st["status"] == {"fps": 60.0, "p50_ms": 3.5, "p99_ms": 8.0, "dropped": 4, "uptime_s": 90.5,
                                "input": "running", "bad_blocks": 1, "osc_errors": 0, "failing": 0,
                                "destinations": f"127.0.0.1:{lis.port}=0"}
        unreal = S.convert_coords(POSE, "unreal").ravel().tolist()
        client.send_message("/syncviolin/joints", [9, 0.5, *unreal])
        client.send_message("/syncviolin/playing", [9, 0.5, 0, 0, 0, 0, 1.0, 1.0, 1.0, 1.0])
        while json.loads(viewer.encoded()[1])["frame"]["index"] != 9 and time.monotonic() < t_end:
            time.sleep(0.02)
        f = json.loads(viewer.encoded()[1])["frame"]
        assert f["index"] == 9 and f["onset"] is True and f["codes"] == [0, 0, 0, 0]
        assert f["pitch_hz"] == 587.5  # the last pitch heard, until frame 9's own comes
        client.send_message("/syncviolin/pitch", [9, 0.5, 0.0, 0.125])  # unvoiced
        while json.loads(viewer.encoded()[1])["frame"]["pitch_hz"] != 0.0 and time.monotonic() < t_end:
            time.sleep(0.02)
        st = json.loads(viewer.encoded()[1])
        assert st["frame"]["pitch_hz"] == 0.0 and st["frame"]["pitch_confidence"] == 0.125
        assert st["frame"]["index"] == 9 and st["seq"] == 2
    finally:
        lis.close()


def test_main_view_runs_until_ctrl_c():
    import signal
    import sys

    from realtime.osc import Destination, OscOutput

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        udp = s.getsockname()[1]
    code = f"from realtime.viewer import main_view; raise SystemExit(main_view('127.0.0.1:{udp}', " \
           "'127.0.0.1:0', 'unity'))"
    # started with SIGINT ignored, as a shell without job control starts a job with `&`: it stops all the same
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        line = proc.stderr.readline()
        assert line.startswith("syncviolin view: open http://127.0.0.1:"), line
        url = line.split("open ", 1)[1].split()[0]
        hint = json.load(urllib.request.urlopen(url + "skeleton.json", timeout=5))["hint"]
        assert f"--osc 127.0.0.1:{udp} --coords unity" in hint
        out = OscOutput([Destination.parse(f"127.0.0.1:{udp}")], coords="unity")
        t_end = time.monotonic() + 5
        f = None
        while f is None and time.monotonic() < t_end:
            out.send_frame(3, 0.05, POSE, np.array(CODES, np.int8), np.array(CONF))
            time.sleep(0.05)
            f = json.load(urllib.request.urlopen(url + "state.json", timeout=5))["frame"]
        out.close()
        assert f is not None and f["index"] == 3 and np.allclose(f["joints"], POSE, atol=1e-4)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0  # only bounds a hang: under load 10 s was not always enough
        assert "frames shown" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_main_view_warns_once_when_served_beyond_the_loopback():
    import sys

    code = "from realtime.viewer import main_view; raise SystemExit(main_view('127.0.0.1:0', " \
           "'0.0.0.0:0', 'zup'))"
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr.readline().startswith("syncviolin view: open http://127.0.0.1:")
        warning = proc.stderr.readline()
        assert warning.startswith("syncviolin: warning: the view page is served on 0.0.0.0:")
        assert "use 127.0.0.1 to keep it local" in warning
        proc.terminate()
        assert proc.wait(30) == 0  # only bounds a hang: under load 10 s was not always enough
        assert "warning" not in proc.stderr.read()  # once
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- the page in a real browser
def find_chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        raise FileNotFoundError("the viewer test needs Chromium (Debian: apt-get install chromium)")
    return exe


class DevTools:
    """A headless Chromium and one page, driven over the DevTools protocol (a minimal websocket client)."""

    def __init__(self, width: int = 1000, height: int = 700) -> None:
        # Chromium's helper processes may still write to the profile for a moment after the browser exits
        self.profile = tempfile.TemporaryDirectory(prefix="syncviolin-chromium-", ignore_cleanup_errors=True)
        self.proc = subprocess.Popen(
            [find_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
             "--force-device-scale-factor=1", f"--window-size={width},{height}", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile.name}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self.profile.name) / "DevToolsActivePort"
        t_end = time.monotonic() + 20
        while not (port_file.is_file() and port_file.read_text().count("\n") >= 1):
            if self.proc.poll() is not None or time.monotonic() > t_end:
                self.close()
                raise RuntimeError("Chromium did not open its DevTools port")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        while True:
            try:
                targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5))
                page = next(t for t in targets if t["type"] == "page")
                break
            except (OSError, StopIteration):
                if time.monotonic() > t_end:
                    self.close()
                    raise
                time.sleep(0.05)
        ws = page["webSocketDebuggerUrl"]  # ws://127.0.0.1:PORT/devtools/page/ID
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=20)
        key = base64.b64encode(os.urandom(16)).decode()
        path = ws.split(str(port), 1)[1]
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                          f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                          "Sec-WebSocket-Version: 13\r\n\r\n".encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert head.startswith(b"HTTP/1.1 101"), head
        self.next_id = 0
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False)

    def _recv_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise EOFError("DevTools closed the connection")
            buf += chunk
        return buf

    def _recv_message(self) -> bytes:
        data = b""
        while True:
            b0, b1 = self._recv_exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._recv_exact(8))[0]
            payload = self._recv_exact(n)
            if b0 & 0x0F in (0x9, 0xA):  # ping, pong: not part of a message
                continue
            data += payload
            if b0 & 0x80:  # FIN
                return data

    def call(self, method: str, **params):
        self.next_id += 1
        msg = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(msg)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(msg)))
        while True:
            reply = json.loads(self._recv_message())
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def eval(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expr: str, timeout: float = 10.0) -> None:
        t_end = time.monotonic() + timeout
        while not self.eval(expr):
            if time.monotonic() > t_end:
                raise TimeoutError(f"the page never got to {expr!r}")
            time.sleep(0.05)

    def screenshot(self) -> tuple[np.ndarray, bytes]:
        """The page as (H, W, 3) uint8 RGB and as PNG bytes."""
        from PIL import Image

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")), png

    def close(self) -> None:
        if getattr(self, "sock", None) is not None:
            self.sock.close()
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        for _ in range(20):  # until Chromium's helpers have let go of the profile too
            shutil.rmtree(self.profile.name, ignore_errors=True)
            if not os.path.exists(self.profile.name):
                break
            time.sleep(0.1)
        self.profile.cleanup()


def bone_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the skeleton's colour (antialiased edges excluded)."""
    d = np.abs(img.astype(np.int32) - np.array(BONE_RGB)).max(-1)
    return d <= 40


def project(cam: dict, p: np.ndarray, w: int, h: int) -> tuple[float, float]:
    """Where the page's camera puts a native point: screen (x, y) px; the page's conventions, written anew."""
    az, el, dist = cam["az"], cam["el"], cam["dist"]
    target = np.array([cam["tx"], cam["ty"], cam["tz"]])
    eye = target + dist * np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    fwd = (target - eye) / dist
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = p - eye
    focal = (h / 2) / math.tan(cam["fov"] / 2)
    z = d @ fwd
    return w / 2 + focal * (d @ right) / z, h / 2 - focal * (d @ up) / z


@pytest.mark.integration
def test_page_draws_the_skeleton_in_a_real_browser(viewer):
    browser = DevTools()
    stop, unvoiced = threading.Event(), threading.Event()
    try:
        browser.call("Page.navigate", url=viewer.url)
        browser.wait_for("window.syncviolinView && document.readyState === 'complete'")
        browser.wait_for("syncviolinView.events > 0")  # connected; nothing published yet
        time.sleep(0.2)
        img, _ = browser.screenshot()
        assert bone_mask(img).sum() < 20, "no data yet, but the skeleton's colour is on the page"
        assert browser.eval("document.getElementById('waiting').className") == "show"
        assert browser.eval("document.getElementById('conn').textContent") == "waiting"

        def pump():
            i = 0
            while not stop.is_set():
                pitch = (0.0, 0.2) if unvoiced.is_set() else PITCH
                viewer.publish(frame_msg(1000 + i, onset=i % 20 == 10, pitch=pitch))  # a note every 1/3 s
                if i % 30 == 0:
                    viewer.set_status(60.0, 3.2, 6.8, 1)
                i += 1
                time.sleep(1 / 60)

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        browser.wait_for("syncviolinView.drawn && syncviolinView.frames > 10")
        time.sleep(0.6)  # the camera settles on the performer
        img, png = browser.screenshot()
        SCREENSHOT.write_bytes(png)
        h, w, _ = img.shape
        assert (w, h) == (1000, 700)
        text = {k: browser.eval(f"document.getElementById('{k}').textContent")
                for k in ("v-bow", "v-string", "v-finger", "v-position", "s-fps", "s-latency", "s-dropped",
                          "conn", "s-frame", "s-pitch")}
        assert text["v-bow"].endswith("down") and text["v-string"] == "A" and text["v-finger"] == "middle"
        assert text["v-position"] == "1st" and text["s-fps"] == "60.0" and text["s-dropped"] == "1"
        assert text["s-latency"] == "3.2 / 6.8 ms" and text["conn"] == "live" and int(text["s-frame"]) > 1000
        assert text["s-pitch"] == PITCH_TEXT
        # the violin and the bow drawn where the server's estimate (models.instrument.props) puts them
        drawn = browser.eval("syncviolinView.props")
        props = instrument.props(POSE)
        np.testing.assert_allclose(drawn["endpin"], props.violin_position[0], atol=1e-4)
        np.testing.assert_allclose([drawn["frog"], drawn["tip"]], props.bow[0], atol=1e-4)
        assert browser.eval("document.getElementById('s-bad').hidden")  # no OSC listener: no such row
        viewer.set_bad_datagrams(3)  # what syncviolin view's listener reports
        browser.wait_for("document.getElementById('s-bad').textContent === '3' && "
                         "!document.getElementById('s-bad').hidden && "
                         "!document.getElementById('t-bad').hidden")
        rows = browser.eval("['s-pitch', 's-fps'].map((k) => "
                            "document.getElementById(k).getBoundingClientRect().height)")
        assert rows[0] == rows[1], rows  # one line, as the other readouts
        # the page's wording of other pitches: the receivers' reference (tests/test_receivers.py)
        words = browser.eval(f"{[f for f, _ in PITCHES]}.map((f) => syncviolinView.pitchText(f, 0.5))")
        assert words == [w if f == 0 else f"{w} (0.50)" for f, w in PITCHES]
        assert browser.eval("syncviolinView.pitchText(NaN, 1) + syncviolinView.pitchText(440, null)") == \
            "—A4 +0 c"
        bar = browser.eval("document.getElementById('c-string').getBoundingClientRect().width / "
                           "document.getElementById('c-string').parentElement.getBoundingClientRect().width")
        assert abs(bar - CONF[1]) < 0.02
        assert browser.eval("document.getElementById('waiting').className") == ""
        n_notes = int(browser.eval("document.getElementById('s-notes-n').textContent"))
        assert n_notes >= 1  # the server counted the onsets; the page shows the count
        browser.wait_for("document.getElementById('note-flash').className === 'flash on'")  # and lights
        browser.wait_for(f"Number(document.getElementById('s-notes-n').textContent) > {n_notes}")
        unvoiced.set()  # the player stops: the readout says so
        browser.wait_for("document.getElementById('s-pitch').textContent === '—'")

        m = bone_mask(img)
        n = int(m.sum())
        assert 2000 < n < 60000, f"{n} pixels of the skeleton's colour"
        ys, xs = np.nonzero(m)
        assert 0.3 * w < xs.mean() < 0.7 * w and 0.25 * h < ys.mean() < 0.75 * h
        assert ys.max() - ys.min() > 0.45 * h  # head to feet
        cam = browser.eval("syncviolinView.camera")
        hits = 0
        # bones the violin and the bow never cover in the default view
        bones = [("l_hip", "l_knee"), ("r_hip", "r_knee"), ("l_knee", "l_ankle"), ("r_knee", "r_ankle"),
                 ("spine_middle", "spine_upper"), ("r_shoulder", "r_elbow"), ("neck", "head")]
        for a, b in bones:  # a bone's middle, where the camera puts it, is drawn in the bone colour
            x, y = project(cam, (POSE[S.INDEX[a]] + POSE[S.INDEX[b]]) / 2, w, h)
            xi, yi = int(round(x)), int(round(y))
            hits += bool(m[max(0, yi - 4):yi + 5, max(0, xi - 4):xi + 5].any())
        assert hits == len(bones), f"only {hits} of {len(bones)} bones where the camera puts them"
        x_head, y_head = project(cam, POSE[S.INDEX["head_top"]], w, h)
        x_toe, y_toe = project(cam, POSE[S.INDEX["l_toe"]], w, h)
        assert abs(ys.min() - y_head) < 25 and abs(ys.max() - y_toe) < 25

        stop.set()
        t.join()
        browser.wait_for("syncviolinView.waiting", timeout=3)  # 1 s without frames
        img, _ = browser.screenshot()
        assert bone_mask(img).sum() < 20, "the stream stopped, but the pose is still drawn as live"
        assert browser.eval("document.getElementById('waiting').className") == "show"
        assert browser.eval("document.getElementById('conn').textContent") == "waiting"
    finally:
        stop.set()
        browser.close()
