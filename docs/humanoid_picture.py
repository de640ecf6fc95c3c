"""The README's humanoid picture: one frame of the demo, as the model gave the joints and as bodies of other
proportions posed by the retargeted rotations alone (forward kinematics on a T-pose rest skeleton).

    .venv/bin/python docs/humanoid_picture.py [--pred pred.npz] [--frame N] [--out docs/images/humanoid.png]

Without ``--pred`` it runs the shipped model on realtime/demo/demo.ogg first (``syncviolin infer``). The
frame defaults to the preview's (the middle of the first bowed run). It prints, per body, the largest
angle between one of its 52 humanoid bones and the same bone of the model's joints.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from models import humanoid as H  # noqa: E402
from models import skeleton as S  # noqa: E402
from models.instrument import estimate_from_joints  # noqa: E402
from realtime.preview.figure import BONE_COLOURS, BOW_COLOUR, VIOLIN_EDGE, part_of_joint  # noqa: E402

HEIGHTS = (1.50, None, 1.95)  # None: the model's own joints
SPACING_M = {0: 0.85, 1: 0.62}  # between the bodies, along the view's horizontal axis (x front, y side)
M_PER_IN = 1.0 / 1.6  # drawing scale, the same in both views


def posed_bodies(joints: np.ndarray) -> list[tuple[str, np.ndarray, float]]:
    """(label, (75, 3) joints with the feet on the floor, largest bone angle in degrees) per body."""
    pose = H.retarget(joints)
    want = H.bone_directions(joints)[0]
    out = []
    for height in HEIGHTS:
        if height is None:
            p = joints.copy()
            label = f"the model's joints\n({S.body_height(joints):.2f} m)"
        else:
            rest = H.rest_skeleton(height=height)
            p = H.forward_kinematics(pose.rotations, rest.offsets)[0]
            label = f"{height:.2f} m rest skeleton,\nrotations only"
        p = p - np.array([p[0, 0], p[0, 1], p[:, 2].min()])  # the pelvis over the origin, feet on the floor
        d = H.bone_directions(p)[0]
        angle = float(np.degrees(np.arccos(np.clip(np.sum(d * want, -1), -1.0, 1.0))).max())
        out.append((label, p, angle))
    return out


def draw(bodies: list[tuple[str, np.ndarray, float]], out: Path, frame: int, seconds: float) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    top = max(float(p[:, 2].max()) for _, p, _ in bodies) + 0.06
    bottom = -0.3  # room for the labels
    views = (("front, from the audience", 0, True), ("side, from the performer's right", 1, False))
    lims = {h: 1.5 * SPACING_M[h] + 0.4 for _, h, _ in views}
    height_in, margin_in, title_in, legend_in = (top - bottom) / M_PER_IN, 0.3, 0.75, 0.35
    fig_w = margin_in * 3 + sum(2 * lim / M_PER_IN for lim in lims.values())
    fig_h = height_in + title_in + legend_in
    fig = Figure(figsize=(fig_w, fig_h), dpi=100, facecolor="white")
    FigureCanvasAgg(fig)
    part = part_of_joint()
    colours = np.array(list(BONE_COLOURS.values()))
    bones = np.array([(int(p), j) for j, p in enumerate(S.PARENTS) if p >= 0])
    left = margin_in
    for title, h, flip in views:
        lim = lims[h]
        width_in = 2 * lim / M_PER_IN
        ax = fig.add_axes((left / fig_w, legend_in / fig_h, width_in / fig_w, height_in / fig_h))
        left += width_in + margin_in
        for k, (label, p, _) in enumerate(bodies):
            shift = np.zeros(3)
            shift[h] = (k - 1) * SPACING_M[h] * (-1 if flip else 1)
            q = p + shift
            segs = q[bones][:, :, [h, 2]]
            ax.add_collection(LineCollection(segs, colors=colours[part[bones[:, 1]]], linewidths=1.8,
                                             capstyle="round"))
            violin, bow = estimate_from_joints(q[None])
            ax.plot(violin[0, [3, 0], h], violin[0, [3, 0], 2], color=VIOLIN_EDGE, linewidth=4.0,
                    solid_capstyle="round", alpha=0.8)
            ax.plot(bow[0, :, h], bow[0, :, 2], color=BOW_COLOUR, linewidth=1.0)
            if h == 0:
                ax.text(q[0, 0], -0.07, label, ha="center", va="top", fontsize=8.5)
        ax.set_xlim((lim, -lim) if flip else (-lim, lim))
        ax.set_ylim(bottom, top)
        ax.set_aspect("equal", adjustable="box")
        ax.axhline(0.0, color="#bbbbbb", linewidth=0.8)
        ax.set_title(title, fontsize=10, loc="left")
        ax.set_axis_off()
    fig.suptitle(f"One frame of the demo ({seconds:.1f} s): the model's joints, and bodies of other "
                 "proportions posed by the\nhumanoid bone rotations alone "
                 "(forward kinematics on a T-pose rest skeleton)",
                 x=margin_in / fig_w, y=1 - 0.1 / fig_h, ha="left", va="top",
                 fontsize=10.5)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c, linewidth=2) for c in BONE_COLOURS.values()]
    fig.legend(handles, [n.replace("_", " ") for n in BONE_COLOURS], loc="lower right", ncol=3, fontsize=7.5,
               frameon=False, bbox_to_anchor=(0.99, 0.01))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, pil_kwargs={"optimize": True})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pred", type=Path, help="a `syncviolin infer` npz (default: the model run on the demo)")
    ap.add_argument("--frame", type=int, help="frame index (default: the preview's)")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "humanoid.png")
    a = ap.parse_args(argv)
    from realtime.preview.clip import default_frame, load_clip

    with tempfile.TemporaryDirectory() as tmp:
        pred = a.pred
        if pred is None:
            from realtime import cli

            pred = Path(tmp) / "demo.npz"
            if cli.main(["infer", str(REPO / "realtime" / "demo" / "demo.ogg"), "--out", str(pred),
                         "--quiet"]) != 0:
                return 1
        clip = load_clip(pred)
        frame = default_frame(clip) if a.frame is None else a.frame
        with np.load(pred) as z:
            joints, fps = z["joints"][frame].astype(np.float64), float(z["fps"])
    bodies = posed_bodies(joints)
    for (label, p, angle), height in zip(bodies, HEIGHTS, strict=True):
        print(f"{label.replace(chr(10), ' ')}: height {S.body_height(p):.3f} m"
              + ("" if height is None else f", largest bone angle to the joints' {angle:.1e}°"))
    draw(bodies, a.out, frame, (frame + 1) / fps)
    print(f"wrote {a.out} ({a.out.stat().st_size / 1000:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
