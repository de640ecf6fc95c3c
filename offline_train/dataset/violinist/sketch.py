"""A PNG of a few poses of a Motion, to judge the violinist by eye (matplotlib, Agg).

:func:`draw` puts one row per frame and one column per view (front from the
audience, side from the player's right, top from above, or a close view of the
upper body), with the skeleton, the four strings, the violin's outline and the bow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models import skeleton as S

from . import instrument as V
from . import kinematics as K

# view name → (horizontal axis, vertical axis, flip horizontal): x right, y forward, z up
VIEWS = {"front": (0, 2, True), "side": (1, 2, False), "top": (0, 1, True), "close": (0, 2, True),
         "close_side": (1, 2, False), "close_top": (0, 1, True),
         # in the bow's frame (x frog → tip, y towards the player, z up from the strings), centred on the frog
         "bow_side": (0, 2, False), "bow_top": (0, 1, False), "bow_end": (1, 2, False),
         # in the violin's frame (x across to the E side, y to the scroll, z out of the top), on the l. wrist
         "neck_side": (1, 2, False), "neck_top": (0, 1, False), "neck_end": (0, 2, False)}
LOCAL_HALF_SPAN_M = 0.12
PART_COLOURS = (  # (first joint, last joint + 1, colour): DESIGN.md §5 ranges
    (0, 9, "#444444"), (9, 13, "#d62728"), (13, 36, "#ff7f0e"), (36, 40, "#1f77b4"), (40, 63, "#17becf"),
    (63, 75, "#7f7f7f"),
)
CLOSE_HALF_SPAN_M = 0.42


def _colour(j: int) -> str:
    for lo, hi, c in PART_COLOURS:
        if lo <= j < hi:
            return c
    return "black"


def draw(joints: np.ndarray, violin: np.ndarray, bow: np.ndarray, frames: list[int], path: str | Path,
         views: tuple[str, ...] = ("front", "side", "top"), titles: list[str] | None = None,
         close_joint: str = "neck_base", close_half_span: float = CLOSE_HALF_SPAN_M,
         local_half_span: float = LOCAL_HALF_SPAN_M) -> Path:
    """Write a PNG of ``frames`` of a motion: joints (T, 75, 3), violin (T, 4, 3), bow (T, 2, 3), m.

    The "close" views are centred on ``close_joint`` and span ± ``close_half_span`` m; the
    bow_* and neck_* views ± ``local_half_span`` m.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for v in views:
        if v not in VIEWS:
            raise ValueError(f"unknown view {v!r}; expected one of {tuple(VIEWS)}")
    J = np.asarray(joints, dtype=np.float64)
    vp = V.violin_pose_from_points(np.asarray(violin, dtype=np.float64)[frames])
    n = len(frames)
    fig, axes = plt.subplots(n, len(views), figsize=(4.2 * len(views), 4.4 * n), squeeze=False)
    for r, fr in enumerate(frames):
        pts = J[fr]
        o, R = vp.origin[r:r + 1], vp.R[r:r + 1]
        strings = [K.rigid(o, R, V.string_local(np.full(2, float(s)), np.array([0.0, V.STRING_LENGTH])))[0]
                   for s in range(4)]
        prof = np.concatenate([V.BODY_OUTLINE, V.BODY_OUTLINE[::-1] * [1, -1]])
        body = K.rigid(o, R, np.column_stack([prof[:, 1], prof[:, 0], np.zeros(len(prof))]))[0]
        b_fr = np.asarray(bow, dtype=np.float64)[fr]
        bx = K.normalize(b_fr[1] - b_fr[0])
        b_R = K.frame(bx, R[0][:, 2], "xz")
        for c, v in enumerate(views):
            ax = axes[r, c]
            hi, vi, flip = VIEWS[v]
            if v.startswith("bow_") or v.startswith("neck_"):
                Rl, ol = (b_R, b_fr[0]) if v.startswith("bow_") else (R[0], pts[S.INDEX["l_wrist"]])
                loc = lambda q, Rl=Rl, ol=ol: (np.asarray(q) - ol) @ Rl  # noqa: E731
                _draw(ax, loc(pts), loc(body), [loc(x) for x in strings], loc(np.asarray(violin)[fr]),
                      loc(b_fr), hi, vi, 10)
                ax.set_aspect("equal")
                ax.set_xlim(-local_half_span, local_half_span)
                ax.set_ylim(-local_half_span, local_half_span)
                ax.set_title(f"{v}  frame {fr}" + (f"  {titles[r]}" if titles else ""), fontsize=8)
                ax.tick_params(labelsize=6)
                ax.grid(alpha=0.3)
                continue
            centre = pts[S.INDEX[close_joint]]
            _draw(ax, pts, body, strings, np.asarray(violin)[fr], b_fr, hi, vi,
                  4 if close_half_span > 0.2 or not v.startswith("close") else 10)
            ax.set_aspect("equal")
            if v.startswith("close"):
                ax.set_xlim(centre[hi] - close_half_span, centre[hi] + close_half_span)
                ax.set_ylim(centre[vi] - close_half_span, centre[vi] + close_half_span)
            if flip:
                ax.invert_xaxis()
            ax.set_title(f"{v}  frame {fr}" + (f"  {titles[r]}" if titles else ""), fontsize=8)
            ax.tick_params(labelsize=6)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def _draw(ax, pts, body, strings, va, b, hi, vi, dot) -> None:
    for j in range(S.N_JOINTS):
        p = S.PARENTS[j]
        if p >= 0:
            ax.plot(pts[[p, j], hi], pts[[p, j], vi], color=_colour(j), lw=1.2)
    ax.scatter(pts[:, hi], pts[:, vi], s=dot, color="k", zorder=3)
    ax.plot(body[:, hi], body[:, vi], color="#8c564b", lw=1.0)
    for s, line in enumerate(strings):
        ax.plot(line[:, hi], line[:, vi], color=("#2ca02c", "#9467bd", "#e377c2", "#bcbd22")[s], lw=0.8)
    ax.plot(va[:, hi], va[:, vi], color="#8c564b", lw=1.6, marker="o", ms=2)
    ax.plot(b[:, hi], b[:, vi], color="#000080", lw=1.5)
    ax.scatter(b[:1, hi], b[:1, vi], marker="s", s=12, color="#000080")
