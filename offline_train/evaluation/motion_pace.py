"""How fast the humanoid bones of a split's joints turn from one frame to the next.

    python -m offline_train.evaluation.motion_pace data/full                  # the joints as built
    python -m offline_train.evaluation.motion_pace data/full --replay         # re-posed by today's violinist

Every take's joints are retargeted and each of the 52 humanoid bones' turn between consecutive frames is
measured, local (against its parent) and global (:func:`models.humanoid.bone_turns`). Prints, for the split,
the frames where some bone turns by more than ``--limit`` degrees (30: issue 15's "no flips" rule), the
largest turn and the bones that turn fastest, and what bounding the violinist's speeds costs: how many frames
after a stopped note starts its pressed fingertip lands (within ``LAND_M`` of its stop); ``--out`` writes
them as JSON. Run it from the repository root (the build's settings name the sources relative to it).

``--replay`` poses the takes again with the procedural violinist of this checkout (the same notes,
performer and seed, read again from the sources the build's ``summary.json`` names), so a change to the
violinist is measured over a whole split without rendering its audio again.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from models import humanoid as H

LIMIT_DEG = H.TURN_LIMIT_DEG
LAND_M = 0.006  # the fingertip joint lies 4 mm above the string when it presses (the pad between)


def pace(joints: np.ndarray, limit: float = LIMIT_DEG) -> dict:
    """One take: its frame pairs, those with a bone turning by more than ``limit``°, the largest turn, and
    the bones over the limit with their counts."""
    if len(joints) < 2:
        return {"frames": 0, "over": 0, "max_deg": 0.0, "bones": {}}
    turn = H.bone_turns(np.asarray(joints, dtype=np.float64))
    over = turn > limit
    bones = {H.BONE_NAMES[b]: int(n) for b, n in enumerate(over.sum(0)) if n}
    return {"frames": int(len(turn)), "over": int(over.any(1).sum()), "max_deg": float(turn.max()),
            "bones": bones}


def landing_frames(z, joints: np.ndarray) -> np.ndarray:
    """(N,) for each stopped single note of a built take (npz contents) lasting 6 frames or more: the frames
    from its start until the pressed fingertip is within LAND_M of the note's stop (6+ when it never is)."""
    from models import labels as L
    from models import skeleton as S
    from offline_train.dataset.violinist import instrument as V

    cols = [str(c) for c in z["note_columns"]]
    notes = z["notes"]
    col = {c: notes[:, cols.index(c)] for c in ("start_s", "end_s", "pitch", "string", "finger", "chord")}
    fps = int(z["fps"])
    out = []
    for i in np.flatnonzero((col["finger"] > 0) & (col["chord"] == 0)):
        a, b = int(col["start_s"][i] * fps), min(int(col["end_s"][i] * fps), len(joints))
        if b - a < 6:
            continue
        s = int(col["string"][i])
        stop = V.string_point_world(z["violin"][a:b].astype(np.float64), np.full(b - a, s),
                                    np.full(b - a, col["pitch"][i] - L.OPEN_STRING_MIDI[s]))
        tip = joints[a:b, S.INDEX[("l_index_tip", "l_middle_tip", "l_ring_tip", "l_pinky_tip")[
            int(col["finger"][i]) - 1]]]
        near = np.flatnonzero(np.linalg.norm(tip - stop, axis=-1) < LAND_M)
        out.append(int(near[0]) if len(near) else b - a)
    return np.array(out, dtype=np.int64)


