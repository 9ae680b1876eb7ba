"""Reproduce seed 001 (De-La-Llana-Calvo et al., Sensors 2020) in simulation: Tables 2-5.

    lumenpose reproduce psd [--trials 100] [--json out.json]

Setup simulated: emitters of Table 1, 44 level receiver positions over ~1.25 x 1.75 m
centred on emitter 2, 2478 mm below the emitters, f = 7.08 mm, usable PSD radius 3.5 mm.
Errors are mean / std / max of the 3-D error (Eqs. 16-18) over the positions where the
emitters used are in view, averaged over ``--trials`` Monte-Carlo draws.

Error sources, two scenarios (and nothing else: no lens distortion residual, no gain
drift, no multipath - the sources the paper names as dominant but does not quantify):
  A  "10 ms":   impact-point noise 6.9 um 1-sigma per axis (the paper's 5.9 mm 2-sigma
                precision at 10 ms, Sec. 5.2), exact emitter positions.
  B  "15 s + survey": the paper's accuracy runs integrate 15 s (noise 6.9 um x sqrt(10 ms /
                15 s) = 0.18 um) but the emitter positions are known to ~5 mm (Sec. 4):
                a 5 mm 1-sigma survey error per axis, one draw per trial.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from lumenpose.fusion.snapshot import pnp, psd_one_emitter, psd_two_emitters
from lumenpose.sensors.frames import rot_z, rotation_angle, transform_to
from lumenpose.sensors.layouts import psd_paper_emitters
from lumenpose.sensors.paper_tables import (
    PSD_EMITTER_SURVEY_SIGMA_MM,
    PSD_FOCAL_MM,
    PSD_HEIGHT_MM,
    PSD_PRECISION_10MS_MM,
    PSD_TABLE2_MM,
    PSD_TABLE3_MM,
    PSD_TABLE4_DEG,
    PSD_TABLE5_MM,
)
from lumenpose.sensors.psd import PsdCamera
from lumenpose.sensors.scenes import psd_paper_positions

SIGMA_10MS_M = 6.9e-6
SCENARIOS = {
    "A_10ms": {"sigma_m": SIGMA_10MS_M, "survey_m": 0.0},
    "B_15s_survey": {
        "sigma_m": SIGMA_10MS_M * np.sqrt(0.01 / 15.0),
        "survey_m": PSD_EMITTER_SURVEY_SIGMA_MM * 1e-3,
    },
}


def stats(errors) -> tuple[float, float, float]:
    e = np.asarray(errors, dtype=float)
    return float(e.mean()), float(e.std()), float(e.max())


def run_trial(cam, poses, rng, sigma_m, survey_m) -> dict[str, list[float]]:
    E_true = psd_paper_emitters()
    E = E_true + rng.normal(0.0, survey_m, E_true.shape)  # what the solver believes
    out: dict[str, list[float]] = {}

    def add(key, v):
        out.setdefault(key, []).append(v)

    for R, t in poses:
        p = transform_to(R, t, E_true)
        seen = cam.in_view(p)
        m = cam.project(p) + rng.normal(0.0, sigma_m, (4, 2))
        for e in (2, 3):
            if seen[e - 1]:
                est = psd_one_emitter(cam, E[e - 1], m[e - 1], R, t[2])
                add(f"one_{e}", np.linalg.norm(est - t) * 1e3)
        for a, b in ((2, 4), (3, 4)):
            if seen[a - 1] and seen[b - 1]:
                idx = [a - 1, b - 1]
                _, te, _ = psd_two_emitters(cam, E[idx], m[idx])
                add(f"two_{a}{b}_calc", np.linalg.norm(te - t) * 1e3)
                _, te, _ = psd_two_emitters(cam, E[idx], m[idx], height_m=E[idx, 2].mean() - t[2])
                add(f"two_{a}{b}_known", np.linalg.norm(te - t) * 1e3)
        if seen.all():
            _, te = pnp(E, m, cam, sigma_m=sigma_m)
            add("pnp4", np.linalg.norm(te - t) * 1e3)
    # rotation test (Table 4): under emitter 2, 34 angles, emitters 1 and 4
    t = np.array([*E_true[1, :2], E_true[1, 2] - PSD_HEIGHT_MM * 1e-3])
    for yaw in np.linspace(-np.pi, np.pi, 34, endpoint=False):
        R = rot_z(yaw)
        m = cam.project(transform_to(R, t, E_true[[0, 3]])) + rng.normal(0, sigma_m, (2, 2))
        Re, _, _ = psd_two_emitters(cam, E[[0, 3]], m)
        add("rotation_14", np.rad2deg(rotation_angle(Re, R)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    cam = PsdCamera.paper()
    poses = psd_paper_positions()
    results: dict = {}
    for name, sc in SCENARIOS.items():
        rng = np.random.default_rng(args.seed)
        acc: dict[str, list] = {}
        for _ in range(args.trials):
            for k, v in run_trial(cam, poses, rng, sc["sigma_m"], sc["survey_m"]).items():
                acc.setdefault(k, []).append(stats(v))
        results[name] = {k: np.mean(v, axis=0).tolist() for k, v in acc.items()}

    a2 = np.sqrt(5.991) * SIGMA_10MS_M * 1e3 * PSD_HEIGHT_MM / PSD_FOCAL_MM  # mm
    print("Seed 001 reproduction in simulation (mm, deg): mean / std / max")
    print(
        f"precision at 10 ms: 2-sigma semi-major axis sqrt(5.991) x 6.9 um x H/f = {a2:.2f} mm "
        f"(paper {PSD_PRECISION_10MS_MM} mm)"
    )
    rows = [
        ("Table 2  one emitter, #2 (centre)", "one_2", PSD_TABLE2_MM[2]),
        ("Table 2  one emitter, #3 (corner)", "one_3", PSD_TABLE2_MM[3]),
        ("Table 3  emitters 2-4, height calc.", "two_24_calc", PSD_TABLE3_MM[(2, 4)][0]),
        ("Table 3  emitters 2-4, height known", "two_24_known", PSD_TABLE3_MM[(2, 4)][1]),
        ("Table 3  emitters 3-4, height calc.", "two_34_calc", PSD_TABLE3_MM[(3, 4)][0]),
        ("Table 3  emitters 3-4, height known", "two_34_known", PSD_TABLE3_MM[(3, 4)][1]),
        ("Table 4  rotation, emitters 1-4 (deg)", "rotation_14", PSD_TABLE4_DEG),
        ("Table 5  4 emitters, DLT + GN (CPC)", "pnp4", PSD_TABLE5_MM),
    ]

    def fmt(s):
        return " / ".join(f"{v:6.3f}" if v < 1 else f"{v:6.1f}" for v in s)

    print(f"{'':40} {'paper':>24} {'A: 10 ms noise':>24} {'B: 15 s + 5 mm survey':>24}")
    table = []
    for label, key, paper in rows:
        a, b = results["A_10ms"].get(key), results["B_15s_survey"].get(key)
        print(f"{label:40} {fmt(paper):>24} {fmt(a):>24} {fmt(b):>24}")
        table.append(
            {"row": label, "key": key, "paper": list(paper), "A_10ms": a, "B_15s_survey": b}
        )
    print("Neither scenario models lens-distortion residuals, anode gain drift or multipath.")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "trials": args.trials,
                    "scenarios": SCENARIOS,
                    "rows": table,
                    "precision_10ms_mm": a2,
                },
                fh,
                indent=1,
                default=float,
            )
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
