"""Audio sources, resampling and the block ring: synthetic files made here, no audio hardware needed."""

from __future__ import annotations

import importlib.abc
import re
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import soxr

from models.features import SAMPLE_RATE
from realtime.errors import EngineError
from realtime.ring import BlockRing
from realtime.sources import (
    Chunk,
    FileSource,
    LiveSource,
    Resampler,
    SourceError,
    decode_file,
    list_devices,
    to_mono,
)

REPO = Path(__file__).resolve().parents[1]


def sine(f: float, sr: int, seconds: float, amp: float = 0.5) -> np.ndarray:
    """(n,) float32 sine wave."""
    t = np.arange(int(round(sr * seconds))) / sr
    return (amp * np.sin(2 * np.pi * f * t)).astype(np.float32)


def tone(y: np.ndarray, sr: float) -> tuple[float, float]:
    """(frequency Hz, amplitude) of the strongest sinusoid in the middle half of ``y``."""
    n = len(y)
    mid = y[n // 4 : 3 * n // 4].astype(np.float64)
    spec = np.fft.rfft(mid * np.hanning(len(mid)))
    k = int(np.argmax(np.abs(spec[1:]))) + 1
    a, b, c = np.log(np.abs(spec[k - 1 : k + 2]) + 1e-20)
    f = (k + 0.5 * (a - c) / (a - 2 * b + c)) * sr / len(mid)
    t = np.arange(len(mid)) / sr
    basis = np.stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)], 1)
    coef = np.linalg.lstsq(basis, mid, rcond=None)[0]
    return float(f), float(np.hypot(*coef))


def collect(source: FileSource) -> tuple[np.ndarray, list[Chunk]]:
    chunks = list(source.chunks())
    return np.concatenate([c.samples for c in chunks]), chunks


def ramp(first: int, stop: int) -> np.ndarray:
    """Samples first..stop-1 of the ramp in :func:`ramp24`: sample i is 0.9 i / 24000."""
    return (0.9 * np.arange(first, stop) / SAMPLE_RATE).astype(np.float32)


@pytest.fixture
def ramp24(tmp_path: Path) -> Path:
    """1 s mono float wav at the model rate holding :func:`ramp` (exact values: the rate passes through)."""
    p = tmp_path / "ramp24.wav"
    sf.write(p, ramp(0, SAMPLE_RATE), SAMPLE_RATE, subtype="FLOAT")
    return p


# ---- decoding ------------------------------------------------------------------------------------------


def _write(path: Path, x: np.ndarray, sr: int, fmt: str, subtype: str) -> Path:
    if not sf.check_format(fmt, subtype):
        pytest.skip(f"libsndfile {sf.__libsndfile_version__} cannot write {fmt}/{subtype}")
    sf.write(path, x, sr, format=fmt, subtype=subtype)
    return path


@pytest.mark.parametrize(
    "name, sr, channels, fmt, subtype, lossy",
    [
        ("a.wav", 44100, 2, "WAV", "PCM_16", False),
        ("a.flac", 48000, 1, "FLAC", "PCM_24", False),
        ("a.ogg", 44100, 2, "OGG", "VORBIS", True),
        ("a.opus", 48000, 1, "OGG", "OPUS", True),
        ("a.mp3", 44100, 1, "MP3", "MPEG_LAYER_III", True),
    ],
)
def test_decode_formats(tmp_path, name, sr, channels, fmt, subtype, lossy):
    x = np.stack([sine(440.0 * (k + 1), sr, 1.0, 0.4) for k in range(channels)], 1)
    p = _write(tmp_path / name, x, sr, fmt, subtype)
    data, rate = decode_file(p)
    assert rate == sr and data.dtype == np.float32 and data.shape[1] == channels
    assert abs(data.shape[0] - x.shape[0]) <= (2500 if lossy else 0)  # codec padding
    for k in range(channels):
        f, a = tone(data[:, k], sr)
        assert f == pytest.approx(440.0 * (k + 1), abs=1.0)
        assert a == pytest.approx(0.4, abs=0.03 if lossy else 1e-3)
    if not lossy:
        np.testing.assert_allclose(data, x, atol=1e-4)


