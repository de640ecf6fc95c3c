"""The preview's picture of one frame: skeleton, violin and bow from three sides, labels, sound strip.

:class:`PreviewFigure` draws a :class:`~realtime.preview.clip.Clip` frame by frame. It shows the
skeleton from the front (x–z, from the audience, so the performer's right is on the left), from the
performer's right side (y–z, audience to the right) and from above (x–y, audience at the bottom: the
angle of the bow to the strings), with the violin (endpin → bridge → nut → scroll and a body outline)
and the bow (frog → tip, with an arrow for the stroke direction); a readout of the four labels and the
time; and a strip with the log-mel spectrogram (when the take has sound) and the label timeline around
the current time with a cursor. Axis limits are fixed from all frames of the clip, so nothing jumps.

Frames are drawn by updating the artists of one figure and blitting them over a cached background
(matplotlib Agg, imported when a figure is made): each frame costs the same whatever the take's length.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from models import labels as L
from models import skeleton as S
from models.features import FMAX, FMIN, N_MELS

from .clip import Clip, PreviewError

# layout (inches at scale 1; BASE_DPI dots per inch → 1280 × 720 px)
FIG_W_IN, FIG_H_IN = 12.8, 7.2
BASE_DPI = 100
PANEL_TOP_IN = 0.8  # from the top of the figure to the top of the skeleton panels
PANEL_H_IN = 4.0  # height of the skeleton panels
PANEL_LEFT_IN = 0.6
PANEL_GAP_IN = 0.55
READOUT_W_IN = 2.75  # the label readout column on the right
STRIP_LEFT_IN, STRIP_RIGHT_IN = 0.9, 0.25
MEL_H_IN, TIMELINE_H_IN, STRIP_BOTTOM_IN, STRIP_GAP_IN = 0.8, 0.66, 0.42, 0.04
MARGIN_M = 0.06  # space around the skeleton inside the panels, metres
LIMITS_BLOCK_FRAMES = 4096  # frames at a time when the axis limits are found
MIN_SPAN_M = 0.3  # smallest axis span, metres (guards a degenerate file)

# drawing
BONE_COLOURS = {  # hex colours by body part; tests look for these pixels
    "torso": "#3b4252",
    "right_arm": "#d62728",
    "right_hand": "#ff7f0e",
    "left_arm": "#1f5fbf",
    "left_hand": "#17becf",
    "legs": "#6b8e23",
}
PART_LABELS = {"torso": "torso, head", "right_arm": "right (bow) arm", "right_hand": "right hand",
               "left_arm": "left arm", "left_hand": "left hand", "legs": "legs"}
BONE_WIDTH_PT = {"torso": 2.6, "right_arm": 2.6, "right_hand": 1.3, "left_arm": 2.6, "left_hand": 1.3,
                 "legs": 2.6}
JOINT_SIZE_PT2 = {"torso": 9.0, "right_arm": 9.0, "right_hand": 2.5, "left_arm": 9.0, "left_hand": 2.5,
                  "legs": 9.0}
# joint index ranges of the parts (DESIGN.md §5); a bone takes its child's part
PART_RANGES = {"torso": (0, 9), "right_arm": (9, 13), "right_hand": (13, 36), "left_arm": (36, 40),
               "left_hand": (40, 63), "legs": (63, 75)}
VIOLIN_FILL, VIOLIN_EDGE, VIOLIN_LINE = "#ebc592", "#9c6a35", "#9c6a35"  # the body is opaque
BOW_COLOUR, BOW_ARROW_COLOUR = "#2b2118", "#c2185b"
BOW_ARROW_M = 0.12  # length of the stroke-direction arrow, metres
NONE_COLOUR = "#e4e4e4"
CLASS_COLOURS: dict[str, tuple[str, ...]] = {  # per head, one colour per class code, "none" last
    "bow": ("#1f77b4", "#d62728", NONE_COLOUR),
    "string": ("#e6ab02", "#4daf4a", "#377eb8", "#984ea3", NONE_COLOUR),
    "finger": ("#a6cee3", "#1f78b4", "#33a02c", "#e31a1c", "#ff7f00", NONE_COLOUR),
    "position": ("#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779",
                 "#6ece58", "#b5de2b", "#fde725", "#fdb42f", "#f07f22", NONE_COLOUR),
}
RUN_LABEL_MIN_PX = 13.0  # a label run narrower than this gets no name written in it
RUN_LABEL_EVERY_S = 2.0  # a long run gets its name written once per this many seconds
LUMA = np.array([0.299, 0.587, 0.114])  # RGB weights of brightness (ITU-R BT.601), for text on a colour
MEL_PERCENTILES = (5.0, 99.7)  # colour range of the spectrogram over the whole file
MEL_TICKS_HZ = (500, 1000, 2000, 4000, 8000)

# views: horizontal and vertical axis as indices into (x, y, z), and whether each runs backwards.
# front: from the audience (performer's right on the left); side: from the performer's right
# (audience on the right); top: from above, audience at the bottom (bow against strings).
VIEWS = {"front": (0, 2), "side": (1, 2), "top": (0, 1)}
VIEW_FLIP = {"front": (True, False), "side": (False, False), "top": (True, True)}
VIEW_TITLES = {"front": "front \u2014 from the audience", "side": "side \u2014 from the right",
               "top": "top \u2014 from above"}
VIEW_LABELS = {"front": ("x (m)   \u2190 performer's right", "z (m)"),
               "side": ("y (m)   audience \u2192", ""), "top": ("x (m)", "y (m)   audience \u2193")}

# violin geometry (full size; scaled by the file's own nut–bridge distance)
STRING_LENGTH_M = 0.328  # nut → bridge
BODY_LENGTH_M = 0.356  # endpin end of the body → neck end: the last row of BODY_HALF_WIDTH_M
MIN_TOP_OFFSET_M = 0.003  # bridge must stand this far off the endpin–nut line to give the top's plane
# body outline: (distance from the bottom of the body, half width), metres
BODY_HALF_WIDTH_M = np.array([
    (0.000, 0.000), (0.004, 0.040), (0.015, 0.068), (0.035, 0.090), (0.065, 0.101), (0.095, 0.102),
    (0.125, 0.094), (0.145, 0.082), (0.152, 0.070), (0.165, 0.058), (0.185, 0.055), (0.205, 0.060),
    (0.218, 0.072), (0.225, 0.079), (0.250, 0.082), (0.280, 0.083), (0.305, 0.078), (0.328, 0.064),
    (0.345, 0.042), (0.353, 0.020), (0.356, 0.000),
])
assert BODY_HALF_WIDTH_M[-1, 0] == BODY_LENGTH_M

ORDINALS = {1: "st", 2: "nd", 3: "rd"}


# --------------------------------------------------------------------------- geometry
def part_of_joint() -> np.ndarray:
    """(75,) index into the keys of :data:`BONE_COLOURS` for each joint (DESIGN.md §5 ranges)."""
    out = np.empty(S.N_JOINTS, dtype=np.int64)
    for i, (lo, hi) in enumerate(PART_RANGES.values()):
        out[lo:hi] = i
    return out


def violin_outline(violin: np.ndarray) -> np.ndarray:
    """Body outline of the violin in 3D for every frame.

    violin: (T, 4, 3) metres, points scroll, nut, bridge, endpin. The long axis runs from the
    endpin to the nut; the top's plane is the one holding the long axis and the bridge (which
    stands off the top), or, if the bridge lies on that line, the long axis and the vertical.
    The outline is a full-size body scaled by the file's nut–bridge length / 0.328 m.
    Returns (T, P, 3) float32, a closed polygon of P points.
    """
    v = np.asarray(violin, dtype=np.float64)
    nut, bridge, endpin = v[:, 1], v[:, 2], v[:, 3]
    axis = nut - endpin
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
    off = bridge - endpin
    normal = off - np.sum(off * axis, axis=-1, keepdims=True) * axis
    weak = np.linalg.norm(normal, axis=-1) < MIN_TOP_OFFSET_M
    up = np.array([0.0, 0.0, 1.0])
    vert = up - np.sum(up * axis, axis=-1, keepdims=True) * axis
    normal[weak] = vert[weak]
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    side = np.cross(axis, normal)  # (T, 3) across the body
    scale = np.linalg.norm(nut - bridge, axis=-1) / STRING_LENGTH_M  # (T,)
    prof = BODY_HALF_WIDTH_M
    s = np.concatenate([prof[:, 0], prof[::-1, 0]])  # up one side, down the other
    w = np.concatenate([prof[:, 1], -prof[::-1, 1]])
    pts = (endpin[:, None, :] + scale[:, None, None] * (s[None, :, None] * axis[:, None, :]
                                                        + w[None, :, None] * side[:, None, :]))
    return pts.astype(np.float32)


def stroke_arrows(bow: np.ndarray, bow_codes: np.ndarray, length: float = BOW_ARROW_M) -> np.ndarray:
    """Arrow (tail at the frog, head) showing which way the bow travels, per frame.

    bow: (T, 2, 3) metres, frog and tip; bow_codes: (T,) codes (models/labels.py). On a down-bow
    the hand pulls the bow away from the string, so it travels towards its frog end (tip → frog);
    on an up-bow towards its tip. Returns (T, 2, 3) float64 metres, tail and head; NaN where the
    bow label is none.
    """
    b = np.asarray(bow, dtype=np.float64)
    frog, tip = b[:, 0], b[:, 1]
    along = tip - frog
    along /= np.maximum(np.linalg.norm(along, axis=-1, keepdims=True), 1e-9)
    sign = np.select([bow_codes == L.UP, bow_codes == L.DOWN], [1.0, -1.0], np.nan)
    return np.stack([frog, frog + (sign * length)[:, None] * along], axis=1)


def scene_limits(clip: Clip) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits over all frames of joints, violin (with its outline) and bow: (lo, hi) (3,) metres.

    The floor (z = 0) is always inside; a margin of :data:`MARGIN_M` on every side.
    """
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for a in range(0, clip.n_frames, LIMITS_BLOCK_FRAMES):  # in blocks: memory flat however long the take
        b = a + LIMITS_BLOCK_FRAMES
        clouds = [clip.joints[a:b].reshape(-1, 3)]
        if clip.violin is not None:
            clouds += [clip.violin[a:b].reshape(-1, 3), violin_outline(clip.violin[a:b]).reshape(-1, 3)]
        if clip.bow is not None:
            clouds.append(clip.bow[a:b].reshape(-1, 3))
        pts = np.concatenate(clouds)
        lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
    lo[2] = min(lo[2], 0.0)
    lo, hi = lo - MARGIN_M, hi + MARGIN_M
    short = hi - lo < MIN_SPAN_M
    mid = (lo + hi) / 2
    lo[short], hi[short] = mid[short] - MIN_SPAN_M / 2, mid[short] + MIN_SPAN_M / 2
    return lo, hi


