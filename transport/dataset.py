"""``lumenpose dataset bitcraze``: the estimators and the Crazyflie's own estimate on a
flight of the Bitcraze positioning dataset, each scored by one procedure
(:mod:`lumenpose.fusion.mocap`), TUM files, a report, plots."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lumenpose.fusion.crazyflie import flight_config
from lumenpose.fusion.mocap import aligned_errors, lever_arm, onboard_estimate, scores_of
from lumenpose.sensors.bitcraze import Flight, load_flight, measured_imu_spec
from lumenpose.sensors.errors import InputError

ESTIMATORS = ("ekf", "ekf_stations", "fixed_lag", "batch", "batch_stations", "batch_calibrated",
              "onboard", "live", "live_smoothed")  # fmt: skip
#: ``live``: what ``lumenpose fuse`` publishes on ``pose`` with default settings (the node
#: itself, :func:`~.fusion_node.published_poses`: its EKF, withheld until converged);
#: ``live_smoothed``: a ``fuse --estimator fixed_lag`` node's ``pose/smoothed``
LIVE = {"live": "ekf", "live_smoothed": "fixed_lag"}
#: ``batch_stations``: the batch with each station's pose refined about system-config.yaml
#: with these prior sigmas (loose: the corrections found on log00 are up to 50 mm, 17 mrad,
#: and priors four times looser give the same score)
STATION_SIGMA_M, STATION_SIGMA_RAD = 0.05, 0.02
#: ``batch_calibrated``: also each sweep's phase and tilt, with this prior sigma (the
#: on-board calibration leaves ~0.3 mrad median residuals on these logs: a prior of 1 mrad
#: lets the graph correct that much without pulling it to zero)
SWEEP_SIGMA_RAD = 1e-3


@dataclass
class EstimatorRun:
    """One estimator on a flight: its estimate on the log's clock, what the report adds
    (``batch_stations``: each station's correction; ``batch_calibrated``: each station's
    and each sweep's phase and tilt; ``ekf``: its innovations per station)
    and the EKF's innovations (:attr:`EkfEstimator.innovations`, corrected clock)."""

    t_log_s: np.ndarray
    p_m: np.ndarray
    R: np.ndarray | None
    report: dict = field(default_factory=dict)
    innovations: list | None = None
    #: subset -> :func:`aligned_errors` of the estimate (made by :func:`evaluate`)
    aligned: dict = field(default_factory=dict)


def run_estimator(fl: Flight, name: str, config=None) -> EstimatorRun:
    """Estimator ``name`` on the flight (``"onboard"``: the log's own). Estimates are made
    on the corrected clock and returned on the log's; the fixed-lag smoother takes the
    stations as given (and no time offset: the EKF alone estimates it)."""
    if name == "onboard":
        t, p = onboard_estimate(fl)
        return EstimatorRun(t, p, None)
    cfg = flight_config(fl) if config is None else config
    if name in LIVE:
        from lumenpose.sensors.frames import quat_wxyz_to_matrix

        from .anchors import map_doc
        from .fusion_node import published_poses

        poses = published_poses(fl.records, map_doc(cfg), LIVE[name])
        t = np.array([m.t_s for m in poses]) / fl.scale
        R = np.array([quat_wxyz_to_matrix(m.q_wxyz) for m in poses]).reshape(-1, 3, 3)
        p = np.array([m.p_m for m in poses]).reshape(-1, 3)
        return EstimatorRun(t, p, R, {"poses": len(poses)})
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator

    extra: dict = {}
    innovations = None
    refined = replace(cfg, station_sigma_m=STATION_SIGMA_M, station_sigma_rad=STATION_SIGMA_RAD)
    if name in ("ekf", "ekf_stations"):
        ekf = EkfEstimator(refined if name == "ekf_stations" else cfg, record_innovations=True)
        tr = ekf.run(fl.records)
        innovations = ekf.innovations
        extra["innovations"] = innovation_summary(innovations)
        if name == "ekf_stations":
            extra["stations"] = ekf_station_corrections(ekf, fl.system)
    elif name == "fixed_lag":
        tr = FixedLagEstimator(cfg.with_stations_fixed()).run(fl.records)
    elif name in ("batch", "batch_stations", "batch_calibrated"):
        if name == "batch_calibrated":
            refined = replace(refined, sweep_sigma_rad=SWEEP_SIGMA_RAD)
        batch = BatchEstimator(refined if name != "batch" else cfg, covariances=False)
        tr = batch.run(fl.records)
        if name != "batch":
            extra["stations"] = station_corrections(
                batch.result, fl.system, batch.station_covariances
            )
    else:
        raise InputError(f"unknown estimator {name!r} (one of {', '.join(ESTIMATORS)})")
    return EstimatorRun(np.asarray(tr.t_s) / fl.scale, tr.positions, np.asarray(tr.R), extra,
                        innovations)  # fmt: skip


def innovation_summary(innovations) -> dict:
    """Per base station: the EKF's sweep innovations' mean and RMS (mrad), and the share
    its gate rejected."""
    out = {}
    for bs in sorted({k[1] for _, k, _, _ in innovations}):
        y = np.array([v for _, k, v, _ in innovations if k[1] == bs])
        r = np.array([q for _, k, _, q in innovations if k[1] == bs])
        out[str(bs)] = {"mean_mrad": 1e3 * float(y.mean()),
                        "rms_mrad": 1e3 * float(np.sqrt(np.mean(y**2))),
                        "rejected": float(np.mean(r > 1.0)), "readings": len(y)}  # fmt: skip
    return out


def station_corrections(values, system, covariances=None) -> dict:
    """Each refined station's pose against system-config.yaml, in the station's own axes:
    ``dtheta_mrad`` (rotation) and ``do_mm`` (origin), with their marginal sigmas where
    ``covariances`` (``BatchEstimator.station_covariances``) has them."""
    import gtsam

    from lumenpose.fusion.models.lighthouse_sweep import calibration_key, station_key

    out = {}
    for bs, st in system.stations.items():
        key = station_key(bs)
        if not values.exists(key):
            continue
        d = gtsam.Pose3(gtsam.Rot3(st.R), st.origin_m).localCoordinates(values.atPose3(key))
        out[str(bs)] = {"dtheta_mrad": (1e3 * d[:3]).tolist(), "do_mm": (1e3 * d[3:]).tolist()}
        if covariances and key in covariances:
            sig = np.sqrt(np.diag(covariances[key]))
            out[str(bs)].update(dtheta_sigma_mrad=(1e3 * sig[:3]).tolist(),
                                do_sigma_mm=(1e3 * sig[3:]).tolist())  # fmt: skip
        ck = calibration_key(bs)
        if values.exists(ck):  # [phase, tilt] of sweeps 0 and 1
            c = 1e3 * values.atVector(ck)
            out[str(bs)].update(dphase_mrad=c[0::2].tolist(), dtilt_mrad=c[1::2].tolist())
            if covariances and ck in covariances:
                sig = 1e3 * np.sqrt(np.diag(covariances[ck]))
                out[str(bs)].update(dphase_sigma_mrad=sig[0::2].tolist(),
                                    dtilt_sigma_mrad=sig[1::2].tolist())  # fmt: skip
    return out


def ekf_station_corrections(ekf, system) -> dict:
    """:func:`station_corrections` of an EKF that refines the stations (its final
    estimate and sigmas)."""
    import gtsam

    from lumenpose.fusion.models.lighthouse_sweep import station_key

    values, cov = gtsam.Values(), {}
    for bs, (st, P) in ekf.stations.items():
        values.insert(station_key(bs), gtsam.Pose3(gtsam.Rot3(st.R), st.origin_m))
        cov[station_key(bs)] = P
    return station_corrections(values, system, cov)


def write_tum(path: Path, t_s: np.ndarray, p: np.ndarray, R) -> None:
    """TUM lines ``t x y z qx qy qz qw``; identity attitude where the estimate has none."""
    from lumenpose.sensors.frames import quat_wxyz

    q = (
        np.tile([1.0, 0.0, 0.0, 0.0], (len(t_s), 1))
        if R is None
        else np.array([quat_wxyz(r) for r in R])
    )
    rows = np.c_[t_s, p, q[:, 1:], q[:, :1]]
    np.savetxt(path, rows, fmt="%.9f")


def evaluate(directory, log_nn: int, out, estimators=("ekf", "onboard"), plot: bool = True,
             lever: bool = False, settings=None) -> dict:  # fmt: skip
    """``lumenpose dataset bitcraze``: each estimator on ``DIR/logNN``, scored by one
    procedure (:func:`score`) on both subsets; ``OUT/<estimator>.tum`` unaligned (the log's
    own time stamps, the Lighthouse frame), ``OUT/report.json``, and the plots of
    :func:`~lumenpose.transport.plots.lighthouse_plots`; ``lever``: each estimate with an
    attitude also gets its :func:`lever_arm` fit (the scores stay without it);
    ``settings``: a calibration and tuning over the flight's configuration
    (:class:`~.configfile.Settings`: ``--config``, ``--calibration``)."""
    import json
    import time

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fl = load_flight(directory, log_nn)
    report: dict = {
        "log": str(Path(directory) / f"log{log_nn:02d}"),
        "clock_scale": fl.scale,
        "imu": measured_imu_spec(fl.log).__dict__,
        "estimators": {},
    }
    runs = {}
    cfg = flight_config(fl) if settings is None else settings.apply(flight_config(fl))
    for name in estimators:
        t0 = time.perf_counter()
        run = runs[name] = run_estimator(fl, name, cfg)
        el = time.perf_counter() - t0
        write_tum(out / f"{name}.tum", run.t_log_s, run.p_m, run.R)
        run.aligned = {s: aligned_errors(fl, run.t_log_s, run.p_m, s) for s in ("dataset", "all")}
        entry = report["estimators"][name] = {
            "seconds": el,
            **{s: scores_of(fl, *a) for s, a in run.aligned.items()},
            **run.report,
        }
        if lever and run.R is not None:  # the deck-to-markers lever arm, fitted
            offsets = run.aligned["all"][2:]
            entry["lever_arm"] = lever_arm(fl, run.t_log_s, run.p_m, run.R, offsets=offsets)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    if plot:
        from .plots import lighthouse_plots

        lighthouse_plots(fl, runs, out)
    return report
