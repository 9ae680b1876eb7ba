"""The plot ``lumenpose smooth`` (and the demo) writes per agent: what a reviewer of an
estimator reads, every error against its own 3-sigma band.

    trajectory (x-y)         the batch smoother's continuous output, the live EKF, truth
    position error           per axis (body frame, the covariance's frame), +-3 sigma;
                             the live EKF (and fixed-lag smoother) norm on the same axes
    attitude error           per axis (deg), +-3 sigma
    velocity error           per axis (world), +-3 sigma
    biases                   the batch's gyro (deg/s) and accelerometer (m/s^2) biases
    NEES                     the batch's pose NEES (6 dof) and its 95 % band
    anchors                  accepted / rejected readings per anchor (the node's gate)

and the plots ``lumenpose dataset bitcraze`` writes per flight (:func:`lighthouse_plots`):
``trajectory.png`` (each estimate and the mocap, top view and height), ``errors.png`` (each
estimate's distance to the mocap over time, aligned as it is scored), ``innovations.png``
(the EKF's sweep innovations per base station, its gate's rejects marked).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lumenpose.fusion.evaluation import nees_band, pose_errors
from lumenpose.fusion.results import EstimatedTrajectory

MAX_POINTS = 4000  # a live track at 1 kHz is drawn at most this many points


def _thin(traj: EstimatedTrajectory) -> EstimatedTrajectory:
    step = max(1, len(traj) // MAX_POINTS)
    out = EstimatedTrajectory()
    for k in range(0, len(traj), step):
        out.append(traj.t_s[k], traj.R[k], traj.p_m[k], traj.v_m_s[k], traj.bias[k], traj.cov[k])
    return out


def plot_agent(
    path: Path,
    agent: str,
    batch: EstimatedTrajectory,
    truth=None,
    span: tuple[float, float] | None = None,
    live: dict[str, EstimatedTrajectory] | None = None,
    anchor_gate: dict | None = None,
) -> dict:
    """Write the figure (module docstring) to ``path``; ``truth`` is a truth function
    (:func:`~.smooth.truth_fn`) scored over ``span`` (None, as in a real flight's log: the
    trajectory, biases and gate only), ``live`` the live estimators' tracks by name,
    ``anchor_gate`` the node's last ``{anchor: [accepted, rejected]}``. Returns what it
    drew's summary: the batch NEES's mean and the fraction of samples in its 95 % band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    live = {k: _thin(v) for k, v in (live or {}).items() if len(v)}
    fig, ax = plt.subplots(4, 2, figsize=(12, 13))
    ax = ax.ravel()

    P = batch.positions
    ax[0].plot(P[:, 0], P[:, 1], lw=1, label="batch (continuous)")
    for name, tr in live.items():
        ax[0].plot(tr.positions[:, 0], tr.positions[:, 1], lw=0.6, alpha=0.7, label=name)
    if truth is not None:
        T = np.array([truth(ti)[1] for ti in np.linspace(*span, 400)])
        ax[0].plot(T[:, 0], T[:, 1], "k--", lw=0.7, label="truth")
    ax[0].set(xlabel="x (m)", ylabel="y (m)", title=f"{agent}: trajectory")
    ax[0].axis("equal")
    ax[0].legend(fontsize=7)

    if truth is not None:
        summary = _against_truth(ax, batch, truth, span, live)
    else:
        summary = {"nees_mean": None, "nees_in_band_95": None}
        for k in (1, 2, 3, 5):
            ax[k].text(0.5, 0.5, "no truth in the log", ha="center", transform=ax[k].transAxes)
            ax[k].axis("off")

    b = np.asarray(batch.bias).reshape(-1, 6)
    for i, name in enumerate("xyz"):
        ax[4].plot(batch.times, np.rad2deg(b[:, 3 + i]), lw=0.8, label=f"gyro {name}")
    ax[4].set(xlabel="t (s)", ylabel="deg/s", title="batch biases")
    a2 = ax[4].twinx()
    for i, name in enumerate("xyz"):
        a2.plot(batch.times, b[:, i], lw=0.8, ls="--", label=f"accel {name}")
    a2.set_ylabel("m/s^2 (dashed)")
    ax[4].legend(fontsize=7, loc="upper left")

    if anchor_gate:
        ids = sorted(anchor_gate, key=lambda k: int(k))
        acc = [anchor_gate[k][0] for k in ids]
        rej = [anchor_gate[k][1] for k in ids]
        x = np.arange(len(ids))
        ax[6].bar(x, acc, color="C2", label="accepted")
        ax[6].bar(x, rej, bottom=acc, color="C3", label="rejected")
        ax[6].set_xticks(x[:: max(1, len(x) // 20)], [ids[i] for i in x[:: max(1, len(x) // 20)]])
        ax[6].legend(fontsize=7)
    ax[6].set(xlabel="anchor", ylabel="readings", title="the live gate per anchor")
    ax[7].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"png": str(path), **summary}


def _against_truth(ax, batch: EstimatedTrajectory, truth, span, live: dict) -> dict:
    """The panels that need a truth: position, attitude and velocity error with their bands
    (the live tracks' position error on the same axes), and the NEES with its band."""
    t, e, c = pose_errors(batch, truth, *span)
    sig = np.sqrt(np.clip(np.array([np.diag(ci) for ci in c]).reshape(-1, 6), 0, None))

    def band(a, cols, scale, ylabel, title):
        for i, name in enumerate("xyz"):
            a.plot(t, e[:, cols[i]] * scale, lw=0.7, color=f"C{i}", label=f"{name}")
            a.fill_between(t, -3 * sig[:, cols[i]] * scale, 3 * sig[:, cols[i]] * scale,
                           color=f"C{i}", alpha=0.12)  # fmt: skip
        a.set(xlabel="t (s)", ylabel=ylabel, title=title)

    band(ax[1], (3, 4, 5), 1e3, "mm (body frame)", "batch position error, shaded +-3 sigma")
    for name, tr in live.items():
        tl, el, _ = pose_errors(tr, truth, *span)
        if len(tl):
            ax[1].plot(tl, np.linalg.norm(el[:, 3:], axis=1) * 1e3, lw=0.6, color="k",
                       alpha=0.5 if "fixed" in name else 0.8, label=f"{name} |error|")  # fmt: skip
    ax[1].legend(fontsize=7)
    band(ax[2], (0, 1, 2), np.rad2deg(1.0), "deg", "batch attitude error, +-3 sigma")

    keep = (batch.times >= span[0]) & (batch.times <= span[1])
    tv = batch.times[keep]
    ev = np.array([v - truth(ti)[2] for ti, v in zip(tv, np.asarray(batch.v_m_s)[keep],
                                                       strict=True)]).reshape(-1, 3)  # fmt: skip
    sv = np.sqrt(np.clip([np.diag(np.asarray(ci)[6:9, 6:9]) for ci in np.asarray(batch.cov)[keep]],
                         0, None)).reshape(-1, 3)  # fmt: skip
    for i, name in enumerate("xyz"):
        ax[3].plot(tv, ev[:, i] * 1e3, lw=0.7, color=f"C{i}", label=name)
        ax[3].fill_between(tv, -3e3 * sv[:, i], 3e3 * sv[:, i], color=f"C{i}", alpha=0.12)
    ax[3].set(xlabel="t (s)", ylabel="mm/s (world)", title="batch velocity error, +-3 sigma")

    lo, hi = nees_band(1)  # one sample's, 6 dof
    nees = np.array([ei @ np.linalg.solve(ci, ei) if np.all(np.isfinite(ci)) else np.nan
                     for ei, ci in zip(e, c, strict=True)])  # fmt: skip
    ok = np.isfinite(nees)
    inside = float(np.mean((nees[ok] >= lo) & (nees[ok] <= hi))) if ok.any() else float("nan")
    ax[5].semilogy(t[ok], nees[ok], ".", ms=2)
    ax[5].axhspan(lo, hi, color="g", alpha=0.15, label=f"95 % band ({inside:.0%} inside)")
    ax[5].axhline(6, color="g", lw=0.8)
    ax[5].set(xlabel="t (s)", ylabel="NEES", title="batch pose NEES (6 dof)")
    ax[5].legend(fontsize=7)
    return {
        "nees_mean": float(np.nanmean(nees)) if ok.any() else None,
        "nees_in_band_95": inside,
    }


def lighthouse_plots(fl, runs: dict, out: Path) -> None:
    """The three plots of a scored flight (module docstring); ``runs``: name to
    :class:`~lumenpose.transport.dataset.EstimatorRun`, aligned (its ``aligned["all"]``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 5))
    seen = np.isfinite(fl.mocap_p_m).all(axis=1)
    a.plot(*fl.mocap_p_m[seen, :2].T, "k", lw=0.5, label="mocap (its own frame)")
    b.plot(fl.mocap_t_s[seen] / fl.scale, fl.mocap_p_m[seen, 2], "k", lw=0.5, label="mocap")
    for name, r in runs.items():
        a.plot(r.p_m[:, 0], r.p_m[:, 1], lw=0.6, label=name)
        b.plot(r.t_log_s, r.p_m[:, 2], lw=0.6, label=name)
    a.set_xlabel("x m (Lighthouse frame)"), a.set_ylabel("y m"), a.axis("equal"), a.legend()
    b.set_xlabel("log time s"), b.set_ylabel("z m"), b.legend()
    fig.tight_layout()
    fig.savefig(out / "trajectory.png", dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(12, 4))
    for name, r in runs.items():
        t, err, _, _ = r.aligned["all"]
        ax.plot(t, 1e3 * err, lw=0.6, label=f"{name} (mean {1e3 * err.mean():.1f} mm)")
    ax.set_xlabel("log time s"), ax.set_ylabel("error mm (after the rigid fit)"), ax.legend()
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=90)
    plt.close(fig)

    inn = next((r.innovations for r in runs.values() if r.innovations), None)
    if inn is None:
        return
    stations = sorted({k[1] for _, k, _, _ in inn})
    fig, axes = plt.subplots(len(stations), 1, figsize=(12, 2.5 * len(stations)), sharex=True,
                             squeeze=False)  # fmt: skip
    for ax, bs in zip(axes[:, 0], stations, strict=True):
        t, y, q = (np.array(c) for c in zip(*[(t, v, r) for t, k, v, r in inn if k[1] == bs],
                                             strict=True))  # fmt: skip
        ok = q <= 1.0
        ax.plot(t[ok] / fl.scale, 1e3 * y[ok], ".", ms=1, label="accepted")
        ax.plot(t[~ok] / fl.scale, 1e3 * y[~ok], "r.", ms=2, label="rejected by the gate")
        ax.set_ylabel(f"station {bs}: mrad"), ax.legend(loc="upper right")
    axes[-1, 0].set_xlabel("log time s")
    fig.tight_layout()
    fig.savefig(out / "innovations.png", dpi=90)
    plt.close(fig)
