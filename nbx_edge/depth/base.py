"""The depth-source protocol, the frame type, and reopening with backoff.

A source yields :class:`DepthFrame` (raw uint16 depth, capture stamp on our clock
``time.monotonic()``, metres per unit, optional intrinsics). ``read(timeout_s)`` returns a frame,
or None when none arrived in time; it raises :class:`SourceGone` when the device or writer went
away (unplugged camera, producer exited) and :class:`EndOfStream` when a replay is finished.
:class:`ReopeningSource` turns SourceGone into reopen attempts with exponential backoff, so the
mapper keeps running and resumes when the source comes back.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from nbx_edge.intrinsics import Intrinsics

log = logging.getLogger(__name__)


class SourceGone(OSError):
    """The source vanished (device unplugged, FIFO writer closed); it may come back."""


class EndOfStream(Exception):
    """A finite source (folder replay) has no more frames."""


@dataclass
class DepthFrame:
    """One depth image [H, W] uint16; depth in metres = ``depth * depth_scale_m`` (0 = no return)."""

    depth: np.ndarray
    stamp_s: float  # capture time, our clock (CLOCK_MONOTONIC seconds)
    depth_scale_m: float = 0.001
    intrinsics: Intrinsics | None = None  # None: use the configured intrinsics
    sequence: int = 0
    T_map_cam: np.ndarray | None = None  # pose carried by a dataset replay (used without MAVLink)


class DepthSource(Protocol):
    name: str

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> DepthFrame | None: ...

    def close(self) -> None: ...


class ReopeningSource:
    """Wraps a source: opens lazily, reopens after SourceGone/OSError with backoff (``initial_s`` doubling
    up to ``max_s``, reset by the next frame). ``state`` is "open", "waiting" or "closed"."""

    def __init__(self, source: DepthSource, initial_s: float = 0.1, max_s: float = 2.0):
        self.source = source
        self.name = source.name
        self.initial_s, self.max_s = initial_s, max_s
        self.backoff_s = initial_s
        self.state = "closed"
        self.reopens = 0
        self.losses = 0
        self.last_error: str | None = None
        self._next_try = 0.0

    def _try_open(self) -> bool:
        if time.monotonic() < self._next_try:
            return False
        try:
            self.source.open()
        except (OSError, SourceGone) as e:
            self._fail(e)
            return False
        if self.losses:
            self.reopens += 1
            log.info("depth source %s reopened", self.name)
        self.state = "open"
        return True

    def _fail(self, e: Exception) -> None:
        msg = f"{type(e).__name__}: {e}"
        if msg != self.last_error:
            log.warning("depth source %s unavailable (%s); retrying with backoff", self.name, msg)
        self.last_error = msg
        self.state = "waiting"
        self._next_try = time.monotonic() + self.backoff_s
        self.backoff_s = min(self.max_s, self.backoff_s * 2)

    def read(self, timeout_s: float) -> DepthFrame | None:
        deadline = time.monotonic() + timeout_s
        if self.state != "open" and not self._try_open():
            time.sleep(max(0.0, min(deadline - time.monotonic(), self._next_try - time.monotonic())))
            return None
        try:
            frame = self.source.read(max(0.0, deadline - time.monotonic()))
        except (SourceGone, OSError) as e:
            self.losses += 1
            self.source.close()
            self._fail(e)
            return None
        if frame is not None:
            self.backoff_s = self.initial_s
            self.last_error = None
        return frame

    def open(self) -> None:
        self._try_open()

    def close(self) -> None:
        self.source.close()
        self.state = "closed"