def panel_layout(lo: np.ndarray, hi: np.ndarray) -> dict[str, tuple[float, float, float, float]]:
    """Place the views at equal aspect: {view: (left, top, width, height)} in inches from the top left.

    lo, hi: (3,) axis limits in metres. Front and side share one scale (their heights are the
    z span); the top view gets the largest scale that fits the panel height and the width left
    before the readout column.
    """
    span = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    room = FIG_W_IN - PANEL_LEFT_IN - READOUT_W_IN - STRIP_RIGHT_IN - len(VIEWS) * PANEL_GAP_IN
    scale = min(PANEL_H_IN / span[2], 0.7 * room / (span[0] + span[1]))  # inches per metre
    out, left = {}, PANEL_LEFT_IN
    for view in ("front", "side"):
        h, v = VIEWS[view]
        top = PANEL_TOP_IN + (PANEL_H_IN - span[v] * scale) / 2
        out[view] = (left, top, span[h] * scale, span[v] * scale)
        left += span[h] * scale + PANEL_GAP_IN
    h, v = VIEWS["top"]
    top_scale = min(PANEL_H_IN / span[v], (room - (span[0] + span[1]) * scale) / span[h])
    out["top"] = (left, PANEL_TOP_IN + (PANEL_H_IN - span[v] * top_scale) / 2, span[h] * top_scale,
                  span[v] * top_scale)
    return out


