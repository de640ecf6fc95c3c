"""The README's viewer picture: the demo replayed through the engine with ``--view``, shot in Chromium.

    .venv/bin/python docs/viewer_screenshot.py [--out docs/images/viewer.png] [--at 12]

Uses the tests' DevTools client (``tests/test_viewer.py``: Chromium driven over its DevTools protocol).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "viewer.png")
    ap.add_argument("--at", type=float, default=12.0, help="seconds into the replay")
    ap.add_argument("--port", type=int, default=8799)
    a = ap.parse_args(argv)
    from test_viewer import DevTools

    replay = subprocess.Popen([str(REPO / ".venv" / "bin" / "syncviolin"), "replay", "realtime/demo/demo.ogg",
                               "--view", f"127.0.0.1:{a.port}", "--osc", "127.0.0.1:9", "--quiet"], cwd=REPO)
    browser = None
    try:
        time.sleep(4.0)  # the engine loads and starts the page's server
        browser = DevTools()
        browser.call("Page.navigate", url=f"http://127.0.0.1:{a.port}/")
        browser.wait_for("window.syncviolinView && syncviolinView.drawn", timeout=30)
        time.sleep(max(0.0, a.at - 4.0))
        _, png = browser.screenshot()
        a.out.write_bytes(png)
        print(f"wrote {a.out}")
    finally:
        if browser is not None:
            browser.close()
        replay.terminate()
        replay.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