@pytest.mark.parametrize(
    "name, fmt, subtype",
    [("b.mp3", "MP3", "MPEG_LAYER_III"), ("b.ogg", "OGG", "VORBIS"), ("b.flac", "FLAC", "PCM_16")],
)
def test_file_source_reads_compressed_files_piecewise(tmp_path, name, fmt, subtype):
    """Streaming a compressed file in small blocks gives what one whole read gives, from any start."""
    x = sine(440.0, 48000, 2.0, 0.4)
    p = _write(tmp_path / name, x, 48000, fmt, subtype)
    whole, _ = decode_file(p)
    part, _ = decode_file(p, start=0.5, duration=0.5)
    np.testing.assert_allclose(part[:, 0], whole[24000:48000, 0], atol=1e-6)
    with FileSource(p, paced=False, block=256, low_latency=False) as src:
        y, _ = collect(src)
    ref = soxr.resample(whole[:, 0], 48000, SAMPLE_RATE, quality="HQ")
    np.testing.assert_allclose(y, ref, atol=1e-5)


def test_decode_segment(ramp24):
    data, sr = decode_file(ramp24, start=0.25, duration=0.5)
    assert sr == SAMPLE_RATE and data.shape == (12000, 1)
    assert data[0, 0] == pytest.approx(0.9 * 6000 / SAMPLE_RATE)
    data, _ = decode_file(ramp24, start=0.75, duration=10.0)  # a duration past the end stops at the end
    assert data.shape == (6000, 1)


def test_bad_files(tmp_path, ramp24):
    text = tmp_path / "notes.txt"
    text.write_text("this is not audio\n" * 50)
    good = tmp_path / "good.wav"
    sf.write(good, sine(440, 24000, 1.0), 24000)
    truncated = tmp_path / "truncated.wav"
    truncated.write_bytes(good.read_bytes()[:30])
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    no_frames = tmp_path / "no_frames.wav"
    sf.write(no_frames, np.zeros((0, 1), np.float32), 24000)
    cases = {
        text: "could not read",
        truncated: "could not read",
        empty: "empty (0 bytes)",
        no_frames: "no audio samples",
        tmp_path: "is a directory",
        tmp_path / "missing.wav": "not found",
    }
    for path, words in cases.items():
        for opener in (decode_file, lambda p: FileSource(p, paced=False)):
            with pytest.raises(SourceError, match=re.escape(words)) as info:
                opener(path)
            assert str(path) in str(info.value) and isinstance(info.value, EngineError)
    many = tmp_path / "many.wav"
    sf.write(many, np.zeros((10, 65), np.float32), 24000)
    with pytest.raises(SourceError, match="has 65 channels; expected 1 to 64"):
        decode_file(many)
    with pytest.raises(SourceError, match="beyond the end"):
        decode_file(ramp24, start=1.5)
    with pytest.raises(SourceError, match="duration > 0"):
        decode_file(ramp24, duration=0.0)
    with pytest.raises(SourceError, match="start >= 0"):
        decode_file(ramp24, start=-1.0)
    with pytest.raises(SourceError, match="channel 1 does not exist"):
        FileSource(ramp24, channel=1)
    with pytest.raises(SourceError, match="needs paced"):
        FileSource(ramp24, paced=False, monitor=True)
    with pytest.raises(SourceError, match="realtime factor"):
        FileSource(ramp24, realtime_factor=0.0)


# ---- conversions and resampling -----------------------------------------------------------------------


def test_to_mono():
    block = np.array([[1.0, 3.0], [2.0, -2.0]], np.float32)
    np.testing.assert_array_equal(to_mono(block), [2.0, 0.0])
    np.testing.assert_array_equal(to_mono(block, 1), [3.0, -2.0])
    assert to_mono(block, 0).flags.c_contiguous and to_mono(block).dtype == np.float32
    with pytest.raises(ValueError, match="out of range"):
        to_mono(block, 2)


