"""The PSD angle-of-arrival receiver of seed 001 (De-La-Llana-Calvo et al. 2020).

A tetra-lateral position-sensitive detector (Hamamatsu S5991-01, 9 x 9 mm active area,
usable radius 3.5 mm) behind a lens (Canon 7.5 mm, f = 7.08 mm calibrated). Each emitter's
impact point on the PSD is a bearing.

Lens: the pinhole of seed 001 Eq. (3) with the sensor frame's +z towards the ceiling::

    x = f p_x / p_z + c_x,   y = f p_y / p_z + c_y        (undistorted impact point, m)

plus Brown-Conrady radial (k1, k2, k3) and tangential (p1, p2) distortion on the normalised
coordinates, as in OpenCV. ``undistort`` inverts it by fixed-point iteration.

Anodes (docs/design.md erratum: the printed Eqs. (1)-(2) lost their brackets). With
``u = 2x/L_X``, ``v = 2y/L_Y`` the forward split used here is::

    I_X2 = (1+u)(1+v)/4,  I_Y1 = (1+u)(1-v)/4,  I_X1 = (1-u)(1-v)/4,  I_Y2 = (1-u)(1+v)/4

(times the total photocurrent), and its exact inverse, the corrected Eqs. (1)-(2)::

    x = (L_X/2) ((V_X2 + V_Y1) - (V_X1 + V_Y2)) / sum V
    y = (L_Y/2) ((V_X2 + V_Y2) - (V_X1 + V_Y1)) / sum V

Anode arrays are ordered ``[X1, X2, Y1, Y2]`` everywhere in lumenpose.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from ._check import as_points
from .errors import GeometryError, InputError
from .records import PsdObservation
from .registry import SensorKind, register

ANODES = ("X1", "X2", "Y1", "Y2")


@dataclass(frozen=True)
class PsdCamera:
    """PSD + lens intrinsics, SI units. Distortion coefficients act on normalised coords."""

    focal_length_m: float = 7.08e-3
    cx_m: float = 0.0
    cy_m: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    size_x_m: float = 9e-3  # L_X, active area side
    size_y_m: float = 9e-3  # L_Y
    usable_radius_m: float = 3.5e-3  # measured in seed 001 Sec. 4 (nominal 4.5 mm)

    def __post_init__(self) -> None:
        vals = [getattr(self, k) for k in self.__dataclass_fields__]
        if not all(np.isfinite(v) for v in vals):
            raise GeometryError("PsdCamera parameters must be finite")
        if self.focal_length_m <= 0 or self.size_x_m <= 0 or self.size_y_m <= 0:
            raise GeometryError("PsdCamera focal length and PSD size must be positive")

    @classmethod
    def paper(cls, **overrides) -> PsdCamera:
        """Seed 001's receiver: f = 7.08 mm, S5991-01 (9 x 9 mm, usable radius 3.5 mm)."""
        return cls(**overrides)

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in (self.k1, self.k2, self.k3, self.p1, self.p2))

    # -- pinhole ---------------------------------------------------------------------------
    def project(self, points_sensor_m) -> np.ndarray:
        """Undistorted impact points (N, 2), metres; NaN for points with p_z <= 0."""
        p = as_points(points_sensor_m, "points_sensor_m")
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        return np.column_stack(
            [
                self.focal_length_m * p[:, 0] / z + self.cx_m,
                self.focal_length_m * p[:, 1] / z + self.cy_m,
            ]
        )

    def jacobian(self, points_sensor_m) -> np.ndarray:
        """d impact / d point (N, 2, 3) of the undistorted projection."""
        p = as_points(points_sensor_m, "points_sensor_m")
        f = self.focal_length_m
        iz = 1.0 / p[:, 2]
        J = np.zeros((p.shape[0], 2, 3))
        J[:, 0, 0] = f * iz
        J[:, 1, 1] = f * iz
        J[:, 0, 2] = -f * p[:, 0] * iz**2
        J[:, 1, 2] = -f * p[:, 1] * iz**2
        return J

    def in_view(self, points_sensor_m) -> np.ndarray:
        """True where the point is in front and its (distorted) impact lies in the usable disc."""
        p = as_points(points_sensor_m, "points_sensor_m")
        with np.errstate(invalid="ignore"):
            imp = self.distort(self.project(p))
            r = np.hypot(imp[:, 0], imp[:, 1])
            return (p[:, 2] > 0) & (r <= self.usable_radius_m)

    def bearing(self, impact_m) -> np.ndarray:
        """Unit direction (N, 3) in the sensor frame of undistorted impact points (N, 2)."""
        m = as_points(impact_m, "impact_m", 2)
        d = np.column_stack(
            [
                (m[:, 0] - self.cx_m) / self.focal_length_m,
                (m[:, 1] - self.cy_m) / self.focal_length_m,
                np.ones(len(m)),
            ]
        )
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def impact_from_bearing(self, bearing) -> np.ndarray:
        """Inverse of :meth:`bearing` (the direction's scale is irrelevant)."""
        return self.project(as_points(bearing, "bearing"))

    # -- distortion ------------------------------------------------------------------------
    def _distort_normalised(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, ...]:
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = xn * radial + 2 * self.p1 * xn * yn + self.p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + self.p1 * (r2 + 2 * yn * yn) + 2 * self.p2 * xn * yn
        return xd, yd

    def distort(self, impact_m) -> np.ndarray:
        """Distorted impact points of undistorted ones (N, 2), metres."""
        m = np.asarray(impact_m, dtype=float).reshape(-1, 2)
        if not self.has_distortion:
            return m.copy()
        f = self.focal_length_m
        xd, yd = self._distort_normalised((m[:, 0] - self.cx_m) / f, (m[:, 1] - self.cy_m) / f)
        return np.column_stack([f * xd + self.cx_m, f * yd + self.cy_m])

    def undistort(self, impact_m, iterations: int = 20) -> np.ndarray:
        """Undistorted impact points of measured (distorted) ones, by fixed-point iteration."""
        m = as_points(impact_m, "impact_m", 2)
        if not self.has_distortion:
            return m.copy()
        f = self.focal_length_m
        xd, yd = (m[:, 0] - self.cx_m) / f, (m[:, 1] - self.cy_m) / f
        xn, yn = xd.copy(), yd.copy()
        for _ in range(iterations):
            ex, ey = self._distort_normalised(xn, yn)
            xn, yn = xn - (ex - xd), yn - (ey - yd)
        return np.column_stack([f * xn + self.cx_m, f * yn + self.cy_m])

    # -- footprint (seed 001 Sec. 4) ---------------------------------------------------------
    def footprint_radius_m(self, height_m: float) -> float:
        """Radius ``R = l H / f`` of the floor disc in which an emitter at ``height_m`` above
        the receiver plane is seen on the usable PSD radius ``l`` (level receiver)."""
        return self.usable_radius_m * float(height_m) / self.focal_length_m


