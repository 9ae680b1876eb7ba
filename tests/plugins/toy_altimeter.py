"""A toy sensor kind outside the package, loaded through the ``lumenpose.sensors`` entry
point group (tests/integration/test_plugin.py): a barometric altimeter reading the body's
height ``z = p_z + n`` at 50 Hz. Both its sides in one module, as a plugin may have them:
the physical (record, wire body, map section, simulator) and the estimator (EKF row,
GTSAM factor). Nothing else in lumenpose knows of it."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from lumenpose.fusion.models.base import EkfRows, MeasurementModel
from lumenpose.fusion.models.registry import register as register_model
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.registry import SensorKind, register

NAME = "altimeter"


@dataclass(frozen=True)
class Altitude:
    t_s: float
    z_m: float
    sigma_m: float


@dataclass(frozen=True)
class Altimeter:
    rate_hz: float = 50.0
    sigma_m: float = 0.005


_WIRE = struct.Struct("<ddd")


def _decode(body) -> Altitude:
    if len(body) != _WIRE.size:
        raise InputError(f"body is {len(body)} bytes, expected {_WIRE.size}")
    t, z, s = _WIRE.unpack(body)
    if not (math.isfinite(t) and math.isfinite(z) and s > 0):
        raise InputError("non-finite value or sigma not positive")
    return Altitude(t, z, s)


def _simulate(trajectory, setup, rng, duration_s: float) -> list[Altitude]:
    spec: Altimeter = setup.spec
    ts = np.arange(1, int(duration_s * spec.rate_hz) + 1) / spec.rate_hz
    return [Altitude(float(t), float(trajectory.state(t).p_m[2] + rng.normal(0, spec.sigma_m)),
                     spec.sigma_m) for t in ts]  # fmt: skip


register(SensorKind(
    NAME, Altitude, 200, lambda r: _WIRE.pack(r.t_s, r.z_m, r.sigma_m), _decode,
    spec_from_doc=lambda d: Altimeter(**(d or {})), spec_doc=lambda s: {"rate_hz": s.rate_hz,
                                                                 "sigma_m": s.sigma_m},
    simulate=_simulate, default_spec=lambda center: Altimeter(), summary="toy altimeter",
))  # fmt: skip


@register_model
class AltitudeModel(MeasurementModel):
    record_type = Altitude
    kind = NAME
    dof = 1
    anchor_block = False

    def __init__(self, config):
        self.robust_k = config.robust_k

    @classmethod
    def of(cls, config):
        return cls(config) if config.sensor(NAME) is not None else None

    def check(self, rec) -> None:
        pass

    def anchor_ids(self, rec) -> list:
        return []

    def readings(self, rec) -> int:
        return 1

    def ekf_rows(self, rec, R, t, anchors=None) -> EkfRows:
        def rows(R1, t1):  # d p_z / d[w, v] = [0, e_z^T R]
            return np.array([t1[2]]), np.concatenate([np.zeros(3), R1[2]])[None, :]

        h, H = rows(R, t)
        z, R_n = np.array([rec.z_m]), np.array([[rec.sigma_m**2]])
        ok, items = np.array([True]), np.zeros(1, np.int64)
        return EkfRows(z, h, H, R_n, ok, [(NAME, 0)], 1, items, 1, rows)

    def factors(self, rec, pose_key, anchor_key, accepted=None, noise_scale=1.0, at=None):
        import gtsam

        if accepted is not None and not accepted[0]:
            return []
        noise = gtsam.noiseModel.Isotropic.Sigma(1, rec.sigma_m * math.sqrt(noise_scale))

        def error(this, values, H):
            pose = values.atPose3(pose_key)
            if H is not None:
                H[0] = np.concatenate([np.zeros(3), pose.rotation().matrix()[2]])[None, :]
            return np.array([pose.translation()[2] - rec.z_m])

        return [gtsam.CustomFactor(noise, [pose_key], error)]
