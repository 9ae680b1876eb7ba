"""What an agent carries: its sensors, each with its kind, installation, mounting and clock.

An agent is an IMU (the body frame) and a list of :class:`SensorSetup`, at most one per
kind (a record names its kind, not an instance). Each setup holds

- ``spec``: the kind's own description (:mod:`lumenpose.sensors.registry`): a CCD unit's
  geometry, a PSD camera's intrinsics, the Lighthouse stations and deck, the UWB anchors;
- ``mounting``: ``body_T_sensor``, where the sensor sits on the body (:class:`Mounting`);
- ``time_offset_s``: a reading stamped ``t`` was taken at ``t + time_offset_s`` on the
  IMU's clock; ``estimate_time_offset``: the EKF estimates it (one sensor at most: the
  filter has one time-offset state);
- ``mounting_sigma_rad`` / ``mounting_sigma_m``: the mounting's uncertainty (1 sigma per
  axis, in the sensor frame); either above zero: the EKF estimates the mounting, from that
  prior about ``mounting`` (:class:`~lumenpose.fusion.blocks.Mountings`);
- ``noise_scale``: the ratio of the readings' true variance to their stated one (1: as
  stated; a calibration writes what it measured): the floor, and the start, of the
  EKF's adaptive scale for the kind, and the graphs' weight.

The files that describe an agent (``docs/configuration.md``) and the anchor map a
publisher serves are one schema, read in :mod:`lumenpose.transport.anchors`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError

#: a sensor farther than this from the IMU is refused (an agent, not a building)
MAX_LEVER_ARM_M = 10.0


@dataclass(frozen=True)
class Mounting:
    """``body_T_sensor``: the sensor frame's attitude ``R`` (body_R_sensor) and origin
    ``t_m`` (m) in the body frame; ``p_body = R p_sensor + t_m``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R, t = np.asarray(self.R, float), np.asarray(self.t_m, float)
        if (
            R.shape != (3, 3)
            or not np.isfinite(R).all()
            or not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0)
        ):
            raise InputError(f"body_T_sensor: R is not a rotation: {R.tolist()}")
        if t.shape != (3,) or not np.isfinite(t).all() or np.abs(t).max() > MAX_LEVER_ARM_M:
            raise InputError(
                f"body_T_sensor: t_m must be 3 finite numbers within {MAX_LEVER_ARM_M:g} m, "
                f"got {t.tolist()}"
            )
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t_m", t)

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.R, np.eye(3)) and not self.t_m.any())

    def sensor_pose(self, R, p) -> tuple[np.ndarray, np.ndarray]:
        """world_T_sensor = world_T_body * body_T_sensor, the body at ``(R, p)``."""
        return R @ self.R, p + R @ self.t_m


#: the largest time offset a sensor may state, s
MAX_TIME_OFFSET_S = 0.1
#: the widest mounting prior a sensor may state (rad, m): beyond it the filter's
#: linearisation about the stated mounting no longer holds; measure it better first
MAX_MOUNTING_SIGMA = (0.2, 0.2)


@dataclass(frozen=True)
class SensorSetup:
    """One sensor on the agent (module docstring)."""

    kind: str
    spec: Any = None
    mounting: Mounting = field(default_factory=Mounting)
    time_offset_s: float = 0.0
    estimate_time_offset: bool = False
    noise_scale: float = 1.0
    mounting_sigma_rad: float = 0.0
    mounting_sigma_m: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind:
            raise InputError(f"kind must be a sensor kind's name, got {self.kind!r}")
        td = self.time_offset_s
        number = isinstance(td, int | float) and not isinstance(td, bool)
        if not (number and abs(td) <= MAX_TIME_OFFSET_S):
            raise InputError(
                f"time_offset_s must be a number of seconds within {MAX_TIME_OFFSET_S:g}, "
                f"got {td!r}"
            )
        if not isinstance(self.estimate_time_offset, bool):
            raise InputError(
                f"estimate_time_offset must be true or false, got {self.estimate_time_offset!r}"
            )
        k = self.noise_scale
        number = isinstance(k, int | float) and not isinstance(k, bool)
        if not (number and math.isfinite(k) and k >= 1.0):
            raise InputError(f"noise_scale must be a number >= 1 (a variance ratio), got {k!r}")
        if not isinstance(self.mounting, Mounting):
            raise InputError(f"mounting must be a Mounting, got {type(self.mounting).__name__}")
        for name, bound in zip(("mounting_sigma_rad", "mounting_sigma_m"), MAX_MOUNTING_SIGMA,
                               strict=True):  # fmt: skip
            s = getattr(self, name)
            number = isinstance(s, int | float) and not isinstance(s, bool)
            if not (number and 0.0 <= s <= bound):
                raise InputError(f"{name} must be a number in [0, {bound:g}], got {s!r}")
            object.__setattr__(self, name, float(s))
        object.__setattr__(self, "time_offset_s", float(td))
        object.__setattr__(self, "noise_scale", float(k))

    @property
    def estimates_mounting(self) -> bool:
        """The EKF estimates this sensor's mounting (a prior sigma above zero)."""
        return self.mounting_sigma_rad > 0.0 or self.mounting_sigma_m > 0.0


def check_setups(setups) -> tuple[SensorSetup, ...]:
    """``setups`` as a tuple, with at most one per kind and one estimated time offset;
    ``InputError`` naming the entry (``sensors[i]``) otherwise."""
    out = tuple(setups)
    seen: dict[str, int] = {}
    estimated = None
    for i, s in enumerate(out):
        if not isinstance(s, SensorSetup):
            raise InputError(f"sensors[{i}]: a SensorSetup, got {type(s).__name__}")
        if s.kind in seen:
            raise InputError(
                f"sensors[{i}]: a second {s.kind} sensor (sensors[{seen[s.kind]}]): an agent "
                "carries one sensor of each kind"
            )
        seen[s.kind] = i
        if s.estimate_time_offset:
            if estimated is not None:
                raise InputError(
                    f"sensors[{i}].estimate_time_offset: sensors[{estimated}] already "
                    "estimates its offset (the filter has one time-offset state)"
                )
            estimated = i
    return out


def setup_of(setups, kind: str) -> SensorSetup | None:
    """The setup of ``kind`` among ``setups``, or None."""
    return next((s for s in setups if s.kind == kind), None)
