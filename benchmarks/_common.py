"""Shared helpers of the benchmark scripts: timing, results files, table printing."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def write_results(name: str, doc: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    doc = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
        },
        "written": time.strftime("%Y-%m-%d %H:%M:%S"),
        **doc,
    }
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return path


def fmt_table(header: list[str], rows: list[list]) -> str:
    cells = [[str(h) for h in header]] + [
        [c if isinstance(c, str) else "-" if c is None else f"{c:.4g}" for c in r] for r in rows
    ]
    w = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in cells]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)
