"""FluidSynth renderer against the real library and the Debian soundfonts (integration)."""

from __future__ import annotations

import builtins
import os
import sys

import numpy as np
import pytest
from audio_checks import SR, f0_track, frame_db, note, perf, power_db, seg

import offline_train.dataset.render as render_pkg
from models import labels as L
from offline_train.dataset.render import PEAK_DBFS, RenderError, available_sounds, render, strokes
from offline_train.dataset.render import fluidsynth as F
from offline_train.dataset.score import Performance

pytestmark = pytest.mark.integration

MAIN = "fluid:violin"  # FluidR3 Violin 0:40, the reference sound of these tests














@pytest.fixture(scope="module")
def sounds() -> list[str]:
    """Every sound of FLUID_SOUNDS: CI installs their soundfonts (see the Makefile's APT_PACKAGES)."""
    names = available_sounds("fluidsynth")
    missing = sorted({F.FLUID_SOUNDS[s].soundfont for s in F.FLUID_SOUNDS if s not in names})
    assert not missing, (
        f"soundfonts missing: {missing} (Debian fluid-soundfont-gm, timgm6mb-soundfont, "
        "musescore-general-soundfont-small)"
    )
    assert names == F.available_sounds()
    return names


@pytest.fixture
def phrase() -> Performance:
    ns = [note(69, 0.2, 0.6), note(71, 0.6, 1.0, new_stroke=False), note(74, 1.1, 1.5),
          note(67, 1.6, 2.4, chord=1, vibrato_rate=6.0, vibrato_depth=0.2), note(76, 1.6, 2.4, chord=1),
          note(81, 2.5, 2.8, pizz=True)]
    return perf(ns, 3.3)


# --- output contract ---------------------------------------------------------------------------------
def test_every_sound_renders(sounds: list[str], phrase: Performance) -> None:
    for s in sounds:
        x = render(phrase, s)
        assert x.dtype == np.float32 and x.shape == (round(phrase.duration * SR),), s
        assert np.all(np.isfinite(x))
        assert np.max(np.abs(x)) == pytest.approx(10 ** (PEAK_DBFS / 20), rel=1e-4), s


def test_slow_violin_preset_is_in_fluidr3() -> None:
    fs = F.import_fluidsynth()
    synth = fs.Synth(samplerate=float(F.RENDER_SR))
    try:
        sfid = synth.sfload(F.FLUIDR3)
        bank, preset = F.FLUID_SOUNDS["fluid:slow-violin"][1:]
        assert synth.sfpreset_name(sfid, bank, preset) == "Slow Violin"
        assert synth.sfpreset_name(sfid, F.PIZZ_BANK, F.PIZZ_PRESET) is not None
    finally:
        synth.delete()


def test_deterministic(phrase: Performance) -> None:
    assert np.array_equal(render(phrase, MAIN), render(phrase, MAIN))


def test_other_output_rate(phrase: Performance) -> None:
    assert render(phrase, MAIN, sr=16_000).shape == (round(phrase.duration * 16_000),)


def test_silence_outside_notes() -> None:
    x = render(perf([note(69, 0.3, 0.9), note(74, 2.0, 2.5)], 3.0), MAIN)
    during = power_db(seg(x, 0.5, 0.85))
    assert power_db(seg(x, 0.0, 0.28)) < during - 80
    assert power_db(seg(x, 0.9 + 0.3, 1.95)) < during - 40  # after a release tail of 0.3 s
    assert power_db(seg(x, 2.1, 2.45)) > during - 15


@pytest.mark.parametrize("sound", [MAIN, "fluid:timgm-violin", "fluid:musescore-violin"])
@pytest.mark.parametrize("pitch", [62, 69, 81])
def test_fundamental_matches_pitch(sounds: list[str], sound: str, pitch: int) -> None:
    x = render(perf([note(pitch, 0.1, 1.6)], 1.8), sound)
    f0 = np.median(f0_track(seg(x, 0.4, 1.4)))
    assert f0 == pytest.approx(440.0 * 2 ** ((pitch - 69) / 12), rel=0.01)


