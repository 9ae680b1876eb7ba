"""Fusion accuracy: scenarios x sensors x estimators, against the Cramer-Rao bound.

    python benchmarks/fusion_accuracy.py [--duration 60] [--mc 8] [--quick]

Table 1 - {hover, walk 0.5 m/s, flight 2 m/s 200 deg/s} x {CCD, PSD fdma, PSD one emitter
at a time} x {sequential snapshot (the papers' methods on a moving agent), IMU dead
reckoning, EKF, fixed-lag (1 s), batch}: position / attitude RMSE, ratio to the CRB (the
batch graph linearised at the truth: the smoothing bound), ratio to the filtering bound
(the EKF's recursion along the truth: the floor of any causal estimator), mean pose NEES.
Table 2 - faults on the CCD flight: one unit dead, 30 % dropped, 5 % outliers, a 0.5 s IMU
gap (also on the walk), 20 % of detections up to 50 ms late.
Table 3 - Monte-Carlo NEES (``--mc`` seeds, 10 s each) of the EKF and the batch, with the
95 % band of the average over runs.
Table 4 - agents with several sensors: a CCD unit or a Lighthouse deck with a UWB tag (the
Loco layout: 8 anchors, 100 Hz, 0.1 m, 5 % NLOS), the optical sensor out of view 2 s in
every 6; each estimate scored at the ranges' times (100 Hz: through the outages too), the
fused agent's CRB at the same times.
Results: benchmarks/results/fusion_accuracy.json. Errors are taken after t = 4 s (the
scenarios ramp up from rest over 3 s; the start-up uses the first 0.2 s).
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.fusion.baselines import dead_reckoning, sequential_snapshot
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.continuous import poses_at
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import (
    ate,
    bound_rms,
    cramer_rao,
    filtering_bound,
    nees_band,
    pose_errors,
)
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.startup import InitialState
from lumenpose.sensors import faults
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.records import CcdDetection, LighthouseSweep
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate
from lumenpose.sensors.uwb import UwbRange, UwbSystem

T_MIN = 4.0


def _dr_init(tr) -> InitialState:
    nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(tr.R[0]), tr.p_m[0]), tr.v_m_s[0])
    return InitialState(tr.t_s[0], nav, gtsam.imuBias.ConstantBias(), tr.cov[0])


def _row(label, acc, crb_p, crb_a, el, dur, fb_p):
    return {
        "estimator": label,
        "pos_rmse_mm": acc.pos_rmse_m * 1e3,
        "att_rmse_deg": float(np.rad2deg(acc.att_rmse_rad)),
        "pos_mean_mm": acc.pos_mean_m * 1e3,
        "pos_max_mm": acc.pos_max_m * 1e3,
        "pos_ratio_crb": acc.pos_rmse_m / crb_p,
        "att_ratio_crb": acc.att_rmse_rad / crb_a,
        "pos_ratio_filter_bound": acc.pos_rmse_m / fb_p,
        "nees": acc.nees_mean,
        "n": acc.n,
        "realtime_factor": dur / el if el else np.nan,
    }


def run_scenario(
    name: str,
    sensor: str,
    duration: float,
    seed: int = 1,
    mode: str = "fdma",
    estimators=("snapshot", "dead_reckoning", "ekf", "fixed_lag", "batch"),
) -> dict:
    kw = {"psd": PsdSchedule(mode=mode)} if sensor == "psd" else {}
    sc_cfg = preset(name, sensor, duration, **kw)
    sc = simulate(sc_cfg, seed)
    cfg = FusionConfig.from_scenario(sc)
    t0 = time.perf_counter()
    ekf = EkfEstimator(cfg)
    tr = ekf.run(sc.records)
    el_ekf = time.perf_counter() - t0
    crb = cramer_rao(cfg, sc.records, tr.t_s, sc.truth_at, tr.cov[0])
    bp, ba = bound_rms(crb, T_MIN)
    fbp, fba = bound_rms(filtering_bound(sc_cfg, seed, cfg), T_MIN)
    rows = []
    for est in estimators:
        t0 = time.perf_counter()
        if est == "ekf":
            out, el = tr, el_ekf
        elif est == "snapshot":
            out = sequential_snapshot(cfg, sc.records)
        elif est == "dead_reckoning":
            out = dead_reckoning(cfg, sc.records, _dr_init(tr))
        elif est == "fixed_lag":
            out = FixedLagEstimator(cfg).run(sc.records)
        elif est == "batch":
            out = BatchEstimator(cfg).run(sc.records)
        if est != "ekf":
            el = time.perf_counter() - t0
        rows.append(_row(est, ate(out, sc.truth_at, T_MIN), bp, ba, el, duration, fbp))
    label = f"{name}-{sensor}" + ("-1at1" if mode == "sequential" else "")
    return {
        "scenario": label,
        "crb_pos_mm": bp * 1e3,
        "crb_att_deg": float(np.rad2deg(ba)),
        "filter_bound_pos_mm": fbp * 1e3,
        "filter_bound_att_deg": float(np.rad2deg(fba)),
        "epochs": len(tr),
        "ekf_resets": ekf.counters.resets,
        "rows": rows,
    }


def run_faults(duration: float, seed: int = 2) -> list[dict]:
    out = []
    for scen in ("flight", "walk"):
        sc = simulate(preset(scen, "ccd", duration), seed)
        cfg = FusionConfig.from_scenario(sc)
        rng = np.random.default_rng(seed)
        cases = {"none": sc.records}
        if scen == "flight":
            cases["unit 3 dead"] = faults.kill_unit(sc.records, 2)
            cases["30% dropped"] = faults.drop_optical(sc.records, 0.3, rng)
            recs, bad = faults.outliers(sc.records, 0.05, rng, sc.layout.ids)
            cases["5% outliers"] = recs
            cases["20% late <= 50 ms"] = faults.delay(sc.records, 0.2, 0.05, rng, after_s=1.0)
        cases["0.5 s IMU gap"] = faults.imu_gap(sc.records, duration / 2, 0.5)
        for label, recs in cases.items():
            for est in ("ekf", "fixed_lag", "batch"):
                e = {"ekf": EkfEstimator, "fixed_lag": FixedLagEstimator, "batch": BatchEstimator}[
                    est
                ](cfg)
                try:
                    tr = e.run(recs)
                    acc = ate(tr, sc.truth_at, T_MIN)
                    err = None
                except Exception as exc:  # a fault that breaks an estimator is a result too
                    acc, err = None, f"{type(exc).__name__}: {exc}"[:200]
                c = e.counters if est == "ekf" else getattr(e, "ekf", None)
                c = c.counters if hasattr(c, "counters") else c
                out.append(
                    {
                        "scenario": f"{scen}-ccd",
                        "fault": label,
                        "estimator": est,
                        "pos_rmse_mm": acc.pos_rmse_m * 1e3 if acc else np.nan,
                        "att_rmse_deg": float(np.rad2deg(acc.att_rmse_rad)) if acc else np.nan,
                        "pos_max_mm": acc.pos_max_m * 1e3 if acc else np.nan,
                        "nees": acc.nees_mean if acc else np.nan,
                        "gate_rejects": getattr(c, "gate_rejects", None),
                        "replays": getattr(c, "replays", None),
                        "resets": getattr(c, "resets", None),
                        "refused": len(getattr(e, "refused", [])),
                        "error": err,
                    }
                )
                if label == "5% outliers" and est == "ekf":
                    out[-1]["corrupted_readings"] = int(sum(recs[i].valid.sum() for i in bad))
    return out


def _grid_errors(t_grid, t_est, p_est, truth_at) -> np.ndarray:
    """Position errors (m) at ``t_grid`` of an estimate given at ``t_est`` (the newest
    estimate at or before each time: what a live output holds)."""
    k = np.clip(np.searchsorted(t_est, t_grid, side="right") - 1, 0, len(t_est) - 1)
    return np.linalg.norm(p_est[k] - np.array([truth_at(t)[1] for t in t_grid]), axis=1)


def run_multi(duration: float, seed: int = 1, sensors=("ccd", "lighthouse")) -> list[dict]:
    """Table 4 (module docstring)."""
    out = []
    rooms = {
        "ccd": (CcdDetection, (2.5, 2.5, 0.0)),
        "lighthouse": (LighthouseSweep, (0.0, 0.0, 0.0)),
    }
    for sensor in sensors:
        rtype, center = rooms[sensor]
        tag = Mounting(t_m=(0.03, -0.02, 0.05))  # the tag 6 cm from the IMU
        uwb = (SensorSetup("uwb", UwbSystem.loco(center_m=center), tag),)
        sc = simulate(preset("walk", sensor, duration, sensors=uwb), seed)
        cfg = FusionConfig.from_scenario(sc)
        both = faults.outages(sc.records, rtype, 6.0, 2.0, 5.0)
        grid = np.array([r.t_s for r in both if type(r) is UwbRange and r.t_s >= T_MIN])
        cases = {
            f"{sensor} + uwb": both,  # first: its epochs are the fused CRB's
            f"{sensor} alone": [r for r in both if type(r) is not UwbRange],
            "uwb alone": [r for r in both if type(r) is not rtype],
        }
        rows, crb_mm = [], np.nan
        for label, recs in cases.items():
            row = {"agent": f"walk-{sensor}+uwb", "case": label}
            ekf = EkfEstimator(cfg, record_imu_rate=True)
            t0 = time.perf_counter()
            ekf.run(recs)
            el = time.perf_counter() - t0
            if not ekf.initialized:  # the ranges fix no heading: another sensor must start it
                row.update(ekf_rmse_mm=np.nan, note="no start: a range fixes no attitude")
                rows.append(row)
                continue
            if label == f"{sensor} + uwb":  # the fused agent's CRB at the grid's times
                crb = cramer_rao(cfg, recs, ekf.trajectory().t_s, sc.truth_at, np.eye(15))
                C = crb.pose_covariances()[np.isin(np.round(crb.times, 9), np.round(grid, 9))]
                crb_mm = 1e3 * float(np.sqrt(np.mean(np.trace(C[:, 3:, 3:], axis1=1, axis2=2))))
            t_e = np.array([t for t, _ in ekf.imu_rate])
            p_e = np.array([n.pose().translation() for _, n in ekf.imu_rate])
            e = _grid_errors(grid, t_e, p_e, sc.truth_at)
            cont = poses_at(BatchEstimator(cfg).run(recs), recs, cfg, grid)
            eb = _grid_errors(grid, np.asarray(cont.t_s), cont.positions, sc.truth_at)
            row.update(ekf_rmse_mm=1e3 * float(np.sqrt(np.mean(e**2))), ekf_max_mm=1e3 * e.max(),
                       batch_rmse_mm=1e3 * float(np.sqrt(np.mean(eb**2))),
                       batch_max_mm=1e3 * eb.max(), ekf_resets=ekf.counters.resets,
                       ekf_realtime=duration / el, note="")  # fmt: skip
            rows.append(row)
        out += [{**r, "crb_fused_mm": crb_mm} for r in (rows[1], rows[0], rows[2])]
    return out


def run_nees(n_runs: int, duration: float = 10.0) -> list[dict]:
    out = []
    lo, hi = nees_band(n_runs)
    for name, sensor in (("flight", "ccd"), ("flight", "psd"), ("walk", "ccd")):
        per_est = {"ekf": [], "batch": []}
        for s in range(n_runs):
            sc = simulate(preset(name, sensor, duration), 1000 + s)
            cfg = FusionConfig.from_scenario(sc)
            for est, cls in (("ekf", EkfEstimator), ("batch", BatchEstimator)):
                tr = cls(cfg).run(sc.records)
                t, e, c = pose_errors(tr, sc.truth_at, T_MIN)
                per_est[est].append(
                    np.mean([ei @ np.linalg.solve(ci, ei) for ei, ci in zip(e, c, strict=True)])
                )
        for est, v in per_est.items():
            m = float(np.mean(v))
            out.append(
                {
                    "scenario": f"{name}-{sensor}",
                    "estimator": est,
                    "runs": n_runs,
                    "nees_mean": m,
                    "band_lo": lo,
                    "band_hi": hi,
                    "inside": lo <= m <= hi,
                    "per_run": [float(x) for x in v],
                }
            )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--fault-duration", type=float, default=20.0)
    ap.add_argument("--mc", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="8 s scenarios, 2 MC runs")
    args = ap.parse_args(argv)
    if args.quick:
        args.duration, args.fault_duration, args.mc = 8.0, 8.0, 2
    t_start = time.perf_counter()
    scen = []
    for name in ("hover", "walk", "flight"):
        for sensor, mode in (("ccd", "fdma"), ("psd", "fdma"), ("psd", "sequential")):
            scen.append(run_scenario(name, sensor, args.duration, mode=mode))
            s = scen[-1]
            print(
                f"\n{s['scenario']}: {s['epochs']} epochs, CRB {s['crb_pos_mm']:.4f} mm / "
                f"{s['crb_att_deg']:.5f} deg (smoothing); filtering bound "
                f"{s['filter_bound_pos_mm']:.4f} mm / {s['filter_bound_att_deg']:.5f} deg"
            )
            print(
                fmt_table(
                    [
                        "estimator",
                        "pos RMSE mm",
                        "att RMSE deg",
                        "pos/CRB",
                        "att/CRB",
                        "pos/filt bound",
                        "NEES",
                        "pos mean mm",
                        "x real time",
                    ],
                    [
                        [
                            r["estimator"],
                            r["pos_rmse_mm"],
                            r["att_rmse_deg"],
                            r["pos_ratio_crb"],
                            r["att_ratio_crb"],
                            r["pos_ratio_filter_bound"],
                            r["nees"],
                            r["pos_mean_mm"],
                            r["realtime_factor"],
                        ]
                        for r in s["rows"]
                    ],
                )
            )
    fl = run_faults(args.fault_duration)
    print(f"\nFaults ({args.fault_duration:g} s, CCD)")
    print(
        fmt_table(
            [
                "scenario",
                "fault",
                "estimator",
                "pos RMSE mm",
                "pos max mm",
                "att deg",
                "NEES",
                "gate rej",
                "replays",
                "resets",
                "refused",
            ],
            [
                [
                    f["scenario"],
                    f["fault"],
                    f["estimator"],
                    f["pos_rmse_mm"],
                    f["pos_max_mm"],
                    f["att_rmse_deg"],
                    f["nees"],
                    str(f["gate_rejects"]),
                    str(f["replays"]),
                    str(f["resets"]),
                    str(f["refused"]),
                ]
                for f in fl
            ],
        )
    )
    multi = run_multi(args.fault_duration)
    print(f"\nSeveral sensors ({args.fault_duration:g} s walk; the optical sensor out of view "
          "2 s in every 6; scored at 100 Hz through the outages)")  # fmt: skip
    print(
        fmt_table(
            ["agent", "case", "EKF mm", "EKF max mm", "batch mm", "batch max mm",
             "fused CRB mm", "note"],
            [[m["agent"], m["case"], m["ekf_rmse_mm"], m.get("ekf_max_mm", np.nan),
              m.get("batch_rmse_mm", np.nan), m.get("batch_max_mm", np.nan), m["crb_fused_mm"],
              m["note"]] for m in multi],
        )
    )  # fmt: skip
    nees = run_nees(args.mc)
    print(f"\nMonte-Carlo NEES ({args.mc} runs x 10 s; 6-dof pose; 95 % band of the mean)")
    print(
        fmt_table(
            ["scenario", "estimator", "mean NEES", "band lo", "band hi", "inside"],
            [
                [
                    n["scenario"],
                    n["estimator"],
                    n["nees_mean"],
                    n["band_lo"],
                    n["band_hi"],
                    str(n["inside"]),
                ]
                for n in nees
            ],
        )
    )
    path = write_results(
        "fusion_accuracy",
        {
            "args": vars(args),
            "t_min_s": T_MIN,
            "scenarios": scen,
            "faults": fl,
            "multi_sensor": multi,
            "nees": nees,
            "wall_s": time.perf_counter() - t_start,
        },
    )
    print(f"\nwrote {path} ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
