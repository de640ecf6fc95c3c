"""One Euro filter (realtime.smoothing): smoothing, lag, reset, bad frames, parameters."""

import numpy as np
import pytest

from realtime.smoothing import JOINT_BETA, JOINT_MIN_CUTOFF_HZ, OneEuro, frame_defaults

FPS = 60.0


def run(f: OneEuro, xs: np.ndarray, times=None) -> np.ndarray:
    if times is None:
        return np.stack([f(x) for x in xs])
    return np.stack([f(x, t) for x, t in zip(xs, times, strict=True)])


def ramp_lag_frames(beta: float, speed: float = 1.0, min_cutoff: float = 1.5) -> float:
    """Steady lag, in frames, of the filter on a ramp of ``speed`` units/s after 4 s."""
    t = np.arange(240) / FPS
    y = run(OneEuro(FPS, min_cutoff=min_cutoff, beta=beta), speed * t[:, None])[:, 0]
    return float((speed * t[-1] - y[-1]) / speed * FPS)


def test_a_constant_stays_constant():
    x = np.full((75, 3), 0.7321)
    y = run(OneEuro(FPS, **frame_defaults()), np.stack([x] * 100))
    np.testing.assert_allclose(y, 0.7321, rtol=0, atol=1e-12)


def test_noise_on_a_still_signal_is_reduced():
    rng = np.random.default_rng(0)
    still = np.array([0.3, -0.1, 1.2])
    x = still + rng.normal(0, 0.003, (600, 75, 3))  # 3 mm jitter on still joints, metres
    y = run(OneEuro(FPS, **frame_defaults()), x)
    before, after = x[60:].std(axis=0).mean(), y[60:].std(axis=0).mean()
    assert after < before / 2.5, (before, after)
    np.testing.assert_allclose(y[60:].mean(axis=0), np.broadcast_to(still, (75, 3)), atol=1e-3)  # no drift


def test_a_step_is_followed_with_lag_and_converges():
    x = np.concatenate([np.zeros(30), np.ones(90)])[:, None]
    y = run(OneEuro(FPS, **frame_defaults()), x)[:, 0]
    assert y[29] == 0.0
    assert 0.0 < y[30] < 1.0  # lags behind the step …
    assert np.all(np.diff(y[30:]) >= -1e-12)  # … rises monotonically, no overshoot …
    assert abs(y[-1] - 1.0) < 1e-3  # … and arrives within 1.5 s
    assert np.all(y <= 1.0 + 1e-12)


def test_larger_beta_means_less_lag_on_a_ramp():
    lags = [ramp_lag_frames(b) for b in (0.0, 0.5, 5.0, 50.0)]
    assert lags == sorted(lags, reverse=True) and lags[0] > 3 * lags[-1], lags


def test_engine_defaults_follow_a_hand_at_1_m_per_s_within_a_frame():
    assert frame_defaults() == {"min_cutoff": JOINT_MIN_CUTOFF_HZ, "beta": JOINT_BETA, "d_cutoff": 1.0}
    assert ramp_lag_frames(JOINT_BETA, speed=1.0, min_cutoff=JOINT_MIN_CUTOFF_HZ) < 1.0


def test_disabled_is_the_identity():
    f = OneEuro(FPS, enabled=False)
    x = np.random.default_rng(1).normal(size=(75, 3))
    assert f(x) is x
    assert f(np.full((75, 3), np.nan)) is not None and f.bad_frames == 0


def test_each_element_is_filtered_on_its_own():
    rng = np.random.default_rng(2)
    x = np.cumsum(rng.normal(0, 0.01, (120, 75, 3)), axis=0)
    y = run(OneEuro(FPS, **frame_defaults()), x)
    for j, c in ((0, 0), (12, 1), (74, 2)):
        y1 = run(OneEuro(FPS, **frame_defaults()), x[:, j, c, None])[:, 0]
        np.testing.assert_allclose(y[:, j, c], y1, rtol=0, atol=1e-12)


def test_reset_starts_a_new_stream():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(50, 4)), rng.normal(size=(50, 4))
    f = OneEuro(FPS, **frame_defaults())
    run(f, a)
    f.reset()
    after_reset = run(f, b)
    np.testing.assert_array_equal(after_reset[0], b[0])  # the first sample passes through
    np.testing.assert_array_equal(after_reset, run(OneEuro(FPS, **frame_defaults()), b))
    f.reset()
    assert f(np.zeros(7)).shape == (7,)  # another shape after a reset is fine


def test_timestamps_set_the_interval():
    rng = np.random.default_rng(4)
    x = np.cumsum(rng.normal(0, 0.01, (90, 3)), axis=0)
    plain = run(OneEuro(FPS, **frame_defaults()), x)
    stamped = run(OneEuro(FPS, **frame_defaults()), x, np.arange(90) / FPS)
    np.testing.assert_allclose(stamped, plain, rtol=0, atol=1e-12)
    # the same samples twice as far apart are smoothed less (a larger alpha)
    slow = run(OneEuro(FPS, **frame_defaults()), x, np.arange(90) / (FPS / 2))
    assert np.abs(slow - x).mean() < np.abs(plain - x).mean()
    # a timestamp that does not advance falls back to 1/freq
    stuck = run(OneEuro(FPS, **frame_defaults()), x, np.zeros(90))
    np.testing.assert_allclose(stuck, plain, rtol=0, atol=1e-12)


