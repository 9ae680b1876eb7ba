"""Snapshot-solver accuracy against the Cramer-Rao bound (Monte Carlo).

    python benchmarks/snapshot_accuracy.py [--runs 300] [--out benchmarks/results/...json]

CCD (seed 000): the P1-P10 poses of Table 6 with the anchors of Table 5, reading noise
sigma in {0.1, 0.3, 1, 3, 10} um, and the paper's 0.01 mm reading steps (quantised after
1 um noise; bound with sigma^2 = 1 um^2 + (10 um)^2 / 12). Estimators: the paper's
two-stage Rodrigues, two-stage SVD (Horn/Umeyama) and one-stage ML on the readings.
Reported: position and attitude RMSE as a ratio to the CRB's RMS (sqrt of the trace of the
inverse Fisher information of the readings), per pose and as the mean over P1-P10.

PSD (seed 001): 4-emitter PnP (DLT + Gauss-Newton) at the 44 positions where all four are
in view, impact noise 6.9 um (10 ms); RMSE / CRB likewise.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lumenpose.fusion.snapshot import (
    ccd_fisher,
    ccd_ml_pose,
    pnp,
    psd_fisher,
    rodrigues_transform,
    svd_transform,
)
from lumenpose.sensors.frames import so3_log, transform_to
from lumenpose.sensors.layouts import ccd_paper_anchors, psd_paper_emitters
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.paper_tables import ccd_pose_set
from lumenpose.sensors.psd import PsdCamera
from lumenpose.sensors.scenes import psd_paper_positions

SIGMAS_UM = (0.1, 0.3, 1.0, 3.0, 10.0)
QUANT_M = 1e-5
RESULTS = Path(__file__).resolve().parent / "results" / "snapshot_accuracy.json"


def _err(R, t, Re, te) -> tuple[float, float]:
    return float(np.sum((te - t) ** 2)), float(np.sum(so3_log(R.T @ Re) ** 2))


def ccd_point(sensor, quant, R, t, anchors, sigma_m, runs, rng) -> dict:
    r_true, valid = sensor.project(transform_to(R, t, anchors))
    keep = valid.sum(axis=1) >= 3
    X, U0 = anchors[keep], r_true[keep]
    noise_m = sigma_m if not quant else 1e-6
    eff = sigma_m if not quant else np.sqrt(1e-12 + QUANT_M**2 / 12)
    crb = np.linalg.inv(ccd_fisher(sensor, R, t, X, eff))
    bound_p, bound_a = np.sqrt(np.trace(crb[3:, 3:])), np.sqrt(np.trace(crb[:3, :3]))
    sq = {k: np.zeros(2) for k in ("rodrigues", "svd", "ml")}
    qs = LinearCcdSensor.paper(pixel_pitch_m=QUANT_M)
    for _ in range(runs):
        U = U0 + rng.normal(0.0, noise_m, U0.shape)
        if quant:
            U = np.column_stack([qs.units[i].quantise(U[:, i]) for i in range(U.shape[1])])
        pts = np.array([sensor.triangulate(u, eff).point_m for u in U])
        Rr, tr = rodrigues_transform(X, pts)
        Rs, ts = svd_transform(X, pts)
        sol = ccd_ml_pose(sensor, X, U, eff, init=(Rs, ts))
        for k, (Re, te) in (("rodrigues", (Rr, tr)), ("svd", (Rs, ts)), ("ml", (sol.R, sol.t))):
            sq[k] += _err(R, t, Re, te)
    out = {"n_anchors": int(keep.sum()), "crb_pos_um": bound_p * 1e6, "crb_att_urad": bound_a * 1e6}
    for k, v in sq.items():
        out[k] = {
            "pos_rmse_um": np.sqrt(v[0] / runs) * 1e6,
            "att_rmse_urad": np.sqrt(v[1] / runs) * 1e6,
            "pos_ratio": np.sqrt(v[0] / runs) / bound_p,
            "att_ratio": np.sqrt(v[1] / runs) / bound_a,
        }
    return out


def psd_block(runs: int, rng) -> dict:
    cam, E = PsdCamera.paper(), psd_paper_emitters()
    sigma = 6.9e-6
    sq, bp, ba, n = np.zeros(2), 0.0, 0.0, 0
    for R, t in psd_paper_positions():
        p = transform_to(R, t, E)
        if not cam.in_view(p).all():
            continue
        crb = np.linalg.inv(psd_fisher(cam, R, t, E, sigma))
        bp += np.trace(crb[3:, 3:])
        ba += np.trace(crb[:3, :3])
        m0 = cam.project(p)
        for _ in range(runs):
            Re, te = pnp(E, m0 + rng.normal(0, sigma, m0.shape), cam, sigma_m=sigma)
            sq += _err(R, t, Re, te)
        n += 1
    pos, att = np.sqrt(sq[0] / (n * runs)), np.sqrt(sq[1] / (n * runs))
    return {
        "positions": n,
        "sigma_um": sigma * 1e6,
        "pos_rmse_mm": pos * 1e3,
        "crb_pos_mm": np.sqrt(bp / n) * 1e3,
        "pos_ratio": pos / np.sqrt(bp / n),
        "att_rmse_deg": np.rad2deg(att),
        "crb_att_deg": np.rad2deg(np.sqrt(ba / n)),
        "att_ratio": att / np.sqrt(ba / n),
    }


def run(runs: int = 300, psd_runs: int | None = None, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    sensor, anchors = LinearCcdSensor.paper(), ccd_paper_anchors()
    conditions = [(f"{s:g} um", s * 1e-6, False) for s in SIGMAS_UM]
    conditions.append(("0.01 mm steps", 1e-6, True))
    ccd = {}
    for label, sigma, quant in conditions:
        per_pose = [
            ccd_point(sensor, quant, *ccd_pose_set(k), anchors, sigma, runs, rng) for k in range(10)
        ]
        mean = {
            k: {m: float(np.mean([p[k][m] for p in per_pose])) for m in ("pos_ratio", "att_ratio")}
            for k in ("rodrigues", "svd", "ml")
        }
        ccd[label] = {"per_pose": per_pose, "mean_ratio": mean}
    psd = psd_block(psd_runs if psd_runs is not None else max(runs // 3, 10), rng)
    return {"runs_per_point": runs, "ccd": ccd, "psd_pnp": psd}


def print_tables(res: dict) -> None:
    print(
        f"CCD snapshot accuracy, P1-P10 mean of RMSE / CRB ({res['runs_per_point']} runs "
        "per pose and noise level)"
    )
    print(
        f"{'reading noise':>14} | {'Rodrigues pos':>13} {'att':>6} | {'SVD pos':>8} {'att':>6} |"
        f" {'ML pos':>7} {'att':>6} | {'CRB pos P1':>11}"
    )
    for label, block in res["ccd"].items():
        m = block["mean_ratio"]
        print(
            f"{label:>14} | {m['rodrigues']['pos_ratio']:13.3f} "
            f"{m['rodrigues']['att_ratio']:6.3f} | {m['svd']['pos_ratio']:8.3f} "
            f"{m['svd']['att_ratio']:6.3f} | {m['ml']['pos_ratio']:7.3f} "
            f"{m['ml']['att_ratio']:6.3f} | {block['per_pose'][0]['crb_pos_um']:8.2f} um"
        )
    p = res["psd_pnp"]
    print(
        f"\nPSD 4-emitter PnP at {p['sigma_um']:.1f} um over {p['positions']} positions: "
        f"position RMSE {p['pos_rmse_mm']:.1f} mm (CRB {p['crb_pos_mm']:.1f} mm, ratio "
        f"{p['pos_ratio']:.3f}); attitude {p['att_rmse_deg']:.3f} deg (CRB "
        f"{p['crb_att_deg']:.3f}, ratio {p['att_ratio']:.3f})"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(args.runs)
    res["wall_s"] = time.perf_counter() - t0
    print_tables(res)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1, default=float) + "\n")
    print(f"\nwrote {args.out} ({res['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