@pytest.mark.parametrize("low_latency", [True, False])
@pytest.mark.parametrize("sr", [44100, 48000, 16000])
def test_resampler_keeps_frequency_and_amplitude(sr, low_latency):
    x = sine(1000.0, sr, 1.0, 0.5)
    r = Resampler(sr, low_latency=low_latency)
    y = np.concatenate([r(x[i : i + 256]) for i in range(0, len(x), 256)] + [r(x[:0], last=True)])
    assert y.dtype == np.float32 and abs(len(y) - SAMPLE_RATE) <= 1
    f, a = tone(y, SAMPLE_RATE)
    assert f == pytest.approx(1000.0, abs=0.05)
    assert a == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize("low_latency", [True, False])
def test_resampler_streaming_equals_one_shot(low_latency):
    rng = np.random.default_rng(1)
    x = (0.3 * rng.standard_normal(44100)).astype(np.float32)

    def run(sizes: list[int]) -> np.ndarray:
        r = Resampler(44100, low_latency=low_latency)
        out, i = [], 0
        for s in sizes:
            out.append(r(x[i : i + s]))
            i += s
        out.append(r(x[i:], last=True))
        return np.concatenate(out)

    sizes = list(rng.integers(0, 700, size=400))
    sizes = [int(s) for s in np.array(sizes)[np.cumsum(sizes) < len(x)]]
    streamed, whole = run(sizes), run([len(x)])
    assert len(streamed) == len(whole) == 24000
    np.testing.assert_allclose(streamed, whole, atol=1e-6)
    if not low_latency:  # the fixed-rate engine is the offline path, sample for sample
        np.testing.assert_allclose(streamed, soxr.resample(x, 44100, SAMPLE_RATE, quality="HQ"), atol=1e-6)


def test_resampler_delay():
    """The low-latency engine holds back a constant few ms; the fixed-rate one holds tens of ms at times."""
    for low_latency, bound_ms in ((True, 6.0), (False, 40.0)):
        r = Resampler(48000, low_latency=low_latency)
        lags = []
        for _ in range(400):
            r(np.zeros(256, np.float32))
            lags.append(r.lag_samples / SAMPLE_RATE * 1000)
        assert max(lags[100:]) < bound_ms
        if not low_latency:
            assert max(lags[100:]) > 20.0
    r = Resampler(SAMPLE_RATE)
    x = np.arange(5, dtype=np.float32)
    assert r.passthrough and r(x) is not None and np.array_equal(r(x), x) and r.lag_samples == 0


# ---- file replay ---------------------------------------------------------------------------------------


def test_start_duration_exact(ramp24):
    with FileSource(ramp24, paced=False, block=100, start=0.25, duration=0.5) as src:
        y, chunks = collect(src)
    assert len(y) == 12000
    np.testing.assert_array_equal(y, ramp(6000, 18000))
    media = np.array([c.media_time for c in chunks])
    np.testing.assert_allclose(media, 0.25 + 100 * np.arange(1, 121) / SAMPLE_RATE, atol=1e-12)
    assert all(c.overflow == 0 for c in chunks)


def test_loop_counts_media_time(ramp24):
    src = FileSource(ramp24, paced=False, block=700, loop=True, start=0.5, duration=0.25)
    got, media = [], []
    for c in src.chunks():
        got.append(c.samples)
        media.append(c.media_time)
        if sum(len(g) for g in got) >= 3 * 6000 + 1:
            break
    src.close()
    y = np.concatenate(got)
    np.testing.assert_array_equal(y[: 3 * 6000], np.tile(ramp(12000, 18000), 3))
    assert media[-1] == pytest.approx(0.5 + len(y) / SAMPLE_RATE, abs=1e-12)
    assert np.all(np.diff(media) > 0)


def test_sample_count_after_resampling(tmp_path):
    p = tmp_path / "s48.wav"
    sf.write(p, sine(440, 48000, 1.0), 48000, subtype="FLOAT")
    with FileSource(p, paced=False, start=0.1, duration=0.5) as src:
        y, chunks = collect(src)
    assert abs(len(y) - 12000) <= 1
    assert chunks[-1].media_time == pytest.approx(0.6, abs=1e-12)


