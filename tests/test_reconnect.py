"""run --reconnect's state machine (:class:`realtime.sources.ReconnectingSource`) with a fake device worker:
no PortAudio, no JACK, a second or two.

The fake worker (this file, run as a script) speaks the worker protocol of :mod:`realtime.device_worker`;
what each start does is set by how many starts came before (a counter file), and each start's argument
is appended to a log, so the test sees what the retries asked for.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from realtime.sources import HEARTBEAT_SECONDS, ReconnectingSource, SourceError

RETRY = 0.3  # s between tries in these tests
CHUNK = 480  # model-rate samples per fake chunk (20 ms)


def _fake(tmp_path: Path, script: list[str]) -> tuple[list[str], Path]:
    """The command of a fake worker whose n-th start plays ``script[n]``, and the log of its arguments."""
    (tmp_path / "script.json").write_text(json.dumps(script))
    return [sys.executable, __file__, str(tmp_path)], tmp_path / "args.jsonl"


def _collect(src: ReconnectingSource, until, timeout: float = 15.0) -> list[tuple[float, object]]:
    """(time, chunk) of what chunks() yields until ``until(got)`` or ``timeout`` s."""
    got: list[tuple[float, object]] = []
    t_end = time.monotonic() + timeout
    for c in src.chunks():
        got.append((time.monotonic(), c))
        if until(got) or time.monotonic() > t_end:
            break
    return got


def test_lost_waiting_running_by_name_with_a_new_stream(tmp_path):
    """The device goes (its worker says why), the first waiting worker dies, the next finds it: the states
    go lost → waiting → running, with the reasons; retries ask for the name and host API the first
    connection found, ``retry_seconds`` apart; empty chunks flow meanwhile without a busy loop; the first
    chunk of the new stream is marked, media time goes on."""
    command, args_log = _fake(tmp_path, ["stream 10 then fail", "wait then die", "wait then stream"])
    changes = []
    src = ReconnectingSource("Fake", channel=0, retry_seconds=RETRY, command=command,
                             on_change=changes.append)
    assert src.device_name == "Fake Card 2" and src.hostapi == "Fake API" and src.state == "running"
    cpu0 = time.process_time()
    got = _collect(src, lambda g: sum(len(c.samples) > 0 and c.media_time > 1.0 for _, c in g) >= 10)
    cpu = time.process_time() - cpu0
    src.close()
    assert [c.state for c in changes] == ["lost", "waiting", "running"], changes
    assert changes[0].reason == "fake: Fake Card 2 unplugged" and src.last_loss == changes[0].reason
    assert "Fake Card 2" in changes[2].reason
    assert src.losses == 1 and src.reconnects == 1 and src.state == "running"
    assert src.reason == "fake: no input device named 'Fake Card 2' now"  # the latest try's words

    audio = [(t, c) for t, c in got if len(c.samples)]
    marked = [i for i, (_, c) in enumerate(audio) if c.new_stream]
    assert len(marked) == 1 and marked[0] >= 1, marked  # only the first chunk of the new stream
    first = audio[: marked[0]]
    assert all(c.media_time <= 10 * CHUNK / 24000 + 1e-6 for _, c in first)
    # the fake's 10 chunks of the first stream: those queued before chunks() was called are dropped
    assert sum(len(c.samples) for _, c in first) + src.dropped_samples == 10 * CHUNK
    before, after = audio[marked[0] - 1], audio[marked[0]]
    assert after[1].media_time > before[1].media_time + 2 * RETRY  # media time counts the gap
    gap = after[0] - before[0]
    assert gap >= 2 * RETRY  # lost, a retry after RETRY, that worker dies, another after RETRY more
    beats = [t for t, c in got if not len(c.samples) and before[0] < t < after[0]]
    assert len(beats) >= gap / HEARTBEAT_SECONDS - 2  # the consumer's loop goes on while lost…
    assert len(beats) <= gap / HEARTBEAT_SECONDS * 2 + 4  # … at its pace, not spinning
    assert max(np.diff([before[0], *beats, after[0]])) < HEARTBEAT_SECONDS + 0.15
    assert cpu < 0.5 * (got[-1][0] - got[0][0]) + 0.2, cpu  # the waits block (a busy loop would take ~1)

    starts = [json.loads(line) for line in args_log.read_text().splitlines()]
    assert len(starts) == 3
    assert starts[0]["device"] == "Fake" and "retry_seconds" not in starts[0]
    for s in starts[1:]:  # the retries: by the name found, not the index or the part given
        assert (s["device"], s["hostapi"], s["retry_seconds"]) == ("Fake Card 2", "Fake API", RETRY)
        assert s["channel"] == 0


def test_the_first_connection_fails_with_the_devices_message(tmp_path):
    command, _ = _fake(tmp_path, ["refuse"])
    with pytest.raises(SourceError, match="fake: no audio device 'Nothing'"):
        ReconnectingSource("Nothing", retry_seconds=RETRY, command=command)


def test_a_worker_that_goes_silent_is_lost_and_killed(tmp_path):
    """A worker that stops writing (hung in a dead server) is given up after the stall time."""
    command, _ = _fake(tmp_path, ["stream 5 then hang", "wait then stream"])
    changes = []
    src = ReconnectingSource("Fake", retry_seconds=RETRY, stall_seconds=0.2, command=command,
                             on_change=changes.append)
    got = _collect(src, lambda g: any(c.new_stream for _, c in g))
    src.close()
    assert [c.state for c in changes] == ["lost", "waiting", "running"]
    assert "no audio from device" in changes[0].reason and "1.2 s" in changes[0].reason
    assert sum(len(c.samples) > 0 for _, c in got) == 6


def test_retry_interval_must_be_positive(tmp_path):
    with pytest.raises(SourceError, match="retry interval > 0"):
        ReconnectingSource("Fake", retry_seconds=0, command=["true"])


# ---- the fake worker ------------------------------------------------------------------------------------


def _worker(folder: str, arg: str) -> None:
    from realtime.device_worker import CHUNK_HEAD, write_message

    root = Path(folder)
    with open(root / "args.jsonl", "a") as f:
        f.write(arg + "\n")
    counter = root / "starts"
    n = int(counter.read_text()) if counter.exists() else 0
    counter.write_text(str(n + 1))
    part = json.loads((root / "script.json").read_text())[n]
    out = sys.stdout.buffer
    ready = {"name": "Fake Card 2", "hostapi": "Fake API", "label": "7 'Fake Card 2' (Fake API)",
             "describe": "device 7 'Fake Card 2' (Fake API) (24000 Hz, channel 0)", "samplerate": 24000.0}

    def stream(count: int | None) -> None:
        t0, k = time.perf_counter(), 0
        while count is None or k < count:
            k += 1
            time.sleep(max(0.0, t0 + k * CHUNK / 24000 - time.perf_counter()))
            x = (0.1 * np.sin(np.arange(CHUNK) * 0.1)).astype(np.float32)
            write_message(out, b"C", CHUNK_HEAD.pack(time.perf_counter(), k * CHUNK / 24000, 0, 0, 0, 0)
                          + x.tobytes())

    if part == "refuse":
        write_message(out, b"E", b"fake: no audio device 'Nothing' (see `syncviolin devices`)")
        return
    if part.startswith("wait"):
        write_message(out, b"W", b"fake: no input device named 'Fake Card 2' now")
        if part.endswith("die"):
            return  # a worker that ends without a word (PortAudio aborted in it)
        time.sleep(0.1)
    write_message(out, b"R", json.dumps(ready).encode())
    if part == "stream 10 then fail":
        stream(10)
        write_message(out, b"E", b"fake: Fake Card 2 unplugged")
    elif part == "stream 5 then hang":
        stream(5)
        time.sleep(60)
    else:
        stream(None)


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2])
    sys.stdout.flush()
    os._exit(0)
