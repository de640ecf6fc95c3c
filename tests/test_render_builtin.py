"""Built-in violin synth and the shared stroke/pitch/level reading of a Performance."""

from __future__ import annotations

import time

import librosa
import numpy as np
import pytest
from audio_checks import SR, f0_track, frame_db, note, perf, power_db, seg

from models import labels as L
from offline_train.dataset.render import (
    BOW_CHANGE_DIP_DB,
    BOW_TILT_DB,
    BOW_TILT_FULL_S,
    DOWN_ACCENT_DB,
    DOWN_ACCENT_S,
    PEAK_DBFS,
    RenderError,
    available_sounds,
    dynamics_db,
    nominal_track,
    render,
    strokes,
    vibrato_track,
)
from offline_train.dataset.render.builtin import BUILTIN_SOUNDS, render_builtin
from offline_train.dataset.score import Performance, PieceError


def centroid(x: np.ndarray) -> float:
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    f = np.fft.rfftfreq(len(x), 1 / SR)
    return float(np.sum(f * spec) / np.sum(spec))




@pytest.fixture
def scale() -> Performance:
    pitches = [69, 71, 74, 76]
    ns = [note(p, 0.2 + 0.5 * i, 0.65 + 0.5 * i, new_stroke=i % 2 == 0) for i, p in enumerate(pitches)]
    return perf(ns, 2.6)


@pytest.fixture
def gapped() -> Performance:
    return perf([note(69, 0.2, 0.8), note(74, 2.0, 2.6, velocity=0.4)], 3.2)


# --- shared reading of the performance -----------------------------------------------------------------
def test_strokes_group_slurs_and_flag_bow_changes(scale: Performance) -> None:
    st = strokes(scale)
    assert [s.notes for s in st] == [(0, 1), (2, 3)]
    assert [s.bow_change_after for s in st] == [True, False]
    assert [s.serial for s in st] == [0, 1]


def test_strokes_voices_of_double_stops_and_pizz() -> None:
    ns = [note(67, 0.1, 0.5, chord=1), note(76, 0.1, 0.5, chord=1), note(74, 0.5, 0.9, new_stroke=False),
          note(69, 1.0, 1.2, pizz=True), note(71, 1.2, 1.4, pizz=True, new_stroke=False)]
    st = strokes(perf(ns, 1.6))
    by_notes = {s.notes: s for s in st}
    assert by_notes[(1, 2)].voice == 0  # the top note of the chord continues in the slur
    assert by_notes[(0,)].voice == 1
    assert by_notes[(3,)].pizz and by_notes[(4,)].pizz  # pizzicato never slurs


def test_reattack_after_a_rest_is_not_a_bow_change(gapped: Performance) -> None:
    first, second = strokes(gapped)
    assert not first.bow_change_after and first.end == 0.8 and second.serial == 1


def test_overlapping_strokes_of_one_voice_are_cut() -> None:
    first, _ = strokes(perf([note(69, 0.1, 0.6), note(71, 0.5, 0.9)], 1.2))
    assert first.end == 0.5 and first.bow_change_after


def test_slur_after_long_gap_starts_new_stroke() -> None:
    st = strokes(perf([note(69, 0.1, 0.4), note(71, 1.0, 1.3, new_stroke=False)], 1.5))
    assert len(st) == 2


def test_pitch_tracks_glide_and_vibrato_follow_fields() -> None:
    p = perf([note(69, 0.0, 1.0, vibrato_rate=6.0, vibrato_depth=0.3, vibrato_onset=0.2),
              note(71, 1.0, 2.0, new_stroke=False)], 2.5)
    (st,) = strokes(p)
    t = np.arange(0, 2.0, 1 / 1000)
    nom = nominal_track(p, st, t)
    assert nom[500] == 69 and nom[1500] == 71 and 69 < nom[1000] < 71
    vib = vibrato_track(p, st, t)
    assert np.all(vib[:200] == 0) and np.all(vib[1000:] == 0)
    assert 0.28 < np.max(np.abs(vib[400:950])) <= 0.3
    spec = np.abs(np.fft.rfft(vib, 8000))
    assert abs(np.fft.rfftfreq(8000, 1 / 1000)[np.argmax(spec)] - 6.0) < 0.2


def test_dynamics_dip_before_bow_change(scale: Performance) -> None:
    st = strokes(scale)[0]
    t = np.array([st.end - 0.2, st.end])
    d = dynamics_db(scale, st, t)
    span = st.end - st.start
    tilt = BOW_TILT_DB * min(1.0, span / BOW_TILT_FULL_S) * 0.2 / span  # the bow direction's own slope
    down = scale.notes[st.notes[0]].bow == L.DOWN
    accent = DOWN_ACCENT_DB * np.exp(-(t - st.start) / DOWN_ACCENT_S) if down else np.zeros(2)
    expected = BOW_CHANGE_DIP_DB + (tilt if down else -tilt) + accent[0] - accent[1]
    assert d[0] - d[1] == pytest.approx(expected, abs=1e-6)