def _replayer(data: Path):
    """A function (npz contents → joints posed by this checkout's violinist), from the build's settings."""
    from models import labels as L
    from offline_train.dataset import build as B
    from offline_train.dataset.violinist import PERFORMERS, perform

    summary = data / "summary.json"
    if not summary.is_file():
        raise SystemExit(f"motion_pace: --replay needs {summary} (the build's settings)")
    st = json.loads(summary.read_text())["settings"]
    opt = lambda k: Path(st[k]) if st.get(k) not in (None, "None") else None  # noqa: E731
    pieces = {p.key: p for p in B.list_pieces(opt("ytvf"), opt("tnua"), int(st["music21"]), int(st["seed"]))}

    def replay(z) -> np.ndarray:
        ref_piece = pieces[str(z["piece"])]
        sul = str(z["sul"])
        sul_code = None if sul == "" else L.CLASSES["string"].index(sul)
        seed = int(z["seed"])
        for ref in ref_piece.refs:  # the annotator whose notes the take plays
            perf = B.plan_take(ref_piece.source, ref, seed, sul_code)[1]
            if np.array_equal(B.notes_table(perf), z["notes"]):
                break
        else:
            raise SystemExit(f"motion_pace: no source of {z['piece']} plays the take's notes")
        return perform(perf, PERFORMERS[str(z["performer"])], n_frames=len(z["joints"]), fps=int(z["fps"]),
                       seed=seed).joints

    return replay


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline_train.evaluation.motion_pace",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="a built dataset folder (or a folder of its npz files)")
    ap.add_argument("--split", default="test", help="the split's subfolder (default test; '' for the folder)")
    ap.add_argument("--replay", action="store_true", help="pose the takes with this checkout's violinist")
    ap.add_argument("--limit", type=float, default=LIMIT_DEG, help="degrees a frame (default 30)")
    ap.add_argument("--out", type=Path, help="write the figures as JSON")
    a = ap.parse_args(argv)
    folder = a.data / a.split if a.split else a.data
    files = sorted(folder.glob("*.npz"))
    if not files:
        print(f"motion_pace: no .npz files in {folder}", file=sys.stderr)
        return 2
    replay = _replayer(a.data) if a.replay else None
    from tqdm import tqdm

    takes = {}
    for f in tqdm(files, unit="take", file=sys.stderr, dynamic_ncols=True):
        with np.load(f) as z:
            joints = replay(z) if replay else z["joints"]
            takes[f.name] = pace(joints, a.limit)
            if "notes" in z and "violin" in z:
                takes[f.name]["landing"] = landing_frames(z, joints).tolist()
    frames = sum(t["frames"] for t in takes.values())
    over = sum(t["over"] for t in takes.values())
    bones: Counter = Counter()
    for t in takes.values():
        bones.update(t["bones"])
    worst = max(takes, key=lambda k: takes[k]["max_deg"])
    land = np.array([x for t in takes.values() for x in t.get("landing", [])], dtype=np.int64)
    result = {"folder": str(folder), "replayed": a.replay, "limit_deg": a.limit, "takes": len(takes),
              "frames": frames, "frames_over": over, "max_deg": takes[worst]["max_deg"], "worst_take": worst,
              "bones_over": dict(bones.most_common()), "landing_notes": int(len(land)),
              "landing_p99_frames": float(np.percentile(land, 99)) if len(land) else None,
              "landing_later_than_2_frames": float((land > 2).mean()) if len(land) else None,
              "per_take": takes}
    print(f"{folder} ({'re-posed by this violinist' if a.replay else 'as built'}): {len(takes)} takes, "
          f"{frames} frame pairs; {over} ({100 * over / max(frames, 1):.3f} %) with a bone turning by more "
          f"than {a.limit:g}°; the largest turn {result['max_deg']:.1f}° ({worst})")
    if bones:
        print("  bones over the limit (frames): " + ", ".join(f"{b} {n}" for b, n in bones.most_common(8)))
    if len(land):
        print(f"  pressed fingertips land on their stop (within {LAND_M * 1000:g} mm), {len(land)} notes: "
              f"p99 {result['landing_p99_frames']:g} frames after the note starts, "
              f"{100 * result['landing_later_than_2_frames']:.2f} % later than 2 frames")
    if a.out:
        a.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
