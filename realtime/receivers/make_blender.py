"""Write the Blender VMC add-on's rest skeleton from models/humanoid.py (so bone names and the T-pose
never drift).

    python -m realtime.receivers.make_blender   # rewrites the generated part of blender/vmc_receiver.py
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from models import humanoid as H
from models import skeleton as S

OUT = Path(__file__).resolve().parent / "blender" / "vmc_receiver.py"
BEGIN = "# fmt: off\n"
END = "# fmt: on\n"
_BLOCK = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)


def to_blender_axes(p: np.ndarray) -> np.ndarray:
    """Native (x right, y forward, z up) → Blender's axes with the performer facing −Y: (−x, −y, z)."""
    p = np.asarray(p, np.float64)
    return p * np.array([-1.0, -1.0, 1.0])


def rest_table() -> tuple[float, list[tuple[str, str, tuple[float, ...], tuple[float, ...]]]]:
    """The reference body's height (what ``rest_skeleton(height=…)`` scales from) and, per humanoid
    bone (parents first), (name, parent name or "", head, tail) in Blender's axes, metres rounded to
    0.01 mm."""
    rest = H.rest_skeleton()
    pos = to_blender_axes(rest.positions)
    rows = []
    for b, name in enumerate(H.BONE_NAMES):
        parent = "" if H.BONE_PARENTS[b] < 0 else H.BONE_NAMES[H.BONE_PARENTS[b]]
        head = tuple(float(round(x, 5)) + 0.0 for x in pos[H.BONE_HEAD[b]])
        tail = tuple(float(round(x, 5)) + 0.0 for x in pos[H.BONE_TAIL[b]])
        rows.append((name, parent, head, tail))
    return float(S.REFERENCE_HEIGHT_M), rows


def render_block() -> str:
    height, rows = rest_table()
    lines = [BEGIN,
             "# the T-pose rest skeleton of the reference body: (HumanBodyBones name, parent, head, tail), "
             "Blender's\n# axes (Z up, the performer facing -Y), metres\n",
             f"REST_HEIGHT_M = {height}\n",
             "BONES: tuple[tuple[str, str, tuple[float, float, float], tuple[float, float, float]], ...] = "
             "(\n"]
    for name, parent, head, tail in rows:
        lines.append(f"    ({name!r}, {parent!r},\n     {head!r}, {tail!r}),\n")
    lines += [")\n", END]
    return "".join(lines)


def render(text: str | None = None) -> str:
    """The add-on's text with its generated part rewritten."""
    text = OUT.read_text() if text is None else text
    if not _BLOCK.search(text):
        raise ValueError(f"{OUT}: no generated part between {BEGIN.strip()!r} and {END.strip()!r}")
    return _BLOCK.sub(lambda _: render_block(), text, count=1)


def main() -> int:
    OUT.write_text(render())
    print(f"make_blender: wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
