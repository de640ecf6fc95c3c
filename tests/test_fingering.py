"""The fingering decoder (realtime.fingering) and the hand-frame model it shares with the planner."""

import math

import numpy as np
import pytest

from models import fingering as FG
from models import labels as L
from models.modelfile import fingering_of
from realtime.fingering import DecoderConfig, FingeringDecoder, fingering_row

FPS = 60


def hz(midi: float) -> float:
    return 440.0 * 2 ** ((midi - 69) / 12)


def post(string=None, position=None, finger=None, sharp=0.6):
    """Posteriors leaning ``sharp`` towards the given codes (uniform elsewhere; None: uniform)."""
    out = {}
    for head, code in (("string", string), ("position", position), ("finger", finger)):
        n = L.N_CLASSES[head]
        p = np.full(n, (1 - sharp) / (n - 1) if code is not None else 1.0 / n)
        if code is not None:
            p[code] = sharp
        out[head] = p
    return out


def silent():
    return post(L.NONE["string"], L.NONE["position"], L.NONE["finger"], sharp=0.9)


def run(dec, frames):
    return [dec.push(f0, conf, p) for f0, conf, p in frames]


# ----------------------------------------------------------------------------- the hand-frame model
def test_candidates_and_their_pitches_agree():
    for pitch in range(L.VIOLIN_LOWEST_MIDI, L.VIOLIN_HIGHEST_MIDI + 1):
        cands = FG.fingering_candidates(pitch)
        assert cands, pitch
        for c in cands:
            assert pitch in FG.pitches_of(*c)
    assert FG.fingering_candidates(54) == [] and FG.pitches_of(4, 12, 5) == frozenset()
    # A on the A string, 1st position: open; B: index; C#: middle (high 2), D: ring
    assert (L.A, 0, 0) in FG.fingering_candidates(69) and (L.A, 0, 1) in FG.fingering_candidates(71)
    assert (L.A, 0, 2) in FG.fingering_candidates(73) and (L.A, 0, 3) in FG.fingering_candidates(74)
    with pytest.raises(ValueError, match="MIDI pitch as an integer"):
        FG.fingering_candidates(69.5)


def test_the_planner_uses_the_same_model():
    from offline_train.dataset import planner

    for pitch in (55, 62, 69, 71, 80, 95):
        assert planner.fingering_candidates(pitch) == FG.fingering_candidates(pitch)


