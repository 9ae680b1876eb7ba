"""Fusion speed: per-operation costs, real-time factors, and how the smoothers scale.

    python benchmarks/fusion_speed.py [--duration 60] [--quick]

Measured in one run, so compare ratios (the machine is shared):
- EKF IMU propagations/s, CCD scalar updates/s and PSD updates/s, epoch propagation cost,
  beside filterpy's plain ``ExtendedKalmanFilter.update`` (dim_x = 15, dim_z = 1); the
  compiled Joseph update beside filterpy's ``kalman.update`` on the same rows;
- real-time factor on a ``--duration`` flight (1 kHz IMU + detections): EKF, fixed-lag, batch;
- batch wall time against log length, with every state's covariance by the chain sweep
  beside GTSAM's ``Marginals``; fixed-lag against the lag and against moving its window
  one state at a time;
- the CCD-reading factor: built-in ``GenericProjectionFactorCal3_S2`` against the Python
  ``CustomFactor`` on the same model, inside the same LM batch (same result, time ratio).
Results: benchmarks/results/fusion_speed.json.
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np
from filterpy import kalman
from filterpy.kalman import ExtendedKalmanFilter

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.fusion import update
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.factors import build_batch_graph, gtsam_state_marginals
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.imu import epoch_transition, factor_transition, preintegration_params
from lumenpose.fusion.marginals import chain_marginals
from lumenpose.sensors.records import ImuSample, time_order
from lumenpose.sensors.scenario import preset, simulate


def _clock(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def ekf_operations(sc, n_imu: int = 20000) -> dict:
    cfg = FusionConfig.from_scenario(sc)
    ekf = EkfEstimator(cfg)
    recs = sc.records
    k = 0
    while not ekf.initialized:
        ekf.process(recs[k])
        k += 1
    imu = [r for r in recs[k:] if isinstance(r, ImuSample)][:n_imu]
    optical = [r for r in recs[k:] if not isinstance(r, ImuSample)]
    # IMU propagation alone (preintegration into the epoch's PIM)
    t0 = time.perf_counter()
    for r in imu:
        ekf._integrate_imu(r)
    imu_rate = len(imu) / (time.perf_counter() - t0)
    # epoch propagation (factor linearisation + P = F P F^T + Q) and updates, separately
    ekf2 = EkfEstimator(cfg)
    for r in recs[:k]:
        ekf2.process(r)
    t_prop = t_upd = 0.0
    n_upd = n_ep = 0
    i = k
    for r in optical[:2000]:
        while i < len(recs) and recs[i].t_s < r.t_s:
            if isinstance(recs[i], ImuSample):
                ekf2._integrate_imu(recs[i])
            i += 1
        t0 = time.perf_counter()
        ekf2._predict(r.t_s)
        t1 = time.perf_counter()
        before = ekf2.counters.readings_fused + ekf2.counters.gate_rejects
        model = ekf2._models[type(r)]
        ekf2._update(model, r)
        t2 = time.perf_counter()
        t_prop += t1 - t0
        t_upd += t2 - t1
        n_ep += 1
        n_upd += ekf2.counters.readings_fused + ekf2.counters.gate_rejects - before
    return {
        "imu_per_s": imu_rate,
        "epoch_propagations_per_s": n_ep / t_prop,
        "readings_per_s": n_upd / t_upd,
        "update_us": 1e6 * t_upd / n_ep,  # one stacked update per optical record
        "readings_per_update": n_upd / n_ep,
        "epoch_us": 1e6 * t_prop / n_ep,
    }


def transition_costs(sc, n: int = 2000) -> dict:
    """Closed-form ``epoch_transition`` against linearising the ``CombinedImuFactor`` (the
    first design), on the same 5-sample PIMs, same run."""
    params = preintegration_params(sc.config.imu)
    bias = gtsam.imuBias.ConstantBias()
    nav = gtsam.NavState(gtsam.Pose3(), np.zeros(3))
    imu = [r for r in sc.records if isinstance(r, ImuSample)][: 5 * n]
    pims = []
    for k in range(0, len(imu) - 5, 5):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for r in imu[k : k + 5]:
            pim.integrateMeasurement(r.accel_m_s2, r.gyro_rad_s, 1e-3)
        pims.append(pim)
    out = {}
    for name, fn in (("closed_form_us", epoch_transition), ("factor_us", factor_transition)):
        t0 = time.perf_counter()
        for pim in pims:
            fn(pim, nav, bias)
        out[name] = 1e6 * (time.perf_counter() - t0) / len(pims)
    return out


def filterpy_plain_update(n: int = 20000) -> float:
    kf = ExtendedKalmanFilter(dim_x=15, dim_z=1)
    kf.P = np.eye(15) * 1e-4
    H = np.random.default_rng(0).normal(size=(1, 15))
    z, h, R = np.array([[1e-6]]), np.zeros((1, 1)), np.array([[1e-12]])
    t0 = time.perf_counter()
    for _ in range(n):
        kf.x = np.zeros((15, 1))
        kf.update(z, lambda _x: H, lambda _x: h, R=R)
    return n / (time.perf_counter() - t0)


POSE_COLS = np.arange(6)


def update_costs(n: int = 20000, k: int = 2) -> dict:
    """The filter's compiled rank-k Joseph update (``lumenpose.fusion.update.joseph_update``) beside
    filterpy's functional ``kalman.update`` on the same inputs (k pose-only rows)."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(15, 15))
    P = A @ A.T * 1e-6
    H = np.zeros((k, 15))
    H[:, :6] = rng.normal(size=(k, 6))
    H6 = np.ascontiguousarray(H[:, :6])
    R, y, x0 = np.eye(k) * 1e-12, rng.normal(size=k) * 1e-6, np.zeros(15)
    update.joseph_update(
        P, H6, POSE_COLS, y, R
    )  # compiled (or loaded from the cache) before timing
    out = {"rows": k}
    for name, fn in (
        ("filterpy_us", lambda: kalman.update(x0, P, y, R, H)),
        ("compiled_us", lambda: update.joseph_update(P, H6, POSE_COLS, y, R)),
    ):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out[name] = 1e6 * (time.perf_counter() - t0) / n
    return out


