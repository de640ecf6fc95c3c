"""Draw a dataset, infer or listen file as a violinist would check it: skeleton, violin, bow, labels, sound.

``python -m offline_train.preview PIECE.npz --out FILE`` writes, by the extension of ``FILE``:

- ``.png``: one frame (``--frame N`` or ``--time SECONDS``; default the middle frame of the
  first bowed stretch);
- ``.gif``: an animation (``--start``, ``--duration`` in seconds; default the first 8 s) at
  ``--fps`` (default 20), written by ffmpeg with one palette and inter-frame transparency so a
  clip stays a few MB;
- ``.mp4``: H.264 video at ``--fps`` (default 30) with the matching slice of the file's audio
  muxed as AAC, so picture and sound stay in sync.

Every picture shows the skeleton from the front (x–z, from the audience, so the performer's
right is on the left), from the performer's right side (y–z, audience to the right) and from
above (x–y, audience at the bottom: the angle of the bow to the strings), with the violin
(endpin → bridge → nut → scroll and a body outline) and the bow (frog → tip, with an arrow for
the stroke direction); a readout of the four labels and the time; and a strip with the log-mel
spectrogram and the label timeline around the current time with a cursor. Axis limits are fixed
from all frames of the file, so nothing jumps.

The input layout (written by the dataset builder, frames aligned one to one; frame ``t`` is the
pose at ``(t + 1) / fps`` seconds, DESIGN.md §3):

==============  =================  ==========================================================
key             shape, dtype       meaning
==============  =================  ==========================================================
``audio``       (N,) float         mono samples at ``sr``
``sr``          () int             sample rate, Hz
``fps``         () int             frames per second
``mel``         (T, M) float       log-mel (M = 128 by the feature contract)
``labels``      (T, 4) int         codes bow, string, finger, position (models/labels.py)
``joints``      (T, 75, 3) float   metres, native frame (z up, x performer's right, y audience)
``parents``     (75,) int          parent joint index, -1 for the root
``performer``   () str             virtual performer id
``source``      () str             where the notes came from (ytvf, tnua, music21, …)
``violin``      (T, 4, 3) float    optional: scroll, nut, bridge, endpin, metres
``bow``         (T, 2, 3) float    optional: frog, tip, metres (a file with neither, such as a
                                   stream recorded by ``syncviolin listen``, gets both estimated
                                   from the joints, as the browser viewer draws them)
``name``        () str             optional: piece name (default: the file's stem)
==============  =================  ==========================================================

An ``infer`` file (``syncviolin infer``: the engine's codes ``bow``, ``string``, ``finger``,
``position`` per frame and ``joints``, no ground truth) and a ``listen`` recording (the layout above,
``source`` ``osc``) are drawn too, leaving out what they lack: an infer file's sound and log-mel strip
come from the audio file it names (``audio_file``), else ``--audio FILE``, else it has none
(``realtime.preview.clip``).

Frames are drawn by updating the artists of one figure and blitting them over a cached
background (matplotlib Agg), so a 10 s clip at 20 fps renders in a few seconds. The drawing lives in
:mod:`realtime.preview` (``syncviolin render`` uses it too); this module is its command.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from realtime.preview.clip import (  # noqa: F401  (the preview's names, as before the drawing moved)
    AUDIO_TOLERANCE_FRAMES,
    BOW_POINTS,
    PAGE_LEAD_S,
    REQUIRED_KEYS,
    SINGLE_PAGE_MAX_S,
    STRIP_WINDOW_S,
    VIOLIN_POINTS,
    Clip,
    PreviewError,
    check_frame,
    clip_range,
    default_frame,
    frame_at,
    load_clip,
    output_frames,
    strip_window,
)
from realtime.preview.figure import (  # noqa: F401
    BASE_DPI,
    BODY_HALF_WIDTH_M,
    BODY_LENGTH_M,
    BONE_COLOURS,
    BONE_WIDTH_PT,
    BOW_ARROW_COLOUR,
    BOW_ARROW_M,
    BOW_COLOUR,
    CLASS_COLOURS,
    FIG_H_IN,
    FIG_W_IN,
    JOINT_SIZE_PT2,
    LUMA,
    MARGIN_M,
    MEL_PERCENTILES,
    MEL_TICKS_HZ,
    MIN_SPAN_M,
    MIN_TOP_OFFSET_M,
    NONE_COLOUR,
    PART_LABELS,
    PART_RANGES,
    RUN_LABEL_EVERY_S,
    RUN_LABEL_MIN_PX,
    RUN_NAMES,
    STRING_LENGTH_M,
    VIEW_FLIP,
    VIEW_LABELS,
    VIEW_TITLES,
    VIEWS,
    VIOLIN_EDGE,
    VIOLIN_FILL,
    VIOLIN_LINE,
    PreviewFigure,
    _hex_rgb,
    mel_bin_of,
    panel_layout,
    part_of_joint,
    readout_values,
    scene_limits,
    stroke_arrows,
    violin_outline,
)
from realtime.preview.video import (  # noqa: F401
    AAC_BITRATE,
    DEFAULT_DURATION_S,
    DEFAULT_GIF_FPS,
    DEFAULT_MP4_FPS,
    EXTENSIONS,
    GIF_COLOURS,
    GIF_SCALE,
    GIF_SIZE_WARN_BYTES,
    X264_CRF,
    X264_PRESET,
    RenderResult,
    _ffmpeg,
    render,
    render_gif,
    render_mp4,
    render_png,
)


# --------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m offline_train.preview PIECE.npz --out FILE [options]``; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m offline_train.preview", description=__doc__.split("\n\n")[0])
    p.add_argument("npz", help="dataset file written by the dataset builder, infer file or listen recording")
    p.add_argument("--out", required=True, help="output file: .png (one frame), .gif or .mp4 (with audio)")
    p.add_argument("--frame", type=int, help=".png: frame index (default: middle of the first bowed stretch)")
    p.add_argument("--time", type=float, help=".png: time in seconds instead of --frame")
    p.add_argument("--start", type=float, help=".gif/.mp4: start time in seconds (default 0)")
    p.add_argument("--duration", type=float,
                   help=f".gif/.mp4: seconds to draw (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--fps", type=float,
                   help=f"output frames per second (default .gif {DEFAULT_GIF_FPS}, .mp4 {DEFAULT_MP4_FPS})")
    p.add_argument("--scale", type=float,
                   help=f"resolution factor (1 = 1280x720 px; .gif default {GIF_SCALE})")
    p.add_argument("--audio", help="the take's audio file (for an infer file without one, a listen "
                                   "recording made without --audio)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    try:
        r = render(a.npz, a.out, frame=a.frame, time=a.time, start=a.start, duration=a.duration, fps=a.fps,
                   scale=a.scale, progress=not a.quiet, audio=a.audio)
    except PreviewError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    span = f"{r.start:.3f} s" if r.n_frames == 1 else f"{r.start:.3f}-{r.end:.3f} s, {r.n_frames} frames"
    print(f"wrote {r.path} ({span}, {r.path.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
