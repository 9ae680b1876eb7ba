"""The agent document: one schema for the anchor map a publisher serves (JSON, the body of
``<agent>/anchors``) and the ``[agent]`` table of a configuration file (TOML,
:mod:`.configfile`; ``docs/configuration.md``)::

    {"version": 2,
     "imu": "bmi088" | {ImuSpec fields},        a datasheet's name, or its noise figures
     "imu_semantics": "instantaneous" | "interval_average",     optional: instantaneous
     "imu_lag_s": {"gyro": s, "accel": s},                       optional: 0, 0
     "anchors": [{"id", "x", "y", "z", "freq_hz"?}, ...],        the LED anchors (may be [])
     "sensors": [                                                one per kind, main first
        {"kind": "ccd" | "psd" | "lighthouse" | "uwb" | a plugin's,
         "spec": {...},              the kind's own (lumenpose.sensors.registry); optional
                                     where it has a default (the papers' CCD and PSD)
         "body_T_sensor": {"q_wxyz": [4] | "rpy_deg": [3], "t_m": [3]},  optional: identity
         "time_offset_s": s,         a reading stamped t was taken at t + s (IMU clock)
         "estimate_time_offset": bool,       the EKF estimates it (one sensor at most)
         "noise_scale": >= 1,        the readings' true variance / their stated one
         "mounting_sigma_rad": rad, "mounting_sigma_m": m},  optional: 0 (stated); above
                                     zero, the EKF estimates body_T_sensor from that prior
        ...],
     "tuning": {field: value, ...},  a map's, optional: the estimators' tuning its source
                                     states (lumenpose.fusion.config.TUNING fields; a
                                     Crazyflie log's IMU gaps, its lost and iterate
                                     sigmas); a node's own [tuning] and flags override it
     "session": "..."}               a map's: new on every start of its publisher

``rpy_deg``: roll, pitch, yaw about the fixed x, y, z axes (URDF's ``rpy``), degrees.
A Lighthouse agent's ``anchors`` are its stations' origins (ids: station + 1); its sweeps
arrive with the stations' calibration removed (the Crazyflie's ``correctedAngle``), so its
spec carries only their poses and the deck's photodiodes in the sensor frame.

Version 1 documents (``"sensor": kind`` naming one main sensor, its spec in a top-level
``ccd`` / ``psd_camera`` / ``lighthouse`` object, one ``body_T_sensor`` and
``time_offset``, the other kinds in a ``sensors`` object by name) are still read
(:func:`upgrade`): the logs written before version 2 stay readable.

Every error names the field, as a path into the document (``sensors[1].body_T_sensor.t_m``).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, fields

import numpy as np

from lumenpose.fusion.config import TUNING, FusionConfig, check_tuning
from lumenpose.sensors import registry
from lumenpose.sensors._check import doc_vector
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix
from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS, ImuSpec
from lumenpose.sensors.layouts import Layout

from .codec import DecodeError

#: the schema's version (module docstring); 1: before agents carried several sensors
VERSION = 2

#: anchors farther than this from the origin on any axis are refused (a room, not a planet)
ROOM_HALF_SIZE_M = 1000.0

IMU_NAMES = ("bmi088", "adis16470")  # the datasheet specs ImuSpec names

#: a sensor entry's scalar fields, SensorSetup's own names
_SETUP_SCALARS = ("time_offset_s", "estimate_time_offset", "noise_scale", "mounting_sigma_rad",
                  "mounting_sigma_m")  # fmt: skip
_SENSOR_FIELDS = ("kind", "spec", "body_T_sensor", *_SETUP_SCALARS)
#: the estimators' tuning as FusionConfig has it by default (a map states what differs)
_TUNING_DEFAULTS = {f.name: f.default for f in fields(FusionConfig) if f.name in TUNING}
_TOP_FIELDS = ("version", "imu", "imu_semantics", "imu_lag_s", "anchors", "sensors", "tuning",
               "session")  # fmt: skip


# -- writing -----------------------------------------------------------------------------
def agent_doc(config: FusionConfig) -> dict:
    """The agent a configuration describes, as a version-2 document (module docstring):
    its IMU, anchors and sensors; not the estimators' tuning."""
    doc = {
        "version": VERSION,
        "imu": asdict(config.imu),
        "imu_semantics": config.imu_semantics,
        "anchors": config.layout.entries(),
        "sensors": [sensor_doc(s) for s in config.sensors],
    }
    if (config.imu_lag_gyro_s, config.imu_lag_accel_s) != (0.0, 0.0):
        doc["imu_lag_s"] = {"gyro": config.imu_lag_gyro_s, "accel": config.imu_lag_accel_s}
    return doc