def test_unpaced_chunks_are_blocks_after_resampling(tmp_path):
    """Unpaced replay decodes and resamples many blocks at once but hands them over block by block, as
    live input does: each chunk is one block's share at the model rate, with its own media time."""
    p = tmp_path / "s48.wav"
    sf.write(p, sine(440, 48000, 1.0), 48000, subtype="FLOAT")
    with FileSource(p, paced=False, block=256) as src:
        y, chunks = collect(src)
    sizes = np.array([len(c.samples) for c in chunks])
    assert len(chunks) > 100 and sizes.max() == 128 and np.mean(sizes == 128) > 0.9  # a few shorter pieces
    media = np.array([c.media_time for c in chunks])
    np.testing.assert_allclose(np.diff(media), sizes[1:] / SAMPLE_RATE, atol=1e-9)
    assert media[-1] == pytest.approx(1.0, abs=1e-12)
    with FileSource(p, paced=False, low_latency=True) as one:  # the same samples as one block at a time
        from realtime.sources import Resampler
        r = Resampler(48000)
        whole = np.concatenate([r(sine(440, 48000, 1.0)), r(np.zeros(0, np.float32), last=True)])
        np.testing.assert_allclose(collect(one)[0], whole, atol=1e-6)


def test_channel_selection(tmp_path):
    p = tmp_path / "st.wav"
    left, right = sine(1000, SAMPLE_RATE, 0.5, 0.5), sine(300, SAMPLE_RATE, 0.5, 0.25)
    sf.write(p, np.stack([left, right], 1), SAMPLE_RATE, subtype="FLOAT")
    for channel, want in ((0, left), (1, right), (None, (left + right) / 2)):
        with FileSource(p, paced=False, channel=channel) as src:
            y, _ = collect(src)
        np.testing.assert_allclose(y, want, atol=1e-7)


def test_nan_inf_and_clipping_counted(tmp_path):
    x = sine(440, 48000, 0.5, 0.5)
    x[100:103] = [np.nan, np.inf, -np.inf]
    x[200:203] = [1.5, -2.0, 1.0]
    x[1000:1512] = np.nan  # two whole blocks of NaN
    p = tmp_path / "bad_values.wav"
    sf.write(p, x, 48000, subtype="FLOAT")
    with FileSource(p, paced=False, block=256) as src:
        y, _ = collect(src)
        assert src.sanitized_samples == 3 + 512
        assert src.clipped_samples == 3
    assert np.isfinite(y).all() and abs(len(y) - 12000) <= 1
    assert np.abs(y).max() < 1.2  # the filter may overshoot a clipped edge, never by much


def test_paced_replay_timing(ramp24, tmp_path):
    """2 s paced replay takes 2 s; no chunk is handed over before it is due; a slow start does not drift."""
    p = tmp_path / "two.wav"
    sf.write(p, sine(440, 44100, 2.0), 44100)
    src = FileSource(p, block=256)
    t0 = time.perf_counter()
    chunks = []
    for c in src.chunks():
        chunks.append(c)
        if len(chunks) == 1:
            time.sleep(0.2)  # a late consumer: the replay keeps its schedule, the ring holds the audio
    elapsed = time.perf_counter() - t0
    src.close()
    assert elapsed == pytest.approx(2.0, rel=0.05)
    assert src.t_start is not None and src.ring_overflows == 0
    late = [c.t_handover - (src.t_start + c.media_time) for c in chunks]
    assert min(late) >= 0.0
    # handed over on time, give or take scheduling; media_time trails the source by the 44.1 kHz
    # resampler's 5.5 ms delay
    assert np.median(late) < 0.005 + 0.0056
    assert chunks[-1].media_time == pytest.approx(2.0, abs=1e-9)
    assert abs(sum(len(c.samples) for c in chunks) - 48000) <= 1


def test_paced_realtime_factor_and_drop(ramp24):
    """realtime_factor scales the pace; drop_pending skips the backlog and media time jumps with it."""
    src = FileSource(ramp24, block=240, realtime_factor=2.0)
    t0 = time.perf_counter()
    it = src.chunks()
    first = next(it)
    time.sleep(0.2)  # 0.4 s of media piles up
    dropped = src.drop_pending()
    after = next(it)
    rest = list(it)
    elapsed = time.perf_counter() - t0
    src.close()
    assert elapsed == pytest.approx(0.5, abs=0.05)
    assert dropped == src.dropped_samples and 0.3 * SAMPLE_RATE < dropped < 0.5 * SAMPLE_RATE
    assert after.media_time - first.media_time > 0.3
    assert rest[-1].media_time == pytest.approx(1.0)


