"""The real-note sampler: string truth, pitch, articulations, loops, dynamics, held-out notes.

Most tests run on a tiny synthetic library written to a temporary folder in the
Iowa layout (``notes.csv`` + FLAC files): each "recording" is a harmonic tone with
its own string colour, a slow pitch drift (so that a loop cut without care
clicks), a slow crescendo, an attack and a release, and is deliberately
mistuned (``DETUNE_CENTS``) so that pitch is only right if the sampler measures
it. The tests marked with the real library skip without ``DATA/real``.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from audio_checks import SR, f0_track, frame_db, note, perf, power_db, seg
from conftest import data_dir

from models import labels as L
from offline_train.dataset.render import (
    PEAK_DBFS,
    RenderError,
    available_sounds,
    dynamics_db,
    render,
    strokes,
)
from offline_train.dataset.render import sampler as S
from offline_train.dataset.render.holdout import HoldoutError, resolve_holdout
from offline_train.dataset.score import Performance

FILE_SR = 44_100
DETUNE_CENTS = 35.0  # every synthetic recording is this sharp of its nominal pitch
# nominal pitches per string of the synthetic library (three per string: every-3 holds out the middle one)
LIB_NOTES = {"G": (55, 58, 61), "D": (62, 65, 68), "A": (69, 72, 75), "E": (76, 80, 84)}
STRING_TILT = {"G": 1.8, "D": 1.5, "A": 1.3, "E": 1.1}  # harmonic k has amplitude k^-tilt: G darkest


def synth_recording(midi: int, tilt: float, seed: int, dur: float = 1.4) -> np.ndarray:
    """A bowed-note stand-in: 60-ms attack, 1 dB crescendo, 150-ms release, ±4 cents drift, partials whose
    phases wander (a random walk), bow noise."""
    rng = np.random.default_rng(seed)
    n = int(dur * FILE_SR)
    t = np.arange(n) / FILE_SR
    f0 = 440.0 * 2 ** ((midi - 69) / 12) * 2 ** (DETUNE_CENTS / 1200)
    drift = 0.04 / 12 * np.sin(2 * np.pi * 0.9 * t + rng.uniform(0, 6))
    phase = 2 * np.pi * np.cumsum(f0 * 2**drift) / FILE_SR
    x = np.zeros(n)
    knots = np.arange(0, n + 2205, 2205)  # each partial's phase wanders (the waveform evolves, as bowed)
    for k in range(1, 30):
        if k * f0 > 0.45 * FILE_SR:
            break
        wander = np.interp(np.arange(n), knots, np.cumsum(rng.normal(0, 0.4, len(knots))))
        x += k**-tilt * np.sin(k * phase + wander + rng.uniform(0, 6))
    x += 0.003 * rng.standard_normal(n)
    env = np.clip(t / 0.06, 0, 1) * 10 ** (t / dur / 20) * np.clip((dur - t) / 0.15, 0, 1)
    lead = np.zeros(int(0.03 * FILE_SR))  # leading silence the sampler must trim
    return np.concatenate([lead, 0.3 * x * env / np.max(np.abs(x))])


def write_library(root: Path, notes: Mapping[str, tuple[int, ...]] = LIB_NOTES) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for s, pitches in notes.items():
        for i, m in enumerate(pitches):
            name = f"synth_{s}_{m}.flac"
            x = synth_recording(m, STRING_TILT[s], seed=m * 7 + i)
            sf.write(root / name, x.astype(np.float32), FILE_SR)
            rows.append([name, s, f"n{m}", m, "ff", "arco", f"{len(x) / FILE_SR:.3f}", FILE_SR])
    with open(root / "notes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(S.CSV_COLUMNS)
        w.writerows(rows)
    return root


@pytest.fixture(scope="module")
def lib_dir(tmp_path_factory) -> Path:
    return write_library(tmp_path_factory.mktemp("iowa") / "iowa_violin")


@pytest.fixture(scope="module")
def lib(lib_dir) -> S.SampleLibrary:
    return S.SampleLibrary(lib_dir, holdout="none")


def string_of(file: str) -> int:
    return S.STRING_CODES[file.split("_")[1]]


def cents_off(x: np.ndarray, midi: float, t0: float, t1: float) -> float:
    f0 = f0_track(seg(x, t0, t1))
    return float(np.median(1200 * np.log2(f0 / (440 * 2 ** ((midi - 69) / 12)))))


def boundary_dip(x: np.ndarray, boundary: float) -> float:
    """How far (dB) the 10-ms level falls around ``boundary`` below the notes' levels on each side."""
    e = frame_db(x)
    fr = int(boundary * 100)
    plateau = min(np.median(e[fr - 40 : fr - 10]), np.median(e[fr + 15 : fr + 40]))
    return float(plateau - e[fr - 8 : fr + 12].min())


