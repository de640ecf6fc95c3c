"""A soak with faults (the README's soak figures): ``docs/soak.sh MINUTES [OUT_DIR]``.

Two engines run for MINUTES, each in its own process, beside a ``syncviolin listen`` recorder and a
``syncviolin view`` page:

- *replay*: ``syncviolin replay`` of the shipped demo in a loop, paced, to the recorder, the view and a
  receiver in this process that notes when every frame arrives;
- *live*: ``syncviolin run --device system`` on a JACK dummy server (PortAudio's JACK host API), to a
  second receiver here that notes the input state of every status message.

Every ``--period`` seconds (default 300) the same faults come, one after another:

- *receiver*: the replay's receiver here closes its port (ICMP port unreachable) for 20 s, then opens it
  again; recovery: from the reopening to the first frame that arrives;
- *burst*: ``--burst`` malformed datagrams (every class of ``realtime.faults.bad_datagrams``, seeded) into
  the recorder's and the view's ports; both must live on, count them, and the recorder lose no frame;
- *hog*: ``--hog-per-core`` busy processes per core for 20 s; recovery: from the hog's end until every
  frame arrives less than 50 ms late;
- *jack*: the JACK server is stopped, and started again 5 s later; recovery: from its start to the first
  status message that says ``running`` and the first frame after it.

The last ``--clean`` seconds (default 70) have no fault. At the end: frames, drops, every counter of
the four processes, recovery times per fault, resident memory over time (sampled every 10 s; growth
after the first minute) and whether the joints of the last minute, as recorded, equal those of an
unpaced ``syncviolin infer`` over the same looped audio. Written to OUT_DIR: ``soak.json``, ``soak.png``
(lateness and memory over time, the faults marked) and each process's log.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from realtime.faults import (  # noqa: E402
    DEMO,
    CpuHog,
    FrameWatch,
    back_to_real_time,
    bad_datagrams,
    lateness,
    rss_kb,
    window_figures,
)

FAULTS = ("receiver", "burst", "hog", "jack")
OFFSETS = {"receiver": 0.1, "burst": 0.3, "hog": 0.5, "jack": 0.7}  # where in each period, as a fraction
FAULT_S = {"receiver": 20.0, "burst": 10.0, "hog": 20.0, "jack": 5.0}
RSS_EVERY_S = 10.0


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def syncviolin(*args: str) -> list[str]:
    return [sys.executable, "-m", "realtime", *args]


class Jack:
    """A JACK dummy server of a name of its own (48 kHz, 256-frame periods), stopped and started again."""

    def __init__(self, out: Path) -> None:
        self.jackd = shutil.which("jackd")
        if self.jackd is None:
            raise SystemExit("soak: jackd is not installed (Debian: make system-deps)")
        self.name = f"syncviolin-soak-{os.getpid()}"
        self.env = dict(os.environ, JACK_DEFAULT_SERVER=self.name, JACK_NO_AUDIO_RESERVATION="1",
                        JACK_NO_START_SERVER="1")
        self.log = open(out / "jackd.log", "a")
        self.proc: subprocess.Popen | None = None

    def start(self) -> float:
        for leftover in Path("/dev/shm").glob(f"jack_sem.*_{self.name}_*"):  # dead clients' semaphores
            leftover.unlink(missing_ok=True)
        cmd = [self.jackd, "-n", self.name, "--no-realtime", "-d", "dummy", "-r", "48000", "-p", "256"]
        self.proc = subprocess.Popen(cmd, env=self.env, stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            out = subprocess.run(["jack_lsp"], env=self.env, capture_output=True, text=True, timeout=10)
            if "system:capture_1" in out.stdout:
                return time.monotonic()
            time.sleep(0.05)
        raise RuntimeError("jackd did not start within 20 s; see jackd.log")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


def burst(ports: list[int], n: int, seed: int) -> int:
    """``n`` bad datagrams to every port in ``ports``, paced (8 per 2 ms); returns how many went to each."""
    rng = np.random.default_rng(seed)
    classes = [d for _, d in bad_datagrams(rng)]
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i in range(n):
            data = classes[int(rng.integers(len(classes)))]
            for p in ports:
                try:
                    s.sendto(data, ("127.0.0.1", p))
                except OSError:  # too large for UDP (the 65000-byte address) or refused: still a try
                    pass
            sent += 1
            if i % 8 == 7:
                time.sleep(0.002)
    return sent


def schedule(total_s: float, period_s: float, clean_s: float) -> list[tuple[float, str]]:
    """(seconds from the start, fault) for every fault that ends before the clean last part."""
    out = []
    k = 0
    while k * period_s < total_s:
        for f in FAULTS:
            t = (k + OFFSETS[f]) * period_s
            if t + FAULT_S[f] + 15.0 <= total_s - clean_s:
                out.append((t, f))
        k += 1
    return sorted(out)


def last_line(path: Path, prefix: str) -> str:
    lines = [s for s in path.read_text(errors="replace").splitlines() if s.startswith(prefix)]
    return lines[-1] if lines else ""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("minutes", type=float)
    p.add_argument("out", type=Path, nargs="?", default=REPO / "out" / "soak")
    p.add_argument("--period", type=float, default=300.0, help="s between rounds of faults (default 300)")
    p.add_argument("--clean", type=float, default=70.0, help="s without faults at the end (default 70)")
    p.add_argument("--burst", type=int, default=3000, help="bad datagrams per burst (default 3000)")
    p.add_argument("--hog-per-core", type=int, default=2, help="busy processes per core (default 2)")
    p.add_argument("--model", type=Path, default=None)
    a = p.parse_args()
    total = a.minutes * 60.0
    if total < a.clean + 60:
        raise SystemExit(f"soak: expected at least {(a.clean + 60) / 60:.1f} minutes")
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    model = ["--model", str(a.model)] if a.model else []
    plan = schedule(total, a.period, a.clean)
    log(f"soak of {a.minutes:g} min into {out}: {len(plan)} faults, the last {a.clean:g} s clean")

    jack = Jack(out)
    jack.start()
    watch_a, watch_b = FrameWatch(), FrameWatch()
    port_listen, port_view = free_port(), free_port()
    logs = {k: open(out / f"{k}.log", "w") for k in ("listen", "view", "replay", "live")}
    procs: dict[str, subprocess.Popen] = {}
    procs["listen"] = subprocess.Popen(
        syncviolin("listen", "--port", str(port_listen), "--out", str(out / "received.npz"), "--idle", "inf",
                   "--checkpoint", "60", "--quiet", "--json-stats", str(out / "listen.json")),
        cwd=REPO, stderr=logs["listen"])
    procs["view"] = subprocess.Popen(syncviolin("view", "--listen", f"127.0.0.1:{port_view}", "--http",
                                                "127.0.0.1:0"), cwd=REPO, stderr=logs["view"])
    procs["live"] = subprocess.Popen(
        syncviolin("run", "--device", "system", "--channel", "0", "--quiet", *model,
                   "--osc", f"127.0.0.1:{watch_b.port}", "--json-stats", str(out / "live.json")),
        cwd=REPO, env=jack.env, stderr=logs["live"])
    time.sleep(2.0)
    t0 = time.monotonic()
    procs["replay"] = subprocess.Popen(
        syncviolin("replay", str(DEMO), "--loop", "--stop-after", f"{total:.0f}", "--quiet", *model,
                   "--osc", f"127.0.0.1:{port_listen}", "--osc", f"127.0.0.1:{port_view}",
                   "--osc", f"127.0.0.1:{watch_a.port}", "--json-stats", str(out / "replay.json")),
        cwd=REPO, stderr=logs["replay"])

    rss: dict[str, list] = {k: [] for k in procs}
    stop_sampling = threading.Event()

    def sample() -> None:
        while True:
            now = time.monotonic()
            for k, pr in procs.items():
                kb = rss_kb(pr.pid)
                if kb is not None:
                    rss[k].append((now - t0, kb))
            if stop_sampling.wait(RSS_EVERY_S):
                return

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    events: list[dict] = []
    alive_after: list[dict] = []
    try:
        from tqdm import tqdm
        bar = tqdm(total=len(plan), desc="faults", unit="fault", file=sys.stderr)
    except ImportError:
        bar = None
    for t_at, fault in plan:
        while time.monotonic() < t0 + t_at:
            time.sleep(min(1.0, t0 + t_at - time.monotonic()))
        ev: dict = {"fault": fault, "at_s": round(time.monotonic() - t0, 1)}
        if fault == "receiver":
            watch_a.away()
            time.sleep(FAULT_S[fault])
            n_before = len(watch_a.rows)
            t_back = time.monotonic()
            watch_a.back()
            t_end = t_back + 10
            while len(watch_a.rows) == n_before and time.monotonic() < t_end:
                time.sleep(0.005)
            ev["recovery_s"] = (round(watch_a.rows[n_before][0] - t_back, 3) if len(watch_a.rows) > n_before
                                else None)
            ev["t_end"] = t_back - t0
        elif fault == "burst":
            t_a = time.monotonic()
            ev["datagrams_to_each"] = burst([port_listen, port_view], a.burst, seed=len(events))
            ev["took_s"] = round(time.monotonic() - t_a, 2)
            time.sleep(1.0)
            ev["listen_alive"] = procs["listen"].poll() is None
            ev["view_alive"] = procs["view"].poll() is None
            ev["t_end"] = time.monotonic() - t0
        elif fault == "hog":
            hog = CpuHog(FAULT_S[fault], a.hog_per_core).start()
            hog.wait()
            ev["processes"] = hog.processes
            ev["t_start"], ev["t_end"] = hog.t_start - t0, hog.t_end - t0
        elif fault == "jack":
            n_states = len(watch_b.statuses)
            jack.stop()
            t_stop = time.monotonic()
            time.sleep(FAULT_S[fault])
            t_start = jack.start()
            t_end = t_start + 30
            back = None
            while time.monotonic() < t_end and back is None:
                for t, args in watch_b.statuses[n_states:]:
                    if t > t_start and args[5] == "running":
                        back = t
                        break
                time.sleep(0.05)
            frame_after = next((r[0] for r in watch_b.rows if back is not None and r[0] > back), None)
            states = [args[5] for t, args in watch_b.statuses[n_states:] if t < (back or math.inf)]
            ev["states_seen"] = sorted(set(states))
            ev["lost_noticed_s"] = next((round(t - t_stop, 3) for t, args in watch_b.statuses[n_states:]
                                         if t > t_stop and args[5] != "running"), None)
            ev["recovery_s"] = None if back is None else round(back - t_start, 3)
            ev["first_frame_after_s"] = None if frame_after is None else round(frame_after - t_start, 3)
            ev["t_end"] = t_start - t0
        events.append(ev)
        log(f"{fault}: {json.dumps({k: v for k, v in ev.items() if k not in ('fault',)})}")
        if bar is not None:
            bar.update(1)
        alive_after.append({k: pr.poll() is None for k, pr in procs.items()})
    if bar is not None:
        bar.close()
    log("faults done; waiting for the replay to end")
    procs["replay"].wait(total + 120)
    time.sleep(2.0)
    for k in ("listen", "view", "live"):
        procs[k].send_signal(signal.SIGINT)
    codes = {k: pr.wait(60) for k, pr in procs.items()}
    stop_sampling.set()
    sampler.join(5)
    watch_a.close()
    watch_b.close()
    jack.stop()
    for f in logs.values():
        f.close()

    replay = json.loads((out / "replay.json").read_text())
    live = json.loads((out / "live.json").read_text())
    listen = json.loads((out / "listen.json").read_text())
    rec = np.load(out / "received.npz")
    table = watch_a.table()
    late = lateness(table)
    ta = table[:, 0] - t0
    for ev in events:
        if ev["fault"] == "hog":
            ev["recovery_s"] = back_to_real_time(ta, late, ev["t_end"])
            ev["late_during"] = window_figures(ta, late, ev["t_start"], ev["t_end"])

    # the joints of the last minute against an unpaced run over the same looped audio
    import soundfile as sf

    y, sr = sf.read(DEMO, dtype="float32")
    frames = rec["frame"].astype(np.int64)
    fps = float(rec["fps"])
    loops = int(math.ceil((frames.max() + 2) / fps * sr / len(y))) + 1
    looped = out / "looped.wav"
    sf.write(looped, np.tile(y, loops), sr, subtype="FLOAT")
    log(f"clean run: infer over {loops} loops of the demo")
    clean_npz = out / "clean.npz"
    subprocess.run(syncviolin("infer", str(looped), "--out", str(clean_npz), "--quiet", *model), cwd=REPO,
                   check=True)
    looped.unlink()
    clean = np.load(clean_npz)
    last = frames >= frames.max() - int(60 * fps)
    index = {int(f): k for k, f in enumerate(clean["frame"])}
    pairs = [(k, index[int(f)]) for k, f in zip(np.flatnonzero(last), frames[last], strict=True)
             if int(f) in index]
    diff = (float(np.abs(rec["joints"][[k for k, _ in pairs]] - clean["joints"][[m for _, m in pairs]]).max())
            if pairs else math.nan)
    received_last = int(last.sum())

    def growth(k: str) -> dict:
        r = np.array(rss[k], dtype=np.float64).reshape(-1, 2)
        after = r[r[:, 0] >= 60.0]
        if not len(after):
            return {}
        return {"after_1_min_mib": round(after[0, 1] / 1024, 1), "max_mib": round(r[:, 1].max() / 1024, 1),
                "end_mib": round(r[-1, 1] / 1024, 1),
                "growth_after_1_min_mib": round((after[:, 1].max() - after[0, 1]) / 1024, 1)}

    report = {
        "minutes": a.minutes, "exit_codes": codes,
        "replay": {k: replay[k] for k in ("frames", "sent", "dropped", "caught_up", "chunk_errors",
                                          "sink_errors", "source_overflows", "latency_ms")},
        "replay_destinations": [{k: d.get(k) for k in ("destination", "sent", "errors", "errors_by_kind")}
                                for d in replay["osc"]["destinations"]],
        "live": {k: live.get(k) for k in ("frames", "sent", "dropped", "chunk_errors", "sink_errors",
                                          "input_restarts", "input")},
        "listen": listen,
        "view": last_line(out / "view.log", "syncviolin view:"),
        "recorded_frames": int(len(frames)),
        "recorded_frames_contiguous": bool(np.all(np.diff(frames) == 1)),
        "faults": events,
        "all_alive_after_every_fault": all(all(d.values()) for d in alive_after),
        "rss": {k: growth(k) for k in rss},
        "last_minute": {"frames_compared": len(pairs), "frames_recorded": received_last,
                        "max_abs_diff_m": diff, "equal": bool(pairs and diff == 0.0)},
        "lateness": {"all": window_figures(ta, late, 2.0, math.inf)},
    }
    (out / "soak.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    np.savez_compressed(out / "timeline.npz", arrival_s=ta, late_s=late,
                        **{f"rss_{k}": np.array(v, dtype=np.float64).reshape(-1, 2) for k, v in rss.items()})
    picture(out, ta, late, rss, events)
    print(json.dumps(report, indent=2, default=str))
    return 0


def picture(out: Path, t: np.ndarray, late: np.ndarray, rss: dict, events: list[dict]) -> None:
    """soak.png: how late each replay frame arrived, and every process's resident memory, over the soak."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib is not installed: no soak.png (pip install -e '.[train]')")
        return
    colours = {"receiver": "tab:blue", "burst": "tab:orange", "hog": "tab:red", "jack": "tab:purple"}
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    if len(t):  # the latest frame of every second (a second without frames: a gap in the line)
        sec = np.floor(t).astype(np.int64)
        worst = np.full(sec.max() + 1, np.nan)
        np.fmax.at(worst, sec, late * 1e3)
        ax1.plot(np.arange(len(worst)) / 60, worst, lw=0.6, color="k")
    ax1.set_ylabel("latest replay frame\nof each second (ms late)")
    for ev in events:
        a = ev.get("t_start", ev["at_s"]) / 60
        b = ev.get("t_end", ev["at_s"]) / 60
        for ax in (ax1, ax2):
            ax.axvspan(a, max(b, a + 0.05), color=colours[ev["fault"]], alpha=0.25, lw=0)
    for k, v in rss.items():
        r = np.array(v, dtype=np.float64).reshape(-1, 2)
        if len(r):
            ax2.plot(r[:, 0] / 60, r[:, 1] / 1024, label=k)
    ax2.set_ylabel("resident memory (MiB)")
    ax2.set_xlabel("minutes")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c, alpha=0.25) for c in colours.values()]
    ax1.legend(handles, [f"fault: {k}" for k in colours], loc="upper right", fontsize=8, ncol=4)
    ax2.legend(loc="center right", fontsize=8)
    fig.suptitle("Soak with faults: lateness of every replay frame and resident memory")
    fig.tight_layout()
    fig.savefig(out / "soak.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
