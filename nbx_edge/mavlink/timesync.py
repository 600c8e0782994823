"""Mapping the autopilot's clock (time since boot) to ours.

``offset_s = remote - local``. Two estimators, best first:
- TIMESYNC round trips: we send (tc1=0, ts1=our ns), the autopilot answers (tc1=its ns, ts1=ours);
  offset = tc1 - (ts1 + rtt/2). The sample with the smallest round trip in a sliding window wins.
- one-way bound from stamped messages: remote_stamp - local_receive_time <= offset (the link only
  adds latency), so the largest value seen is the estimate (used until TIMESYNC answers, and on
  log replay where our requests were never sent).
A jump of more than ``jump_s`` (autopilot reboot) resets both.
"""

from __future__ import annotations

from collections import deque


class TimeSync:
    def __init__(self, window: int = 16, jump_s: float = 1.0):
        self.window = window
        self.jump_s = jump_s
        self.reset()

    def reset(self) -> None:
        self._rtt_samples: deque[tuple[float, float]] = deque(maxlen=self.window)  # (rtt_s, offset_s)
        self._one_way: float | None = None
        self.round_trips = 0

    @property
    def synced(self) -> bool:
        """True once a TIMESYNC round trip has been measured."""
        return bool(self._rtt_samples)

    @property
    def offset_s(self) -> float | None:
        """remote - local in seconds; None before any estimate."""
        if self._rtt_samples:
            return min(self._rtt_samples)[1]
        return self._one_way

    @property
    def rtt_s(self) -> float | None:
        return min(self._rtt_samples)[0] if self._rtt_samples else None

    def add_round_trip(self, tc1_ns: int, ts1_ns: int, now_ns: int) -> bool:
        """An answer to our TIMESYNC request; returns False for an implausible one."""
        rtt = (now_ns - ts1_ns) * 1e-9
        if rtt < 0 or rtt > 1.0:
            return False
        offset = (tc1_ns - ts1_ns) * 1e-9 - rtt / 2
        if self._one_way is not None and not (self._one_way - rtt - 1e-3 <= offset <= self._one_way + self.jump_s):
            return False  # contradicts the stamped messages (an answer from before a reboot)
        cur = self.offset_s
        if cur is not None and abs(offset - cur) > self.jump_s and self.synced:
            self.reset()
        self._rtt_samples.append((rtt, offset))
        self.round_trips += 1
        return True

    def observe(self, remote_s: float, local_receive_s: float) -> None:
        """A message stamped ``remote_s`` (autopilot clock) that arrived at ``local_receive_s``."""
        bound = remote_s - local_receive_s
        if self._one_way is None or bound > self._one_way or bound < self._one_way - self.jump_s:
            self._one_way = bound
        cur = self.offset_s
        if self.synced and bound > cur + self.jump_s:  # remote clock jumped ahead of the TIMESYNC fit
            self.reset()
            self._one_way = bound

    def to_local(self, remote_s: float) -> float | None:
        off = self.offset_s
        return None if off is None else remote_s - off

    def to_remote(self, local_s: float) -> float | None:
        off = self.offset_s
        return None if off is None else local_s + off
