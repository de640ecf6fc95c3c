"""The stepper and the engine loop: states carried, frames numbered and timed, bad input survived."""

import itertools
import json
import time
from dataclasses import dataclass

import numpy as np
import onnx
import pytest
from conftest import export_test_model

from models import labels as L
from models.features import FeatureConfig, logmel
from realtime import record
from realtime.engine import Engine
from realtime.errors import EngineError
from realtime.events import HoldConfig, held
from realtime.fingering import fingering_row
from realtime.stepper import StepOutput, Stepper

SR, HOP = 24000, 400


class Recorder(record.Recorder):
    """The engine's recorder, keeping every Frame as well (the tests look at them one by one)."""

    def __init__(self) -> None:
        super().__init__()
        self.frames: list = []

    def __call__(self, frame) -> None:
        super().__call__(frame)
        self.frames.append(frame)


@dataclass
class Chunk:
    samples: np.ndarray
    t_handover: float
    media_time: float
    overflow: int = 0


def _audio(seconds=3.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    f0 = np.where(t < seconds / 2, 440.0, 659.3)
    x = 0.3 * np.sin(2 * np.pi * np.cumsum(f0) / SR) + 0.01 * rng.standard_normal(len(t))
    return x.astype(np.float32)


def _chunks(x, sizes, fresh=True):
    i = 0
    for n in sizes:
        seg = x[i : i + n]
        i += len(seg)
        yield Chunk(seg, time.perf_counter() if fresh else 0.0, i / SR)
        if i >= len(x):
            return


def _random_sizes(n_total, rng, lo=1, hi=1500):
    sizes = []
    while sum(sizes) < n_total:
        sizes.append(int(rng.integers(lo, hi)))
    return sizes


def _run(model, x, sizes, **kw):
    rec = Recorder()
    eng = Engine(Stepper(model), [rec], max_lag_s=None, **kw)
    eng.run(_chunks(x, sizes), flush=True)
    return eng, rec.arrays(eng.fps)


NONE_ROW = fingering_row(L.NONE["string"], L.NONE["position"], L.NONE["finger"])


def rows_of(codes: np.ndarray) -> np.ndarray:
    """The fingering rows (n, 24) of (n, 4) codes (bow, string, finger, position)."""
    return np.array([fingering_row(int(c[1]), int(c[3]), int(c[2])) for c in codes]).reshape(-1, 24)


# ---------------------------------------------------------------- stepper
def test_stepper_carries_state_across_calls(test_models):
    st = Stepper(test_models[0])
    mel = logmel(_audio(2.0).astype(np.float64))
    rng = np.random.default_rng(1)
    fing = rows_of(np.stack([np.zeros(len(mel)), rng.integers(0, 5, len(mel)), rng.integers(0, 6, len(mel)),
                             rng.integers(0, 13, len(mel))], 1).astype(int))
    whole = st.step(mel, fing)
    st.reset()
    parts, i = [], 0
    while i < len(mel):
        n = int(rng.integers(1, 9))
        parts.append(st.step(mel[i : i + n], fing[i : i + n]).joints)
        i += n
    assert np.max(np.abs(np.concatenate(parts) - whole.joints)) <= 1e-4
    st.reset()
    ones = [st.step(mel[j : j + 1], fing[j : j + 1]) for j in range(len(mel))]  # the bound one-frame path
    np.testing.assert_allclose(np.concatenate([o.joints for o in ones]), whole.joints, atol=1e-4)
    for h in L.HEADS:  # each call's answers are its own, not views of buffers the next call overwrites
        np.testing.assert_allclose(np.concatenate([o.posteriors[h] for o in ones]), whole.posteriors[h],
                                   atol=1e-4)
    st.reset()
    cold = np.concatenate([(st.reset(), st.step(mel[j : j + 4], fing[j : j + 4]).joints)[1]
                           for j in range(0, len(mel), 4)])
    assert np.max(np.abs(cold - whole.joints)) > 1e-3  # resetting every call loses the context
    assert whole.codes().shape == (len(mel), 4) and whole.codes().dtype == np.int8
    assert np.all((whole.confidence() > 0) & (whole.confidence() <= 1))
    one_codes = np.concatenate([o.codes() for o in ones])
    for j, h in enumerate(L.HEADS):  # the side-by-side reductions are each head's own argmax and max
        assert np.array_equal(whole.codes()[:, j], whole.posteriors[h].argmax(-1))
        assert np.array_equal(whole.confidence()[:, j], whole.posteriors[h].max(-1))
        assert np.mean(one_codes[:, j] == whole.codes()[:, j]) > 0.99  # ties within 1e-4 may differ
    st.reset()
    frames = [st.step_frame(mel[j], fing[j : j + 1]) for j in range(len(mel))]  # the engine's one-frame step
    np.testing.assert_array_equal(np.stack([j for j, _ in frames]), np.concatenate([o.joints for o in ones]))
    np.testing.assert_array_equal(np.stack([h for _, h in frames]), np.concatenate([o.heads for o in ones]))
    assert st.frames_in == len(mel)
    rebuilt = StepOutput(whole.posteriors, whole.joints)  # built from posteriors alone (as offline code does)
    assert np.array_equal(rebuilt.codes(), whole.codes()) and np.array_equal(rebuilt.heads, whole.heads)
    with pytest.raises(ValueError, match=r"expected fingering rows \(3, 24\)"):
        st.step(mel[:3], fing[:2])


def test_stepper_refuses_files_that_are_not_models(tmp_path):
    with pytest.raises(EngineError, match="does not exist"):
        Stepper(tmp_path / "missing.onnx")
    bad = tmp_path / "notes.onnx"
    bad.write_text("this is not a model")
    with pytest.raises(EngineError, match="not a loadable ONNX model"):
        Stepper(bad)


def _with_metadata(src, dst, **changes):
    m = onnx.load(str(src))
    props = {p.key: p.value for p in m.metadata_props}
    props.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        props.pop(k)
    del m.metadata_props[:]
    for k, v in props.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(dst))
    return dst


