"""The pitch-tracker evaluation (offline_train.evaluation.pitch_trackers): metrics with known answers, the
engine's 60 fps grid, the causal framing of swift-f0 (it reads nothing past its look-ahead), and an accuracy
floor on real violin measured with swift-f0."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
import soundfile as sf
from conftest import data_dir

from offline_train.evaluation import pitch_trackers as P

HAVE_SWIFT = importlib.util.find_spec("swift_f0") is not None
needs_swift = pytest.mark.skipif(not HAVE_SWIFT, reason="swift-f0 is not installed: pip install swift-f0")


def tone(f0_hz, seconds: float, sr: int = P.SR, amp: float = 0.3, harmonics: int = 8) -> np.ndarray:
    """A harmonic tone (1/k amplitudes); ``f0_hz`` may be a per-sample array (a glide)."""
    n = int(round(seconds * sr))
    f = np.broadcast_to(np.asarray(f0_hz, dtype=np.float64), (n,))
    phase = 2 * np.pi * np.cumsum(f) / sr
    x = sum(np.sin(k * phase) / k for k in range(1, harmonics + 1))
    return (amp * x / np.max(np.abs(x))).astype(np.float32)


# ---------------------------------------------------------------------------------------------------- metrics


def test_classify_counts_octaves_and_the_50_cent_edge():
    err = np.array([0.0, 49, -49, 51, -51, 1200, -1200, 1249, 1151, 2400, 700, 99, np.nan], dtype=float)
    v = P.classify(err)
    assert v["correct"].tolist() == [1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
    assert v["octave"].tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0]
    assert v["chroma"].tolist() == [1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0]
    # gross: more than a semitone off, or no pitch at all
    assert v["gross"].tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 1]


def test_cents_of_unvoiced_frames_are_nan():
    c = P.cents([440.0, 0.0, 880.0, np.nan], [440.0, 440.0, 0.0, 440.0])
    assert c[0] == 0.0 and np.isnan(c[1:]).all()
    assert P.cents(440.0 * 2 ** (49 / 1200), 440.0) == pytest.approx(49.0)


def test_phrase_metrics_on_a_known_case():
    ref = np.array([200.0] * 10 + [0.0] * 4)
    up49, up51 = 200 * 2 ** (49 / 1200), 200 * 2 ** (51 / 1200)
    # 5 right, one 49 cents sharp (right), one 51 cents sharp (wrong, not gross), 2 an octave up, 1 no pitch;
    # then 4 reference-unvoiced frames
    pitch = np.array([200, 200, 200, 200, 200, up49, up51, 400, 100, 0, 300, 0, 0, 0], dtype=float)
    f0 = pitch.copy()
    f0[[0, 1]] = 0.0  # the tracker calls two right frames unvoiced: raw pitch ignores that, recall does not
    conf = np.array([0.9, 0.8, 0.9, 0.9, 0.9, 0.9, 0.5, 0.2, 0.2, 0.1, 0.9, 0, 0, 0])
    m = P.phrase_metrics(ref, f0, pitch, conf)
    assert m["ref_voiced"] == 10
    assert m["raw_pitch"] == pytest.approx(0.6)
    assert m["raw_chroma"] == pytest.approx(0.8)
    assert m["octave"] == pytest.approx(0.2)
    assert m["gross"] == pytest.approx(0.3)  # the two octaves and the frame without pitch
    assert m["voicing_recall"] == pytest.approx(0.7)  # 9 with pitch, two of them called unvoiced
    assert m["voicing_false_alarm"] == pytest.approx(0.25)  # the 300 Hz frame in the reference's gap
    # the six right frames have confidence >= 0.8, the four wrong ones <= 0.5: perfect separation
    assert m["auc"] == pytest.approx(1.0)


def test_roc_auc_known_values():
    assert P.roc_auc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert P.roc_auc([1, 2, 3], [1, 0, 0]) == 0.0
    assert P.roc_auc([0.5, 0.5, 0.5, 0.5], [1, 0, 1, 0]) == 0.5
    assert np.isnan(P.roc_auc([0.1, 0.2], [1, 1]))


def test_threshold_sweep():
    ref = np.array([100.0, 100.0, 100.0, 100.0, 0.0, 0.0])
    pitch = np.array([100.0, 100.0, 200.0, 100.0, 100.0, 100.0])
    conf = np.array([0.9, 0.6, 0.7, 0.2, 0.8, 0.1])
    rows = {r["threshold"]: r for r in P.threshold_sweep(ref, pitch, conf, (0.5, 0.8))}
    assert rows[0.5]["recall"] == pytest.approx(0.75)
    assert rows[0.5]["precision"] == pytest.approx(2 / 3)
    assert rows[0.5]["false_alarm"] == pytest.approx(0.5)
    assert rows[0.8]["recall"] == pytest.approx(0.25) and rows[0.8]["precision"] == 1.0


def test_note_scores_and_silence():
    x = np.concatenate([np.zeros(P.SR // 2, np.float32), tone(440.0, 1.0), np.zeros(P.SR // 2, np.float32)])
    grid = P.grid_times(len(x))
    silent = P.silence_frames(x, grid)
    assert silent[:20].all() and silent[-20:].all()
    assert not silent[40:80].any()  # the middle of the note
    note = ~silent
    f0 = np.where(note, 440.0, 0.0)
    f0[np.flatnonzero(note)[:5]] = 880.0  # five octave errors
    f0[np.flatnonzero(note)[5:10]] = 0.0  # five unvoiced note frames
    f0[:3] = 440.0  # three false alarms in the leading silence
    s = P.note_scores(440.0, f0, silent)
    assert s["voiced_frames"] == note.sum() - 5
    assert s["octave_frames"] == 5 and s["in_50c"] == note.sum() - 10
    assert s["note_correct"] and not s["note_octave"]
    assert s["false_alarms"] == 3 and s["silence_frames"] == silent.sum()
    assert s["deviation_cents"] == pytest.approx(0.0)
    wrong = P.note_scores(220.0, np.where(note, 440.0, 0.0), silent)
    assert wrong["note_octave"] and not wrong["note_correct"] and wrong["in_50c"] == 0


# ------------------------------------------------------------------------------------------ the engine grid


def test_grid_is_the_engine_frame_end():
    g = P.grid_times(P.SR + P.HOP - 1)  # one sample short of frame 61
    assert P.HOP == 400 and len(g) == 60
    assert g[0] == pytest.approx(400 / 24_000) and g[-1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        P.grid_times(48_000, sr=48_000)


def test_resample_f0_interpolates_in_cents_and_keeps_gaps():
    hop = 256 / 44_100
    times = np.array([0, 1, 2, 3, 7, 8]) * hop  # voiced frames only; 4..6 missing = unvoiced
    f0 = np.array([200.0, 400.0, 400.0, 400.0, 300.0, 300.0])
    grid = np.array([0.5 * hop, 1.5 * hop, 5 * hop, 3.6 * hop, 8.4 * hop, 9.0 * hop, -0.3 * hop])
    out = P.resample_f0(times, f0, grid, 1.5 * hop)
    assert out[0] == pytest.approx(200 * np.sqrt(2))  # half way between 200 and 400 Hz in cents
    assert out[1] == pytest.approx(400.0)
    assert out[2] == 0.0  # inside the gap
    assert out[3] == pytest.approx(400.0)  # 0.6 hop past the last voiced frame: nearest within 0.75 hop
    assert out[4] == pytest.approx(300.0)
    assert out[5] == 0.0 and out[6] == pytest.approx(200.0)


def test_to_grid_never_blends_voiced_with_unvoiced():
    times = np.arange(10) * 0.01
    f0 = np.array([0, 0, 220, 220, 220, 0, 0, 330, 330, 0], dtype=float)
    tr = P.Track(times, f0, (f0 > 0).astype(float), f0)
    g = P.to_grid(tr, np.array([0.014, 0.016, 0.025, 0.055, 0.075, 0.0449, 0.0549]))
    assert g.f0_hz.tolist() == pytest.approx([0.0, 220.0, 220.0, 0.0, 330.0, 220.0, 0.0])
    assert g.confidence[2] == pytest.approx(1.0) and g.confidence[3] == 0.0


def test_resampler_24_to_16_khz():
    r = P.Resample24to16()
    x = np.sin(2 * np.pi * 1000 * np.arange(24_000) / 24_000)
    y = r(x)
    want = np.sin(2 * np.pi * 1000 * np.arange(len(y)) / 16_000)
    assert len(y) == 16_000
    assert np.max(np.abs(y[200:-200] - want[200:-200])) < 2e-3
    z = r(np.sin(2 * np.pi * 9000 * np.arange(24_000) / 24_000))  # above 8 kHz: must not alias back
    assert np.sqrt(np.mean(z[200:-200] ** 2)) < 2e-3


# ------------------------------------------------------------------------------------- the causal framing


@needs_swift
def test_model_constants_match_the_installed_swift_f0():
    import swift_f0.core as core

    assert (core.SAMPLE_RATE, core.HOP, core.FMIN, core.FMAX) == (P.SWIFT_SR, P.SWIFT_HOP, P.SWIFT_FMIN,
                                                                   P.SWIFT_FMAX)
    assert core.SILENCE_PEAK == P.SWIFT_SILENCE_PEAK
    assert P.swift_model_path().is_file()


def _stream(tr: P.CausalSwiftF0, x: np.ndarray, chunk: int = 160) -> dict[int, tuple[float, float]]:
    tr.reset()
    out = {}
    for s in range(0, len(x), chunk):
        for t, p, c in tr.push(x[s: s + chunk]):
            out[t] = (p, c)
    return out


@needs_swift
@pytest.mark.parametrize("lookahead_ms,pad", [(0, "silence"), (25, "silence"), (25, "mirror"), (50, "none")])
def test_causal_frame_reads_nothing_past_its_lookahead(lookahead_ms, pad):
    tr = P.CausalSwiftF0(lookahead_ms, pad)
    t = 30
    end = (t + 1) * P.HOP + tr.lookahead  # the first sample frame t may not read
    a = tone(330.0, 0.8)
    rng = np.random.default_rng(1)
    b = a.copy()
    b[end:] = tone(523.0, 0.8)[end:] + 0.05 * rng.standard_normal(len(a) - end).astype(np.float32)
    c = a.copy()
    c[end - 300: end] = 0.0  # the last allowed samples: frame t must hear them
    fa, fb, fc = _stream(tr, a), _stream(tr, b), _stream(tr, c)
    assert fa[t] == fb[t]  # bit-identical: nothing at or after `end` was read
    assert all(fa[k] == fb[k] for k in range(t))
    assert fa[t] != fc[t]
    # and frame t comes out the moment sample `end - 1` arrives, not before
    tr.reset()
    early = [f for f, _, _ in tr.push(a[: end - 1])]
    assert early[-1] == t - 1
    assert [f for f, _, _ in tr.push(a[end - 1: end])] == [t]


@needs_swift
def test_causal_framing_centres_the_model_frame_on_the_engine_frame_end():
    """With the model's whole reach as look-ahead the causal frame is the offline frame at that instant."""
    glide = 220.0 * 2 ** np.linspace(0, 1.5, P.SR)  # 1.5 octaves per second: a hop off is ~29 cents off
    x = tone(glide, 1.0)
    import swift_f0

    off = swift_f0.SwiftF0(threads=1).detect(x, P.SR)
    tr = P.CausalSwiftF0(176.0, "silence")  # 2816 samples at 16 kHz
    got = tr.track(x, P.SR)
    for t in (23, 47):  # engine frame ends 0.4 s and 0.8 s = offline frames 25 and 50
        k = int(round(got.times[t] / 0.016))
        assert abs(got.times[t] - off.timestamps[k]) < 1e-9
        assert abs(P.cents(got.pitch_hz[t], off.pitch_hz[k])) < 3.0
        assert abs(got.confidence[t] - off.confidence[k]) < 0.02


