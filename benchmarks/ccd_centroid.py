"""CCD spot centre estimators against the Cramer-Rao bound, and centroiding throughput.

    python benchmarks/ccd_centroid.py [--lines 2000] [--quick]

For each spot brightness (SNR) and line-spread width: bias and sigma of the reading error
of the centroid, parabolic and Gaussian (log-parabola) estimators, beside the CRB of the
spot position (Poisson + read noise). The default exposure
(``lumenpose.sensors.ccd_line.Exposure``) is marked. Throughput: lines/s of
:func:`lumenpose.sensors.ccd_line.detect_spots` on 3648-pixel lines.
Results: benchmarks/results/ccd_centroid.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

from lumenpose.sensors.ccd_line import (
    Exposure,
    LineSensorSpec,
    detect_spots,
    simulate_lines,
    spot_crb_m,
)

METHODS = ("centroid", "parabola", "gaussian")


def run(
    n_lines: int = 2000,
    spots=(1_500, 7_000, 20_000, 100_000, 400_000),
    widths=(1.0, 2.0, 4.0),
    seed: int = 0,
) -> dict:
    spec, ex = LineSensorSpec(), Exposure()
    rng = np.random.default_rng(seed)
    rows = []
    for w in widths:
        for n_e in spots:
            r = rng.uniform(0.062, 0.088, n_lines)
            L = simulate_lines(spec, r, n_e, rng, w, ex.background_e)
            crb = spot_crb_m(spec, 0.075, n_e, w, ex.background_e)
            for m in METHODS:
                res = detect_spots(L, spec, m)
                e = res.reading_m - r
                ok = np.isfinite(e)
                rows.append(
                    {
                        "spot_e": n_e,
                        "lsf_sigma_px": w,
                        "method": m,
                        "snr_median": float(np.median(res.snr)),
                        "bias_um": float(np.mean(e[ok]) * 1e6),
                        "sigma_um": float(np.std(e[ok]) * 1e6),
                        "crb_um": crb * 1e6,
                        "ratio_crb": float(np.std(e[ok]) / crb),
                        "predicted_sigma_um": float(np.nanmedian(res.sigma_m) * 1e6),
                        "detected": float(ok.mean()),
                        "default": bool(n_e == ex.spot_e and w == ex.lsf_sigma_px),
                    }
                )
    # throughput on one core, default exposure
    L = simulate_lines(spec, rng.uniform(0.062, 0.088, 5000), ex.spot_e, rng)
    detect_spots(L[:10], spec)
    t0 = time.perf_counter()
    for _ in range(3):
        detect_spots(L, spec, "centroid")
    lines_per_s = 3 * len(L) / (time.perf_counter() - t0)
    return {"rows": rows, "lines_per_s": lines_per_s, "n_lines": n_lines}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=2000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    res = run(200 if args.quick else args.lines)
    print(
        fmt_table(
            [
                "spot e-",
                "LSF px",
                "method",
                "SNR",
                "bias um",
                "sigma um",
                "CRB um",
                "sigma/CRB",
                "predicted um",
                "detected",
                "",
            ],
            [
                [
                    r["spot_e"],
                    r["lsf_sigma_px"],
                    r["method"],
                    r["snr_median"],
                    r["bias_um"],
                    r["sigma_um"],
                    r["crb_um"],
                    r["ratio_crb"],
                    r["predicted_sigma_um"],
                    r["detected"],
                    "<- default" if r["default"] else "",
                ]
                for r in res["rows"]
            ],
        )
    )
    print(
        f"\ncentroiding throughput: {res['lines_per_s']:.0f} lines/s of 3648 pixels (goal >= 20000)"
    )
    print(f"wrote {write_results('ccd_centroid', res)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
