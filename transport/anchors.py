"""The anchor map message: layout + sensor kind + IMU spec, so a node starts from the network."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, fields

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS, ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera

from .codec import DecodeError


def map_doc(
    layout: Layout, sensor: str, imu: ImuSpec, imu_semantics: str, session: str | None = None
) -> dict:
    """The map a publisher serves: its anchors, its optical sensor, its IMU's noise and what
    its IMU samples mean (``interval_average`` or ``instantaneous``); ``session``: an id new
    on every start of the publisher (and every reboot of its device), so that a node knows
    when the agent's clock started again (:func:`new_session`)."""
    doc = {
        "sensor": sensor,
        "imu": asdict(imu),
        "imu_semantics": imu_semantics,
        "anchors": layout.entries(),
    }
    if session is not None:
        doc["session"] = session
    return doc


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
        imu = ImuSpec(**doc["imu"])
        for f in fields(imu):
            v = getattr(imu, f.name)
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            if f.name != "name" and not (number and np.isfinite(v) and v >= 0):
                raise ValueError(f"imu field {f.name} must be a non-negative number, got {v!r}")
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
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"anchors: malformed map ({exc})") from None
    if sensor == "ccd":
        return FusionConfig(
            layout=layout, imu=imu, ccd_sensor=LinearCcdSensor.paper(), imu_semantics=semantics
        )
    if sensor == "psd":
        return FusionConfig(
            layout=layout, imu=imu, psd_camera=PsdCamera.paper(), imu_semantics=semantics
        )
    raise DecodeError(f"anchors: unknown sensor {sensor!r}")
