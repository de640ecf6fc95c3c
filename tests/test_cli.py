"""`syncviolin` end to end: infer, replay, listen; each bad input a stage meets → a clear error or a count."""

import json
import socket
import threading

import numpy as np
import pytest
import soundfile as sf

from models import labels as L
from models import skeleton as S
from realtime import cli
from realtime.capture import Capture
from realtime.errors import EngineError
from realtime.onsets import OnsetConfig

SR = 24000


def _tone(path, seconds=3.0, sr=44100, channels=2, nan=False, clip=False):
    t = np.arange(int(seconds * sr)) / sr
    x = 0.3 * np.sin(2 * np.pi * np.where(t < seconds / 2, 440.0, 587.3) * t)
    if clip:
        x[1000:3000] = 1.5
    data = np.repeat(x[:, None], channels, 1).astype(np.float32)
    if nan:
        data[5000:5100] = np.nan
        data[7000] = np.inf
    sf.write(path, data, sr, subtype="FLOAT")
    return path


def _main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


class Receiver:
    """A python-osc receiver in a thread (capture.Capture) on a free port."""

    def __init__(self, coords="zup"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.cap = Capture(coords)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.cap.feed(self.sock.recv(65536))
            except TimeoutError:
                continue

    def close(self):
        import time

        time.sleep(0.3)
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


@pytest.fixture
def tone(tmp_path):
    return _tone(tmp_path / "tone.wav")


def test_infer_writes_the_contract(test_models, tone, tmp_path, capsys):
    out = tmp_path / "pred.npz"
    rc, text = _main(capsys, "infer", tone, "--model", test_models[2], "--out", out)
    assert rc == 0, text
    z = np.load(out)
    T = int(3.0 * SR) // 400
    assert int(z["fps"]) == 60 and z["joints"].shape == (T, 75, 3) and z["joints"].dtype == np.float32
    np.testing.assert_allclose(z["time"], (np.arange(T) + 1) / 60, atol=2e-3)  # resampler delay < 1 ms here
    for h in L.HEADS:
        assert z[h].shape == (T,) and z[h].dtype == np.int8
        assert z[f"post_{h}"].shape == (T, len(L.CLASSES[h]))
        np.testing.assert_allclose(z[f"post_{h}"].sum(1), 1, atol=1e-4)


@pytest.mark.parametrize("coords", ["zup", "unreal"])
def test_replay_fast_streams_the_frames_infer_writes(test_models, tone, tmp_path, capsys, coords):
    pred = tmp_path / "pred.npz"
    assert _main(capsys, "infer", tone, "--model", test_models[0], "--out", pred)[0] == 0
    rx = Receiver(coords)
    stats = tmp_path / "stats.json"
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--osc",
                     f"127.0.0.1:{rx.port}", "--coords", coords, "--json-stats", stats, "--quiet")
    rx.close()
    assert rc == 0, text
    z = np.load(pred)
    got = rx.cap.arrays(60)
    assert len(rx.cap.joints) == len(z["frame"]) and got["received"].all()
    np.testing.assert_array_equal(got["frame"], z["frame"])
    np.testing.assert_allclose(got["joints"], z["joints"], atol=2e-5 if coords == "zup" else 1e-4)
    labels = np.stack([z[h] for h in L.HEADS], 1)
    np.testing.assert_array_equal(got["labels"], labels)
    assert rx.cap.counts.get("/syncviolin/pitch") == len(z["frame"])  # one a frame
    for key in ("pitch_hz", "pitch_confidence"):  # float32 on the wire as in the npz: the same numbers
        assert got[key].dtype == np.float32
        np.testing.assert_array_equal(got[key], z[key])
    st = json.loads(stats.read_text())
    assert st["frames"] == len(z["frame"]) and st["dropped"] == 0
    assert set(st["latency_ms"]) >= {"p50", "p95", "p99", "max"} and "compute_ms" in st


def test_paced_replay_keeps_time(test_models, tone, tmp_path, capsys):
    import time

    rx = Receiver()
    t0 = time.perf_counter()
    rc, text = _main(capsys, "replay", tone, "--model", test_models[0], "--osc", f"127.0.0.1:{rx.port}",
                     "--duration", "2", "--rate", "30", "--profile", "joints",
                     "--json-stats", tmp_path / "s.json")
    wall = time.perf_counter() - t0
    rx.close()
    assert rc == 0, text
    assert 1.9 < wall < 10.0  # paced: not faster than the audio; the bound above only catches a stall
    st = json.loads((tmp_path / "s.json").read_text())
    assert st["frames"] == 120 and st["sent"] == 60  # 30 of 60 frames a second
    assert rx.cap.counts.get("/syncviolin/playing") == 60
    assert rx.cap.counts.get("/syncviolin/joint/r_wrist") == 60
    assert rx.cap.counts.get("/syncviolin/pitch") == 60  # after each sent frame's bundles


