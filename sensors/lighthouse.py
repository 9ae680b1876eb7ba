"""Lighthouse V2 base stations and the Crazyflie Lighthouse deck.

A base station spins two light planes about its z axis, tilted by ``t = -30 deg``
(sweep 0) and ``+30 deg`` (sweep 1). A photodiode at ``s`` in the base station's frame
(``s = R^T (p - origin)``, ``R`` rotating base-station to world, as ``system-config.yaml``
gives it) is crossed when the rotor is at

    alpha = atan2(s_y, s_x) + asin(s_z tan(t) / r),   r = hypot(s_x, s_y)          (1)

the ideal angle, which the Crazyflie firmware's ``correctedAngle`` estimates from the raw
one by removing the station's factory calibration. Per sweep that calibration is
``phase``, ``tilt`` and the first harmonic ``gibmag``, ``gibphase`` (``curve`` and
``ogee`` are read and kept; the firmware ignores them for V2):

    raw = phi + asin(s_z tan(t - tilt) / r) - phase + gibmag cos(phi + gibphase),
    phi = atan2(s_y, s_x)

A sweep is one plane through a known point (the station's origin): the CCD unit's plane
constraint with emitter and receiver swapped.

Timing (V2): a station's rotor turns at its channel's rate (:data:`LH2_ROTOR_HZ`, ~50 Hz);
sweep ``w``'s plane crosses rotor angle ``alpha`` when the rotor's phase is
:func:`crossing_phase_rad` ``= alpha + pi -+ beam_phase`` (the two planes ``beam_phase``
either side of the rotor's reference, as the firmware's LH2 pulse processor decodes them).
A station sees what lies within its field of view about its ``x`` axis; the deck's
photodiodes, facing up, see a station above the deck's plane.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._check import doc_vector
from .errors import InputError
from .layouts import Layout
from .records import LighthouseSweep
from .registry import SensorKind, register

#: the light planes' tilts, sweep 0 and sweep 1 (rad)
SWEEP_TILTS_RAD = (-math.pi / 6.0, math.pi / 6.0)

#: the Lighthouse deck's four photodiodes in the deck (body) frame, m
DECK_SENSORS_M = np.array(
    [[-0.015, 0.0075, 0.0], [-0.015, -0.0075, 0.0], [0.015, 0.0075, 0.0], [0.015, -0.0075, 0.0]]
)


#: the V2 rotor rate of channels 1..16, Hz (each channel's own period; libsurvive's table).
#: The Crazyflie numbers a station by its channel less one.
LH2_ROTOR_HZ = (50.0521, 50.1567, 50.3673, 50.5796, 50.6864, 50.9014, 51.0096, 51.1182,
                51.2273, 51.6685, 52.2307, 52.6894, 52.9217, 53.2741, 53.7514, 54.1150)  # fmt: skip


def rotor_hz(bs: int) -> float:
    """Station ``bs``'s nominal rotor rate: its channel's, ``bs + 1``."""
    return LH2_ROTOR_HZ[int(bs) % len(LH2_ROTOR_HZ)]


#: each light plane's rotor phase either side of the rotor's reference
LH2_BEAM_PHASE_RAD = math.pi / 3.0
#: a station's field of view about its x axis: 150 deg in azimuth, 110 deg in elevation
FOV_AZIMUTH_RAD, FOV_ELEVATION_RAD = math.radians(75.0), math.radians(55.0)
#: the deck's photodiodes see a station at least this far above the deck's plane
DECK_MIN_ELEVATION_RAD = math.radians(10.0)


def crossing_phase_rad(alpha, sweep: int, beam_phase_rad: float = LH2_BEAM_PHASE_RAD):
    """The rotor phase (rad, from its reference) at which sweep ``sweep``'s plane crosses
    rotor angle ``alpha``: ``alpha + pi -+ beam_phase``."""
    return np.asarray(alpha) + math.pi + (beam_phase_rad if sweep else -beam_phase_rad)


@dataclass(frozen=True)
class SweepCalibration:
    phase: float = 0.0
    tilt: float = 0.0
    curve: float = 0.0
    gibmag: float = 0.0
    gibphase: float = 0.0
    ogeemag: float = 0.0
    ogeephase: float = 0.0


@dataclass(frozen=True)
class BaseStation:
    """One station: ``origin_m`` and ``R`` (base-station to world) in the Lighthouse frame,
    and each sweep's calibration."""

    origin_m: np.ndarray
    R: np.ndarray
    calibration: tuple[SweepCalibration, SweepCalibration] = (SweepCalibration(),) * 2

    def in_station(self, p_world: np.ndarray) -> np.ndarray:
        """``s = R^T (p - origin)`` of points ``p`` (..., 3)."""
        return (np.asarray(p_world, float) - self.origin_m) @ self.R

    @classmethod
    def looking_at(cls, origin_m, target_m) -> BaseStation:
        """A station at ``origin_m`` with its x axis toward ``target_m`` and its y axis
        horizontal (no calibration)."""
        o = np.asarray(origin_m, float)
        x = np.asarray(target_m, float) - o
        x /= np.linalg.norm(x)
        y = np.cross([0.0, 0.0, 1.0], x)
        if np.linalg.norm(y) < 1e-6:
            raise InputError("a station cannot look straight up or down")
        y /= np.linalg.norm(y)
        return cls(o, np.c_[x, y, np.cross(x, y)])

    def sees(self, s: np.ndarray) -> np.ndarray:
        """Which points ``s`` (..., 3, station frame) lie in the field of view."""
        s = np.asarray(s, float)
        r = np.hypot(s[..., 0], s[..., 1])
        az = np.abs(np.arctan2(s[..., 1], s[..., 0]))
        el = np.abs(np.arctan2(s[..., 2], r))
        return (s[..., 0] > 0) & (az < FOV_AZIMUTH_RAD) & (el < FOV_ELEVATION_RAD)

    def raw_angle(self, s: np.ndarray, sweep: int) -> np.ndarray:
        """The raw angle of points ``s`` (station frame) with the calibration applied."""
        c = self.calibration[sweep]
        s = np.asarray(s, float)
        ax = np.arctan2(s[..., 1], s[..., 0])
        r = np.hypot(s[..., 0], s[..., 1])
        base = ax + np.arcsin(s[..., 2] * math.tan(SWEEP_TILTS_RAD[sweep] - c.tilt) / r)
        return base - c.phase + c.gibmag * np.cos(ax + c.gibphase)


