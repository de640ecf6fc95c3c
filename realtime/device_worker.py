"""One live input connection in a process of its own (``syncviolin run --reconnect``).

PortAudio cannot be recovered inside a process once a JACK server it used has gone: ``Pa_Terminate``
then fails an assertion in ``pa_jack.c`` (the process aborts), and a second PortAudio instance crashes
in libjack's ``jack_client_open``. So with ``--reconnect`` every connection to the input device runs
here, in a fresh process: it opens :class:`realtime.sources.LiveSource` by device name, converts to
the model rate as usual, and writes the chunks to stdout; when the device fails it writes the reason
and exits. The engine process (:class:`realtime.sources.ReconnectingSource`) reads them and starts a
new worker to retry.

Messages on stdout, each ``kind`` (1 byte) + payload length (uint32, little-endian) + payload:

- ``R`` ready: JSON ``{"name", "hostapi", "label", "describe", "samplerate"}``;
- ``C`` a chunk: :data:`realtime.sources.CHUNK_HEAD` (t_handover, media_time, overflow,
  device_overflow, sanitized, clipped; the last two counted since the start of this connection) +
  float32 samples;
- ``W`` waiting (with ``retry_seconds``): the device is not there yet; why, UTF-8. The worker tries again
  every ``retry_seconds``, reinitialising PortAudio in between (``sd._terminate()`` / ``sd._initialize()``:
  PortAudio lists the devices, and sees a JACK server, only as they were when it was initialised; safe
  here, as this process never streamed from a server that went away);
- ``E`` the device failed or could not be opened: the message, UTF-8 (the worker then exits; status 2
  when the device could not be opened, 1 when it failed while streaming).

``t_handover`` is ``time.perf_counter()`` (CLOCK_MONOTONIC, the same clock in every process).
"""

from __future__ import annotations

import json
import signal
import sys
import time
from typing import BinaryIO

import numpy as np

from realtime.sources import CHUNK_HEAD, HEADER  # the messages' layout, shared with the reading side


def write_message(out: BinaryIO, kind: bytes, payload: bytes) -> None:
    out.write(HEADER.pack(kind, len(payload)))
    out.write(payload)
    out.flush()


def main(argv: list[str] | None = None) -> int:
    """``python -m realtime.device_worker JSON``: JSON holds LiveSource's arguments (device by name,
    optionally with ``hostapi``: the host API's name the device must belong to)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the engine process stops it (SIGTERM / SIGKILL)
    args = json.loads((argv if argv is not None else sys.argv[1:])[0])
    out = sys.stdout.buffer
    from realtime.sources import LiveSource, SourceError, _find_input, _sounddevice

    device, hostapi, retry = args.pop("device"), args.pop("hostapi", None), args.pop("retry_seconds", None)
    while True:
        try:
            src = LiveSource(_find_input(device, hostapi), **args)
            src.start()
            break
        except SourceError as e:
            if retry is None:
                write_message(out, b"E", str(e).encode())
                return 2
            try:
                write_message(out, b"W", str(e).encode())
            except BrokenPipeError:
                return 1
        time.sleep(retry)
        sd = _sounddevice()
        sd._terminate()
        sd._initialize()
    ready = {"name": src.device_name, "hostapi": src.hostapi, "label": src.label,
             "describe": src.describe(), "samplerate": src.samplerate}
    try:
        write_message(out, b"R", json.dumps(ready).encode())
        for c in src.chunks():
            head = CHUNK_HEAD.pack(c.t_handover, c.media_time, c.overflow, c.device_overflow,
                                   src.sanitized_samples, src.clipped_samples)
            write_message(out, b"C", head + np.ascontiguousarray(c.samples, np.float32).tobytes())
        write_message(out, b"E", (src.error or f"input from device {src.label} ended").encode())
    except BrokenPipeError:  # the engine process went away or gave up on this connection
        return 1
    # no close: with the server gone it may hang, and this process ends here anyway
    return 1


if __name__ == "__main__":
    import os

    code = main()
    sys.stdout.flush()
    os._exit(code)  # skip PortAudio's exit handler: with the server gone it aborts or hangs