def test_down_bows_fade_and_up_bows_grow() -> None:
    """A real violin's down bow starts heavy at the frog and fades; an up bow grows towards the frog."""
    t = np.linspace(0.1, 1.3, 200)
    levels = {}
    for bow in (L.DOWN, L.UP):
        p = perf([note(69, 0.1, 1.3, bow=bow)], 1.6)
        levels[bow] = dynamics_db(p, strokes(p)[0], t)
    assert levels[L.DOWN][5] - levels[L.DOWN][-5] > 2.0
    assert levels[L.UP][-5] - levels[L.UP][5] > 2.0
    assert levels[L.DOWN][0] > levels[L.UP][0] + 2.0  # the heavier down-bow attack


# --- output contract ---------------------------------------------------------------------------------
@pytest.mark.parametrize("sound", list(BUILTIN_SOUNDS))
def test_length_dtype_peak(scale: Performance, sound: str) -> None:
    x = render(scale, sound)
    assert x.dtype == np.float32 and x.shape == (round(scale.duration * SR),)
    assert np.all(np.isfinite(x))
    assert np.max(np.abs(x)) == pytest.approx(10 ** (PEAK_DBFS / 20), rel=1e-4)


def test_other_rate_and_silent_performance(scale: Performance) -> None:
    assert render_builtin(scale, "builtin:warm", sr=16_000).shape == (round(scale.duration * 16_000),)
    x = render_builtin(perf([], 1.0), "builtin:warm")
    assert x.shape == (SR,) and not np.any(x)


def test_silence_outside_notes(gapped: Performance) -> None:
    x = render(gapped, "builtin:warm")
    during = power_db(seg(x, 0.3, 0.7))
    assert not np.any(seg(x, 0.0, 0.19))  # nothing before the first note
    assert power_db(seg(x, 0.8 + 0.3, 1.95)) < during - 60  # after a release tail of 0.3 s
    assert power_db(seg(x, 2.1, 2.5)) > during - 20  # the second (softer) note sounds


@pytest.mark.parametrize("pitch", [62, 69, 81])
def test_fundamental_matches_pitch(pitch: int) -> None:
    x = render(perf([note(pitch, 0.1, 1.6)], 1.8), "builtin:bright")
    f0 = np.median(f0_track(seg(x, 0.4, 1.4)))
    assert f0 == pytest.approx(440.0 * 2 ** ((pitch - 69) / 12), rel=0.01)


def _boundary_dip(x: np.ndarray, boundary: float) -> float:
    """How far (dB) the 10-ms level falls around ``boundary`` below the notes' levels on each side."""
    e = frame_db(x)
    fr = int(boundary * 100)
    plateau = min(np.median(e[fr - 40 : fr - 10]), np.median(e[fr + 15 : fr + 40]))
    return float(plateau - e[fr - 8 : fr + 12].min())


@pytest.mark.parametrize("sound", list(BUILTIN_SOUNDS))
def test_bow_change_audible_slur_smooth(sound: str) -> None:
    def two(new_stroke: bool, second: int = 69) -> np.ndarray:  # notes too short to swell
        return render(perf([note(69, 0.2, 0.75), note(second, 0.75, 1.3, new_stroke=new_stroke)], 1.7), sound)

    reattack, slurred = _boundary_dip(two(True), 0.75), _boundary_dip(two(False), 0.75)
    # (the student's unsteady bow wanders by about a dB even inside a slur)
    assert reattack > 8.0 and reattack > slurred + 6.0
    assert slurred < 2.5
    assert _boundary_dip(two(False, 71), 0.75) < 2.5  # a slur to another pitch is smooth too


def test_vibrato_modulates_f0_at_the_notes_rate() -> None:
    def track(depth: float) -> np.ndarray:
        x = render(perf([note(69, 0.1, 3.1, vibrato_rate=5.5, vibrato_depth=depth, vibrato_onset=0.4)], 3.3),
                   "builtin:warm")
        return 1200 * np.log2(f0_track(x) / 440.0)

    cents = track(0.3)
    flat = cents[25:45]  # 0.25-0.45 s: before the vibrato onset (0.5 s)
    body = cents[80:300]
    assert np.std(flat) < 3 and np.std(track(0.0)[80:300]) < 3
    spec = np.abs(np.fft.rfft((body - body.mean()) * np.hanning(len(body)), 4096))
    rate = np.fft.rfftfreq(4096, 0.01)[np.argmax(spec)]
    assert rate == pytest.approx(5.5, abs=0.25)
    assert np.percentile(np.abs(body - body.mean()), 99) == pytest.approx(30.0, rel=0.25)


def test_string_colour_g_dark_e_bright() -> None:
    def c(pitch: int, string: int) -> float:
        x = render(perf([note(pitch, 0.1, 1.1, string=string)], 1.2), "builtin:warm")
        return centroid(seg(x, 0.3, 1.0))

    assert c(62, L.G) < 0.85 * c(62, L.D)
    assert c(81, L.E) > 1.1 * c(81, L.A)


