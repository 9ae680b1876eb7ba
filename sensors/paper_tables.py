"""The papers' own numbers, transcribed once, for reproductions, tests and benchmarks.

Seed 000 (CCD): Tables 3-8 in millimetres and degrees, as printed. Seed 001 (PSD):
the reference figures of Tables 2-5 and Sec. 5.2. Erratum (docs/design.md): seed 000's text puts
P1 at z = 1000 mm, but its Table 4 (anchor z in POSCS = 2500 mm under a 3000 mm ceiling)
and Table 6 put it at z = 500 mm; Table 6 is right and is what is used here.
"""

from __future__ import annotations

import numpy as np

from .frames import paper_euler_to_matrix

# Table 6 "set value": position (mm), pitch alpha, roll beta, yaw gamma (deg)
CCD_POSES_SET = (
    ((500.00, 500.00, 500.00), 0.00, 0.00, -25.00),
    ((2450.00, 1180.00, 610.00), 30.00, -5.00, -45.00),
    ((2917.00, 2345.00, 1234.00), 16.00, 27.00, 90.00),
    ((4763.00, 2406.00, 1816.00), 37.00, 16.00, -125.00),
    ((4686.00, 2758.00, 1201.00), -8.00, 15.00, -33.00),
    ((4700.00, 4716.00, 1768.00), -35.00, 35.00, 0.00),
    ((2615.00, 2934.00, 436.00), -18.00, 30.00, -15.00),
    ((700.00, 4612.00, 1300.00), -33.00, -28.00, 0.00),
    ((600.00, 2500.00, 968.00), 40.00, 0.00, 90.00),
    ((1500.00, 1300.00, 712.00), 28.00, -23.00, 42.00),
)

# Table 6 "estimated value" (the paper's Rodrigues results from its 2-decimal readings)
CCD_POSES_PAPER_ESTIMATE = (
    ((500.00, 499.99, 499.98), 0.00, 0.00, -24.99),
    ((2449.99, 1179.99, 609.98), 29.99, -5.00, -45.00),
    ((2917.00, 2344.98, 1233.99), 16.00, 26.99, 89.99),
    ((4762.99, 2405.99, 1816.00), 37.00, 15.99, -125.00),
    ((4686.01, 2758.00, 1200.98), -8.01, 15.00, -33.00),
    ((4699.97, 4716.00, 1767.99), -35.00, 34.99, 0.00),
    ((2615.00, 2934.01, 435.99), -18.00, 30.00, -14.99),
    ((699.98, 4612.00, 1299.99), -33.00, -28.00, 0.00),
    ((599.98, 2499.94, 967.99), 40.00, 0.00, 89.99),
    ((1499.99, 1299.97, 712.00), 27.99, -23.00, 42.00),
)

# Table 3: readings at P1 of anchors A1 (m), A2 (n), A7 (p) on CCD1..CCD4 (mm, signed axis)
CCD_TABLE3_MM = {
    1: (78.79, 77.35, -74.27, -75.70),
    2: (63.37, 84.54, -89.68, -68.52),
    7: (71.60, 61.93, -81.45, -91.12),
}

# Table 4: anchors in POSCS at P1 (mm), triangulated by the paper from m/n/p 1-3
CCD_TABLE4_MM = {
    1: (-110.75, -40.31, 2499.99),
    2: (644.50, -392.49, 2499.99),
    7: (241.43, 714.95, 2499.99),
}

# Table 5: anchors in the field of view at P1..P10 (1-based anchor numbers)
CCD_TABLE5 = (
    (1, 2, 7),
    (15, 16, 21, 22, 23, 28),
    (20, 21, 26),
    (24, 29, 30),
    (17, 18, 23, 24),
    (16, 22, 23, 29),
    (1, 7, 8, 13, 14, 15, 20),
    (15, 20, 21, 26, 27),
    (25, 26, 31, 32),
    (15, 16, 21, 22, 23, 27, 28),
)

# Tables 7 and 8: (max, mean, std) of the paper's errors, mm and deg
CCD_TABLE7_MM = {
    "x": (0.030, 0.011, 0.0099),
    "y": (0.060, 0.015, 0.0184),
    "z": (0.020, 0.011, 0.0074),
}
CCD_TABLE8_DEG = {
    "pitch": (0.010, 0.003, 0.0048),
    "roll": (0.010, 0.003, 0.0048),
    "yaw": (0.010, 0.004, 0.0052),
}

# Figure 4: closest measurable distance
CCD_FIG4_CLOSEST_MM = 300.0


def ccd_pose_set(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(world_R_sensor, t_m)`` of the paper's pose P{k+1} (k = 0..9), SI units."""
    pos, a, b, g = CCD_POSES_SET[k]
    R = paper_euler_to_matrix(*np.deg2rad([a, b, g]))
    return R, np.array(pos) * 1e-3


# -- seed 001 (PSD) -----------------------------------------------------------------------------
PSD_HEIGHT_MM = 2478.0  # emitter plane to receiver plane (Sec. 5.2)
PSD_FOCAL_MM = 7.08
PSD_AREA_MM = (1250.0, 1750.0)  # 44 receiver positions over ~1.25 x 1.75 m around emitter 2
PSD_N_POSITIONS = 44
# (mean, std, max) in mm
PSD_TABLE2_MM = {2: (8.2, 4.7, 21.8), 3: (10.7, 6.8, 35.8)}
PSD_TABLE3_MM = {  # emitters: (calculated height), (known height)
    (2, 4): ((15.1, 6.3, 31.3), (8.9, 5.8, 27.1)),
    (3, 4): ((11.8, 6.3, 27.7), (9.2, 5.2, 25.1)),
}
PSD_TABLE4_DEG = (0.157, 0.146, 0.440)  # rotation error, emitters 1 and 4
PSD_TABLE5_MM = (48.7, 35.7, 115.0)  # 4-emitter CPC
PSD_PRECISION_10MS_MM = 5.9  # 2-sigma semi-major axis projected to the motion plane
PSD_EMITTER_SURVEY_SIGMA_MM = 5.0  # "estimated accuracy of 5 mm" (Sec. 4)
