"""The linear-CCD position-orientation sensor (POS) of seed 000 (Wang, Xing, Tu 2020).

An ODIU (one-dimensional imaging unit) is a linear CCD in the sensor's xy-plane behind a
cylindrical lens whose axis runs parallel to the plane at height f. The lens images an LED
as a line parallel to its axis; where that line crosses the CCD is the **reading**. The
reading and the lens axis span a plane that contains the LED (seed 000 Sec. 2.1).

Forward model, unit 1 of the paper's Table 1 (CCD on +x, lens axis through (75, ., 50)
along y, f = 50 mm) for a point p in the sensor frame::

    u1 = 75 - 50 (p_x - 75) / (p_z - 50)                      (docs/design.md; Table 3)

which is the first image coordinate of a 1-D pinhole centred on the lens axis, image
inverted. Units 2-4 alike on +y, -x, -y. In general, with lens-axis point ``a`` and
direction ``d``, CCD line through ``c`` along the unit ``e``, the plane normal is
``n = d x (p - a)`` and the reading is ``s = c.e + n.(a - c) / (n.e)``; with the optical
axis ``o = e x d`` this equals the 1-D pinhole ``s = a.e - f ((p - a).e) / ((p - a).o)``,
which is what the code evaluates.

**Reading convention.** A reading is the signed coordinate of the image line's crossing
along the sensor axis the CCD lies on (x for units 1 and 3, y for 2 and 4), in metres:
exactly the non-zero entry of the paper's Table 3 (``m_3 = [-74.27, 0, 0]`` mm is the
reading -0.07427 m of unit 3). A reading is valid only inside the CCD's sensing range and
for points in front of the lens; invalid readings are NaN in the array and False in the
mask, never an exception.

Units: SI (metres) everywhere. ``LinearCcdSensor.paper()`` is Table 1 in metres.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

from ._check import as_points, doc_vector
from .errors import GeometryError, InputError
from .records import CcdDetection
from .registry import SensorKind, register

_MM = 1e-3


def odiu_reading(alpha, gamma, a_e, f):
    """The reading ``s = a.e - f alpha / gamma`` of a point at ``p - a = alpha e + beta d +
    gamma o`` (the 1-D pinhole; paper unit 1: ``u1 = 75 - 50 (p_x - 75)/(p_z - 50)`` mm).
    Plain arithmetic: numpy broadcasts it, the filter's compiled kernel compiles it."""
    return a_e - f * alpha / gamma


def odiu_gradient(alpha, gamma, e, o, f):
    """``d s / d p = -f (gamma e - alpha o) / gamma^2`` of :func:`odiu_reading`."""
    return (-f / (gamma * gamma)) * (gamma * e - alpha * o)