def test_paced_close_from_another_thread(ramp24):
    src = FileSource(ramp24, loop=True)
    threading.Timer(0.3, src.close).start()
    t0 = time.perf_counter()
    n = sum(1 for _ in src.chunks())
    assert n > 0 and time.perf_counter() - t0 < 1.0


def test_unpaced_is_fast(tmp_path):
    p = tmp_path / "long.flac"
    sf.write(p, np.stack([sine(440, 48000, 20.0), sine(660, 48000, 20.0)], 1), 48000)
    t0 = time.perf_counter()
    with FileSource(p, paced=False, block=256) as src:
        n = sum(len(c.samples) for c in src.chunks())
    assert abs(n - 20 * SAMPLE_RATE) <= 1
    assert time.perf_counter() - t0 < 2.0  # 20 s of audio, typically ~0.2 s


# ---- live input without hardware -----------------------------------------------------------------------


def test_live_source_errors_without_device():
    with pytest.raises(SourceError, match="no audio device 9999"):
        LiveSource(device=9999)
    with pytest.raises(SourceError, match="syncviolin devices"):
        LiveSource(device="no such device name")
    assert isinstance(list_devices(), str)


class _Flags:
    def __init__(self, overflow: bool) -> None:
        self.input_overflow = overflow

    def __bool__(self) -> bool:
        return self.input_overflow


class FakeSoundDevice(types.ModuleType):
    """Stands in for sounddevice: device 0 has 2 inputs at 44.1 kHz, device 1 only outputs.

    The input stream calls its callback from a thread every block for ``blocks`` blocks (every third
    one flagged as an input overflow), then ``ending``: "stop" (the stream goes inactive) or "stall"
    (it stays active, and no callback comes).
    """

    class PortAudioError(Exception):
        pass

    def __init__(self, blocks: int = 40, ending: str = "stall") -> None:
        super().__init__("sounddevice")
        self.blocks, self.ending = blocks, ending
        self.default = types.SimpleNamespace(device=[0, 1])
        self.devices = [
            {"index": 0, "name": "Fake In", "hostapi": 0, "max_input_channels": 2,
             "max_output_channels": 0, "default_samplerate": 44100.0},
            {"index": 1, "name": "Fake Out", "hostapi": 0, "max_input_channels": 0,
             "max_output_channels": 2, "default_samplerate": 48000.0},
        ]
        self.handover_times: list[float] = []
        fake = self

        class InputStream:
            def __init__(self, *, callback, channels, samplerate, blocksize, **kwargs) -> None:
                self.callback, self.channels, self.samplerate = callback, channels, samplerate
                self.blocksize = blocksize or 441
                self.active = False

            def start(self) -> None:
                self.active = True
                threading.Thread(target=self._run, daemon=True).start()

            def _run(self) -> None:
                t = np.arange(self.blocksize * fake.blocks) / self.samplerate
                x = np.stack([0.5 * np.sin(2 * np.pi * 1000 * t)] * self.channels, 1).astype(np.float32)
                for k in range(fake.blocks):
                    time.sleep(self.blocksize / self.samplerate)
                    fake.handover_times.append(time.perf_counter())
                    block = x[k * self.blocksize : (k + 1) * self.blocksize]
                    self.callback(block, self.blocksize, None, _Flags(k % 3 == 2))
                if fake.ending == "stop":
                    self.active = False

            def close(self, ignore_errors: bool = True) -> None:
                self.active = False

        self.InputStream = InputStream

    def query_devices(self, device=None, kind=None):
        if device is None and kind is None:
            return self.devices
        if device is None:
            device = self.default.device[0 if kind == "input" else 1]
        if isinstance(device, str):
            matches = [d for d in self.devices if device.lower() in d["name"].lower()]
            if not matches:
                raise ValueError(f"No {kind} device matching {device!r}")
            return matches[0]
        if not 0 <= device < len(self.devices):
            raise self.PortAudioError(f"Error querying device {device}")
        return self.devices[device]

    def query_hostapis(self, index=None):
        api = {"name": "Fake API", "devices": [0, 1]}
        return [api] if index is None else api

    def check_input_settings(self, device, channels, dtype, samplerate):
        if samplerate not in (44100.0, 48000.0):
            raise self.PortAudioError("Error opening InputStream: Invalid sample rate [PaErrorCode -9997]")


