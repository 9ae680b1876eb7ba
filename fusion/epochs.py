"""The one epoch rule: which records share a state, and when a state is made.

Used by the EKF (:class:`~lumenpose.fusion.ekf.EkfEstimator`) and by every graph built from
records (:func:`~lumenpose.fusion.factors.build_batch_graph`: the batch, the start-up
graph, the Cramer-Rao bound), so that they agree on the states without asking each other.

The rule, for records in time order after a start at ``t0``:

1. **An optical record is a state at its own stamp** (one state per record: every reading
   fused at its time exactly, no interpolation). A record at or before ``t0`` belongs to
   the start, not to the flight after it.
2. **It waits for the IMU sample that closes its interval**, the first sample at or after
   its stamp, so that the IMU between the state before and it is integrated up to its
   stamp exactly; the samples before it that arrive after it are then still in order.
3. **Unless the IMU is in a gap**: a record more than ``imu_gap_s`` after the newest IMU
   sample is made a state at once, the newest sample held across the gap
   (:class:`~lumenpose.fusion.imu.ImuCursor`); the records waiting before it go first.
4. **A record at or before the time the IMU is integrated to** (an IMU sample at its
   stamp came first) is a state at once, on the samples already integrated.
5. **A record no model of the configuration takes** (an unsupported type, an unknown
   anchor) and an IMU sample beyond the IMU's range are no part of any state: refused,
   and counted (:class:`EpochReport`), never dropped silently.

:func:`placement` is rules 2-4 for one record; :func:`epoch_times` applies the whole rule
to a record list, as a graph does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.records import ImuSample

WAIT = 0  #: the record waits for the IMU sample after it (rule 2)
NOW = 1  #: a state at once, on the IMU integrated so far (rule 4)
GAP = 2  #: a state at once across an IMU gap, after the records waiting (rule 3)


def placement(t_s: float, t_integrated_s: float, t_imu_s: float, imu_gap_s: float) -> int:
    """Where an optical record stamped ``t_s`` goes, with the IMU integrated up to
    ``t_integrated_s`` and its newest sample at ``t_imu_s``: :data:`WAIT`, :data:`NOW` or
    :data:`GAP` (the module's rules 2-4)."""
    if t_s - t_imu_s <= imu_gap_s and t_s > t_integrated_s:
        return WAIT
    return NOW if t_s <= t_integrated_s else GAP


@dataclass
class EpochReport:
    """What a graph made of its records: ``states`` (the first at the start included),
    ``optical`` records made states, and those that were not, by reason: ``before_start``
    (at or before the first state), ``refused`` (no model of the configuration takes them;
    an IMU sample beyond its range), ``not_in_epochs`` (the caller's epochs had no state at
    their time: a start-up window ending before them, a bound's chosen epochs)."""

    states: int = 0
    optical: int = 0
    before_start: int = 0
    refused: int = 0
    not_in_epochs: int = 0

    @property
    def left_out(self) -> int:
        return self.before_start + self.refused + self.not_in_epochs


def accepts(models: dict, config, record) -> bool:
    """Rule 5: whether a record can be part of a state (an IMU sample in range, an optical
    record a model of the configuration takes)."""
    if type(record) is ImuSample:
        return config.imu.in_range(record.gyro_rad_s, record.accel_m_s2)
    model = models.get(type(record))
    if model is None:
        return False
    try:
        model.check(record)
    except LumenposeError:
        return False
    return True


def clipped(records, spec) -> set[int]:
    """Rule 5 for the IMU samples of ``records`` at once: the ``id`` of each sample beyond
    the IMU's range (``spec``: its :class:`~lumenpose.sensors.imu.ImuSpec`)."""
    imu = [r for r in records if type(r) is ImuSample]
    if not imu:
        return set()
    ok = spec.in_range_rows(np.array([r.gyro_rad_s for r in imu]),
                            np.array([r.accel_m_s2 for r in imu]))  # fmt: skip
    return {id(imu[i]) for i in np.flatnonzero(~ok)}


def epoch_times(records, t0_s: float, models: dict, config) -> list[float]:
    """The states' times a graph of ``records`` (time order) started at ``t0_s`` has:
    ``t0_s`` and the stamp of each optical record after it that a model takes (rules 1
    and 5). Rules 2-4 decide only which IMU samples go into which state's factor."""
    times = [t0_s]
    for r in records:
        if type(r) is not ImuSample and r.t_s > t0_s and accepts(models, config, r):
            times.append(r.t_s)
    return times
