import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"


def _data_root() -> tuple[Path, str]:
    """Where the external data sets are read from, and why: as ``make data`` and ``make test`` choose it."""
    if os.environ.get("SYNCVIOLIN_DATA"):
        return Path(os.environ["SYNCVIOLIN_DATA"]), os.environ.get("SYNCVIOLIN_DATA_FROM", "SYNCVIOLIN_DATA")
    shared = REPO.parent / "shared" / "data"
    if shared.is_dir():
        return shared, "../shared/data beside the checkout"
    return REPO / "data" / "sources", "data/sources (make fetch-data)"


SHARED_DATA, DATA_FROM = _data_root()
# .ci/run sets this: there the data sets are beside the checkout, and a test that would skip for want of
# them fails instead, so that CI cannot pass by skipping.
REQUIRE_DATA = os.environ.get("SYNCVIOLIN_REQUIRE_DATA", "") not in ("", "0")
# what each data set is, by its folder under the data root
DATA_SETS = {
    "ytvf": "YTVF annotations",
    "tnua": "TNUA annotations",
    "real/iowa_violin": "the real Iowa violin notes",
    "real/rooms": "the real room impulse responses",
    "real/coler2011_violin": "the real Coler2011 violin phrases",
}
DATA_HINT = "run `make fetch-data` or pass DATA=…"


def data_dir(name: str) -> Path:
    """The folder of one external data set; the calling test skips with one clear reason when it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir() or not any(path.iterdir()):
        reason = f"{DATA_SETS[name]} not found at {path} (from {DATA_FROM}): {DATA_HINT}"
        if REQUIRE_DATA:
            pytest.fail(f"SYNCVIOLIN_REQUIRE_DATA is set and {reason}", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The data root (../shared/data, DATA, or data/sources) with the YTVF and TNUA annotations in it."""
    data_dir("ytvf")
    data_dir("tnua")
    return SHARED_DATA


@pytest.fixture(scope="session")
def ytvf_dir() -> Path:
    return data_dir("ytvf")


@pytest.fixture(scope="session")
def tnua_dir() -> Path:
    return data_dir("tnua")


@pytest.fixture(scope="session")
def built(shared_data, tmp_path_factory):
    """A dataset built from three real YTVF pieces (one per split; skipped without the data), once a
    session."""
    from offline_train.dataset import build as B

    out = tmp_path_factory.mktemp("ds")
    rc = B.main(["--ytvf", str(shared_data / "ytvf"), "--out", str(out), "--pieces", "3",
                 "--renderer", "builtin", "--seed", "7"])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def built_fixture(tmp_path_factory):
    """The three hand-written YTVF fixture pieces (tests/fixtures/ytvf): one per split, a few seconds."""
    from offline_train.dataset import build as B

    out = tmp_path_factory.mktemp("ds_fixture")
    rc = B.main(["--ytvf", str(FIXTURES / "ytvf"), "--out", str(out), "--renderer", "builtin", "--seed", "7"])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def demo_take(tmp_path_factory) -> tuple[Path, Path]:
    """The shipped model over realtime/demo/demo.ogg, by ``syncviolin infer --out … --bvh …`` (run once a
    session): the npz and the BVH."""
    from realtime import cli

    root = tmp_path_factory.mktemp("demo_take")
    npz, bvh = root / "demo.npz", root / "demo.bvh"
    demo = REPO / "realtime" / "demo" / "demo.ogg"
    assert cli.main(["infer", str(demo), "--out", str(npz), "--bvh", str(bvh), "--quiet"]) == 0
    return npz, bvh


@pytest.fixture(scope="session")
def demo_joints(demo_take):
    """(T, 75, 3) float64: the shipped model's joints over the demo (the infer npz's)."""
    import numpy as np

    with np.load(demo_take[0]) as z:
        return z["joints"].astype(np.float64)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Close with what was skipped for want of data, and how to get it."""
    counts: dict[str, int] = {}
    for report in terminalreporter.stats.get("skipped", []):
        reason = str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else ""
        if DATA_HINT in reason:
            reason = reason.removeprefix("Skipped: ")
            counts[reason] = counts.get(reason, 0) + 1
    if counts:
        terminalreporter.section("skipped for want of external data")
        for reason, n in counts.items():
            terminalreporter.write_line(f"{n} test(s): {reason}")


def export_test_model(path: Path, k: int = 0, seed: int = 0, feat=None, mel_mean=None) -> Path:
    """An untrained rt causal stack with look-ahead k, exported as a streaming model file.

    The motion network gets a standing mean pose so that joints look like a body.
    """
    import numpy as np
    import torch

    from models import skeleton as S
    from models.export import StreamingStack, export_onnx, metadata
    from models.features import FeatureConfig
    from models.networks import BowingFingeringNet, MotionNet, preset

    torch.manual_seed(seed)
    cfg = preset("rt", "causal", k)
    bf, mo = BowingFingeringNet(cfg), MotionNet(cfg)
    pose = np.zeros((S.N_JOINTS, 3), np.float32)
    pose[:, 2] = np.linspace(0.1, 1.7, S.N_JOINTS)
    mo.set_pose_stats(pose, 0.05)
    mean = np.linspace(-9, -3, 128).astype(np.float32) if mel_mean is None else mel_mean
    std = np.linspace(1, 3, 128).astype(np.float32)
    stack = StreamingStack(bf, mo, mean, std)
    feat = feat or FeatureConfig()
    export_onnx(stack, str(path), metadata(cfg, feat, mean, std, "unit-test model (untrained)"))
    return path


@pytest.fixture(scope="session")
def test_models(tmp_path_factory) -> dict[int, Path]:
    """Streaming model files with look-ahead 0 and 2 (untrained), exported once per session."""
    root = tmp_path_factory.mktemp("models")
    return {k: export_test_model(root / f"rt_k{k}.onnx", k) for k in (0, 2)}


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """Terminate a helper process started by a test (kill it if it does not go)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Collector:
    """A UDP socket on 127.0.0.1 (a free port, or ``port``) whose thread keeps every datagram as it comes.

    ``grams``: the datagrams; :meth:`args` decodes them (``realtime.osc.decode_datagram``); :meth:`drain`
    waits until nothing has come for a while; :meth:`close` lets the last ones land first."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.grams: list[bytes] = []
        self.last = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.grams.append(self.sock.recv(65536))
                self.last = time.monotonic()
            except TimeoutError:
                continue
            except OSError:
                return

    def args(self, address: str) -> list[tuple]:
        """The arguments of every message to ``address`` received so far, in order."""
        from realtime.osc import decode_datagram

        return [m.args for g in list(self.grams) for m in decode_datagram(g) if m.address == address]

    def drain(self, quiet_s: float = 0.3) -> list[bytes]:
        """Everything received, once nothing has come for ``quiet_s``."""
        while time.monotonic() - self.last < quiet_s:
            time.sleep(0.05)
        return list(self.grams)

    def close(self, settle: float = 0.1) -> None:
        time.sleep(settle)
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def blender_or_skip() -> str:
    """The path of Debian's ``blender``; without it a skip, or a failure where SYNCVIOLIN_REQUIRE_DATA is
    set (CI installs it: a Blender test must not pass there by skipping)."""
    import shutil

    blender = shutil.which("blender")
    if blender is None:
        reason = "blender is not installed (Debian package blender)"
        if REQUIRE_DATA:
            pytest.fail(f"SYNCVIOLIN_REQUIRE_DATA is set and {reason}", pytrace=False)
        pytest.skip(reason)
    return blender

