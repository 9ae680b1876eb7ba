"""One UWB two-way-ranging exchange: the tag's range to one known anchor.

With the tag at ``t_tag`` in the body frame (its sensor's mounting), the body at
``(R, p)``, the anchor at ``x_a`` and the system's range bias ``b``
(:mod:`lumenpose.sensors.uwb`)::

    q = p + R t_tag,   d = q - x_a,   h = ||d|| + b,   u = d / ||d||

and with GTSAM's right-hand perturbation ``(R Exp(w), p + R v)``, ``q`` moves by
``R v - R [t_tag]x w``, so the row is::

    dh / d[w, v] = [ -u^T R [t_tag]x ,  u^T R ]            dh / dx_a = -u^T

(the Crazyflie's ``mm_distance.c`` is the same row with ``t_tag = 0``, in its own error
state). The reading noise is the exchange's stated sigma. A non-line-of-sight exchange
reads long, by many sigmas: the EKF's gate refuses it, and the graphs weigh it down with
their robust kernel (Cauchy, ``robust_k``) - ``gtsam.RangeFactorWithTransform3D`` on the
measured range less the bias, the anchor a ``Point3`` of its own (symbol ``u``) so that a
UWB anchor never shares a variable with an LED anchor of the same id.
"""

from __future__ import annotations

import numpy as np

from lumenpose.sensors.frames import skew
from lumenpose.sensors.uwb import UwbRange, UwbSystem

from ..errors import UnknownAnchorError
from .base import EkfRows, MeasurementModel
from .chain import robust_noise
from .registry import register


def predict(bias_m: float, t_tag, R, p, x_a):
    """``(h, H (6,), H_anchor (3,))``: the predicted range (bias included) from a tag at
    ``t_tag`` on the body at pose ``(R, p)`` to an anchor at ``x_a``, and its rows (module
    docstring)."""
    d = p + R @ t_tag - x_a
    r = float(np.linalg.norm(d))
    u = d / max(r, 1e-12)
    uR = u @ R
    H = np.concatenate([-uR @ skew(t_tag), uR])
    return r + bias_m, H, -u


@register
class UwbRangeModel(MeasurementModel):
    """Everything the estimators need of a :class:`UwbRange`: one row, one factor. A range
    does not fix an attitude: the filter starts from another sensor (``starts = False``)."""

    record_type = UwbRange
    kind = "uwb"
    dof = 1
    anchor_block = False  # its anchors are its own (the EKF refines the LED anchors only)

    def __init__(self, config):
        import gtsam

        self.setup = setup = config.require("uwb")
        self.system: UwbSystem = setup.spec
        self.positions = self.system.anchors.positions_by_id()
        self.anchor_sigma_m = 0.0
        self.robust_k = config.robust_k
        self.R_bs, self.t_bs = np.eye(3), setup.mounting.t_m  # a tag: a point, no attitude
        self.body_P_sensor = gtsam.Pose3(gtsam.Rot3(), self.t_bs)
        # a known anchor pinned a thousand times tighter than a range: tighter (the LED
        # anchors' 1 um floor) leaves the graphs' Hessian needlessly ill-conditioned
        pin = max(config.anchor_sigma_floor_m, 1e-3 * self.system.sigma_m)
        self.anchor_noise = gtsam.noiseModel.Isotropic.Sigma(3, pin)

    @classmethod
    def of(cls, config) -> UwbRangeModel | None:
        return cls(config) if config.sensor("uwb") is not None else None

    def check(self, rec: UwbRange) -> None:
        if rec.anchor_id not in self.positions:
            raise UnknownAnchorError(f"UWB anchor {rec.anchor_id} is not in the system")

    def anchor_ids(self, rec: UwbRange) -> list[int]:
        return [rec.anchor_id]

    def readings(self, rec: UwbRange) -> int:
        return 1

    def ekf_rows(self, rec: UwbRange, R, t, anchors: dict | None = None) -> EkfRows:
        x_a = self.positions[rec.anchor_id]
        b, t_tag = self.system.bias_m, self.t_bs
        h, H, _ = predict(b, t_tag, R, t, x_a)

        def repredict(R1, t1):
            h1, H1, _ = predict(b, t_tag, R1, t1, x_a)
            return np.array([h1]), H1[None, :]

        tag = t + R @ self.t_bs
        return EkfRows(
            z=np.array([rec.range_m]), h=np.array([h]), H=H[None, :],
            R=np.array([[rec.sigma_m**2]]),
            usable=np.array([np.linalg.norm(tag - x_a) > 1e-3]),
            keys=[("uwb", rec.anchor_id)], dof=1, items=np.zeros(1, np.int64), n_items=1,
            repredict=repredict,
        )  # fmt: skip

    def factors(self, rec: UwbRange, pose_key: int, anchor_key, accepted=None,
                noise_scale=1.0, at=None) -> list:  # fmt: skip
        """``RangeFactorWithTransform3D`` on ``range - bias``, sigma ``sqrt(noise_scale)``
        times the stated one, in the robust kernel."""
        import gtsam

        if accepted is not None and not accepted[0]:
            return []
        sigma = rec.sigma_m * float(np.sqrt(noise_scale))
        noise = robust_noise(gtsam.noiseModel.Isotropic.Sigma(1, sigma), self.robust_k)
        return [gtsam.RangeFactorWithTransform3D(
            pose_key, anchor_key(rec.anchor_id), rec.range_m - self.system.bias_m, noise,
            self.body_P_sensor,
        )]  # fmt: skip

    def anchor_symbol(self, anchor_id: int) -> int:
        import gtsam

        return gtsam.symbol("u", anchor_id)
