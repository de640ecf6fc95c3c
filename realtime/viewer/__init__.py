"""The browser viewer: the streamed violinist drawn live in 3D (``syncviolin view``, ``--view``).

:class:`ViewerServer` serves the page (everything offline, in ``static/``) and pushes the newest frame to
browsers over Server-Sent Events; inside the engine it is a sink (``viewer.sink``). :class:`OscListener`
feeds it from the engine's OSC instead (``syncviolin view``); :func:`main_view` is that command.
"""

from __future__ import annotations

import sys
import threading

from ..signals import stop_on_signals
from .osc_in import OscListener, parse_hostport, to_native
from .server import ViewerServer, exposure_warning, skeleton_info

__all__ = ["OscListener", "ViewerServer", "exposure_warning", "main_view", "parse_hostport", "skeleton_info",
           "to_native"]


def main_view(listen: str, http: str, coords: str) -> int:
    """``syncviolin view``: OSC in on ``listen`` (HOST:PORT, UDP), the page on ``http`` (HOST:PORT).

    ``coords``: the sender's coordinate preset (zup, unity, unreal). Runs until Ctrl-C or SIGTERM; returns
    0. Raises :class:`realtime.errors.EngineError` for a bad address or a port in use. Prints one warning
    line when the page is served beyond the loopback, and the first few bad datagrams' reasons.
    """
    osc_host, osc_port = parse_hostport(listen, "--listen")
    http_host, http_port = parse_hostport(http, "--http")
    viewer = ViewerServer(http_host, http_port)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    listener = OscListener(viewer, osc_host, osc_port, coords=coords, log=log)
    listener.start()
    send_to = f"{'127.0.0.1' if osc_host in ('0.0.0.0', '::') else osc_host}:{listener.port}"
    example = f"syncviolin replay FILE --osc {send_to}" + (f" --coords {coords}" if coords != "zup" else "")
    viewer.hint = f"listening for OSC on udp {osc_host}:{listener.port} — start the engine, e.g. {example}"
    try:
        viewer.start()
    except BaseException:
        listener.close()
        raise
    try:
        with stop_on_signals(threading.Event()) as stop:
            print(f"syncviolin view: open {viewer.url}  (OSC in on udp {osc_host}:{listener.port}, "
                  f"coords {coords}; Ctrl-C to stop)", file=sys.stderr, flush=True)
            warning = exposure_warning(viewer.host, viewer.port, "the view page")
            if warning:
                print(warning, file=sys.stderr, flush=True)
            while not stop.wait(0.5):
                pass
    except KeyboardInterrupt:  # a second signal while stopping
        pass
    finally:
        listener.close()
        viewer.close()
    print(f"syncviolin view: {listener.published} frames shown, {listener.datagrams} datagrams, "
          f"bad_datagrams {listener.bad_datagrams}", file=sys.stderr)
    return 0
