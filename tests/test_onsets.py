"""Note onsets from the log-mel stream (realtime.onsets), their scoring (evaluation.onset_eval)."""

import numpy as np
import pytest
from test_evaluate import score_tiny_split

from models import features as F
from offline_train.evaluation import onset_eval as OE
from realtime import onsets as ON
from realtime.onsets import OnsetConfig, OnsetDetector, flux, onsets, pick

FPS = F.FPS


def notes_audio(starts, dur=0.25, seconds=3.0, noise=0.003, seed=0):
    """Sine notes (A4, E5 alternating) starting at ``starts`` s, each released over its last 50 ms, over
    steady noise (as any microphone has; default -50 dBFS): (N,) float32 at the model rate."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * F.SAMPLE_RATE)) / F.SAMPLE_RATE
    x = noise * rng.standard_normal(len(t))
    for i, s in enumerate(starts):
        on = (t >= s) & (t < s + dur)
        release = np.clip((s + dur - t[on]) / 0.05, 0.0, 1.0) ** 2
        x[on] += 0.3 * release * np.sin(2 * np.pi * (440.0, 659.3)[i % 2] * t[on])
    return x.astype(np.float32)


def _tones(starts, **kw):
    return F.logmel(notes_audio(starts, **kw))


def test_streaming_equals_the_whole_signal_form():
    mel = _tones([0.3, 0.7, 1.1, 1.5, 1.6, 2.2], noise=0.01)
    for cfg in (OnsetConfig(), OnsetConfig(delta=0.08, ratio=1.0, history=2, wait_s=0.03)):
        det = OnsetDetector(FPS, cfg)
        streamed = np.array([det.push(m) for m in mel])
        assert (streamed == onsets(mel, FPS, cfg)).all() and streamed.sum() >= 5
        assert (pick(flux(mel), FPS, cfg) == streamed).all()


def test_each_note_start_fires_once_and_soon_and_steady_noise_does_not():
    starts = [0.3, 0.7, 1.1, 1.5, 2.2]
    for noise in (0.003, 0.02):
        ev = (np.flatnonzero(onsets(_tones(starts, noise=noise), FPS)) + 1) / FPS  # frame ends, s
        assert len(ev) == len(starts)
        delay = ev - np.array(starts)
        assert ((0 <= delay) & (delay <= 0.05)).all(), delay
    assert not onsets(_tones([], noise=0.02), FPS).any()  # hiss alone, also as it fills the first windows
    assert not onsets(np.full((600, F.N_MELS), np.log(1e-6)), FPS).any()  # digital silence


def test_a_gap_starts_the_comparison_afresh():
    mel = _tones([0.3], seconds=1.0)
    loud = int(0.4 * FPS)
    det = OnsetDetector(FPS)
    for m in mel[:10]:
        det.push(m)  # silence
    det.gap()  # frames skipped here: the next frame is loud, but that jump is not an onset
    assert not any(det.push(m) for m in mel[loud:loud + 5])
    det2 = OnsetDetector(FPS)
    for m in mel[:10]:
        det2.push(m)
    assert any(det2.push(m) for m in mel[loud:loud + 5])  # without the gap it would be


@pytest.mark.parametrize("bad", [{"delta": -1.0}, {"ratio": float("nan")}, {"history": 0}, {"history": 1.5},
                                 {"wait_s": -0.1}])
def test_settings_are_checked(bad):
    with pytest.raises(ValueError, match="expected onset"):
        OnsetConfig(**bad)


def test_matching_and_scores():
    true_s = np.array([1.0, 2.0, 3.0])
    assert ON.match(np.array([1.02, 1.03, 2.2, 2.96]), true_s) == pytest.approx([0.02, -0.04])
    ev = np.zeros(300, bool)
    ev[[60, 61, 119]] = True  # sent at 61/60, 62/60 and 2.0 s: the first and the last match
    s = ON.score([ev], [np.array([1.0, 2.0, 4.0])], FPS)
    assert (s["events"], s["true_onsets"], s["matched"]) == (3, 3, 2)
    assert s["precision"] == s["recall"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["f1"] == pytest.approx(2 / 3, 1e-3)
    assert ON.true_onsets(np.array([1.0, 1.01, 1.5, 1.0])).tolist() == [1.0, 1.5]  # a chord once
    codes = np.array([[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 2, 0], [2, 4, 0, 0], [1, 1, 2, 0]])
    assert OE.label_rule(codes).tolist() == [False, False, True, False, True]  # no string: no onset


def test_the_command_on_a_tiny_dataset(tmp_path, test_models, capsys):
    res = score_tiny_split(OE.main, tmp_path, test_models[0])
    assert res["takes"] == 2 and res["spectral_flux"]["true_onsets"] == 14  # 7 separate notes per take
    fl = res["spectral_flux"]
    assert 0 < fl["matched"] <= min(fl["events"], fl["true_onsets"]) and 0 < fl["f1"] <= 1
    assert 0 <= res["label_rule"]["f1"] <= 1 and len(res["tuned"]) == 10
    assert res["tuned"][0]["f1"] >= res["tuned"][-1]["f1"]
    assert "spectral_flux: F1" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no .npz files"):
        OE.main(["--data", str(tmp_path), "--split", "test"])
