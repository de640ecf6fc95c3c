"""The engine's pitch tracker (realtime.pitch): accuracy on tones, causality, silence; and the engine on
silence, room noise and mains hum with the shipped model."""

from __future__ import annotations

import numpy as np
import pytest

from models import labels as L
from models.features import FeatureConfig
from realtime import pitch as PT
from realtime.pitch import PitchConfig, PitchStream

SR, HOP = 24_000, 400
REPO_MODEL = "models/pretrained/default.onnx"


def tone(f0: float, seconds: float = 1.0, harmonics=(1.0, 0.6, 0.4, 0.2), amp: float = 0.3) -> np.ndarray:
    t = np.arange(int(seconds * SR)) / SR
    x = sum(a * np.sin(2 * np.pi * (k + 1) * f0 * t) for k, a in enumerate(harmonics))
    return (amp * x / sum(harmonics)).astype(np.float32)


def cents(a, b):
    return 1200 * np.log2(np.asarray(a) / b)


@pytest.mark.parametrize("midi", [55, 62, 69, 76, 88, 100])
def test_tones_across_the_violin_are_heard_within_10_cents(midi):
    f0 = 440 * 2 ** ((midi - 69) / 12)
    out = PitchStream().push(tone(f0))
    assert len(out) == SR // HOP
    f, c = np.array(out[3:]).T  # after the first window has filled
    assert np.all(c > 0.9) and np.max(np.abs(cents(f, f0))) < 10


def test_a_frame_never_reads_past_its_look_ahead():
    x = tone(440.0, 0.5)
    for la_ms in (0.0, 25.0):
        ps = PitchStream(config=PitchConfig(lookahead_ms=la_ms))
        la = int(la_ms * SR / 1000)
        ref = ps.push(x)
        for t in (10, 20):
            y = x.copy()
            y[(t + 1) * HOP + la:] = tone(660.0, 0.5)[(t + 1) * HOP + la:]  # another note after the limit
            ps.reset()
            got = ps.push(y)
            assert got[t] == ref[t], (la_ms, t)
            assert got[t + 3] != ref[t + 3]  # and a later frame does hear it


def test_frames_come_in_order_whatever_the_chunking_and_flush_answers_the_look_ahead():
    x = np.concatenate([tone(330.0, 0.3), tone(494.0, 0.3)])
    whole = PitchStream().push(x)
    ps = PitchStream()
    rng = np.random.default_rng(0)
    got, i = [], 0
    while i < len(x):
        n = int(rng.integers(1, 2000))
        got += ps.push(x[i : i + n])
        i += n
    assert got == whole and len(got) == len(x) // HOP
    la = PitchStream(config=PitchConfig(lookahead_ms=50.0))
    part = la.push(x)
    assert len(part) == len(x) // HOP - 3  # 50 ms = 3 frames still to come
    assert len(part + la.flush()) == len(x) // HOP


def test_the_buffer_stays_bounded_over_a_long_stream():
    """Ten minutes in the engine's chunk sizes: the tracker keeps a bounded buffer (it doubled on every
    fill before, and grew with the stream: some 170 MB in half an hour), and hears the same."""
    x = np.concatenate([tone(440.0, 1.0), tone(587.3, 1.0)])
    ps, whole = PitchStream(), PitchStream()  # whole: the same stream, two seconds a push
    sizes = set()
    for _ in range(300):  # 300 × 2 s
        got = [v for i in range(0, len(x), 2000) for v in ps.push(x[i: i + 2000])]
        assert got == whole.push(x)
        sizes.add(len(ps._buf))
    assert max(sizes) <= 4 * ps.span + 2000 + HOP, sizes
    assert len(sizes) <= 2  # it grows once, to fit the chunk, and stays


def test_silence_and_noise_are_unvoiced():
    assert all(c == 0.0 and f == 0.0 for f, c in PitchStream().push(np.zeros(SR, np.float32)))
    noise = (0.05 * np.random.default_rng(1).standard_normal(SR)).astype(np.float32)
    out = np.array(PitchStream().push(noise))
    assert np.mean(out[:, 0] > 0) < 0.05


def test_settings_are_checked_and_the_kernel_is_compiled():
    with pytest.raises(ValueError, match="look-ahead"):
        PitchConfig(lookahead_ms=60.0)
    with pytest.raises(ValueError, match="threshold"):
        PitchConfig(threshold=0.0)
    assert PT._yin.signatures and type(PT._yin._cache).__name__ == "FunctionCache"
    assert PitchStream(FeatureConfig(fps=30)).hop == 800


# ----------------------------------------------------------------------------- the engine on bad input
def _engine_answers(x: np.ndarray):
    from realtime.engine import Engine
    from realtime.record import Recorder
    from realtime.sources import Chunk
    from realtime.stepper import Stepper

    rec = Recorder()
    eng = Engine(Stepper(REPO_MODEL), [rec], max_lag_s=None)
    eng.run((Chunk(x[i : i + 1024], 0.0, (i + 1024) / SR) for i in range(0, len(x), 1024)), flush=True)
    return rec.arrays(eng.fps)


def _hum(mains: float, seconds: float) -> np.ndarray:
    t = np.arange(int(seconds * SR)) / SR
    return (0.02 * sum(np.sin(2 * np.pi * k * mains * t) / k for k in (1, 2, 3, 4, 5))).astype(np.float32)


def _room_tone(seconds: float) -> np.ndarray:
    white = np.random.default_rng(2).standard_normal(int(seconds * SR))
    pink = np.cumsum(white) * 0.002
    pink -= np.convolve(pink, np.ones(2401) / 2401, mode="same")  # a slow drift taken out
    return (0.01 * pink / np.std(pink)).astype(np.float32)


@pytest.mark.parametrize("what", ["silence", "room tone", "hum 50 Hz", "hum 60 Hz"])
def test_silence_room_noise_and_hum_give_none_and_no_note_events(what):
    x = {"silence": np.zeros(3 * SR, np.float32), "room tone": _room_tone(3.0),
         "hum 50 Hz": _hum(50.0, 3.0), "hum 60 Hz": _hum(60.0, 3.0)}[what]
    a = _engine_answers(x)
    for h in L.HEADS:
        assert np.mean(a[h] == L.NONE[h]) > 0.98, (what, h, np.bincount(a[h]))
    assert not a["onset"].any()
    assert np.mean(a["pitch_hz"] > 0) < 0.05 or np.all(a["pitch_hz"][a["pitch_hz"] > 0] < 196)
