"""The anchor map message: layout + sensor kind + IMU spec, so a node starts from the network."""

from __future__ import annotations

from dataclasses import asdict, fields

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS, ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera

from .codec import DecodeError


def map_doc(layout: Layout, sensor: str, imu: ImuSpec, imu_semantics: str) -> dict:
    """The map a publisher serves: its anchors, its optical sensor, its IMU's noise and what
    its IMU samples mean (``interval_average`` or ``instantaneous``)."""
    return {
        "sensor": sensor,
        "imu": asdict(imu),
        "imu_semantics": imu_semantics,
        "anchors": layout.entries(),
    }


def config_from_doc(doc: dict) -> FusionConfig:
    """The fusion configuration of a map; without ``imu_semantics``, instantaneous samples
    (what real IMUs and ROS ``sensor_msgs/Imu`` deliver)."""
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
            if i != int(i) or not all(np.isfinite(float(e[c])) for c in "xyz"):
                raise ValueError(f"anchor {i!r}: a non-integral id or a non-finite coordinate")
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
