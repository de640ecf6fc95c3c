"""Stopping a long-running command cleanly: SIGINT (Ctrl-C) and SIGTERM (``kill``, systemd) set an event.

``run``, ``replay``, ``listen`` and ``view`` all stop this way, so that each writes its report (and
``listen`` its recording) whichever of the two arrives. The handlers are installed even where the process
started with SIGINT ignored — what a shell does to a job it starts with ``&`` when job control is off —
so that ``kill -INT`` stops such a job too instead of being lost. A second signal while stopping raises
KeyboardInterrupt, for a stop that hangs.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """While inside, SIGINT and SIGTERM set ``stop``; the old handlers are put back on leaving.

    Only in the main thread (signals cannot be caught elsewhere: nothing is changed there).
    """
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)
