"""OSC destinations that come and go (realtime.osc.OscOutput, DestinationLink): a receiver that closes and
comes back, an unroutable one, a hostname that stops or starts resolving — counted per destination, never
fatal, and the other destinations keep every frame."""

from __future__ import annotations

import errno
import json
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Collector

from realtime import osc
from realtime.osc import Destination, OscError, OscOutput, decode_datagram

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def frame_data():
    rng = np.random.default_rng(3)
    return rng.uniform(-1, 1, (75, 3)), np.array([0, 1, 2, 3], np.int8), np.array([0.9, 0.8, 0.7, 0.6])


def frames(c: Collector) -> list[int]:
    """The frame numbers of the ``/syncviolin/joints`` messages ``c`` received, in order."""
    return [a[0] for a in c.args(osc.ADDR_JOINTS)]


def send(out: OscOutput, frame_data, frames: range, pause: float = 0.002) -> None:
    for k in frames:
        out.send_frame(k, k / 60, *frame_data)
        time.sleep(pause)  # the ICMP answer of a refused datagram comes back before the next send


def test_a_receiver_that_closes_and_comes_back(frame_data):
    a, b = Collector(), Collector()
    port_b = b.port
    out = OscOutput([Destination.parse(f"127.0.0.1:{a.port}"), Destination.parse(f"127.0.0.1:{port_b}")],
                    resolve_period_s=None)
    link_a, link_b = out.links
    try:
        send(out, frame_data, range(0, 40))
        b.close()  # its port now refuses: ICMP port unreachable → ECONNREFUSED on a later send to it
        send(out, frame_data, range(40, 100))
        assert link_b.errors.get("ECONNREFUSED", 0) > 0 and link_b.failing()
        assert link_a.error_count == 0 and not link_a.failing()
        refused = link_b.errors["ECONNREFUSED"]  # what the status carries (sent to b too: maybe refused)
        out.send_status(60.0, 1.0, 2.0, 0, uptime_s=5.0)
        st = out.stats
        assert st["failing"] == 1 and st["destinations"][1]["failing"]
        assert st["destinations"][1]["errors_by_kind"]["ECONNREFUSED"] == link_b.errors["ECONNREFUSED"]
        assert st["destinations"][1]["failing_since"] is not None and st["destinations"][1]["failing_s"] >= 0
        assert st["last_error"].startswith(f"127.0.0.1:{port_b}: ECONNREFUSED")
        b = Collector(port_b)  # back on the same port
        send(out, frame_data, range(100, 160))
    finally:
        out.close()
        a.close()
        b.close()
    assert frames(a) == list(range(160))  # every frame reached the other receiver, in order
    assert frames(b)[-50:] == list(range(110, 160))  # the one that came back receives again
    status = a.args(osc.ADDR_STATUS)[-1]  # f f f i f s i i i s, as sent while b refused
    assert status[4:9] == (5.0, "running", 0, refused, 1)
    entry_a, entry_b = status[9].split(" ")
    assert entry_a == f"127.0.0.1:{a.port}=0"
    name, _, rest = entry_b.rpartition("=")
    count, kind_seconds = rest.split("!")
    assert name == f"127.0.0.1:{port_b}" and int(count) > 0 and kind_seconds.startswith("ECONNREFUSED:")
    # the sent and refused datagrams of b account for everything sent to it while it was away
    assert link_b.sent + link_b.error_count == link_a.sent


class UnroutableSocket:
    """What a socket does towards a network without a route: connect and every send fail ENETUNREACH."""

    def __init__(self) -> None:
        self.sends = 0

    def sendto(self, data: bytes, addr) -> int:
        self.sends += 1
        raise OSError(errno.ENETUNREACH, "Network is unreachable")

    send = sendto

    def close(self) -> None:
        pass


def test_an_unroutable_destination_beside_a_good_one(frame_data):
    a = Collector()
    out = OscOutput([Destination.parse(f"127.0.0.1:{a.port}"), Destination.parse("203.0.113.7:9000")],
                    resolve_period_s=None)
    good, bad = out.links
    fake = UnroutableSocket()
    bad.route = (fake, bad.dest.sockaddr)  # as _connect leaves a link whose connect failed
    try:
        send(out, frame_data, range(50), pause=0.0)
        out.send_status(60.0, 1.0, 2.0, 0)
    finally:
        out.close()
        a.close()
    assert frames(a) == list(range(50))
    n = 50 * 3 + 2 + 1  # joints, playing, props a frame, the first frame's bow and string events, the status
    assert bad.errors == {"ENETUNREACH": n} and bad.sent == 0 and fake.sends == n
    assert good.error_count == 0 and good.sent == n
    assert a.args(osc.ADDR_STATUS)[-1][9].split(" ")[1].startswith(f"203.0.113.7:9000={n - 1}!ENETUNREACH:")


@pytest.mark.skipif(shutil.which("unshare") is None or shutil.which("ip") is None,
                    reason="needs unshare and ip (util-linux, iproute2) for a network namespace")