_TAN_TILTS = np.tan(SWEEP_TILTS_RAD)


def _tan_tilt(sweep, tilt_offset_rad):
    """``tan(t + dt)`` of each sweep's plane, its tilt ``t`` moved by ``tilt_offset_rad``."""
    t = np.asarray(SWEEP_TILTS_RAD)[np.asarray(sweep)]
    return _TAN_TILTS[np.asarray(sweep)] if np.all(tilt_offset_rad == 0) else np.tan(
        t + tilt_offset_rad)  # fmt: skip


def sweep_angle(s: np.ndarray, sweep, tilt_offset_rad=0.0) -> np.ndarray:
    """Eq. (1): the ideal angle of points ``s`` (..., 3) in the station's frame, each
    crossed by ``sweep`` (0 or 1, or an array of them), its plane's tilt moved by
    ``tilt_offset_rad`` (a calibration's correction; 0: the nominal -+30 deg); NaN where
    the plane misses."""
    s = np.asarray(s, float)
    r = np.hypot(s[..., 0], s[..., 1])
    k = _tan_tilt(sweep, tilt_offset_rad)
    with np.errstate(invalid="ignore"):  # |u| > 1: no crossing, NaN for the caller
        return np.arctan2(s[..., 1], s[..., 0]) + np.arcsin(s[..., 2] * k / r)


def sweep_angle_jacobian(s: np.ndarray, sweep, tilt_offset_rad=0.0) -> np.ndarray:
    """``d alpha / d s`` (..., 3) of Eq. (1) at points ``s`` (..., 3): with ``k = tan t``
    and ``u = s_z k / r``,

    d/ds_x = -s_y / r^2 - u s_x / (r^2 sqrt(1 - u^2))
    d/ds_y =  s_x / r^2 - u s_y / (r^2 sqrt(1 - u^2))
    d/ds_z =  k / (r sqrt(1 - u^2))"""
    s = np.asarray(s, float)
    x, y, z = s[..., 0], s[..., 1], s[..., 2]
    k = _tan_tilt(sweep, tilt_offset_rad)
    r2 = x * x + y * y
    r = np.sqrt(r2)
    u = z * k / r
    c = 1.0 / np.sqrt(np.maximum(1.0 - u * u, 1e-12))
    return np.stack([-y / r2 - u * x * c / r2, x / r2 - u * y * c / r2, k * c / r], axis=-1)


def sweep_angle_tilt_derivative(s: np.ndarray, sweep, tilt_offset_rad=0.0) -> np.ndarray:
    """``d alpha / d t`` (...,) of Eq. (1): ``(s_z / r) (1 + k^2) / sqrt(1 - u^2)``."""
    s = np.asarray(s, float)
    r = np.hypot(s[..., 0], s[..., 1])
    k = _tan_tilt(sweep, tilt_offset_rad)
    u = s[..., 2] * k / r
    return (s[..., 2] / r) * (1.0 + k * k) / np.sqrt(np.maximum(1.0 - u * u, 1e-12))


