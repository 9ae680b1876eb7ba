"""Measurement records: defined once, shared by the simulator, the estimators and the codec.

Every record carries ``t_s``: the time its measurement was taken (float seconds, one
monotonic clock per agent), never the time it was sent. Arrays are numpy, SI units.

- :class:`ImuSample`: gyro (rad/s) and specific force (m/s^2, +g up at rest) in the body
  frame, each the average over the sample interval that *ends* at ``t_s``.
- :class:`CcdDetection`: one anchor seen by the linear-CCD sensor: its four readings (m,
  NaN where a unit did not read it: out of range, dead, or saturated) and their 1-sigma.
- :class:`PsdObservation`: one FDMA integration window of the PSD: the emitters seen, their
  undistorted impact points (m) and 2x2 covariances (m^2).
- :class:`LighthouseSweep`: one rotation of one Lighthouse base station: the sweep angles
  (rad, calibration removed) its light planes had at the photodiodes they crossed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise InputError(f"{name} must have shape ({n},), got {a.shape}")
    return a


_set = object.__setattr__  # the frozen records' constructors set their checked fields


def _time(t) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise InputError(f"t_s must be finite, got {t!r}")
    return t


@dataclass(frozen=True, eq=False)
class ImuSample:
    t_s: float
    gyro_rad_s: np.ndarray  # (3,) body frame
    accel_m_s2: np.ndarray  # (3,) specific force, body frame

    def __post_init__(self) -> None:
        t = _time(self.t_s)
        g = _vec(self.gyro_rad_s, 3, "gyro_rad_s")
        a = _vec(self.accel_m_s2, 3, "accel_m_s2")
        if not (np.isfinite(g).all() and np.isfinite(a).all()):
            raise InputError(f"IMU sample at t={t} has non-finite values")
        _set(self, "t_s", t)
        _set(self, "gyro_rad_s", g)
        _set(self, "accel_m_s2", a)

    @classmethod
    def checked_in_bulk(cls, t_s: float, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray):
        """A sample whose values the caller has checked already, for many at once (a
        decoded batch: float64, shapes ``(3,)``, every value finite; :func:`batch_arrays`):
        the same sample, without the per-sample checks (a tenth of the cost)."""
        out = object.__new__(cls)
        _set(out, "t_s", float(t_s))
        _set(out, "gyro_rad_s", gyro_rad_s)
        _set(out, "accel_m_s2", accel_m_s2)
        return out


def batch_arrays(t_s, gyro_rad_s, accel_m_s2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU samples as arrays ``(t (N,), gyro (N, 3), accel (N, 3))``, float64, checked as
    :class:`ImuSample` checks one (finite values, the shapes): ``InputError`` otherwise."""
    t = np.ascontiguousarray(t_s, dtype=float).reshape(-1)
    g = np.ascontiguousarray(gyro_rad_s, dtype=float)
    a = np.ascontiguousarray(accel_m_s2, dtype=float)
    if g.shape != (t.size, 3) or a.shape != (t.size, 3):
        raise InputError(
            f"IMU batch: {t.size} times need gyro and accel of shape ({t.size}, 3), "
            f"got {g.shape} and {a.shape}"
        )
    if not (np.isfinite(t).all() and np.isfinite(g).all() and np.isfinite(a).all()):
        raise InputError("IMU batch has non-finite values")
    return t, g, a


@dataclass(frozen=True, eq=False)
class CcdDetection:
    t_s: float
    anchor_id: int
    readings_m: np.ndarray  # (U,), NaN = no reading on that unit
    sigma_m: float = 1e-6

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _time(self.t_s))
        r = np.asarray(self.readings_m, dtype=float)
        if r.ndim != 1 or r.size < 1:
            raise InputError(f"readings_m must be a 1-D array, got shape {r.shape}")
        if np.any(np.isinf(r)):
            raise InputError("readings_m has infinite values (NaN marks a missing reading)")
        if not (np.isfinite(self.sigma_m) and self.sigma_m > 0):
            raise InputError(f"sigma_m must be positive and finite, got {self.sigma_m!r}")
        object.__setattr__(self, "readings_m", r)
        object.__setattr__(self, "anchor_id", int(self.anchor_id))

    @property
    def valid(self) -> np.ndarray:
        """Which units read the anchor."""
        return np.isfinite(self.readings_m)