def _slaney_mel(hz: np.ndarray) -> np.ndarray:
    """Hz → Slaney mel (librosa's default scale): linear below 1 kHz, logarithmic above."""
    hz = np.asarray(hz, dtype=np.float64)
    lin = hz / (200.0 / 3)
    log = 15.0 + np.log(np.maximum(hz, 1e-9) / 1000.0) / (np.log(6.4) / 27.0)
    return np.where(hz < 1000.0, lin, log)


def mel_bin_of(hz: Sequence[float], n_mels: int = N_MELS, fmin: float = FMIN, fmax: float = FMAX
               ) -> np.ndarray:
    """Fractional mel-bin index (0 .. n_mels - 1) of each frequency in Hz, for axis ticks."""
    m0, m1 = _slaney_mel(np.array([fmin, fmax]))
    step = (m1 - m0) / (n_mels + 1)  # the filterbank's n_mels + 2 edge points
    return (_slaney_mel(np.asarray(hz)) - m0) / step - 1.0


def _hex_rgb(colour: str) -> np.ndarray:
    c = colour.lstrip("#")
    return np.array([int(c[i:i + 2], 16) for i in (0, 2, 4)], dtype=np.float32) / 255.0


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else ORDINALS.get(n % 10, 'th')}"


def readout_values(codes: np.ndarray) -> dict[str, str]:
    """One frame's (4,) codes → display strings, e.g. {"bow": "↓ down", "finger": "1 index", ...}."""
    nm = L.names(codes)
    out = {"bow": {"up": "\u2191 up", "down": "\u2193 down"}.get(nm["bow"], "\u2013 none"),
           "string": nm["string"] if nm["string"] != "none" else "\u2013 none"}
    f = int(codes[2])
    out["finger"] = f"{f} {L.CLASSES['finger'][f]}" if f != L.NONE["finger"] else "\u2013 none"  # 0 = open
    p = int(codes[3])
    out["position"] = _ordinal(p + 1) if p != L.NONE["position"] else "\u2013 none"
    return out