# ----------------------------------------------------------------------------- decoding
def test_a_scale_is_played_where_the_network_hears_it_and_every_code_sounds_its_note():
    dec = FingeringDecoder(FPS)
    notes = [69, 71, 73, 74, 76, 78, 80, 81]  # A major up the A string (the network hears the A string)
    frames = [(hz(n), 0.9, post(L.A, 0 if n < 76 else 2)) for n in notes for _ in range(12)]
    got = run(dec, frames)
    k = dec.min_note_frames  # a new note is adopted on its k-th frame; the first after silence at once
    assert k == 3
    for i, ((s, p, f), n) in enumerate(zip(got, np.repeat(notes, 12), strict=True)):
        sounds = n if i < 12 or i % 12 >= k - 1 else notes[i // 12 - 1]
        assert sounds in FG.pitches_of(s, p, f), (i, n, s, p, f)
    assert all(s == L.A for s, _, _ in got)
    assert got[0] == (L.A, 0, L.OPEN) and got[12 + k - 1] == (L.A, 0, 1) and got[12 + k - 2] == got[0]
    assert dec.held == 7 * (k - 1) and dec.decoded == len(frames) - dec.held and dec.fallback == 0


def test_passing_pitches_shorter_than_the_minimum_note_do_not_change_the_fingering():
    # a glide from A4 to E5 on the A string, through 2-frame passing pitches that the D string or the
    # E string would play: the fingering goes from the A to the E without stopping on them
    dec = FingeringDecoder(FPS)
    frames = [(hz(69), 0.9, post(L.A, 0, sharp=0.8))] * 10
    for m in (70.6, 72.2, 73.4):  # each heard for 2 frames, off by more than the note's hysteresis
        frames += [(hz(m), 0.9, post(L.D, 0, sharp=0.4))] * 2
    frames += [(hz(76), 0.9, post(L.A, 0, sharp=0.8))] * 10
    got = run(dec, frames)
    assert set(got[:16]) == {got[0]} and 69 in FG.pitches_of(*got[0])
    assert all(76 in FG.pitches_of(*g) for g in got[16 + dec.min_note_frames - 1:])
    assert sum(a != b for a, b in zip(got, got[1:], strict=False)) == 1
    # with no minimum the passing pitches are notes, each played (B and C share the index's code)
    dec0 = FingeringDecoder(FPS, DecoderConfig(min_note_s=0.0))
    assert dec0.min_note_frames == 1
    got0 = run(dec0, frames)
    assert all(round(m) in FG.pitches_of(*g) for g, m in zip(got0[10:16], np.repeat([70.6, 72.2, 73.4], 2),
                                                               strict=True))
    assert sum(a != b for a, b in zip(got0, got0[1:], strict=False)) >= 3


def test_smoothed_posteriors_keep_one_frames_flicker_from_choosing_the_string():
    # D5 clearly on the A string, then E5 whose first decoded frame hears the D string (a flicker),
    # and no preference after: the frame's posteriors put E5 on the D string, averaged ones keep the A
    k = FingeringDecoder(FPS).min_note_frames
    frames = [(hz(74), 0.9, post(L.A, 0, sharp=0.9))] * 30 + [(hz(76), 0.9, post())] * (k - 1)
    frames += [(hz(76), 0.9, post(L.D, 3, sharp=0.99))] + [(hz(76), 0.9, post())] * 10
    raw = run(FingeringDecoder(FPS, DecoderConfig(smoothing_s=0.0)), frames)
    avg = run(FingeringDecoder(FPS, DecoderConfig(smoothing_s=0.25)), frames)
    assert raw[30 + k - 1][0] == L.D and {g[0] for g in avg} == {L.A}
    assert all(76 in FG.pitches_of(*g) for g in raw[30 + k - 1:] + avg[30 + k - 1:])
    assert avg[-1] == (L.A, 0, 4)  # the little finger: another note is another placement, no hysteresis


def test_harmonic_relatives_believe_the_network_where_it_hears_another_register():
    # a tracker in a reverberant room hears D5 as G3, a twelfth below; the network clearly hears the A
    # string in 1st position, 3rd finger (D5)
    frames = [(hz(55), 0.9, post(L.A, 0, 3, sharp=0.95))] * 10
    off = run(FingeringDecoder(FPS, DecoderConfig(harmonic_cost=math.inf)), frames)
    on = run(FingeringDecoder(FPS, DecoderConfig(harmonic_cost=2.0)), frames)
    assert all(55 in FG.pitches_of(*g) for g in off) and {g[0] for g in off} == {L.G}
    assert set(on) == {(L.A, 0, 3)} and 74 in FG.pitches_of(*on[0])
    # where the network is unsure, the heard note stands
    unsure = run(FingeringDecoder(FPS, DecoderConfig(harmonic_cost=2.0)), [(hz(55), 0.9, post())] * 10)
    assert all(55 in FG.pitches_of(*g) for g in unsure)
    with pytest.raises(ValueError, match="harmonic_cost"):
        DecoderConfig(harmonic_cost=math.nan)


def test_a_sure_tracker_makes_the_relatives_dearer():
    # the same frames: where the tracker is unsure the network's register wins, where it is sure (at or
    # above harmonic_sure_confidence) the relatives cost harmonic_sure_extra more and the heard note stands
    cfg = DecoderConfig(harmonic_cost=2.0, harmonic_sure_confidence=0.95, harmonic_sure_extra=20.0)
    unsure = run(FingeringDecoder(FPS, cfg), [(hz(55), 0.9, post(L.A, 0, 3, sharp=0.95))] * 10)
    sure = run(FingeringDecoder(FPS, cfg), [(hz(55), 0.99, post(L.A, 0, 3, sharp=0.95))] * 10)
    assert set(unsure) == {(L.A, 0, 3)}
    assert all(55 in FG.pitches_of(*g) for g in sure) and {g[0] for g in sure} == {L.G}
    # no extra cost: the confidence changes nothing
    free = DecoderConfig(harmonic_cost=2.0, harmonic_sure_confidence=0.95, harmonic_sure_extra=0.0)
    assert set(run(FingeringDecoder(FPS, free), [(hz(55), 0.99, post(L.A, 0, 3, sharp=0.95))] * 10)) \
        == {(L.A, 0, 3)}


def test_a_note_leapt_into_by_an_octave_keeps_its_relatives_however_sure_the_tracker():
    # B5 (83) on the D string, then the tracker slips an octave up (B6, 95, no D-string placement) and is
    # sure of it: a leap straight from the note before is what a slip sounds like, so B6's relatives keep
    # their plain cost and the note stays where the network hears it
    cfg = DecoderConfig(harmonic_cost=2.0, harmonic_sure_confidence=0.95, harmonic_sure_extra=20.0)
    net = post(L.D, sharp=0.95)
    got = run(FingeringDecoder(FPS, cfg), [(hz(83), 0.99, net)] * 20 + [(hz(95), 0.99, net)] * 30)
    assert {g[0] for g in got} == {L.D} and all(83 in FG.pitches_of(*g) for g in got)
    # the same B6 entered after a gap is a note of its own: sure, it is placed where B6 is played
    gap = [(0.0, 0.0, silent())] * (FPS // 2)
    dec = FingeringDecoder(FPS, cfg)
    after = run(dec, [(hz(83), 0.99, net)] * 20 + gap + [(hz(95), 0.99, net)] * 30)[-30:]
    assert dec.note == 95 and all(95 in FG.pitches_of(*g) for g in after)


def test_the_string_follows_the_network_among_the_placements_of_the_note():
    # D5 (74) on the D string (4th position, 3rd finger area) vs the A string (1st position, ring)
    for string in (L.A, L.D, L.G):
        dec = FingeringDecoder(FPS)
        got = run(dec, [(hz(74), 0.9, post(string, sharp=0.8))] * 10)
        assert {s for s, _, _ in got} == {string}, (string, got[:2])
        assert all(74 in FG.pitches_of(*g) for g in got)


def test_vibrato_does_not_change_the_note_and_flickering_posteriors_do_not_change_the_fingering():
    dec = FingeringDecoder(FPS)
    t = np.arange(120) / FPS
    midi = 71 + 0.45 * np.sin(2 * np.pi * 6 * t)  # ±0.45 semitone vibrato at 6 Hz
    rng = np.random.default_rng(0)
    frames = [(hz(m), 0.9, post([L.A, L.D][rng.integers(2)], 0, 1, sharp=0.45)) for m in midi]
    got = run(dec, frames)
    assert dec.note == 71
    assert len(set(got)) == 1 and 71 in FG.pitches_of(*got[0])


def test_a_clearly_better_placement_takes_over_past_the_hysteresis():
    dec = FingeringDecoder(FPS)
    got = run(dec, [(hz(74), 0.9, post(L.A, sharp=0.8))] * 10
              + [(hz(74), 0.9, post(L.D, 3, sharp=0.99))] * 30)
    assert got[0][0] == L.A and got[-1][0] == L.D
    changes = sum(a != b for a, b in zip(got, got[1:], strict=False))
    assert changes == 1


def test_shifts_cost_so_the_hand_stays_in_position_when_the_network_is_unsure():
    dec = FingeringDecoder(FPS)
    # up to 3rd position on the A string for D5 E5 F#5 (clear), then G5 with no preference:
    # G5 on the A string in 3rd position (no shift) rather than on the E string in 1st
    frames = [(hz(n), 0.9, post(L.A, 2, sharp=0.9)) for n in (74, 76, 78) for _ in range(10)]
    frames += [(hz(79), 0.9, post())] * 10
    got = run(dec, frames)
    assert got[-1][:2] == (L.A, 2), got[-1]


def test_unheard_frames_while_playing_hold_then_fall_back_and_silence_is_none():
    cfg = DecoderConfig(hold_s=0.1, smoothing_s=0.0)  # 6 frames at 60 fps; each frame's own posteriors
    dec = FingeringDecoder(FPS, cfg)
    playing_d = post(L.D, 5, 4, sharp=0.7)
    got = run(dec, [(hz(71), 0.9, post(L.A, 0, 1))] * 5 + [(0.0, 0.0, playing_d)] * 10
              + [(0.0, 0.1, silent())] * 3)
    assert got[4] == (L.A, 0, 1)
    assert got[5:11] == [(L.A, 0, 1)] * 6  # held through the gap
    assert got[11:15] == [(L.D, 5, 4)] * 4  # then the network's own answer
    assert got[15:] == [(L.NONE["string"], L.NONE["position"], L.NONE["finger"])] * 3
    assert (dec.held, dec.fallback, dec.decoded) == (6, 4, 5)


def test_the_fallback_takes_string_and_position_from_the_averaged_posteriors():
    # averaged (smoothing_s): after the hold the string and position follow the network as the average
    # turns, not at its first frame; the finger at once; a string flickering for a frame moves nothing
    dec = FingeringDecoder(FPS, DecoderConfig(hold_s=0.1, smoothing_s=0.2))
    playing_d, flicker = post(L.D, 5, 4, sharp=0.7), post(L.G, 9, 4, sharp=0.7)
    unheard = [playing_d] * 20 + [flicker] + [playing_d] * 40
    got = run(dec, [(hz(71), 0.9, post(L.A, 0, 1))] * 30 + [(0.0, 0.0, p) for p in unheard])[36:]
    assert all(f == 4 for _, _, f in got)  # the finger: the frame's own
    strings = [s for s, _, _ in got]
    assert strings[0] == L.A and strings[-1] == L.D and L.G not in strings and L.NONE["string"] not in strings
    turned = strings.index(L.D)
    assert 1 <= turned and strings[turned:] == [L.D] * (len(strings) - turned)  # once, and for good
    assert got[-1] == (L.D, 5, 4) and dec.fallback == len(got)


def test_a_release_holds_the_fingering_through_a_short_silence_then_none():
    none = (L.NONE["string"], L.NONE["position"], L.NONE["finger"])
    frames = [(hz(71), 0.9, post(L.A, 0, 1))] * 5 + [(0.0, 0.0, silent())] * 6
    dec = FingeringDecoder(FPS, DecoderConfig(release_s=0.05))  # 3 frames
    got = run(dec, frames)
    assert got[5:8] == [got[4]] * 3 and got[8:] == [none] * 3 and dec.held == 3
    # a bow change: a 2-frame gap keeps the fingering, and the note goes on without a change
    got = run(FingeringDecoder(FPS, DecoderConfig(release_s=0.05)), frames[:7] + frames[:5])
    assert len(set(got)) == 1
    assert run(FingeringDecoder(FPS, DecoderConfig(release_s=0.0)), frames)[5:] == [none] * 6  # none at once
    default = FingeringDecoder(FPS)  # the engine's: 0.3 s, then none
    assert default.release_frames == 18 and run(default, frames + [(0.0, 0.0, silent())] * 14)[-1] == none


def test_low_confidence_and_pitches_off_the_violin_are_not_heard():
    dec = FingeringDecoder(FPS)
    none = (L.NONE["string"], L.NONE["position"], L.NONE["finger"])
    for f0, conf in ((hz(71), 0.3), (50.0, 0.95), (60.0, 0.99), (120.0, 0.9), (180.0, 0.9), (5000.0, 0.9),
                     (math.nan, 0.9), (-440.0, 0.9), (0.0, 1.0)):
        assert dec.push(f0, conf, silent()) == none, (f0, conf)
    assert dec.decoded == 0
    # from F#3 − 40 cents up to the open G: the open G (a G string tuned low, baroque pitch)
    for f0 in (hz(53.65), hz(54.0), 185.0, hz(54.9)):
        s, p, f = FingeringDecoder(FPS).push(f0, 0.9, silent())
        assert (s, f) == (L.G, L.OPEN), f0


def test_a_heard_pitch_is_placed_even_where_the_network_says_silence():
    dec = FingeringDecoder(FPS)
    s, p, f = dec.push(hz(76), 0.9, silent())
    assert 76 in FG.pitches_of(s, p, f)


def test_the_fingering_row_is_the_one_hot_of_the_codes():
    row = fingering_row(L.D, 4, 2)
    one = {h: np.eye(L.N_CLASSES[h], dtype=np.float32)[c] for h, c in (("string", L.D), ("position", 4),
                                                                        ("finger", 2))}
    np.testing.assert_array_equal(row, fingering_of(one))
    assert row.sum() == 3


@pytest.mark.parametrize("field,value", [("shift", -1.0), ("hysteresis", math.inf), ("min_confidence", 1.5),
                                         ("posterior_floor", 0.0), ("min_note_s", -0.1),
                                         ("harmonic_sure_confidence", 1.2), ("harmonic_sure_extra", -1.0),
                                         ("harmonic_sure_extra", math.inf)])
def test_bad_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        DecoderConfig(**{field: value})
