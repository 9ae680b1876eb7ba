"""lumenpose: continuous 6-DoF pose from fixed LED anchors, fused with an IMU.

The repository's top-level folders install as three sub-packages, one arrow of
dependency between them (``sensors`` <- ``fusion`` <- ``transport``):

- :mod:`lumenpose.sensors`: sensor physics and simulation (numpy/scipy only);
- :mod:`lumenpose.fusion`: estimation - snapshot solvers, measurement models, the EKF and
  the GTSAM smoothers (no zenoh);
- :mod:`lumenpose.transport`: zenoh - wire codec, nodes, logs, the ``lumenpose`` command.

The main entry points are importable from here; each is loaded on first use, so that
``import lumenpose`` (and ``lumenpose --version``) stays cheap.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> the module that defines it
_ENTRY_POINTS = {
    "LinearCcdSensor": "lumenpose.sensors.lccd",
    "PsdCamera": "lumenpose.sensors.psd",
    "ImuSpec": "lumenpose.sensors.imu",
    "ImuSample": "lumenpose.sensors.records",
    "CcdDetection": "lumenpose.sensors.records",
    "PsdObservation": "lumenpose.sensors.records",
    "preset": "lumenpose.sensors.scenario",
    "simulate": "lumenpose.sensors.scenario",
    "FusionConfig": "lumenpose.fusion.config",
    "EkfEstimator": "lumenpose.fusion.ekf",
    "FixedLagEstimator": "lumenpose.fusion.graph",
    "BatchEstimator": "lumenpose.fusion.graph",
    "EstimatedTrajectory": "lumenpose.fusion.results",
    "LumenposeError": "lumenpose.sensors.errors",
}

__all__ = ["__version__", *_ENTRY_POINTS]


def __getattr__(name: str):
    module = _ENTRY_POINTS.get(name)
    if module is None:
        raise AttributeError(f"module 'lumenpose' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
