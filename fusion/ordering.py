"""Time order: the one mechanism that puts records in order before an estimator sees them.

Records sort by :func:`lumenpose.sensors.records.time_order` (time, then an IMU sample
before an optical record at the same time), ties kept in arrival order.

- :class:`ReorderWindow`: records wait ``window_s`` of record time, then leave in that
  order (the fusion node per agent; the fixed-lag smoother). A record older than what has
  left is released at once: the estimator behind decides what to do with it (the EKF
  replays it, the fixed-lag smoother refuses it).
- :class:`ReplayHistory`: the EKF's side of it: checkpoints of the filter and the records
  fused after the oldest, so that a record older than the newest is fused at its own time
  by a replay from the checkpoint before it.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
from collections import deque
from typing import Any

from lumenpose.sensors.records import ImuSample, time_order

from .errors import DuplicateRecordError, LateRecordError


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


class ReplayHistory:
    """Checkpoints (every epoch of the last ``history_s``, and the newest one before that)
    and the records after the oldest checkpoint (at most ``keep_max_s`` of them: an optical
    blackout), in time order. ``rewind(record)`` gives the checkpoint to restart from and
    the records to re-fuse after it, the late one among them."""

    def __init__(self, history_s: float, keep_max_s: float):
        self.history_s = history_s
        self.keep_max_s = keep_max_s
        self._keep_s = history_s + 0.1  # records kept at least this long
        self._checkpoints: deque = deque()
        self._records: deque = deque()  # (time_order..., seq, record), in time order
        self._records_from = float("-inf")  # every record after this time is kept
        self._seq = itertools.count()

    def clear(self) -> None:
        self._checkpoints.clear()
        self._records.clear()
        self._records_from = float("-inf")

    def checkpoint(self, cp, t_newest_s: float) -> None:
        """Keep ``cp`` (anything with ``t_s``); drop the ones no late record can need."""
        cps = self._checkpoints
        cps.append(cp)
        horizon = t_newest_s - self.history_s
        while len(cps) > 1 and cps[1].t_s < horizon:
            cps.popleft()

    def remember(self, record, t_newest_s: float) -> None:
        """Keep a record just fused (in time order); drop the ones no replay can need: a
        replay starts at the newest checkpoint before the late record, and the oldest
        checkpoint kept is the newest one before the horizon - after an optical blackout
        longer than ``history_s``, the one before the blackout. A record older than the
        newest kept (an IMU sample fused after the detection that waits for it) goes in its
        place."""
        item = (*time_order(record), next(self._seq), record)
        recs = self._records
        if recs and item[:2] < recs[-1][:2]:
            i = len(recs) - 1
            while i > 0 and item[:2] < recs[i - 1][:2]:
                i -= 1
            recs.insert(i, item)
        else:
            recs.append(item)
        if self._records[0][0] >= t_newest_s - self._keep_s:
            return
        horizon = t_newest_s - self._keep_s
        cp0 = self._checkpoints[0].t_s if self._checkpoints else horizon
        if cp0 < horizon:
            horizon = max(cp0, t_newest_s - self.keep_max_s)
        while self._records and self._records[0][0] < horizon:
            self._records_from = self._records.popleft()[0]

    def replay_start(self, record) -> int:
        """For a late ``record``: the index of the checkpoint a replay restarts from (the
        newest before it; an IMU sample belongs before an epoch at its own time), changing
        nothing. :class:`LateRecordError` if that checkpoint, or the records after it, are no
        longer kept; :class:`DuplicateRecordError` if the history holds it already."""
        key = _identity(record)
        for it in reversed(self._records):  # the late ones are near the end
            if it[0] < record.t_s:
                break
            if _identity(it[-1]) == key:
                raise DuplicateRecordError(f"record at t={record.t_s:.6f} s is held already")
        times = [c.t_s for c in self._checkpoints]
        if type(record) is ImuSample:
            k = bisect.bisect_left(times, record.t_s) - 1
        else:
            k = bisect.bisect_right(times, record.t_s) - 1
        if k < 0:
            oldest = f"{times[0]:.6f} s" if times else "none"
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s is older than the history horizon "
                f"(oldest checkpoint {oldest})"
            )
        t_cp = times[k]
        if t_cp < self._records_from:
            raise LateRecordError(
                f"record at t={record.t_s:.6f} s needs a replay from {t_cp:.6f} s (the "
                f"checkpoint before it), older than the records kept ({self._records_from:.6f} s)"
            )
        return k

    def replay_size(self, k: int) -> int:
        """How many records a replay from checkpoint ``k`` re-fuses (those after it)."""
        t_cp = self._checkpoints[k].t_s
        n = 0
        for it in reversed(self._records):
            if it[0] <= t_cp:
                break
            n += 1
        return n

    def rewind(self, record, k: int | None = None) -> tuple[Any, list]:
        """Rewind for the late ``record`` to checkpoint ``k`` (default: :meth:`replay_start`,
        and its errors): that checkpoint and every record after it with the late one, in
        time order. The checkpoints after it are dropped (the replay makes them again); the
        records stay in the history, the late one in its place."""
        if k is None:
            k = self.replay_start(record)
        cps = self._checkpoints
        cp = cps[k]
        while len(cps) > k + 1:  # the ones after it are made again by the replay
            cps.pop()
        items = [(*time_order(record), next(self._seq), record)]
        while self._records and self._records[-1][0] > cp.t_s:
            items.append(self._records.pop())
        items.sort()
        self._records.extend(items)  # in time order, the late one in its place
        return cp, [it[-1] for it in items]


def _identity(record) -> tuple:
    """What makes two records the same reading: sensor kind, time, anchors."""
    return (
        type(record),
        record.t_s,
        getattr(record, "anchor_id", None),
        tuple(getattr(record, "emitter_ids", ())),
    )
