"""What every measurement model gives the estimators, and the one registry.

A model object (one per sensor, built from the :class:`~lumenpose.fusion.config.FusionConfig`)
owns everything about its records, as a Crazyflie ``mm_*.c`` file does:

- ``check(record)``: the record against the config (``InputError``, ``UnknownAnchorError``);
- ``anchor_ids(record)``: the anchors it observes; ``readings(record)``: its scalar readings;
- ``ekf_rows(record, R, t)``: the EKF's rows :class:`EkfRows` at body pose ``(R, t)``
  (a CCD or PSD model takes ``anchors``, the positions as the EKF refines them);
- ``factors(record, pose_key, anchor_key, accepted, noise_scale, at)``: its GTSAM factors
  (``at``: the body pose of the initial value, for a model whose weight depends on it;
  ``anchor_key(anchor_id) -> key`` of the anchor's variable);
- ``anchor_symbol(anchor_id)``, ``anchor_value(anchor_id)``, ``anchor_prior(key, anchor_id)``:
  that variable (a CCD or PSD anchor: a ``Point3``; a Lighthouse station: a ``Pose3``).

- ``starts`` and ``snapshots(records, ctx)``: the sensor poses a window of its records fits
  alone (:class:`Snapshot`), from which the start-up graph starts the filter; a model that
  cannot start it (``starts = False``: a range, an altitude) waits for one that can.

The EKF and the graphs look the model up by record type (:func:`models_for`) and know
nothing else of the sensor: a new sensor is a model module that registers itself
(:mod:`~lumenpose.fusion.models.registry`) beside its kind's physical module
(:mod:`lumenpose.sensors.registry`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import UnknownAnchorError


@dataclass(slots=True)
class EkfRows:
    """The linearised measurement of one record: ``z - h = H dx_pose + n``, ``n ~ N(0, R)``.

    The rows come in ``blocks`` of ``dof`` rows (a CCD unit: 1, a PSD emitter: 2), each
    gated on its own; ``items[b]`` is block ``b``'s index among the record's ``n_items``
    readings (the EKF's accepted mask has one entry per item)."""

    z: np.ndarray  # (m,) measured
    h: np.ndarray  # (m,) predicted
    H: np.ndarray  # (m, 6) w.r.t. the body pose [omega, v]
    R: np.ndarray  # (m, m) noise: reading noise + the anchor's survey error (correlated)
    usable: np.ndarray  # (blocks,) bool: in front of the sensor, prediction finite
    keys: list  # (blocks,) status keys, e.g. ("ccd", anchor_id)
    dof: int
    items: np.ndarray  # (blocks,) int
    n_items: int
    #: ``(R, t) -> (h, H)``: the same rows predicted at another pose (iterated update)
    repredict: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    #: (m, 3) each row's derivative by its block's anchor position (world; the anchor is
    #: ``keys[b][1]``): the rows in the anchor's states, when the EKF refines them
    H_anchor: np.ndarray | None = None


@dataclass(frozen=True)
class Snapshot:
    """A sensor pose that a window of one kind's records fits alone."""

    R: np.ndarray  # world_R_sensor
    t: np.ndarray
    cost: float  # the snapshot's whitened squared residual
    n: int  # its scalar readings
    covariance: np.ndarray  # (6, 6) in the sensor's [omega, v] tangent, as stated


@dataclass(frozen=True)
class SnapshotContext:
    """What the start-up gives a snapshot solver: the world's up axis in the body frame
    (None: no IMU), the start-up prior's motion sigmas (rad, m), how many hypotheses it
    keeps and the outlier threshold (x the residuals' robust scale)."""

    up: np.ndarray | None
    motion_sigmas: tuple[float, float]
    max_hypotheses: int
    outlier_sigma: float


class MeasurementModel:
    """What every model shares: its sensor's setup (``setup``: spec, mounting, time offset,
    noise scale: :class:`lumenpose.sensors.agent.SensorSetup`), the anchors' positions and
    survey sigma, the mounting on the body (``R_bs``, ``t_bs``: ``body_T_sensor``) and the
    graphs' robust kernel. A subclass
    sets ``record_type``, ``kind`` and ``dof`` and implements the methods above."""

    record_type: type
    kind: str
    dof: int  # rows per gated block (EkfRows.dof)
    starts = False  # its records alone can start the filter (``snapshots``)
    #: its rows carry ``H_anchor`` in the layout's anchors (the EKF's anchors block refines
    #: them); False: its landmarks are its own (Lighthouse stations, UWB anchors)
    anchor_block = True

    def __init__(self, config):
        import gtsam

        self.setup = setup = config.require(self.kind)  # its spec, mounting, clock, noise
        self.positions = config.layout.positions_by_id()
        self.anchor_sigma_m = config.anchor_sigma_m
        self.R_bs, self.t_bs = setup.mounting.R, setup.mounting.t_m
        self.body_P_sensor = gtsam.Pose3(gtsam.Rot3(self.R_bs), self.t_bs)
        self.robust_k = config.robust_k
        sigma = max(config.anchor_sigma_m, config.anchor_sigma_floor_m)
        self.anchor_noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)

    @classmethod
    def of(cls, config) -> MeasurementModel | None:
        """The model for ``config``, or None if it has no such sensor."""
        raise NotImplementedError

    def snapshots(self, records: list, ctx: SnapshotContext) -> list[Snapshot]:
        """The sensor poses ``records`` fit as a snapshot (``starts`` models only)."""
        raise NotImplementedError(f"the {self.kind} sensor cannot start the filter")

    # -- the anchor's variable in the graphs: a Point3 pinned by its survey sigma --------
    def anchor_symbol(self, anchor_id: int) -> int:
        from gtsam.symbol_shorthand import L

        return L(anchor_id)

    def anchor_value(self, anchor_id: int):
        return self.positions[anchor_id]

    def anchor_extras(self, anchor_id: int) -> list:
        """``(key, value, prior factor)`` of the variables an anchor brings beside its own
        (a Lighthouse station's sweep calibration); none by default."""
        return []

    def anchor_prior(self, key: int, anchor_id: int):
        """``PriorFactorPoint3`` at the surveyed position, sigma ``max(anchor_sigma_m,
        anchor_sigma_floor_m)``."""
        import gtsam

        return gtsam.PriorFactorPoint3(key, self.positions[anchor_id], self.anchor_noise)


def anchor_covariance(H_anchor: np.ndarray, sigma_m: float) -> np.ndarray:
    """The rows' covariance from the anchor's survey error ``sigma_m`` per coordinate:
    ``sigma^2 H_a H_a^T`` (the rows of one anchor are correlated through it)."""
    if sigma_m == 0.0:
        return np.zeros((len(H_anchor), len(H_anchor)))
    return (sigma_m * sigma_m) * (H_anchor @ H_anchor.T)


def check_anchors(ids, positions: dict) -> None:
    for i in ids:
        if i not in positions:
            raise UnknownAnchorError(f"anchor id {i} is not in the layout")


def models_for(config) -> dict:
    """``{record type: model}`` for the sensors ``config`` has, in the registry's order."""
    from .registry import model_classes

    out = {}
    for cls in model_classes():
        model = cls.of(config)
        if model is not None:
            out[cls.record_type] = model
    return out