RUN_NAMES = {"bow": ("\u2191", "\u2193"), "string": ("E", "A", "D", "G"),
             "finger": ("0", "1", "2", "3", "4"), "position": tuple(str(i) for i in range(1, 13))}


# --------------------------------------------------------------------------- the figure
class PreviewFigure:
    """One matplotlib figure reused for every frame of a clip.

    Static parts (axes, ticks, legend, the strip page) are drawn once into a cached background;
    each :meth:`render` updates the animated artists (bones, joints, violin, bow, readout,
    cursor) with ``set_segments`` / ``set_offsets`` / ``set_data`` and blits them.
    ``scale`` multiplies the resolution (1.0 → 1280 × 720 px).
    """

    def __init__(self, clip: Clip, scale: float = 1.0) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # Agg, whatever pyplot's backend
        from matplotlib.figure import Figure

        if not scale > 0:
            raise PreviewError(f"scale must be positive, got {scale}")
        self.clip = clip
        self.fig = Figure(figsize=(FIG_W_IN, FIG_H_IN), dpi=BASE_DPI * scale, facecolor="white")
        self.canvas = FigureCanvasAgg(self.fig)
        self._anim: list = []
        self._window: tuple[float, float] | None = None
        self._run_texts: list = []
        self._background = None
        self._part = part_of_joint()
        bones = np.array([(int(p), j) for j, p in enumerate(clip.parents) if p >= 0], dtype=np.int64)
        self._bones = {name: bones[self._part[bones[:, 1]] == i] for i, name in enumerate(BONE_COLOURS)}
        self._has_outline = clip.violin is not None  # outline and arrow: per frame as it is drawn
        self._lo, self._hi = scene_limits(clip)
        self._build_panels()
        self._build_readout()
        self._build_strip()
        self._fit_title()

    def _fit_title(self) -> None:
        """Title "name — performer · source"; a long name is shortened with an ellipsis to fit the width."""
        clip = self.clip
        if clip.kind == "infer":
            tail = "  \u2014  the engine\u2019s estimate from the sound"
        elif clip.kind == "listen":
            tail = "  \u2014  received over OSC (syncviolin listen)"
        else:
            tail = f"  \u2014  performer {clip.performer}  \u00b7  source {clip.source}"
        if clip.instrument_estimated:
            tail += "  \u00b7  violin and bow estimated from the joints"
        title = self.fig.suptitle(clip.name + tail, x=PANEL_LEFT_IN / FIG_W_IN, y=1 - 0.12 / FIG_H_IN,
                                  ha="left", va="top", fontsize=14, fontweight="bold")
        self.title = title
        renderer = self.canvas.get_renderer()
        room = self.fig.bbox.width * (1 - (PANEL_LEFT_IN + STRIP_RIGHT_IN) / FIG_W_IN)
        name = clip.name
        while title.get_window_extent(renderer).width > room and len(name) > 1:
            name = name[: max(1, int(len(name) * 0.9))]
            title.set_text(name.rstrip() + "\u2026" + tail)

    # ---- construction
    def _fx(self, inches: float) -> float:
        return inches / FIG_W_IN

    def _fy(self, inches_from_top: float) -> float:
        return 1 - inches_from_top / FIG_H_IN

    def _anim_add(self, artist):
        artist.set_animated(True)
        self._anim.append(artist)
        return artist

    def _build_panels(self) -> None:
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Polygon

        self.axes: dict[str, Any] = {}  # view → matplotlib Axes
        self._art: dict[str, dict] = {}
        for view, (left, top, width, height) in panel_layout(self._lo, self._hi).items():
            h, v = VIEWS[view]
            box = (self._fx(left), self._fy(top + height), self._fx(width), height / FIG_H_IN)
            ax = self.fig.add_axes(box)
            flip_h, flip_v = VIEW_FLIP[view]
            ax.set_xlim((self._hi[h], self._lo[h]) if flip_h else (self._lo[h], self._hi[h]))
            ax.set_ylim((self._hi[v], self._lo[v]) if flip_v else (self._lo[v], self._hi[v]))
            ax.set_aspect("equal", adjustable="box")
            ax.set_title(VIEW_TITLES[view], fontsize=10, loc="left")
            ax.set_xlabel(VIEW_LABELS[view][0], fontsize=8, labelpad=2)
            ax.set_ylabel(VIEW_LABELS[view][1], fontsize=8, labelpad=2)
            ax.tick_params(labelsize=7, pad=2)
            ax.grid(True, color="#eeeeee", linewidth=0.6)
            ax.set_axisbelow(True)
            if v == 2:
                ax.axhline(0.0, color="#999999", linewidth=1.0)  # the floor
            self._panel_right_in = left + width
            art: dict = {}
            if self._has_outline:
                art["body"] = self._anim_add(Polygon(np.zeros((3, 2)), closed=True, facecolor=VIOLIN_FILL,
                                                     edgecolor=VIOLIN_EDGE, linewidth=1.0, zorder=2))
                ax.add_patch(art["body"])
                (art["violin"],) = ax.plot([], [], color=VIOLIN_LINE, linewidth=1.8, zorder=3,
                                           solid_capstyle="round")
                self._anim_add(art["violin"])
                (art["bridge"],) = ax.plot([], [], "s", color=VIOLIN_LINE, markersize=3.0, zorder=3)
                self._anim_add(art["bridge"])
            for name, colour in BONE_COLOURS.items():
                lc = LineCollection([], colors=colour, linewidths=BONE_WIDTH_PT[name], zorder=4,
                                    capstyle="round")
                art[f"bones_{name}"] = self._anim_add(lc)
                ax.add_collection(lc)
            cols = np.array([_hex_rgb(c) for c in BONE_COLOURS.values()])[self._part]
            sizes = np.array([JOINT_SIZE_PT2[n] for n in BONE_COLOURS])[self._part]
            art["joints"] = self._anim_add(ax.scatter(np.zeros(S.N_JOINTS), np.zeros(S.N_JOINTS), s=sizes,
                                                      c=cols * 0.7, linewidths=0, zorder=5))
            if self.clip.bow is not None:
                (art["bow"],) = ax.plot([], [], color=BOW_COLOUR, linewidth=1.6, zorder=6,
                                        solid_capstyle="round")
                self._anim_add(art["bow"])
                (art["frog"],) = ax.plot([], [], "s", color=BOW_COLOUR, markersize=4.0, zorder=6)
                self._anim_add(art["frog"])
                art["arrow"] = self._anim_add(ax.annotate(
                    "", xy=(0, 0), xytext=(0, 0), zorder=7,
                    arrowprops={"arrowstyle": "-|>,head_length=0.5,head_width=0.3", "color": BOW_ARROW_COLOUR,
                                "linewidth": 2.0, "shrinkA": 0, "shrinkB": 0}))
            self.axes[view] = ax
            self._art[view] = art

    def _build_readout(self) -> None:
        from matplotlib.lines import Line2D
        from matplotlib.patches import Rectangle

        x0 = self._panel_right_in + PANEL_GAP_IN
        ax = self.fig.add_axes((self._fx(x0), self._fy(PANEL_TOP_IN + PANEL_H_IN),
                                self._fx(FIG_W_IN - x0 - STRIP_RIGHT_IN), PANEL_H_IN / FIG_H_IN))
        ax.set_axis_off()
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        self._time_text = self._anim_add(ax.text(0.0, 0.97, "", fontsize=12, fontweight="bold", va="top"))
        self._frame_text = self._anim_add(ax.text(0.0, 0.89, "", fontsize=8.5, color="#555555", va="top"))
        self._values: dict[str, Any] = {}  # head → Text
        self._swatches: dict[str, Any] = {}  # head → Rectangle
        for i, head in enumerate(L.HEADS):
            y = 0.75 - i * 0.105
            ax.text(0.0, y, head, fontsize=11, color="#444444", va="center")
            sw = Rectangle((0.36, y - 0.035), 0.06, 0.07, facecolor=NONE_COLOUR, edgecolor="#777777",
                           linewidth=0.6)
            ax.add_patch(sw)
            self._swatches[head] = self._anim_add(sw)
            self._values[head] = self._anim_add(ax.text(0.46, y, "", fontsize=13 if head == "bow" else 12,
                                                        fontweight="bold", va="center"))
        handles = [Line2D([], [], color=c, linewidth=BONE_WIDTH_PT[n]) for n, c in BONE_COLOURS.items()]
        names = [PART_LABELS[n] for n in BONE_COLOURS]
        if self.clip.violin is not None:
            handles.append(Line2D([], [], color=VIOLIN_EDGE, linewidth=3.0))
            names.append("violin")
        if self.clip.bow is not None:
            handles += [Line2D([], [], color=BOW_COLOUR),
                        Line2D([], [], color=BOW_ARROW_COLOUR, marker=">", linewidth=1.5)]
            names += ["bow (frog \u25aa \u2192 tip)", "bow stroke direction"]
        missing = [k for k, a in (("violin", self.clip.violin), ("bow", self.clip.bow)) if a is None]
        self.caption = None
        if missing:  # say so rather than guess where the instrument is
            self.caption = ax.text(0.0, 0.33, f"no {' or '.join(missing)} points in this file",
                                   fontsize=9, color="#a00000", style="italic", va="center")
        ax.legend(handles, names, loc="lower left", bbox_to_anchor=(0.0, -0.02), fontsize=7.5, ncol=2,
                  frameon=False, handlelength=1.6, columnspacing=1.0)
        self.readout = ax

    def _build_strip(self) -> None:
        clip = self.clip
        w = FIG_W_IN - STRIP_LEFT_IN - STRIP_RIGHT_IN
        y_tl = STRIP_BOTTOM_IN / FIG_H_IN
        y_mel = (STRIP_BOTTOM_IN + TIMELINE_H_IN + STRIP_GAP_IN) / FIG_H_IN
        self.mel_ax = self.fig.add_axes((self._fx(STRIP_LEFT_IN), y_mel, self._fx(w), MEL_H_IN / FIG_H_IN))
        self.tl_ax = self.fig.add_axes((self._fx(STRIP_LEFT_IN), y_tl, self._fx(w), TIMELINE_H_IN / FIG_H_IN),
                                       sharex=self.mel_ax)
        mel = clip.mel
        lo, hi = np.percentile(mel, MEL_PERCENTILES) if mel is not None else (0.0, 1.0)
        n_mels = mel.shape[1] if mel is not None else N_MELS
        self._mel_img = self.mel_ax.imshow(np.zeros((n_mels, 2)), origin="lower", aspect="auto", cmap="magma",
                                           vmin=lo, vmax=max(hi, lo + 1e-6), interpolation="nearest",
                                           extent=(0, 1, -0.5, n_mels - 0.5))
        if n_mels == N_MELS:
            bins = mel_bin_of(MEL_TICKS_HZ)
            self.mel_ax.set_yticks(bins, [f"{f / 1000:g}k" if f >= 1000 else f"{f}" for f in MEL_TICKS_HZ])
            self.mel_ax.set_ylabel("Hz", fontsize=8)
        else:
            self.mel_ax.set_ylabel("mel bin", fontsize=8)
        self.mel_ax.tick_params(labelsize=7, labelbottom=False)
        self.no_sound = None
        if mel is None:  # say so rather than draw a strip of nothing
            why = f" ({clip.note})" if clip.note else ""
            self.no_sound = self.mel_ax.text(0.5, 0.5, f"no sound in this file{why}",
                                             ha="center", va="center", transform=self.mel_ax.transAxes,
                                             fontsize=9, color="#a00000", style="italic")
        self._palette = {h: np.array([_hex_rgb(c) for c in CLASS_COLOURS[h]]) for h in L.HEADS}
        self._tl_img = self.tl_ax.imshow(np.zeros((len(L.HEADS), 2, 3)), aspect="auto",
                                         interpolation="nearest", extent=(0, 1, len(L.HEADS), 0))
        self.tl_ax.set_ylim(len(L.HEADS), 0)
        self.tl_ax.set_yticks(np.arange(len(L.HEADS)) + 0.5, list(L.HEADS))
        self.tl_ax.tick_params(labelsize=7.5, length=0, axis="y")
        self.tl_ax.tick_params(labelsize=7, axis="x")
        self.tl_ax.set_xlabel("time (s)", fontsize=8)
        for y in range(1, len(L.HEADS)):
            self.tl_ax.axhline(y, color="white", linewidth=1.0)
        self._cursors = [self._anim_add(ax.axvline(0.0, color=c, linewidth=1.4))
                         for ax, c in ((self.mel_ax, "#00e5ff"), (self.tl_ax, "black"))]

    # ---- per page
    def set_window(self, w0: float, w1: float) -> None:
        """Show the strip over [w0, w1] seconds; redraws the cached background if it changed."""
        if self._window == (w0, w1) and self._background is not None:
            return
        clip = self.clip
        a = int(np.clip(np.floor(w0 * clip.fps), 0, clip.n_frames - 1))
        b = int(np.clip(np.ceil(w1 * clip.fps), a + 1, clip.n_frames))
        ext = (a / clip.fps, b / clip.fps)
        if clip.mel is not None:
            self._mel_img.set_data(clip.mel[a:b].T)
            self._mel_img.set_extent((ext[0], ext[1], -0.5, clip.mel.shape[1] - 0.5))
        else:
            self._mel_img.set_extent((ext[0], ext[1], -0.5, N_MELS - 0.5))
        rgb = np.stack([self._palette[h][clip.labels[a:b, i]] for i, h in enumerate(L.HEADS)])  # (4, n, 3)
        self._tl_img.set_data(rgb)
        self._tl_img.set_extent((ext[0], ext[1], len(L.HEADS), 0))
        self.mel_ax.set_xlim(w0, w1)
        self._label_runs(a, b, w0, w1, rgb)
        self._window = (w0, w1)
        self.canvas.draw()
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)

    def _label_runs(self, a: int, b: int, w0: float, w1: float, rgb: np.ndarray) -> None:
        for t in self._run_texts:
            t.remove()
        self._run_texts = []
        fps = self.clip.fps
        px_per_s = self.tl_ax.get_window_extent().width / max(w1 - w0, 1e-9)
        for i, head in enumerate(L.HEADS):
            codes = self.clip.labels[a:b, i]
            edges = np.concatenate([[0], np.flatnonzero(np.diff(codes)) + 1, [len(codes)]])
            for s, e in zip(edges[:-1], edges[1:], strict=True):
                c = int(codes[s])
                t0, t1 = max((a + s) / fps, w0), min((a + e) / fps, w1)
                if c == L.NONE[head] or (t1 - t0) * px_per_s < RUN_LABEL_MIN_PX:
                    continue
                lum = float(rgb[i, s] @ LUMA)
                n_names = max(1, int((t1 - t0) // RUN_LABEL_EVERY_S))
                for k in range(n_names):
                    x = t0 + (k + 0.5) * (t1 - t0) / n_names
                    self._run_texts.append(self.tl_ax.text(x, i + 0.5, RUN_NAMES[head][c], fontsize=6.5,
                                                           ha="center", va="center", clip_on=True,
                                                           color="black" if lum > 0.55 else "white"))

    # ---- per frame
    def render(self, frame: int, window: tuple[float, float]) -> np.ndarray:
        """Draw frame ``frame`` with the strip over ``window`` (s): returns (H, W, 3) uint8 RGB."""
        clip = self.clip
        self.set_window(*window)
        pose = clip.joints[frame]  # (75, 3)
        codes = clip.labels[frame]
        outline = violin_outline(clip.violin[frame : frame + 1])[0] if clip.violin is not None else None
        arrow = (stroke_arrows(clip.bow[frame : frame + 1], clip.labels[frame : frame + 1, 0])[0]
                 if clip.bow is not None else None)
        for view, (h, v) in VIEWS.items():
            art = self._art[view]
            p2 = pose[:, (h, v)]
            for name, bones in self._bones.items():
                art[f"bones_{name}"].set_segments(np.stack([p2[bones[:, 0]], p2[bones[:, 1]]], axis=1))
            art["joints"].set_offsets(p2)
            if outline is not None and clip.violin is not None:
                vl = clip.violin[frame][:, (h, v)]  # scroll, nut, bridge, endpin
                art["body"].set_xy(outline[:, (h, v)])
                art["violin"].set_data(vl[::-1, 0], vl[::-1, 1])
                art["bridge"].set_data(vl[2:3, 0], vl[2:3, 1])
            if clip.bow is not None and arrow is not None:
                frog, tip = clip.bow[frame][:, (h, v)]
                art["bow"].set_data([frog[0], tip[0]], [frog[1], tip[1]])
                art["frog"].set_data([frog[0]], [frog[1]])
                tail, head = arrow[:, (h, v)]
                art["arrow"].xy = (float(head[0]), float(head[1]))
                art["arrow"].set_position((float(tail[0]), float(tail[1])))
                art["arrow"].set_visible(bool(np.all(np.isfinite(head))))
        t = clip.frame_time(frame)
        self._time_text.set_text(f"t = {t:7.3f} s")
        self._frame_text.set_text(f"frame {frame} of {clip.n_frames}  \u00b7  {clip.fps} fps  \u00b7  "
                                  f"{clip.duration:.1f} s")
        for (head, text), code in zip(readout_values(codes).items(), codes, strict=True):
            self._values[head].set_text(text)
            self._swatches[head].set_facecolor(CLASS_COLOURS[head][int(code)])
        for c in self._cursors:
            c.set_xdata([t, t])
        self.canvas.restore_region(self._background)
        for artist in self._anim:
            self.fig.draw_artist(artist)
        buf = np.asarray(self.canvas.buffer_rgba())
        return buf[..., :3].copy()

    def panel_boxes(self) -> dict[str, tuple[int, int, int, int]]:
        """Pixel boxes (x0, y0, x1, y1) of the panels in the rendered image (origin top left)."""
        h = self.canvas.get_width_height()[1]
        out = {}
        for name, ax in (*self.axes.items(), ("readout", self.readout), ("mel", self.mel_ax),
                         ("timeline", self.tl_ax)):
            bb = ax.get_window_extent()
            out[name] = (int(np.ceil(bb.x0)), int(np.ceil(h - bb.y1)), int(bb.x1), int(h - bb.y0))
        return out

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of a rendered frame in pixels."""
        w, h = self.canvas.get_width_height()
        return int(w), int(h)