def test_live_source_through_a_fake_device(monkeypatch):
    """Callback → ring → chunks: resampled, handed over at the callback's time, overflows reported."""
    fake = FakeSoundDevice(blocks=40, ending="stall")
    monkeypatch.setitem(sys.modules, "sounddevice", fake)
    src = LiveSource(channel=1, stall_seconds=0.3)
    assert (src.device_index, src.samplerate, src.channels) == (0, 44100.0, 2)
    t0 = time.perf_counter()
    chunks = list(src.chunks())
    src.close()
    assert src.error is not None and "no audio from device 0 'Fake In'" in src.error
    assert time.perf_counter() - t0 < 0.4 * 40 * 441 / 44100 + 1.0
    lag = np.array([c.t_handover for c in chunks]) - np.array(fake.handover_times)
    assert len(lag) == 40 and np.all(lag >= 0) and np.all(lag < 0.005)  # stamped in the callback
    # media time is that of the newest resampled sample: the output so far, the resampler's delay taken off
    out_s = np.cumsum([len(c.samples) for c in chunks]) / SAMPLE_RATE
    np.testing.assert_allclose([c.media_time for c in chunks], out_s, atol=1e-9)
    assert np.all(441 * np.arange(1, 41) / 44100 - out_s < 0.006)
    assert sum(c.device_overflow for c in chunks) == src.device_overflows == 13
    y = np.concatenate([c.samples for c in chunks])
    assert abs(len(y) - 40 * 240) < 150  # the resampler's constant lag
    f, a = tone(y[500:], SAMPLE_RATE)
    assert f == pytest.approx(1000, abs=1) and a == pytest.approx(0.5, abs=0.01)


def test_live_source_stream_that_stops(monkeypatch):
    monkeypatch.setitem(sys.modules, "sounddevice", FakeSoundDevice(blocks=5, ending="stop"))
    src = LiveSource("fake in")
    n = sum(1 for _ in src.chunks())
    assert n == 5 and src.error is not None and "stopped" in src.error


def test_live_source_start_errors(monkeypatch):
    monkeypatch.setitem(sys.modules, "sounddevice", FakeSoundDevice())
    cases = {
        "no audio device 7": {"device": 7},
        "has no input channels": {"device": 1},
        "channel 2 does not exist": {"channel": 2},
        "does not accept 22050 Hz": {"samplerate": 22050},
        "blocksize >= 0": {"blocksize": -1},
    }
    for words, kwargs in cases.items():
        with pytest.raises(SourceError, match=re.escape(words)) as info:
            LiveSource(**kwargs)
        if words != "blocksize >= 0":
            assert "syncviolin devices" in str(info.value)
    table = list_devices()
    assert "Fake In" in table and "Fake API" in table and "default input" in table