# -- tetra-lateral anodes --------------------------------------------------------------------
def anode_split(impact_m, size_x_m: float = 9e-3, size_y_m: float = 9e-3) -> np.ndarray:
    """Fractions ``[X1, X2, Y1, Y2]`` (N, 4), summing to 1, of the photocurrent at ``impact_m``."""
    m = as_points(impact_m, "impact_m", 2)
    u = 2.0 * m[:, 0] / size_x_m
    v = 2.0 * m[:, 1] / size_y_m
    return 0.25 * np.column_stack(
        [(1 - u) * (1 - v), (1 + u) * (1 + v), (1 + u) * (1 - v), (1 - u) * (1 + v)]
    )


def impact_from_anodes(v_anodes, size_x_m: float = 9e-3, size_y_m: float = 9e-3) -> np.ndarray:
    """Impact points (N, 2) from anode amplitudes ``[X1, X2, Y1, Y2]`` (N, 4), corrected
    Eqs. (1)-(2) of seed 001. A non-positive sum is refused."""
    V = np.asarray(v_anodes, dtype=float)
    if V.ndim == 1:
        V = V[None, :]
    if V.ndim != 2 or V.shape[1] != 4:
        raise InputError(f"v_anodes must have shape (N, 4), got {np.shape(v_anodes)}")
    if not np.all(np.isfinite(V)):
        raise InputError("v_anodes has non-finite values")
    x1, x2, y1, y2 = V.T
    total = V.sum(axis=1)
    if np.any(total <= 0):
        raise InputError("anode amplitudes must have a positive sum")
    x = 0.5 * size_x_m * ((x2 + y1) - (x1 + y2)) / total
    y = 0.5 * size_y_m * ((x2 + y2) - (x1 + y1)) / total
    return np.column_stack([x, y])


