"""Same-run A/B of the estimators' speed: this tree against another commit's, public API only.

    python benchmarks/speed_ab.py [--against REV] [--duration 20] [--rounds 3] [--quick]

The machine is shared and its speed varies by the minute, so a figure remembered from
another day says little; a ratio measured in one run does. For ``REV`` (default
``HEAD``: the last commit, against the work tree) the script exports that commit's tree,
links it as a package (``lumenpose/{__init__.py, sensors, fusion, transport}``, as
``setup.py`` maps them) and times, in alternating subprocesses of the same interpreter
(each tree's numba kernels compiled and loaded in a warm-up run first), what a user calls:
``simulate(preset("flight", sensor, duration), 1)`` then ``EkfEstimator(config).run(records)``
for the CCD and PSD flights (1 kHz IMU) and a Lighthouse flight (100 Hz instantaneous IMU),
and ``FixedLagEstimator`` / ``BatchEstimator`` on the CCD flight unless ``--quick``. Each
cell is the best of ``--rounds`` runs. Writes ``benchmarks/results/speed_ab.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results

ROOT = Path(__file__).resolve().parent.parent
PROBE = Path(__file__).resolve()
CASES = {  # name -> (sensor, estimator, preset keywords)
    "ekf ccd": ("ccd", "EkfEstimator", {}),
    "ekf psd": ("psd", "EkfEstimator", {}),
    "ekf lighthouse": (
        "lighthouse",
        "EkfEstimator",
        {"imu_rate_hz": 100.0, "imu_semantics": "instantaneous"},
    ),  # fmt: skip
    "fixed_lag ccd": ("ccd", "FixedLagEstimator", {}),
    "batch ccd": ("ccd", "BatchEstimator", {}),
}


def _linked_tree(src: Path, dest: Path) -> Path:
    """``dest/lumenpose`` linking ``src``'s folders the way ``setup.py`` installs them."""
    pkg = dest / "lumenpose"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").symlink_to(src / "lumenpose" / "__init__.py")
    for d in ("sensors", "fusion", "transport"):
        (pkg / d).symlink_to(src / d)
    return dest


def _export(rev: str, dest: Path) -> Path:
    """The tree of commit ``rev`` in ``dest/src`` (``git archive``: no work tree changes)."""
    out = dest / "src"
    out.mkdir(parents=True)
    data = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev],
        check=True, capture_output=True,
    ).stdout  # fmt: skip
    tar_path = dest / "tree.tar"
    tar_path.write_bytes(data)
    with tarfile.open(tar_path) as tar:
        tar.extractall(out, filter="data")
    return out


def _probe(path: Path, cases: list[str], duration_s: float) -> dict:
    """Run this file as the probe with ``path`` first on ``sys.path``."""
    env = dict(os.environ, PYTHONPATH=str(path))
    cmd = [sys.executable, str(PROBE), "--probe", json.dumps([cases, duration_s])]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def probe_main(arg: str) -> int:
    """In the subprocess: time each case through the public API of whatever ``lumenpose``
    is first on the path; print one JSON line ``{case: wall_s, "where": path}``."""
    import lumenpose
    from lumenpose import FusionConfig, preset, simulate

    cases, duration_s = json.loads(arg)
    out = {"where": str(Path(lumenpose.__file__).resolve().parent.parent)}
    for name in cases:
        sensor, cls_name, kw = CASES[name]
        cls = getattr(lumenpose, cls_name)
        warm = simulate(preset("hover", sensor, 1.0, **kw), 0)
        cls(FusionConfig.from_scenario(warm)).run(warm.records)  # kernels loaded
        sc = simulate(preset("flight", sensor, duration_s, **kw), 1)
        cfg = FusionConfig.from_scenario(sc)
        t0 = time.perf_counter()
        cls(cfg).run(sc.records)
        out[name] = time.perf_counter() - t0
    print(json.dumps(out))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD", help="the commit to compare with")
    ap.add_argument("--duration", type=float, default=20.0, help="flight seconds")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="the EKF cases only")
    ap.add_argument("--probe", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe is not None:
        return probe_main(args.probe)
    cases = [c for c in CASES if not (args.quick and not c.startswith("ekf"))]
    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", args.against],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="lumenpose-ab-") as tmp:
        tmp_path = Path(tmp)
        other = _export(rev, tmp_path / "b")
        trees = {
            "this tree": (_linked_tree(ROOT, tmp_path / "a"), ROOT),
            rev: (_linked_tree(other, tmp_path / "b" / "pkg"), other),
        }
        best: dict[str, dict[str, float]] = {t: {} for t in trees}
        for _ in range(args.rounds):  # alternate: the machine's drift hits both alike
            for tree, (path, src) in trees.items():
                res = _probe(path, cases, args.duration)
                if Path(res["where"]) != src.resolve():  # never the same tree twice
                    raise RuntimeError(f"{tree}: imported lumenpose from {res['where']}")
                for c in cases:
                    best[tree][c] = min(best[tree].get(c, float("inf")), res[c])
    a, b = best["this tree"], best[rev]
    rows = [[c, args.duration / a[c], args.duration / b[c], b[c] / a[c]] for c in cases]
    print(f"Same-run A/B, {args.duration:g} s flights, best of {args.rounds} (x real time)")
    print(fmt_table(["case", "this tree", rev, "speed-up"], rows))
    path = write_results(
        "speed_ab",
        {
            "against": rev,
            "duration_s": args.duration,
            "rounds": args.rounds,
            "wall_s": best,
            "speedup": {c: b[c] / a[c] for c in cases},
        },
    )
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
