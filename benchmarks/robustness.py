"""Robustness: the estimators across IMU rates, IMU realism, layouts, motions and mismatch.

    python benchmarks/robustness.py [--duration 20] [--cells NAME ...] [--no-smoothers]

Each cell is a simulated CCD flight outside the default regime (paper layout, 1 kHz
interval-average IMU, matched noise): IMU rate 100 / 200 / 1000 Hz; instantaneous samples
(real IMUs, ROS ``sensor_msgs/Imu``); datasheet-sized IMU errors (rotor vibration, bias
instability, scale factor, misalignment); layouts (the paper's 36 anchors; a 0.5 m ceiling
grid over 7 x 7 m at 4 m with 1 ms slots; a sparse room of 8); motions (hover, walk,
handheld shake, flight, aggressive flight ~2.5 rad/s and ~2 g); model mismatch (readings'
true sigma 10x / 30x the stated, the IMU's noise 5x its datasheet's (alone, and with
readings 10x), 2 mm anchor survey error, a 5 ms optical-IMU clock
offset, readings taken from a mocap-like jittered pose).

Per cell and estimator (EKF, fixed-lag, batch): position RMSE after the 4 s ramp, its
ratio to the bound (EKF: the filtering bound; smoothers: the CRB, both of the matched
scenario), the mean pose NEES, EKF restarts, the longest pose outage against the longest
gap in the optical data, and the largest position error after 4 s against the RMSE.
Then the start-up table: the start-up graph joining each of a few cells (and the PSD and
Lighthouse flights) at five times on three seeds, the NEES of the state it hands to the
filter against its 95 % band, the largest position error, the delay after the join.
Results: benchmarks/results/robustness.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from scipy.stats import chi2

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import (
    bound_rms,
    cramer_rao,
    filtering_bound,
    pose_error,
    pose_errors,
)
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.startup import GraphInitializer
from lumenpose.sensors.imu import INSTANTANEOUS, ImuErrors
from lumenpose.sensors.layouts import ceiling_grid, sparse_room
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import CCD_CENTER_M, CcdSchedule, ScenarioConfig, preset
from lumenpose.sensors.scenario import simulate as simulate_scenario
from lumenpose.sensors.trajectory import aggressive_flight, handheld_shake

T_MIN = 4.0

#: datasheet-sized errors of a consumer MEMS IMU after calibration (BMI088 class)
DATASHEET = ImuErrors(
    vibration_hz=173.0,
    vibration_accel_m_s2=2.0,
    vibration_gyro_rad_s=0.02,
    bias_instability_gyro_rad_s=np.deg2rad(0.05),
    bias_instability_accel_m_s2=2e-3,
    bias_instability_tau_s=30.0,
    scale_factor=3e-3,
    misalignment_rad=1e-3,
)
#: a mounted IMU noisier than its datasheet: white noise and bias random walk 5x (25x in
#: variance), unstated
NOISY_IMU = ImuErrors(noise_factor=5.0)
GRID = {"layout": ceiling_grid(0.5, 7.0, 4.0, (-1.0, -1.0)), "ccd": CcdSchedule(slot_s=1e-3)}
SPARSE = {"layout": sparse_room()}
INST200 = {"imu_rate_hz": 200.0, "imu_semantics": INSTANTANEOUS}
NOISY4 = ((1, 10.0), (10, 10.0), (19, 10.0), (28, 10.0))  # 4 of 36 anchors at 10x sigma


def _motion(name: str, duration: float, **kw) -> ScenarioConfig:
    if name == "shake":
        return ScenarioConfig(handheld_shake(CCD_CENTER_M, duration), "ccd", duration, **kw)
    if name == "aggressive":
        traj = aggressive_flight(CCD_CENTER_M, (1.0, 0.6), duration, 3.0, 110.0)
        return ScenarioConfig(traj, "ccd", duration, **kw)
    return preset(name, "ccd", duration, **kw)


#: cell name -> (motion, scenario overrides[, FusionConfig overrides])
CELLS: dict[str, tuple] = {
    "paper flight 1k": ("flight", {}),
    "paper flight 200 inst": ("flight", INST200),
    "paper flight 100 inst": ("flight", {"imu_rate_hz": 100.0, "imu_semantics": INSTANTANEOUS}),
    "paper hover 100 inst": ("hover", {"imu_rate_hz": 100.0, "imu_semantics": INSTANTANEOUS}),
    "paper shake 200 inst": ("shake", INST200),
    "paper flight 200 datasheet": ("flight", {**INST200, "imu_errors": DATASHEET}),
    "paper flight 200 datasheet unstated": ("flight", {**INST200, "imu_errors": DATASHEET}),
    "grid flight 200 inst": ("flight", {**INST200, **GRID}),
    "grid aggressive 200 inst": ("aggressive", {**INST200, **GRID}),
    "sparse walk 200 inst": ("walk", {**INST200, **SPARSE}),
    "paper flight 200 imu noise x5": ("flight", {**INST200, "imu_errors": NOISY_IMU}),
    "paper flight 200 imu noise x5, sigma x10": (
        "flight", {**INST200, "imu_errors": NOISY_IMU, "ccd": CcdSchedule(true_sigma_factor=10.0)}
    ),
    "grid flight 200 sigma x10": (
        "flight", {**INST200, **GRID, "ccd": CcdSchedule(slot_s=1e-3, true_sigma_factor=10.0)}
    ),
    "grid flight 200 sigma x30": (
        "flight", {**INST200, **GRID, "ccd": CcdSchedule(slot_s=1e-3, true_sigma_factor=30.0)}
    ),
    "paper flight 200 anchors 2 mm": ("flight", {**INST200, "anchor_error_m": 2e-3}),
    "paper flight 200 anchors 2 mm, stated": (
        "flight", {**INST200, "anchor_error_m": 2e-3}, {"anchor_sigma_m": 2e-3}
    ),
    "paper flight 200 anchors 2 mm, anchor states": (
        "flight", {**INST200, "anchor_error_m": 2e-3},
        {"anchor_sigma_m": 2e-3, "estimate_anchors": True},
    ),
    "paper flight 200 4 noisy anchors": (
        "flight", {**INST200, "ccd": CcdSchedule(noisy_anchors=NOISY4)}
    ),
    "paper flight 200 4 noisy anchors, scale per anchor": (
        "flight", {**INST200, "ccd": CcdSchedule(noisy_anchors=NOISY4)},
        {"noise_scale_per_anchor": True},
    ),
    "paper flight 200 clock 5 ms": ("flight", {**INST200, "clock_offset_s": 5e-3}),
    "paper flight 200 clock 5 ms, td state": (
        "flight", {**INST200, "clock_offset_s": 5e-3}, {"estimate_time_offset": True}
    ),
    "grid flight 200 mocap": (
        "flight", {**INST200, **GRID, "pose_jitter_m": 0.5e-3, "pose_jitter_rad": np.deg2rad(0.1)}
    ),
}  # fmt: skip


def _stated(name: str, sc_cfg: ScenarioConfig) -> dict:
    """What a user states of the IMU: its datasheet's scale and misalignment errors (a
    cell named "unstated" leaves them out, to show what that costs)."""
    e = sc_cfg.imu_errors
    if e is None or "unstated" in name:
        return {}
    s = float(np.hypot(e.scale_factor, np.sqrt(2.0) * e.misalignment_rad))
    return {"gyro_scale_sigma": s, "accel_scale_sigma": s}


def _data_gap_s(records, t_min: float) -> float:
    t = np.array([r.t_s for r in records if not isinstance(r, ImuSample) and r.t_s >= t_min])
    return float(np.diff(t).max()) if len(t) > 1 else np.nan


def _stats(tr, truth, t_max: float) -> dict:
    t, e, c = pose_errors(tr, truth, T_MIN, t_max)
    if len(e) == 0:
        return {"pos_rmse_mm": np.nan, "pos_max_mm": np.nan, "nees": np.nan, "outage_s": np.nan}
    pos = np.linalg.norm(e[:, 3:], axis=1)
    ok = np.all(np.isfinite(c.reshape(len(c), -1)), axis=1)
    nees = [float(x @ np.linalg.solve(ci, x)) for x, ci in zip(e[ok], c[ok], strict=True)]
    edges = np.r_[T_MIN, t, t_max]
    return {
        "pos_rmse_mm": float(np.sqrt(np.mean(pos**2))) * 1e3,
        "att_rmse_deg": float(np.rad2deg(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))),
        "pos_max_mm": float(pos.max()) * 1e3,
        "nees": float(np.mean(nees)) if nees else np.nan,
        "outage_s": float(np.diff(edges).max()),
    }


def run_cell(name: str, duration: float, seed: int = 1, smoothers: bool = True) -> dict:
    motion, kw, *fusion = CELLS[name]
    sc_cfg = _motion(motion, duration, **kw)
    sc = simulate_scenario(sc_cfg, seed)
    cfg = FusionConfig.from_scenario(sc, **_stated(name, sc_cfg), **(fusion[0] if fusion else {}))
    t_max = duration - 0.1
    matched = replace(  # the same flight as its model states it: the bounds' scenario
        sc_cfg,
        imu_errors=None,
        anchor_error_m=0.0,
        clock_offset_s=0.0,
        pose_jitter_m=0.0,
        pose_jitter_rad=0.0,
        ccd=replace(sc_cfg.ccd, true_sigma_factor=1.0, noisy_anchors=()),
    )
    t0 = time.perf_counter()
    ekf = EkfEstimator(cfg)
    tr = ekf.run(sc.records)
    el = time.perf_counter() - t0
    fb, _ = bound_rms(filtering_bound(matched, seed, cfg), T_MIN)
    rows = [{"estimator": "ekf", **_stats(tr, sc.truth_at, t_max), "bound_mm": fb * 1e3}]
    rows[0]["realtime_factor"] = duration / el
    if smoothers and len(tr):
        crb, _ = bound_rms(cramer_rao(cfg, sc.records, tr.t_s, sc.truth_at, tr.cov[0]), T_MIN)
        for label, est in (("fixed_lag", FixedLagEstimator(cfg)), ("batch", BatchEstimator(cfg))):
            try:
                out = est.run(sc.records)
                rows.append({"estimator": label, **_stats(out, sc.truth_at, t_max)})
            except Exception as exc:  # a cell that breaks an estimator is a result too
                rows.append({"estimator": label, "error": f"{type(exc).__name__}: {exc}"[:200]})
            rows[-1]["bound_mm"] = crb * 1e3
    for r in rows:
        r["ratio_bound"] = r.get("pos_rmse_mm", np.nan) / r["bound_mm"]
        r["max_over_rmse"] = r.get("pos_max_mm", np.nan) / r.get("pos_rmse_mm", np.nan)
    c = ekf.counters
    td_s, td_sigma_s = ekf.time_offset_s
    return {
        "ekf_time_offset_ms": td_s * 1e3,
        "ekf_time_offset_sigma_ms": td_sigma_s * 1e3,
        "cell": name,
        "detections_per_s": sum(1 for r in sc.records if not isinstance(r, ImuSample)) / duration,
        "longest_data_gap_s": _data_gap_s(sc.records, T_MIN),
        "ekf_restarts": c.resets,
        "ekf_gate_rejects": c.gate_rejects,
        "ekf_readings_fused": c.readings_fused,
        "rows": rows,
    }


#: the start-up table: cells joined late, and the PSD and Lighthouse flights
STARTUP_CELLS = (
    "paper flight 1k", "paper flight 100 inst", "paper flight 200 datasheet",
    "grid aggressive 200 inst", "grid flight 200 sigma x30", "sparse walk 200 inst",
    "psd flight", "lighthouse flight",
)  # fmt: skip
JOIN_S = (0.0, 3.1, 5.7, 8.3, 10.1)  # when the estimator joins the flight


def run_startups(name: str, seeds=(0, 1, 2)) -> dict:
    """The start-up graph joining the flight at each of ``JOIN_S`` on each seed: the NEES of
    the state it hands over (attitude, position, velocity: 9 dof) against the truth, its
    position error, and how long after the join it starts."""
    if name in CELLS:
        motion, kw, *fusion = CELLS[name]
        sc_cfg = _motion(motion, JOIN_S[-1] + 1.5, **kw)
        over = {**_stated(name, sc_cfg), **(fusion[0] if fusion else {})}
    else:
        sc_cfg, over = preset("flight", name.split()[0], JOIN_S[-1] + 1.5), {}
    nees, err, delay, failed = [], [], [], 0
    for seed in seeds:
        sc = simulate_scenario(sc_cfg, seed)
        cfg = FusionConfig.from_scenario(sc, **over)
        for t_join in JOIN_S:
            g, init = GraphInitializer(cfg), None
            for r in (r for r in sc.records if r.t_s >= t_join):
                if (init := g.add(r)) is not None:
                    break
            if init is None:
                failed += 1
                continue
            R, p, v = sc.truth_at(init.t_s)[:3]
            pose = init.nav.pose()
            e = np.r_[
                pose_error(R, p, pose.rotation().matrix(), pose.translation()),
                init.nav.velocity() - v,
            ]
            nees.append(float(e @ np.linalg.solve(init.P[:9, :9], e)))
            err.append(float(np.linalg.norm(e[3:6])) * 1e3)
            delay.append(init.t_s - t_join)
    n = len(nees)
    lo, hi = (chi2.ppf(q, 9 * n) / n for q in (0.025, 0.975))
    return {
        "cell": name, "starts": n, "no_start": failed, "nees9_mean": float(np.mean(nees)),
        "nees9_band": [float(lo), float(hi)], "nees9_max": float(np.max(nees)),
        "pos_err_max_mm": float(np.max(err)), "delay_median_s": float(np.median(delay)),
        "delay_max_s": float(np.max(delay)),
    }  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cells", nargs="*", choices=list(CELLS), default=list(CELLS))
    ap.add_argument("--no-smoothers", action="store_true", help="the EKF only")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--startups", nargs="*", choices=STARTUP_CELLS, default=list(STARTUP_CELLS))
    args = ap.parse_args(argv)
    starts = []
    for name in args.startups:
        t0 = time.perf_counter()
        starts.append(run_startups(name))
        print(f"start-up {name}: {starts[-1]} ({time.perf_counter() - t0:.0f} s)", flush=True)
    shead = ["start-up cell", "starts", "NEES9 mean", "95 % band", "NEES9 max", "pos err max mm"]
    shead += ["delay median s", "delay max s"]
    srows = [[s["cell"], s["starts"], s["nees9_mean"], "{:.1f}-{:.1f}".format(*s["nees9_band"]),
              s["nees9_max"], s["pos_err_max_mm"], s["delay_median_s"], s["delay_max_s"]]
             for s in starts]  # fmt: skip
    if starts:
        print(fmt_table(shead, srows), "\n", flush=True)
    head = ["cell", "det/s", "gap s", "restarts", "estimator", "RMSE mm", "/bound", "NEES"]
    head += ["outage s", "max/RMSE"]
    cells: list[dict] = []
    for name in args.cells:  # each cell printed, and the results written, as it ends
        t0 = time.perf_counter()
        c = run_cell(name, args.duration, args.seed, not args.no_smoothers)
        cells.append(c)
        rows = [
            [
                c["cell"], c["detections_per_s"], c["longest_data_gap_s"], c["ekf_restarts"],
                r["estimator"], r.get("pos_rmse_mm"), r["ratio_bound"], r.get("nees"),
                r.get("outage_s"), r["max_over_rmse"],
            ]
            for r in c["rows"]
        ]  # fmt: skip
        print(fmt_table(head, rows), f"\n({time.perf_counter() - t0:.0f} s)\n", flush=True)
        if not args.no_write:
            doc = {"duration_s": args.duration, "seed": args.seed, "t_min_s": T_MIN}
            doc["smoothers"] = not args.no_smoothers
            write_results("robustness", {**doc, "startups": starts, "cells": cells})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