def test_an_unroutable_destination_in_a_network_without_routes(tmp_path):
    """The real kernel's answer: a network namespace with only loopback (no route anywhere else), a good
    receiver on loopback and a TEST-NET-3 destination. Connecting fails ENETUNREACH; every send to it is
    counted as such, none stops the stream, the good receiver gets every frame; a refresh tries again."""
    script = textwrap.dedent(f"""
        import json, socket, sys
        sys.path.insert(0, {str(REPO)!r})
        import numpy as np
        from realtime.osc import Destination, OscOutput
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(0.5)
        out = OscOutput([Destination.parse(f"127.0.0.1:{{rx.getsockname()[1]}}"),
                         Destination.parse("203.0.113.7:9000")], resolve_period_s=None)
        j, c, p = np.zeros((75, 3)), np.array([0, 1, 2, 3], np.int8), np.full(4, 0.5)
        for k in range(30):
            out.send_frame(k, k / 60, j, c, p)
        out.refresh()
        for k in range(30, 40):
            out.send_frame(k, k / 60, j, c, p)
        got = []
        try:
            while True:
                got.append(rx.recv(65536))
        except TimeoutError:
            pass
        out.close()
        print(json.dumps({{"received": len(got), "stats": out.stats}}))
    """)
    proc = subprocess.run(["unshare", "-rn", "sh", "-c", f'ip link set lo up && "{sys.executable}" -'],
                          input=script, capture_output=True, text=True, timeout=60)
    if proc.returncode != 0 and "unshare" in proc.stderr:
        pytest.skip(f"no user network namespace here: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    good, bad = res["stats"]["destinations"]
    n = 40 * 3 + 2  # joints, playing and the props per frame, the first frame's bow and string events
    assert res["received"] == n and good["sent"] == n and good["errors"] == 0
    assert bad["errors_by_kind"] == {"ENETUNREACH": n} and bad["sent"] == 0 and bad["failing"]


def test_a_hostname_that_resolves_late_then_moves_then_stops(monkeypatch, frame_data):
    a, b = Collector(), Collector()
    answer: dict[str, object] = {"addr": None}

    def fake_getaddrinfo(host, port):
        if host != "stage-pc.example":
            return socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        if answer["addr"] is None:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return [(socket.AF_INET, socket.SOCK_DGRAM, 17, "", answer["addr"])]

    monkeypatch.setattr(osc.destinations, "getaddrinfo", fake_getaddrinfo)
    with pytest.raises(OscError, match="could not resolve the host of OSC destination 'stage-pc.example:9"):
        Destination.parse("stage-pc.example:9000")  # the default: resolved now or an error
    late = Destination.parse("stage-pc.example:9000", resolve=False)
    assert not late.resolved and late.hostname
    out = OscOutput([Destination.parse(f"127.0.0.1:{a.port}"), late], resolve_period_s=None)
    good, link = out.links
    try:
        send(out, frame_data, range(10), pause=0.0)
        assert link.errors == {"unresolved": 32} and link.sent == 0 and link.failing()  # 2: first events
        out.refresh()  # still nothing
        assert link.resolve_failures == 1 and link.route is None
        answer["addr"] = ("127.0.0.1", a.port)  # resolves now, to a's address
        out.refresh()
        send(out, frame_data, range(10, 20), pause=0.0)
        answer["addr"] = ("127.0.0.1", b.port)  # the receiver comes back under a new address
        out.refresh()
        send(out, frame_data, range(20, 30), pause=0.0)
        answer["addr"] = None  # stops resolving: its last address is kept
        out.refresh()
        send(out, frame_data, range(30, 40), pause=0.0)
        assert link.resolve_failures == 2 and "sending to its last address 127.0.0.1" in link.last_error
    finally:
        out.close()
        a.close()
        b.close()
    assert good.error_count == 0
    assert frames(a) == list(range(10)) + sorted(2 * list(range(10, 20))) + list(range(20, 40))
    assert frames(b) == list(range(20, 40))
    assert link.errors == {"unresolved": 32} and link.sent == 30 * 3


def test_the_refresh_thread_finds_a_hostname_without_the_send_waiting(monkeypatch, frame_data):
    """Resolution runs in the background: a resolver that takes 0.5 s never delays a send."""
    a = Collector()
    ready = threading.Event()

    def slow_getaddrinfo(host, port):
        time.sleep(0.5)
        if not ready.is_set():
            raise socket.gaierror(socket.EAI_AGAIN, "Temporary failure in name resolution")
        return [(socket.AF_INET, socket.SOCK_DGRAM, 17, "", ("127.0.0.1", a.port))]

    monkeypatch.setattr(osc.destinations, "getaddrinfo", slow_getaddrinfo)
    late = Destination.parse("late.example:9000", resolve=False)
    out = OscOutput([late], resolve_period_s=0.05)
    (link,) = out.links
    worst = 0.0
    try:
        ready.set()
        t_end = time.monotonic() + 5.0
        k = 0
        while time.monotonic() < t_end and not frames(a):
            t0 = time.perf_counter()
            out.send_frame(k, k / 60, *frame_data)
            worst = max(worst, time.perf_counter() - t0)
            k += 1
            time.sleep(1 / 60)
        assert frames(a), "the hostname was never resolved again"
    finally:
        out.close()
        a.close()
    assert worst < 0.05, f"a send took {worst * 1000:.1f} ms"
    assert link.errors.get("unresolved", 0) > 0 and link.sent > 0


def test_the_status_destinations_fit_one_datagram():
    entries = [f"receiver-{k:03d}.example.org:9000=123456!ECONNREFUSED:3600" for k in range(60)]
    d = osc.status_datagram(60.0, 1.0, 2.0, 0, 1.0, "running", 0, 1, 60, entries)
    assert len(d) <= osc.MAX_DATAGRAM
    (m,) = decode_datagram(d)
    assert osc.check_message(m)
    parts = m.args[9].split(" ")
    assert parts[:-1] == entries[:len(parts) - 1] and parts[-1] == f"+{60 - (len(parts) - 1)}"
    with pytest.raises(OscError, match="expected an input state of lowercase letters"):
        osc.status_datagram(60.0, 1.0, 2.0, 0, 1.0, "Running now")