# --- string truth and sample choice -------------------------------------------------------------------
def test_every_note_is_played_from_its_own_string(lib) -> None:
    """The same pitches on different strings use only that string's recordings (nearest by pitch)."""
    ns = [note(69, 0.1, 0.5, string=L.G), note(69, 0.6, 1.0, string=L.D), note(69, 1.1, 1.5, string=L.A),
          note(76, 1.6, 2.0, string=L.A), note(76, 2.1, 2.5, string=L.E), note(64, 2.6, 3.0, string=L.D),
          note(66, 3.1, 3.5, string=L.D, new_stroke=False), note(79, 3.6, 4.0, string=L.E)]
    p = perf(ns, 4.3)
    info: dict = {}
    render(p, "sampler:iowa", library=lib, info=info)
    assert [string_of(f) for f in info["note_files"]] == [n.string for n in ns]
    assert info["note_files"][0] == "synth_G_61.flac"  # beyond the G samples: the nearest (highest) one
    assert info["note_files"][1] == "synth_D_68.flac"
    assert info["note_files"][3] == "synth_A_75.flac"
    assert info["note_files"][4] == "synth_E_76.flac"
    assert info["note_files"][5] == "synth_D_65.flac"  # a tie (62 / 65 … 64: 65 nearer)
    assert info["files"] == sorted(set(info["note_files"]))


def test_ties_and_out_of_range_choices(lib) -> None:
    assert lib.choose(L.A, 70.5).file == "synth_A_69.flac"  # 1.5 from 69 and from 72: the lower one
    assert lib.choose(L.E, 100).file == "synth_E_84.flac"
    assert lib.choose(L.G, 40).file == "synth_G_55.flac"


def test_double_stop_takes_each_voice_from_its_string(lib) -> None:
    p = perf([note(62, 0.1, 1.0, string=L.D, chord=1, finger=0), note(69, 0.1, 1.0, string=L.A, chord=1,
                                                                       finger=0)], 1.3)
    info: dict = {}
    x = render(p, "sampler:iowa", library=lib, info=info)
    assert [string_of(f) for f in info["note_files"]] == [L.D, L.A]
    spec = np.abs(np.fft.rfft(seg(x, 0.3, 0.9) * np.hanning(int(0.6 * SR))))
    f = np.fft.rfftfreq(int(0.6 * SR), 1 / SR)
    floor = np.median(spec[(f > 200) & (f < 2000)])
    for hz in (293.7, 440.0):
        assert spec[np.abs(f - hz) < 4].max() > 30 * floor


# --- pitch ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("pitch,string", [(55, L.G), (57, L.G), (64, L.D), (70, L.A), (77, L.E), (86, L.E)])
def test_pitch_within_20_cents_of_the_note(lib, pitch: int, string: int) -> None:
    """The recordings are 35 cents sharp: only a sampler that measures them plays in tune."""
    x = render(perf([note(pitch, 0.1, 1.5, string=string)], 1.8), "sampler:iowa", library=lib)
    assert abs(cents_off(x, pitch, 0.4, 1.4)) < 20


def test_slur_glides_to_the_next_pitch(lib) -> None:
    x = render(perf([note(69, 0.1, 0.9), note(71, 0.9, 1.7, new_stroke=False)], 2.0), "sampler:iowa",
               library=lib)
    assert abs(cents_off(x, 69, 0.4, 0.85)) < 20 and abs(cents_off(x, 71, 0.96, 1.6)) < 20


# --- bowing: détaché, legato, staccato, spiccato --------------------------------------------------------
@pytest.mark.parametrize("second,string2", [(69, L.A), (71, L.A), (76, L.E)])
def test_no_reattack_inside_a_slur_reattack_at_a_bow_change(lib, second: int, string2: int) -> None:
    """Slurred: the sustain goes on (same recording, or another string's through a crossfade); a new bow
    re-attacks from the recording's own attack."""
    def two(new_stroke: bool) -> np.ndarray:
        ns = [note(69, 0.2, 0.75, string=L.A), note(second, 0.75, 1.3, string=string2, new_stroke=new_stroke)]
        return render(perf(ns, 1.7), "sampler:iowa", library=lib)

    reattack, slurred = boundary_dip(two(True), 0.75), boundary_dip(two(False), 0.75)
    assert slurred < 2.5
    assert reattack > 8.0 and reattack > slurred + 6.0