def test_stepper_refuses_a_mismatched_model(test_models, tmp_path):
    src = test_models[0]
    with pytest.raises(EngineError, match="skeleton"):
        Stepper(_with_metadata(src, tmp_path / "a.onnx", skeleton_id="some-other-rig"))
    with pytest.raises(EngineError, match="metadata lacks"):
        Stepper(_with_metadata(src, tmp_path / "b.onnx", label_layout=None))
    with pytest.raises(EngineError, match="format version"):
        Stepper(_with_metadata(src, tmp_path / "c.onnx", format_version="99"))
    classes = {h: list(c) for h, c in L.CLASSES.items()}
    layout = {"heads": list(L.HEADS), "classes": {**classes, "bow": ["a", "b"]}}
    with pytest.raises(EngineError, match="label layout"):
        Stepper(_with_metadata(src, tmp_path / "d.onnx", label_layout=json.dumps(layout)))
    with pytest.raises(EngineError, match="malformed"):
        Stepper(_with_metadata(src, tmp_path / "e.onnx", mel="{not json"))
    # features other than the engine's (a different mel range)
    other = export_test_model(tmp_path / "f.onnx", feat=FeatureConfig(fmax=8000.0))
    with pytest.raises(EngineError, match="feature settings differ"):
        Stepper(other)
    # a graph whose joints are not (75, 3): refused at load, not at the first step
    m = onnx.load(str(src))
    for node in m.graph.node:
        node.output[:] = ["joints_all" if o == "joints" else o for o in node.output]
    consts = [onnx.helper.make_tensor(n, onnx.TensorProto.INT64, [1], [v]) for n, v in
              (("g_start", 0), ("g_end", 74), ("g_axis", 2))]
    m.graph.initializer.extend(consts)
    m.graph.node.append(onnx.helper.make_node("Slice", ["joints_all", "g_start", "g_end", "g_axis"],
                                              ["joints"]))
    out = next(o for o in m.graph.output if o.name == "joints")
    out.type.tensor_type.shape.dim[2].dim_value = 74
    onnx.save(m, str(tmp_path / "g.onnx"))
    with pytest.raises(EngineError, match=r"output joints has shape .* expected \[1, n, 75, 3\]"):
        Stepper(tmp_path / "g.onnx")


# ---------------------------------------------------------------- engine
@pytest.mark.parametrize("k", [0, 2])
def test_chunking_does_not_change_the_frames(test_models, k):
    x = _audio(3.0)
    rng = np.random.default_rng(k)
    _, a = _run(test_models[k], x, [len(x)])
    _, b = _run(test_models[k], x, _random_sizes(len(x), rng))
    T = len(x) // HOP
    assert len(a["frame"]) == T  # flushing answers the last k frames of a file too
    np.testing.assert_array_equal(a["frame"], np.arange(T))
    np.testing.assert_allclose(a["time"], (np.arange(T) + 1) / 60, atol=1e-9)
    np.testing.assert_allclose(b["time"], a["time"], atol=1e-9)
    assert np.max(np.abs(a["joints"] - b["joints"])) <= 1e-4
    for h in L.HEADS:
        assert np.mean(a[h] == b[h]) > 0.99