# --- articulation ---------------------------------------------------------------------------------
def _boundary_dip(x: np.ndarray, boundary: float) -> float:
    e = frame_db(x)
    fr = int(boundary * 100)
    plateau = min(np.median(e[fr - 25 : fr - 8]), np.median(e[fr + 20 : fr + 40]))
    return float(plateau - e[fr - 6 : fr + 15].min())


@pytest.mark.parametrize("sound", list(F.FLUID_SOUNDS))
def test_bow_change_audible_slur_smooth(
    sounds: list[str], sound: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(render_pkg, "SWELL_DB", 0.0)  # compare articulation alone

    def two(new_stroke: bool, second: int = 69) -> np.ndarray:
        return render(perf([note(69, 0.2, 0.75), note(second, 0.75, 1.3, new_stroke=new_stroke)], 1.7), sound)

    # the samples are recordings whose level moves by a few dB on its own: compare with one held note
    held = _boundary_dip(render(perf([note(69, 0.2, 1.3)], 1.7), sound), 0.75)
    reattack, slurred = _boundary_dip(two(True), 0.75), _boundary_dip(two(False), 0.75)
    assert reattack > held + 6.0
    assert slurred < held + 0.5
    assert _boundary_dip(two(False, 71), 0.75) < held + 1.0  # by pitch bend: the sample keeps playing
    # a large slurred interval (a new key, legato note-on) dips clearly less than a re-attack to it
    assert _boundary_dip(two(False, 76), 0.75) < _boundary_dip(two(True, 76), 0.75) - 3.0


def test_slur_events_bend_small_intervals_and_overlap_large_ones() -> None:
    slur = {"new_stroke": False}
    p = perf([note(69, 0.1, 0.5), note(71, 0.5, 0.9, **slur), note(79, 0.9, 1.3, **slur)], 1.5)
    (st,) = strokes(p)
    ev = F._stroke_events(p, st, channel=0, off_time=st.end)
    ons = [(t, a) for t, kind, _, a, _ in ev if kind == F._NOTE_ON]
    offs = [(t, a) for t, kind, _, a, _ in ev if kind == F._NOTE_OFF]
    assert ons == [(0.1, 69), (0.9, 79)]  # 71 is a bend of +2 from 69; 79 is a new key
    assert offs == [(pytest.approx(0.9 + F.LEGATO_OVERLAP_S), 69), (1.3, 79)]  # note-on before note-off
    bends = sorted((t, a) for t, kind, _, a, _ in ev if kind == F._BEND)
    before_79 = [a for t, a in bends if t < 0.9]
    assert before_79[0] == 0 and before_79[-1] == round(2 / F.BEND_RANGE_ST * F.BEND_MAX)  # +2 semitones
    assert [a for t, a in bends if t >= 0.9][0] == 0  # the new key starts unbent


def test_expression_swells_on_long_notes_and_dips_before_bow_change() -> None:
    p = perf([note(69, 0.1, 2.1, bow=L.UP), note(69, 2.1, 2.5)], 2.8)  # up: no down-bow accent at the start
    st = strokes(p)[0]
    ev = [(t, v) for t, kind, _, a, v in F._stroke_events(p, st, 0, st.end) if kind == F._CONTROL and a == 11]
    t = np.array([e[0] for e in ev])
    v = np.array([e[1] for e in ev])
    start, mid, end = v[0], v[np.argmin(np.abs(t - 1.1))], v[-1]
    assert mid > start + 5  # +2.5 dB swell in the middle
    assert end < start - 20  # the bow slows before the change
    assert np.all(v <= 127) and np.all(v >= 1)


def test_velocity_sets_level() -> None:
    x = render(perf([note(69, 0.1, 0.9, velocity=0.25), note(69, 1.2, 2.0, velocity=1.0)], 2.4), MAIN)
    assert power_db(seg(x, 1.4, 1.9)) - power_db(seg(x, 0.3, 0.8)) > 10


def test_vibrato_follows_the_notes_rate() -> None:
    """The FluidR3 samples carry their recording's own ~6 Hz vibrato; ours at 4.5 Hz stands out of it."""

    def mod_spectrum(depth: float) -> tuple[np.ndarray, np.ndarray]:
        p = perf([note(69, 0.1, 3.1, vibrato_rate=4.5, vibrato_depth=depth, vibrato_onset=0.3)], 3.3)
        cents = 1200 * np.log2(f0_track(render(p, MAIN))[70:290] / 440.0)
        spec = np.abs(np.fft.rfft((cents - cents.mean()) * np.hanning(len(cents)), 4096))
        return np.fft.rfftfreq(4096, 0.01), spec

    f, with_vib = mod_spectrum(0.3)
    _, without = mod_spectrum(0.0)
    above_2hz = f > 2.0  # (the slow drift of the samples' pitch is not vibrato)
    assert f[above_2hz][np.argmax(with_vib[above_2hz])] == pytest.approx(4.5, abs=0.3)
    at = np.argmin(np.abs(f - 4.5))
    assert with_vib[at] > 4 * without[at]


def test_pizzicato_decays() -> None:
    x = render(perf([note(69, 0.1, 1.5, pizz=True)], 1.7), MAIN)
    assert power_db(seg(x, 0.12, 0.25)) - power_db(seg(x, 1.2, 1.4)) > 15


def test_double_stop_sounds_both_notes() -> None:
    x = seg(render(perf([note(67, 0.1, 1.1, chord=2), note(76, 0.1, 1.1, chord=2)], 1.3), MAIN), 0.3, 1.0)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    f = np.fft.rfftfreq(len(x), 1 / SR)
    floor = np.median(spec[(f > 300) & (f < 1500)])
    for hz in (392.0, 659.3):
        assert spec[(f > hz * 0.98) & (f < hz * 1.02)].max() > 30 * floor


def test_int16_readout_matches_float_readout(phrase: Performance, monkeypatch: pytest.MonkeyPatch) -> None:
    ref = render(phrase, MAIN)
    real = F._c_function
    monkeypatch.setattr(F, "_c_function", lambda lib, name, *a: None if name == "fluid_synth_write_float"
                        else real(lib, name, *a))
    x = render(phrase, MAIN)
    assert np.max(np.abs(x - ref)) < 2e-3 and not np.array_equal(x, ref)


# --- errors ---------------------------------------------------------------------------------------
def test_missing_soundfont_names_the_path(phrase: Performance, monkeypatch: pytest.MonkeyPatch,
                                          tmp_path: os.PathLike) -> None:
    missing = os.path.join(str(tmp_path), "no_such_font.sf2")
    monkeypatch.setitem(F.FLUID_SOUNDS, "fluid:gone", F.FluidSound(missing, 0, 40))
    with pytest.raises(RenderError, match="no_such_font.sf2"):
        render(phrase, "fluid:gone")
    assert "fluid:gone" not in available_sounds("fluidsynth")


def test_missing_preset_names_it(phrase: Performance, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(F.FLUID_SOUNDS, "fluid:bank9", F.FluidSound(F.TIMGM, 9, 40))
    with pytest.raises(RenderError, match="bank 9 program 40"):
        render(phrase, "fluid:bank9")


def test_missing_library_says_what_to_install(phrase: Performance, monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_library(name, *args, **kwargs):
        if name == "fluidsynth":
            raise ImportError("Couldn't find the FluidSynth library.")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "fluidsynth", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_library)
    with pytest.raises(RenderError, match="libfluidsynth3") as err:
        render(phrase, MAIN)
    assert "pyfluidsynth" in str(err.value) and "could not be loaded" in str(err.value)
    assert available_sounds("fluidsynth") == []
    assert available_sounds() == available_sounds("builtin")


def test_missing_module_says_what_to_install(phrase: Performance, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "fluidsynth", None)  # import fails with ModuleNotFoundError
    with pytest.raises(RenderError, match="pip install pyfluidsynth"):
        render(phrase, MAIN)


def test_unknown_sound_lists_the_choices(phrase: Performance) -> None:
    with pytest.raises(RenderError, match="fluid:violin"):
        render(phrase, "fluid:cello")