def lag_step_costs(sc, duration: float) -> dict:
    """The fixed-lag smoother with its window moving in ``lag_step_s`` steps (default)
    against marginalising one state per update (``lag_step_s = 0``), same records."""
    out = {}
    for step in (FusionConfig.lag_step_s, 0.0):
        cfg = FusionConfig.from_scenario(sc, lag_step_s=step)
        tr, el = _clock(FixedLagEstimator(cfg).run, sc.records)
        out[f"{step:g}"] = {
            "wall_s": el,
            "realtime_factor": duration / el,
            "pos_rmse_mm": ate(tr, sc.truth_at, 4.0).pos_rmse_m * 1e3,
        }
    return out


def realtime(sc, duration: float) -> dict:
    cfg = FusionConfig.from_scenario(sc)
    out = {}
    for name, cls in (
        ("ekf", EkfEstimator),
        ("fixed_lag", FixedLagEstimator),
        ("batch", BatchEstimator),
    ):
        tr, el = _clock(cls(cfg).run, sc.records)
        out[name] = {
            "wall_s": el,
            "realtime_factor": duration / el,
            "pos_rmse_mm": ate(tr, sc.truth_at, 4.0).pos_rmse_m * 1e3,
        }
    return out


def batch_scaling(sensor: str, lengths) -> list[dict]:
    """LM wall time, then every state's covariance: the chain sweep beside GTSAM's
    ``Marginals`` (one joint query per state), and their largest difference relative to
    ``sqrt(P_ii P_jj)``."""
    rows = []
    for L_s in lengths:
        sc = simulate(preset("flight", sensor, L_s), 3)
        b = BatchEstimator(FusionConfig.from_scenario(sc), covariances=False)
        tr, el = _clock(b.run, sc.records)
        n = len(tr.t_s)
        chain, el_chain = _clock(chain_marginals, b.graph, b.result, n)
        ref, el_gtsam = _clock(gtsam_state_marginals, b.graph, b.result, range(n))
        d = np.sqrt(np.einsum("kii->ki", ref))
        rel = np.abs(chain - ref) / (d[:, :, None] * d[:, None, :])
        rows.append(
            {
                "log_s": L_s,
                "states": n,
                "wall_s": el,
                "lm_iterations": b.iterations,
                "cov_chain_s": el_chain,
                "cov_gtsam_marginals_s": el_gtsam,
                "cov_max_rel_diff": float(rel.max()),
            }
        )
    return rows


