"""Lighthouse sweep model: one photodiode crossed by one base station's light plane.

    alpha = sweep_angle(R_st^T (t + R d - o), sweep)          (lumenpose.sensors.lighthouse, Eq. 1)

``(R, t)`` the body pose, ``d`` the photodiode in the body frame (the deck's position
``DECK_SENSORS_M`` through the mounting ``body_T_sensor``), ``(R_st, o)`` the station. With
``g = d alpha / d s`` and ``q = R^T R_st g`` (the gradient in the body frame), the row in the
body pose's tangent ``[omega, v]`` is

    H = [(d x q)^T, q^T]

(full attitude: the four photodiodes' lever arms make the yaw, roll and pitch observable
from one station). The graphs take each reading as a Python ``CustomFactor`` on the pose:
GTSAM has no built-in factor with this angle.
"""

from __future__ import annotations

import math

import numpy as np

from lumenpose.sensors.frames import cross
from lumenpose.sensors.lighthouse import sweep_angle, sweep_angle_jacobian
from lumenpose.sensors.records import LighthouseSweep

from ..errors import UnknownAnchorError
from .base import EkfRows, MeasurementModel
from .chain import robust_noise


def wrap(a):
    """An angle difference into ``(-pi, pi]``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def predict_sweeps(station, d_body, sweeps, R, t) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha (K,), H (K, 6))`` of readings at photodiodes ``d_body`` (K, 3) crossed by
    ``sweeps`` (K,), at body pose ``(R, t)`` (module docstring; ``q`` as rows)."""
    s = station.in_station(t + d_body @ R.T)
    q = sweep_angle_jacobian(s, sweeps) @ station.R.T @ R  # rows (R^T R_st g)^T
    return sweep_angle(s, sweeps), np.hstack([cross(d_body, q), q])


class LighthouseSweepModel(MeasurementModel):
    """Everything the estimators need of a :class:`LighthouseSweep`: one row (and one
    factor) per photodiode crossing."""

    record_type = LighthouseSweep
    kind = "lighthouse"
    dof = 1

    def __init__(self, config):
        super().__init__(config)
        self.system = config.lighthouse
        # the photodiodes in the body frame: the deck through its mounting
        self.d_body = self.t_bs + self.system.sensors_m @ self.R_bs.T

    @classmethod
    def of(cls, config) -> LighthouseSweepModel | None:
        return None if getattr(config, "lighthouse", None) is None else cls(config)

    def check(self, rec: LighthouseSweep) -> None:
        if rec.base_station not in self.system.stations:
            raise UnknownAnchorError(f"base station {rec.base_station} is not in the system")
        if len(rec.sensors) and rec.sensors.max() >= len(self.d_body):
            raise UnknownAnchorError(f"photodiode {rec.sensors.max()} is not on the deck")

    def anchor_ids(self, rec: LighthouseSweep) -> list[int]:
        return [rec.base_station]

    def readings(self, rec: LighthouseSweep) -> int:
        return len(rec.angles_rad)

    def _predict_all(self, rec: LighthouseSweep, R, t) -> tuple[np.ndarray, np.ndarray]:
        st = self.system.stations[rec.base_station]
        return predict_sweeps(st, self.d_body[rec.sensors], rec.sweeps, R, t)

    def ekf_rows(self, rec: LighthouseSweep, R: np.ndarray, t: np.ndarray) -> EkfRows:
        n = len(rec.angles_rad)

        def repredict(R, t):
            h, H = self._predict_all(rec, R, t)
            return rec.angles_rad - wrap(rec.angles_rad - h), H  # z - h wrapped

        h, H = repredict(R, t)
        usable = np.isfinite(h) & np.isfinite(H).all(axis=1)
        h = np.where(usable, h, rec.angles_rad)
        H = np.where(usable[:, None], H, 0.0)
        keys = [(self.kind, rec.base_station)] * n  # the station is the anchor
        Rm = np.eye(n) * rec.sigma_rad**2
        return EkfRows(rec.angles_rad, h, H, Rm, usable, keys, 1, np.arange(n), n, repredict)

    def factors(self, rec: LighthouseSweep, pose_key: int, anchor_key, accepted=None,
                noise_scale=1.0) -> list:  # fmt: skip
        """A ``CustomFactor`` per reading (``accepted``: which; None: all), the stated
        sigma times ``sqrt(noise_scale)``."""
        import gtsam

        st = self.system.stations[rec.base_station]
        noise = robust_noise(
            gtsam.noiseModel.Isotropic.Sigma(1, rec.sigma_rad * math.sqrt(noise_scale)),
            self.robust_k,
        )
        out = []
        use = np.ones(len(rec.angles_rad), bool) if accepted is None else accepted
        for sensor, sweep, z, ok in zip(rec.sensors, rec.sweeps, rec.angles_rad, use, strict=True):
            if not ok:
                continue
            d, sw, z = self.d_body[sensor][None], np.array([sweep]), float(z)

            def error(this, values, H, d=d, sw=sw, z=z):
                pose = values.atPose3(this.keys()[0])
                h, row = predict_sweeps(st, d, sw, pose.rotation().matrix(), pose.translation())
                if H is not None:
                    H[0] = row
                return wrap(h - z)

            out.append(gtsam.CustomFactor(noise, [pose_key], error))
        return out


