"""The anchor map message: layout + sensor kind + IMU spec, so a node starts from the network."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.imu import ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera

from .codec import DecodeError


def map_doc(layout: Layout, sensor: str, imu: ImuSpec) -> dict:
    return {"sensor": sensor, "imu": asdict(imu), "anchors": layout.entries()}


def config_from_doc(doc: dict) -> FusionConfig:
    try:
        sensor = doc["sensor"]
        imu = ImuSpec(**doc["imu"])
        a = doc["anchors"]
        layout = Layout(
            np.array([e["id"] for e in a]),
            np.array([[e["x"], e["y"], e["z"]] for e in a], dtype=float),
            np.array([e.get("freq_hz", np.nan) for e in a], dtype=float),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DecodeError(f"anchors: malformed map ({exc})") from None
    if sensor == "ccd":
        return FusionConfig(layout=layout, imu=imu, ccd_sensor=LinearCcdSensor.paper())
    if sensor == "psd":
        return FusionConfig(layout=layout, imu=imu, psd_camera=PsdCamera.paper())
    raise DecodeError(f"anchors: unknown sensor {sensor!r}")
