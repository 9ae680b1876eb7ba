"""Offline smoothing of a log: ``lumenpose smooth LOG`` -> TUM, JSON report, PNG plot.

``LOG`` is a lumenpose MCAP log (:func:`smooth_log`: every agent in it) or a Crazyflie uSD
event log (:func:`smooth_usd_log`: its IMU and Lighthouse sweeps, the stations from a
``system-config.yaml``)."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.results import EstimatedTrajectory
from lumenpose.sensors import registry
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz_to_matrix
from lumenpose.sensors.records import ImuSample, LighthouseSweep

from . import codec
from .configfile import Settings
from .logs import LogContents, log_prefix, read_log
from .plots import plot_agent
from .progress import progress
from .topics import agent_of


def records_from_log(log, prefix: str | None = None):
    """Per agent: ``{"records": [...], "anchors": doc, "truth": [PoseMsg], "pose": [PoseMsg],
    "refused": n}`` decoded from a log (a path, or :func:`read_log`'s contents) under
    ``prefix`` (default: the log's own, :func:`log_prefix`). Refused payloads are counted,
    never fatal; a file that is not a log raises :class:`LogError`."""
    if not isinstance(log, LogContents):
        log = read_log(log)
    prefix = log_prefix(log, prefix)
    agents: dict[str, dict] = defaultdict(
        lambda: {
            "records": [],
            "anchors": None,
            "truth": [],
            "pose": [],
            "smoothed": [],
            "status": None,  # the node's last status for the agent
            "refused": 0,
        }
    )
    for k, payload, _ in log:
        if not k.startswith(prefix + "/"):
            continue
        agent, kind = agent_of(prefix, k)
        a = agents[agent]
        try:
            msg = codec.decode(payload)
        except codec.DecodeError:
            a["refused"] += 1
            continue
        if kind == "anchors":
            a["anchors"] = msg
        elif kind == "truth":
            a["truth"].append(msg)
        elif kind == "pose":
            a["pose"].extend(codec.poses_of(msg))
        elif kind == "pose/smoothed":
            a["smoothed"].append(msg)
        elif kind == "status" and isinstance(msg, dict):
            a["status"] = msg
        elif isinstance(msg, codec.ImuBatch):
            a["records"].extend(msg.samples)
        elif isinstance(msg, ImuSample) or registry.of_record(msg) is not None:
            a["records"].append(msg)
    return dict(agents)


def truth_fn(truth_msgs):
    """Ground truth between the logged truth samples: cubic Hermite interpolation of
    position (from p and v at both ends) and its derivative (velocity), slerp of attitude;
    ``(f, t)`` with ``t`` the samples' times. Outside ``[t[0], t[-1]]`` ``f`` holds the end
    sample: evaluate there only (``ate(..., t_max_s=t[-1])``: the live node's last poses
    come after the last truth sample). The slerp is scipy's (``Slerp`` takes scipy rotations)."""
    from scipy.spatial.transform import Slerp

    t = np.array([m.t_s for m in truth_msgs])
    P = np.array([m.p_m for m in truth_msgs])
    V = np.array([m.v_m_s for m in truth_msgs])
    rot = Rotation.from_quat(
        [[m.q_wxyz[1], m.q_wxyz[2], m.q_wxyz[3], m.q_wxyz[0]] for m in truth_msgs]
    )
    slerp = Slerp(t, rot)

    def f(ts: float):
        ts = float(np.clip(ts, t[0], t[-1]))
        k = int(np.clip(np.searchsorted(t, ts) - 1, 0, len(t) - 2))
        h = t[k + 1] - t[k]
        s = (ts - t[k]) / h
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        p = h00 * P[k] + h10 * h * V[k] + h01 * P[k + 1] + h11 * h * V[k + 1]
        d00, d10 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1  # the derivatives: velocity
        d01, d11 = -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
        v = (d00 * P[k] + d01 * P[k + 1]) / h + d10 * V[k] + d11 * V[k + 1]
        return slerp([ts]).as_matrix()[0], p, v, np.zeros(3), np.zeros(3)

    return f, t


def truth_at(tf, times, span: tuple[float, float]) -> EstimatedTrajectory:
    """The truth ``tf`` (:func:`truth_fn`) at the ``times`` of an estimate inside the scored
    ``span``: ``evo_ape tum TRUTH EST`` on a TUM file of it pairs each truth pose with the
    estimate at its very time (evo matches each reference time to the nearest estimate),
    and so gives the ATE the report gives for that estimate."""
    tr = EstimatedTrajectory()
    for t in times[(times >= span[0]) & (times <= span[1])]:
        R, p, v, _, _ = tf(t)
        tr.append(float(t), R, p, v, np.zeros(6), np.full((15, 15), np.nan))
    return tr


def _accuracy(acc) -> dict:
    """An :class:`~lumenpose.fusion.evaluation.Accuracy` as the report gives it."""
    return {
        "pos_rmse_mm": acc.pos_rmse_m * 1e3,
        "att_rmse_deg": float(np.rad2deg(acc.att_rmse_rad)),
        "pos_max_mm": acc.pos_max_m * 1e3,
    }


def poses_to_traj(msgs) -> EstimatedTrajectory:
    tr = EstimatedTrajectory()
    for m in msgs:
        R = quat_wxyz_to_matrix(m.q_wxyz)
        cov = np.full((15, 15), np.nan)
        if np.any(m.cov):
            cov[:6, :6] = m.cov
        tr.append(m.t_s, R, m.p_m, m.v_m_s, np.zeros(6), cov)
    return tr


def _write_batch(batch: BatchEstimator, traj: EstimatedTrajectory, stem: Path, rate_hz: float):
    """``(out, tum, states_tum)``: the batch's states as ``<stem>_batch_states.tum`` and
    the pose at ``rate_hz`` between them (0: the states) as ``<stem>_batch.tum``."""
    states_tum = stem.with_name(f"{stem.name}_batch_states.tum")
    traj.to_tum(states_tum)
    out = traj
    if rate_hz > 0:
        out = batch.poses_at(np.arange(traj.t_s[0], traj.t_s[-1], 1.0 / rate_hz))
    tum = stem.with_name(f"{stem.name}_batch.tum")
    out.to_tum(tum)
    return out, tum, states_tum


def smooth_log(
    path,
    out_dir,
    prefix: str | None = None,
    plot: bool = True,
    rate_hz: float = 200.0,
    settings: Settings | None = None,
) -> dict:
    """Batch-smooth every agent of the log at ``path`` (under ``prefix``, default the log's
    own): per agent in ``out_dir`` a TUM trajectory (``_batch.tum``: the pose at ``rate_hz``
    between the smoothed states, :meth:`BatchEstimator.poses_at`; 0: the states only), the
    states (``_batch_states.tum``), the truth at those times (``_truth.tum``, for
    ``evo_ape``), a PNG plot, and an entry in the JSON report. The report also says how
    much of the log was read (``"read"``). An agent whose records do not smooth (its EKF
    never started: a log cut off at its start) has ``"error"`` in its entry instead, and the
    others are smoothed. ``settings``: a calibration and tuning over each agent's map
    (:class:`~.configfile.Settings`; ``--config``, ``--calibration``)."""
    settings = settings or Settings()
    log = read_log(path)
    prefix = log_prefix(log, prefix)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {"log": str(path), "prefix": prefix, "read": log.summary(), "agents": {}}
    agents = {
        k: a for k, a in records_from_log(log, prefix).items() if a["anchors"] and a["records"]
    }
    bar = progress(total=5 * len(agents), desc="smooth", unit="stage")
    for agent, a in agents.items():
        cfg = settings.config(a["anchors"], name=agent)
        seen: set[str] = set()

        def stage(name: str, agent=agent, seen=seen) -> None:
            bar.set_description(f"smooth {agent}: {name}")
            if name not in seen:  # a stage of a second noise round: no new step
                seen.add(name)
                bar.update(1)

        batch = BatchEstimator(cfg, covariances=True)
        try:
            traj = batch.run(a["records"], stage=stage)
        except LumenposeError as exc:  # this agent's records smooth to nothing: said, and
            # the other agents go on (a log cut off at one agent's start)
            report["agents"][agent] = {"records": len(a["records"]), "error": str(exc)}
            continue
        stem = Path(path).stem
        out, tum, states_tum = _write_batch(batch, traj, out_dir / f"{stem}_{agent}", rate_hz)
        entry = {
            "records": len(a["records"]),
            "readings": dict(Counter(k.name for k in map(registry.of_record, a["records"]) if k)),
            "refused_payloads": a["refused"],
            "states": len(traj),
            # the graph's own noise: reading scale per sensor, IMU process-noise scale
            "noise_scales": batch.noise_scales,
            "process_noise_scale": batch.process_noise_scale,
            "noise_rounds": batch.noise_rounds,
            # the optical records that are no state, by reason (the epoch rule)
            "left_out": {
                k: getattr(batch.report, k) for k in ("before_start", "refused", "not_in_epochs")
            },
            "rate_hz": rate_hz,
            "tum": str(tum),
            "states_tum": str(states_tum),
        }
        if a["truth"]:
            tf, t_truth = truth_fn(a["truth"])
            span = (t_truth[0] + 3.0, t_truth[-1])  # after the scenarios' 3 s ramp from rest
            acc = ate(traj, tf, *span)
            entry["scored_s"] = list(span)
            entry["batch"] = _accuracy(acc)
            if rate_hz > 0:  # scored like the states: the TUM file's poses
                entry["batch_continuous"] = _accuracy(ate(out, tf, *span))
            if a["pose"]:
                entry["live_ekf"] = _accuracy(ate(poses_to_traj(a["pose"]), tf, *span))
            entry["truth_tum"] = str(out_dir / f"{stem}_{agent}_truth.tum")
            truth_at(tf, out.times, span).to_tum(entry["truth_tum"])
        if plot:  # errors against their bands where the log has a truth
            tracks = {"live EKF": poses_to_traj(a["pose"])}
            if a["smoothed"]:
                tracks["live fixed-lag"] = poses_to_traj(a["smoothed"])
            gate = (a["status"] or {}).get("anchor_gate")
            png = out_dir / f"{stem}_{agent}.png"
            scored = (tf, span) if a["truth"] else (None, None)
            entry.update(plot_agent(png, agent, out, *scored, tracks, gate))
        report["agents"][agent] = entry
    bar.close()
    (out_dir / f"{Path(path).stem}_report.json").write_text(json.dumps(report, indent=1))
    return report


def is_usd_log(path) -> bool:
    """A Crazyflie uSD event log (its first byte ``0xBC``), not an MCAP file."""
    from lumenpose.sensors.usdlog import MAGIC

    try:
        with open(path, "rb") as f:
            return f.read(1) == bytes([MAGIC])
    except OSError:
        return False


def smooth_usd_log(
    path,
    out_dir,
    system_config=None,
    plot: bool = True,
    rate_hz: float = 200.0,
    settings: Settings | None = None,
) -> dict:
    """Batch-smooth a Crazyflie uSD log (``system_config``: its ``system-config.yaml``,
    default the one beside it): in ``out_dir`` ``<log>_batch.tum`` (the pose at ``rate_hz``
    between the states; 0: the states only), ``<log>_batch_states.tum``, ``<log>.png`` and
    ``<log>_report.json``. Times are the log's own (us stamps / 1e6), positions in the
    Lighthouse frame; the report says what the reader found (CRC, truncation)."""
    from lumenpose.fusion.crazyflie import log_config
    from lumenpose.sensors.bitcraze import log_records
    from lumenpose.sensors.lighthouse import load_system_config
    from lumenpose.sensors.usdlog import read_usd_log

    path = Path(path)
    log = read_usd_log(path)
    system = load_system_config(system_config or path.parent / "system-config.yaml")
    records = log_records(log)
    cfg = (settings or Settings()).apply(log_config(log, system))
    batch = BatchEstimator(cfg, covariances=True)
    traj = batch.run(records)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    out, tum, _ = _write_batch(batch, traj, out_dir / stem, rate_hz)
    report = {
        "log": str(path), "crc_ok": log.crc_ok, "truncated_at": log.truncated_at,
        "records": len(records), "sweeps": sum(isinstance(r, LighthouseSweep) for r in records),
        "states": len(traj), "rate_hz": rate_hz, "tum": str(tum),
        "noise_scales": batch.noise_scales, "process_noise_scale": batch.process_noise_scale,
    }  # fmt: skip
    if plot:
        report.update(plot_agent(out_dir / f"{stem}.png", stem, out))
    (out_dir / f"{stem}_report.json").write_text(json.dumps(report, indent=1))
    return report
