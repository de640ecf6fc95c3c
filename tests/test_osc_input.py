"""OSC input (realtime.osc.decode_datagram / check_message) and the receivers that use it, under bad input:
``syncviolin listen`` and the viewer's OSC port fed a seeded mix of good frames and every class of bad
datagram over loopback; ``listen`` writing what it has on SIGTERM, after a SIGKILL (its last checkpoint)
and on an error."""

from __future__ import annotations

import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import stop_process
from pythonosc.osc_message_builder import OscMessageBuilder

from realtime import cli
from realtime.capture import Capture
from realtime.faults import INT32_MAX, bad_datagrams, joints_message, nested, pose, raw_message
from realtime.osc import (
    ADDR_JOINTS,
    MAX_BUNDLE_DEPTH,
    BadDatagrams,
    OscDecodeError,
    check_message,
    datagrams_for_frame,
    decode_datagram,
    encode_message,
    pitch_datagram,
)

REPO = Path(__file__).resolve().parents[1]
FPS = 60
CODES = np.array([1, 2, 3, 4], np.int8)
CONF = np.array([0.5, 0.25, 0.75, 1.0])


def good_frame(f: int) -> list[bytes]:
    """Frame ``f`` as the engine sends it: joints, playing, pitch."""
    return datagrams_for_frame(f, (f + 1) / FPS, pose(f), CODES, CONF) + [pitch_datagram(f, (f + 1) / FPS,
                                                                                        440.0 + f, 0.5)]


def test_decode_reads_what_the_engine_and_python_osc_write():
    for d in good_frame(7) + datagrams_for_frame(7, 0.1, pose(7), CODES, CONF, profile="joints"):
        for m in decode_datagram(d):
            assert check_message(m), m.address
    (m,) = decode_datagram(good_frame(7)[0])
    assert m.address == ADDR_JOINTS and m.args[0] == 7 and len(m.args) == 227
    np.testing.assert_array_equal(np.float32(m.args[2:]), pose(7).ravel())
    b = OscMessageBuilder("/other")
    for v in (1, 2.5, "hi", b"blob", True, False, None, 2**40, [1, [2, "a"]]):
        b.add_arg(v)
    b.add_arg(1.5, "d")
    (m,) = decode_datagram(b.build().dgram)
    assert m.args == (1, 2.5, "hi", b"blob", True, False, None, 2**40, [1, [2, "a"]], 1.5)
    assert check_message(m) is False  # not an address of ours: not checked
    payload = struct.pack(">QiI4s", 5, ord("A"), 0x11223344, b"\x01\x02\x03\x04") + b"sym\0"
    (m,) = decode_datagram(raw_message("/more", ",tcrmSI", payload))
    assert m.args == (5, "A", 0x11223344, (1, 2, 3, 4), "sym", math.inf)
    assert decode_datagram(nested(b"/x\0\0", MAX_BUNDLE_DEPTH)) == [("/x", ",", ())]
    assert decode_datagram(b"#bundle\0" + bytes(8)) == []  # an empty bundle is OSC (and carries nothing)


def test_every_bad_datagram_is_an_osc_decode_error_that_says_what_was_expected():
    rng = np.random.default_rng(0)
    for name, data in bad_datagrams(rng, far=False):
        with pytest.raises(OscDecodeError, match="expected") as e:
            for m in decode_datagram(data):
                check_message(m)
        assert len(str(e.value)) < 400, name  # a huge address or string is never quoted whole
        assert "\x1b" not in str(e.value) and "\x07" not in str(e.value), name  # nor written raw
    for _ in range(3000):  # random bytes and random cuts of good datagrams: only OscDecodeError, ever
        data = rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:
            good = good_frame(int(rng.integers(0, 100)))[int(rng.integers(0, 3))]
            data = good[:int(rng.integers(0, len(good)))] + data[:int(rng.integers(0, 8))]
        try:
            for m in decode_datagram(data):
                check_message(m)
        except OscDecodeError:
            pass


def test_the_string_first_argument_is_named_in_the_reason():
    (m,) = decode_datagram(encode_message(ADDR_JOINTS, ["x", 1.0] + [0.0] * 225))
    with pytest.raises(OscDecodeError, match=r"/syncviolin/joints: expected types i f f×225 .*got s f"):
        check_message(m)


def test_bad_datagrams_logs_the_first_few_reasons_once():
    lines: list[str] = []
    bad = BadDatagrams(lines.append, "x", shown=3)
    for i in range(100):
        bad.add(f"reason {i}")
    assert bad.count == 100 and bad.reasons == ["reason 0", "reason 1", "reason 2"]
    assert len(lines) == 3 and "further ones are counted, not shown" in lines[-1]


