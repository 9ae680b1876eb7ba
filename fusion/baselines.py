"""Baselines that every accuracy table shows beside the estimators.

- :func:`sequential_snapshot`: what the papers' methods give on a moving agent. CCD: at each
  detection, the latest detection of every anchor read by >= 3 units within the last
  ``window_s`` (one LED cycle), triangulated and registered by the Rodrigues transform
  (seed 000) once >= 3 distinct anchors are at hand. PSD: PnP on each emitter's latest
  impact point within ``window_s`` once >= 4 emitters are at hand (seed 001 Sec. 3.3).
- :func:`dead_reckoning`: the IMU alone from the same start.
"""

from __future__ import annotations

import gtsam
import numpy as np

from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation

from .config import FusionConfig
from .errors import DegenerateGeometryError
from .imu import preintegration_params
from .results import EstimatedTrajectory
from .snapshot import ccd_two_stage, pnp
from .startup import InitialState


def sequential_snapshot(
    config: FusionConfig, records, window_s: float = 0.1, method: str = "rodrigues"
) -> EstimatedTrajectory:
    latest: dict[int, tuple[float, np.ndarray]] = {}
    out = EstimatedTrajectory()
    nan6 = np.full((15, 15), np.nan)
    for r in sorted((r for r in records if not isinstance(r, ImuSample)), key=lambda r: r.t_s):
        if isinstance(r, CcdDetection):
            if r.valid.sum() >= 3:
                latest[r.anchor_id] = (r.t_s, r.readings_m)
        elif isinstance(r, PsdObservation):
            for i, m in zip(r.emitter_ids, r.impacts_m, strict=True):
                latest[int(i)] = (r.t_s, m)
        fresh = {a: v for a, v in latest.items() if r.t_s - v[0] <= window_s}
        try:
            if isinstance(r, CcdDetection) and len(fresh) >= 3:
                ids = sorted(fresh)
                Xw = np.array([config.layout.position(a) for a in ids])
                U = np.array([fresh[a][1] for a in ids])
                Rs, ts = ccd_two_stage(config.require_ccd(), Xw, U, method)
            elif isinstance(r, PsdObservation) and len(fresh) >= 4:
                ids = sorted(fresh)
                Xw = np.array([config.layout.position(a) for a in ids])
                Rs, ts = pnp(Xw, np.array([fresh[a][1] for a in ids]), config.require_psd())
            else:
                continue
        except (DegenerateGeometryError, np.linalg.LinAlgError, ValueError):
            continue
        m = config.require("ccd" if isinstance(r, CcdDetection) else "psd").mounting
        R_bs, t_bs = m.R, m.t_m
        Rb = Rs @ R_bs.T
        out.append(r.t_s, Rb, ts - Rb @ t_bs, np.full(3, np.nan), np.full(6, np.nan), nan6)
    return out


def dead_reckoning(
    config: FusionConfig, records, initial: InitialState, every_s: float = 0.01
) -> EstimatedTrajectory:
    """Integrate the IMU from ``initial`` (no optical update), sampled every ``every_s``."""
    pim = gtsam.PreintegratedCombinedMeasurements(
        preintegration_params(config.imu, config.integration_sigma), initial.bias
    )
    out = EstimatedTrajectory()
    t_last, t_out = initial.t_s, initial.t_s
    nan = np.full((15, 15), np.nan)
    for r in records:
        if not isinstance(r, ImuSample) or r.t_s <= t_last:
            continue
        pim.integrateMeasurement(r.accel_m_s2, r.gyro_rad_s, r.t_s - t_last)
        t_last = r.t_s
        if r.t_s - t_out >= every_s:
            nav = pim.predict(initial.nav, initial.bias)
            out.append(
                r.t_s,
                nav.pose().rotation().matrix(),
                nav.pose().translation(),
                nav.velocity(),
                initial.bias.vector(),
                nan,
            )
            t_out = r.t_s
    return out
