"""The preview's drawing of a take, where the engine's command line can use it (no torch, no training code).

- :mod:`~realtime.preview.clip`: reading a take (a dataset file, an ``infer`` file, a ``listen``
  recording) and choosing its frames;
- :mod:`~realtime.preview.figure`: the picture of one frame (skeleton from three sides, violin and bow,
  labels, the sound and label strip);
- :mod:`~realtime.preview.video`: PNG, GIF and MP4 (with sound) writers, frames streamed to ffmpeg.

``syncviolin render`` and ``python -m offline_train.preview`` use it. Drawing needs matplotlib, pillow,
tqdm and an ffmpeg (the ``preview`` extra: ``pip install 'syncviolinist-rt[preview]'``); they are
imported only when a figure or a file is made, so reading a clip needs none of them.
"""

from .clip import Clip, PreviewError, load_clip
from .video import RenderResult, render, render_gif, render_mp4, render_png

__all__ = ["Clip", "PreviewError", "RenderResult", "load_clip", "render", "render_gif", "render_mp4",
           "render_png"]
