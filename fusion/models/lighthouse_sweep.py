"""Lighthouse sweep model: one photodiode crossed by one base station's light plane.

    alpha = sweep_angle(R_st^T (t + R d - o), sweep)          (lumenpose.sensors.lighthouse, Eq. 1)

``(R, t)`` the body pose, ``d`` the photodiode in the body frame (the deck's position
``DECK_SENSORS_M`` through the mounting ``body_T_sensor``), ``(R_st, o)`` the station. With
``g = d alpha / d s`` and ``q = R^T R_st g`` (the gradient in the body frame), the row in the
body pose's tangent ``[omega, v]`` is

    H = [(d x q)^T, q^T]

(full attitude: the four photodiodes' lever arms make the yaw, roll and pitch observable
from one station).

The graphs take a reading as the plane it is: the photodiode's world point ``t + R d`` lies
on the light plane through ``o`` of normal ``n = R_st n_s(alpha)``
(:func:`~lumenpose.sensors.lighthouse.light_plane_normal`). GTSAM's built-in
``GPSFactorArm`` has the residual ``e = t + R d - o`` with the exact pose Jacobian; a
rank-one square-root information ``|g| n^T / sigma`` (``g = d alpha / d s`` at the initial
value, normal to the plane) keeps only the distance to the plane, in units of the
reading's sigma:

    r = |g| n . (t + R d - o) / sigma  =  (alpha(t, R) - alpha_measured) / sigma + O(delta^2)

The plane is exact; only the weight ``|g|`` (``~ 1 / range``) is frozen at the initial value,
a relative 1e-3 for 1 mm of motion at 1 m. A Python ``CustomFactor`` on the angle costs
~50x more per evaluation (the start-up graphs spent seconds in it).

**Station refinement** (``station_sigma_m`` / ``station_sigma_rad`` > 0): each station is a
``Pose3`` variable ``S(bs)`` with that prior about ``system-config.yaml``, and a record's
readings are one Python ``CustomFactor`` on ``(X, S)`` (no built-in factor takes the plane's
point from a second pose). With ``S`` perturbed as ``(R_st Exp(dth), o + R_st do)``,
``s`` moves by ``[s]x dth - do``, so the row in the station's tangent is

    H_S = [(g x s)^T, -g^T]                        (g = d alpha / d s, station frame)

The IMU's gravity and metric scale then decide what a station's pose error would otherwise
hide: the sweeps alone are consistent with a whole family of distorted frames.

**Sweep calibration** (``sweep_sigma_rad`` > 0, with the stations): per station a
``Vector4`` ``C(bs) = [psi_0, tau_0, psi_1, tau_1]``, each sweep's phase and tilt
correction (prior ``N(0, sweep_sigma_rad^2)``): the reading is predicted as

    alpha = atan2(s_y, s_x) + asin(s_z tan(t_w + tau_w) / r) + psi_w

(the residual of the factory calibration ``correctedAngle`` removed), so its rows in ``C``
are ``1`` (phase) and ``d alpha / d t`` (tilt, ``sweep_angle_tilt_derivative``). A phase
common to both sweeps is a rotation of the station about its z axis: the station's prior
and the IMU, not the sweeps, tell them apart.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from lumenpose.sensors.frames import cross
from lumenpose.sensors.lighthouse import (
    SWEEP_TILTS_RAD,
    BaseStation,
    light_plane_normal,
    sweep_angle_tilt_derivative,
)
from lumenpose.sensors.records import LighthouseSweep

from ..errors import UnknownAnchorError
from .base import EkfRows, MeasurementModel, Snapshot
from .chain import robust_noise
from .registry import register


def wrap(a):
    """An angle difference into ``(-pi, pi]``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


#: the graphs' symbol of a station's Pose3 (``station_key``)
STATION_SYMBOL = "s"


def station_key(bs: int) -> int:
    """The graphs' key of base station ``bs``'s ``Pose3``."""
    import gtsam

    return gtsam.symbol(STATION_SYMBOL, bs)


#: the graphs' symbol of a station's sweep calibration (``calibration_key``)
CALIBRATION_SYMBOL = "c"


def calibration_key(bs: int) -> int:
    """The graphs' key of base station ``bs``'s ``Vector4`` sweep calibration."""
    import gtsam

    return gtsam.symbol(CALIBRATION_SYMBOL, bs)


