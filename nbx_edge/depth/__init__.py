"""Depth sources behind one protocol (:mod:`nbx_edge.depth.base`) and the factory ``get_source``.

Source specs (``nbx-edge run --depth SPEC``):
- ``/dev/videoN`` or ``v4l2:/dev/videoN``: V4L2 capture node, Z16 (``v4l2:/dev/video2?format=Y16``)
- ``fifo:PATH``, ``stream:PATH``, or a path that is a FIFO / character device: raw frame stream
  (header documented in :mod:`nbx_edge.depth.rawstream`); ``fifo:`` may name a FIFO that
  does not exist yet (it is waited for); ``fifo:PATH?once=1`` ends when its writer closes
- a directory or ``folder:PATH``: Redwood / TUM folder replay
- ``realsense`` or ``realsense:SERIAL``: pyrealsense2 (extra ``realsense``)
"""

from __future__ import annotations

import os
import stat

from nbx_edge.depth.base import DepthFrame, DepthSource, EndOfStream, ReopeningSource, SourceGone

__all__ = ["DepthFrame", "DepthSource", "EndOfStream", "ReopeningSource", "SourceGone", "get_source"]


def get_source(spec: str, *, width: int = 0, height: int = 0, depth_scale_m: float = 0.001,
               replay_rate_hz: float = 0.0) -> DepthSource:
    """The source for ``spec`` (see the module docstring); ValueError naming a spec it cannot use."""
    spec = spec.strip()
    opts = {}
    if "?" in spec:
        spec, q = spec.split("?", 1)
        opts = dict(kv.split("=", 1) for kv in q.split("&") if "=" in kv)
    kind, _, rest = spec.partition(":")
    if kind == "realsense":
        from nbx_edge.depth.realsense import RealSenseSource

        return RealSenseSource(rest or None, width or 640, height or 480)
    if kind in ("fifo", "stream"):
        from nbx_edge.depth.rawstream import RawStreamSource

        return RawStreamSource(rest, once=opts.get("once") in ("1", "true"))
    if kind == "folder":
        from nbx_edge.depth.folder import FolderSource

        return FolderSource(rest, replay_rate_hz)
    path = rest if kind == "v4l2" else spec
    if kind == "v4l2" or os.path.basename(path).startswith("video"):
        from nbx_edge.depth.v4l2 import V4L2Source

        return V4L2Source(path, width, height, opts.get("format", "Z16"), depth_scale_m)
    if os.path.isdir(path):
        from nbx_edge.depth.folder import FolderSource

        return FolderSource(path, replay_rate_hz)
    if os.path.exists(path):
        mode = os.stat(path).st_mode
        if stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISREG(mode):
            from nbx_edge.depth.rawstream import RawStreamSource

            return RawStreamSource(path)
    raise ValueError(f"depth source {spec!r}: not a /dev/videoN node, FIFO, character device, folder or "
                     "'realsense' (a FIFO that does not exist yet needs the fifo: prefix)")
