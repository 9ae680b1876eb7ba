"""The anchor map message: layout + sensor kind and model + its mounting + IMU spec, so a
node starts from the network.

    {"sensor": "ccd" | "psd" | "lighthouse", "imu": {ImuSpec fields}, "imu_semantics": ...,
     "anchors": [{"id", "x", "y", "z", "freq_hz"?}, ...],
     "body_T_sensor": {"q_wxyz": [4], "t_m": [3]},          optional: identity
     "ccd": {"units": [{"ccd_in_m", "ccd_out_m", "lens_a_m", "lens_b_m": [3],
                        "pixel_pitch_m": float | null}, ...]},   optional: the paper's
     "psd_camera": {PsdCamera fields},                        optional: the paper's
     "lighthouse": {"stations": [{"id", "origin_m": [3], "rotation": [[3] x 3]}, ...],
                    "photodiodes_m": [[3], ...]},   a Lighthouse agent's (required)
     "time_offset": {"s": float, "estimate": bool},           optional: 0, not estimated
     "imu_lag_s": {"gyro": float, "accel": float},            optional: 0, 0
     "sensors": {"<kind>": {its section}, ...},                optional: the agent's other
                    sensor kinds (a UWB tag: lumenpose.sensors.uwb), each section read by its
                    kind (lumenpose.sensors.registry); "sensor" may name one of them
     "session": "..."}

``time_offset``: a reading stamped ``t`` was taken at ``t + s`` on the IMU's clock
(``FusionConfig.time_offset_s``); ``estimate``: the EKF estimates it from there
(``FusionConfig.estimate_time_offset``). ``|s| <= 0.1``. ``imu_lag_s``: a filtered IMU's
lag behind the motion, per sensor (``FusionConfig.imu_lag_gyro_s``, ``imu_lag_accel_s``),
each in ``[0, 0.1]``.

The same ``ccd`` / ``psd_camera`` objects make a sensor-model file (``--sensor-model FILE``).
A Lighthouse agent's ``anchors`` are its stations' origins (ids: station + 1); its sweeps
arrive with the stations' calibration removed (the Crazyflie's ``correctedAngle``), so the
map carries only their poses (``rotation``: station to world, rows) and the deck's
photodiodes in the sensor frame.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, fields

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors import registry
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix
from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS, ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor, Odiu
from lumenpose.sensors.lighthouse import BaseStation, LighthouseSystem
from lumenpose.sensors.psd import PsdCamera

from .codec import DecodeError


def map_doc(
    layout: Layout,
    sensor: str,
    imu: ImuSpec,
    imu_semantics: str,
    session: str | None = None,
    model: LinearCcdSensor | PsdCamera | None = None,
    body_R_sensor=None,
    body_t_sensor_m=None,
    time_offset_s: float = 0.0,
    estimate_time_offset: bool = False,
    lighthouse: LighthouseSystem | None = None,
    imu_lag_s: tuple[float, float] = (0.0, 0.0),
    sensors: dict | None = None,
) -> dict:
    """The map a publisher serves: its anchors, its optical sensor (and ``model``, if not the
    paper's), where it sits on the body (``body_R_sensor``, ``body_t_sensor_m``, if not the
    identity), its optical-IMU time offset (if not 0 or estimated), its IMU's noise and what
    its IMU samples mean (``interval_average`` or ``instantaneous``); ``session``: an id
    new on every start of the publisher (and every reboot of its device), so that a node
    knows when the agent's clock started again (:func:`new_session`); ``lighthouse``: a
    Lighthouse agent's stations and deck; ``imu_lag_s``: its IMU's (gyro, accelerometer) lag,
    if filtered; ``sensors``: its other sensor kinds' specs by name (``FusionConfig.sensors``),
    each written as its kind writes it (:func:`lumenpose.sensors.registry.specs_doc`)."""
    doc = {
        "sensor": sensor,
        "imu": asdict(imu),
        "imu_semantics": imu_semantics,
        "anchors": layout.entries(),
    }
    if model is not None:
        doc.update(sensor_model_doc(model))
    if lighthouse is not None:
        doc["lighthouse"] = lighthouse_doc(lighthouse)
    if body_R_sensor is not None or body_t_sensor_m is not None:
        R = np.eye(3) if body_R_sensor is None else np.asarray(body_R_sensor, float)
        t = np.zeros(3) if body_t_sensor_m is None else np.asarray(body_t_sensor_m, float)
        doc["body_T_sensor"] = {"q_wxyz": quat_wxyz(R).tolist(), "t_m": t.tolist()}
    if time_offset_s != 0.0 or estimate_time_offset:
        doc["time_offset"] = {"s": float(time_offset_s), "estimate": bool(estimate_time_offset)}
    if tuple(imu_lag_s) != (0.0, 0.0):
        doc["imu_lag_s"] = {"gyro": float(imu_lag_s[0]), "accel": float(imu_lag_s[1])}
    if sensors:
        doc["sensors"] = registry.specs_doc(sensors)
    if session is not None:
        doc["session"] = session
    return doc


def sensor_model_doc(model: LinearCcdSensor | PsdCamera) -> dict:
    """``{"ccd": ...}`` or ``{"psd_camera": ...}`` (module docstring)."""
    if isinstance(model, PsdCamera):
        return {"psd_camera": asdict(model)}
    units = [
        {"ccd_in_m": u.ccd_in.tolist(), "ccd_out_m": u.ccd_out.tolist(),
         "lens_a_m": u.lens_a.tolist(), "lens_b_m": u.lens_b.tolist(),
         "pixel_pitch_m": u.pixel_pitch_m}
        for u in model.units
    ]  # fmt: skip
    return {"ccd": {"units": units}}


def lighthouse_doc(system: LighthouseSystem) -> dict:
    """``{"stations": ..., "photodiodes_m": ...}`` (module docstring)."""
    stations = [{"id": int(k), "origin_m": st.origin_m.tolist(), "rotation": st.R.tolist()}
                for k, st in sorted(system.stations.items())]  # fmt: skip
    return {"stations": stations, "photodiodes_m": np.asarray(system.sensors_m).tolist()}


def lighthouse_from_doc(d) -> LighthouseSystem:
    """The :class:`LighthouseSystem` of a map's ``lighthouse`` object; ``ValueError`` /
    ``TypeError`` / ``KeyError`` on a malformed one (ids 0..15, origins within 100 m,
    rotations orthonormal to 1e-6, 1..32 photodiodes within 1 m)."""
    if not isinstance(d, dict):
        raise ValueError("a lighthouse agent needs a 'lighthouse' object (stations, photodiodes)")
    stations = {}
    for e in d["stations"]:
        i = e["id"]
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i <= 15 or i in stations:
            raise ValueError(f"station id {i!r} is not a new integer in 0..15")
        rows = e["rotation"]
        if not isinstance(rows, list) or len(rows) != 3:
            raise ValueError(f"station {i}: rotation must be 3 rows of 3 numbers")
        R = np.array([_vector(r, 3, f"station {i} rotation", 1.0 + 1e-6) for r in rows])
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"station {i}: rotation is not a rotation")
        stations[i] = BaseStation(_vector(e["origin_m"], 3, f"station {i} origin_m", 100.0), R)
    pd = d["photodiodes_m"]
    if not stations or not isinstance(pd, list) or not 1 <= len(pd) <= 32:
        raise ValueError("lighthouse: 1..16 stations and 1..32 photodiodes")
    return LighthouseSystem(stations, np.array([_vector(x, 3, "photodiode", 1.0) for x in pd]))


def _vector(v, n: int, what: str, limit: float) -> np.ndarray:
    if (
        not isinstance(v, list)
        or len(v) != n
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
    ):
        raise ValueError(f"{what} must be a list of {n} numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not (np.isfinite(a).all() and np.abs(a).max() <= limit):
        raise ValueError(f"{what} must be finite and within {limit:g}, got {v!r}")
    return a


def sensor_from_doc(doc: dict, sensor: str) -> LinearCcdSensor | PsdCamera:
    """The sensor model a map (or a sensor-model file) describes; the paper's without one.
    Raises ``ValueError`` / ``TypeError`` / ``GeometryError`` on a malformed one."""
    if sensor == "psd":
        d = doc.get("psd_camera")
        if d is None:
            return PsdCamera.paper()
        if not isinstance(d, dict) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in d.values()
        ):
            raise ValueError(f"psd_camera must map its fields to numbers, got {d!r}")
        return PsdCamera(**d)
    d = doc.get("ccd")
    if d is None:
        return LinearCcdSensor.paper()
    units = []
    for u in d["units"]:
        pitch = u.get("pixel_pitch_m")
        if pitch is not None and not (isinstance(pitch, (int, float)) and 0 < pitch < 1e-3):
            raise ValueError(f"pixel_pitch_m must be null or in (0, 1e-3) m, got {pitch!r}")
        pts = [_vector(u[k], 3, k, 1.0) for k in ("ccd_in_m", "ccd_out_m", "lens_a_m", "lens_b_m")]
        units.append(Odiu(*pts, pixel_pitch_m=pitch))
    return LinearCcdSensor(units)


def imu_from_doc(d: dict) -> ImuSpec:
    """An :class:`ImuSpec` from its fields (every one but ``name`` a non-negative number);
    ``TypeError`` / ``ValueError`` otherwise."""
    imu = ImuSpec(**d)
    for f in fields(imu):
        v = getattr(imu, f.name)
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        if f.name != "name" and not (number and np.isfinite(v) and v >= 0):
            raise ValueError(f"imu field {f.name} must be a non-negative number, got {v!r}")
    return imu


IMU_NAMES = ("bmi088", "adis16470")  # the datasheet specs ImuSpec names


def load_imu(name_or_path: str) -> ImuSpec:
    """A named IMU (:data:`IMU_NAMES`) or a JSON file of :class:`ImuSpec` fields (from its
    datasheet, or an Allan-variance fit); ``DecodeError`` naming the file otherwise."""
    if name_or_path in IMU_NAMES:
        return getattr(ImuSpec, name_or_path)()
    try:
        with open(name_or_path, encoding="utf-8") as f:
            return imu_from_doc(json.load(f))
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise DecodeError(f"{name_or_path}: not an IMU spec ({exc})") from None


def load_sensor_model(path, sensor: str) -> LinearCcdSensor | PsdCamera:
    """A sensor-model file (JSON: ``{"ccd": ...}`` or ``{"psd_camera": ...}``, module
    docstring) for a ``sensor`` agent; ``DecodeError`` naming the file if it is not one."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        key = "ccd" if sensor == "ccd" else "psd_camera"
        if not isinstance(doc, dict) or key not in doc:
            raise ValueError(f"no {key!r} object for a {sensor} sensor")
        return sensor_from_doc(doc, sensor)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, LumenposeError) as exc:
        raise DecodeError(f"{path}: not a sensor model ({exc})") from None