def light_plane_normal(alpha, sweep) -> np.ndarray:
    """The normal ``n`` (..., 3), station frame, of ``sweep``'s light plane at rotor angle
    ``alpha``: Eq. (1) solved for ``s`` (``s_z tan t = r sin(alpha - phi)``) is the plane
    through the station's origin

        n . s = sin(alpha) s_x - cos(alpha) s_y - tan(t) s_z = 0

    so a reading is exactly one plane through a known point (not normalised)."""
    a = np.asarray(alpha, float)
    k = np.broadcast_to(_TAN_TILTS[np.asarray(sweep)], a.shape)
    return np.stack([np.sin(a), -np.cos(a), -k], axis=-1)


@dataclass(frozen=True)
class LighthouseSystem:
    """The base stations by id and the deck's photodiodes (body frame)."""

    stations: dict[int, BaseStation]
    sensors_m: np.ndarray = field(default_factory=DECK_SENSORS_M.copy)

    @classmethod
    def two_stations(cls, center_m, half_span_m: float = 2.0, height_m: float = 1.6):
        """Stations 0 and 1 at opposite corners of a ``2 half_span_m`` square about
        ``center_m``, ``height_m`` above it, each looking at the center (the usual
        two-station room)."""
        c = np.asarray(center_m, float)
        corner = np.array([half_span_m, half_span_m, height_m])
        return cls({0: BaseStation.looking_at(c + corner * [-1, -1, 1], c),
                    1: BaseStation.looking_at(c + corner, c)})  # fmt: skip

    def layout(self) -> Layout:
        """The stations' origins as anchors (ids: station + 1)."""
        ids = sorted(self.stations)
        return Layout(np.array([k + 1 for k in ids]),
                      np.array([self.stations[k].origin_m for k in ids]),
                      np.full(len(ids), np.nan))  # fmt: skip

    def deck_points(self, R: np.ndarray, p: np.ndarray, sensors=None) -> np.ndarray:
        """The photodiodes ``sensors`` (all by default) in the world, deck pose ``(R, p)``."""
        d = self.sensors_m if sensors is None else self.sensors_m[np.asarray(sensors)]
        return np.asarray(p, float) + d @ np.asarray(R, float).T

    def angles(self, bs: int, R, p, sensors, sweeps) -> np.ndarray:
        """Eq. (1): the ideal angles at photodiodes ``sensors`` crossed by ``sweeps`` of
        station ``bs``, deck pose ``(R, p)``."""
        return sweep_angle(self.stations[bs].in_station(self.deck_points(R, p, sensors)), sweeps)

    def visible(self, bs: int, R, p) -> np.ndarray:
        """Which photodiodes see station ``bs`` (its field of view, and above the deck's
        plane) at deck pose ``(R, p)``."""
        st = self.stations[bs]
        pts = self.deck_points(R, p)
        to_st = st.origin_m - np.asarray(p, float)
        up = float(to_st @ np.asarray(R, float)[:, 2]) / np.linalg.norm(to_st)
        return st.sees(st.in_station(pts)) & (up > math.sin(DECK_MIN_ELEVATION_RAD))


def load_system_config(path: str | Path) -> LighthouseSystem:
    """A ``system-config.yaml`` (Crazyflie client's Lighthouse export: ``geos`` with
    ``origin`` and ``rotation``, ``calibs`` with each station's two ``sweeps``);
    ``InputError`` naming the file and the key if it is not one."""
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"{path}: not a Lighthouse system config ({exc})") from None
    try:
        if doc.get("type") != "lighthouse_system_configuration":
            raise ValueError(f"type is {doc.get('type')!r}, not lighthouse_system_configuration")
        stations = {}
        for bs, g in doc["geos"].items():
            origin = np.array(g["origin"], dtype=float).reshape(3)
            R = np.array(g["rotation"], dtype=float).reshape(3, 3)
            if not (np.isfinite(origin).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-4)):
                raise ValueError(f"geos.{bs}: origin not finite or rotation not orthonormal")
            sweeps = doc.get("calibs", {}).get(bs, {}).get("sweeps")
            cal = (SweepCalibration(), SweepCalibration())
            if sweeps is not None:
                names = SweepCalibration.__dataclass_fields__
                cal = tuple(
                    SweepCalibration(**{k: float(v) for k, v in sw.items() if k in names})
                    for sw in sweeps
                )  # type: ignore[assignment]
                if len(cal) != 2:
                    raise ValueError(f"calibs.{bs}: {len(cal)} sweeps, not 2")
            stations[int(bs)] = BaseStation(origin, R, cal)
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a Lighthouse system config ({exc})") from None
    if not stations:
        raise InputError(f"{path}: no base stations (geos)")
    return LighthouseSystem(stations)