def test_lookahead_frames_match_the_stepper_offline(test_models):
    """Engine frame f (look-ahead 2) is the stepper's output row f + 2 over the whole file, the motion
    network fed the fingering the engine decoded for frame f."""
    x = _audio(2.0)
    _, rec = _run(test_models[2], x, [333] * 200, smoother=None)
    st = Stepper(test_models[2])
    mel = logmel(x.astype(np.float64))
    codes = np.stack([rec[h] for h in L.HEADS], 1)
    fing = np.concatenate([np.stack([NONE_ROW] * 2), rows_of(codes)])[: len(mel)]
    ref = st.step(mel, fing).joints
    np.testing.assert_allclose(rec["joints"][: len(ref) - 2], ref[2:], atol=1e-4)


def test_stale_chunks_are_skipped_and_counted(test_models):
    x = _audio(2.0)
    rec = Recorder()
    eng = Engine(Stepper(test_models[0]), [rec], max_lag_s=0.05)
    stale = [Chunk(x[:4000], 0.0, 4000 / SR)]  # handed over long ago: skipped
    eng.run(itertools.chain(stale, _chunks(x[4000:], [4000] * 20)))  # the rest handed over as it is taken
    assert eng.stats.dropped == 10
    assert rec.frames[0].index == 10  # frame numbers jump by the skipped frames
    assert len(rec.frames) == (len(x) - 4000) // HOP


