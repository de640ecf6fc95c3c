"""Overload and starvation: a paced replay in its own process with a CPU hog of 16 busy processes per
core for 3 s (``realtime.faults.measure_overload``, what ``docs/overload.py`` prints for the README)."""

from __future__ import annotations

import numpy as np
import pytest

from realtime.faults import CpuHog, back_to_real_time, measure_overload


def test_the_engine_sheds_under_a_cpu_hog_and_is_back_to_real_time_within_a_second():
    r = measure_overload(before_s=3.0, hog_s=3.0, after_s=3.0, per_core=16)
    e = r["engine"]
    assert r["hog"]["processes"] >= 16 and r["hog"]["seconds"] >= 3.0
    assert e["chunk_errors"] == 0 and e["sink_errors"] == 0
    # every frame the engine sent arrived; frame numbers jump only where frames were dropped (counted)
    assert r["every_frame_arrived"] and r["frame_numbers_jump_by_the_dropped"], r
    assert e["sent"] > 0.5 * 60 * 9  # it kept answering through the hog (9 s at 60 fps in all)
    # the bounded ring (2 s) and the skipping of stale audio bound the latency even under the hog
    assert e["latency_ms"]["max"] < 2000, r
    back = r["back_to_real_time_s"]
    assert back is not None and back <= 1.0, r  # every frame < 50 ms late from then on
    assert r["late"]["later"]["late_ms_p99"] < 50, r
    rss = r["rss_mib"]
    assert rss["peak"] - rss["before"] < 10 and rss["end"] - rss["before"] < 10, r  # memory flat


def test_back_to_real_time_reads_the_last_late_frame_within_the_horizon():
    t = np.arange(0.0, 5.0, 0.1)
    late = np.where((t > 1.0) & (t < 2.05), 0.3, 0.001)
    assert back_to_real_time(t, late, 1.5) == pytest.approx(0.6)  # the frame after the last late one
    assert back_to_real_time(t, late, 2.2) == 0.0
    assert back_to_real_time(t, np.full_like(t, 0.3), 1.0) is None  # still late at the horizon
    assert back_to_real_time(t, late, 9.0) is None  # nothing arrived after


def test_the_cpu_hog_ends_by_itself():
    hog = CpuHog(0.3, per_core=1).start()
    assert hog.wait() - hog.t_start < 10.0 and hog.processes >= 1
