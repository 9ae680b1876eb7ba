"""Writes benchmarks/README.md: what each benchmark measures, and its tables, regenerated
from benchmarks/results/*.json (the figures live there and in commit messages, not in
docstrings, where they would rot unseen).

    python benchmarks/report.py            # rewrite benchmarks/README.md
    python benchmarks/report.py --check    # exit 1 if README.md is not what results/ give
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

INTRO = """# Benchmarks

Each script prints its tables and writes `results/<name>.json` (`make bench` runs them all).
This page is generated from those files by `python benchmarks/report.py`; compare figures
as ratios within one run (the machines are shared and their speed varies by several times).

| script | measures |
|---|---|
| `snapshot_accuracy.py` | the papers' snapshot solvers against their Cramer-Rao bounds |
| `fusion_accuracy.py` | EKF, fixed-lag and batch on nine flights against the bounds; faults |
| `robustness.py` | the same outside the matched regime: IMU rates and realism, layouts, mismatch |
| `fusion_speed.py` | real-time factors, the EKF's parts, batch marginals, custom vs built-in |
| `speed_ab.py` | the estimators' speed, this tree against another commit's, in one run |
| `ccd_centroid.py` | CCD spot detectors against the spot-position bound |
| `psd_precision.py` | PSD I/Q precision against integration time and distance |
| `transport.py` | the fusion node on loopback: latency against a relay, agents per node |
| `faults.py` | the fusion node attacked live: hostile payloads, maps, reboots, floods |
| `lighthouse.py` | a simulated Lighthouse agent vs the bounds; real flights vs mocap |
"""


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _table(head: list[str], rows: list[list]) -> str:
    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return "-" if v is None else str(v)

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def fusion_accuracy(d: dict) -> str:
    rows = []
    for sc in d["scenarios"]:
        by = {r["estimator"]: r for r in sc["rows"]}
        rows.append(
            [sc["scenario"]]
            + [by.get(e, {}).get("pos_rmse_mm") for e in ("snapshot", "ekf", "fixed_lag", "batch")]
            + [sc["crb_pos_mm"], sc["filter_bound_pos_mm"], by.get("ekf", {}).get("nees")]
        )
    head = ["scenario", "snapshot", "EKF", "fixed-lag", "batch", "smoothing CRB",
            "filtering bound", "EKF NEES"]  # fmt: skip
    out = f"## fusion_accuracy ({d['written']})\n\nPosition RMSE (mm).\n\n" + _table(head, rows)
    multi = d.get("multi_sensor")
    if multi:
        rows = [[m["agent"], m["case"], m["ekf_rmse_mm"], m.get("ekf_max_mm"),
                 m.get("batch_rmse_mm"), m.get("batch_max_mm"), m["crb_fused_mm"],
                 m["note"] or "-"] for m in multi]  # fmt: skip
        head = ["agent", "case", "EKF", "EKF max", "batch", "batch max", "fused CRB", "note"]
        out += ("\n\nSeveral sensors: the optical sensor out of view 2 s in every 6, scored at "
                "the ranges' times (mm).\n\n" + _table(head, rows))  # fmt: skip
    return out


def robustness(d: dict) -> str:
    rows = []
    for c in d["cells"]:
        by = {r["estimator"]: r for r in c["rows"]}
        ekf = by.get("ekf", {})
        rows.append(
            [c["cell"], c["detections_per_s"], c["ekf_restarts"], ekf.get("pos_rmse_mm")]
            + [ekf.get("ratio_bound"), ekf.get("nees"), ekf.get("max_over_rmse")]
            + [by.get(e, {}).get("pos_rmse_mm") for e in ("fixed_lag", "batch")]
            + [by.get("batch", {}).get("ratio_bound"), ekf.get("outage_s"), c["longest_data_gap_s"]]
        )
    head = ["cell", "detections/s", "EKF restarts", "EKF mm", "EKF / filtering bound",
            "EKF NEES", "EKF max / RMSE", "fixed-lag mm", "batch mm", "batch / CRB",
            "outage s", "data gap s"]  # fmt: skip
    out = (
        f"## robustness ({d['written']}, {d['duration_s']:g} s, after {d['t_min_s']:g} s)\n\n"
        "Position RMSE; the bounds are the matched scenario's.\n\n" + _table(head, rows)
    )
    starts = d.get("startups") or []
    if starts:
        srows = [[s["cell"], s["starts"], s["nees9_mean"], "{:.1f}-{:.1f}".format(*s["nees9_band"]),
                  s["nees9_max"], s["pos_err_max_mm"], s["delay_median_s"], s["delay_max_s"]]
                 for s in starts]  # fmt: skip
        shead = ["start-up, joined late", "starts", "NEES (9 dof) mean", "95 % band",
                 "NEES max", "position error max mm", "delay median s", "delay max s"]  # fmt: skip
        out += (
            "\n\nThe state the start-up graph hands to the filter, joining at 0, 3.1, 5.7, "
            "8.3 and 10.1 s on three seeds: attitude, position and velocity against the "
            "truth.\n\n" + _table(shead, srows)
        )
    return out


def fusion_speed(d: dict) -> str:
    rows = [
        [sensor, est, r["realtime_factor"], r["wall_s"], r["pos_rmse_mm"]]
        for sensor, by in d["realtime"].items()
        for est, r in by.items()
    ]
    head = ["flight", "estimator", "x real time", "wall s", "position RMSE mm"]
    return f"## fusion_speed ({d['written']}, {d['duration_s']:g} s flights)\n\n" + _table(
        head, rows
    )


def speed_ab(d: dict) -> str:
    rows = [
        [case, d["duration_s"] / d["wall_s"]["this tree"][case],
         d["duration_s"] / d["wall_s"][d["against"]][case], up]
        for case, up in d["speedup"].items()
    ]  # fmt: skip
    head = ["case", "this tree, x real time", f"{d['against']}, x real time", "speed-up"]
    return (
        f"## speed_ab ({d['written']}, {d['duration_s']:g} s flights, best of {d['rounds']})"
        "\n\n" + _table(head, rows)
    )


def transport(d: dict) -> str:
    lr = d["latency_rounds"]
    rows = [
        ["node / relay median latency", lr["ratio_median"]],
        ["node median latency, ms", lr["node_ms_median"]],
        ["relay median latency, ms", lr["relay_ms_median"]],
        ["node work alone, records/s", d["ceiling"]["records_per_s"]],
        ["... once the agent has started", d["ceiling"].get("steady_records_per_s")],
        ["agents, one node", d["agents_kept_up"]],
        ["agents, one node, IMU batched", d["agents_batched_kept_up"]],
        ["agents, two nodes", d["machine_agents_kept_up"]],
        ["agents, two nodes, IMU batched", d["machine_batched_agents_kept_up"]],
    ]
    return f"## transport ({d['written']})\n\n" + _table(["figure", "value"], rows)


def faults(d: dict) -> str:
    rows = []
    for c in d["cells"]:
        st = c.get("status", {})
        rows.append(
            [f"{c['cell']} ({c.get('sensor', 'ccd')})"]
            + ["yes" if c.get("node_alive") and c.get("exit_code") == 0 else "NO"]
            + [c.get(k) for k in ("nonfinite_poses", "outage_s", "pos_rmse_mm", "pos_max_mm")]
            + [c.get("pose_rate_fraction"), c.get("latency_ms_p99")]
            + [(st.get("refused_payloads") or 0) + (st.get("refused_records") or 0)]
            + [st.get("map_conflicts"), c.get("rss_mib_start"), c.get("rss_mib_end")]
        )
    head = ["cell", "node up", "non-finite poses", "outage s", "RMSE mm", "max mm",
            "pose rate / nominal", "p99 latency ms", "refused", "map conflicts",
            "RSS MiB before", "after"]  # fmt: skip
    return (
        f"## faults ({d['written']}, {d['seconds']:g} s flights, fault at {d['t_fault_s']:g} s)"
        "\n\nErrors of the poses after the fault; the node with `--reorder-ms 0`.\n\n"
        + _table(head, rows)
    )


def lighthouse(d: dict) -> str:
    rows = [
        [run["log"], name, subset]
        + [r[subset][k] for k in ("mean_mm", "median_mm", "rmse_mm", "p95_mm", "max_mm")]
        + [r[subset]["coverage"], r["seconds"]]
        for run in d["runs"]
        for name, r in run["estimators"].items()
        for subset in ("dataset", "all")
    ]
    head = ["log", "estimator", "scored on", "mean mm", "median mm", "RMSE mm", "p95 mm",
            "max mm", "coverage", "run s"]  # fmt: skip
    sim = [[s["scenario"], r["estimator"], r["pos_rmse_mm"], r["pos_ratio_crb"],
            r["pos_ratio_filter_bound"], r["nees"], r["realtime_factor"]]
           for s in d.get("simulated", []) for r in s["rows"]]  # fmt: skip
    sim_head = ["scenario", "estimator", "pos RMSE mm", "pos/CRB", "pos/filtering bound",
                "NEES", "x real time"]  # fmt: skip
    return (
        f"## lighthouse ({d['written']})\n\n"
        + (
            "A simulated agent (two stations, 1e-4 rad sweeps), RMSE after 4 s against the "
            "smoothing (CRB) and filtering bounds.\n\n" + _table(sim_head, sim) + "\n\n"
            if sim
            else ""
        )
        + "Real flights, scored by one procedure (LED clock map refined "
        "+-100 ms, rigid fit): `dataset` drops what the dataset's own scoring drops, `all` "
        "keeps every mocap-valid sample in the estimate's span. Coverage: of the "
        "mocap-valid samples.\n\n" + _table(head, rows)
    )


def render() -> str:
    parts = [INTRO]
    for name, fn in (("fusion_accuracy", fusion_accuracy), ("robustness", robustness),
                     ("fusion_speed", fusion_speed), ("speed_ab", speed_ab),
                     ("transport", transport),
                     ("faults", faults), ("lighthouse", lighthouse)):  # fmt: skip
        d = _load(name)
        if d is not None:
            parts.append(fn(d))
    return "\n\n".join(parts) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    text, out = render(), HERE / "README.md"
    if args.check:
        same = out.exists() and out.read_text() == text
        print("benchmarks/README.md is " + ("current" if same else "stale: run report.py"))
        return 0 if same else 1
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