# ---------------------------------------------------------------- the recorder, in memory
def test_capture_keeps_the_good_frames_between_bad_ones():
    rng = np.random.default_rng(1)
    lines: list[str] = []
    cap = Capture(max_gap=600, log=lines.append)
    bad = bad_datagrams(rng)
    for f in range(40):
        for d in good_frame(f):
            cap.feed(d)
            cap.feed(bad[(f * 3 + len(d)) % len(bad)][1])
    z = cap.arrays(FPS)
    np.testing.assert_array_equal(z["frame"], np.arange(40))  # frame 2147483647 allocated nothing
    assert z["received"].all()
    for f in range(40):
        np.testing.assert_allclose(z["joints"][f], pose(f), atol=1e-6)
    np.testing.assert_array_equal(z["pitch_hz"], np.float32(440 + np.arange(40)))
    assert cap.bad_datagrams == 40 * 4 and cap.stats()["bad_datagrams"] == 160  # 4 datagrams a frame
    assert len(lines) == 5  # the first few reasons, once each


def test_a_far_frame_first_does_not_become_the_stream():
    cap = Capture(max_gap=600)
    cap.feed(joints_message(INT32_MAX))
    for f in range(10, 20):
        for d in good_frame(f):
            cap.feed(d)
    assert cap.span() == (10, 19) and cap.frames() == 10 and cap.far == 1 and cap.bad_datagrams == 1
    np.testing.assert_array_equal(cap.arrays(FPS)["frame"], np.arange(10, 20))


def test_a_gap_within_max_gap_is_one_stream_and_a_bridge_merges_runs():
    cap = Capture(max_gap=100)
    for f in (0, 1, 2, 250, 251, 252, 253):
        cap.feed(joints_message(f))
    assert cap.span() == (250, 253) and cap.far == 3  # two runs; the larger is the stream
    for f in (100, 175):  # within 100 of both: one run again
        cap.feed(joints_message(f))
    assert cap.span() == (0, 253) and cap.far == 0 and cap.frames() == 9
    z = cap.arrays(FPS)
    assert len(z["frame"]) == 254 and z["received"].sum() == 9


# ---------------------------------------------------------------- a real listen, over loopback
def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fuzz_stream(seed: int, n_frames: int, far: bool) -> tuple[list[bytes], int, int]:
    """Good frames 0…n-1 with bad datagrams of every class between them (and between a frame's own
    datagrams), in a seeded order → (datagrams, bad ones, bundles with a good status message)."""
    rng = np.random.default_rng(seed)
    out, n_bad, n_status = [], 0, 0
    classes = bad_datagrams(rng, far)
    order = list(rng.permutation(len(classes)))
    for f in range(n_frames):
        for d in good_frame(f):
            out.append(d)
            while rng.random() < 0.45:
                if not order:
                    order = list(rng.permutation(len(classes)))
                name, data = classes[order.pop()]
                out.append(data)
                n_bad += 1
                n_status += name.startswith("bundle, a bad message beside")
    return out, n_bad, n_status


def send_paced(port: int, datagrams: list[bytes], every: int = 8, pause: float = 0.002) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i, d in enumerate(datagrams):
            s.sendto(d, ("127.0.0.1", port))
            if i % every == every - 1:
                time.sleep(pause)


def test_fuzz_listen_records_every_good_frame_and_counts_every_bad_datagram(tmp_path, capsys):
    """A real ``syncviolin listen`` on loopback, seeded: 300 frames with every class of bad datagram between
    them — no traceback, every frame recorded as sent, each bad datagram counted once, reasons shown once."""
    n = 300
    datagrams, n_bad, n_status = fuzz_stream(16, n, far=True)
    assert n_bad > 150
    port, out, stats = free_udp_port(), tmp_path / "fuzz.npz", tmp_path / "stats.json"
    res: dict = {}
    t = threading.Thread(target=lambda: res.setdefault("rc", cli.main(
        ["listen", "--port", str(port), "--out", str(out), "--idle", "1", "--quiet",
         "--json-stats", str(stats)])))
    t.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    send_paced(port, datagrams)
    t.join(30)
    assert time.monotonic() - t0 < 10  # a few seconds
    err = capsys.readouterr().err
    assert res.get("rc") == 0, err
    assert "Traceback" not in err
    z = np.load(out)
    np.testing.assert_array_equal(z["frame"], np.arange(n))  # the far frames allocated nothing
    assert z["received"].all()
    for f in range(n):
        np.testing.assert_allclose(z["joints"][f], pose(f), atol=1e-6)
    np.testing.assert_array_equal(z["labels"], np.tile(CODES, (n, 1)))
    np.testing.assert_array_equal(z["pitch_hz"], np.float32(440 + np.arange(n)))
    st = json.loads(stats.read_text())
    assert st["bad_datagrams"] == n_bad and st["frames"] == n and st["datagrams"] == len(datagrams)
    assert st["addresses"]["/syncviolin/status"] == n_status  # the good message beside a bad one
    assert err.count("bad datagram:") == 5 and len(st["bad_reasons"]) == 5
    assert f"bad_datagrams {n_bad}" in err