def _stale_after(x: np.ndarray, lag_s: float, n_fresh: int = 10, n_stale: int | None = None):
    """n_fresh chunks of 2000 samples handed over as they are taken, then ``n_stale`` (default: the rest)
    handed over ``lag_s`` s before they are taken, then fresh ones again."""
    for j, c in enumerate(_chunks(x, [2000] * (len(x) // 2000))):
        stale = j >= n_fresh and (n_stale is None or j < n_fresh + n_stale)
        yield Chunk(c.samples, time.perf_counter() - lag_s, c.media_time) if stale else c


def test_a_stale_backlog_that_is_quick_to_answer_is_caught_up(test_models):
    """After a pause of the machine the engine is fast: 0.3 s of backlog takes a few ms to answer."""
    x = _audio(2.0)
    rec = Recorder()
    eng = Engine(Stepper(test_models[0]), [rec], max_lag_s=0.05)
    eng.run(_stale_after(x, 0.3, n_stale=4))  # 4 × 2000 samples: the 0.3 s that waited
    assert eng.stats.dropped == 0 and eng.stats.caught_up == 4 * 2000 // HOP
    assert [f.index for f in rec.frames] == list(range(len(x) // HOP))  # nothing skipped
    assert eng.stats.to_json()["caught_up"] == eng.stats.caught_up


def test_a_stale_backlog_is_skipped_when_the_engine_is_slow_or_the_lag_long(test_models):
    x = _audio(2.0)

    def slow(frame):  # a sink that takes longer than a frame period: the engine cannot catch up
        time.sleep(0.02)

    for sinks, lag in (([slow], 0.3), ([], 1000.0)):  # a slow engine; a fast one but a backlog of 1000 s
        rec = Recorder()
        eng = Engine(Stepper(test_models[0]), [rec, *sinks], max_lag_s=0.05)
        eng.run(_stale_after(x, lag))
        assert eng.stats.caught_up == 0 and eng.stats.dropped == (len(x) - 10 * 2000) // HOP
        assert len(rec.frames) == 10 * 2000 // HOP


def test_stale_chunks_are_answered_for_a_few_frame_periods_at_most_then_skipped(test_models, monkeypatch):
    """A lasting overload: every chunk stale, each quick to answer but the backlog never shrinking. The
    engine answers stale chunks for CATCH_UP_FRAMES frame periods of its own time, then skips to the
    newest audio until a chunk is fresh again (here: never)."""
    from realtime import engine as E

    clock = [100.0]
    monkeypatch.setattr(E.time, "perf_counter", lambda: clock[0])
    x = _audio(2.0)

    def slowish(frame):  # each frame takes 10 ms of the engine's clock: under a frame period (16.7 ms)
        clock[0] += 0.01

    rec = Recorder()
    eng = Engine(Stepper(test_models[0]), [rec, slowish], max_lag_s=0.05)
    eng.run(_stale_after(x, 0.1, n_fresh=10))
    fresh = 10 * 2000 // HOP
    budget = E.CATCH_UP_FRAMES / (SR / HOP)  # 4 frame periods, s
    assert 0 < eng.stats.caught_up <= budget / 0.01 + 2000 // HOP
    assert eng.stats.dropped == len(x) // HOP - fresh - eng.stats.caught_up
    assert len(rec.frames) == fresh + eng.stats.caught_up


def test_a_paced_replay_catches_up_after_the_engine_thread_stalls(test_models, tmp_path):
    """The replay thread goes on handing over audio while the engine thread is held 0.4 s (as when its CPU
    is paused): the stale chunks are answered, none skipped."""
    import soundfile as sf

    from realtime.sources import FileSource

    wav = tmp_path / "x.wav"
    sf.write(wav, _audio(3.0), SR)
    held = []

    def stall_once(frame):
        if frame.index == 60 and not held:
            held.append(frame.index)
            time.sleep(0.4)  # lets go of the interpreter: the replay thread keeps handing over

    rec = Recorder()
    eng = Engine(Stepper(test_models[0]), [rec, stall_once], max_lag_s=0.25)
    with FileSource(wav, paced=True) as src:
        eng.run(src.chunks())
    assert held and eng.stats.dropped == 0 and eng.stats.caught_up > 0
    assert [f.index for f in rec.frames] == list(range(len(rec.frames))) and len(rec.frames) >= 170


def test_bad_chunks_and_failing_sinks_do_not_stop_the_loop(test_models):
    x = _audio(1.0)
    seen = []

    def broken(frame):
        raise RuntimeError("receiver gone")

    eng = Engine(Stepper(test_models[0]), [broken, seen.append], max_lag_s=None)
    chunks = list(_chunks(x, [2400] * 10))
    chunks[3] = Chunk(np.full(2400, np.nan, np.float32), time.perf_counter(), chunks[3].media_time)
    chunks[5] = Chunk(np.ones((3, 3, 3)), time.perf_counter(), 0.0)  # not a mono block at all
    eng.run(chunks)
    assert eng.stats.chunk_errors == 1 and "expected mono audio" in eng.stats.last_chunk_error
    assert eng.stats.sink_errors == len(seen) > 40
    assert np.all(np.isfinite(np.array([f.joints for f in seen])))


def test_rate_decimation_height_and_smoothing(test_models):
    from realtime.smoothing import OneEuro

    x = _audio(2.0)
    eng, full = _run(test_models[0], x, [1200] * 50, smoother=None)
    _, half = _run(test_models[0], x, [1200] * 50, smoother=None, rate=30)
    np.testing.assert_array_equal(half["frame"], full["frame"][::2])
    _, tall = _run(test_models[0], x, [1200] * 50, smoother=None, height_m=1.87)
    np.testing.assert_allclose(tall["joints"], full["joints"] * 1.1, rtol=1e-5, atol=1e-6)
    _, smooth = _run(test_models[0], x, [1200] * 50, smoother=OneEuro(60, min_cutoff=0.5, beta=0.0))
    jerk = lambda j: np.abs(np.diff(j, 1, 0)).mean()  # noqa: E731
    assert jerk(smooth["joints"]) < jerk(full["joints"])
    with pytest.raises(ValueError, match="output rate"):
        Engine(eng.stepper, rate=90)


@pytest.mark.parametrize("k", [0, 2])
def test_note_onsets_are_the_detectors_on_the_frames_they_describe(test_models, k):
    from test_onsets import notes_audio

    from realtime.onsets import onsets

    x = notes_audio([0.3, 0.7, 1.1, 1.5, 1.6, 2.2])
    want = onsets(logmel(x.astype(np.float64)), 60)
    _, rec = _run(test_models[k], x, [333] * 300, smoother=None)
    assert want.sum() >= 5 and (rec["onset"] == want[: len(rec["onset"])]).all()
    assert len(rec["onset"]) == len(want)  # flushed: the look-ahead's last frames are answered too
    _, half = _run(test_models[k], x, [333] * 300, smoother=None, rate=30)  # every second frame sent
    sent = np.flatnonzero(half["onset"])
    assert len(sent) == want.sum()  # an onset in a frame not sent goes with the next one sent
    assert (half["frame"][sent] - np.flatnonzero(want) <= 1).all()


@pytest.mark.parametrize("hold", [HoldConfig(), HoldConfig(0, 0), HoldConfig(50, 100, 17, 0, 200)])
def test_frames_carry_the_held_codes_their_events_follow(test_models, hold):
    from test_onsets import notes_audio

    x = notes_audio([0.3, 0.7, 1.1, 1.5, 1.6, 2.2])  # onsets heard: the fast holds come into play
    eng, rec = _run(test_models[0], x, [333] * 300, smoother=None, event_hold=hold)
    codes = np.stack([rec[h] for h in L.HEADS], axis=1)
    assert np.array_equal(rec["held"], held(codes, *hold.frames(eng.fps), onsets=rec["onset"]))
    if hold == HoldConfig(0, 0):
        assert np.array_equal(rec["held"], codes)
    eng.reset()  # a new stream holds afresh
    assert eng.held.state == [-1] * len(L.HEADS)


def test_stats_json_has_the_contract_keys(test_models):
    x = _audio(1.0)
    eng, _ = _run(test_models[0], x, [800] * 40)
    st = eng.stats.to_json()
    assert st["frames"] == len(x) // HOP and st["dropped"] == 0
    for key in ("latency_ms", "compute_ms"):
        assert set(st[key]) >= {"p50", "p95", "p99", "max"}
        assert 0 <= st[key]["p50"] <= st[key]["p99"] <= st[key]["max"]


def test_prepare_for_realtime_freezes_the_heap_and_keeps_collecting():
    import gc
    import sys
    import weakref

    from realtime.engine import SWITCH_INTERVAL_S, prepare_for_realtime

    old = sys.getswitchinterval()
    try:
        prepare_for_realtime()
        assert gc.get_freeze_count() > 1000 and gc.isenabled()
        assert sys.getswitchinterval() == pytest.approx(SWITCH_INTERVAL_S)

        class Node:
            pass

        a, b = Node(), Node()
        a.other, b.other = b, a  # a cycle made after the freeze is still freed
        ref = weakref.ref(a)
        del a, b
        gc.collect()
        assert ref() is None
    finally:
        gc.unfreeze()
        sys.setswitchinterval(old)


@dataclass
class LiveChunk(Chunk):
    new_stream: bool = False


@pytest.mark.parametrize("k", [0, 2])
def test_a_new_stream_after_a_loss_starts_the_states_again_and_the_numbers_go_on(test_models, k):
    """Engine.restart (a chunk with ``new_stream``, as run --reconnect hands over when the device is
    back): the frames of the new stream are those of a fresh engine over it (model states, features,
    smoothing, pitch, decoder, onsets all start again), numbered on past the old stream and the gap."""
    from realtime.smoothing import joint_filter

    first, second = _audio(1.0, seed=0), _audio(1.0, seed=1)
    gap_s = 1.0  # media time between the end of the first stream and the start of the second
    start = len(first) / SR + gap_s

    def stream(x, t0, new):
        return [LiveChunk(x[i : i + 800], time.perf_counter(), t0 + (i + 800) / SR, new_stream=new and i == 0)
                for i in range(0, len(x), 800)]

    rec, fresh = Recorder(), Recorder()
    eng = Engine(Stepper(test_models[k]), [rec], max_lag_s=None, smoother=joint_filter(60))
    eng.run(stream(first, 0.0, False) + stream(second, start, True))
    ref = Engine(Stepper(test_models[k]), [fresh], max_lag_s=None, smoother=joint_filter(60))
    ref.run(stream(second, start, False))
    n_first = len(first) // HOP - k  # frames answered of the first stream (the look-ahead's never are)
    old, new = rec.frames[:n_first], rec.frames[n_first:]
    assert [f.index for f in old] == list(range(n_first))
    assert len(new) == len(fresh.frames) == len(second) // HOP - k > 40
    jump = len(first) // HOP + round(gap_s * 60)  # past the first stream's input frames and the gap
    assert [f.index for f in new] == [f.index + jump for f in fresh.frames]
    for a, b in zip(new, fresh.frames, strict=True):
        np.testing.assert_allclose(a.joints, b.joints, atol=1e-6)
        assert np.array_equal(a.codes, b.codes) and a.onset == b.onset and a.pitch_hz == b.pitch_hz
        assert a.time_s == pytest.approx(b.time_s)
    assert all(np.isfinite(f.joints).all() for f in rec.frames)
    st = eng.stats
    assert st.input_restarts == 1 and st.input_gap_frames == round(gap_s * 60) and st.dropped == 0
    assert st.frames == len(rec.frames) and st.chunks == len(first) // 800 + len(second) // 800
