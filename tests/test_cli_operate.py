"""Operating `syncviolin run`/`replay` unattended: OSC destinations that fail beside good ones, the status
message's uptime, input state and error counters, --log-file (ISO timestamps, rotation), journald lines."""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from conftest import Collector

from realtime import cli
from realtime.osc import ADDR_JOINTS, ADDR_STATUS

REPO = Path(__file__).resolve().parents[1]
SR = 24000
ISO = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}[+-]\d\d:\d\d"


@pytest.fixture
def tone(tmp_path):
    t = np.arange(int(3.0 * 44100)) / 44100
    path = tmp_path / "tone.wav"
    sf.write(path, (0.3 * np.sin(2 * np.pi * 440.0 * t)).astype(np.float32), 44100, subtype="FLOAT")
    return path


def refused_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # bound and released: nobody listens
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _main(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_a_paced_replay_to_a_refusing_destination_beside_a_good_one(test_models, tone, tmp_path, capsys):
    rx, gone = Collector(), refused_port()
    stats, log = tmp_path / "s.json", tmp_path / "logs" / "engine.log"
    rc, text = _main(capsys, "replay", tone, "--model", test_models[0], "--duration", "2.5",
                     "--osc", f"127.0.0.1:{gone}", "--osc", f"127.0.0.1:{rx.port}",
                     "--json-stats", stats, "--log-file", log)
    rx.close(0.3)
    assert rc == 0, text
    st = json.loads(stats.read_text())
    frames = [a[0] for a in rx.args(ADDR_JOINTS)]
    assert frames == list(range(st["sent"])) and st["sent"] == 150  # every frame reached the good one
    bad, good = st["osc"]["destinations"]
    assert good["errors"] == 0 and good["destination"] == f"127.0.0.1:{rx.port}"
    assert bad["errors_by_kind"].get("ECONNREFUSED", 0) > 0 and bad["failing"]
    assert bad["sent"] + bad["errors"] == good["sent"]  # every datagram either left or was refused
    assert re.fullmatch(r"\d{4}-.*[+-]\d\d:\d\d", bad["failing_since"]) and bad["failing_s"] >= 0
    statuses = rx.args(ADDR_STATUS)
    assert len(statuses) >= 2
    uptimes = [s[4] for s in statuses]
    assert uptimes == sorted(uptimes) and uptimes[0] > 0.5  # once a second, counting up
    last = statuses[-1]
    assert last[5] == "running" and last[6] == 0 and last[7] > 0 and last[8] == 1
    entry_bad, entry_good = last[9].split(" ")
    assert re.fullmatch(rf"127\.0\.0\.1:{gone}=\d+!ECONNREFUSED:\d+", entry_bad)
    assert entry_good == f"127.0.0.1:{rx.port}=0"
    # stderr: the warning when it started failing and the summary of its books; the log file the same
    assert f"syncviolin: warning: OSC destination 127.0.0.1:{gone} fails: ECONNREFUSED" in text
    assert re.search(rf"syncviolin: warning: OSC destination 127\.0\.0\.1:{gone}: \d+ datagrams sent, "
                     r"\d+ not \(\d+ ECONNREFUSED\)", text)
    lines = log.read_text().splitlines()
    assert lines and all(re.match(rf"{ISO} (INFO|WARNING|ERROR) ", s) for s in lines), lines
    assert any(f"WARNING OSC destination 127.0.0.1:{gone} fails" in s for s in lines)
    assert any(" INFO 150 frames, 0 dropped" in s for s in lines)


def _as_a_background_job() -> None:
    """What a shell without job control does to a job it starts with ``&``: SIGINT ignored."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_looped_replay_stops_cleanly_on_a_signal(test_models, tone, tmp_path, sig):
    """`replay --loop` until a signal (systemd's SIGTERM, or SIGINT to a job started with SIGINT ignored):
    the engine stops, the report and the stats are written, exit 0."""
    import signal

    rx = Collector()
    stats = tmp_path / "s.json"
    proc = subprocess.Popen([sys.executable, "-m", "realtime", "replay", str(tone), "--loop", "--quiet",
                             "--model", str(test_models[0]), "--osc", f"127.0.0.1:{rx.port}",
                             "--json-stats", str(stats)], cwd=REPO, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_a_background_job)
    try:
        t_end = time.monotonic() + 60
        while not rx.args(ADDR_JOINTS) and time.monotonic() < t_end and proc.poll() is None:
            time.sleep(0.1)
        assert rx.args(ADDR_JOINTS), proc.stderr.read() if proc.poll() is not None else "no frames"
        proc.send_signal(getattr(signal, sig))
        assert proc.wait(30) == 0  # only bounds a hang
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        rx.close(0.3)
    st = json.loads(stats.read_text())
    assert st["sent"] >= 1 and "Traceback" not in err
    assert [a[0] for a in rx.args(ADDR_JOINTS)] == list(range(st["sent"]))  # nothing sent after the report


def test_a_hostname_that_does_not_resolve_is_a_warning_beside_another(test_models, tone, tmp_path, capsys):
    rx = Collector()
    stats = tmp_path / "s.json"
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--osc",
                     "no-such-host.invalid:9000", "--osc", f"127.0.0.1:{rx.port}", "--json-stats", stats)
    rx.close(0.3)
    assert rc == 0, text
    assert "syncviolin: warning: OSC destination no-such-host.invalid:9000 does not resolve now; trying " \
           "again every 10 s" in text
    st = json.loads(stats.read_text())
    late, good = st["osc"]["destinations"]
    assert late["sent"] == 0 and set(late["errors_by_kind"]) == {"unresolved"}
    assert late["errors"] == good["sent"] and good["errors"] == 0
    assert [a[0] for a in rx.args(ADDR_JOINTS)] == list(range(st["sent"]))
    # alone it is still an error at start, saying what was expected
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--osc",
                     "no-such-host.invalid:9000")
    assert rc == 2 and "could not resolve" in text and "expected a host that resolves" in text


def test_log_options_are_checked(test_models, tone, tmp_path, capsys):
    rc, text = _main(capsys, "replay", tone, "--fast", "--model", test_models[0], "--log-file", tmp_path)
    assert rc == 2 and f"syncviolin: error: --log-file {tmp_path}: cannot open it for writing" in text
    assert "expected a file path in a writable directory" in text
    for flag, value, says in (("--log-max-bytes", "0", "≥ 1"), ("--log-backups", "-1", "≥ 0"),
                              ("--log-max-bytes", "ten", "≥ 1")):
        with pytest.raises(SystemExit):
            cli.main(["replay", str(tone), flag, value])
        assert f"expected a whole number {says}, got '{value}'" in capsys.readouterr().err


def test_the_log_file_rotates_at_its_size(tmp_path):
    path = tmp_path / "x.log"
    a = argparse.Namespace(log_file=path, log_max_bytes=2000, log_backups=2)
    with cli.engine_logging(a):
        for k in range(200):
            cli.LOG.info(f"line {k:03d} " + "x" * 40)
        cli.LOG_FILE.info("only in the file")
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["x.log", "x.log.1", "x.log.2"]  # two old ones kept
    assert all(p.stat().st_size <= 2000 for p in tmp_path.iterdir())
    last = path.read_text().splitlines()
    assert re.fullmatch(rf"{ISO} INFO line 199 x{{40}}", last[-2])
    assert last[-1].endswith(" INFO only in the file")
    assert not cli.LOG.handlers and not cli.LOG_FILE.handlers  # taken down at the end


def test_stderr_lines_for_a_terminal_and_for_journald(tmp_path, monkeypatch):
    rec = logging.LogRecord("syncviolin", logging.WARNING, __file__, 1, "OSC destination x fails", None, None)
    assert cli.PlainFormatter().format(rec) == "syncviolin: warning: OSC destination x fails"
    assert cli.PlainFormatter(journal=True).format(rec) == "<4>syncviolin: warning: OSC destination x fails"
    rec.levelno = logging.INFO
    assert cli.PlainFormatter(journal=True).format(rec) == "<6>syncviolin: OSC destination x fails"
    with open(tmp_path / "err", "w") as f:
        monkeypatch.setattr("sys.stderr", f)
        st = os.fstat(f.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert cli._stderr_on_journal()
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino + 1}")  # another stream: not ours
        assert not cli._stderr_on_journal()
        monkeypatch.delenv("JOURNAL_STREAM")
        assert not cli._stderr_on_journal()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_systemd_unit_example_verifies(tmp_path):
    """docs/syncviolin.service passes `systemd-analyze verify` (its ExecStart pointed at this checkout's
    command, since /opt/syncviolin is where it is meant to be installed, not here)."""
    unit = (REPO / "docs" / "syncviolin.service").read_text()
    assert "Restart=on-failure" in unit and "SupplementaryGroups=audio" in unit
    assert "NoNewPrivileges=yes" in unit and "ProtectSystem=strict" in unit
    exe = Path(sys.executable).with_name("syncviolin")
    if not exe.is_file():
        pytest.skip(f"no {exe} to point ExecStart at")
    here = unit.replace("/opt/syncviolin/.venv/bin/syncviolin", str(exe))
    (tmp_path / "syncviolin.service").write_text(here)
    proc = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "syncviolin.service")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr


class BrokenSource:
    """A source that gives half a second of audio and then stops with an error, like a device unplugged."""

    error: str | None = None

    def chunks(self):
        from realtime.sources import Chunk

        for k in range(5):
            yield Chunk(np.zeros(2400, np.float32), time.perf_counter(), (k + 1) * 0.1)
        self.error = "input from device 3 'USB Audio' stopped: the device disappeared"

    def close(self) -> None:
        pass


def test_an_input_that_stops_with_an_error_exits_with_status_1(test_models, capsys):
    a = cli.build_parser().parse_args(["replay", "x.wav", "--model", str(test_models[0]), "--osc",
                                       f"127.0.0.1:{refused_port()}", "--quiet"])
    with cli.engine_logging(a):
        rc = cli.serve(a, BrokenSource(), max_lag_s=None, flush=False)
    assert rc == 1  # so that Restart=on-failure starts it again
    assert "syncviolin: warning: the source stopped: input from device 3 'USB Audio' stopped" in \
        capsys.readouterr().err


class FakeEngine:
    def __init__(self) -> None:
        from realtime.engine import EngineStats

        self.stats = EngineStats()
        self.stats.chunk_errors, self.stats.dropped = 2, 7
        self.current = None

    def fps_now(self) -> float:
        return 59.5


class TtyErr:
    """A terminal on stderr, as far as the status line can tell."""

    def __init__(self) -> None:
        self.text = ""

    def isatty(self) -> bool:
        return True

    def write(self, s: str) -> int:
        self.text += s
        return len(s)

    def flush(self) -> None:
        pass


def test_the_status_line_on_a_terminal_and_the_status_message(monkeypatch):
    from realtime.osc import Destination, OscOutput

    rx, gone = Collector(), refused_port()
    err = TtyErr()
    monkeypatch.setattr("sys.stderr", err)
    source = argparse.Namespace(state="waiting")  # a source may say so (the input's supervision)
    out = OscOutput([Destination.parse(f"127.0.0.1:{gone}"), Destination.parse(f"127.0.0.1:{rx.port}")],
                    resolve_period_s=None)
    a = argparse.Namespace(log_file=None)
    try:
        with cli.engine_logging(a):
            status = cli.StatusLine(False, out, source)
            engine = FakeEngine()
            for _ in range(3):
                status(engine)
                time.sleep(0.05)  # the refusal of the first status comes back before the next
            status.end()
    finally:
        out.close()
        rx.close(0.3)
    (*_, last) = rx.args(ADDR_STATUS)
    assert last[3] == 7 and last[5] == "waiting" and last[6] == 2 and last[7] >= 1 and last[8] == 1
    assert last[4] > 0.09  # uptime since the status line started
    # the live line is rewritten in place; the warning goes on a line of its own below it
    assert err.text.startswith("\rframe       0   59.5 fps")
    assert f"\nsyncviolin: warning: OSC destination 127.0.0.1:{gone} fails: ECONNREFUSED" in err.text
    assert f"OSC failing: 127.0.0.1:{gone} ECONNREFUSED 0 s" in err.text


def test_a_loss_shows_in_the_next_status_message_however_soon_the_input_moved_on(monkeypatch):
    """The source may go lost → waiting (or back to running) between two status messages, once a second:
    the next message still says lost, once; the terminal line says what is true now."""
    from realtime.sources import InputChange

    sent = []

    class Osc:
        links: list = []
        stats = {"send_errors": 0}

        def send_status(self, *args, input_state, **kw):
            sent.append(input_state)

    monkeypatch.setattr("sys.stderr", TtyErr())
    source = argparse.Namespace(state="running", reason="", retry_seconds=1.0)
    with cli.engine_logging(argparse.Namespace(log_file=None)):
        status = cli.StatusLine(True, Osc(), source)
        status(FakeEngine())
        status.input_changed(InputChange("lost", "gone"))
        source.state = "waiting"
        status.input_changed(InputChange("waiting", "looking"))
        status(FakeEngine())
        status(FakeEngine())
        status.end()
    assert sent == ["running", "lost", "waiting"]


def test_the_input_lost_and_back_in_the_status_line_and_the_log(monkeypatch):
    """run --reconnect: the state and its reason in the live line; a warning when the input is lost and a
    line when it runs again (below the live line)."""
    from realtime.sources import InputChange

    err = TtyErr()
    monkeypatch.setattr("sys.stderr", err)
    why = "input stream of device 0 'system' (JACK Audio Connection Kit) stopped"
    source = argparse.Namespace(state="lost", reason=why, retry_seconds=1.0)
    with cli.engine_logging(argparse.Namespace(log_file=None)):
        status = cli.StatusLine(False, None, source)
        status(FakeEngine())
        status.input_changed(InputChange("lost", why))
        source.state, source.reason = "running", "device 0 'system' (JACK Audio Connection Kit) is back"
        status.input_changed(InputChange("running", source.reason))
        status(FakeEngine())
        status.end()
    lines = err.text.split("\n")
    assert lines[0].startswith("\rframe") and lines[0].endswith(f"  input lost: {why}")
    assert lines[1] == f"syncviolin: warning: input lost: {why}; trying again by name every 1 s"
    assert lines[2] == f"syncviolin: input running again: {source.reason}"
    assert lines[3].startswith("\rframe") and "input" not in lines[3]
