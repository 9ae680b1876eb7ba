"""Reproduce seed 000 (Wang, Xing, Tu, Sensors 2020): Tables 3-8 and the Figure 4 facts.

    lumenpose reproduce ccd            # tables, side by side with the paper
    lumenpose reproduce ccd --json out.json

Millimetres and degrees here (the paper's units); the library itself works in SI.
Table 6-8 are solved two ways: from exact readings of the printed anchors (errors at
machine precision), and with the truth on the exact 5000/12 mm grid while the solver uses
Table 2's printed, truncated coordinates (416.66 for 416.666...), which reproduces the size
of the paper's own errors.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from lumenpose.fusion.snapshot import ccd_two_stage
from lumenpose.sensors.frames import matrix_to_paper_euler, transform_to
from lumenpose.sensors.layouts import ccd_paper_anchors
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.paper_tables import (
    CCD_FIG4_CLOSEST_MM,
    CCD_POSES_PAPER_ESTIMATE,
    CCD_POSES_SET,
    CCD_TABLE3_MM,
    CCD_TABLE4_MM,
    CCD_TABLE5,
    CCD_TABLE7_MM,
    CCD_TABLE8_DEG,
    ccd_pose_set,
)


def exact_grid_anchors() -> np.ndarray:
    g = np.arange(1, 12, 2) * 5.0 / 12.0
    return np.array([[x, y, 3.0] for y in g for x in g])


def _f(v) -> str:
    return "[" + " ".join(f"{x:8.2f}" for x in np.asarray(v, dtype=float) + 0.0) + "]"


def solve_all(sensor: LinearCcdSensor, truth_anchors: np.ndarray, solver_anchors: np.ndarray):
    """Rodrigues poses at P1..P10: list of (position_mm, euler_deg)."""
    out = []
    for k in range(10):
        R, t = ccd_pose_set(k)
        r, valid = sensor.project(transform_to(R, t, truth_anchors))
        keep = valid.sum(axis=1) >= 3
        Re, te = ccd_two_stage(sensor, solver_anchors[keep], r[keep], "rodrigues")
        out.append((te * 1e3, np.rad2deg(matrix_to_paper_euler(Re))))
    return out


def error_stats(est) -> dict:
    pos = np.array([p for p, _ in est])
    ang = np.array([a for _, a in est])
    set_pos = np.array([p for p, *_ in CCD_POSES_SET])
    set_ang = np.array([a for _, *a in CCD_POSES_SET])
    ep, ea = np.abs(pos - set_pos), np.abs(ang - set_ang)
    stats = {}
    for i, k in enumerate("xyz"):
        stats[k] = (ep[:, i].max(), ep[:, i].mean(), ep[:, i].std())
    for i, k in enumerate(("pitch", "roll", "yaw")):
        stats[k] = (ea[:, i].max(), ea[:, i].mean(), ea[:, i].std())
    return stats


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH", help="also write the results as one JSON file")
    args = ap.parse_args(argv)
    sensor = LinearCcdSensor.paper()
    anchors = ccd_paper_anchors()
    doc: dict = {}

    print("Seed 000 reproduction (mm, deg). Erratum: P1 is at z = 500 mm (Table 6), not 1000.")
    print("\nTable 3 - readings at P1 (signed axis coordinate on CCD1..CCD4, mm)")
    R1, t1 = ccd_pose_set(0)
    rows3 = []
    for a, paper in CCD_TABLE3_MM.items():
        ours = sensor.project_raw(transform_to(R1, t1, anchors[[a - 1]]))[0] * 1e3
        valid = sensor.project(transform_to(R1, t1, anchors[[a - 1]]))[1][0]
        diff = np.abs(ours - paper).max()
        rows3.append(
            {
                "anchor": a,
                "ours_mm": ours.tolist(),
                "paper_mm": list(paper),
                "valid": valid.tolist(),
                "max_abs_diff_mm": diff,
            }
        )
        print(
            f"  A{a:<2} ours  "
            + "  ".join(f"{v:8.3f}" for v in ours)
            + f"   valid {''.join('1' if v else '0' for v in valid)}"
        )
        print(
            "      paper "
            + "  ".join(f"{v:8.2f}" for v in paper)
            + f"   max |diff| {diff:.4f} (paper truncates)"
        )
    doc["table3"] = rows3

    print("\nTable 4 - anchors in the sensor frame at P1 (mm)")
    rows4 = []
    for a, paper4 in CCD_TABLE4_MM.items():
        ours = transform_to(R1, t1, anchors[[a - 1]])[0] * 1e3
        rows4.append({"anchor": a, "ours_mm": ours.tolist(), "paper_mm": list(paper4)})
        print(f"  A{a:<2} ours {_f(ours)}   paper {_f(paper4)}")
    doc["table4"] = rows4

    print("\nTable 5 - anchors in view (valid on >= 3 of 4 CCDs)")
    rows5, all_match = [], True
    for k in range(10):
        R, t = ccd_pose_set(k)
        seen = tuple((np.flatnonzero(sensor.measurable(transform_to(R, t, anchors))) + 1).tolist())
        ok = seen == CCD_TABLE5[k]
        all_match &= ok
        rows5.append({"pose": f"P{k + 1}", "ours": seen, "paper": CCD_TABLE5[k], "match": ok})
        print(f"  P{k + 1:<2} {'match' if ok else 'DIFFER'}  {', '.join(f'A{i}' for i in seen)}")
    doc["table5"] = {"rows": rows5, "all_match": all_match}

    exact = solve_all(sensor, anchors, anchors)
    grid = solve_all(sensor, exact_grid_anchors(), anchors)
    print("\nTable 6 - poses by the Rodrigues transform (position mm; pitch, roll, yaw deg)")
    rows6 = []
    for k in range(10):
        (sp, *sa), (pp, *pa) = CCD_POSES_SET[k], CCD_POSES_PAPER_ESTIMATE[k]
        print(f"  P{k + 1:<2} set   {_f(sp)} {_f(sa)}")
        print(f"      paper {_f(pp)} {_f(pa)}")
        print(f"      ours* {_f(grid[k][0])} {_f(np.round(grid[k][1], 6))}")
        rows6.append(
            {
                "pose": f"P{k + 1}",
                "set": [sp, sa],
                "paper": [pp, pa],
                "ours_exact": [exact[k][0].tolist(), exact[k][1].tolist()],
                "ours_printed_grid": [grid[k][0].tolist(), grid[k][1].tolist()],
            }
        )
    print("  (* truth on the exact 5000/12 mm grid, solved with the printed Table 2)")
    doc["table6"] = rows6

    st_exact, st_grid = error_stats(exact), error_stats(grid)
    print("\nTables 7-8 - error statistics: max / mean / std")
    print(f"  {'':6} {'paper':>24} {'ours, printed grid':>26} {'ours, exact readings':>28}")
    paper_stats = {**CCD_TABLE7_MM, **CCD_TABLE8_DEG}
    for name in ("x", "y", "z", "pitch", "roll", "yaw"):
        units = "mm" if name in "xyz" else "deg"

        def fmt(s):
            return " / ".join(f"{v:.4f}" if v > 1e-4 else f"{v:.0e}" for v in s)

        print(
            f"  {name:6} {fmt(paper_stats[name]):>24} {fmt(st_grid[name]):>26} "
            f"{fmt(st_exact[name]):>28} {units}"
        )
    doc["tables7_8"] = {"paper": paper_stats, "ours_printed_grid": st_grid, "ours_exact": st_exact}
    worst = max(st_grid[n][0] / paper_stats[n][0] for n in paper_stats)
    print(f"  worst ratio of our max error to the paper's: {worst:.2f} (<= 1: as small or smaller)")

    print("\nFigure 4 - field of view")
    closest = sensor.closest_measurable_height() * 1e3
    print(f"  closest measurable distance: {closest:.1f} mm (paper {CCD_FIG4_CLOSEST_MM:.0f})")
    layers = []
    for h in (0.5, 1.0, 2.0, 3.0, 4.0):
        w4 = sensor.fov_half_width(h, 0, min_units=4) * 1e3
        w3 = sensor.fov_half_width(h, 0) * 1e3
        layers.append(
            {"height_mm": h * 1e3, "square_half_width_mm": w4, "three_unit_arm_half_width_mm": w3}
        )
        print(
            f"  layer {h * 1e3:6.0f} mm: all 4 CCDs: square |x|,|y| <= {w4:6.1f} mm; "
            f">= 3 CCDs: cross, arms to {w3:6.1f} mm"
        )
    doc["figure4"] = {
        "closest_mm": closest,
        "paper_closest_mm": CCD_FIG4_CLOSEST_MM,
        "layers": layers,
    }

    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=1, default=float)
        print(f"\nwrote {args.json}")
    return 0 if all_match else 1


if __name__ == "__main__":
    sys.exit(main())
