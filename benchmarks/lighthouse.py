"""Lighthouse: a simulated agent against the bounds, and real flights: lumenpose's
estimators and the Crazyflie's own on the Bitcraze positioning dataset, scored by one
procedure (``lumenpose.fusion.mocap``).

    python benchmarks/lighthouse.py [--data DIR] [--estimators ekf onboard batch]
                                    [--parts simulated real] [--duration 60]

Simulated (``preset(name, "lighthouse")``: two stations 1.6 m above the flight's centre,
sweep noise 1e-4 rad, 2 % of the sweeps occluded, a 1 kHz BMI088-class IMU): hover, walk
and flight, EKF / fixed-lag / batch as in ``fusion_accuracy.py``: RMSE after 4 s, its ratio
to the smoothing bound (CRB) and to the filtering bound, NEES, times real time.

Real:
``DIR`` (default ``$LUMENPOSE_DATA/bitcraze-lh2``; the real part is skipped without it) holds the
dataset's folders; the logs of ``LOGS`` there are run. Per log and estimator: mean,
median, RMSE, p95, max (mm) and coverage on the dataset's own subset and on every
mocap-valid sample, and the run time. The dataset is not ours to redistribute: it is read from
where it is, never copied. Results: benchmarks/results/lighthouse.json.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

try:
    from benchmarks._common import fmt_table, write_results
    from benchmarks.fusion_accuracy import run_scenario
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results
    from fusion_accuracy import run_scenario

from lumenpose.transport.dataset import evaluate

DEFAULT_DATA = Path(os.environ.get("LUMENPOSE_DATA", "/nonexistent")) / "bitcraze-lh2"
#: the flight, the two hand-held crossing-beam moves (scored at the fixes:
#: lumenpose.fusion.mocap.dataset_mask) and 12 s standing still (scored, its rigid fit takes the
#: position: the jitter about it)
LOGS = (("lh2_kalman_flight", 0), ("lh2_crossingBeam_move", 0), ("lh2_crossingBeam_move", 1),
        ("lh2_kalman_jitter", 0))  # fmt: skip


def run_simulated(duration_s: float) -> list[dict]:
    """The simulated agent's three scenarios (module docstring)."""
    out = []
    for name in ("hover", "walk", "flight"):
        s = run_scenario(name, "lighthouse", duration_s, estimators=("ekf", "fixed_lag", "batch"))
        out.append(s)
        rows = [[r["estimator"], r["pos_rmse_mm"], r["att_rmse_deg"], r["pos_ratio_crb"],
                 r["pos_ratio_filter_bound"], r["nees"], r["realtime_factor"]]
                for r in s["rows"]]  # fmt: skip
        head = ["estimator", "pos RMSE mm", "att RMSE deg", "pos/CRB", "pos/filt bound", "NEES",
                "x real time"]  # fmt: skip
        print(f"{s['scenario']} ({duration_s:g} s): CRB {s['crb_pos_mm']:.4f} mm, filtering "
              f"bound {s['filter_bound_pos_mm']:.4f} mm\n" + fmt_table(head, rows) + "\n",
              flush=True)  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument(
        "--estimators",
        nargs="+",
        default=["ekf", "ekf_stations", "fixed_lag", "batch", "batch_stations", "onboard"],
    )
    ap.add_argument("--out", default="out/lighthouse")
    ap.add_argument("--parts", nargs="+", choices=("simulated", "real"),
                    default=["simulated", "real"])  # fmt: skip
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    data = Path(args.data)
    if "real" in args.parts and not data.is_dir():
        print(f"lighthouse: no dataset at {data} (--data DIR, or --parts simulated)")
        return 2
    simulated = run_simulated(args.duration) if "simulated" in args.parts else []
    runs = []
    for folder, nn in LOGS if "real" in args.parts else ():
        if not (data / folder / f"log{nn:02d}").exists():
            continue
        t0 = time.perf_counter()
        rep = evaluate(data / folder, nn, Path(args.out) / f"{folder}_{nn:02d}",
                       args.estimators, plot=False)  # fmt: skip
        runs.append({**rep, "log": f"{folder}/log{nn:02d}"})
        rows = [
            [name, subset] + [r[subset][k] for k in ("mean_mm", "median_mm", "rmse_mm",
                                                      "p95_mm", "max_mm", "coverage")]
            + [r["seconds"]]
            for name, r in rep["estimators"].items()
            for subset in ("dataset", "all")
        ]  # fmt: skip
        head = ["estimator", "subset", "mean mm", "median", "RMSE", "p95", "max", "coverage",
                "run s"]  # fmt: skip
        print(f"{folder}/log{nn:02d}\n" + fmt_table(head, rows),
              f"\n({time.perf_counter() - t0:.0f} s)\n", flush=True)  # fmt: skip
    if not args.no_write:
        write_results("lighthouse", {"simulated": simulated, "runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
