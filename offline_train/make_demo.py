"""The shipped demo: a public-domain tune from a held-out test piece, rendered by the project.

    python -m offline_train.make_demo [--out realtime/demo]

Writes ``demo.ogg`` (24 kHz mono Ogg Vorbis, what ``syncviolin replay`` plays
in the README's first command) and ``demo_truth.npz`` (the frame labels and
note table the audio was rendered from: ``fps``, ``labels`` (T, 4) int8,
``notes`` with ``note_columns``, ``piece``, ``sound``, ``performer``), which
``syncviolin bench`` uses for response latency. The tune is O'Neill's Music
of Ireland (1850) no. 12 from the ``music21`` corpus — a piece of the test
split, so the shipped model never trained on it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from offline_train.dataset.build import NOTE_COLUMNS, Job, PieceRef, build_one

PIECE = "oneills1850/0001-0050.abc#12"
SOUND = "fluid:violin"
PERFORMER = "anna"
SEED = 12


def make_demo(out: Path) -> dict:
    import soundfile as sf

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        job = Job(PieceRef(f"music21:{PIECE}", "music21", (PIECE,)), PIECE, "test", 0, PERFORMER, SOUND, SEED,
                  60, tmp)
        row = build_one(job)
        if row["status"] != "ok":
            raise SystemExit(f"make_demo: could not render {PIECE}: {row.get('reason')}")
        with np.load(row["file"], allow_pickle=False) as z:
            audio, sr = z["audio"], int(z["sr"])
            truth = {"fps": z["fps"], "labels": z["labels"], "notes": z["notes"],
                     "note_columns": np.array(NOTE_COLUMNS), "piece": z["piece"], "sound": z["sound"],
                     "performer": z["performer"]}
    peak = float(np.max(np.abs(audio)))
    if peak > 0.99:
        audio = audio * (0.99 / peak)
    sf.write(out / "demo.ogg", audio.astype(np.float32), sr, format="OGG", subtype="VORBIS")
    np.savez_compressed(out / "demo_truth.npz", **truth)
    info = {"seconds": len(audio) / sr, "ogg_bytes": (out / "demo.ogg").stat().st_size,
            "truth_bytes": (out / "demo_truth.npz").stat().st_size}
    print(f"make_demo: {PIECE} ({SOUND}, {info['seconds']:.1f} s) → {out}/demo.ogg "
          f"({info['ogg_bytes'] / 1024:.0f} KiB), demo_truth.npz ({info['truth_bytes'] / 1024:.0f} KiB)")
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.make_demo",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "realtime" / "demo")
    make_demo(ap.parse_args(argv).out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