# -- the kind: its record on the wire (lumenpose.sensors.registry) -------------------------
_WIRE_HEAD = struct.Struct("<dBdB")  # t f8 | station u1 | sigma_rad f8 | k u1 | items
_WIRE_ITEM = np.dtype([("sensor", "u1"), ("sweep", "u1"), ("angle", "<f8")])


def _encode(s: LighthouseSweep) -> bytes:
    k = len(s.angles_rad)
    if not 1 <= k <= 255 or s.base_station > 255 or np.any(s.sensors > 255):
        raise ValueError("sweep: 1 to 255 readings, station and photodiodes below 256")
    items = np.empty(k, _WIRE_ITEM)
    items["sensor"], items["sweep"], items["angle"] = s.sensors, s.sweeps, s.angles_rad
    return _WIRE_HEAD.pack(s.t_s, s.base_station, s.sigma_rad, k) + items.tobytes()


def _decode(body: memoryview) -> LighthouseSweep:
    if len(body) < _WIRE_HEAD.size:
        raise InputError("truncated header")
    ts, bs, sigma, k = _WIRE_HEAD.unpack_from(body)
    want = _WIRE_HEAD.size + k * _WIRE_ITEM.itemsize
    if len(body) != want:
        raise InputError(f"body is {len(body)} bytes, expected {want}")
    if k == 0:
        raise InputError("no readings")
    if not (math.isfinite(ts) and math.isfinite(sigma)):
        raise InputError("non-finite value")
    a = np.frombuffer(body, _WIRE_ITEM, k, _WIRE_HEAD.size)
    return LighthouseSweep(ts, bs, a["sensor"], a["sweep"], a["angle"], sigma)


def _exact(s: LighthouseSweep, scenario, R, p) -> LighthouseSweep:
    """The sweep's angles, noise-free, at body pose ``(R, p)``."""
    from dataclasses import replace

    R_s, p_s = scenario.setup("lighthouse").mounting.sensor_pose(R, p)
    a = scenario.lighthouse.angles(s.base_station, R_s, p_s, s.sensors, s.sweeps)
    return replace(s, angles_rad=a)


# -- its spec in a configuration: {"stations": [{"id", "origin_m": [3], "rotation": [[3] x
#    3]}, ...], "photodiodes_m": [[3], ...]} (rotation: station to world, rows) -------------
def spec_doc(system: LighthouseSystem) -> dict:
    stations = [{"id": int(k), "origin_m": st.origin_m.tolist(), "rotation": st.R.tolist()}
                for k, st in sorted(system.stations.items())]  # fmt: skip
    return {"stations": stations, "photodiodes_m": np.asarray(system.sensors_m).tolist()}


def spec_from_doc(d) -> LighthouseSystem:
    """Ids 0..15, origins within 100 m, rotations orthonormal to 1e-6, 1..32 photodiodes
    within 1 m; ``ValueError`` / ``KeyError`` otherwise."""
    if not isinstance(d, dict):
        raise ValueError("a lighthouse sensor needs its spec: stations and photodiodes_m")
    unknown = set(d) - {"stations", "photodiodes_m"}
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(sorted(unknown))}")
    stations = {}
    for e in d["stations"]:
        i = e["id"]
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i <= 15 or i in stations:
            raise ValueError(f"station id {i!r} is not a new integer in 0..15")
        rows = e["rotation"]
        if not isinstance(rows, list) or len(rows) != 3:
            raise ValueError(f"station {i}: rotation must be 3 rows of 3 numbers")
        R = np.array([doc_vector(r, 3, f"station {i} rotation", 1.0 + 1e-6) for r in rows])
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"station {i}: rotation is not a rotation")
        stations[i] = BaseStation(doc_vector(e["origin_m"], 3, f"station {i} origin_m", 100.0), R)
    pd = d["photodiodes_m"]
    if not stations or not isinstance(pd, list) or not 1 <= len(pd) <= 32:
        raise ValueError("lighthouse: 1..16 stations and 1..32 photodiodes")
    return LighthouseSystem(stations, np.array([doc_vector(x, 3, "photodiode", 1.0) for x in pd]))


register(SensorKind(
    "lighthouse", LighthouseSweep, 11, _encode, _decode, wire_name="sweep", exact=_exact,
    spec_from_doc=spec_from_doc, spec_doc=spec_doc,
    summary="Lighthouse deck: one base station's rotation, its planes' angles at the diodes",
))  # fmt: skip