def mounting_from_doc(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(body_R_sensor, body_t_sensor_m)`` of a map: identity without ``body_T_sensor``.
    The quaternion must be unit to 1e-6; the offset within 10 m."""
    m = doc.get("body_T_sensor")
    if m is None:
        return np.eye(3), np.zeros(3)
    q = _vector(m["q_wxyz"], 4, "body_T_sensor.q_wxyz", 1.0 + 1e-6)
    if abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise ValueError(f"body_T_sensor.q_wxyz must be a unit quaternion, got {m['q_wxyz']!r}")
    return quat_wxyz_to_matrix(q), _vector(m["t_m"], 3, "body_T_sensor.t_m", 10.0)


#: the largest optical-IMU time offset a map (or a flag) may state, s
MAX_TIME_OFFSET_S = 0.1


def time_offset_from_doc(doc: dict) -> dict:
    """The ``FusionConfig`` fields of a map's ``time_offset`` (none without one)."""
    d = doc.get("time_offset")
    if d is None:
        return {}
    s, estimate = d.get("s", 0.0), d.get("estimate", False)
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not abs(s) <= MAX_TIME_OFFSET_S:
        raise ValueError(
            f"time_offset.s must be a number of seconds within {MAX_TIME_OFFSET_S:g}, got {s!r}"
        )
    if not isinstance(estimate, bool):
        raise ValueError(f"time_offset.estimate must be true or false, got {estimate!r}")
    return {"time_offset_s": float(s), "estimate_time_offset": estimate}


def imu_lag_from_doc(doc: dict) -> dict:
    """The ``FusionConfig`` fields of a map's ``imu_lag_s`` (none without one)."""
    d = doc.get("imu_lag_s")
    if d is None:
        return {}
    out = {}
    for name in ("gyro", "accel"):
        v = d.get(name, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 0.1:
            raise ValueError(f"imu_lag_s.{name} must be a number of seconds in [0, 0.1], got {v!r}")
        out[f"imu_lag_{name}_s"] = float(v)
    return out


def new_session() -> str:
    return os.urandom(6).hex()


#: anchors farther than this from the origin on any axis are refused (a room, not a planet)
ROOM_HALF_SIZE_M = 1000.0


def map_hash(doc: dict) -> str:
    """A short fingerprint of a map (16 hex digits of the SHA-256 of its canonical JSON,
    without its ``session``): two maps with the same hash are the same map."""
    body = {k: v for k, v in doc.items() if k != "session"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def load_map(path) -> dict:
    """An anchor map document from a JSON file (the body of an ``anchors`` message); raises
    ``DecodeError`` naming the file if it is not one (:func:`config_from_doc`)."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        config_from_doc(doc)
    except (json.JSONDecodeError, UnicodeDecodeError, DecodeError) as exc:
        raise DecodeError(f"{path}: not an anchor map: {exc}") from None
    return doc


def config_from_doc(doc: dict, room_half_size_m: float = ROOM_HALF_SIZE_M) -> FusionConfig:
    """The fusion configuration of a map; without ``imu_semantics``, instantaneous samples
    (what real IMUs and ROS ``sensor_msgs/Imu`` deliver). Raises ``DecodeError`` for a
    malformed map: missing fields, IMU fields that are not non-negative numbers, ids that
    are not integers in 1 .. 2^31 - 1, coordinates not finite or beyond
    ``room_half_size_m`` of the origin."""
    try:
        sensor = doc["sensor"]
        imu = imu_from_doc(doc["imu"])
        semantics = doc.get("imu_semantics", INSTANTANEOUS)
        if semantics not in IMU_SEMANTICS:
            raise ValueError(f"imu_semantics must be one of {IMU_SEMANTICS}, got {semantics!r}")
        a = doc["anchors"]
        for e in a:
            i = e["id"]
            if isinstance(i, bool) or not isinstance(i, (int, float)) or not 0 < i < 2**31:
                raise ValueError(f"anchor id {i!r} is not an integer in 1 .. 2^31 - 1")
            xyz = [e[c] for c in "xyz"]
            if any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in xyz):
                raise ValueError(f"anchor {i!r}: coordinates must be numbers, got {xyz!r}")
            if i != int(i) or not all(abs(c) <= room_half_size_m for c in xyz):
                raise ValueError(
                    f"anchor {i!r}: a non-integral id, or a coordinate not finite or beyond "
                    f"{room_half_size_m:g} m"
                )
        layout = Layout(
            np.array([e["id"] for e in a]),
            np.array([[e["x"], e["y"], e["z"]] for e in a], dtype=float),
            np.array([e.get("freq_hz", np.nan) for e in a], dtype=float),
        )
        sensors = registry.specs_from_doc(doc.get("sensors", {}))
        if sensor not in ("ccd", "psd", "lighthouse") and sensor not in sensors:
            known = sensor in registry.names()
            raise ValueError(f"sensor {sensor!r} has no section in 'sensors'" if known
                             else f"unknown sensor {sensor!r}")  # fmt: skip
        model = sensor_from_doc(doc, sensor) if sensor in ("ccd", "psd") else None
        system = lighthouse_from_doc(doc.get("lighthouse")) if sensor == "lighthouse" else None
        R_bs, t_bs = mounting_from_doc(doc)
        offset = time_offset_from_doc(doc) | imu_lag_from_doc(doc)
    except (KeyError, TypeError, ValueError, LumenposeError) as exc:
        raise DecodeError(f"anchors: malformed map ({exc})") from None
    return FusionConfig(
        sensors=sensors,
        layout=layout,
        imu=imu,
        ccd_sensor=model if sensor == "ccd" else None,
        psd_camera=model if sensor == "psd" else None,
        lighthouse=system,
        imu_semantics=semantics,
        body_R_sensor=R_bs,
        body_t_sensor_m=t_bs,
        **offset,
    )