def test_staccato_is_short_with_gaps(lib) -> None:
    ns = [note(69, 0.2 + 0.5 * i, 0.42 + 0.5 * i, new_stroke=True, bow=L.DOWN if i % 2 else L.UP)
          for i in range(4)]
    info: dict = {}
    x = render(perf(ns, 2.5), "sampler:iowa", library=lib, info=info)
    assert info["articulations"] == {"staccato": 4}
    for i in range(4):
        on = power_db(seg(x, 0.25 + 0.5 * i, 0.4 + 0.5 * i))
        assert power_db(seg(x, 0.5 + 0.5 * i, 0.68 + 0.5 * i)) < on - 30  # the gap is silent
    # the same notes held to the next one are détaché and fill the time
    legato_x = render(perf([note(69, 0.2 + 0.5 * i, 0.68 + 0.5 * i) for i in range(4)], 2.5), "sampler:iowa",
                      library=lib)
    assert power_db(seg(legato_x, 0.5, 0.66)) > power_db(seg(legato_x, 0.25, 0.4)) - 10


def test_spiccato_bounces(lib) -> None:
    """Fast short notes with gaps bounce: each decays from its attack to a gap; the same notes marked
    détaché sustain to their end."""
    ns = [note(72, 0.2 + 0.16 * i, 0.295 + 0.16 * i, bow=L.DOWN if i % 2 else L.UP) for i in range(8)]
    info: dict = {}
    x = render(perf(ns, 1.8), "sampler:iowa", library=lib, info=info)
    assert info["articulations"] == {"spiccato": 8}
    held = Performance("t", "synthetic", ns, 1.8, 120.0, meta={"articulation": ["detache"] * 8})
    y = render(held, "sampler:iowa", library=lib)
    for i in range(1, 7):
        t0 = 0.2 + 0.16 * i
        head, tail = (t0 + 0.005, t0 + 0.025), (t0 + 0.06, t0 + 0.08)
        bounce = power_db(seg(x, *head)) - power_db(seg(x, *tail))
        held_drop = power_db(seg(y, *head)) - power_db(seg(y, *tail))
        assert bounce > held_drop + 6  # the bounce decays while a détaché stroke holds
        assert power_db(seg(x, t0 + 0.13, t0 + 0.155)) < power_db(seg(x, *head)) - 25  # a gap


def test_down_bow_fades_up_bow_grows(lib) -> None:
    def slope(bow: int) -> float:
        x = render(perf([note(69, 0.1, 1.5, bow=bow)], 1.8), "sampler:iowa", library=lib)
        return power_db(seg(x, 1.1, 1.4)) - power_db(seg(x, 0.3, 0.6))

    assert slope(L.UP) - slope(L.DOWN) > 2.0


# --- vibrato, dynamics ----------------------------------------------------------------------------------
def test_vibrato_rate_and_depth_on_stopped_notes_none_on_open(lib) -> None:
    def cents(finger: int, pitch: int = 72) -> np.ndarray:
        x = render(perf([note(pitch, 0.1, 3.1, finger=finger, vibrato_rate=6.0, vibrato_depth=0.3,
                              vibrato_onset=0.3)], 3.3), "sampler:iowa", library=lib)
        return 1200 * np.log2(f0_track(x) / (440 * 2 ** ((pitch - 69) / 12)))

    body = cents(2)[80:300]
    spec = np.abs(np.fft.rfft((body - body.mean()) * np.hanning(len(body)), 4096))
    rate = np.fft.rfftfreq(4096, 0.01)[np.argmax(spec)]
    assert 5.0 <= rate <= 7.0 and rate == pytest.approx(6.0, abs=0.3)
    assert np.percentile(np.abs(body - body.mean()), 99) == pytest.approx(30.0, rel=0.3)
    assert np.std(cents(0, 69)[80:300]) < 4  # an open string cannot vibrate


