"""``lumenpose demo``: the main job, as separate processes on the embedded default.

Starts a recorder, the fusion node, a simulated CCD agent (``ccd1``) and a simulated PSD
agent (``psd1``, one emitter at a time) flying a 2 m/s, 200 deg/s figure-eight; prints a
live line per second from the published poses and status; then stops every process, smooths
the MCAP log offline and prints the accuracy table against ground truth. Leaves the log, TUM
trajectories, a JSON report and PNG plots in ``--out``.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from lumenpose.fusion.baselines import sequential_snapshot
from lumenpose.fusion.evaluation import ate

from . import codec
from .anchors import config_from_doc
from .session import config_from_args, wait_for_nodes
from .smooth import poses_to_traj, records_from_log, smooth_log, truth_fn

AGENTS = (("ccd1", "ccd", "fdma"), ("psd1", "psd", "sequential"))
NODES_READY_TIMEOUT_S = 300.0


def _session_flags(args) -> list[str]:
    out = ["--mode", "peer" if args.mode == "router" else args.mode, "--prefix", args.prefix]
    for e in args.connect:
        out += ["--connect", e]
    if args.no_multicast:
        out.append("--no-multicast")
    return out


def _spawn(cmd: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "lumenpose.transport.cli", *cmd],
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def _stop(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    t_end = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def run_demo(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "demo.mcap"
    flags = _session_flags(args)
    procs = [_spawn(["record", str(log_path), *flags]), _spawn(["fuse", *flags])]
    if getattr(args, "fixed_lag", False):  # the smoother as its own process (~half a core)
        # below the live EKF: on 2 cores at the same priority it took the EKF's CPU, whose
        # records then came late (live EKF 0.59 mm against 0.18 mm without the smoother)
        procs.append(_spawn(["fuse", "--estimator", "fixed_lag", "--nice", "10", *flags]))
    q: queue.SimpleQueue = queue.SimpleQueue()
    try:
        with zenoh.open(config_from_args(args)) as s:
            s.declare_subscriber(
                f"{args.prefix}/*/pose", lambda m: q.put((str(m.key_expr), m.payload.to_bytes()))
            )
            s.declare_subscriber(
                f"{args.prefix}/*/status", lambda m: q.put((str(m.key_expr), m.payload.to_bytes()))
            )
            # the agents fly once the recorder and the fusion nodes take records (a node's
            # first start after an install compiles its kernels: tens of seconds)
            roles = {"record": 1, "fuse": 2 if getattr(args, "fixed_lag", False) else 1}
            if not wait_for_nodes(s, args.prefix, roles, NODES_READY_TIMEOUT_S):
                print(
                    f"lumenpose demo: the recorder and fusion nodes were not ready after "
                    f"{NODES_READY_TIMEOUT_S:g} s",
                    file=sys.stderr,
                )
                return 1
            pubs = [
                _spawn(
                    [
                        "simulate",
                        "--agent",
                        a,
                        "--sensor",
                        sen,
                        "--psd-mode",
                        mode,
                        "--scenario",
                        "flight",
                        "--duration",
                        str(args.duration),
                        "--speed",
                        str(args.speed),
                        *flags,
                    ]
                )
                for a, sen, mode in AGENTS
            ]
            procs += pubs
            print(
                f"lumenpose demo: {args.duration:g} s flight at x{args.speed:g}, agents "
                f"{', '.join(a for a, _, _ in AGENTS)}; log {log_path}",
                flush=True,
            )
            last: dict[str, codec.PoseMsg] = {}
            status: dict[str, dict] = {}
            t_next = time.monotonic() + 1.0
            t_end = time.monotonic() + args.duration / args.speed + 30.0
            while any(p.poll() is None for p in pubs) and time.monotonic() < t_end:
                try:
                    k, payload = q.get(timeout=0.1)
                    msg = codec.decode(payload)
                    agent = k.split("/")[-2]
                    if k.endswith("/pose"):
                        last[agent] = msg.poses[-1] if isinstance(msg, codec.PoseBatch) else msg
                    else:
                        status[agent] = msg
                except queue.Empty:
                    pass
                except codec.DecodeError:
                    continue
                if time.monotonic() >= t_next:
                    t_next += 1.0
                    parts = []
                    for a, _, _ in AGENTS:
                        m, st = last.get(a), status.get(a, {})
                        if m is None:
                            parts.append(f"{a}: waiting")
                            continue
                        sig = np.sqrt(np.trace(m.cov[3:, 3:])) * 1e3
                        parts.append(
                            f"{a}: t={m.t_s:5.1f} s p=({m.p_m[0]:.3f}, {m.p_m[1]:.3f}, "
                            f"{m.p_m[2]:.3f}) m sigma={sig:.2f} mm "
                            f"fused={st.get('readings_fused', 0)} "
                            f"rej={st.get('gate_rejects', 0)} "
                            f"replays={st.get('replays', 0)} "
                            f"resets={st.get('resets', 0)}"
                        )
                    print(" | ".join(parts), flush=True)
        time.sleep(1.0)
    finally:
        _stop(procs)
    return _report(log_path, out, args.prefix)


def _report(log_path: Path, out: Path, prefix: str) -> int:
    agents = records_from_log(log_path, prefix)
    rep = smooth_log(log_path, out, prefix)
    print(f"\naccuracy against ground truth (after the 3 s ramp-up) - log {log_path}")
    print(
        "position RMSE mm (attitude RMSE deg): the papers' sequential snapshot, the live EKF"
        " node, the live fixed-lag process, the batch smoother over the log"
    )
    print(
        f"{'agent':>6} {'records':>8} {'snapshot':>16} {'live EKF':>16} {'live fixed-lag':>16}"
        f" {'batch (log)':>16}"
    )
    ok = True

    def cell(acc) -> str:
        if acc is None or not np.isfinite(acc.pos_rmse_m):
            return f"{'-':>16}"
        return f"{acc.pos_rmse_m * 1e3:8.3f} ({np.rad2deg(acc.att_rmse_rad):5.3f})"

    for agent, a in sorted(agents.items()):
        if agent not in rep["agents"] or not a["truth"]:
            continue
        e = rep["agents"][agent]
        tf, t_truth = truth_fn(a["truth"])
        span = (t_truth[0] + 3.0, t_truth[-1])  # after the 3 s ramp, while there is truth
        snap = ate(sequential_snapshot(config_from_doc(a["anchors"]), a["records"]), tf, *span)
        live = poses_to_traj(a["pose"])
        live.to_tum(out / f"demo_{agent}_live_ekf.tum")
        la = ate(live, tf, *span)
        fl = None
        if a["smoothed"]:
            sm = poses_to_traj(a["smoothed"])
            sm.to_tum(out / f"demo_{agent}_live_fixed_lag.tum")
            fl = ate(sm, tf, *span)
        batch = _cell_dict(e.get("batch"))
        print(f"{agent:>6} {e['records']:8d} {cell(snap)} {cell(la)} {cell(fl)} {batch}")
        ok &= bool(np.isfinite(la.pos_rmse_m))
    (out / "demo_summary.json").write_text(json.dumps(rep, indent=1))
    print(f"\nfiles in {out}/: " + ", ".join(sorted(p.name for p in out.iterdir())))
    return 0 if ok else 1


def _cell_dict(b: dict | None) -> str:
    """The batch entry of ``smooth_log``'s report, formatted like the other columns."""
    if not b:
        return f"{'-':>16}"
    return f"{b['pos_rmse_mm']:8.3f} ({b['att_rmse_deg']:5.3f})"