@dataclass(frozen=True, eq=False)
class PsdObservation:
    t_s: float
    emitter_ids: np.ndarray  # (K,) int
    impacts_m: np.ndarray  # (K, 2)
    covariances_m2: np.ndarray  # (K, 2, 2)

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _time(self.t_s))
        ids = np.asarray(self.emitter_ids, dtype=np.int64).reshape(-1)
        m = np.asarray(self.impacts_m, dtype=float).reshape(-1, 2)
        c = np.asarray(self.covariances_m2, dtype=float)
        if c.shape != (len(ids), 2, 2) or m.shape != (len(ids), 2):
            raise InputError(
                f"PSD observation needs ids (K,), impacts (K, 2), covariances "
                f"(K, 2, 2); got {ids.shape}, {m.shape}, {c.shape}"
            )
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(c))):
            raise InputError(f"PSD observation at t={self.t_s} has non-finite values")
        if len(ids) and np.any(np.linalg.eigvalsh(0.5 * (c + c.transpose(0, 2, 1))) <= 0):
            raise InputError("PSD impact covariances must be positive definite")
        object.__setattr__(self, "emitter_ids", ids)
        object.__setattr__(self, "impacts_m", m)
        object.__setattr__(self, "covariances_m2", c)


@dataclass(frozen=True, eq=False)
class LighthouseSweep:
    """One base station's rotation: reading ``k`` is photodiode ``sensors[k]`` crossed by
    sweep ``sweeps[k]`` (0: the plane tilted -30 deg, 1: +30 deg) at ``angles_rad[k]``,
    each with 1-sigma ``sigma_rad``."""

    t_s: float
    base_station: int
    sensors: np.ndarray  # (K,) int, the deck's photodiodes (lumenpose.sensors.lighthouse)
    sweeps: np.ndarray  # (K,) int, 0 or 1
    angles_rad: np.ndarray  # (K,)
    sigma_rad: float = 5e-4

    def __post_init__(self) -> None:
        _set(self, "t_s", _time(self.t_s))
        s = np.asarray(self.sensors, dtype=np.int64).reshape(-1)
        w = np.asarray(self.sweeps, dtype=np.int64).reshape(-1)
        a = np.asarray(self.angles_rad, dtype=float).reshape(-1)
        if not (len(s) == len(w) == len(a)):
            raise InputError(f"sweep needs K sensors, sweeps and angles; got {s.shape}, "
                             f"{w.shape}, {a.shape}")  # fmt: skip
        if not np.isfinite(a).all() or np.any(np.abs(a) > math.pi):
            raise InputError(f"sweep angles at t={self.t_s} must be finite, within pi")
        if np.any((w != 0) & (w != 1)) or np.any(s < 0):
            raise InputError("sweep numbers must be 0 or 1, sensors non-negative")
        if not (math.isfinite(self.sigma_rad) and self.sigma_rad > 0):
            raise InputError(f"sigma_rad must be positive and finite, got {self.sigma_rad!r}")
        _set(self, "base_station", int(self.base_station))
        _set(self, "sensors", s)
        _set(self, "sweeps", w)
        _set(self, "angles_rad", a)


Record = ImuSample | CcdDetection | PsdObservation | LighthouseSweep


def time_order(record) -> tuple[float, int]:
    """The one order of records: by time, and at equal times an IMU sample (0) before an
    optical record (1) - the sample belongs to the interval that ends at that time."""
    return (record.t_s, 0 if type(record) is ImuSample else 1)
