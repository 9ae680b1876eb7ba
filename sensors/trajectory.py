"""Ground-truth trajectories with exact derivatives (simulation side).

A trajectory gives, at time ``t`` (s): ``world_R_body``, position ``p`` (m), velocity and
acceleration in the world frame, and the body angular rate ``omega_body`` (rad/s) - exactly,
from closed-form derivatives, so that synthesized IMU data are exact.

Attitude is parametrised by Z-Y-X Euler angles ``R = Rz(yaw) Ry(pitch) Rx(roll)``
(standard right-handed rotations, not the CCD paper's convention), whose body rate is::

    omega_body = [roll' - yaw' sin(pitch),
                  pitch' cos(roll) + yaw' cos(pitch) sin(roll),
                  -pitch' sin(roll) + yaw' cos(pitch) cos(roll)]

Two kinds: :class:`SplineTrajectory` (C2 cubic splines through waypoints, e.g. a flight
through the CCD paper's P1-P10) and :class:`AnalyticTrajectory` (sums of sinusoids:
hover with jitter, figure-eight walk, aggressive flight).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .frames import rot_x, rot_y, rot_z


@dataclass(frozen=True)
class TrajectoryState:
    t_s: float
    R: np.ndarray  # world_R_body
    p_m: np.ndarray
    v_m_s: np.ndarray  # world frame
    a_m_s2: np.ndarray  # world frame (kinematic, gravity not included)
    omega_body_rad_s: np.ndarray


def euler_zyx_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_rates_to_body(rpy, rpy_dot) -> np.ndarray:
    r, p, _ = rpy
    rd, pd, yd = rpy_dot
    return np.array(
        [
            rd - yd * np.sin(p),
            pd * np.cos(r) + yd * np.cos(p) * np.sin(r),
            -pd * np.sin(r) + yd * np.cos(p) * np.cos(r),
        ]
    )


class Trajectory:
    """Base class: subclasses provide ``_eval(t) -> (p, v, a, rpy, rpy_dot)``."""

    duration_s: float

    def _eval(self, t: float):  # pragma: no cover - abstract
        raise NotImplementedError

    def state(self, t_s: float) -> TrajectoryState:
        p, v, a, rpy, rpyd = self._eval(float(t_s))
        return TrajectoryState(
            float(t_s),
            euler_zyx_to_matrix(*rpy),
            np.asarray(p, float),
            np.asarray(v, float),
            np.asarray(a, float),
            euler_rates_to_body(rpy, rpyd),
        )

    def pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = self.state(t_s)
        return s.R, s.p_m


@dataclass(frozen=True)
class Sinusoid:
    """``amplitude * sin(omega t + phase)`` (+ ``rate * t`` + ``offset`` via the owner)."""

    amplitude: float
    omega_rad_s: float
    phase_rad: float = 0.0


@dataclass
class AnalyticTrajectory(Trajectory):
    """Each of the 6 channels (x, y, z, roll, pitch, yaw) = offset + rate t + sum of sinusoids.

    ``ramp_s`` > 0 multiplies the time-varying part by a C2 smoothstep over the first
    ``ramp_s`` seconds, so the agent starts at rest (what a snapshot start-up needs).
    """

    offsets: tuple[float, ...]
    terms: dict[int, list[Sinusoid]] = field(default_factory=dict)
    rates: tuple[float, ...] = (0.0,) * 6
    duration_s: float = 60.0
    ramp_s: float = 0.0

    def _ramp(self, t: float) -> tuple[float, float, float]:
        if self.ramp_s <= 0 or t >= self.ramp_s:
            return 1.0, 0.0, 0.0
        if t <= 0:
            return 0.0, 0.0, 0.0
        T = self.ramp_s
        x = t / T  # quintic smoothstep: 10x^3 - 15x^4 + 6x^5 (C2)
        s = x**3 * (10 - 15 * x + 6 * x * x)
        ds = 30 * x**2 * (1 - x) ** 2 / T
        dds = 60 * x * (1 - x) * (1 - 2 * x) / T**2
        return s, ds, dds

    def _channel(self, k: int, t: float) -> tuple[float, float, float]:
        f, df, ddf = self.rates[k] * t, self.rates[k], 0.0
        for s in self.terms.get(k, []):
            arg = s.omega_rad_s * t + s.phase_rad
            f += s.amplitude * (np.sin(arg) - np.sin(s.phase_rad))
            df += s.amplitude * s.omega_rad_s * np.cos(arg)
            ddf -= s.amplitude * s.omega_rad_s**2 * np.sin(arg)
        g, dg, ddg = self._ramp(t)
        # offset + g f  (product rule); f(0) = 0 so the start is the offset
        return (self.offsets[k] + g * f, dg * f + g * df, ddg * f + 2 * dg * df + g * ddf)

    def _eval(self, t: float):
        ch = [self._channel(k, t) for k in range(6)]
        val, d1, d2 = (np.array([c[i] for c in ch]) for i in range(3))
        return val[:3], d1[:3], d2[:3], val[3:], d1[3:]


class SplineTrajectory(Trajectory):
    """C2 cubic splines through waypoints ``(t_s, p (3,), rpy (3,))``; zero end velocities."""

    def __init__(self, times_s, positions_m, rpy_rad):
        t = np.asarray(times_s, dtype=float)
        P = np.asarray(positions_m, dtype=float)
        A = np.unwrap(np.asarray(rpy_rad, dtype=float), axis=0)
        if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
            raise InputError("waypoint times must be strictly increasing, >= 2 of them")
        if P.shape != (len(t), 3) or A.shape != (len(t), 3):
            raise InputError("positions and rpy must have shape (N, 3)")
        from scipy.interpolate import CubicSpline  # (~0.35 s of import: only for waypoints)

        bc = ((1, np.zeros(3)), (1, np.zeros(3)))
        self._p = CubicSpline(t, P, bc_type=bc)
        self._a = CubicSpline(t, A, bc_type=bc)
        self.t0, self.duration_s = float(t[0]), float(t[-1] - t[0])

    def _eval(self, t: float):
        t = float(np.clip(t, self.t0, self.t0 + self.duration_s))
        return (self._p(t), self._p(t, 1), self._p(t, 2), self._a(t), self._a(t, 1))


# -- presets ---------------------------------------------------------------------------------
def hover(
    center_m,
    duration_s: float = 60.0,
    jitter_m: float = 0.02,
    jitter_rad: float = np.deg2rad(1.0),
    yaw_rad: float = 0.0,
) -> AnalyticTrajectory:
    """Hover with small incommensurate jitter in position and attitude."""
    c = np.asarray(center_m, dtype=float)
    terms = {
        k: [Sinusoid(jitter_m, w, ph), Sinusoid(0.5 * jitter_m, 2.3 * w, 1.1 * ph)]
        for k, (w, ph) in enumerate([(0.9, 0.3), (1.3, 1.7), (0.7, 2.9)])
    }
    for k, (w, ph) in zip((3, 4, 5), [(1.1, 0.5), (1.7, 2.2), (0.4, 1.0)], strict=True):
        terms[k] = [Sinusoid(jitter_rad, w, ph)]
    return AnalyticTrajectory((*c, 0.0, 0.0, yaw_rad), terms, duration_s=duration_s)


def figure_eight(
    center_m,
    speed_m_s: float,
    size_m=(1.0, 0.6),
    duration_s: float = 60.0,
    yaw_amplitude_rad: float = 0.5,
    yaw_omega_rad_s: float | None = None,
    tilt_rad: float = np.deg2rad(3.0),
    dz_m: float = 0.05,
    ramp_s: float = 3.0,
) -> AnalyticTrajectory:
    """Figure-eight ``x = A sin(w t)``, ``y = B sin(2 w t)``; ``w`` set for ``speed_m_s`` RMS."""
    A, B = size_m
    w = speed_m_s / np.sqrt(0.5 * (A**2 + 4 * B**2))  # RMS speed of the curve
    wy = yaw_omega_rad_s if yaw_omega_rad_s is not None else w
    c = np.asarray(center_m, dtype=float)
    terms = {
        0: [Sinusoid(A, w)],
        1: [Sinusoid(B, 2 * w)],
        2: [Sinusoid(dz_m, 3 * w, 0.4)],
        3: [Sinusoid(tilt_rad, 2 * w, 1.0)],
        4: [Sinusoid(tilt_rad, w, 0.3)],
        5: [Sinusoid(yaw_amplitude_rad, wy, 0.0)],
    }
    return AnalyticTrajectory((*c, 0.0, 0.0, 0.0), terms, duration_s=duration_s, ramp_s=ramp_s)


def aggressive_flight(
    center_m,
    size_m=(1.5, 1.0),
    duration_s: float = 60.0,
    speed_m_s: float = 2.0,
    yaw_rate_deg_s: float = 200.0,
    tilt_deg: float = 15.0,
) -> AnalyticTrajectory:
    """Drone figure-eight at ~``speed_m_s`` with yaw swings peaking at ``yaw_rate_deg_s``."""
    wy = 3.5
    return figure_eight(
        center_m,
        speed_m_s,
        size_m,
        duration_s,
        yaw_amplitude_rad=np.deg2rad(yaw_rate_deg_s) / wy,
        yaw_omega_rad_s=wy,
        tilt_rad=np.deg2rad(tilt_deg),
        dz_m=0.2,
        ramp_s=3.0,
    )


def handheld_shake(
    center_m,
    duration_s: float = 60.0,
    amplitude_m: float = 0.004,
    amplitude_rad: float = np.deg2rad(2.0),
    ramp_s: float = 1.0,
) -> AnalyticTrajectory:
    """A hand holding the sensor: a slow 0.3 m sway with 2-6 Hz tremor of ``amplitude_m``
    and ``amplitude_rad`` on every axis (by default up to ~2 rad/s and ~0.8 g)."""
    c = np.asarray(center_m, dtype=float)
    two_pi = 2 * np.pi
    terms = {
        k: [
            Sinusoid(0.15, 0.6 + 0.2 * k, 0.7 * k),
            Sinusoid(amplitude_m, two_pi * (2.3 + 1.1 * k), 0.4 + k),
            Sinusoid(0.5 * amplitude_m, two_pi * (5.7 - 0.6 * k), 1.3 * k),
        ]
        for k in range(3)
    }
    for k in range(3, 6):
        terms[k] = [
            Sinusoid(0.1, 0.5 + 0.1 * k, 0.9 * k),
            Sinusoid(amplitude_rad, two_pi * (1.9 + 0.8 * (k - 3)), 0.2 * k),
            Sinusoid(0.4 * amplitude_rad, two_pi * (4.9 + 0.5 * (k - 3)), 1.1 * k),
        ]
    return AnalyticTrajectory((*c, 0.0, 0.0, 0.0), terms, duration_s=duration_s, ramp_s=ramp_s)