@needs_swift
def test_causal_track_has_one_frame_per_engine_frame_and_hears_a_tone():
    x = tone(440.0, 1.0)
    tr = P.CausalSwiftF0(25.0, "silence")
    got = tr.track(x, P.SR)
    assert len(got.times) == len(P.grid_times(len(x))) == 60
    assert np.allclose(got.times, P.grid_times(len(x)))
    mid = got.f0_hz[15:45]
    assert (np.abs(P.cents(mid, 440.0)) < 20).all()


def test_causal_framing_rejects_bad_settings():
    with pytest.raises(ValueError):
        P.CausalSwiftF0(25.0, "reflect")
    with pytest.raises(ValueError):
        P.CausalSwiftF0(0.01)  # not a whole number of 24 kHz samples
    with pytest.raises(ValueError):
        P.CausalSwiftF0(0.0, sample_rate=48_000)


# ---------------------------------------------------------------------------------------- missing packages


def test_missing_tracker_package_is_one_clear_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "swift_f0", None)  # import swift_f0 -> ImportError
    with pytest.raises(P.TrackerUnavailable, match="pip install swift-f0"):
        P.SwiftOffline().load()
    assert P.main(["--trackers", "swift", "--data", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "pip install swift-f0" in err and "Traceback" not in err


def test_unknown_tracker_name():
    with pytest.raises(ValueError, match="unknown tracker"):
        P.make_tracker("yin")
    assert [t.name for t in P.make_tracker("swift-causal@25/mirror")] == ["swift-causal@25ms/mirror"]
    assert len(P.make_tracker("swift-causal", (0.0, 50.0), ("silence", "none"))) == 4


# --------------------------------------------------------------------------------------------- end to end


@needs_swift
def test_cli_on_a_synthetic_data_root(tmp_path, capsys):
    coler = tmp_path / "real" / "coler2011_violin"
    iowa = tmp_path / "real" / "iowa_violin"
    coler.mkdir(parents=True)
    iowa.mkdir(parents=True)
    sr = 44_100
    x = tone(392.0, 1.5, sr=sr)
    sf.write(coler / "violin_1.flac", x, sr)
    times = np.arange(20, 240) * 256 / sr
    (coler / "violin_1.f0.csv").write_bytes(b"".join(b"%.9f,%.3f\r\n" % (t, 392.0) for t in times))
    gap = np.zeros(sr // 2, np.float32)
    note = np.concatenate([gap, tone(659.26, 1.0, sr=sr), gap])
    sf.write(iowa / "violin_arco_ff_sulE_E5.flac", note, sr)
    (iowa / "notes.csv").write_text("file,string,note,midi,dynamic,articulation,seconds,sample_rate\n"
                                    "violin_arco_ff_sulE_E5.flac,E,E5,76,ff,arco,2.0,44100\n")
    out = tmp_path / "out.json"
    assert P.main(["--data", str(tmp_path), "--trackers", "swift,swift-causal@25/silence", "--no-progress",
                   "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Coler2011 phrases" in text and "Iowa notes" in text and "Cost" in text
    import json

    res = json.loads(out.read_text())
    for name in ("swift", "swift-causal@25ms/silence"):
        assert res[name]["coler"]["pooled"]["raw_pitch"] > 0.95
        assert res[name]["iowa"]["summary"]["notes_correct"] == 1
        assert res[name]["iowa"]["summary"]["silence_false_alarm"] == 0.0
    assert res["swift-causal@25ms/silence"]["frame_ms_mean"] > 0


# ------------------------------------------------------------------------------------------------ real data

# Floors measured with swift-f0 0.3.0 on this data: phrase 1 scores 97.8 % (offline) and 97.5 % (causal,
# 25 ms, silence) raw pitch accuracy against the Coler reference, 0.0 % / 0.4 % octave errors, 98.9 % /
# 99.3 % voicing recall; on the two Iowa notes every voiced frame is within 50 cents, 70-85 % of the note's
# frames (RMS above -50 dB of its peak, decay included) are voiced, and no silent frame is.
COLER_FLOOR = 0.95
IOWA_NOTES = ("violin_arco_ff_sulG_G3", "violin_arco_ff_sulA_A5")


@needs_swift
def test_swift_f0_accuracy_floor_on_real_violin():
    coler = data_dir("real/coler2011_violin")
    iowa = data_dir("real/iowa_violin")
    x = P.load_audio(coler / "violin_1.flac")
    grid = P.grid_times(len(x))
    ref = P.reference_on_grid(*P.read_reference(coler / "violin_1.f0.csv"), grid)
    notes = {n["name"]: n for n in P.iowa_notes(iowa.parents[1])}
    for tr in (P.SwiftOffline(), P.CausalSwiftF0(25.0, "silence")):
        tr.load()
        g = P.to_grid(tr(x, P.SR), grid)
        m = P.phrase_metrics(ref, g.f0_hz, g.pitch_hz, g.confidence)
        assert m["raw_pitch"] >= COLER_FLOOR, (tr.name, m)
        assert m["octave"] <= 0.01 and m["voicing_recall"] >= 0.95, (tr.name, m)
        for name in IOWA_NOTES:
            y = P.load_audio(notes[name]["audio"])
            ng = P.grid_times(len(y))
            s = P.note_scores(float(P.midi_hz(notes[name]["midi"])), P.to_grid(tr(y, P.SR), ng).f0_hz,
                              P.silence_frames(y, ng))
            assert s["note_correct"], (tr.name, name, s)
            assert s["in_50c"] >= 0.98 * s["voiced_frames"] > 0, (tr.name, name, s)
            assert s["voiced_frames"] >= 0.6 * s["note_frames"], (tr.name, name, s)
            assert s["false_alarms"] <= 0.02 * max(s["silence_frames"], 1), (tr.name, name, s)
