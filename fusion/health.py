"""The EKF's health: what it counts, each anchor's innovation status, and the evidence that
the state is lost (the restart's cause). Plain data, no estimation.

- :class:`EkfCounters`: records by kind, readings fused, gate rejects, refusals, replays,
  restarts by cause. A replay re-fuses records already counted: while it runs,
  :attr:`Health.counting` is False and only the late record itself is counted (as in time
  order), so the counts are the in-order run's.
- :class:`AnchorStatus`: per (sensor, anchor) accepted/rejected counts and the last
  innovation and test ratio (NIS over the gate's threshold).
- Restart evidence (:attr:`Health.cause`), only on evidence that persists and never in the
  ``restart_holdoff_s`` after a (re)start:

  - ``diverged``: a run of at least ``reset_after_rejects`` gate rejects lasting
    ``divergence_s``;
  - ``unexplained``: a noise scale driven to its bound ``noise_scale_max`` (no noise level
    explains the innovations: the state is wrong);
  - ``lost``: a prior wider than ``lost_sigma_m`` at an update (a long blackout);
  - ``non-finite``: a state or covariance that is no longer finite.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field


@dataclass
class AnchorStatus:
    """Innovation statistics of one (sensor, anchor) pair."""

    accepted: int = 0
    rejected: int = 0
    last_innovation: float = float("nan")  # m (CCD) or norm in m (PSD)
    last_test_ratio: float = float("nan")  # NIS / gate threshold (> 1: rejected)
    last_fusion_t_s: float = float("nan")


@dataclass
class EkfCounters:
    imu: int = 0
    optical: Counter = field(default_factory=Counter)  # records per sensor kind
    readings_fused: int = 0
    gate_rejects: int = 0
    behind_sensor: int = 0
    late_refused: int = 0
    replays: int = 0
    replays_skipped: int = 0  # late records the replay gate refused (``replay_gate``)
    unknown_anchor: int = 0
    imu_gaps: int = 0
    duplicates: int = 0
    out_of_range: int = 0  # IMU samples beyond the IMU's measurement range, refused
    resets: int = 0  # re-starts, each counted with its cause in ``restart_causes``
    #: diverged, unexplained, lost, non-finite
    restart_causes: Counter = field(default_factory=Counter)

    @property
    def ccd(self) -> int:
        return self.optical["ccd"]

    @property
    def psd(self) -> int:
        return self.optical["psd"]


class Health:
    """Counters, statuses and restart evidence of one filter (module docstring)."""

    def __init__(self, config):
        self.config = config
        self.counters = EkfCounters()
        self.status: dict[tuple[str, int], AnchorStatus] = {}
        #: False while a replay re-fuses records already counted
        self.counting = True
        #: the restart's cause, once there is evidence (None: none)
        self.cause: str | None = None

    def count(self, name: str, n: int = 1) -> None:
        """``counters.<name> += n``, unless a replay re-fuses what was counted."""
        if self.counting:
            setattr(self.counters, name, getattr(self.counters, name) + n)

    def count_optical(self, kind: str) -> None:
        if self.counting:
            self.counters.optical[kind] += 1

    def restarted(self, cause: str) -> None:
        """A restart (counted in replays too: it happens again)."""
        self.counters.resets += 1
        self.counters.restart_causes[cause] += 1
        self.cause = None

    def block(self, key, ok: bool, innov: float, ratio: float, t_s: float) -> None:
        """One block's gate outcome into its anchor's status."""
        st = self.status.get(key)
        if st is None:
            st = self.status[key] = AnchorStatus()
        if self.counting:
            if ok:
                st.accepted += 1
            else:
                st.rejected += 1
        st.last_innovation, st.last_test_ratio = innov, ratio
        if ok:
            st.last_fusion_t_s = t_s

    def gate_outcome(self, x, keys, usable, ok, innov, ratios, t_s: float) -> None:
        """The gate's outcome of one record's blocks: statuses, rejects counted, the run of
        rejects in the state ``x`` (its ``consecutive_rejects`` since ``t_first_reject_s``,
        kept in checkpoints), and ``diverged`` once the run persists."""
        for key, u, good, inn, ratio in zip(keys, usable, ok, innov, ratios, strict=True):
            if not u:
                continue
            self.block(key, good, inn, ratio, t_s)
            if good:
                x.consecutive_rejects = 0
                x.t_first_reject_s = math.inf
                continue
            self.count("gate_rejects")
            x.consecutive_rejects += 1
            x.t_first_reject_s = min(x.t_first_reject_s, t_s)
        c = self.config
        if x.consecutive_rejects >= c.reset_after_rejects:
            persisted = t_s - x.t_first_reject_s >= c.divergence_s
            if persisted and self.after_holdoff(x, t_s):
                self.cause = "diverged"

    def noise_level(self, x, level: float, t_s: float) -> None:
        """A noise scale at its bound: ``unexplained`` (after the hold-off)."""
        if level >= self.config.noise_scale_max and self.after_holdoff(x, t_s):
            self.cause = "unexplained"

    def lost(self, x, position_sigma_m: float, t_s: float) -> bool:
        """The prior too wide for a linearised update to be trusted (after the hold-off)."""
        return position_sigma_m > self.config.lost_sigma_m and self.after_holdoff(x, t_s)

    def after_holdoff(self, x, t_s: float) -> bool:
        return t_s - x.t_started_s >= self.config.restart_holdoff_s