def test_nan_inf_and_clipping_are_counted_not_fatal(test_models, tmp_path, capsys):
    bad = _tone(tmp_path / "bad.wav", nan=True, clip=True)
    stats = tmp_path / "s.json"
    rc, text = _main(capsys, "replay", bad, "--fast", "--model", test_models[0], "--osc", "127.0.0.1:9",
                     "--json-stats", stats, "--quiet")
    assert rc == 0, text
    st = json.loads(stats.read_text())
    assert st["source_sanitized_samples"] == 101 and st["source_clipped_samples"] == 2000  # mono samples
    assert st["chunk_errors"] == 0 and st["frames"] == int(3 * SR) // 400


def test_long_silence_stays_finite(test_models, tmp_path, capsys):
    """Ten minutes of digital silence (a stage between pieces): frames keep coming, all finite."""
    path = tmp_path / "silence.wav"
    sf.write(path, np.zeros(10 * 60 * 8000, np.float32), 8000)
    out = tmp_path / "pred.npz"
    rc, text = _main(capsys, "infer", path, "--model", test_models[0], "--out", out, "--quiet")
    assert rc == 0, text
    z = np.load(out)
    assert len(z["frame"]) == 10 * 60 * 60 and np.isfinite(z["joints"]).all()


def test_a_receiver_that_is_not_listening(test_models, tone, tmp_path, capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    stats = tmp_path / "s.json"
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0],
                     "--osc", f"127.0.0.1:{port}", "--json-stats", stats, "--quiet")
    assert rc == 0, text
    st = json.loads(stats.read_text())
    assert st["frames"] == int(3 * SR) // 400 and st["sink_errors"] == 0


@pytest.mark.parametrize("what,make,message", [
    ("missing", lambda p: p / "nope.wav", "not found"),
    ("text", lambda p: (p / "notes.wav").write_text("not audio") and p / "notes.wav", "not"),
    ("empty", lambda p: (sf.write(p / "empty.wav", np.zeros((0, 1), np.float32), 44100), p / "empty.wav")[1],
     "no"),
    ("directory", lambda p: p, "directory"),
])
def test_bad_audio_files_are_clear_errors(test_models, tmp_path, capsys, what, make, message):
    path = make(tmp_path)
    for cmd in (["replay", path, "--fast"], ["infer", path, "--out", tmp_path / "x.npz"]):
        rc, text = _main(capsys, *cmd, "--model", test_models[0])
        assert rc == 2, (what, text)
        assert "syncviolin: error:" in text and message in text.lower(), (what, text)
        assert "Traceback" not in text


def test_too_many_channels(test_models, tmp_path, capsys):
    path = tmp_path / "many.wav"
    sf.write(path, np.zeros((4800, 65), np.float32), 48000)
    rc, text = _main(capsys, "infer", path, "--model", test_models[0], "--out", tmp_path / "x.npz")
    assert rc == 2 and "65 channels" in text


@pytest.mark.parametrize("osc,message", [
    ("no-such-host.invalid:9000", "resolve"),
    ("127.0.0.1:70000", "port"),
    ("127.0.0.1:0", "port"),
    ("localhost", "HOST:PORT"),
])
def test_bad_osc_targets(test_models, tone, capsys, osc, message):
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--osc", osc)
    assert rc == 2 and message.lower() in text.lower(), text


def test_bad_models_and_options(test_models, tone, tmp_path, capsys):
    notmodel = tmp_path / "m.onnx"
    notmodel.write_bytes(b"\x00garbage")
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", notmodel)
    assert rc == 2 and "not a loadable ONNX model" in text
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", tmp_path / "missing.onnx")
    assert rc == 2 and "does not exist" in text
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--rate", "0")
    assert rc == 2 and "--rate" in text
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--channel", "5")
    assert rc == 2 and "channel 5" in text
    rc, text = _main(capsys, "infer", tone, "--model", test_models[0], "--out", tmp_path / "x.npz",
                     "--height", "7")
    assert rc == 2 and "--height" in text


def test_missing_device_is_a_clear_error(test_models, capsys):
    rc, text = _main(capsys, "run", "--model", test_models[0], "--device", "9999")
    assert rc == 2 and "syncviolin devices" in text


def test_devices_lists_or_explains(capsys):
    rc, text = _main(capsys, "devices")
    assert (rc == 0 and text.strip()) or (rc == 2 and "PortAudio" in text)