def crossing_beam_position(system, sweeps) -> np.ndarray:
    """The deck's position from the rays of two or more stations (the firmware's crossing
    beam): per station the mean angles of sweeps 0 and 1 give the ray ``phi = (a0 + a1) / 2``,
    ``z / r = sin((a1 - a0) / 2) / tan 30 deg`` (Eq. 1 with ``t = -+30 deg``); the point
    nearest to every ray in least squares. ``DegenerateGeometryError`` with one station."""
    from ..errors import DegenerateGeometryError

    A, b = np.zeros((3, 3)), np.zeros(3)
    stations = 0
    for bs in sorted({r.base_station for r in sweeps}):
        a = [np.concatenate([r.angles_rad[r.sweeps == w] for r in sweeps if r.base_station == bs])
             for w in (0, 1)]  # fmt: skip
        if not (len(a[0]) and len(a[1])):
            continue
        a0, a1 = float(np.mean(a[0])), float(np.mean(a[1]))
        phi = 0.5 * (a0 + a1)
        zr = math.sin(0.5 * (a1 - a0)) / math.tan(math.pi / 6.0)
        st = system.stations[bs]
        u = st.R @ np.array([math.cos(phi), math.sin(phi), zr])
        u /= np.linalg.norm(u)
        M = np.eye(3) - np.outer(u, u)
        A += M
        b += M @ st.origin_m
        stations += 1
    if stations < 2:
        raise DegenerateGeometryError("start-up: a Lighthouse fix needs two base stations")
    return np.linalg.solve(A, b)


def snapshot_pose(model: LighthouseSweepModel, sweeps, up_body=None, iterations: int = 20):
    """``(R, t, cost, n, covariance (6, 6) body tangent)``: the body pose that fits
    ``sweeps`` as a snapshot, by Gauss-Newton from the crossing-beam position and, for the
    attitude, level by ``up_body`` (the world's up in the body frame; None: level) at 8
    yaws; the best converged fit. ``DegenerateGeometryError`` if none is determined."""
    from lumenpose.sensors.frames import so3_exp

    from ..errors import DegenerateGeometryError

    p0 = crossing_beam_position(model.system, sweeps)
    z = np.concatenate([r.angles_rad for r in sweeps])
    w = np.concatenate([np.full(len(r.angles_rad), 1.0 / r.sigma_rad) for r in sweeps])
    up = np.array([0.0, 0.0, 1.0]) if up_body is None else up_body / np.linalg.norm(up_body)
    # the rotation taking the body's up to the world's z, then yaw about z
    axis = np.cross(up, [0.0, 0.0, 1.0])
    ang = math.atan2(np.linalg.norm(axis), up[2])
    R_level = so3_exp(axis / max(np.linalg.norm(axis), 1e-12) * ang)

    def whitened(R, t):  # (y, J, J^T J), or None where the fit is not determined
        h, H = zip(*(model._predict_all(r, R, t) for r in sweeps), strict=True)
        y = wrap(z - np.concatenate(h)) * w
        J = np.vstack(H) * w[:, None]
        if not (np.isfinite(y).all() and np.isfinite(J).all()):
            return None
        JtJ = J.T @ J
        return None if np.linalg.cond(JtJ) > 1e12 else (y, J, JtJ)

    best = None
    for yaw in np.arange(8) * (math.pi / 4.0):
        R, t = so3_exp(np.array([0.0, 0.0, yaw])) @ R_level, p0.copy()
        for _ in range(iterations):
            fit = whitened(R, t)
            if fit is None:
                break
            y, J, JtJ = fit
            d = np.linalg.solve(JtJ, J.T @ y)
            R, t = R @ so3_exp(d[:3]), t + R @ d[3:]
            if np.abs(d).max() < 1e-9:
                break
        fit = whitened(R, t)
        if fit is not None and (best is None or fit[0] @ fit[0] < best[2]):
            best = (R, t, float(fit[0] @ fit[0]), len(z), np.linalg.inv(fit[2]))
    if best is None:
        raise DegenerateGeometryError("start-up: no Lighthouse snapshot fits the window")
    return best