def predict_sweeps(station, d_body, sweeps, R, t) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha (K,), H (K, 6))`` of readings at photodiodes ``d_body`` (K, 3) crossed by
    ``sweeps`` (K,), at body pose ``(R, t)`` (module docstring; ``q`` as rows)."""
    return _sweep_rows(station, d_body, sweeps, R, t)[2:]


_TILTS_RAD = np.array(SWEEP_TILTS_RAD)


def _sweep_rows(station, d_body, sweeps, R, t, tilt_offset_rad=0.0):
    """``(s, g, alpha, H)``: the photodiodes in the station frame, ``d alpha / d s`` (rows),
    the angles and their rows in the body pose (each plane's tilt moved by
    ``tilt_offset_rad``)."""
    tilt = _TILTS_RAD[sweeps] + tilt_offset_rad
    return _rows(station.R, station.origin_m, d_body, tilt, R, np.asarray(t, float))


@njit(cache=True, error_model="numpy")
def _rows(R_st, o_st, d_body, tilt_rad, R, t):
    """:func:`_sweep_rows`, compiled: Eq. (1) and its Jacobian
    (:func:`~lumenpose.sensors.lighthouse.sweep_angle`, :func:`sweep_angle_jacobian`, which
    the tests hold it to) for each photodiode; NaN where the plane misses (``|u| > 1``).
    ~5 us a record against ~200 for numpy's calls on (K, 3) arrays: a fifth of the EKF's
    time on a Lighthouse log."""
    n = d_body.shape[0]
    S, G = np.empty((n, 3)), np.empty((n, 3))
    alpha, H = np.empty(n), np.empty((n, 6))
    M = R.T @ R_st  # q = R^T R_st g: the gradient in the body frame
    for i in range(n):
        d = d_body[i]
        s = R_st.T @ (t + R @ d - o_st)
        x, y, z = s[0], s[1], s[2]
        k = math.tan(tilt_rad[i])
        r2 = x * x + y * y
        r = math.sqrt(r2)
        u = z * k / r
        alpha[i] = math.atan2(y, x) + (math.asin(u) if abs(u) <= 1.0 else math.nan)
        c = 1.0 / math.sqrt(max(1.0 - u * u, 1e-12))
        g = np.array([-y / r2 - u * x * c / r2, x / r2 - u * y * c / r2, k * c / r])
        q = M @ g
        S[i], G[i] = s, g
        H[i, 0] = d[1] * q[2] - d[2] * q[1]  # d x q
        H[i, 1] = d[2] * q[0] - d[0] * q[2]
        H[i, 2] = d[0] * q[1] - d[1] * q[0]
        H[i, 3:6] = q
    return S, G, alpha, H


@register
class LighthouseSweepModel(MeasurementModel):
    """Everything the estimators need of a :class:`LighthouseSweep`: one row (and one
    factor) per photodiode crossing."""

    record_type = LighthouseSweep
    kind = "lighthouse"
    dof = 1
    starts = True
    anchor_block = False  # the stations: a block of their own (fusion.blocks.Stations)

    def __init__(self, config):
        super().__init__(config)
        self.system = config.lighthouse
        # the photodiodes in the body frame: the deck through its mounting
        self.d_body = self.t_bs + self.system.sensors_m @ self.R_bs.T
        sig = (config.station_sigma_rad,) * 3 + (config.station_sigma_m,) * 3
        self.refine = config.refines_stations
        self.station_sigmas = np.maximum(sig, config.anchor_sigma_floor_m)
        self.sweep_sigma_rad = config.sweep_sigma_rad  # > 0: the sweep calibration refined

    # -- a station as the graphs' anchor variable: a Pose3 -------------------------------
    def anchor_symbol(self, bs: int) -> int:
        return station_key(bs)

    def anchor_value(self, bs: int):
        import gtsam

        st = self.system.stations[bs]
        return gtsam.Pose3(gtsam.Rot3(st.R), st.origin_m)

    def anchor_prior(self, key: int, bs: int):
        """``PriorFactorPose3`` at ``system-config.yaml``'s pose, ``[rad]*3 + [m]*3``."""
        import gtsam

        noise = gtsam.noiseModel.Diagonal.Sigmas(self.station_sigmas)
        return gtsam.PriorFactorPose3(key, self.anchor_value(bs), noise)

    def anchor_extras(self, bs: int) -> list:
        """The station's sweep calibration ``C(bs)`` (module docstring), when refined."""
        if self.sweep_sigma_rad <= 0:
            return []
        import gtsam

        k = calibration_key(bs)
        noise = gtsam.noiseModel.Isotropic.Sigma(4, self.sweep_sigma_rad)
        return [(k, np.zeros(4), gtsam.PriorFactorVector(k, np.zeros(4), noise))]

    @classmethod
    def of(cls, config) -> LighthouseSweepModel | None:
        return None if getattr(config, "lighthouse", None) is None else cls(config)

    def snapshots(self, sweeps: list[LighthouseSweep], ctx) -> list[Snapshot]:
        """The Gauss-Newton snapshot of the window's sweeps (:func:`snapshot_pose`), as
        the sensor (deck) pose."""
        R_b, t_b, cost, n, cov_b = snapshot_pose(self, sweeps, ctx.up)
        Ad_inv = self.body_P_sensor.inverse().AdjointMap()  # body tangent -> sensor tangent
        R_s, t_s = R_b @ self.R_bs, t_b + R_b @ self.t_bs
        return [Snapshot(R_s, t_s, cost, n, Ad_inv @ cov_b @ Ad_inv.T)]

    def check(self, rec: LighthouseSweep) -> None:
        if rec.base_station not in self.system.stations:
            raise UnknownAnchorError(f"base station {rec.base_station} is not in the system")
        if len(rec.sensors) and rec.sensors.max() >= len(self.d_body):
            raise UnknownAnchorError(f"photodiode {rec.sensors.max()} is not on the deck")

    def anchor_ids(self, rec: LighthouseSweep) -> list[int]:
        return [rec.base_station]

    def readings(self, rec: LighthouseSweep) -> int:
        return len(rec.angles_rad)

    def _predict_all(self, rec: LighthouseSweep, R, t, station=None):
        st = self.system.stations[rec.base_station] if station is None else station
        return predict_sweeps(st, self.d_body[rec.sensors], rec.sweeps, R, t)

    def station_rows(self, rec: LighthouseSweep, R, t, station: BaseStation) -> np.ndarray:
        """``H_S`` (K, 6): the readings' rows in the station's tangent ``[dtheta, do]``
        (module docstring), at body pose ``(R, t)``; zero where the plane misses."""
        s, g, h, _ = _sweep_rows(station, self.d_body[rec.sensors], rec.sweeps, R, t)
        H = np.hstack([cross(g, s), -g])
        return np.where(np.isfinite(h)[:, None] & np.isfinite(H), H, 0.0)

    def ekf_rows(self, rec: LighthouseSweep, R: np.ndarray, t: np.ndarray,
                 station: BaseStation | None = None) -> EkfRows:  # fmt: skip
        """The rows at body pose ``(R, t)``, the station at ``station`` (None: as
        configured; the EKF's estimate when it refines the stations)."""
        n = len(rec.angles_rad)

        def repredict(R, t):
            h, H = self._predict_all(rec, R, t, station)
            return rec.angles_rad - wrap(rec.angles_rad - h), H  # z - h wrapped

        h, H = repredict(R, t)
        usable = np.isfinite(h) & np.isfinite(H).all(axis=1)
        h = np.where(usable, h, rec.angles_rad)
        H = np.where(usable[:, None], H, 0.0)
        keys = [(self.kind, rec.base_station)] * n  # the station is the anchor
        Rm = np.eye(n) * rec.sigma_rad**2
        return EkfRows(rec.angles_rad, h, H, Rm, usable, keys, 1, np.arange(n), n, repredict)

    def factors(self, rec: LighthouseSweep, pose_key: int, anchor_key, accepted=None,
                noise_scale=1.0, at=None) -> list:  # fmt: skip
        """A plane factor per reading (``accepted``: which; None: all), the stated sigma
        times ``sqrt(noise_scale)``; ``at``: the body pose ``(R, t)`` it is built at (the
        graph's initial value). The plane factor of the module docstring; with the stations
        refined (and an ``anchor_key``), :meth:`_refining_factors`."""
        import gtsam

        if self.refine and anchor_key is not None:
            return self._refining_factors(rec, pose_key, anchor_key(rec.base_station),
                                          accepted, noise_scale)  # fmt: skip
        st = self.system.stations[rec.base_station]
        R, t = at
        d = self.d_body[rec.sensors]
        g = _sweep_rows(st, d, rec.sweeps, R, t)[1]
        n = light_plane_normal(rec.angles_rad, rec.sweeps) @ st.R.T  # world frame
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        # |d alpha / d distance| at the guess: alpha's gradient is normal to its level set
        gain = np.linalg.norm(g, axis=1) / (rec.sigma_rad * math.sqrt(noise_scale))
        use = np.ones(len(rec.angles_rad), bool) if accepted is None else accepted
        use = use & np.isfinite(gain)
        out = []
        for i in np.flatnonzero(use):
            sqrt_info = np.zeros((3, 3))
            sqrt_info[0] = gain[i] * n[i]
            noise = gtsam.noiseModel.Gaussian.SqrtInformation(sqrt_info, False)
            noise = robust_noise(noise, self.robust_k)
            out.append(gtsam.GPSFactorArm(pose_key, st.origin_m, d[i], noise))
        return out

    def _refining_factors(self, rec, pose_key, station_key, accepted, noise_scale) -> list:
        """One ``CustomFactor`` of the record's readings on ``(X, S)`` (module docstring),
        the Cauchy kernel on the record's whitened residual."""
        import gtsam

        use = np.ones(len(rec.angles_rad), bool) if accepted is None else accepted
        if not use.any():
            return []
        d, sw, z = self.d_body[rec.sensors[use]], rec.sweeps[use], rec.angles_rad[use]
        noise = robust_noise(
            gtsam.noiseModel.Isotropic.Sigma(len(z), rec.sigma_rad * math.sqrt(noise_scale)),
            self.robust_k,
        )

        keys = [pose_key, station_key]
        if self.sweep_sigma_rad > 0:
            keys.append(calibration_key(rec.base_station))
        rows = np.arange(len(z))

        def error(this, values, H):
            keys = this.keys()
            pose, sp = values.atPose3(keys[0]), values.atPose3(keys[1])
            st = BaseStation(sp.translation(), sp.rotation().matrix())
            c = values.atVector(keys[2]) if len(keys) == 3 else np.zeros(4)
            psi, tau = c[2 * sw], c[2 * sw + 1]  # each reading's sweep's phase and tilt
            R, t = pose.rotation().matrix(), pose.translation()
            s, g, h, H_pose = _sweep_rows(st, d, sw, R, t, tau)
            r = wrap(h + psi - z)
            missed = ~np.isfinite(r)  # the plane misses the point: no information
            if missed.any():
                r[missed], g[missed], H_pose[missed] = 0.0, 0.0, 0.0
            if H is not None:
                H[0] = H_pose
                H[1] = np.hstack([cross(g, s), -g])
                if len(keys) == 3:
                    Hc = np.zeros((len(z), 4))
                    Hc[rows, 2 * sw] = 1.0
                    Hc[rows, 2 * sw + 1] = sweep_angle_tilt_derivative(s, sw, tau)
                    Hc[missed] = 0.0
                    H[2] = Hc
            return r

        return [gtsam.CustomFactor(noise, keys, error)]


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
    up = np.array([0.0, 0.0, 1.0]) if up_body is None else up_body / np.linalg.norm(up_body)
    # the rotation taking the body's up to the world's z, then yaw about z
    axis = np.cross(up, [0.0, 0.0, 1.0])
    ang = math.atan2(np.linalg.norm(axis), up[2])
    R_level = so3_exp(axis / max(np.linalg.norm(axis), 1e-12) * ang)
    groups = []  # per station: (station, photodiodes (K, 3), sweeps, angles, 1 / sigma)
    for bs in sorted({r.base_station for r in sweeps}):
        mine = [r for r in sweeps if r.base_station == bs]
        groups.append((
            model.system.stations[bs],
            np.concatenate([model.d_body[r.sensors] for r in mine]),
            np.concatenate([r.sweeps for r in mine]),
            np.concatenate([r.angles_rad for r in mine]),
            np.concatenate([np.full(len(r.angles_rad), 1.0 / r.sigma_rad) for r in mine]),
        ))  # fmt: skip
    z = np.concatenate([g[3] for g in groups])
    w = np.concatenate([g[4] for g in groups])

    def whitened(R, t):  # (y, J, J^T J), or None where the fit is not determined
        h, H = zip(*(predict_sweeps(st, d, sw, R, t) for st, d, sw, _, _ in groups), strict=True)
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