def test_soft_notes_quieter_and_darker(lib) -> None:
    def centroid(x: np.ndarray) -> float:
        spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
        return float(np.sum(np.fft.rfftfreq(len(x), 1 / SR) * spec) / np.sum(spec))

    p = perf([note(72, 0.1, 0.9, velocity=0.25), note(72, 1.2, 2.0, velocity=1.0)], 2.3)
    x = render(p, "sampler:iowa", library=lib)
    soft, loud = seg(x, 0.4, 0.85), seg(x, 1.5, 1.95)
    assert power_db(loud) - power_db(soft) > 12
    assert centroid(soft) < 0.85 * centroid(loud)


def test_far_shift_up_folds_nothing_into_the_band(lib) -> None:
    """A note 16 semitones above the highest E recording: no energy between the harmonics (aliases)."""
    x = seg(render(perf([note(100, 0.1, 1.5, string=L.E)], 1.8), "sampler:iowa", library=lib), 0.4, 1.4)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    f = np.fft.rfftfreq(len(x), 1 / SR)
    f0 = 440 * 2 ** ((100 - 69) / 12)
    between = np.abs(f / f0 - np.round(f / f0)) >= 0.03
    assert spec[between & (f > 300)].sum() / spec.sum() < 1e-3


def test_body_resonance_correction_has_the_designed_response(lib) -> None:
    """The minimum-phase filter after a +2-semitone shift has magnitude E(f) − E(f/r) (clipped)."""
    env = lib.envelope_db(S.WORK_SR)
    h = lib.formant_filter(S.WORK_SR, "synth_A_72.flac", 2.0)
    assert h is not None and lib.formant_filter(S.WORK_SR, "synth_A_72.flac", 0.05) is None
    f = np.linspace(0, S.WORK_SR / 2, len(env))
    want = np.clip(env - np.interp(f / 2 ** (2 / 12), f, env), -S.FORMANT_MAX_DB, S.FORMANT_MAX_DB)
    got = 20 * np.log10(np.abs(np.fft.rfft(h, 2 * (len(env) - 1))) + 1e-12)
    band = (f > 300) & (f < 8000)
    assert np.max(np.abs(want[band])) > 1.0  # there is something to correct …
    assert np.mean(np.abs(got[band] - want[band])) < 0.5  # … and the filter does it
    assert np.argmax(np.abs(h)) < 16  # minimum phase: no pre-echo before the note


# --- loops ----------------------------------------------------------------------------------------------
def test_long_notes_loop_without_clicks_or_level_dips(lib) -> None:
    """Across every recording's loop point no sample-to-sample jump (nor second difference) beyond the
    recording's own, and a 6-s note from a 1.4-s recording holds its level. The partials' phases wander, so
    a plain splice at the best-matching point still clicks on several of these recordings (a loop without
    its crossfade fails here)."""
    for p in lib.prepared(S.WORK_SR).values():
        a, n = p.loop_start, p.loop_len
        sustain = p.src[p.attack_end : a + n - p.xfade].astype(np.float64)
        around = S.read_sample(p, np.arange(a + n - 2000, a + n + 2000, 1.0))
        assert np.max(np.abs(np.diff(around))) < 1.2 * np.max(np.abs(np.diff(sustain))), p.note.file
        assert np.max(np.abs(np.diff(around, 2))) < 1.2 * np.max(np.abs(np.diff(sustain, 2))), p.note.file
    long = perf([note(72, 0.1, 6.1)], 6.3)
    out = render(long, "sampler:iowa-raw", library=lib)
    e = frame_db(seg(out, 0.6, 5.9))
    e -= dynamics_db(long, strokes(long)[0], 0.6 + 0.01 * (np.arange(len(e)) + 0.5))  # the bow's own shape
    assert np.max(e) - np.min(e) < 3.0
    ref = render(perf([note(72, 0.1, 1.0)], 1.3), "sampler:iowa-raw", library=lib)
    assert np.max(np.abs(np.diff(seg(out, 0.3, 5.9)))) < 1.5 * np.max(np.abs(np.diff(seg(ref, 0.3, 0.95))))


def test_onset_is_trimmed_so_the_attack_starts_on_the_note(lib) -> None:
    """The recordings start with 30 ms of silence: the rendered note must sound from its start."""
    x = render(perf([note(69, 0.5, 1.5)], 1.8), "sampler:iowa", library=lib)
    e = frame_db(x)
    assert np.all(e[:49] < -100)  # nothing before the note
    assert e[52] > e[70] - 30  # 20 ms in, the attack is under way