def test_pizzicato_decays_bowed_sustains() -> None:
    for pizz, expect_decay in ((True, True), (False, False)):
        x = render(perf([note(69, 0.1, 1.1, pizz=pizz)], 1.3), "builtin:warm")
        drop = power_db(seg(x, 0.15, 0.25)) - power_db(seg(x, 0.8, 0.9))
        assert (drop > 15) if expect_decay else (abs(drop) < 4)


def test_harmonic_is_purer() -> None:
    def high_share(harmonic: int) -> float:
        x = seg(render(perf([note(81, 0.1, 1.1, harmonic=harmonic)], 1.2), "builtin:warm"), 0.3, 1.0)
        spec = np.abs(np.fft.rfft(x)) ** 2
        f = np.fft.rfftfreq(len(x), 1 / SR)
        return float(spec[f > 3000].sum() / spec.sum())

    assert high_share(1) < 0.5 * high_share(0)


def test_double_stop_sounds_both_notes() -> None:
    p = perf([note(67, 0.1, 1.1, chord=3), note(76, 0.1, 1.1, chord=3)], 1.2)
    x = seg(render(p, "builtin:warm"), 0.3, 1.0)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    f = np.fft.rfftfreq(len(x), 1 / SR)

    def peak(hz: float) -> float:
        return float(spec[(f > hz * 0.98) & (f < hz * 1.02)].max())

    floor = np.median(spec[(f > 300) & (f < 1500)])
    assert peak(392.0) > 30 * floor and peak(659.3) > 30 * floor


def test_velocity_sets_level_and_brightness() -> None:
    p = perf([note(69, 0.1, 0.9, velocity=0.25), note(69, 1.2, 2.0, velocity=1.0)], 2.2)
    x = render(p, "builtin:warm")
    soft, loud = seg(x, 0.3, 0.8), seg(x, 1.4, 1.9)
    assert power_db(loud) - power_db(soft) > 12
    assert centroid(loud) > 1.15 * centroid(soft)


def test_bow_noise_throughout_bowed_notes() -> None:
    """Between the partials of a steady note there is noise well above the numerical floor."""
    x = seg(render(perf([note(69, 0.1, 1.1)], 1.2), "builtin:warm"), 0.3, 1.0)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    f = np.fft.rfftfreq(len(x), 1 / SR)
    between = (np.abs(f / 440.0 - np.round(f / 440.0)) > 0.4) & (f > 1000) & (f < 6000)
    partials = spec[(np.abs(f - 2200) < 5)].max()
    assert 1e-7 < spec[between].mean() / partials < 1e-2


def test_sounds_differ_measurably(scale: Performance) -> None:
    spectra = {}
    for s in BUILTIN_SOUNDS:
        x = seg(render(scale, s), 0.2, 2.2)
        spectra[s] = 10 * np.log10(np.abs(librosa.stft(x, n_fft=2048)) ** 2 + 1e-10).mean(axis=1)
    names = list(spectra)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            band = slice(10, 600)  # ~120 Hz .. 7 kHz
            assert np.mean(np.abs(spectra[a][band] - spectra[b][band])) > 1.5, (a, b)


def test_deterministic_and_seeded(scale: Performance) -> None:
    a, b = render(scale, "builtin:student"), render(scale, "builtin:student")
    assert np.array_equal(a, b)
    other = Performance(**{**scale.__dict__, "seed": 7})
    assert not np.array_equal(a, render(other, "builtin:student"))


def test_much_faster_than_real_time() -> None:
    ns = [note(55 + (i * 5) % 26, 0.25 * i, 0.25 * i + 0.24, string=L.G if i % 4 == 0 else L.A,
               new_stroke=i % 3 == 0, vibrato_rate=6.0, vibrato_depth=0.2) for i in range(120)]
    p = perf(ns, 30.5)
    t0 = time.perf_counter()
    render(p, "builtin:warm")
    assert p.duration / (time.perf_counter() - t0) > 10


# --- errors ---------------------------------------------------------------------------------------
def test_errors_name_the_problem(scale: Performance) -> None:
    with pytest.raises(RenderError, match="builtin:nope"):
        render(scale, "builtin:nope")
    with pytest.raises(RenderError, match="unknown sound"):
        render(scale, "piano")
    with pytest.raises(RenderError, match="note 0 starts at 5"):
        render(perf([note(69, 5.0, 5.5)], 2.0), "builtin:warm")
    with pytest.raises(RenderError, match="velocity"):
        render(perf([note(69, 0.1, 0.5, velocity=1.5)], 1.0), "builtin:warm")
    with pytest.raises(RenderError, match="at most 4"):
        render(perf([note(60 + i, 0.1, 0.5, chord=2) for i in range(5)], 1.0), "builtin:warm")
    with pytest.raises(PieceError, match="codes out of range"):
        render(perf([note(69, 0.1, 0.5, string=7)], 1.0), "builtin:warm")
    with pytest.raises(RenderError, match="renderer"):
        available_sounds("csound")
    assert available_sounds("builtin") == list(BUILTIN_SOUNDS)
