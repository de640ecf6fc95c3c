import numpy as np
import pytest

from models import features as F
from models.features import (
    FeatureConfig,
    FeatureError,
    StreamingLogMel,
    all_finite,
    frame_times,
    logmel,
)


@pytest.fixture
def violin_like():
    rng = np.random.default_rng(0)
    sr = 24_000
    t = np.arange(int(2.3 * sr)) / sr
    f0 = 440 * 2 ** (0.2 * np.sin(2 * np.pi * 5.5 * t) / 12)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    x = sum(np.sin(k * phase) / k for k in range(1, 12)) * 0.2
    x = x * (t > 0.3) + 0.01 * rng.standard_normal(len(t))
    return x.astype(np.float32)


@pytest.mark.parametrize("fps", [60, 30])
def test_random_chunks_equal_whole_file(violin_like, fps):
    cfg = FeatureConfig(fps=fps)
    whole = logmel(violin_like, cfg)
    assert whole.shape == (len(violin_like) // cfg.hop, 128)
    assert whole.dtype == np.float32
    rng = np.random.default_rng(fps)
    for _trial in range(3):
        s = StreamingLogMel(cfg)
        out, i = [], 0
        while i < len(violin_like):
            n = int(rng.choice([0, 1, 7, 64, 399, 400, 401, 1024, 3000]))
            out.append(s.push(violin_like[i : i + n]))
            i += n
        streamed = np.concatenate(out)
        assert streamed.shape == whole.shape
        assert np.max(np.abs(streamed - whole)) <= 1e-5
        assert s.frames_out == len(whole)


def test_reset_starts_a_new_stream(violin_like):
    s = StreamingLogMel()
    first = s.push(violin_like[:24_000])
    s.push(violin_like[24_000:30_000])
    s.reset()
    again = s.push(violin_like[:24_000])
    np.testing.assert_array_equal(first, again)
    # without reset, the carried context changes the first frames
    s2 = StreamingLogMel()
    s2.push(violin_like[24_000:30_000])
    not_reset = s2.push(violin_like[:24_000])
    assert np.max(np.abs(not_reset[:2] - first[:2])) > 1e-3


def test_causal_future_does_not_change_past(violin_like):
    cfg = FeatureConfig()
    a = logmel(violin_like, cfg)
    changed = violin_like.copy()
    cut = 40 * cfg.hop
    changed[cut:] = 0.5 * np.sign(np.sin(np.arange(len(changed) - cut)))
    b = logmel(changed, cfg)
    np.testing.assert_array_equal(a[:40], b[:40])  # frames 0..39 end at or before sample `cut`
    assert np.max(np.abs(a[40] - b[40])) > 1e-2


def test_frame_times_are_last_sample_instants():
    np.testing.assert_allclose(frame_times(3, 60), [1 / 60, 2 / 60, 3 / 60])
    assert FeatureConfig(fps=30).hop == 800 and FeatureConfig().hop == 400


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.zeros((100, 2), np.float32), "mono"),
        (np.zeros(100, np.int16), "float"),
        (np.array([0.0, np.nan], np.float32), "NaN"),
    ],
)
def test_bad_audio_is_refused(bad, msg):
    with pytest.raises(FeatureError, match=msg):
        logmel(bad)


def test_finite_audio_whose_sum_overflows_is_accepted():
    from models.features import check_audio

    loud = np.full(4, 1e308)  # finite samples (far out of range, yet no NaN); their sum is inf
    with np.errstate(over="ignore"):
        assert check_audio(loud).shape == (4,)


def test_bad_settings_are_refused():
    with pytest.raises(FeatureError, match="fps"):
        FeatureConfig(fps=7)
    with pytest.raises(FeatureError, match="n_fft"):
        FeatureConfig(fps=10, n_fft=1024)


def test_config_round_trip():
    cfg = FeatureConfig(fps=30)
    assert FeatureConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.filterwarnings("ignore:Empty filters detected")  # librosa's, for the second case: intended
@pytest.mark.parametrize("cfg", [FeatureConfig(), FeatureConfig(n_mels=256, fmin=0.0, fmax=4000.0),
                                 FeatureConfig(n_fft=2048), FeatureConfig(n_fft=1000)],
                         ids=["contract", "with-empty-bands", "fft-2048", "fft-1000-numpy"])
def test_log_mel_equals_librosa_filterbank_power(violin_like, cfg):
    """The sparse filterbank gives what librosa's dense mel spectrogram gives, empty bands included."""
    import librosa

    x = violin_like.astype(np.float64)
    ours = logmel(x, cfg)
    fb = librosa.filters.mel(sr=cfg.sample_rate, n_fft=cfg.n_fft, n_mels=cfg.n_mels, fmin=cfg.fmin,
                             fmax=cfg.fmax)
    padded = np.concatenate([np.zeros(cfg.n_fft - cfg.hop), x])  # causal framing: zeros before the start
    power = librosa.stft(padded, n_fft=cfg.n_fft, hop_length=cfg.hop, window="hann", center=False) ** 2
    ref = np.log(fb.astype(np.float64) @ np.abs(power) + cfg.log_floor).T[: len(ours)]
    assert (fb.sum(axis=1) == 0).any() == (cfg.n_mels == 256)  # the second case has empty bands
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_the_compiled_fft_gives_numpys_features(violin_like):
    """The one-pass kernel (window, radix-2 real FFT, power, mel, log) against numpy's FFT and the same
    mel pass, on a violin-like signal, on noise and on silence (other FFT sizes, the one that is no power
    of two through numpy's FFT: against librosa, above)."""
    cfg = FeatureConfig()
    rng = np.random.default_rng(3)
    sig = np.concatenate([violin_like[:24_000], rng.normal(0, 0.3, 12_000), np.zeros(4_000)]).astype(float)
    views = np.lib.stride_tricks.sliding_window_view(sig, cfg.n_fft)[:: cfg.hop]
    window, bins, weights, starts = F._analysis(cfg)
    ref = np.empty((len(views), cfg.n_mels), np.float32)
    F._mel_log(np.fft.rfft(views * window, axis=-1), bins, weights, starts, float(cfg.log_floor), ref)
    ours = F._kernel(views, cfg)
    assert ours.shape == ref.shape and ours.dtype == np.float32
    assert np.max(np.abs(ours - ref)) <= 1e-5  # float64 sums either way: equal to float32 rounding


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_all_finite_on_chunks_and_other_arrays(dtype):
    x = np.linspace(-1, 1, 301).astype(dtype)
    assert all_finite(x) and all_finite(x[::3]) and all_finite(x[:0])
    for bad in (np.nan, np.inf, -np.inf):
        y = x.copy()
        y[157] = bad
        assert not all_finite(y) and not all_finite(y[1::2])
    y = x.copy()
    y.flags.writeable = False
    assert all_finite(y)
    assert all_finite(np.ones((3, 4), dtype)) and not all_finite(np.full((2, 2), np.nan, dtype))
    assert all_finite(np.arange(5)) and all_finite(np.full(4, 3e38, np.float32))  # a sum that overflows