class _NoPortAudio(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "sounddevice":
            raise OSError("PortAudio library not found")
        return None


def test_missing_portaudio_is_explained(monkeypatch):
    monkeypatch.delitem(sys.modules, "sounddevice", raising=False)
    monkeypatch.setattr(sys, "meta_path", [_NoPortAudio(), *sys.meta_path])
    for call in (LiveSource, list_devices):
        with pytest.raises(SourceError, match="libportaudio2"):
            call()


# ---- block ring ----------------------------------------------------------------------------------------


def test_ring_keeps_order_across_wraparound():
    rng = np.random.default_rng(2)
    ring = BlockRing(1000, channels=2, max_blocks=8)
    sent, got = [], []
    for _ in range(300):
        b = rng.standard_normal((int(rng.integers(1, 200)), 2)).astype(np.float32)
        if ring.write(b):
            sent.append(b)
        if rng.random() < 0.4:
            got.extend(x.samples for x in ring.read(timeout=0))
    got.extend(x.samples for x in ring.read(timeout=0))
    np.testing.assert_array_equal(np.concatenate(got), np.concatenate(sent))
    assert ring.overflows > 0 and ring.pending_samples == 0


def test_ring_overflow_drops_new_and_never_blocks():
    ring = BlockRing(1024, channels=1, max_blocks=64)
    blocks = [np.full((256, 1), k, np.float32) for k in range(6)]
    t0 = time.perf_counter()
    stored = [ring.write(b, t=float(k)) for k, b in enumerate(blocks)]
    for _ in range(10000):
        ring.write(blocks[0])
    assert time.perf_counter() - t0 < 0.5
    assert stored == [True, True, True, True, False, False]
    assert ring.overflows == 2 + 10000 and ring.overflow_samples == 256 * ring.overflows
    out = ring.read(timeout=0)
    assert [int(b.samples[0, 0]) for b in out] == [0, 1, 2, 3]  # the oldest are kept
    assert [b.t_handover for b in out] == [0.0, 1.0, 2.0, 3.0]
    assert [b.end_frame for b in out] == [256, 512, 768, 1024]
    ring.write(blocks[5])
    assert ring.read(timeout=0)[0].end_frame == 256 * (6 + 10000 + 1)  # dropped frames still count
    slots = BlockRing(10_000, max_blocks=2)
    assert [slots.write(np.zeros((1, 1), np.float32)) for _ in range(3)] == [True, True, False]
    with pytest.raises(ValueError, match="shape"):
        slots.write(np.zeros((4, 2), np.float32))


def test_ring_drop_all_and_close_wakes_reader():
    ring = BlockRing(4096)
    for _ in range(5):
        ring.write(np.ones((100, 1), np.float32))
    assert ring.pending_samples == 500 and ring.drop_all() == 500 and ring.pending_samples == 0
    assert ring.read(timeout=0) == [] and ring.drop_all() == 0
    woke = []

    def reader() -> None:
        t0 = time.perf_counter()
        woke.append((ring.read(timeout=10.0), time.perf_counter() - t0))

    th = threading.Thread(target=reader)
    th.start()
    time.sleep(0.1)
    ring.close()
    th.join(2.0)
    assert woke and woke[0][0] == [] and woke[0][1] < 1.0
    assert ring.exhausted and not ring.write(np.ones((1, 1), np.float32))


def test_ring_wakes_reader_on_write():
    ring = BlockRing(4096)
    result = []
    th = threading.Thread(target=lambda: result.append((ring.read(timeout=5.0), time.perf_counter())))
    th.start()
    time.sleep(0.05)
    t_write = time.perf_counter()
    ring.write(np.ones((10, 1), np.float32), t_write)
    th.join(2.0)
    blocks, t_woke = result[0]
    assert len(blocks) == 1 and blocks[0].t_handover == t_write and t_woke - t_write < 0.05


def test_imports_stay_light():
    """The sources import neither torch nor sounddevice (PortAudio starts only when a device is used)."""
    heavy = "{'torch', 'sounddevice', 'librosa'}"
    code = f"import sys, realtime.sources; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]"


def test_closing_an_unpaced_file_source_waits_for_the_read_in_progress(tmp_path):
    """Unpaced, the engine's thread reads the file; close() from another thread (a stop) must never close
    the reader under that read (it crashed the process, intermittently, at the end of replay --fast)."""
    path = tmp_path / "x.wav"
    sf.write(path, np.zeros(48000, np.float32), 24000)
    src = FileSource(path, paced=False, loop=True)
    reader = src._reader
    reading, overlaps = threading.Event(), []
    real_read, real_close = reader.read, reader.close
    busy = [False]

    def slow_read(n):
        busy[0] = True
        reading.set()
        time.sleep(0.2)
        try:
            return real_read(n)
        finally:
            busy[0] = False

    def close():
        overlaps.append(busy[0])
        real_close()

    reader.read, reader.close = slow_read, close
    consumer = threading.Thread(target=lambda: [None for _ in src.chunks()], daemon=True)
    consumer.start()
    assert reading.wait(5)
    src.close()
    consumer.join(5)
    assert overlaps == [False] and not consumer.is_alive()