def test_listen_records_a_preview_ready_file(test_models, tone, tmp_path, capsys):
    """listen's npz is what offline_train.preview draws (joints native, labels, audio aligned)."""
    from offline_train.preview import load_clip

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "streamed.npz"
    res = {}
    t = threading.Thread(target=lambda: res.setdefault("rc", cli.main(
        ["listen", "--port", str(port), "--out", str(out), "--audio", str(tone), "--idle", "1",
         "--coords", "unity"])))
    t.start()
    import time

    time.sleep(0.5)
    assert cli.main(["replay", str(tone), "--fast", "--model", str(test_models[0]), "--coords", "unity",
                     "--osc", f"127.0.0.1:{port}", "--quiet"]) == 0
    t.join(20)
    assert res.get("rc") == 0
    clip = load_clip(out)
    assert clip.joints.shape[1:] == (S.N_JOINTS, 3) and len(clip.joints) == int(3 * SR) // 400
    z = np.load(tmp_path / "pred.npz") if (tmp_path / "pred.npz").exists() else None
    assert z is None
    # native frame again: the pelvis is above the floor (z up), not along y
    assert np.all(clip.joints[:, 0, 2] > clip.joints[:, 0, 1])
    # the heard pitch, frame by frame as sent: what infer writes for the same file
    pred = tmp_path / "pred.npz"
    assert cli.main(["infer", str(tone), "--model", str(test_models[0]), "--out", str(pred), "--quiet"]) == 0
    got, want = np.load(out), np.load(pred)
    np.testing.assert_array_equal(got["frame"], want["frame"])
    assert got["received"].all()
    for key in ("pitch_hz", "pitch_confidence"):
        assert got[key].shape == (len(clip.joints),) and got[key].dtype == np.float32
        np.testing.assert_array_equal(got[key], want[key])
    half = len(clip.joints) // 2  # the tone: 440 Hz, then 587.3 Hz
    assert np.median(got["pitch_hz"][:half]) == pytest.approx(440.0, rel=1e-3)
    assert np.median(got["pitch_hz"][half:]) == pytest.approx(587.3, rel=1e-3)


def test_listen_aligns_the_pitch_with_its_frames_and_fills_gaps():
    """A frame that never came repeats the last one (received False), pitch included; a frame whose pitch
    did not come keeps the last pitch; none before the first is unvoiced (0 Hz, confidence 0)."""
    from realtime.osc import datagrams_for_frame, pitch_datagram

    joints = np.zeros((S.N_JOINTS, 3))
    codes, conf = np.array([0, 1, 2, 3]), np.full(4, 0.5)
    cap = Capture()
    for f, pitch in [(10, None), (11, (440.0, 0.75)), (12, (0.0, 0.25)), (14, (587.5, 1.0)), (15, None)]:
        for d in datagrams_for_frame(f, f / 60, joints, codes, conf):
            cap.feed(d)
        if pitch is not None:
            cap.feed(pitch_datagram(f, f / 60, *pitch))
    cap.feed(pitch_datagram(16, 16 / 60, 500.0, 1.0))  # after the last frame's joints: outside the take
    z = cap.arrays(60)
    np.testing.assert_array_equal(z["frame"], np.arange(10, 16))
    np.testing.assert_array_equal(z["received"], [True, True, True, False, True, True])
    np.testing.assert_array_equal(z["pitch_hz"], np.float32([0, 440, 0, 0, 587.5, 587.5]))
    np.testing.assert_array_equal(z["pitch_confidence"], np.float32([0, 0.75, 0.25, 0.25, 1, 1]))
    assert cap.counts["/syncviolin/pitch"] == 4


