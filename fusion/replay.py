"""Late records: a record older than the newest fused is fused at its own time, by a
replay from the checkpoint before it.

- :class:`ReplayHistory`: checkpoints of the filter and the records fused after the oldest.
- :class:`Replay`: one replay's bookkeeping for the filter - where it restarts, which
  records it re-fuses, the replay gate (a node's budget), and the tallies muted for the
  records already counted (:attr:`lumenpose.fusion.health.Health.counting`), the late
  record counted as in time order. The filter re-fuses the records through its own
  :meth:`~lumenpose.fusion.ekf.EkfEstimator.process` path: one path, the in-order run's
  result to the last bit (tested).
"""

from __future__ import annotations

import bisect
import itertools
from collections import deque
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

from lumenpose.sensors.records import ImuSample, time_order

from .errors import DuplicateRecordError, LateRecordError
from .health import Health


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
        self._trim(t_newest_s)

    def remember_samples(self, samples, t_newest_s: float) -> None:
        """:meth:`remember` each of ``samples``: IMU samples in time order, each after every
        record kept (a run the filter integrated in one call)."""
        if not samples:
            return
        recs, seq = self._records, self._seq
        if recs and samples[0].t_s <= recs[-1][0]:
            for s in samples:
                self.remember(s, t_newest_s)
            return
        recs.extend((s.t_s, 0, next(seq), s) for s in samples)
        self._trim(t_newest_s)

    def _trim(self, t_newest_s: float) -> None:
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


class Replay:
    """The replays of one filter: its :class:`ReplayHistory` and the record a replay runs
    for. ``gate``, if set, is called with a late record and the number of records its
    replay would re-fuse, before the replay; False skips it (counted in
    ``replays_skipped``, :class:`LateRecordError`)."""

    def __init__(self, history_s: float, keep_max_s: float, health: Health):
        self.history = ReplayHistory(history_s, keep_max_s)
        self.health = health
        self.gate: Callable[[Any, int], bool] | None = None
        self.late_record = None  # the record the running replay is for
        self._counting_outer = True  # whether the running replay's own records count

    @property
    def running(self) -> bool:
        return self.late_record is not None

    def rewind(self, record) -> tuple[Any, list]:
        """``(checkpoint, records)`` for the late ``record``: the checkpoint before it and
        every record to re-fuse after it, the late one in its place. Raises (counted)
        :class:`LateRecordError` (beyond the history; the gate said no) or
        :class:`DuplicateRecordError`."""
        h, count = self.history, self.health.count
        try:
            k = h.replay_start(record)
        except LateRecordError:
            count("late_refused")
            raise
        except DuplicateRecordError:
            count("duplicates")
            raise
        if self.gate is not None and not self.gate(record, h.replay_size(k)):
            count("replays_skipped")
            raise LateRecordError(f"record at t={record.t_s:.6f} s: replay skipped (gate)")
        count("replays")
        return h.rewind(record, k)

    @contextmanager
    def run(self, record):
        """While a replay for ``record`` re-fuses: the tallies muted (:meth:`fusing`
        unmutes them for the late record)."""
        health = self.health
        before = self.late_record, health.counting, self._counting_outer
        self.late_record, self._counting_outer = record, health.counting
        health.counting = False
        try:
            yield
        finally:
            self.late_record, health.counting, self._counting_outer = before

    @contextmanager
    def fusing(self, record):
        """Fusing ``record`` in a replay: counted if it is the late record (and the replay
        is not itself inside an uncounted one)."""
        health = self.health
        before = health.counting
        if record is self.late_record:
            health.counting = self._counting_outer
        try:
            yield
        finally:
            health.counting = before


def _identity(record) -> tuple:
    """What makes two records the same reading: sensor kind, time, anchors."""
    return (
        type(record),
        record.t_s,
        getattr(record, "anchor_id", None),
        tuple(getattr(record, "emitter_ids", ())),
    )