def map_doc(config: FusionConfig, session: str | None = None) -> dict:
    """The anchor map a publisher serves: :func:`agent_doc`, the tuning of ``config`` that
    is not the default (what the source knows of its own stream and geometry: a node
    runs on it unless its own tuning says otherwise) and its ``session``, an id new on
    every start of the publisher (and every reboot of its device), so that a node knows
    when the agent's clock started again (:func:`new_session`)."""
    doc = agent_doc(config)
    stated = {k: v for k, v in config.tuning().items() if v != _TUNING_DEFAULTS[k]}
    if stated:
        doc["tuning"] = stated
    if session is not None:
        doc["session"] = session
    return doc


def sensor_doc(s: SensorSetup) -> dict:
    """One entry of ``sensors`` (only what differs from the defaults)."""
    d: dict = {"kind": s.kind}
    spec = registry.spec_doc(s.kind, s.spec)
    if spec is not None:
        d["spec"] = spec
    if not s.mounting.is_identity:
        d["body_T_sensor"] = mounting_doc(s.mounting)
    default = SensorSetup(s.kind)
    for k in _SETUP_SCALARS:
        if getattr(s, k) != getattr(default, k):
            d[k] = getattr(s, k)
    return d


def mounting_doc(m: Mounting) -> dict:
    return {"q_wxyz": quat_wxyz(m.R).tolist(), "t_m": m.t_m.tolist()}


# -- reading -----------------------------------------------------------------------------
def config_from_doc(
    doc: dict, room_half_size_m: float = ROOM_HALF_SIZE_M, tuning: dict | None = None
) -> FusionConfig:
    """The fusion configuration of an agent document (version 1 or 2) and ``tuning`` (the
    estimators' fields, :data:`lumenpose.fusion.config.TUNING`). Raises ``DecodeError``
    naming the field for a malformed one: missing fields, IMU fields that are not
    non-negative numbers, ids that are not integers in 1 .. 2^31 - 1, coordinates not
    finite or beyond ``room_half_size_m`` of the origin, a sensor its kind cannot read."""
    try:
        doc = upgrade(doc)
        unknown = set(doc) - set(_TOP_FIELDS)
        if unknown:
            raise _Field("", f"unknown field(s) {', '.join(sorted(unknown))}")
        imu = _at("imu", imu_from_doc, doc["imu"])
        semantics = doc.get("imu_semantics", INSTANTANEOUS)
        if semantics not in IMU_SEMANTICS:
            raise _Field("imu_semantics", f"must be one of {IMU_SEMANTICS}, got {semantics!r}")
        layout = _at("anchors", _layout, doc["anchors"], room_half_size_m)
        lag = _at("imu_lag_s", _imu_lag, doc.get("imu_lag_s", {}))
        entries = doc["sensors"]
        if not isinstance(entries, list) or not entries:
            raise _Field("sensors", "must be a non-empty list of sensors")
        setups = tuple(_at(f"sensors[{i}]", setup_from_doc, e) for i, e in enumerate(entries))
        stated = check_tuning(doc.get("tuning", {}))  # (InputError: "tuning.<field> ...")
        return FusionConfig(layout=layout, imu=imu, sensors=setups, imu_semantics=semantics,
                            **lag, **{**stated, **(tuning or {})})  # fmt: skip
    except _Field as exc:
        raise DecodeError(f"anchors: malformed map ({exc})") from None
    except KeyError as exc:
        raise DecodeError(f"anchors: malformed map (missing field {exc})") from None
    except (TypeError, ValueError, LumenposeError) as exc:
        raise DecodeError(f"anchors: malformed map ({exc})") from None


class _Field(ValueError):
    """A field's error; ``str``: ``path: message``."""

    def __init__(self, path: str, message: str):
        super().__init__(f"{path}: {message}" if path else message)
        self.path, self.message = path, message


