"""Time order: the one mechanism that puts records in order before an estimator sees them.

Records sort by :func:`lumenpose.sensors.records.time_order` (time, then an IMU sample
before an optical record at the same time), ties kept in arrival order.

- :class:`ReorderWindow`: records wait ``window_s`` of record time, then leave in that
  order (the fusion node per agent; the fixed-lag smoother). A record older than what has
  left is released at once: the estimator behind decides what to do with it (the EKF
  replays it, the fixed-lag smoother refuses it).

The EKF's side of it, a record older than the newest fused at its own time by a replay from
the checkpoint before it, is :mod:`lumenpose.fusion.replay`.
"""

from __future__ import annotations

import heapq
import itertools

from lumenpose.sensors.records import time_order


class ReorderWindow:
    """A heap that releases records in time order once they are ``window_s`` (record time)
    older than the newest record pushed. Each record travels with a ``tag`` (any value,
    e.g. its arrival time)."""

    def __init__(self, window_s: float):
        if not window_s >= 0.0:
            raise ValueError(f"window_s must be >= 0, got {window_s!r}")
        self.window_s = window_s
        self.newest_s = float("-inf")
        self._heap: list = []
        self._seq = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, record, tag=None) -> list[tuple]:
        """Add one record; return the ``(record, tag)`` pairs now due, in time order."""
        self.newest_s = max(self.newest_s, record.t_s)
        due = self.newest_s - self.window_s
        if not self._heap and record.t_s <= due:
            return [(record, tag)]  # nothing waits and it is due
        heapq.heappush(self._heap, (*time_order(record), next(self._seq), record, tag))
        out = []
        while self._heap and self._heap[0][0] <= due:
            out.append(heapq.heappop(self._heap)[-2:])
        return out

    def flush(self) -> list[tuple]:
        """Every record still waiting, in time order."""
        return [heapq.heappop(self._heap)[-2:] for _ in range(len(self._heap))]
