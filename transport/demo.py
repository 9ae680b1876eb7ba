"""``lumenpose demo``: the main job, as separate processes on the embedded default.

Starts a recorder, the fusion node, a simulated CCD agent (``ccd1``) and a simulated PSD
agent (``psd1``, one emitter at a time) (with ``--lighthouse``, also a simulated Lighthouse
agent ``lh1``: two base stations) flying a 2 m/s, 200 deg/s figure-eight; prints a
live line per second from the published poses and status; then stops every process, smooths
the MCAP log offline and prints the accuracy table against ground truth. Leaves the log, TUM
trajectories, a JSON report and PNG plots in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import zenoh

from lumenpose.fusion.baselines import sequential_snapshot
from lumenpose.fusion.evaluation import ate

from . import codec
from .anchors import config_from_doc
from .session import LOOPBACK, session_flags, session_from_args, stop_event, wait_for_nodes
from .smooth import poses_to_traj, records_from_log, smooth_log, truth_at, truth_fn

AGENTS = (("ccd1", "ccd", "fdma"), ("psd1", "psd", "sequential"))
LIGHTHOUSE_AGENT = ("lh1", "lighthouse", "fdma")
NODES_READY_TIMEOUT_S = 300.0
#: IMU samples per message from the demo's agents (5 ms at 1 kHz), as a radio link sends
#: them: one sample per message costs each of the five processes sharing the 2-core
#: machine a Python call per sample, and with all of them the node was at capacity
DEMO_IMU_BATCH = 5
INTERRUPTED = 130  # the exit status after SIGINT / SIGTERM (128 + SIGINT, as shells report)


def _own_network(args) -> list[str]:
    """The children's session flags. Unless the demo was given endpoints, it runs on a random
    prefix and a loopback port of its own, so that two demos on one host never meet: the
    demo listens there and its children connect to it."""
    if args.prefix is None:
        args.prefix = f"demo-{uuid.uuid4().hex[:8]}"
    if not (args.connect or args.listen or args.discover or args.zenoh_config):
        with socket.socket() as sock:  # a free port, taken by the demo's session next
            sock.bind((LOOPBACK, 0))
            args.listen = [f"tcp/{LOOPBACK}:{sock.getsockname()[1]}"]
    child = argparse.Namespace(**vars(args))
    child.mode = None if args.mode == "router" else args.mode
    child.connect, child.listen = [*args.connect, *args.listen], []
    return session_flags(child)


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
    flags = _own_network(args)
    stop = stop_event()  # SIGINT / SIGTERM: stop the children, then report what was logged
    procs: list[subprocess.Popen] = []
    q: queue.SimpleQueue = queue.SimpleQueue()
    try:
        with session_from_args(args) as s:
            procs += [_spawn(["record", str(log_path), *flags]), _spawn(["fuse", *flags])]
            if args.fixed_lag:  # the smoother as its own process (~half a core) below the
                # live EKF: on 2 cores at the same priority it took the EKF's CPU, whose
                # records then came late (live EKF 0.59 mm against 0.18 mm without it)
                procs.append(_spawn(["fuse", "--estimator", "fixed_lag", "--nice", "10", *flags]))
            # the newest poses only, kept by zenoh (no Python call per pose: at 1 kHz per
            # agent the callbacks took a fifth of a core from the node on 2 cores)
            poses = s.declare_subscriber(f"{args.prefix}/*/pose", zenoh.handlers.RingChannel(64))
            s.declare_subscriber(
                f"{args.prefix}/*/status", lambda m: q.put((str(m.key_expr), m.payload.to_bytes()))
            )
            # the agents fly once the recorder and the fusion nodes take records (a node's
            # first start after an install compiles its kernels: tens of seconds)
            roles = {"record": 1, "fuse": 2 if args.fixed_lag else 1}
            if not wait_for_nodes(s, args.prefix, roles, NODES_READY_TIMEOUT_S, stop):
                if stop.is_set():
                    return INTERRUPTED
                print(
                    f"lumenpose demo: the recorder and fusion nodes were not ready after "
                    f"{NODES_READY_TIMEOUT_S:g} s",
                    file=sys.stderr,
                )
                return 1
            agents = AGENTS + ((LIGHTHOUSE_AGENT,) if getattr(args, "lighthouse", False) else ())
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
                        "--imu-batch",
                        str(DEMO_IMU_BATCH),
                        *flags,
                    ]
                )
                for a, sen, mode in agents
            ]
            procs += pubs
            print(
                f"lumenpose demo: {args.duration:g} s flight at x{args.speed:g}, agents "
                f"{', '.join(a for a, _, _ in agents)}; prefix {args.prefix}; log {log_path}",
                flush=True,
            )
            last: dict[str, codec.PoseMsg] = {}
            status: dict[str, dict] = {}
            t_next = time.monotonic() + 1.0
            t_end = time.monotonic() + args.duration / args.speed + 30.0
            while (
                any(p.poll() is None for p in pubs)
                and time.monotonic() < t_end
                and not stop.is_set()
            ):
                try:
                    k, payload = q.get(timeout=0.1)
                    status[k.split("/")[-2]] = codec.decode(payload)
                except queue.Empty:
                    pass
                except codec.DecodeError:
                    continue
                if time.monotonic() >= t_next:
                    t_next += 1.0
                    _newest_poses(poses, last)
                    parts = []
                    for a, _, _ in agents:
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
            if not stop.is_set():
                time.sleep(1.0)  # the recorder takes the last poses before it stops
    finally:
        _stop(procs)
    if stop.is_set():
        print("lumenpose demo: interrupted; the report covers what was logged", file=sys.stderr)
    code = _report(log_path, out, args.prefix)
    return INTERRUPTED if stop.is_set() else code


def _newest_poses(sub, last: dict) -> None:
    """Each agent's newest pose among those the ring channel ``sub`` kept, into ``last``."""
    while (m := sub.try_recv()) is not None:
        try:
            msg = codec.decode(m.payload.to_bytes())
        except codec.DecodeError:
            continue
        last[str(m.key_expr).split("/")[-2]] = codec.poses_of(msg)[-1]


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
        snap = None  # the papers' snapshot: CCD and PSD only
        cfg = config_from_doc(a["anchors"])
        if cfg.kinds[0] != "lighthouse":
            snap = ate(sequential_snapshot(cfg, a["records"]), tf, *span)
        live = poses_to_traj(a["pose"])
        live.to_tum(out / f"demo_{agent}_live_ekf.tum")
        truth_at(tf, live.times, span).to_tum(out / f"demo_{agent}_live_ekf_truth.tum")
        la = ate(live, tf, *span)
        fl = None
        if a["smoothed"]:
            sm = poses_to_traj(a["smoothed"])
            sm.to_tum(out / f"demo_{agent}_live_fixed_lag.tum")
            fl = ate(sm, tf, *span)
        batch = _cell_dict(e.get("batch"))
        print(f"{agent:>6} {e['records']:8d} {cell(snap)} {cell(la)} {cell(fl)} {batch}")
        if "error" in e:
            print(f"{'':>6} not smoothed: {e['error']}")
        ok &= bool(np.isfinite(la.pos_rmse_m))
    (out / "demo_summary.json").write_text(json.dumps(rep, indent=1))
    print(f"\nfiles in {out}/: " + ", ".join(sorted(p.name for p in out.iterdir())))
    return 0 if ok else 1


def _cell_dict(b: dict | None) -> str:
    """The batch entry of ``smooth_log``'s report, formatted like the other columns."""
    if not b:
        return f"{'-':>16}"
    return f"{b['pos_rmse_mm']:8.3f} ({b['att_rmse_deg']:5.3f})"
