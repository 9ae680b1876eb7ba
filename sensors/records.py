"""Measurement records: defined once, shared by the simulator, the estimators and the codec.

Every record carries ``t_s``: the time its measurement was taken (float seconds, one
monotonic clock per agent), never the time it was sent. Arrays are numpy, SI units.

- :class:`ImuSample`: gyro (rad/s) and specific force (m/s^2, +g up at rest) in the body
  frame, each the average over the sample interval that *ends* at ``t_s``.
- :class:`CcdDetection`: one anchor seen by the linear-CCD sensor: its four readings (m,
  NaN where a unit did not read it: out of range, dead, or saturated) and their 1-sigma.
- :class:`PsdObservation`: one FDMA integration window of the PSD: the emitters seen, their
  undistorted impact points (m) and 2x2 covariances (m^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise InputError(f"{name} must have shape ({n},), got {a.shape}")
    return a


def _time(t) -> float:
    t = float(t)
    if not np.isfinite(t):
        raise InputError(f"t_s must be finite, got {t!r}")
    return t


@dataclass(frozen=True, eq=False)
class ImuSample:
    t_s: float
    gyro_rad_s: np.ndarray  # (3,) body frame
    accel_m_s2: np.ndarray  # (3,) specific force, body frame

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _time(self.t_s))
        g = _vec(self.gyro_rad_s, 3, "gyro_rad_s")
        a = _vec(self.accel_m_s2, 3, "accel_m_s2")
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            raise InputError(f"IMU sample at t={self.t_s} has non-finite values")
        object.__setattr__(self, "gyro_rad_s", g)
        object.__setattr__(self, "accel_m_s2", a)

    @classmethod
    def of_values(cls, v) -> ImuSample:
        """From the wire's floats ``(t_s, gyro (3), accel (3))``, checked."""
        if len(v) != 7:
            raise InputError(f"IMU sample as values needs 7 floats (t, gyro, accel), got {len(v)}")
        return cls(v[0], np.array(v[1:4], dtype=float), np.array(v[4:7], dtype=float))

    @classmethod
    def trusted(cls, t_s: float, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> ImuSample:
        """Without the checks, for a decoder that has already made them (finite float64
        arrays of shape (3,), finite float time): 5x cheaper on the node's hot path."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "t_s", t_s)
        object.__setattr__(obj, "gyro_rad_s", gyro_rad_s)
        object.__setattr__(obj, "accel_m_s2", accel_m_s2)
        return obj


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


Record = ImuSample | CcdDetection | PsdObservation