def lag_scaling(sc, lags, duration: float) -> list[dict]:
    rows = []
    for lag in lags:
        cfg = FusionConfig.from_scenario(sc, lag_s=lag)
        fl = FixedLagEstimator(cfg, covariance_every=0)
        tr, el = _clock(fl.run, sc.records)
        rows.append(
            {
                "lag_s": lag,
                "wall_s": el,
                "realtime_factor": duration / el,
                "pos_rmse_mm": ate(tr, sc.truth_at, 4.0).pos_rmse_m * 1e3,
            }
        )
    return rows


def custom_vs_builtin(duration: float = 10.0) -> dict:
    sc = simulate(preset("flight", "ccd", duration), 4)
    cfg = FusionConfig.from_scenario(sc, robust_k=None)
    ekf = EkfEstimator(cfg)
    tr = ekf.run(sc.records)
    recs = sorted(sc.records, key=time_order)
    g_builtin, values, _ = build_batch_graph(cfg, recs, tr)
    g_custom, _, _ = build_batch_graph(cfg, recs, tr, custom_ccd=True)
    n_ccd = sum(
        isinstance(g_builtin.at(i), gtsam.GenericProjectionFactorCal3_S2)
        for i in range(g_builtin.size())
    )
    res = {}
    for name, g in (("builtin", g_builtin), ("custom", g_custom)):
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(5)
        opt = gtsam.LevenbergMarquardtOptimizer(g, values, p)
        out, el = _clock(opt.optimize)
        res[name] = {
            "wall_s": el,
            "error_final": g.error(out),
            "iterations": opt.iterations(),
            "linearize_s": _clock(g.linearize, values)[1],
        }
    res["ccd_factors"] = n_ccd
    res["time_ratio_custom_over_builtin"] = res["custom"]["wall_s"] / res["builtin"]["wall_s"]
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    dur = 8.0 if args.quick else args.duration
    t_start = time.perf_counter()
    sc_ccd = simulate(preset("flight", "ccd", dur), 1)
    sc_psd = simulate(preset("flight", "psd", dur), 1)
    for sc in (sc_ccd, sc_psd):  # load the compiled kernels (numba cache) before timing
        EkfEstimator(FusionConfig.from_scenario(sc)).run(sc.records[:3000])
    ops = {
        "ccd": ekf_operations(sc_ccd),
        "psd": ekf_operations(sc_psd),
        "filterpy_plain_update_per_s": filterpy_plain_update(),
        "transition": transition_costs(sc_ccd),
        "update": update_costs(),
    }
    print("EKF operations (per second of wall time)")
    print(
        fmt_table(
            [
                "sensor",
                "IMU props/s",
                "epochs/s",
                "readings/s",
                "rows/update",
                "update us",
                "epoch us",
            ],
            [
                [
                    s,
                    ops[s]["imu_per_s"],
                    ops[s]["epoch_propagations_per_s"],
                    ops[s]["readings_per_s"],
                    ops[s]["readings_per_update"],
                    ops[s]["update_us"],
                    ops[s]["epoch_us"],
                ]
                for s in ("ccd", "psd")
            ],
        )
    )
    fp = ops["filterpy_plain_update_per_s"]
    print(
        f"filterpy plain ExtendedKalmanFilter.update: {fp:.0f}/s ({1e6 / fp:.1f} us); "
        f"lumenpose CCD update (all rows of a detection, with prediction, gate, injection)"
        f" = {ops['ccd']['update_us'] * fp / 1e6:.2f}x its cost"
    )
    tc = ops["transition"]
    print(
        f"epoch transition: closed form {tc['closed_form_us']:.1f} us, CombinedImuFactor "
        f"linearisation {tc['factor_us']:.1f} us ({tc['factor_us'] / tc['closed_form_us']:.2f}x)"
    )
    uc = ops["update"]
    print(
        f"Joseph update, {uc['rows']} rows: filterpy kalman.update {uc['filterpy_us']:.1f} us, "
        f"compiled rank-k {uc['compiled_us']:.1f} us "
        f"({uc['filterpy_us'] / uc['compiled_us']:.1f}x)"
    )
    rt = {"ccd": realtime(sc_ccd, dur), "psd": realtime(sc_psd, dur)}
    print(f"\nReal-time factor on a {dur:g} s flight (1 kHz IMU + optical)")
    print(
        fmt_table(
            ["sensor", "estimator", "wall s", "x real time", "pos RMSE mm"],
            [
                [s, e, v["wall_s"], v["realtime_factor"], v["pos_rmse_mm"]]
                for s, d in rt.items()
                for e, v in d.items()
            ],
        )
    )
    lengths = (2.0, 4.0, 8.0) if args.quick else (10.0, 20.0, 40.0, 60.0)
    bs = {"ccd": batch_scaling("ccd", lengths), "psd": batch_scaling("psd", lengths)}
    print("\nBatch cost against log length (flight); every state's covariance after it")
    print(
        fmt_table(
            [
                "sensor",
                "log s",
                "states",
                "LM wall s",
                "LM iters",
                "cov: chain s",
                "GTSAM Marginals s",
                "ratio",
                "max rel diff",
            ],
            [
                [
                    s,
                    r["log_s"],
                    r["states"],
                    r["wall_s"],
                    r["lm_iterations"],
                    r["cov_chain_s"],
                    r["cov_gtsam_marginals_s"],
                    r["cov_gtsam_marginals_s"] / r["cov_chain_s"],
                    r["cov_max_rel_diff"],
                ]
                for s, rows in bs.items()
                for r in rows
            ],
        )
    )
    lags = (0.25, 0.5, 1.0) if args.quick else (0.25, 0.5, 1.0, 2.0)
    ls = {"ccd": lag_scaling(sc_ccd, lags, dur)}
    print("\nFixed-lag cost against the lag (CCD flight)")
    print(
        fmt_table(
            ["lag s", "wall s", "x real time", "pos RMSE mm"],
            [[r["lag_s"], r["wall_s"], r["realtime_factor"], r["pos_rmse_mm"]] for r in ls["ccd"]],
        )
    )
    steps = lag_step_costs(sc_ccd, dur)
    print("\nFixed-lag window moved in steps against one state per update (CCD flight)")
    print(
        fmt_table(
            ["lag_step_s", "wall s", "x real time", "pos RMSE mm"],
            [[k, v["wall_s"], v["realtime_factor"], v["pos_rmse_mm"]] for k, v in steps.items()],
        )
    )
    cb = custom_vs_builtin(4.0 if args.quick else 10.0)
    print(
        f"\nCCD-reading factor in a batch LM ({cb['ccd_factors']} CCD factors, 5 iterations):"
        f" built-in {cb['builtin']['wall_s']:.2f} s, CustomFactor {cb['custom']['wall_s']:.2f}"
        f" s ({cb['time_ratio_custom_over_builtin']:.1f}x); final errors "
        f"{cb['builtin']['error_final']:.6g} vs {cb['custom']['error_final']:.6g}"
    )
    path = write_results(
        "fusion_speed",
        {
            "duration_s": dur,
            "operations": ops,
            "realtime": rt,
            "batch_scaling": bs,
            "lag_scaling": ls,
            "lag_step": steps,
            "custom_vs_builtin": cb,
            "wall_s": time.perf_counter() - t_start,
        },
    )
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
