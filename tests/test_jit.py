"""The compiled per-frame kernels (numba): compiled when their module is imported, never inside the loop."""

from __future__ import annotations

from models import features
from realtime import fingering, onsets, smoothing
from realtime.osc import encode


def test_kernels_are_compiled_at_import_and_cached():
    """Each kernel has its signatures written out (numba compiles them at import, so a first call in the
    real-time loop does not stop it to compile) and is cached on disk (later starts load it)."""
    for k in (features._mel_log, features._logmel_frames, smoothing._update, onsets._rise,
              encode._frame_profile_nb, fingering._ema, fingering._viterbi_step):
        assert k.signatures, f"{k.__name__} has no compiled signature: it would compile in the loop"
        assert type(k._cache).__name__ == "FunctionCache", f"{k.__name__} is not cached"
    assert len(smoothing._update.signatures) == 2  # float32 (the model's joints) and float64 samples
