"""Scoring an estimate against motion capture, by the Bitcraze positioning dataset's
procedure: the LED events' clock map refined on a grid, a rigid fit (Kabsch), the
dataset's own subset (after sweep gaps; near crossing-beam fixes), the lever arm from the
deck to the markers; and the Crazyflie's own estimate to score beside ours."""

from __future__ import annotations

import numpy as np

from lumenpose.sensors.bitcraze import Flight

from .snapshot import svd_transform

GAP_S, AFTER_GAP_S = 0.25, 1.0  # the dataset's rule for Kalman runs: a sweep gap, then 1 s
CROSSING_DELTA_MAX = 0.1  # ... and for crossing-beam runs: the beams' miss distance,
#: and the mocap samples scored: those this close to a fix (with it, the on-board fixes
#: score 27.0 / 23.8 mm on lh2_crossingBeam_move/log00 / log01, the dataset's own figures)
CROSSING_NEAR_S = 0.005
REFINE_S = 0.1  # start and end clock offsets refined within this (the dataset's +-100 ms)


def onboard_estimate(fl: Flight) -> tuple[np.ndarray, np.ndarray]:
    """``(t_log_s, p)`` of the Crazyflie's own estimate: its EKF's ``stateEstimate``, or
    the crossing-beam fixes where the log has them."""
    cb = fl.log["lhCrossingBeam"]
    if len(cb):
        return cb["t_us"] * 1e-6, np.c_[cb["x"], cb["y"], cb["z"]].astype(float)
    ff = fl.log["fixedFrequency"]
    return ff["t_us"] * 1e-6, np.c_[ff["stateEstimate.x"], ff["stateEstimate.y"],
                                     ff["stateEstimate.z"]].astype(float)  # fmt: skip


def dataset_mask(fl: Flight, t_log_s: np.ndarray) -> np.ndarray:
    """The dataset's own scoring set at mocap times ``t_log_s`` (log clock): for a
    crossing-beam run the samples within ``CROSSING_NEAR_S`` of a fix with ``delta < 0.1``
    (each fix against the mocap at its time: the fixes come ~50 Hz with gaps up to 0.5 s,
    hand-held at ~3 m/s, so an estimate interpolated across a gap is not the fix's); for a
    Kalman run all but those from each gap over 0.25 s in the sweeps until 1 s after it."""
    cb = fl.log["lhCrossingBeam"]
    if len(cb):
        tc = cb["t_us"] * 1e-6
        k = np.clip(np.searchsorted(tc, t_log_s), 1, len(tc) - 1)
        k -= (t_log_s - tc[k - 1]) < (tc[k] - t_log_s)
        near = np.abs(tc[k] - t_log_s) < CROSSING_NEAR_S
        return near & (cb["delta"][k] < CROSSING_DELTA_MAX)
    ta = fl.log["lhAngle"]["t_us"] * 1e-6
    keep = np.ones(len(t_log_s), bool)
    for i in np.flatnonzero(np.diff(ta) > GAP_S):
        keep &= ~((t_log_s > ta[i]) & (t_log_s < ta[i + 1] + AFTER_GAP_S))
    return keep


