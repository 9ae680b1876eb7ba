"""A source's clock as a node sees it: which record times are plausible.

A record time must be finite, not behind the source's newest by more than ``max_back_s``
and not ahead of it by more than ``max_lead_s``. One implausible record (a bit flip, a
hostile packet, ``t = 1e300``) is refused and changes nothing. But ``rebase_after`` records
in a row refused the same way, in time order among themselves and over at least
``rebase_s`` of wall time with no plausible record among them, are a new time base (a
rebooted device whose clock starts again at 0, a clock that jumped): the clock takes it,
and says so (:attr:`SourceClock.rebased`), so that the caller restarts what depended on the
old one. The wall-time span is what tells a reboot from a replay: captured traffic played
back at once is thousands of old records in a row too, but within milliseconds, and the
live records around it break the streak.
"""

from __future__ import annotations

import math
import time

#: refusals of :meth:`SourceClock.check`
NOT_FINITE, BEHIND, AHEAD = "not finite", "behind", "ahead"


class SourceClock:
    def __init__(
        self,
        max_lead_s: float = 10.0,
        max_back_s: float = 0.0,
        rebase_after: int = 50,
        rebase_s: float = 0.0,
        clock=time.monotonic,
    ):
        self.max_lead_s, self.max_back_s = max_lead_s, max_back_s
        self.rebase_after, self.rebase_s, self.clock = rebase_after, rebase_s, clock
        self._since = 0.0  # wall time of the streak's first record
        self.newest_s: float | None = None
        self.rebases = 0  # new time bases taken
        self.rebased = False  # the last accepted record started a new time base
        self._streak: list[float] = []  # the last refused times, if in order among themselves

    def check(self, t_s: float) -> str | None:
        """None if ``t_s`` is plausible (and taken as the newest if it is), else why not."""
        self.rebased = False
        if not math.isfinite(t_s):
            return NOT_FINITE
        newest = self.newest_s
        if newest is None or newest - self.max_back_s <= t_s <= newest + self.max_lead_s:
            if newest is None or t_s > newest:
                self.newest_s = t_s
            self._streak.clear()
            return None
        why = BEHIND if t_s < newest else AHEAD
        s = self._streak
        if s and not s[-1] <= t_s <= s[-1] + self.max_lead_s:
            s.clear()  # not in order among themselves: no time base
        if not s:
            self._since = self.clock()
        s.append(t_s)
        if len(s) < self.rebase_after or self.clock() - self._since < self.rebase_s:
            return why
        self.newest_s, self.rebased = t_s, True
        self.rebases += 1
        s.clear()
        return None