def test_fuzz_the_viewer_osc_port_draws_every_good_frame_and_counts_every_bad_datagram(capfd):
    from realtime.viewer import OscListener, ViewerServer

    n = 200
    datagrams, n_bad, _ = fuzz_stream(17, n, far=False)
    lines: list[str] = []
    with ViewerServer("127.0.0.1", 0) as viewer, OscListener(viewer, "127.0.0.1", 0, log=lines.append) as lis:
        t0 = time.monotonic()
        send_paced(lis.port, datagrams)
        while lis.datagrams < len(datagrams) and time.monotonic() - t0 < 10:
            time.sleep(0.02)
        assert lis.datagrams == len(datagrams)
        assert lis.published == n and lis.bad_datagrams == n_bad
        st = json.loads(viewer.encoded()[1])
        assert st["frame"]["index"] == n - 1 and st["bad_datagrams"] == n_bad
        assert np.allclose(st["frame"]["joints"], pose(n - 1), atol=1e-4)
        assert st["frame"]["pitch_hz"] == pytest.approx(440 + n - 1)
        assert len(lines) == 5
    assert "Traceback" not in capfd.readouterr().err


def test_view_command_survives_what_python_osc_cannot_decode():
    """``syncviolin view`` (a subprocess): datagrams python-osc fails on, no traceback, counted at exit."""
    udp = free_udp_port()
    code = f"from realtime.viewer import main_view; raise SystemExit(main_view('127.0.0.1:{udp}', " \
           "'127.0.0.1:0', 'zup'))"
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr.readline().startswith("syncviolin view: open http://127.0.0.1:")
        bad = [b"#bundle\0" + bytes(8) + struct.pack(">i", 4000), b"/x\0\0,b\0\0" + struct.pack(">i", -9),
               nested(b"/x\0\0", 2000), b"/syncviolin/joints\0\0,s\0\0\xff\xfe\0\0"]
        send_paced(udp, bad + good_frame(1))
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        err = proc.stderr.read()
    finally:
        stop_process(proc)
    assert "Traceback" not in err and "bad_datagrams 4" in err and "1 frames shown" in err


# ---------------------------------------------------------------- no recording lost
def start_listen(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, int, Path]:
    port, out = free_udp_port(), tmp_path / "rec.npz"
    proc = subprocess.Popen([sys.executable, "-m", "realtime", "listen", "--port", str(port),
                             "--out", str(out), *args], cwd=REPO, stderr=subprocess.PIPE, text=True)
    lines = [proc.stderr.readline() for _ in range(1)]
    while "listening on udp" not in lines[-1] and lines[-1] and len(lines) < 50:
        lines.append(proc.stderr.readline())
    assert "listening on udp" in lines[-1], lines
    return proc, port, out


def send_frames(port: int, frames: range) -> None:
    send_paced(port, [d for f in frames for d in good_frame(f)])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_writes_everything(tmp_path, sig):
    """SIGTERM (or Ctrl-C): the whole recording written, exit 0; the status line counts the bad datagrams."""
    proc, port, out = start_listen(tmp_path, "--idle", "inf")
    try:
        send_frames(port, range(120))
        send_paced(port, [joints_message(INT32_MAX), b"\xffjunk"])
        time.sleep(1.5)  # the first status line comes a second after the start
        assert not out.exists()  # no checkpoint asked: written only at the end
        proc.send_signal(sig)
        assert proc.wait(30) == 0
        err = proc.stderr.read()
    finally:
        stop_process(proc)
    z = np.load(out)
    np.testing.assert_array_equal(z["frame"], np.arange(120))
    assert z["received"].all() and "Traceback" not in err
    assert "syncviolin listen: 120 frames, 482 datagrams, bad_datagrams 2, checkpoints 0" in err
    assert f"syncviolin listen: 120 frames → {out}" in err


def test_sigkill_leaves_the_last_checkpoint(tmp_path):
    proc, port, out = start_listen(tmp_path, "--idle", "inf", "--checkpoint", "0.3", "--quiet")
    try:
        send_frames(port, range(100))
        t_end = time.monotonic() + 20
        got = None
        while time.monotonic() < t_end:  # a checkpoint holding frame 99
            if out.exists():
                got = np.load(out)["frame"]
                if got[-1] == 99:
                    break
            time.sleep(0.1)
        assert got is not None and got[-1] == 99
        send_frames(port, range(100, 130))
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        stop_process(proc)
    z = np.load(out)  # readable: written whole, then renamed
    assert z["frame"][0] == 0 and z["frame"][-1] >= 99 and z["received"][:100].all()
    for f in (0, 50, 99):
        np.testing.assert_allclose(z["joints"][f], pose(f), atol=1e-6)