def _at(path: str, parse, value, *args):
    """``parse(value, *args)``, its errors prefixed with the field's ``path``."""
    try:
        return parse(value, *args)
    except _Field as exc:
        raise _Field(f"{path}.{exc.path}" if exc.path else path, exc.message) from None
    except KeyError as exc:
        raise _Field(path, f"missing field {exc}") from None
    except (TypeError, ValueError, LumenposeError) as exc:
        raise _Field(path, str(exc)) from None


def setup_from_doc(e) -> SensorSetup:
    """One entry of ``sensors`` (module docstring)."""
    if not isinstance(e, dict):
        raise ValueError("a sensor must be a table with its kind")
    unknown = set(e) - set(_SENSOR_FIELDS)
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(sorted(unknown))}")
    kind = e["kind"]
    if kind not in registry.names():
        raise _Field("kind", f"unknown sensor kind {kind!r} (known: {', '.join(registry.names())})")
    spec = _at("spec", lambda d: registry.spec_from_doc(kind, d), e.get("spec"))
    mounting = _at("body_T_sensor", mounting_from_doc, e.get("body_T_sensor"))
    kw = {k: e[k] for k in _SETUP_SCALARS if k in e}
    try:
        return SensorSetup(kind, spec, mounting, **kw)
    except LumenposeError as exc:  # SensorSetup's messages begin with the field's name
        msg = str(exc)
        k = next((k for k in kw if msg.startswith(f"{k} ")), "")
        raise _Field(k, msg.removeprefix(f"{k} ")) from None


def mounting_from_doc(m) -> Mounting:
    """``body_T_sensor``: ``q_wxyz`` (unit to 1e-6) or ``rpy_deg``, and ``t_m`` (within
    10 m); identity without one."""
    if m is None:
        return Mounting()
    if not isinstance(m, dict):
        raise ValueError("must be a table: q_wxyz or rpy_deg, and t_m")
    unknown = set(m) - {"q_wxyz", "rpy_deg", "t_m"}
    if unknown or ("q_wxyz" in m and "rpy_deg" in m):
        raise ValueError(
            f"takes q_wxyz or rpy_deg (one of them) and t_m, got {', '.join(sorted(m))}"
        )
    R = np.eye(3)
    if "q_wxyz" in m:
        q = _at("q_wxyz", doc_vector, m["q_wxyz"], 4, "q_wxyz", 1.0 + 1e-6)
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise _Field("q_wxyz", f"must be a unit quaternion, got {m['q_wxyz']!r}")
        R = quat_wxyz_to_matrix(q)
    elif "rpy_deg" in m:
        from scipy.spatial.transform import Rotation

        rpy = _at("rpy_deg", doc_vector, m["rpy_deg"], 3, "rpy_deg", 360.0)
        R = Rotation.from_euler("xyz", rpy, degrees=True).as_matrix()
    t = _at("t_m", doc_vector, m.get("t_m", [0.0, 0.0, 0.0]), 3, "t_m", 10.0)
    return Mounting(R, t)


def imu_from_doc(d) -> ImuSpec:
    """A named IMU (:data:`IMU_NAMES`) or an :class:`ImuSpec` from its fields (every one
    but ``name`` a non-negative number); ``TypeError`` / ``ValueError`` otherwise."""
    if isinstance(d, str):
        if d not in IMU_NAMES:
            raise ValueError(f"{d!r} is not a known IMU ({', '.join(IMU_NAMES)})")
        return getattr(ImuSpec, d)()
    if not isinstance(d, dict):
        raise ValueError(f"must be a name ({', '.join(IMU_NAMES)}) or a table of its fields")
    imu = ImuSpec(**d)
    for f in fields(imu):
        v = getattr(imu, f.name)
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        if f.name != "name" and not (number and np.isfinite(v) and v >= 0):
            raise ValueError(f"imu field {f.name} must be a non-negative number, got {v!r}")
    return imu


def _layout(a, room_half_size_m: float) -> Layout:
    if not isinstance(a, list):
        raise ValueError("must be a list of {id, x, y, z}")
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
    return Layout(
        np.array([e["id"] for e in a], dtype=np.int64),
        np.array([[e["x"], e["y"], e["z"]] for e in a], dtype=float).reshape(-1, 3),
        np.array([e.get("freq_hz", np.nan) for e in a], dtype=float),
    )