def impact_from_anodes_jacobian(
    v_anodes, size_x_m: float = 9e-3, size_y_m: float = 9e-3
) -> np.ndarray:
    """d impact / d anodes (N, 2, 4): propagates anode-amplitude noise to the impact point."""
    V = np.atleast_2d(np.asarray(v_anodes, dtype=float))
    total = V.sum(axis=1)
    xy = impact_from_anodes(V, size_x_m, size_y_m)
    sx = 0.5 * size_x_m * np.array([-1.0, 1.0, 1.0, -1.0])
    sy = 0.5 * size_y_m * np.array([-1.0, 1.0, -1.0, 1.0])
    J = np.empty((V.shape[0], 2, 4))
    J[:, 0, :] = (sx[None, :] - xy[:, :1]) / total[:, None]
    J[:, 1, :] = (sy[None, :] - xy[:, 1:]) / total[:, None]
    return J


# -- the kind: its record on the wire (lumenpose.sensors.registry) -------------------------
_WIRE_HEAD = struct.Struct("<dB")  # t f8 | k u1 | k x (id u4 | x, y, cxx, cxy, cyy f8)
_WIRE_ITEM = np.dtype([("id", "<u4"), ("m", "<f8", 2), ("c", "<f8", 3)])


def _encode(o: PsdObservation) -> bytes:
    items = np.empty(len(o.emitter_ids), _WIRE_ITEM)
    items["id"], items["m"] = o.emitter_ids, o.impacts_m
    c = o.covariances_m2
    items["c"] = np.stack([c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]], axis=1) if len(c) else 0.0
    return _WIRE_HEAD.pack(o.t_s, len(items)) + items.tobytes()


def _decode(body: memoryview) -> PsdObservation:
    if len(body) < _WIRE_HEAD.size:
        raise InputError("truncated header")
    ts, k = _WIRE_HEAD.unpack_from(body)
    want = _WIRE_HEAD.size + k * _WIRE_ITEM.itemsize
    if len(body) != want:
        raise InputError(f"body is {len(body)} bytes, expected {want}")
    if not math.isfinite(ts):
        raise InputError("non-finite value")
    a = np.frombuffer(body, _WIRE_ITEM, k, _WIRE_HEAD.size)
    m, (cxx, cxy, cyy) = a["m"].copy(), a["c"].T
    if not (np.isfinite(m).all() and np.isfinite(a["c"]).all()):
        raise InputError("non-finite value")
    bad = ~((cxx > 0) & (cyy > 0) & (cxx * cyy - cxy * cxy > 0))
    if bad.any():
        raise InputError(f"covariance of emitter {a['id'][bad][0]} is not positive definite")
    c = np.stack([np.stack([cxx, cxy], -1), np.stack([cxy, cyy], -1)], 1)
    return PsdObservation(ts, a["id"].astype(np.int64), m.reshape(-1, 2), c.reshape(-1, 2, 2))


def _exact(o: PsdObservation, scenario, R, p) -> PsdObservation:
    """The window's impact points, noise-free, at body pose ``(R, p)``."""
    from dataclasses import replace

    R_s, p_s = scenario.setup("psd").mounting.sensor_pose(R, p)
    E = np.array([scenario.layout.position(int(i)) for i in o.emitter_ids])
    return replace(o, impacts_m=scenario.psd_camera.project((E - p_s) @ R_s))


# -- its spec in a configuration: PsdCamera's fields; none: the paper's ---------------------
def spec_doc(camera: PsdCamera) -> dict:
    from dataclasses import asdict

    return asdict(camera)


def spec_from_doc(d) -> PsdCamera:
    if d is None:
        return PsdCamera.paper()
    if not isinstance(d, dict) or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) for v in d.values()
    ):
        raise ValueError(f"the psd spec must map PsdCamera's fields to numbers, got {d!r}")
    unknown = set(d) - set(PsdCamera.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(sorted(unknown))}")
    return PsdCamera(**d)


register(SensorKind(
    "psd", PsdObservation, 3, _encode, _decode, exact=_exact,
    spec_from_doc=spec_from_doc, spec_doc=spec_doc,
    summary="PSD angle-of-arrival receiver: the emitters of one FDMA window, impact points",
))  # fmt: skip
