"""Fuse single-anchor detections with an IMU: a simulated 2 m/s, 200 deg/s flight.

    python examples/fusion_demo.py [--duration 12] [--sensor ccd|psd] [--out out/]

The CCD sensor sees one anchor per 2.5 ms LED slot (often on only 1-2 of its 4 units);
the papers' snapshot method needs >= 3 anchors at one instant and smears on a moving agent.
The EKF, the fixed-lag smoother and the batch smoother fuse every reading. Prints a table
against ground truth and writes TUM trajectories (evo reads them) to ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lumenpose.fusion.baselines import sequential_snapshot
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.sensors.scenario import preset, simulate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--sensor", choices=("ccd", "psd"), default="ccd")
    ap.add_argument("--out", type=Path, default=Path("out"))
    args = ap.parse_args(argv)

    # 1. records: IMU samples and optical detections, time-ordered (yours come from a log)
    scenario = simulate(preset("flight", args.sensor, args.duration), seed=1)
    records = scenario.records
    # 2. one configuration for every estimator: anchor map, sensor model, IMU spec
    config = FusionConfig.from_scenario(scenario)
    args.out.mkdir(parents=True, exist_ok=True)
    print(
        f"{args.duration:g} s flight, {args.sensor.upper()} sensor: {len(records)} records "
        f"({len(scenario.optical_records())} optical)"
    )
    print(
        f"{'estimator':>18} {'pos RMSE mm':>12} {'att RMSE deg':>13} {'NEES':>6} "
        f"{'x real time':>12}"
    )
    for name, make in (
        ("sequential snapshot", None),
        ("EKF", EkfEstimator),
        ("fixed-lag 1 s", FixedLagEstimator),
        ("batch", BatchEstimator),
    ):
        t0 = time.perf_counter()
        # 3. process the records, get a trajectory with covariances
        traj = sequential_snapshot(config, records) if make is None else make(config).run(records)
        wall = time.perf_counter() - t0
        acc = ate(traj, scenario.truth_at, t_min_s=4.0)  # after the 3 s ramp from rest
        nees = f"{acc.nees_mean:6.2f}" if np.isfinite(acc.nees_mean) else "     -"
        print(
            f"{name:>18} {acc.pos_rmse_m * 1e3:12.4f} {np.rad2deg(acc.att_rmse_rad):13.5f} "
            f"{nees} {args.duration / wall:12.1f}"
        )
        traj.to_tum(args.out / f"{name.split()[0].lower()}_{args.sensor}.tum")
    print(f"TUM trajectories in {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