@pytest.mark.integration
def test_the_pure_data_patch_receives_the_engine_stream(test_models, tone):
    """The shipped Pd patch, headless, unpacks every frame the engine streams: the stage receiver
    against a live stream, not a hand-made one."""
    import shutil
    import subprocess

    from test_osc import PD_PATCH, LineReader, free_udp_port, stop

    from realtime.osc import Destination, OscOutput

    if shutil.which("pd") is None:
        pytest.skip("pd is not installed (Debian package puredata-core)")
    port = free_udp_port()
    proc = subprocess.Popen(["pd", "-nogui", "-noaudio", "-nomidi", "-stderr", "-open", str(PD_PATCH),
                             "-send", f"syncviolin-port {port}"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        reader = LineReader(proc.stderr)
        probe = OscOutput([Destination.parse(f"127.0.0.1:{port}")])
        reader.until(lambda s: s.startswith("syncviolin: status"), timeout=10,
                     poke=lambda: probe.send_status(1.0, 0.0, 0.0, 0))
        probe.close()
        assert cli.main(["replay", str(tone), "--fast", "--model", str(test_models[0]), "--quiet",
                         "--osc", f"127.0.0.1:{port}"]) == 0
        T = int(3 * SR) // 400
        lines = reader.until(lambda s: s.startswith(f"syncviolin: playing frame {T - 1} "), timeout=20)
    finally:
        stop(proc)
    playing = [s.split() for s in lines if s.startswith("syncviolin: playing frame")]
    frames = [int(p[3]) for p in playing]
    assert frames[-T:] == list(range(T))  # every frame, in order
    codes = np.array([[int(p[i]) for i in (7, 9, 11, 13)] for p in playing[-T:]])
    assert codes.min() >= 0 and (codes < [3, 5, 6, 13]).all()
    joints = [int(s.split()[3]) for s in lines if s.startswith("syncviolin: joints frame")]
    assert joints[-T:] == list(range(T))
    # every frame's heard pitch, just after its playing state (the tone: 440 Hz, then 587.3 Hz)
    lines += reader.until(lambda s: s.startswith(f"syncviolin: pitch frame {T - 1} "), timeout=5)
    pitch = [s.split() for s in lines if s.startswith("syncviolin: pitch frame")][-T:]
    assert [int(p[3]) for p in pitch] == list(range(T))
    f0 = np.array([float(p[7]) for p in pitch])
    conf = np.array([float(p[9]) for p in pitch])
    assert ((conf >= 0) & (conf <= 1)).all()
    near = (np.abs(f0 / 440.0 - 1) < 2e-3) | (np.abs(f0 / 587.3 - 1) < 2e-3)
    assert near.sum() >= T - 3, f0[~near]  # all but the frames at the change of note
    assert np.abs(f0[:10] / 440 - 1).max() < 2e-3 and np.abs(f0[-10:] / 587.3 - 1).max() < 2e-3


def test_a_looped_replay_stops_after_the_given_time(test_models, tone, tmp_path, capsys):
    import time

    t0 = time.perf_counter()
    rc, text = _main(capsys, "replay", tone, "--loop", "--stop-after", "1.5", "--model", test_models[0],
                     "--osc", "127.0.0.1:9", "--json-stats", tmp_path / "s.json", "--quiet")
    assert rc == 0, text
    assert 1.4 < time.perf_counter() - t0 < 4.5
    st = json.loads((tmp_path / "s.json").read_text())
    assert 80 <= st["frames"] <= 92 and st["dropped"] == 0  # 1.5 s at 60 fps
    rc, text = _main(capsys, "replay", tone, "--stop-after", "0", "--model", test_models[0])
    assert rc == 2 and "--stop-after" in text


def test_max_lag_is_checked_and_passed_on(capsys):
    ap = cli.build_parser()
    assert ap.parse_args(["run"]).max_lag == 0.25 and ap.parse_args(["replay", "x.wav"]).max_lag == 0.25
    assert ap.parse_args(["replay", "x.wav", "--max-lag", "inf"]).max_lag == float("inf")
    for bad in ("0", "-1", "soon", "nan"):
        with pytest.raises(SystemExit):
            ap.parse_args(["replay", "x.wav", "--max-lag", bad])
        assert "expected a number of seconds > 0 (or inf)" in capsys.readouterr().err


def test_onset_delta_is_checked_and_passed_on(test_models, capsys):
    ap = cli.build_parser()
    a = ap.parse_args(["replay", "x.wav", "--model", str(test_models[0]), "--onset-delta", "0.4"])
    assert cli.make_engine(a, [], max_lag_s=None).onsets.cfg.delta == 0.4
    assert ap.parse_args(["infer", "x.wav", "--out", "p.npz"]).onset_delta == OnsetConfig().delta
    with pytest.raises(EngineError, match="--onset-delta: expected onset delta to be a finite number >= 0"):
        bad = ["replay", "x.wav", "--model", str(test_models[0]), "--onset-delta", "-1"]
        cli.make_engine(ap.parse_args(bad), [], max_lag_s=None)
    a = ap.parse_args(["infer", "x.wav", "--out", "p.npz", "--model", str(test_models[0]), "--bow-hold", "50",
                       "--string-hold", "0"])
    held = cli.make_engine(a, [], max_lag_s=None).held
    assert held.holds == (4, 1, 1, 1) and held.fast == (1, 1, 1, 1)
    with pytest.raises(EngineError, match="--bow-hold/--string-hold: expected the event hold string_ms"):
        bad = ["replay", "x.wav", "--model", str(test_models[0]), "--string-hold", "-3"]
        cli.make_engine(ap.parse_args(bad), [], max_lag_s=None)
    with pytest.raises(SystemExit):  # bench measures the default engine: it takes no engine settings
        ap.parse_args(["bench", "--no-smooth"])
    assert "unrecognized arguments: --no-smooth" in capsys.readouterr().err
