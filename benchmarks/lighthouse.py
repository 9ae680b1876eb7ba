"""Lighthouse on real flights: lumenpose's estimators and the Crazyflie's own on the
Bitcraze positioning dataset, scored by one procedure (``lumenpose.transport.bitcraze``).

    python benchmarks/lighthouse.py [--data DIR] [--estimators ekf onboard batch]

``DIR`` (default ``../shared/datasets/bitcraze-lh2``, beside the checkout) holds the
dataset's folders; the logs of ``LOGS`` there are run. Per log and estimator: mean,
median, RMSE, p95, max (mm) and coverage on the dataset's own subset and on every
mocap-valid sample, and the run time. The dataset is not ours to redistribute: it is read from
where it is, never copied. Results: benchmarks/results/lighthouse.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.transport.bitcraze import evaluate

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "bitcraze-lh2"
#: the hand-held crossing-beam logs are left out until their scoring reproduces the
#: dataset's own figure for the on-board estimate (24-27 mm): it gives 596-754 mm today,
#: so something in reading those logs (the fixes, their subset, or the clock) is wrong
LOGS = (("lh2_kalman_flight", 0),)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument(
        "--estimators", nargs="+", default=["ekf", "batch", "batch_stations", "onboard"]
    )
    ap.add_argument("--out", default="out/lighthouse")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not data.is_dir():
        print(f"lighthouse: no dataset at {data} (--data DIR)")
        return 2
    runs = []
    for folder, nn in LOGS:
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
        write_results("lighthouse", {"runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