# --- held-out notes ---------------------------------------------------------------------------------------
def test_held_out_notes_are_never_loaded_or_played(lib_dir) -> None:
    lib = S.SampleLibrary(lib_dir)  # default: every third note per string, from the second
    assert lib.held_out == tuple(sorted(f"synth_{s}_{p[1]}.flac" for s, p in LIB_NOTES.items()))
    assert set(lib.prepared(S.WORK_SR)).isdisjoint(lib.held_out)
    ns = [note(m, 0.1 + 0.3 * i, 0.35 + 0.3 * i, string=S.STRING_CODES[s])
          for i, (s, m) in enumerate((s, m) for s, ps in LIB_NOTES.items() for m in range(ps[0], ps[-1] + 1))]
    info: dict = {}
    render(perf(ns, 0.3 * len(ns) + 0.5), "sampler:iowa", library=lib, info=info)
    assert not set(info["note_files"]) & set(lib.held_out)
    assert [string_of(f) for f in info["note_files"]] == [n.string for n in ns]
    assert info["held_out"] == list(lib.held_out)


def test_held_out_library_plays_only_the_held_out_notes(lib_dir, monkeypatch) -> None:
    """The held-out-timbre test set's library: only the held-out files are loaded and played, each note still
    from its own string; the kept files are never read."""
    lib = S.SampleLibrary(lib_dir, play="held-out")
    held = tuple(sorted(f"synth_{s}_{p[1]}.flac" for s, p in LIB_NOTES.items()))
    assert lib.held_out == held and lib.files == list(held) and lib.play == "held-out"
    import soundfile as sf_mod

    read: list[str] = []
    real_read = sf_mod.read

    def reading(path, *a, **k):
        read.append(Path(path).name)
        return real_read(path, *a, **k)

    monkeypatch.setattr(sf_mod, "read", reading)
    assert set(lib.prepared(S.WORK_SR)) == set(held)
    assert sorted(read) == list(held)  # the kept recordings were never opened
    ns = [note(m, 0.1 + 0.3 * i, 0.35 + 0.3 * i, string=S.STRING_CODES[s])
          for i, (s, m) in enumerate((s, m) for s, ps in LIB_NOTES.items() for m in range(ps[0], ps[-1] + 1))]
    info: dict = {}
    render(perf(ns, 0.3 * len(ns) + 0.5), "sampler:iowa", library=lib, info=info)
    assert set(info["note_files"]) == set(held) and info["notes_played"] == "held-out"
    assert [string_of(f) for f in info["note_files"]] == [n.string for n in ns]
    kept = S.load_library(str(lib_dir), held)  # the default side: the complement
    assert set(kept.files) == {n.file for n in kept.notes_all} - set(held) and kept.play == "kept"
    assert S.load_library(str(lib_dir), held, "held-out").files == list(held)
    with pytest.raises(RenderError, match="plays one of"):
        S.SampleLibrary(lib_dir, play="all")
    with pytest.raises(RenderError, match="no held-out note"):
        S.SampleLibrary(lib_dir, holdout="none", play="held-out")


def test_holdout_specs() -> None:
    groups = {"G": ["g0", "g1", "g2", "g3", "g4"], "D": ["d0", "d1"]}
    assert resolve_holdout("every-3", groups, default_every=3) == ("d1", "g1", "g4")
    assert resolve_holdout("default", groups, default_every=2) == ("d1", "g1", "g3")
    assert resolve_holdout("none", groups, default_every=3) == ()
    a = resolve_holdout("7/0.5", groups, default_every=3)
    assert a == resolve_holdout("7/0.5", groups, default_every=3) and len(a) == 3  # round(2.5) + 1
    assert resolve_holdout("g2, d0", groups, default_every=3) == ("d0", "g2")
    with pytest.raises(HoldoutError, match="not found"):
        resolve_holdout("g9", groups, default_every=3)
    with pytest.raises(HoldoutError, match="every-N"):
        resolve_holdout("every-1", groups, default_every=3)
    assert len(resolve_holdout("1/1.0", groups, default_every=3)) == 5  # one of every group is kept


