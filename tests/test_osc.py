"""OSC output (realtime.osc): datagram layout and sizes, events, status, destinations, and real receivers
written by others: python-osc, liblo's oscdump, Pure Data with the shipped receiver patch."""

from __future__ import annotations

import errno
import queue
import re
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import stop_process
from pythonosc import dispatcher as osc_dispatcher
from pythonosc import osc_server
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

from models.labels import CLASSES
from models.skeleton import NAMES, convert_coords
from realtime import osc
from realtime.osc import Destination, OscError, OscOutput

REPO = Path(__file__).resolve().parents[1]
PD_PATCH = REPO / "realtime" / "receivers" / "pd" / "syncviolin_receive.pd"


# ---------------------------------------------------------------- helpers

@pytest.fixture
def frame_data():
    rng = np.random.default_rng(7)
    joints = rng.uniform(-2, 2, (75, 3))  # metres, native frame
    codes = np.array([1, 2, 3, 4], dtype=np.int8)  # down, D, ring, 5th position
    confidence = np.array([0.5, 0.25, 0.75, 1.0])
    return joints, codes, confidence


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Receiver:
    """A plain UDP socket on a free port that collects datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.dest = Destination.parse(f"127.0.0.1:{self.port}")

    def take(self, n: int) -> list[bytes]:
        return [self.sock.recv(65536) for _ in range(n)]

    def drain(self) -> list[bytes]:
        out = []
        self.sock.settimeout(0.05)
        try:
            while True:
                out.append(self.sock.recv(65536))
        except TimeoutError:
            pass
        self.sock.settimeout(2.0)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def messages(datagram: bytes) -> list[OscMessage]:
    """The messages of a datagram (a bundle's in order)."""
    if OscBundle.dgram_is_bundle(datagram):
        return [m for m in OscBundle(datagram)]
    return [OscMessage(datagram)]


def type_tags(datagram: bytes) -> list[str]:
    """The type-tag string of each message in a datagram, read from the bytes."""
    out = []
    for m in messages(datagram):
        raw = m.dgram
        start = (raw.index(b"\0") // 4 + 1) * 4  # past the padded address
        out.append(raw[start:raw.index(b"\0", start)].decode("ascii"))
    return out


def f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


# ---------------------------------------------------------------- encoding

def test_encode_message_round_trips_through_python_osc():
    d = osc.encode_message("/a/b", [3, -2**31, 0.1, "hello", np.int16(5), np.float32(2.5), ""])
    m = OscMessage(d)
    assert m.address == "/a/b"
    assert m.params == [3, -2**31, pytest.approx(0.1, abs=1e-7), "hello", 5, 2.5, ""]
    assert type_tags(d) == [",iifsifs"]
    assert len(d) % 4 == 0


@pytest.mark.parametrize("address, args, match", [
    ("no/slash", [], "starting with '/'"),
    ("/x", [b"raw"], "expected int, float or str"),
    ("/x", [None], "expected int, float or str"),
    ("/x", [2**31], "int32"),
    ("/x", [1e39], "float32"),
    ("/x", ["a\0b"], "NUL"),
    ("/x", [0.0] * 300, "at most 1200"),
])
def test_encode_message_rejects_what_receivers_cannot_take(address, args, match):
    with pytest.raises(OscError, match=match):
        osc.encode_message(address, args)
    assert issubclass(OscError, ValueError)


def test_pack_bundles_keeps_order_and_the_size_limit():
    msgs = [osc.encode_message(f"/m/{i}", [float(i)] * 20) for i in range(40)]
    bundles = osc.pack_bundles(msgs)
    assert len(bundles) > 1 and all(len(b) <= osc.MAX_DATAGRAM for b in bundles)
    got = [m for b in bundles for m in messages(b)]
    assert [m.address for m in got] == [f"/m/{i}" for i in range(40)]
    assert all(b[8:16] == (1).to_bytes(8, "big") for b in bundles)  # time tag "immediately"
    with pytest.raises(OscError, match="at most 1200"):
        osc.encode_bundle(msgs)


def test_frame_profile_datagrams(frame_data):
    joints, codes, conf = frame_data
    d = osc.datagrams_for_frame(1234, 20.5, joints, codes, conf, profile="frame")
    # 20 address + 232 type tags + 4·227 ; 20 + 12 + 40 ; the props: 20 (16) + 12 + 4·9
    assert [len(x) for x in d] == [1160, 72, 156]  # the props: one bundle, 16 + 4 + 68 + 4 + 64
    j, p = OscMessage(d[0]), OscMessage(d[1])
    assert j.address == "/syncviolin/joints" and type_tags(d[0]) == [",if" + "f" * 225]
    assert j.params[:2] == [1234, 20.5]
    np.testing.assert_array_equal(j.params[2:], f32(joints).ravel())
    assert p.address == "/syncviolin/playing" and type_tags(d[1]) == [",ifiiiiffff"]
    assert p.params[:6] == [1234, 20.5, 1, 2, 3, 4]
    np.testing.assert_array_equal(p.params[6:], f32(conf))


@pytest.mark.parametrize("preset", ["zup", "unity", "unreal"])
@pytest.mark.parametrize("layout", ["float32", "float64", "strided"])
def test_frame_profile_compiled_encoding_equals_the_generic_encoder(frame_data, preset, layout):
    """The frame profile's one compiled pass (joints, playing, the props bundle) against the generic
    message and bundle encoders fed the same values, byte for byte, in every coordinate preset."""
    from models import instrument as INS
    from models.skeleton import convert_rotation

    joints, codes, conf = frame_data
    j = {"float32": joints.astype(np.float32), "float64": joints,
         "strided": np.asfortranarray(joints.astype(np.float32))}[layout]
    got = osc.datagrams_for_frame(77, 12.345, j, codes, conf, profile="frame", coords=preset)
    pr = INS.props(np.asarray(j, np.float64) if layout != "float32" else j)
    xyz = convert_coords(np.asarray(j), preset)
    want_joints = osc.encode_message("/syncviolin/joints", [77, 12.345, *[float(v) for v in xyz.ravel()]])
    want_playing = osc.encode_message("/syncviolin/playing", [77, 12.345, *codes.tolist(), *conf.tolist()])
    props = [osc.encode_message(addr, [77, 12.345, *convert_coords(pos[0], preset).tolist(),
                                       *convert_rotation(rot[0], preset).tolist()])
             for addr, pos, rot in (("/syncviolin/violin", pr.violin_position, pr.violin_rotation),
                                    ("/syncviolin/bow", pr.bow_position, pr.bow_rotation))]
    assert got == [want_joints, want_playing, osc.encode_bundle(props)]
    with pytest.raises(OscError, match="frame number"):
        osc.datagrams_for_frame(2**31, 0.0, j, codes, conf, profile="frame", coords=preset)


def test_joints_profile_bundles(frame_data):
    joints, codes, conf = frame_data
    d = osc.datagrams_for_frame(99, 1.5, joints, codes, conf, profile="joints")
    assert all(osc.MAX_DATAGRAM >= len(x) for x in d) and len(d) == 4
    assert [len(x) for x in d] == [1148, 1184, 1200, 700]
    assert all(OscBundle.dgram_is_bundle(x) and x[8:16] == (1).to_bytes(8, "big") for x in d)
    got = [m for x in d for m in messages(x)]
    assert [m.address for m in got] == [f"/syncviolin/joint/{n}" for n in NAMES] + ["/syncviolin/playing"]
    for k, m in enumerate(got[:75]):
        np.testing.assert_array_equal(m.params, f32(joints[k]))
    assert got[-1].params[:6] == [99, 1.5, 1, 2, 3, 4]  # playing: the last element of the last bundle
    assert {t for x in d for t in type_tags(x)} == {",fff", ",ifiiiiffff"}


def test_pitch_datagram():
    d = osc.pitch_datagram(1234, 20.5, 440.25, 0.875)
    assert len(d) == 44  # 20 address + 8 type tags + 4·4
    m = OscMessage(d)
    assert m.address == "/syncviolin/pitch" and type_tags(d) == [",ifff"]
    assert m.params == [1234, 20.5, 440.25, 0.875]
    assert [type(v) for v in m.params] == [int, float, float, float]
    m = OscMessage(osc.pitch_datagram(7, 0.1, 0.0, 0.0625))  # unvoiced: f0 0, the confidence still sent
    assert m.params == [7, pytest.approx(0.1), 0.0, 0.0625]
    assert d == osc.encode_message("/syncviolin/pitch", [1234, 20.5, 440.25, 0.875])


@pytest.mark.parametrize("profile, n_data", [("frame", 3), ("joints", 4)])
def test_pitch_comes_after_the_frame_data_before_its_events(receiver, frame_data, profile, n_data):
    joints, codes, conf = frame_data
    with OscOutput([receiver.dest], profile=profile) as out:
        out.send_frame(12, 0.2, joints, codes, conf, onset=True, pitch=(587.5, 0.75))
        grams = receiver.take(n_data + 4)
    addrs = [[m.address for m in messages(g)] for g in grams]
    # frame: its own message, then the props; joints: the last bundle's
    assert [a for g in addrs[:n_data] for a in g][-3 if profile == "frame" else -1] == "/syncviolin/playing"
    if profile == "frame":
        assert addrs[2] == ["/syncviolin/violin", "/syncviolin/bow"] and OscBundle.dgram_is_bundle(grams[2])
    assert addrs[n_data:] == [["/syncviolin/pitch"], ["/syncviolin/event/bow"], ["/syncviolin/event/string"],
                              ["/syncviolin/event/note"]]
    assert not OscBundle.dgram_is_bundle(grams[n_data])  # a plain message in both profiles
    assert OscMessage(grams[n_data]).params == [12, pytest.approx(0.2), 587.5, 0.75]


@pytest.mark.parametrize("preset", ["zup", "unity", "unreal"])
def test_coordinate_presets(frame_data, preset):
    joints, codes, conf = frame_data
    expect = {"zup": joints, "unity": joints[:, [0, 2, 1]], "unreal": 100 * joints[:, [1, 0, 2]]}[preset]
    np.testing.assert_array_equal(convert_coords(joints, preset), expect)
    for profile in osc.PROFILES:
        d = osc.datagrams_for_frame(0, 0.0, joints, codes, conf, profile=profile, coords=preset)
        if profile == "frame":
            vals = np.array(OscMessage(d[0]).params[2:]).reshape(75, 3)
        else:
            vals = np.array([m.params for x in d for m in messages(x)][:75])
        np.testing.assert_allclose(vals, expect, rtol=1e-7, atol=0)  # float32 precision


def test_only_i_f_s_type_tags_and_the_size_limit_everywhere(frame_data):
    joints, codes, conf = frame_data
    grams = [osc.status_datagram(59.9, 1.5, 4.0, 3), osc.note_datagram(5, 0.1),
             osc.pitch_datagram(5, 0.1, 440.0, 0.5)]
    grams += osc.event_datagrams(None, [0, 3, 0, 0], 5, 0.1)
    for profile in osc.PROFILES:
        grams += osc.datagrams_for_frame(5, 0.1, joints, codes, conf, profile=profile)
    for g in grams:
        assert len(g) <= osc.MAX_DATAGRAM and len(g) % 4 == 0
        for tags in type_tags(g):
            assert tags[0] == "," and set(tags[1:]) <= set("ifs"), tags


def test_frame_input_is_checked(frame_data):
    joints, codes, conf = frame_data
    with pytest.raises(ValueError, match=r"expected joints of shape \(75, 3\)"):
        osc.datagrams_for_frame(0, 0.0, joints[:74], codes, conf)
    with pytest.raises(ValueError, match="expected codes in"):
        osc.datagrams_for_frame(0, 0.0, joints, np.array([3, 0, 0, 0]), conf)
    with pytest.raises(ValueError, match="expected integer codes"):
        osc.datagrams_for_frame(0, 0.0, joints, np.array([0.0, 0, 0, 0]), conf)
    with pytest.raises(OscError, match="expected one of"):
        osc.FrameEncoder(profile="vmc")
    with pytest.raises(OscError, match="expected one of"):
        osc.FrameEncoder(coords="yup")


def test_encoding_a_frame_costs_well_under_a_tenth_of_a_millisecond(frame_data):
    joints, codes, conf = frame_data
    for profile in osc.PROFILES:
        enc = osc.FrameEncoder(profile, "unity")
        best = np.inf
        for _ in range(5):  # best of 5 batches: robust to a busy machine
            t0 = time.perf_counter()
            for i in range(200):
                enc.encode(i, i / 60, joints, codes, conf)
            best = min(best, (time.perf_counter() - t0) / 200)
        assert best < 1e-4, f"{profile}: {best * 1e6:.1f} µs per frame"


# ---------------------------------------------------------------- output, events, status

def test_events_only_on_change(receiver, frame_data):
    joints, _, conf = frame_data
    bow_none, string_none = CLASSES["bow"].index("none"), CLASSES["string"].index("none")
    seq = [  # (bow, string) per frame
        (0, 0), (0, 0), (1, 0), (1, 1), (bow_none, string_none), (bow_none, string_none), (1, 3), (0, 3),
    ]
    out = OscOutput([receiver.dest])
    for k, (b, s) in enumerate(seq):
        out.send_frame(k, k / 60, joints, np.array([b, s, 0, 0]), conf)
    events = [(m.address.rsplit("/", 1)[1], m.params[0], m.params[2])
              for g in receiver.drain() for m in messages(g) if "/event/" in m.address]
    assert events == [("bow", 0, "up"), ("string", 0, "E"), ("bow", 2, "down"), ("string", 3, "A"),
                      ("bow", 6, "down"), ("string", 6, "G"), ("bow", 7, "up")]
    out.send_frame(8, 8 / 60, joints, np.array([0, 3, 0, 0]), conf)  # unchanged: no event
    assert not [g for g in receiver.drain() if b"/event/" in g]
    out.reset()  # a new stream: the first frame's state is an event again
    out.send_frame(0, 0.0, joints, np.array([0, 3, 0, 0]), conf)
    got = [OscMessage(g) for g in receiver.drain() if b"/event/" in g]
    assert [(m.address, m.params) for m in got] == [("/syncviolin/event/bow", [0, 0.0, "up"]),
                                                     ("/syncviolin/event/string", [0, 0.0, "G"])]
    out.close()


def test_events_follow_the_held_codes_when_given(receiver, frame_data):
    from realtime.events import HeldState

    joints, _, conf = frame_data
    hs = HeldState((2, 1, 1, 1))  # a new bow direction must hold 2 frames
    with OscOutput([receiver.dest]) as out:
        for k, b in enumerate([0, 1, 0, 0, 0, 1, 1]):  # up, a one-frame down, up, …, down from frame 5
            codes = np.array([b, 1, 0, 0])
            out.send_frame(k, k / 60, joints, codes, conf, held=hs.push(codes))
        events = [(m.address.rsplit("/", 1)[1], m.params[0], m.params[2])
                  for g in receiver.drain() for m in messages(g) if "/event/" in m.address]
    # nothing held at frame 0 (-1): no bow event yet; the string holds at once; up once it held (frame 3,
    # the blip at 1 never took over), down at 6; the frame codes (/playing) were sent as they came
    assert events == [("string", 0, "A"), ("bow", 3, "up"), ("bow", 6, "down")]


def test_a_frame_in_order_then_note_and_status(receiver, frame_data):
    joints, codes, conf = frame_data
    with OscOutput([receiver.dest], profile="frame", coords="unreal") as out:
        out.send_frame(10, 0.25, joints, codes, conf)
        out.send_note_onset(10, 0.25)
        out.send_status(59.75, 2.5, 7.25, 4, uptime_s=12.5, bad_blocks=3)
        grams = receiver.take(7)
        assert out.stats["datagrams"] == 7 and out.stats["send_errors"] == 0
        assert out.stats["max_datagram"] == 1160 and out.stats["bytes"] == sum(map(len, grams))
    assert [m.address for m in messages(grams[2])] == ["/syncviolin/violin", "/syncviolin/bow"]
    del grams[2]
    msgs = [OscMessage(g) for g in grams]
    assert [m.address for m in msgs] == ["/syncviolin/joints", "/syncviolin/playing",
                                         "/syncviolin/event/bow", "/syncviolin/event/string",
                                         "/syncviolin/event/note", "/syncviolin/status"]
    np.testing.assert_allclose(np.reshape(msgs[0].params[2:], (75, 3)), 100 * joints[:, [1, 0, 2]], rtol=1e-7)
    assert msgs[2].params == [10, 0.25, "down"] and msgs[3].params == [10, 0.25, "D"]
    assert msgs[4].params == [10, 0.25]
    assert msgs[5].params == [59.75, 2.5, 7.25, 4, 12.5, "running", 3, 0, 0, f"{receiver.dest}=0"]
    assert type_tags(grams[5]) == [",fffifsiiis"]


def test_several_destinations_get_the_same_datagrams(frame_data):
    joints, codes, conf = frame_data
    a, b = Receiver(), Receiver()
    try:
        with OscOutput([a.dest, b.dest], profile="joints") as out:
            out.send_frame(3, 0.05, joints, codes, conf)
        ga, gb = a.drain(), b.drain()
        assert ga == gb and len(ga) == 4 + 2  # 4 bundles, bow and string events
        assert out.stats["datagrams"] == 12
    finally:
        a.close()
        b.close()


def test_python_osc_server_dispatches_every_kind(frame_data):
    joints, codes, conf = frame_data
    got: list[tuple[str, list]] = []
    disp = osc_dispatcher.Dispatcher()
    disp.set_default_handler(lambda address, *args: got.append((address, list(args))))
    server = osc_server.BlockingOSCUDPServer(("127.0.0.1", 0), disp)
    server.timeout = 2.0
    port = server.server_address[1]
    try:
        with OscOutput([Destination.parse(f"127.0.0.1:{port}")], profile="joints", coords="unity") as out:
            out.send_frame(42, 0.7, joints, codes, conf, pitch=(659.25, 0.9375))
            out.send_note_onset(42, 0.7)
            out.send_status(60.0, 1.0, 2.0, 0)
        for _ in range(4 + 1 + 2 + 2):
            server.handle_request()
    finally:
        server.server_close()
    addrs = [a for a, _ in got]
    assert addrs[:75] == [f"/syncviolin/joint/{n}" for n in NAMES]
    assert addrs[75:] == ["/syncviolin/playing", "/syncviolin/pitch", "/syncviolin/event/bow",
                          "/syncviolin/event/string", "/syncviolin/event/note", "/syncviolin/status"]
    np.testing.assert_allclose([v for _, v in got[:75]], joints[:, [0, 2, 1]], rtol=1e-7)
    assert got[75][1][:6] == [42, pytest.approx(0.7), 1, 2, 3, 4]
    pitch = got[76][1]  # i f f f: frame, time, f0 Hz, confidence
    assert pitch == [42, pytest.approx(0.7), 659.25, 0.9375]
    assert [type(v) for v in pitch] == [int, float, float, float]


# ---------------------------------------------------------------- destinations and errors

@pytest.mark.parametrize("spec, host, port", [
    ("127.0.0.1:9000", "127.0.0.1", 9000), (" localhost:57120 ", "localhost", 57120),
    ("[::1]:9000", "::1", 9000), ("10.0.0.255:1", "10.0.0.255", 1), ("127.0.0.1:65535", "127.0.0.1", 65535),
])
def test_destination_parse(spec, host, port):
    d = Destination.parse(spec)
    assert (d.host, d.port) == (host, port) and d.sockaddr[1] == port
    assert d.family in (socket.AF_INET, socket.AF_INET6)
    assert Destination.parse(str(d)) == d


@pytest.mark.parametrize("spec, match", [
    ("127.0.0.1", "expected an OSC destination HOST:PORT"), (":9000", "HOST:PORT"), ("host:", "HOST:PORT"),
    ("127.0.0.1:abc", "integer 1..65535"), ("127.0.0.1:0", "in 1..65535"), ("127.0.0.1:70000", "in 1..65535"),
    ("127.0.0.1:-5", "in 1..65535"), ("::1:9000", "IPv6 host in brackets"),
    ("no-such-host.invalid:9000", "could not resolve"),
])
def test_destination_errors_say_what_was_expected(spec, match):
    with pytest.raises(OscError, match=match):
        Destination.parse(spec)


def test_nobody_listening_never_raises(frame_data):
    joints, codes, conf = frame_data
    dest = Destination.parse(f"127.0.0.1:{free_udp_port()}")  # bound and released: nobody listens
    with OscOutput([dest], profile="frame") as out:
        for k in range(300):
            out.send_frame(k, k / 60, joints, codes, conf)
            if k % 60 == 0:
                out.send_status(60.0, 1.0, 2.0, 0)
        st = out.stats
    # UDP may drop silently or report ICMP port unreachable as ECONNREFUSED: either way counted
    assert st["datagrams"] + st["send_errors"] == 300 * 3 + 2 + 5


class FailingSocket:
    """A socket whose sends fail like a network without receivers, a full buffer, no route."""

    failures = [ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused"),
                BlockingIOError(errno.EAGAIN, "Resource temporarily unavailable"),
                OSError(errno.ENETUNREACH, "Network is unreachable")]

    def __init__(self, *args) -> None:
        self.n = 0

    def setblocking(self, flag: bool) -> None:
        assert flag is False

    def setsockopt(self, *args) -> None:
        pass

    def connect(self, addr) -> None:
        raise OSError(errno.ENETUNREACH, "Network is unreachable")

    def sendto(self, data: bytes, addr) -> int:
        self.n += 1
        if self.n % 4:
            raise self.failures[self.n % 3]
        return len(data)

    def close(self) -> None:
        pass


def test_send_errors_are_counted_not_raised(monkeypatch, frame_data):
    joints, codes, conf = frame_data
    monkeypatch.setattr(osc.destinations.socket, "socket", FailingSocket)
    out = OscOutput([Destination.parse("127.0.0.1:9000")])
    for k in range(10):
        out.send_frame(k, k / 60, joints, codes, conf)
    st = out.stats
    assert st["send_errors"] + st["datagrams"] == 10 * 3 + 2 and st["send_errors"] > st["datagrams"] > 0
    assert st["last_error"].startswith("127.0.0.1:9000: E")


def test_sending_after_close_is_counted(receiver, frame_data):
    out = OscOutput([receiver.dest])
    out.close()
    out.send_status(60.0, 1.0, 2.0, 0)
    assert out.stats["send_errors"] == 1 and out.stats["datagrams"] == 0


def test_no_destinations_sends_nothing(frame_data):
    out = OscOutput([])
    out.send_frame(0, 0.0, *frame_data)
    assert out.stats["datagrams"] == 0 and out.stats["max_datagram"] == 1160
    out.close()


# ---------------------------------------------------------------- real receivers written by others

class LineReader:
    """Collects a subprocess's output lines in a background thread."""

    def __init__(self, stream) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self.thread.start()

    def _run(self, stream) -> None:
        for raw in iter(stream.readline, b""):
            self.lines.put(raw.decode("utf-8", "replace").rstrip("\n"))

    def until(self, pred, timeout: float = 5.0, poke=None) -> list[str]:
        """Lines up to and including the first that satisfies ``pred``; calls ``poke`` while waiting."""
        seen, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            if poke is not None:
                poke()
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            seen.append(line)
            if pred(line):
                return seen
        raise AssertionError(f"receiver did not print the expected line in {timeout} s; got {seen[-20:]}")


stop = stop_process


def needs(tool: str, package: str):
    return pytest.mark.skipif(shutil.which(tool) is None,
                              reason=f"{tool} is not installed (Debian package {package})")


@pytest.mark.integration
@needs("oscdump", "liblo-tools")
def test_liblo_oscdump_reads_every_kind(frame_data):
    joints, codes, conf = frame_data
    port = free_udp_port()
    proc = subprocess.Popen(["oscdump", "-L", str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        reader = LineReader(proc.stdout)
        out = OscOutput([Destination.parse(f"127.0.0.1:{port}")], profile="frame", coords="unity")
        # oscdump prints nothing when ready: poke with status until one arrives
        reader.until(lambda s: "/syncviolin/status" in s, poke=lambda: out.send_status(1.0, 0.0, 0.0, 0))
        out.send_frame(77, 1.25, joints, codes, conf, pitch=(440.0, 0.875))
        out.send_note_onset(77, 1.25)
        out.send_status(59.5, 1.5, 3.25, 2, uptime_s=61.0, bad_blocks=1)
        out2 = OscOutput([Destination.parse(f"127.0.0.1:{port}")], profile="joints")
        out2.send_frame(78, 1.5, joints, codes, conf, pitch=(0.0, 0.125))
        lines = reader.until(lambda s: "fffifsiiis 59.5" in s)
        lines += reader.until(lambda s: "/syncviolin/pitch" in s and " 78 " in s)
        out.close()
        out2.close()
    finally:
        stop(proc)
    rows = {}
    for line in lines:
        parts = line.split()  # time tag, address, type tags, values
        rows.setdefault(parts[1], []).append((parts[2], parts[3:]))
    (tags, vals), = rows["/syncviolin/joints"]
    assert tags == "if" + "f" * 225 and vals[0] == "77" and float(vals[1]) == 1.25
    np.testing.assert_allclose(np.array(vals[2:], float).reshape(75, 3), joints[:, [0, 2, 1]], atol=1e-6)
    assert rows["/syncviolin/playing"][0] == ("ifiiiiffff", ["77", "1.250000", "1", "2", "3", "4",
                                                             "0.500000", "0.250000", "0.750000", "1.000000"])
    assert rows["/syncviolin/pitch"] == [("ifff", ["77", "1.250000", "440.000000", "0.875000"]),
                                         ("ifff", ["78", "1.500000", "0.000000", "0.125000"])]  # unvoiced
    assert rows["/syncviolin/event/bow"][0] == ("ifs", ["77", "1.250000", '"down"'])
    assert rows["/syncviolin/event/string"][0] == ("ifs", ["77", "1.250000", '"D"'])
    assert rows["/syncviolin/event/note"] == [("if", ["77", "1.250000"])]
    tags, vals = rows["/syncviolin/status"][-1]  # OSC errors: the pokes refused before oscdump listened
    assert tags == "fffifsiiis" and vals[:7] == ["59.500000", "1.500000", "3.250000", "2", "61.000000",
                                                 '"running"', "1"]
    assert re.fullmatch(rf'"127\.0\.0\.1:{port}={vals[7]}(!ECONNREFUSED:\d+)?"', vals[9]), vals
    assert vals[8] == ("1" if "!" in vals[9] else "0")
    for k, name in enumerate(NAMES):  # the joints profile's bundles, unpacked by liblo
        (tags, vals), = rows[f"/syncviolin/joint/{name}"]
        assert tags == "fff"
        np.testing.assert_allclose(np.array(vals, float), joints[k], atol=1e-6)
    assert rows["/syncviolin/playing"][1][1][:2] == ["78", "1.500000"]


def run_pd(args: list[str], port: int, frame_data, cwd: Path | None = None,
           keep: tuple[str, ...] = ("syncviolin: ",)) -> list[str]:
    """Start pd headless with ``args``, send a frame and events to ``port``, return its console lines that
    start with one of ``keep`` (the patch's log: ``syncviolin: ``)."""
    joints, codes, conf = frame_data
    proc = subprocess.Popen(["pd", "-nogui", "-noaudio", "-nomidi", "-stderr", *args], cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        reader = LineReader(proc.stderr)
        out = OscOutput([Destination.parse(f"127.0.0.1:{port}")], profile="frame")
        first = reader.until(lambda s: s.startswith("syncviolin: status"), timeout=8.0,
                     poke=lambda: out.send_status(1.0, 0.0, 0.0, 0))
        out.send_frame(321, 5.5, joints, codes, conf, pitch=(440.0, 0.875))
        out.send_frame(322, 5.5 + 1 / 64, joints, np.array([0, 3, 0, 12]), conf, pitch=(0.0, 0.125))
        out.send_note_onset(322, 5.5 + 1 / 64)
        out.send_status(59.5, 1.25, 3.5, 2, uptime_s=30.5, bad_blocks=1)
        lines = first + reader.until(lambda s: s.startswith("syncviolin: status fps 59.5"))
        out.close()
    finally:
        stop(proc)
    assert not [s for s in lines if s.startswith("error")], lines  # the patch loads and runs cleanly
    return [s for s in lines if s.startswith(keep)]


PD_EXPECTED = [
    "syncviolin: joints frame 321 time 5.5",
    "syncviolin: playing frame 321 time 5.5 bow 1 string 2 finger 3 position 4 confidence 0.5 0.25 0.75 1",
    "syncviolin: pitch frame 321 time 5.5 f0 440 confidence 0.875",
    "syncviolin: event bow 321 5.5 down",
    "syncviolin: event string 321 5.5 D",
    "syncviolin: joints frame 322 time 5.51562",
    "syncviolin: playing frame 322 time 5.51562 bow 0 string 3 finger 0 position 12 "
    "confidence 0.5 0.25 0.75 1",
    "syncviolin: pitch frame 322 time 5.51562 f0 0 confidence 0.125",
    "syncviolin: event bow 322 5.51562 up",
    "syncviolin: event string 322 5.51562 G",
    "syncviolin: event note 322 5.51562",
    "syncviolin: status fps 59.5 p50_ms 1.25 p99_ms 3.5 dropped 2 uptime 30.5 input running bad_blocks 1 "
    "osc_errors N failing N destinations 127.0.0.1:PORT=N",
]


def assert_pd_log(log: list[str], port: int) -> None:
    """The patch logged :func:`run_pd`'s messages sent to ``port``: PD_EXPECTED, where the status's OSC
    errors are those of the pokes sent before Pd listened (refused: ECONNREFUSED, or none)."""
    got = log[-len(PD_EXPECTED):]
    assert got[:-1] == PD_EXPECTED[:-1]
    m = re.fullmatch(r"(.* bad_blocks 1) osc_errors (\d+) failing ([01]) "
                     r"destinations 127\.0\.0\.1:(\d+)=(\d+)(!ECONNREFUSED:\d+)?", got[-1])
    assert m and m[1] == PD_EXPECTED[-1].split(" osc_errors")[0] and m[4] == str(port), got[-1]
    assert m[2] == m[5] and (m[3] == "1") == (m[6] is not None), got[-1]


@pytest.mark.integration
@needs("pd", "puredata-core")
def test_pure_data_receiver_patch_as_an_abstraction_with_the_port_argument(tmp_path, frame_data):
    port = free_udp_port()
    main = tmp_path / "main.pd"  # the patch used as an abstraction, port as its argument; the pitch's send
    main.write_text(f"#N canvas 0 50 400 300 12;\n#X obj 20 20 syncviolin_receive {port};\n"
                    "#X obj 20 60 r syncviolin-pitch;\n#X obj 20 90 print pitch-sent;\n#X connect 1 0 2 0;\n")
    lines = run_pd(["-path", str(PD_PATCH.parent), "-open", str(main)], port, frame_data,
                   keep=("syncviolin: ", "pitch-sent: "))
    log = [s for s in lines if s.startswith("syncviolin: ")]
    assert_pd_log(log, port)
    sent = [s for s in lines if s.startswith("pitch-sent: ")]  # [r syncviolin-pitch]: f0, confidence
    assert sent == ["pitch-sent: 440 0.875", "pitch-sent: 0 0.125"]


@pytest.mark.integration
@needs("pd", "puredata-core")
def test_pure_data_receiver_patch_opened_with_the_port_sent(frame_data):
    port = free_udp_port()
    lines = run_pd(["-open", str(PD_PATCH), "-send", f"syncviolin-port {port}"], port, frame_data)
    assert_pd_log(lines, port)
