"""Audio augmentation: room, noise, EQ, gain and the whole chain."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy import signal

from offline_train.dataset.render import augment as A

SR = 24_000


@pytest.fixture
def music() -> np.ndarray:
    """2 s of a harmonic tone with a rest in the middle, peak 0.7."""
    t = np.arange(2 * SR) / SR
    x = np.sum([np.sin(2 * np.pi * 440 * k * t) / k for k in range(1, 8)], axis=0)
    x[int(0.8 * SR) : int(1.2 * SR)] = 0.0
    return (0.7 * x / np.max(np.abs(x))).astype(np.float32)


@pytest.fixture
def burst() -> np.ndarray:
    """50 ms of white noise at the start of 1.5 s of silence."""
    x = np.zeros(int(1.5 * SR), dtype=np.float32)
    x[: int(0.05 * SR)] = np.random.default_rng(1).uniform(-0.5, 0.5, int(0.05 * SR))
    return x


def decay_time(x: np.ndarray, start_s: float, drop_db: float = 30.0) -> float:
    """Seconds after ``start_s`` until the 10-ms level stays ``drop_db`` below its level at ``start_s``."""
    hop = SR // 100
    n = len(x) // hop
    e = 10 * np.log10(np.mean(x[: n * hop].reshape(n, hop).astype(np.float64) ** 2, axis=1) + 1e-20)
    i0 = int(start_s * 100) - 1
    above = np.flatnonzero(e[i0:] > e[i0] - drop_db)
    return float(above[-1] * 0.01)


def schroeder_rt60(rir: np.ndarray) -> float:
    """RT60 from the −5 … −25 dB range of the backward-integrated energy decay."""
    edc = np.cumsum(rir[::-1].astype(np.float64) ** 2)[::-1]
    edc_db = 10 * np.log10(edc / edc[0])
    i5, i25 = np.argmax(edc_db < -5), np.argmax(edc_db < -25)
    return float(3.0 * (i25 - i5) / SR)


def band_power(x: np.ndarray, lo: float, hi: float) -> float:
    f, p = signal.welch(x, SR, nperseg=8192)
    return float(p[(f >= lo) & (f < hi)].mean())


# --- the chain --------------------------------------------------------------------------------------
@pytest.mark.parametrize("flags", list(itertools.product([True, False], repeat=4)))
def test_chain_keeps_length_range_dtype(music: np.ndarray, flags: tuple[bool, ...]) -> None:
    room, noise, gain, eq = flags
    y = A.augment(music, SR, np.random.default_rng(3), room=room, noise=noise, gain=gain, eq=eq)
    assert y.dtype == np.float32 and y.shape == music.shape
    assert np.all(np.isfinite(y)) and np.max(np.abs(y)) <= 1.0


def test_full_scale_input_never_leaves_unit_range() -> None:
    x = np.sign(np.sin(2 * np.pi * 100 * np.arange(SR) / SR)).astype(np.float32)  # square wave at ±1
    for seed in range(8):
        y = A.augment(x, SR, np.random.default_rng(seed))
        assert np.max(np.abs(y)) < 1.0 and np.all(np.isfinite(y))


def test_params_returned_in_ranges_and_serialisable(music: np.ndarray) -> None:
    y, p = A.augment(music, SR, np.random.default_rng(5), return_params=True)
    json.dumps(p)
    assert A.RT60_RANGE_S[0] <= p["room"]["rt60_s"] <= A.RT60_RANGE_S[1]
    assert A.WET_RANGE[0] <= p["room"]["wet"] <= A.WET_RANGE[1]
    assert A.SNR_RANGE_DB[0] <= p["noise"]["snr_db"] <= A.SNR_RANGE_DB[1]
    assert p["noise"]["colour"] in A.NOISE_COLOURS and p["noise"]["hum_hz"] in (0.0, 50.0, 60.0)
    assert A.GAIN_RANGE_DB[0] <= p["gain"]["gain_db"] <= A.GAIN_RANGE_DB[1]
    assert A.N_EQ_RANGE[0] <= len(p["eq"]) <= A.N_EQ_RANGE[1]
    assert all(abs(b["gain_db"]) <= 6.0 for b in p["eq"])
    _, off = A.augment(music, SR, np.random.default_rng(5), room=False, noise=False, return_params=True)
    assert off["room"] is None and off["noise"] is None


def test_deterministic_per_seed(music: np.ndarray) -> None:
    a = A.augment(music, SR, np.random.default_rng(11))
    assert np.array_equal(a, A.augment(music, SR, np.random.default_rng(11)))
    assert not np.array_equal(a, A.augment(music, SR, np.random.default_rng(12)))


def test_all_off_is_identity_below_the_knee(music: np.ndarray) -> None:
    y = A.augment(music, SR, np.random.default_rng(0), room=False, noise=False, gain=False, eq=False)
    assert np.array_equal(y, music)


# --- room -----------------------------------------------------------------------------------------
def test_room_increases_decay_time(burst: np.ndarray) -> None:
    dry = decay_time(burst, 0.05)
    short = decay_time(A.add_room(burst, SR, np.random.default_rng(0), rt60=0.3, wet=0.5)[0], 0.05)
    long = decay_time(A.add_room(burst, SR, np.random.default_rng(0), rt60=1.0, wet=0.5)[0], 0.05)
    assert dry <= 0.01
    assert short > 0.05 and long > 2.0 * short


@pytest.mark.parametrize("rt60", [0.3, 0.7, 1.2])
def test_impulse_response_decays_at_requested_rt60(rt60: float) -> None:
    rir, p = A.room_impulse_response(SR, np.random.default_rng(2), rt60=rt60)
    assert p["rt60_s"] == rt60 and len(rir) >= int(rt60 * SR)
    assert np.sum(rir.astype(np.float64) ** 2) == pytest.approx(1.0, rel=1e-4)
    assert schroeder_rt60(rir) == pytest.approx(rt60, rel=0.25)


def test_room_keeps_peak_and_length(music: np.ndarray) -> None:
    y, p = A.add_room(music, SR, np.random.default_rng(0))
    assert y.shape == music.shape
    assert np.max(np.abs(y)) == pytest.approx(np.max(np.abs(music)), rel=1e-5)
    assert p["n_reflections"] in range(A.N_REFLECTIONS_RANGE[0], A.N_REFLECTIONS_RANGE[1] + 1)


# --- noise ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("colour", A.NOISE_COLOURS)
def test_noise_at_requested_snr_of_active_rms(music: np.ndarray, colour: str) -> None:
    y, p = A.add_noise(music, SR, np.random.default_rng(4), snr_db=30.0, colour=colour, hum_hz=0)
    noise = y.astype(np.float64) - music
    snr = 20 * np.log10(A.active_rms(music, SR) / np.sqrt(np.mean(noise**2)))
    assert snr == pytest.approx(30.0, abs=0.3)
    assert {k: p[k] for k in ("snr_db", "colour", "hum_hz", "hum_share", "hum_dbfs")} == \
        {"snr_db": 30.0, "colour": colour, "hum_hz": 0.0, "hum_share": 0.0, "hum_dbfs": None}
    assert p["noise_dbfs"] == pytest.approx(20 * np.log10(np.sqrt(np.mean(noise**2))), abs=0.05)


def test_active_rms_ignores_rests() -> None:
    tone = 0.5 * np.sin(2 * np.pi * 300 * np.arange(SR) / SR)
    sparse = np.concatenate([tone, np.zeros(3 * SR)])
    assert A.active_rms(sparse, SR) == pytest.approx(A.active_rms(tone, SR), rel=0.02)
    assert A.active_rms(np.zeros(SR), SR) == 0.0


def test_noise_colours_have_their_slopes() -> None:
    rng = np.random.default_rng(0)
    slopes = {}
    for c in A.NOISE_COLOURS:
        x = A.coloured_noise(10 * SR, SR, rng, c)
        assert np.sqrt(np.mean(x**2)) == pytest.approx(1.0, rel=1e-6)
        slopes[c] = 10 * np.log10(band_power(x, 1600, 3200) / band_power(x, 200, 400)) / 3  # dB per octave
    assert slopes["white"] == pytest.approx(0.0, abs=0.5)
    assert slopes["pink"] == pytest.approx(-3.0, abs=0.5)
    assert slopes["brown"] == pytest.approx(-6.0, abs=0.5)


@pytest.mark.parametrize("mains", [50.0, 60.0])
def test_hum_has_mains_harmonics(mains: float) -> None:
    x = A.mains_hum(4 * SR, SR, np.random.default_rng(0), mains)
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(len(x), 1 / SR)
    on = sum(spec[np.argmin(np.abs(f - h * mains))] for h in range(1, A.HUM_HARMONICS + 1))
    assert on / spec.sum() > 0.999


def test_silent_input_gets_noise_at_reference_level() -> None:
    y, _ = A.add_noise(np.zeros(SR, np.float32), SR, np.random.default_rng(0), snr_db=20.0, colour="white")
    assert 20 * np.log10(np.sqrt(np.mean(y.astype(np.float64) ** 2))) == pytest.approx(
        A.SILENT_REF_DBFS - 20.0, abs=0.3
    )


# --- EQ and gain ----------------------------------------------------------------------------------
def _sine_gain_db(bands: list[dict], hz: float) -> float:
    x = (0.1 * np.sin(2 * np.pi * hz * np.arange(SR) / SR)).astype(np.float32)
    y = A.apply_eq(x, SR, bands)
    return float(20 * np.log10(np.std(y[SR // 2 :]) / np.std(x[SR // 2 :])))


def test_biquads_have_their_gains() -> None:
    assert _sine_gain_db([{"kind": "peaking", "freq_hz": 1000.0, "gain_db": 6.0, "q": 1.0}], 1000) == \
        pytest.approx(6.0, abs=0.1)
    assert _sine_gain_db([{"kind": "peaking", "freq_hz": 1000.0, "gain_db": 6.0, "q": 1.0}], 100) == \
        pytest.approx(0.0, abs=0.3)
    low = {"kind": "lowshelf", "freq_hz": 300.0, "gain_db": -6.0, "q": A.SHELF_Q}
    assert _sine_gain_db([low], 40) == pytest.approx(-6.0, abs=0.2)
    assert _sine_gain_db([low], 5000) == pytest.approx(0.0, abs=0.2)
    high = {"kind": "highshelf", "freq_hz": 3000.0, "gain_db": 6.0, "q": A.SHELF_Q}
    assert _sine_gain_db([high], 10000) == pytest.approx(6.0, abs=0.3)
    assert _sine_gain_db([high], 200) == pytest.approx(0.0, abs=0.2)


def test_random_eq_draws_within_ranges() -> None:
    rng = np.random.default_rng(9)
    for _ in range(50):
        bands = A.random_eq(SR, rng)
        assert A.N_EQ_RANGE[0] <= len(bands) <= A.N_EQ_RANGE[1]
        for b in bands:
            assert b["kind"] in A.EQ_KINDS and abs(b["gain_db"]) <= 6.0 and 0 < b["freq_hz"] < SR / 2


def test_gain_and_soft_limit() -> None:
    x = (0.5 * np.sin(2 * np.pi * 200 * np.arange(SR) / SR)).astype(np.float32)
    y, p = A.apply_gain(x, SR, np.random.default_rng(0), gain_db=-6.0)
    assert np.allclose(y, x * 10 ** (-6 / 20), atol=1e-6) and p["limited_samples"] == 0
    y, p = A.apply_gain(x, SR, np.random.default_rng(0), gain_db=12.0)  # peaks at 2.0 → limited
    assert np.max(np.abs(y)) < 1.0 and p["limited_samples"] > 0
    ramp = np.linspace(-3, 3, 10001)
    lim = A.soft_limit(ramp)
    assert np.all(np.diff(lim) >= 0) and np.max(np.abs(np.diff(lim))) < 1e-3  # monotonic, continuous
    below = np.abs(ramp) <= A.LIMIT_KNEE
    assert np.array_equal(lim[below], ramp[below].astype(np.float32))


# --- errors ---------------------------------------------------------------------------------------
def test_errors_say_what_was_expected(music: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(A.AugmentError, match=r"mono audio of shape \(N,\)"):
        A.augment(np.zeros((2, 100), np.float32), SR, rng)
    with pytest.raises(A.AugmentError, match="floating-point"):
        A.augment(np.zeros(100, np.int16), SR, rng)
    with pytest.raises(A.AugmentError, match="non-finite"):
        A.augment(np.full(100, np.nan, np.float32), SR, rng)
    with pytest.raises(A.AugmentError, match="Generator"):
        A.augment(music, SR, 0)  # type: ignore[call-overload]
    with pytest.raises(A.AugmentError, match="colour"):
        A.add_noise(music, SR, rng, colour="blue")
    with pytest.raises(A.AugmentError, match="filter kind"):
        A.design_biquad("notch", 1000.0, SR)


# --- real rooms -------------------------------------------------------------------------------------------
def synthetic_ir(sr: int, lead_s: float, rng: np.random.Generator, channels: int = 2,
                 spread_s: float = 0.0) -> np.ndarray:
    """(L, C) impulse response: leading noise at −80 dB, a direct sound after ``lead_s`` (+ ``spread_s`` per
    channel, like spaced microphones), a stronger reflection 12 ms later, a decaying tail."""
    n = int(0.6 * sr)
    out = np.zeros((n, channels))
    for c in range(channels):
        on = int(round((lead_s + c * spread_s) * sr))
        out[:, c] = 1e-4 * rng.standard_normal(n)
        out[on, c] += 0.5
        out[on + int(0.012 * sr), c] += 0.9  # a reflection louder than the direct sound
        t = np.arange(n - on) / sr
        out[on + 1 :, c] += (0.05 * rng.standard_normal(n - on) * np.exp(-t / 0.1))[1:]
    return out


def arrival(y: np.ndarray) -> int:
    return int(np.flatnonzero(np.abs(y) > 0.05 * np.max(np.abs(y)))[0])


def write_rooms(root, sr: int = 44_100, n: int = 6):
    import soundfile as sf

    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        ir = synthetic_ir(sr, 0.004 + 0.003 * i, rng, 2, 0.0005 * i)
        sf.write(root / f"room_{i:02d}.flac", ir.astype(np.float32), sr)
    return root


@pytest.mark.parametrize("channel", ["left", "right", "mid"])
def test_real_room_keeps_the_direct_sound_on_time(channel: str) -> None:
    """An impulse at 0.5 s through a response with 7 ms (left) / 9 ms (right) of leading silence and a
    reflection louder than the direct sound: the first arrival stays within 1 ms (the labels' timing)."""
    room = A.prepare_room("r", synthetic_ir(44_100, 0.007, np.random.default_rng(1), 2, 0.002), 44_100, SR)
    assert room.trimmed_s == pytest.approx(0.007, abs=2 / SR)  # (the resampler's ringing: a sample early)
    x = np.zeros(2 * SR, np.float32)
    x[SR // 2] = 0.8
    for wet in (1.0, 0.5):
        y, p = A.add_real_room(x, SR, np.random.default_rng(0), room, wet=wet, channel=channel)
        assert abs(arrival(y) - SR // 2) <= SR // 1000, (wet, arrival(y) - SR // 2)
        assert p["name"] == "r" and p["wet"] == wet and p["channel"] == channel
        assert y.shape == x.shape and np.max(np.abs(y)) == pytest.approx(0.8, rel=1e-5)
    # without the trim the same response would put the sound 7 ms late
    plain = synthetic_ir(SR, 0.007, np.random.default_rng(1), 1)[:, 0]
    untrimmed = signal.oaconvolve(x.astype(np.float64), plain)
    assert arrival(untrimmed) - SR // 2 > SR // 1000 * 6


def test_every_real_room_keeps_the_direct_sound_on_time() -> None:
    from conftest import data_dir

    lib = A.RoomLibrary(data_dir("real/rooms"))
    assert len(lib.names) == 26 and len(lib.held_out) == 5 and len(lib.train) == 21
    x = np.zeros(5 * SR, np.float32)
    x[SR // 2] = 0.8
    for name in lib.names:
        room = lib.load(name, SR)
        for channel in ("left", "right", "mid"):
            y, _ = A.add_real_room(x, SR, np.random.default_rng(0), room, wet=1.0, channel=channel)
            first = int(np.flatnonzero(np.abs(y) >= np.max(np.abs(y)) * 10 ** (A.IR_ONSET_DB / 20))[0])
            assert abs(first - SR // 2) <= SR // 1000, (name, channel, (first - SR // 2) / SR)


def test_ir_onset_skips_leading_noise() -> None:
    rng = np.random.default_rng(3)
    h = 0.002 * rng.standard_normal(4000)  # −54 dB noise
    h[1500] = 1.0
    assert A.ir_onset(h) == 1500
    h[700] = 0.05  # −26 dB: an arrival above the −30 dB line, 25 times the noise
    assert A.ir_onset(h) == 700


def test_room_library_holds_rooms_out(tmp_path) -> None:
    lib = A.RoomLibrary(write_rooms(tmp_path / "rooms", n=11))
    assert lib.held_out == ("room_02", "room_07")  # every-5 of the sorted names, from the third
    assert set(lib.train) | set(lib.held_out) == set(lib.names) and not set(lib.train) & set(lib.held_out)
    assert A.RoomLibrary(tmp_path / "rooms", holdout="room_00,room_01").held_out == ("room_00", "room_01")
    with pytest.raises(A.AugmentError, match="not found"):
        A.RoomLibrary(tmp_path / "rooms", holdout="room_99")
    with pytest.raises(A.AugmentError, match="--real"):
        A.RoomLibrary(tmp_path / "nowhere")


def test_chain_with_real_rooms_and_microphone_records_what_it_did(music: np.ndarray, tmp_path) -> None:
    lib = A.RoomLibrary(write_rooms(tmp_path / "rooms"))
    rooms = [lib.load(n, SR) for n in lib.train]
    y, p = A.augment(music, SR, np.random.default_rng(5), mic=True, rooms=rooms, return_params=True)
    json.dumps(p)
    assert y.shape == music.shape and np.max(np.abs(y)) < 1.0
    assert p["room"]["kind"] == "real" and p["room"]["name"] in lib.train
    assert A.REAL_WET_RANGE[0] <= p["room"]["wet"] <= A.REAL_WET_RANGE[1]
    kinds = [b["kind"] for b in p["mic"]]
    assert kinds == ["highpass", "peaking", "lowshelf", "highshelf"]
    assert A.MIC_BUMP_RANGE_HZ[0] <= p["mic"][1]["freq_hz"] <= A.MIC_BUMP_RANGE_HZ[1]
    assert p["noise"]["noise_dbfs"] < 0 and p["codec"] is None
    used = {A.augment(music, SR, np.random.default_rng(s), rooms=rooms, noise=False, eq=False, gain=False,
                      return_params=True)[1]["room"]["name"] for s in range(30)}
    assert used <= set(lib.train) and len(used) > 1


def test_microphone_high_pass_and_bump() -> None:
    bands = A.random_mic(SR, np.random.default_rng(2))
    hp, bump = bands[0]["freq_hz"], bands[1]
    assert _sine_gain_db(bands[:1], hp / 4) < -20  # 2nd-order high-pass: −24 dB two octaves down
    assert _sine_gain_db(bands[1:2], bump["freq_hz"]) == pytest.approx(bump["gain_db"], abs=0.1)


# --- lossy codec --------------------------------------------------------------------------------------
needs_ffmpeg = pytest.mark.skipif(__import__("shutil").which("ffmpeg") is None, reason="ffmpeg not installed")


def clicks(n: int) -> tuple[np.ndarray, list[int]]:
    """A tone with sharp-onset bursts at known sample times."""
    t = np.arange(n) / SR
    x = 0.05 * np.sin(2 * np.pi * 330 * t)
    at = [int(SR * s) for s in (0.5, 1.3, 2.2, 3.1) if SR * s + 1200 < n]
    for i in at:
        x[i : i + 240] += 0.6 * np.sin(2 * np.pi * 1000 * np.arange(240) / SR) * np.exp(-np.arange(240) / 60)
    return x.astype(np.float32), at


def onsets(y: np.ndarray, near: list[int]) -> list[int]:
    out = []
    for i in near:
        w = np.abs(y[i - 1200 : i + 1200])
        out.append(i - 1200 + int(np.flatnonzero(w > 0.3 * w.max())[0]))
    return out


@needs_ffmpeg
@pytest.mark.parametrize("codec,kbps", [("mp3", 64), ("mp3", 192), ("opus", 96)])
def test_codec_round_trip_is_realigned_within_1ms(codec: str, kbps: int) -> None:
    x, at = clicks(4 * SR)
    y, p = A.codec_round_trip(x, SR, np.random.default_rng(0), codec=codec, bitrate_kbps=kbps)
    assert y.shape == x.shape and y.dtype == np.float32 and np.all(np.isfinite(y))
    assert p["codec"] == codec and p["bitrate_kbps"] == kbps
    for want, got in zip(at, onsets(y, at), strict=True):
        assert abs(got - want) <= SR // 1000, (codec, got - want)
    assert np.corrcoef(x, y)[0, 1] > 0.95  # the same sound, on time
    if codec == "mp3":
        assert p["delay_samples"] > SR // 1000  # there was a delay to remove


@needs_ffmpeg
def test_codec_in_the_chain_and_bitrates() -> None:
    x, _ = clicks(2 * SR)
    _, p = A.augment(x, SR, np.random.default_rng(1), codec=1.0, return_params=True)
    assert p["codec"]["codec"] in A.CODECS
    assert A.CODEC_BITRATE_RANGE_KBPS[0] <= p["codec"]["bitrate_kbps"] <= A.CODEC_BITRATE_RANGE_KBPS[1]
    rng = np.random.default_rng(0)
    assert {A.codec_round_trip(x[:SR], SR, rng, codec="mp3")[1]["bitrate_kbps"] for _ in range(4)} <= \
        set(A.MP3_BITRATES_KBPS)


def test_codec_without_ffmpeg_is_a_clear_error(music: np.ndarray, monkeypatch) -> None:
    monkeypatch.setattr(A.shutil, "which", lambda name: None)
    with pytest.raises(A.AugmentError, match="needs ffmpeg.*apt install ffmpeg"):
        A.augment(music, SR, np.random.default_rng(0), codec=0.3)
    with pytest.raises(A.AugmentError, match="ffmpeg"):
        A.codec_round_trip(music, SR, np.random.default_rng(0))
    A.augment(music, SR, np.random.default_rng(0), codec=0.0)  # not asked for: no ffmpeg needed


@pytest.mark.parametrize("window", [1 << 17, 1 << 10])
def test_codec_delay_measure(window: int) -> None:
    x = np.random.default_rng(0).standard_normal(5000) * np.linspace(0.1, 1, 5000)
    assert A.codec_delay(x, np.concatenate([np.zeros(137), x]), 400, window) == 137
    assert A.codec_delay(x, x[50:], 400, window) == -50
    assert A.codec_delay(x, x, 400, window) == 0