# --- contract, errors, speed --------------------------------------------------------------------------------
def test_output_contract_and_determinism(lib) -> None:
    p = perf([note(69, 0.2, 0.7), note(74, 0.7, 1.2, new_stroke=False), note(67, 1.3, 1.8, string=L.D,
                                                                               pizz=True)], 2.0)
    for sound in S.SAMPLER_SOUNDS:
        info: dict = {}
        x = render(p, sound, library=lib, info=info)
        assert x.dtype == np.float32 and x.shape == (round(p.duration * SR),) and np.all(np.isfinite(x))
        assert np.max(np.abs(x)) == pytest.approx(10 ** (PEAK_DBFS / 20), rel=1e-4)
        assert info["note_files"][2] == "" and info["articulations"]["pizzicato"] == 1
        assert power_db(seg(x, 1.35, 1.5)) > power_db(seg(x, 0.3, 0.6)) - 25  # the pluck sounds
        assert np.array_equal(x, render(p, sound, library=lib))
    assert render(p, "sampler:iowa", library=lib, sr=16_000).shape == (round(p.duration * 16_000),)
    assert not np.any(render(perf([], 1.0), "sampler:iowa", library=lib))


def test_errors_say_what_is_missing(tmp_path, lib) -> None:
    p = perf([note(69, 0.1, 0.5)], 1.0)
    with pytest.raises(RenderError, match="--real"):
        render(p, "sampler:iowa")
    with pytest.raises(RenderError, match="notes.csv"):
        render(p, "sampler:iowa", library=tmp_path)
    with pytest.raises(RenderError, match="sampler:nope"):
        render(p, "sampler:nope", library=lib)
    with pytest.raises(RenderError, match="needs their folder"):
        available_sounds("sampler")
    assert "sampler:iowa" not in available_sounds()
    only_a = write_library(tmp_path / "a", {"A": (69, 72)})
    with pytest.raises(RenderError, match="no note on the D string"):
        render(perf([note(62, 0.1, 0.5, string=L.D)], 1.0), "sampler:iowa", library=S.SampleLibrary(
            only_a, holdout="none"))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "notes.csv").write_text("file,string\nx.flac,Q\n")
    with pytest.raises(RenderError, match="missing columns"):
        S.SampleLibrary(tmp_path / "bad")


def test_faster_than_real_time(lib) -> None:
    ns = [note(55 + (i * 5) % 26, 0.25 * i, 0.25 * i + 0.24, string=[L.G, L.D, L.A, L.E][i % 4],
               new_stroke=i % 3 == 0, vibrato_rate=6.0, vibrato_depth=0.2) for i in range(120)]
    p = perf(ns, 30.5)
    lib.prepared(S.WORK_SR)
    t0 = time.perf_counter()
    render(p, "sampler:iowa", library=lib)
    assert p.duration / (time.perf_counter() - t0) > 10


# --- the real library (skips without DATA/real) -----------------------------------------------------------
@pytest.fixture(scope="module")
def iowa() -> S.SampleLibrary:
    return S.SampleLibrary(data_dir("real/iowa_violin"))


def test_real_library_plays_each_string_from_its_own_recordings_in_tune(iowa) -> None:
    """Every string, pitches whose own recording is held out included: the right string, in tune."""
    assert len(iowa.held_out) == 19 and len(iowa.notes) == 39
    cases = [(55, L.G), (57, L.G), (64, L.G), (62, L.D), (64, L.D), (74, L.D), (69, L.A), (71, L.A),
             (81, L.A), (76, L.E), (78, L.E), (93, L.E)]
    ns = [note(m, 0.1 + 1.2 * i, 1.2 * i + 1.2, string=s, finger=0 if m == L.OPEN_STRING_MIDI[s] else 1)
          for i, (m, s) in enumerate(cases)]
    info: dict = {}
    x = render(perf(ns, 1.2 * len(ns) + 0.5), "sampler:iowa", library=iowa, info=info)
    strings = [string_of(f.replace("violin_arco_ff_sul", "x_")) for f in info["note_files"]]
    assert strings == [s for _, s in cases]
    assert not set(info["note_files"]) & set(iowa.held_out)
    for i, (m, _) in enumerate(cases):
        assert abs(cents_off(x, m, 0.45 + 1.2 * i, 1.05 + 1.2 * i)) < 20, (m, info["note_files"][i])
    assert info["max_shift_st"] <= 3.0  # the nearest recording on the string is never far


def test_real_loops_have_no_clicks(iowa) -> None:
    for p in iowa.prepared(S.WORK_SR).values():
        a, n = p.loop_start, p.loop_len
        own = np.max(np.abs(np.diff(p.src[p.attack_end : a + n - p.xfade].astype(np.float64))))
        around = S.read_sample(p, np.arange(a + n - 1000, a + n + 1000, 1.0))
        assert np.max(np.abs(np.diff(around))) < 1.2 * own, p.note.file