def _kabsch_errors(e: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Distances after the rigid fit (rotation, translation) of ``e`` onto ``m``."""
    R, t = svd_transform(m, e)  # m = R e + t
    return np.linalg.norm(e @ R.T + t - m, axis=1)


def _matched(fl: Flight, t_est_log: np.ndarray, subset: str, d0: float, d1: float):
    """``(t_log_s, mocap_p)``: the mocap-valid samples of ``subset`` in the estimate's span,
    their times mapped to the log clock with the start and end offsets ``d0``, ``d1``."""
    valid = np.isfinite(fl.mocap_p_m).all(axis=1)
    t_m = fl.mocap_t_s[valid] / fl.scale  # log clock, before the refinement
    t = t_m + d0 + (d1 - d0) * (t_m - t_m[0]) / (t_m[-1] - t_m[0])
    keep = (t >= t_est_log[0]) & (t <= t_est_log[-1])
    if subset == "dataset":
        keep &= dataset_mask(fl, t)
    return t[keep], fl.mocap_p_m[valid][keep]


def _at(t_s: np.ndarray, t_est: np.ndarray, p_est: np.ndarray) -> np.ndarray:
    return np.c_[[np.interp(t_s, t_est, p_est[:, i]) for i in range(3)]].T


def aligned_errors(fl: Flight, t_est_log: np.ndarray, p_est: np.ndarray, subset: str):
    """``(t_log_s, errors_m, d0_s, d1_s)`` of an estimate at the mocap's samples, by the
    dataset's procedure: the LED events' clock map, its start and end offsets ``d0``,
    ``d1`` refined on a grid within ``REFINE_S`` (10 ms, then 1 ms steps), then a rigid
    fit. ``subset``: ``"dataset"`` (:func:`dataset_mask`) or ``"all"`` (every mocap-valid
    sample in the estimate's span); ``t_log_s``: the samples scored, on the log's clock."""

    def errors(d0: float, d1: float) -> tuple[np.ndarray, np.ndarray]:
        t, m = _matched(fl, t_est_log, subset, d0, d1)
        return _kabsch_errors(_at(t, t_est_log, p_est), m), t

    best = (np.inf, 0.0, 0.0)
    for step, half in ((0.01, REFINE_S), (0.001, 0.01)):
        c0, c1 = best[1], best[2]
        grid = np.arange(-half, half + step / 2, step)
        for d0 in c0 + grid:
            for d1 in c1 + grid:
                err = errors(d0, d1)[0]
                if len(err) and err.mean() < best[0]:
                    best = (float(err.mean()), float(d0), float(d1))
    err, t = errors(best[1], best[2])
    return t, err, best[1], best[2]


LEVER_BLOCK_S = 1.0  # the lever arm's sigma: its errors taken as correlated over this long


def lever_arm(fl: Flight, t_est_log, p_est, R_est, subset: str = "all", offsets=None) -> dict:
    """The lever arm ``l`` (body frame) from the estimate's deck to the mocap's marker
    centroid, with the rigid fit: ``m = Rf (p + R l) + tf`` on the samples and clock
    offsets of :func:`aligned_errors` (``R`` the estimate's nearest attitude), alternately
    ``Rf`` by Kabsch and ``(tf, l)`` by joint least squares (``l``'s height is nearly the
    translation's where the attitude barely tilts: solved apart, they converge slowly).
    Its sigma: the least squares' with the residual variance, times the root of the
    samples per ``LEVER_BLOCK_S`` (the errors are correlated over seconds). Also the
    errors' mean after the fit with it. ``offsets``: ``(d0, d1)`` of an alignment already
    made (None: made here)."""
    t_log = np.asarray(t_est_log)
    d0, d1 = aligned_errors(fl, t_log, p_est, subset)[2:] if offsets is None else offsets
    t, m = _matched(fl, t_log, subset, d0, d1)
    p = _at(t, t_log, p_est)
    R = np.asarray(R_est)[np.clip(np.searchsorted(t_log, t), 0, len(t_log) - 1)]
    lever, n = np.zeros(3), len(t)
    for _ in range(20):
        Rf, _ = svd_transform(m, p + np.einsum("nij,j->ni", R, lever))
        A = np.concatenate([np.tile(np.eye(3), (n, 1, 1)), np.einsum("ij,njk->nik", Rf, R)], 2)
        b = m - p @ Rf.T
        N = np.einsum("nki,nkj->ij", A, A)
        x = np.linalg.solve(N, np.einsum("nki,nk->i", A, b))
        lever = x[3:]  # x[:3]: the fit's translation
    res = b - np.einsum("nij,j->ni", A, x)
    per_block = n / max(1.0, (t[-1] - t[0]) / LEVER_BLOCK_S)
    cov = np.linalg.inv(N) * (np.sum(res**2) / (3 * n - 6)) * per_block
    return {
        "l_mm": (1e3 * lever).tolist(),
        "sigma_mm": (1e3 * np.sqrt(np.diag(cov)[3:])).tolist(),
        "mean_mm": 1e3 * float(np.linalg.norm(res, axis=1).mean()),
        "subset": subset,
    }


def score(fl: Flight, t_est_log: np.ndarray, p_est: np.ndarray, subset: str) -> dict:
    """The errors of :func:`aligned_errors` (mm): mean, median, RMSE, p95, max; coverage:
    the share of the mocap-valid samples scored."""
    return scores_of(fl, *aligned_errors(fl, t_est_log, p_est, subset))


def scores_of(fl: Flight, t, err, d0: float, d1: float) -> dict:
    """:func:`score` of an alignment's ``(t_log_s, errors_m, d0_s, d1_s)``."""
    err = err * 1e3
    n_valid = int(np.isfinite(fl.mocap_p_m).all(axis=1).sum())
    return {
        "mean_mm": float(err.mean()), "median_mm": float(np.median(err)),
        "rmse_mm": float(np.sqrt(np.mean(err**2))), "p95_mm": float(np.percentile(err, 95)),
        "max_mm": float(err.max()), "coverage": float(len(t) / n_valid),
        "samples": len(t), "clock_start_offset_ms": 1e3 * d0, "clock_end_offset_ms": 1e3 * d1,
    }  # fmt: skip