def test_an_error_while_recording_writes_what_arrived(tmp_path, monkeypatch, capsys):
    """A fault inside the receiver (here: feed raising on the 200th datagram) ends listen, after writing."""
    from realtime import capture

    feed, calls = capture.Capture.feed, []

    def failing_feed(self, data):
        calls.append(1)
        if len(calls) == 200:
            raise RuntimeError("a fault in the receiver")
        feed(self, data)

    monkeypatch.setattr(capture.Capture, "feed", failing_feed)
    port, out = free_udp_port(), tmp_path / "err.npz"
    res: dict = {}

    def run():
        try:
            cli.main(["listen", "--port", str(port), "--out", str(out), "--quiet", "--idle", "5"])
        except RuntimeError as e:
            res["error"] = e

    t = threading.Thread(target=run)
    t.start()
    time.sleep(0.3)
    send_frames(port, range(100))
    t.join(20)
    assert "fault in the receiver" in str(res.get("error"))
    z = np.load(out)
    np.testing.assert_array_equal(z["frame"], np.arange(50))  # 4 datagrams a frame: 199 fed, 50 joints
    assert "everything received is in" in capsys.readouterr().err


def test_a_failing_checkpoint_is_reported_once_and_recording_goes_on(tmp_path):
    from realtime.capture import Writer
    from realtime.errors import EngineError

    (tmp_path / "file").write_text("not a folder")
    lines: list[str] = []
    cap = Capture()
    for d in good_frame(0):
        cap.feed(d)
    w = Writer(tmp_path / "file" / "rec.npz", FPS, log=lines.append)
    for _ in range(3):
        assert w.checkpoint(cap)
        w._thread.join(10)
    assert w.checkpoints == 0 and len(lines) == 1 and "still recording" in lines[0]
    with pytest.raises(EngineError, match="cannot write .*expected a writable path"):
        w.final(cap)
    good = Writer(tmp_path / "ok.npz", FPS)
    assert good.checkpoint(cap) and good.final(cap).is_file() and good.checkpoints == 1
    np.testing.assert_array_equal(np.load(tmp_path / "ok.npz")["frame"], [0])


def test_an_unreadable_audio_file_leaves_the_recording_without_its_sound(tmp_path, capsys):
    from realtime.capture import Writer

    (tmp_path / "not_audio.wav").write_text("not audio")
    lines: list[str] = []
    cap = Capture()
    for f in range(5):
        for d in good_frame(f):
            cap.feed(d)
    path = Writer(tmp_path / "rec.npz", FPS, tmp_path / "not_audio.wav", log=lines.append).final(cap)
    z = np.load(path)
    np.testing.assert_array_equal(z["frame"], np.arange(5))
    assert not z["audio"].any() and len(lines) == 1 and "without it" in lines[0]
    rc = cli.main(["listen", "--port", "9", "--out", str(tmp_path / "x.npz"), "--audio",
                   str(tmp_path / "missing.wav")])
    assert rc == 2 and "--audio" in capsys.readouterr().err and not (tmp_path / "x.npz").exists()


def test_a_message_that_cannot_be_stored_is_a_bad_datagram_not_a_lost_take(monkeypatch):
    """Past the checks nothing is expected to fail; if storing one message does, it is counted, the rest
    kept."""
    from models import skeleton

    native = skeleton.native_coords
    monkeypatch.setattr(skeleton, "native_coords",
                        lambda xyz, preset: native(xyz, preset) if xyz[0, 0] < 1.0 else 1 / 0)
    cap = Capture()
    for f in range(30):
        for d in good_frame(f):
            cap.feed(d)
    sent = [f for f in range(30) if pose(f)[0, 0] < 1.0]
    assert 0 < len(sent) < 30
    assert cap.frames() == len(sent) and cap.bad_datagrams == 30 - len(sent)
    assert "ZeroDivisionError" in cap.bad.reasons[0]


def test_a_recording_without_audio_has_the_log_mel_of_its_silence():
    """Without --audio the recording's sound is silence; its log-mel is the silence's, row for row (one
    row repeated: a checkpoint of a long take does not compute the log-mel of minutes of zeros)."""
    from models.features import FeatureConfig, logmel

    cap = Capture()
    for f in range(50):
        for d in good_frame(f):
            cap.feed(d)
    z = cap.arrays(FPS)
    assert z["audio"].shape == (50 * 400,) and not z["audio"].any()
    np.testing.assert_array_equal(z["mel"], logmel(z["audio"].astype(np.float64), FeatureConfig(fps=FPS)))
