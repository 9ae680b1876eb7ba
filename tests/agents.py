"""Agents the tests describe by hand: one sensor in its paper's room."""

from __future__ import annotations

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.agent import SensorSetup
from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec
from lumenpose.sensors.layouts import ccd_paper_layout, psd_paper_layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera


def ccd_agent(imu_semantics: str = INSTANTANEOUS, spec=None, **setup) -> FusionConfig:
    """A BMI088 and the paper's CCD unit (``spec``) in the paper's room; ``setup``: the
    sensor's :class:`SensorSetup` fields (mounting, clock, noise scale)."""
    unit = SensorSetup("ccd", spec or LinearCcdSensor.paper(), **setup)
    return FusionConfig(ccd_paper_layout(), ImuSpec.bmi088(), (unit,), imu_semantics=imu_semantics)


def psd_agent(imu_semantics: str = INSTANTANEOUS, spec=None, **setup) -> FusionConfig:
    """A BMI088 and the paper's PSD camera (``spec``) under the paper's emitters."""
    cam = SensorSetup("psd", spec or PsdCamera.paper(), **setup)
    return FusionConfig(psd_paper_layout(), ImuSpec.bmi088(), (cam,), imu_semantics=imu_semantics)
