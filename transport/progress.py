"""Progress bars on long work (replay, smoothing, simulated device streams): tqdm on stderr
when stderr is a terminal, silent in pipes and logs. ``LUMENPOSE_PROGRESS=1`` forces them
on, ``=0`` off."""

from __future__ import annotations

import os
import sys


def progress(iterable=None, total: int | None = None, desc: str = "", unit: str = "it"):
    from tqdm import tqdm

    env = os.environ.get("LUMENPOSE_PROGRESS")
    disable = None if env is None else env == "0"  # None: tqdm's "off unless a TTY"
    return tqdm(
        iterable, total=total, desc=desc, unit=unit, disable=disable, leave=False, file=sys.stderr
    )