def _imu_lag(d) -> dict:
    """The ``FusionConfig`` fields of ``imu_lag_s`` (each in ``[0, 0.1]`` s)."""
    if not isinstance(d, dict) or set(d) - {"gyro", "accel"}:
        raise ValueError("must be a table of gyro and accel lags, s")
    out = {}
    for name in ("gyro", "accel"):
        v = d.get(name, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 0.1:
            raise _Field(name, f"must be a number of seconds in [0, 0.1], got {v!r}")
        out[f"imu_lag_{name}_s"] = float(v)
    return out


# -- version 1 -----------------------------------------------------------------------------
_V1_SPEC = {"ccd": "ccd", "psd": "psd_camera", "lighthouse": "lighthouse"}


def upgrade(doc: dict) -> dict:
    """A version-1 document (``sensor``, no ``version``) as version 2 (module docstring);
    a version-2 one as it is."""
    if not isinstance(doc, dict):
        raise ValueError("an agent document must be an object")
    if "version" in doc or "sensor" not in doc:  # a file's [agent] may leave it out
        if doc.get("version", VERSION) != VERSION:
            raise _Field("version", f"{doc['version']!r} is not a version this reads ({VERSION})")
        return doc
    main = doc["sensor"]
    others = doc.get("sensors", {})
    if not isinstance(others, dict):
        raise _Field("sensors", "must be an object of sensor sections (version 1)")
    first: dict = {"kind": main}
    if main in _V1_SPEC and _V1_SPEC[main] in doc:
        first["spec"] = doc[_V1_SPEC[main]]
    elif main in others:
        first["spec"] = others[main]
    elif main not in _V1_SPEC:
        known = main in registry.names()
        raise ValueError(f"sensor {main!r} has no section in 'sensors'" if known
                         else f"unknown sensor {main!r}")  # fmt: skip
    if isinstance(first.get("spec"), dict) and main == "ccd":  # v1 wrote null pitches
        first["spec"] = {"units": [{k: v for k, v in u.items() if v is not None}
                                   for u in first["spec"]["units"]]}  # fmt: skip
    if "body_T_sensor" in doc:
        first["body_T_sensor"] = doc["body_T_sensor"]
    offset = doc.get("time_offset")
    if offset is not None:
        if not isinstance(offset, dict):
            raise _Field("time_offset", "must be an object {s, estimate}")
        first["time_offset_s"] = offset.get("s", 0.0)
        first["estimate_time_offset"] = offset.get("estimate", False)
    sensors = [first]
    for name, section in others.items():
        if name == main:
            continue
        e: dict = {"kind": name, "spec": section}
        if name == "uwb" and isinstance(section, dict) and "body_t_tag_m" in section:
            section = dict(section)  # v1: the tag's lever arm in its section
            e = {"kind": name, "body_T_sensor": {"t_m": section.pop("body_t_tag_m")},
                 "spec": section}  # fmt: skip
        sensors.append(e)
    out = {k: doc[k] for k in ("imu", "imu_semantics", "imu_lag_s", "anchors", "session")
           if k in doc}  # fmt: skip
    return {"version": VERSION, **out, "sensors": sensors}


# -- files, IMU specs, sessions ----------------------------------------------------------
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


#: a sensor-model file's object for each kind that has one (``--sensor-model FILE``)
SENSOR_MODEL_KEYS = {"ccd": "ccd", "psd": "psd_camera"}


def load_sensor_model(path, sensor: str):
    """A sensor-model file (JSON: ``{"ccd": spec}`` or ``{"psd_camera": spec}``, the spec
    as in the document's ``sensors[].spec``) for a ``sensor`` agent; ``DecodeError``
    naming the file if it is not one."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        key = SENSOR_MODEL_KEYS[sensor]
        if not isinstance(doc, dict) or key not in doc:
            raise ValueError(f"no {key!r} object for a {sensor} sensor")
        return _at(key, lambda d: registry.spec_from_doc(sensor, d), doc[key])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, LumenposeError) as exc:
        raise DecodeError(f"{path}: not a sensor model ({exc})") from None


def new_session() -> str:
    return os.urandom(6).hex()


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