def test_non_finite_frames_do_not_poison_the_state():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(6, 75, 3))
    f, clean = OneEuro(FPS, **frame_defaults()), OneEuro(FPS, **frame_defaults())
    out = [f(x[0]), f(x[1])]
    clean(x[0]), clean(x[1])  # the same stream without the bad frames
    bad = x[2].copy()
    bad[10, 1] = np.nan
    held = f(bad)
    np.testing.assert_array_equal(held, out[-1])  # the last good output
    inf = x[3].copy()
    inf[0, 0] = np.inf
    np.testing.assert_array_equal(f(inf), out[-1])
    assert f.bad_frames == 2
    for k in (4, 5):
        np.testing.assert_allclose(f(x[k]), clean(x[k]), rtol=0, atol=1e-12)
    assert np.isfinite(f(x[5])).all()
    held[0, 0] = 99.0  # the returned array is a copy, not the state
    assert f(x[5])[0, 0] != 99.0


def test_a_bad_first_frame_is_passed_through_and_counted():
    f = OneEuro(FPS)
    x = np.array([np.nan, 1.0])
    y = f(x)
    assert np.isnan(y[0]) and y[1] == 1.0 and f.bad_frames == 1
    np.testing.assert_array_equal(f(np.array([2.0, 3.0])), [2.0, 3.0])  # the first good frame starts


def test_output_keeps_the_float_dtype():
    f = OneEuro(FPS)
    assert f(np.zeros((75, 3), np.float32)).dtype == np.float32
    assert f(np.zeros((75, 3), np.float32)).dtype == np.float32
    assert OneEuro(FPS)(np.zeros(3, np.int64)).dtype == np.float64


def test_a_changed_shape_is_an_error():
    f = OneEuro(FPS)
    f(np.zeros((75, 3)))
    with pytest.raises(ValueError, match=r"expected samples of shape \(75, 3\)"):
        f(np.zeros((74, 3)))


@pytest.mark.parametrize("kwargs, word", [
    ({"freq": 0}, "freq"), ({"freq": -60}, "freq"), ({"freq": float("nan")}, "freq"),
    ({"min_cutoff": 0}, "min_cutoff"), ({"d_cutoff": -1}, "d_cutoff"),
    ({"d_cutoff": float("inf")}, "d_cutoff"),
    ({"beta": -0.1}, "beta"), ({"beta": float("nan")}, "beta"),
])
def test_parameters_are_validated(kwargs, word):
    args = {"freq": FPS} | kwargs
    with pytest.raises(ValueError, match=rf"expected {word}.*(positive|>= 0)"):
        OneEuro(**args)


def test_the_update_is_the_papers_written_out():
    """The in-place update equals Algorithm 1 of the paper written out plainly, on jittered timestamps."""
    rng = np.random.default_rng(3)
    xs = np.cumsum(rng.normal(0, 0.02, (120, 5, 3)), axis=0)
    ts = np.cumsum(rng.uniform(0.5, 1.5, 120)) / FPS
    p = frame_defaults()
    got = run(OneEuro(FPS, **p), xs, ts)

    def alpha(fc, dt):
        tau = 1.0 / (2 * np.pi * fc)
        return 1.0 / (1.0 + tau / dt)

    x_hat, dx_hat, want = xs[0].copy(), np.zeros_like(xs[0]), [xs[0]]
    for x, t_prev, t in zip(xs[1:], ts[:-1], ts[1:], strict=True):
        dt = t - t_prev
        dx_hat = dx_hat + alpha(p["d_cutoff"], dt) * ((x - x_hat) / dt - dx_hat)
        x_hat = x_hat + alpha(p["min_cutoff"] + p["beta"] * np.abs(dx_hat), dt) * (x - x_hat)
        want.append(x_hat)
    np.testing.assert_allclose(got, np.stack(want), rtol=1e-12, atol=1e-15)


def test_a_finite_sample_whose_sum_overflows_is_still_good():
    f = OneEuro(FPS, **frame_defaults())
    big = np.full((75, 3), 1e307)  # finite, but its sum is inf
    with np.errstate(over="ignore"):
        assert np.isfinite(f(big)).all() and np.isfinite(f(big)).all() and f.bad_frames == 0


def test_a_first_sample_of_any_memory_layout_starts_the_state():
    """The state is kept flat (the compiled update writes it in place): a first sample that is a
    transposed or strided view must give the same stream as a contiguous one."""
    rng = np.random.default_rng(5)
    xs = rng.normal(size=(20, 3, 75)).astype(np.float32)
    a, b = OneEuro(FPS), OneEuro(FPS)
    out_a = [a(np.ascontiguousarray(x.T)) for x in xs]
    out_b = [b(x.T) for x in xs]  # (75, 3) views, Fortran order
    for p, q in zip(out_a, out_b, strict=True):
        np.testing.assert_array_equal(p, q)
    assert np.max(np.abs(out_a[-1] - xs[-1].T)) < np.max(np.abs(xs[-1].T - xs[0].T))  # it moved
