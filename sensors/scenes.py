"""Static scenes of the papers' experiments (simulation side; no estimation).

:func:`psd_paper_positions` lays out seed 001's 44 receiver positions: a 6 x 8 grid over
~1.25 x 1.75 m centred on emitter 2 with its four corners dropped (the paper shows the
positions only in its Figure 7; the count, area and centre are from Sec. 4), on the plane
2478 mm below the emitters (Sec. 5.2), each with its own yaw.
"""

from __future__ import annotations

import numpy as np

from .frames import rot_z
from .layouts import psd_paper_emitters
from .paper_tables import PSD_AREA_MM, PSD_HEIGHT_MM


def psd_paper_positions(seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """44 level receiver poses ``(world_R_sensor, t_m)`` of seed 001's experiment."""
    rng = np.random.default_rng(seed)
    e2 = psd_paper_emitters()[1]
    nx, ny = 6, 8
    xs = np.linspace(-0.5, 0.5, nx) * PSD_AREA_MM[0] * 1e-3
    ys = np.linspace(-0.5, 0.5, ny) * PSD_AREA_MM[1] * 1e-3
    z = e2[2] - PSD_HEIGHT_MM * 1e-3
    poses = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            if i in (0, nx - 1) and j in (0, ny - 1):
                continue
            poses.append((rot_z(rng.uniform(-np.pi, np.pi)), np.array([e2[0] + x, e2[1] + y, z])))
    return poses