@dataclass(frozen=True)
class Odiu:
    """One CCD + cylindrical lens, all in the sensor frame (metres).

    ``ccd_in``/``ccd_out``: the CCD's sensing segment (inner and outer margin).
    ``lens_a``/``lens_b``: two points on the lens axis (its physical extent).
    ``axis``: unit vector along which readings are measured (default: the sensor axis the
    CCD lies on, positive direction, e.g. +x for both unit 1 and unit 3).
    ``pixel_pitch_m``: optional quantisation step of the reading (None: continuous).
    """

    ccd_in: np.ndarray
    ccd_out: np.ndarray
    lens_a: np.ndarray
    lens_b: np.ndarray
    axis: np.ndarray | None = None
    pixel_pitch_m: float | None = None
    # derived (filled in __post_init__)
    lens_dir: np.ndarray = field(init=False, repr=False)
    optical_axis: np.ndarray = field(init=False, repr=False)
    focal_length_m: float = field(init=False)
    range_m: tuple[float, float] = field(init=False)
    _a_e: float = field(init=False, repr=False)  # lens_a . axis

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("ccd_in", "ccd_out", "lens_a", "lens_b"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise GeometryError(f"Odiu.{name} must be a finite 3-vector, got {v!r}")
            set_(self, name, v)
        seg = self.ccd_out - self.ccd_in
        if np.linalg.norm(seg) < 1e-9:
            raise GeometryError("Odiu CCD segment has zero length")
        if self.axis is None:
            e = seg / np.linalg.norm(seg)
            k = int(np.argmax(np.abs(e)))
            e = e * np.sign(e[k])
        else:
            e = np.asarray(self.axis, dtype=float)
            e = e / np.linalg.norm(e)
        set_(self, "axis", e)
        d = self.lens_b - self.lens_a
        if np.linalg.norm(d) < 1e-9:
            raise GeometryError("Odiu lens axis has zero length")
        d = d / np.linalg.norm(d)
        if abs(d @ e) > 1e-6:
            raise GeometryError("Odiu lens axis must be perpendicular to the CCD")
        o = np.cross(e, d)
        o = o / np.linalg.norm(o)
        f = float(o @ (self.lens_a - self.ccd_in))
        if f < 0:
            o, f = -o, -f
        if f < 1e-9:
            raise GeometryError("Odiu lens axis lies in the CCD plane (focal length 0)")
        set_(self, "lens_dir", d)
        set_(self, "optical_axis", o)
        set_(self, "focal_length_m", f)
        s0, s1 = float(self.ccd_in @ e), float(self.ccd_out @ e)
        set_(self, "range_m", (min(s0, s1), max(s0, s1)))
        set_(self, "_a_e", float(self.lens_a @ e))
        if abs(self.ccd_in @ o - self.ccd_out @ o) > 1e-9 or abs(seg @ d) > 1e-9:
            raise GeometryError("Odiu CCD must lie along its reading axis, across the lens axis")
        if self.pixel_pitch_m is not None and not self.pixel_pitch_m > 0:
            raise GeometryError("Odiu.pixel_pitch_m must be positive")

    # -- forward model -------------------------------------------------------------------
    # With e (reading axis), d (lens direction) and o (optical axis) orthonormal, write
    # p - a = alpha e + beta d + gamma o. The plane through the lens line and p has normal
    # n = d x (p - a) = gamma e - alpha o, and meets the CCD line where
    #     s = a.e - f alpha / gamma                     (the 1-D pinhole, image inverted)
    # exactly the plane-crossing formula s = c.e + n.(a - c)/(n.e) (derived in the docs).
    def reading_raw(self, p: np.ndarray) -> np.ndarray:
        """Reading (m) for points ``p`` (N, 3), with no range check (NaN where gamma = 0)."""
        q = p - self.lens_a
        alpha = q @ self.axis
        gamma = q @ self.optical_axis
        with np.errstate(divide="ignore", invalid="ignore"):
            s = odiu_reading(alpha, gamma, self._a_e, self.focal_length_m)
        return np.where(np.abs(gamma) > 1e-300, s, np.nan)

    def in_front(self, p: np.ndarray) -> np.ndarray:
        """True where the point is beyond the lens (on the far side from the CCD)."""
        return (p - self.lens_a) @ self.optical_axis > 1e-9

    def in_range(self, s: np.ndarray) -> np.ndarray:
        lo, hi = self.range_m
        with np.errstate(invalid="ignore"):
            return (s >= lo) & (s <= hi)

    def quantise(self, s: np.ndarray) -> np.ndarray:
        if self.pixel_pitch_m is None:
            return s
        lo = self.range_m[0]
        q = self.pixel_pitch_m
        return lo + (np.floor((s - lo) / q) + 0.5) * q

    def reading_jacobian(self, p: np.ndarray) -> np.ndarray:
        """d reading / d p (N, 3): ``-f (gamma e - alpha o) / gamma^2``."""
        q = p - self.lens_a
        alpha = (q @ self.axis)[:, None]
        gamma = (q @ self.optical_axis)[:, None]
        return odiu_gradient(alpha, gamma, self.axis, self.optical_axis, self.focal_length_m)

    def plane(self, s: float) -> tuple[np.ndarray, float]:
        """The plane ``n.x = offset`` (unit ``n``) that contains every point with reading ``s``."""
        c = self.ccd_in + (s - self.ccd_in @ self.axis) * self.axis  # point on the CCD line
        n = np.cross(self.lens_dir, c - self.lens_a)
        n = n / np.linalg.norm(n)
        return n, float(n @ self.lens_a)


def _paper_units() -> tuple[Odiu, ...]:
    """Seed 000 Table 1 (mm), converted to metres."""
    t1 = [  # CCD_in, CCD_out, a_i, b_i
        ([60, 0, 0], [90, 0, 0], [75, 30, 50], [75, -30, 50]),
        ([0, 60, 0], [0, 90, 0], [-30, 75, 50], [30, 75, 50]),
        ([-60, 0, 0], [-90, 0, 0], [-75, -30, 50], [-75, 30, 50]),
        ([0, -60, 0], [0, -90, 0], [30, -75, 50], [-30, -75, 50]),
    ]
    m = [[np.array(v, dtype=float) * _MM for v in row] for row in t1]
    return tuple(Odiu(ccd_in, ccd_out, a, b) for ccd_in, ccd_out, a, b in m)


@dataclass(frozen=True)
class TriangulatedPoint:
    """An anchor point in the sensor frame recovered from >= 3 readings."""

    point_m: np.ndarray  # (3,)
    covariance_m2: np.ndarray  # (3, 3), from the reading noise
    units: tuple[int, ...]  # 0-based unit indices used
    residuals_m: np.ndarray  # reading residuals at the solution


class LinearCcdSensor:
    """Four (or any number of) ODIUs forming the POS; see the module docstring."""

    #: the rule of the paper's Table 5: a point is measurable if >= 3 units see it
    MIN_UNITS = 3

    def __init__(self, units: tuple[Odiu, ...] | list[Odiu]):
        if len(units) < 3:
            raise GeometryError(f"a POS needs at least 3 ODIUs, got {len(units)}")
        self.units = tuple(units)

    @classmethod
    def paper(cls, pixel_pitch_m: float | None = None) -> LinearCcdSensor:
        """The paper's Table 1 sensor (metres). ``pixel_pitch_m=1e-5`` gives its 0.01 mm steps."""
        units = _paper_units()
        if pixel_pitch_m is not None:
            units = tuple(
                Odiu(u.ccd_in, u.ccd_out, u.lens_a, u.lens_b, u.axis, pixel_pitch_m) for u in units
            )
        return cls(units)

    @property
    def n_units(self) -> int:
        return len(self.units)

    # -- forward model -------------------------------------------------------------------
    def project(self, points_sensor_m) -> tuple[np.ndarray, np.ndarray]:
        """Readings (N, U) in metres and validity (N, U) for points in the sensor frame.

        Invalid readings (outside the sensing range, point behind the lens) are NaN.
        Quantisation is applied when the units have a ``pixel_pitch_m``.
        """
        p = as_points(points_sensor_m, "points_sensor_m")
        out = np.empty((p.shape[0], self.n_units))
        valid = np.empty_like(out, dtype=bool)
        for i, u in enumerate(self.units):
            s = u.reading_raw(p)
            ok = u.in_front(p) & u.in_range(s)
            out[:, i] = np.where(ok, u.quantise(s), np.nan)
            valid[:, i] = ok
        return out, valid

    def project_raw(self, points_sensor_m) -> np.ndarray:
        """Readings (N, U) with no validity test and no quantisation (the pure geometry)."""
        p = as_points(points_sensor_m, "points_sensor_m")
        return np.stack([u.reading_raw(p) for u in self.units], axis=1)

    def jacobian(self, points_sensor_m) -> np.ndarray:
        """d readings / d point, shape (N, U, 3)."""
        p = as_points(points_sensor_m, "points_sensor_m")
        return np.stack([u.reading_jacobian(p) for u in self.units], axis=1)

    def measurable(self, points_sensor_m) -> np.ndarray:
        """True where at least three units have a valid reading (the paper's Table 5 rule)."""
        return self.project(points_sensor_m)[1].sum(axis=1) >= self.MIN_UNITS

    # -- inverse ---------------------------------------------------------------------------
    def planes(self, readings_m) -> list[tuple[int, np.ndarray, float]]:
        """``(unit, n, offset)`` for every finite reading of one detection (U,)."""
        r = np.asarray(readings_m, dtype=float).reshape(-1)
        if r.shape != (self.n_units,):
            raise InputError(f"readings_m must have {self.n_units} entries, got {r.shape}")
        return [
            (i, *self.units[i].plane(float(r[i]))) for i in range(self.n_units) if np.isfinite(r[i])
        ]

    def triangulate(
        self, readings_m, sigma_m: float | np.ndarray = 1e-6, iterations: int = 5
    ) -> TriangulatedPoint:
        """The anchor point from >= 3 finite readings (NaN marks a missing unit).

        Stage 1 intersects the reading planes by linear least squares; stage 2 runs
        Gauss-Newton on the reading residuals (the maximum-likelihood point for Gaussian
        reading noise of standard deviation ``sigma_m``, scalar or per unit). The covariance
        is ``(J^T W J)^-1`` at the solution.
        """
        pl = self.planes(readings_m)
        if len(pl) < 3:
            raise InputError(f"triangulation needs >= 3 valid readings, got {len(pl)}")
        idx = tuple(i for i, _, _ in pl)
        N = np.array([n for _, n, _ in pl])
        b = np.array([o for _, _, o in pl])
        if np.linalg.matrix_rank(N, tol=1e-9) < 3:
            raise InputError("reading planes do not intersect in a point (rank < 3)")
        p = np.linalg.lstsq(N, b, rcond=None)[0]
        r = np.asarray(readings_m, dtype=float).reshape(-1)[list(idx)]
        sig = np.broadcast_to(np.asarray(sigma_m, dtype=float), (self.n_units,))[list(idx)]
        w = 1.0 / sig**2
        for _ in range(iterations):
            pred = np.array([self.units[i].reading_raw(p[None])[0] for i in idx])
            J = np.array([self.units[i].reading_jacobian(p[None])[0] for i in idx])
            res = r - pred
            H = J.T @ (w[:, None] * J)
            dp = np.linalg.solve(H, J.T @ (w * res))
            p = p + dp
            if np.linalg.norm(dp) < 1e-13:
                break
        pred = np.array([self.units[i].reading_raw(p[None])[0] for i in idx])
        J = np.array([self.units[i].reading_jacobian(p[None])[0] for i in idx])
        cov = np.linalg.inv(J.T @ (w[:, None] * J))
        return TriangulatedPoint(p, cov, idx, r - pred)

    # -- field of view (paper Sec. 2.2, Figure 4) -------------------------------------------
    def measurable_by(self, points_sensor_m, min_units: int | None = None) -> np.ndarray:
        """True where at least ``min_units`` units (default 3, Table 5's rule) read the point."""
        k = self.MIN_UNITS if min_units is None else int(min_units)
        return self.project(points_sensor_m)[1].sum(axis=1) >= k

    def fov_half_width(self, height_m: float, axis: int = 0, min_units: int | None = None) -> float:
        """Half-width (m) of the measurable layer at ``height_m`` along sensor ``axis``.

        The largest |x| on the line (x, 0, z) — or (0, y, z) — still read by ``min_units``
        units, by bisection on the geometry. For the paper's sensor and ``min_units=4`` the
        layer is the square ``|x|, |y| <= 0.3 (z - 50 mm) - 75 mm`` (Figure 4's squares);
        with the Table 5 rule (>= 3 units) it is that square plus four arms 150 mm wider
        (a cross), because a point read by both units on one axis and one on the other counts.
        """

        def ok(x: float) -> bool:
            p = np.zeros(3)
            p[axis], p[2] = x, height_m
            return bool(self.measurable_by(p, min_units)[0])

        if not ok(0.0):
            return 0.0
        lo, hi = 0.0, 10.0 * height_m
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    def closest_measurable_height(
        self, min_units: int | None = None, z_max_m: float = 4.0, step_m: float = 1e-4
    ) -> float:
        """Lowest height (m) on the sensor's z axis at which a point is measurable (Fig. 4)."""
        zs = np.arange(step_m, z_max_m, step_m)
        pts = np.column_stack([np.zeros_like(zs), np.zeros_like(zs), zs])
        ok = self.measurable_by(pts, min_units)
        return float(zs[np.argmax(ok)]) if ok.any() else float("nan")

    def fov_layer(
        self, height_m: float, n: int = 81, min_units: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Grid ``(xy (n*n, 2), measurable (n*n,))`` over the layer at ``height_m``."""
        w = 1.2 * max(self.fov_half_width(height_m, 0, min_units), 1e-3)
        g = np.linspace(-w, w, n)
        X, Y = np.meshgrid(g, g)
        pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, height_m)])
        return pts[:, :2], self.measurable_by(pts, min_units)


# -- the kind: its record on the wire (lumenpose.sensors.registry) -------------------------
_WIRE_HEAD = struct.Struct("<dIdB")  # t f8 | anchor u4 | sigma_m f8 | n u1 | readings n f8


def _encode(d: CcdDetection) -> bytes:
    r = d.readings_m
    return _WIRE_HEAD.pack(d.t_s, d.anchor_id, d.sigma_m, len(r)) + r.astype("<f8").tobytes()


def _decode(body: memoryview) -> CcdDetection:
    if len(body) < _WIRE_HEAD.size:
        raise InputError(f"body is {len(body)} bytes, shorter than {_WIRE_HEAD.size}")
    ts, aid, sigma, n = _WIRE_HEAD.unpack_from(body)
    if len(body) != _WIRE_HEAD.size + 8 * n:
        raise InputError(f"body is {len(body)} bytes, expected {_WIRE_HEAD.size + 8 * n}")
    if n == 0:
        raise InputError("no readings")
    if not (math.isfinite(ts) and math.isfinite(sigma)):
        raise InputError("non-finite value")
    r = np.frombuffer(body, "<f8", n, _WIRE_HEAD.size).copy()
    if np.any(np.isinf(r)):
        raise InputError("infinite reading")
    if not np.isfinite(r).any():
        raise InputError("every reading is NaN")
    if not sigma > 0:
        raise InputError(f"sigma_m must be positive, got {sigma}")
    return CcdDetection(ts, aid, r, sigma)


def _exact(d: CcdDetection, scenario, R, p) -> CcdDetection:
    """The detection's valid units' readings, noise-free, at body pose ``(R, p)``."""
    from dataclasses import replace

    R_s, p_s = scenario.setup("ccd").mounting.sensor_pose(R, p)
    x = R_s.T @ (scenario.layout.position(d.anchor_id) - p_s)
    s, _ = scenario.ccd_sensor.project(x[None])
    return replace(d, readings_m=np.where(d.valid, s[0], np.nan))


# -- its spec in a configuration: {"units": [{"ccd_in_m", "ccd_out_m", "lens_a_m",
#    "lens_b_m": [3], "pixel_pitch_m"?}, ...]}; none: the paper's ---------------------------
_UNIT_POINTS = ("ccd_in_m", "ccd_out_m", "lens_a_m", "lens_b_m")


def spec_doc(sensor: LinearCcdSensor) -> dict:
    units = []
    for u in sensor.units:
        e = {k: getattr(u, k[:-2]).tolist() for k in _UNIT_POINTS}
        if u.pixel_pitch_m is not None:
            e["pixel_pitch_m"] = u.pixel_pitch_m
        units.append(e)
    return {"units": units}


def spec_from_doc(d) -> LinearCcdSensor:
    if d is None:
        return LinearCcdSensor.paper()
    if not isinstance(d, dict) or set(d) != {"units"} or not isinstance(d["units"], list):
        raise ValueError("the ccd spec is {units = [...]}, one table per unit")
    units = []
    for i, u in enumerate(d["units"]):
        if not isinstance(u, dict):
            raise ValueError(f"units[{i}] must be a table")
        unknown = set(u) - {*_UNIT_POINTS, "pixel_pitch_m"}
        if unknown:
            raise ValueError(f"units[{i}]: unknown field(s) {', '.join(sorted(unknown))}")
        pitch = u.get("pixel_pitch_m")
        if pitch is not None and (isinstance(pitch, bool) or not (
            isinstance(pitch, (int, float)) and 0 < pitch < 1e-3
        )):  # fmt: skip
            raise ValueError(f"units[{i}].pixel_pitch_m must be in (0, 1e-3) m, got {pitch!r}")
        pts = [doc_vector(u[k], 3, f"units[{i}].{k}", 1.0) for k in _UNIT_POINTS]
        units.append(Odiu(pts[0], pts[1], pts[2], pts[3], pixel_pitch_m=pitch))
    return LinearCcdSensor(units)


register(SensorKind(
    "ccd", CcdDetection, 2, _encode, _decode, exact=_exact,
    spec_from_doc=spec_from_doc, spec_doc=spec_doc,
    summary="linear-CCD position-orientation sensor: one anchor's readings on each unit",
))  # fmt: skip
