"""Faults, live: one ``lumenpose fuse`` process per cell, fed on loopback while it is attacked.

    python benchmarks/faults.py [--seconds 12] [--only NAME ...]

Each cell: a node process on a loopback hub, this process publishing agent ``a1``'s CCD
flight (2 m/s, 200 deg/s, 1 kHz IMU) in real time with its anchor map (a queryable, and
published once a second), and at ``t_fault`` (4 s of record time) the cell's fault. Per
cell: whether the node stayed up (and exited 0 on SIGTERM), non-finite poses, the longest
gap between poses after the fault (record time; a restart's outage), the position error
of every pose after it (RMSE and max, against the truth of the flight it belongs to), the
pose rate and latency (IMU sample put -> pose received) in the fault's window, the node's
resident memory before and after, and its counters. The node runs with ``--reorder-ms 0``
(as ``transport.py`` measures latency): the default 50 ms window adds 50 ms to every pose.
Results: ``results/faults.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

try:
    from benchmarks._common import fmt_table, write_results
    from benchmarks.transport import Bench
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results  # noqa: I001
    from transport import Bench

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.session import open_session, wait_for_nodes

T_FAULT_S = 4.0

# the flood process: random payloads (or made-up agents' IMU samples) at a rate, for a while
_FLOOD = r"""
import os, sys, time
import numpy as np
from lumenpose.transport import codec
from lumenpose.transport.session import open_session
from lumenpose.sensors.records import ImuSample
hub, prefix, kind = sys.argv[1:4]
rate, seconds = float(sys.argv[4]), float(sys.argv[5])
imu = codec.encode(ImuSample(1.0, np.zeros(3), np.array([0.0, 0.0, 9.81])))
with open_session(connect=[hub]) as s:
    time.sleep(0.5)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        if kind == "random":
            s.put(f"{prefix}/a1/imu", os.urandom(60))
        else:
            s.put(f"{prefix}/x{n}/imu", imu)
        n += 1
        lag = t0 + n / rate - time.perf_counter()
        if lag > 0:
            time.sleep(lag)
print(n, time.perf_counter() - t0)
"""


def _rss_mib(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS"))
        return kb / 1024
    except (OSError, StopIteration):
        return None


class Cell:
    """One run: the node, this publisher, the collected poses and statuses."""

    def __init__(self, b: Bench, seconds: float, node_args=(), sensor: str = "ccd"):
        self.b, self.seconds, self.node_args, self.sensor = b, seconds, list(node_args), sensor
        self.sc = simulate(preset("flight", sensor, seconds + 1.0), 1)
        self.doc = map_doc(FusionConfig.from_scenario(self.sc))
        self.poses: list[tuple[float, codec.PoseMsg]] = []  # (wall time received, pose)
        self.status: dict = {}
        self.node_status: dict = {}
        self.sent: dict[float, float] = {}  # IMU t -> wall time put (the current session)
        self.lat: list[tuple[float, float]] = []  # (wall time, latency s)
        self.lock = threading.Lock()
        self.session = "s1"
        self.node = None

    # -- wiring ----------------------------------------------------------------------------
    def map_payload(self, doc=None) -> bytes:
        return codec.encode_json(codec.ANCHORS, {**(doc or self.doc), "session": self.session})

    def open(self, s):
        p = self.b.prefix
        s.declare_queryable(
            f"{p}/a1/anchors", lambda q: q.reply(f"{p}/a1/anchors", self.map_payload())
        )

        def on_pose(m):
            t_rx = time.perf_counter()
            poses = codec.poses_of(codec.decode(m.payload.to_bytes()))  # a batch if behind
            with self.lock:
                self.poses.extend((t_rx, pose) for pose in poses)
                sent = [self.sent.get(round(pose.t_s, 6)) for pose in poses]
            self.lat.extend((t_rx, t_rx - t_tx) for t_tx in sent if t_tx is not None)

        s.declare_subscriber(f"{p}/a1/pose", on_pose)
        s.declare_subscriber(
            f"{p}/a1/status", lambda m: self.status.update(codec.decode(m.payload.to_bytes()))
        )
        s.declare_subscriber(
            f"{p}/_node/fuse/*/status",
            lambda m: self.node_status.update(codec.decode(m.payload.to_bytes())),
        )
        self.pubs = {k: s.declare_publisher(f"{p}/a1/{k}") for k in ("imu", self.sensor, "anchors")}
        self.s = s

    def start_node(self):
        self.node = self.b.spawn("fuse", *self.node_args)
        if not wait_for_nodes(self.s, self.b.prefix, {"fuse": 1}, 120.0):
            raise RuntimeError("the node did not start in 120 s")
        t_end = time.monotonic() + 30.0
        while not self.pubs["imu"].matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.05)
        self.rss_start = _rss_mib(self.node.pid)
        self.t_ready = time.perf_counter()

    def put(self, kind: str, payload: bytes) -> None:
        self.pubs[kind].put(payload) if kind in self.pubs else self.s.put(
            f"{self.b.prefix}/a1/{kind}", payload
        )

    def play(self, records, t_from: float, t_to: float, wall0: float, offset_s: float = 0.0):
        """Publish ``records`` with ``t_from <= t < t_to`` in real time: record time ``t`` at
        wall time ``wall0 + t - t_from``; ``offset_s`` added to every record time."""
        next_map = t_from + 1.0
        for r in records:
            if r.t_s < t_from or r.t_s >= t_to:
                continue
            wait = wall0 + (r.t_s - t_from) - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            if offset_s:
                r = _shift(r, offset_s)
            kind = "imu" if type(r) is ImuSample else self.sensor
            if kind == "imu":
                with self.lock:
                    self.sent[round(r.t_s, 6)] = time.perf_counter()
            self.pubs[kind].put(codec.encode(r))
            if r.t_s >= next_map:
                self.pubs["anchors"].put(self.map_payload())
                next_map += 1.0
        return wall0 + (t_to - t_from)

    def flood(self, kind: str, rate: float, seconds: float) -> subprocess.Popen:
        return subprocess.Popen(
            [
                sys.executable,
                "-c",
                _FLOOD,
                self.b.hub,
                self.b.prefix,
                kind,
                str(rate),
                str(seconds),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )

    def finish(self) -> dict:
        time.sleep(1.3)  # one status period after the last record
        alive = self.node.poll() is None
        rss_end = _rss_mib(self.node.pid)
        Bench.stop(self.node)
        return {"node_alive": alive, "exit_code": self.node.returncode, "rss_mib_start":
                self.rss_start, "rss_mib_end": rss_end}  # fmt: skip


def _shift(r, dt: float):
    from dataclasses import replace

    return replace(r, t_s=r.t_s + dt)


def _metrics(cell: Cell, segments, window, extra: dict) -> dict:
    """``segments``: ``(first pose index, truth scenario, t_after)``: the poses from that
    index on belong to that flight, and those at ``t >= t_after`` are scored; ``window``:
    (wall t0, wall t1) of the fault, for the rates and latencies in it."""
    poses = [p for _, p in cell.poses]
    if not poses:
        return {**extra, "poses": 0}
    finite = [np.isfinite(p.p_m).all() and np.isfinite(p.cov).all() for p in poses]
    errs, gaps = [], []
    for k, (i0, sc, t_after) in enumerate(segments):
        i1 = segments[k + 1][0] if k + 1 < len(segments) else len(poses)
        seg = [p for p in poses[i0:i1] if np.isfinite(p.p_m).all()]
        after = [p for p in seg if p.t_s >= t_after]
        errs += [np.linalg.norm(p.p_m - sc.truth_at(p.t_s)[1]) for p in after]
        t = np.array([p.t_s for p in after])
        gaps += list(np.diff(t)) if len(t) > 1 else []
    w0, w1 = window
    in_win = [tr for tr, _ in cell.poses if w0 <= tr < w1]
    lat = np.array([dt for tr, dt in cell.lat if w0 <= tr < w1]) * 1e3
    st = cell.status
    keys = ("refused_payloads", "refused_records", "map_conflicts", "estimator_failures",
            "withheld_poses", "imu_out_of_range", "resets", "replays", "late_refused",
            "replays_skipped", "latency_ms_p99")  # fmt: skip
    return {
        **extra,
        "poses": len(poses),
        "nonfinite_poses": int(len(poses) - sum(finite)),
        "max_gap_s": float(max(gaps)) if gaps else None,
        # the cell's own outage where it has one (a restart: from the publisher's return),
        # else the longest gap between poses after the fault
        "outage_s": extra.pop("outage_s", float(max(gaps)) if gaps else None),
        "pos_rmse_mm": float(np.sqrt(np.mean(np.square(errs))) * 1e3) if errs else None,
        "pos_max_mm": float(max(errs) * 1e3) if errs else None,
        "pose_rate_fraction": len(in_win) / max(w1 - w0, 1e-9) / 1000.0,
        "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "latency_ms_median": float(np.median(lat)) if lat.size else None,
        "status": {k: st.get(k) for k in keys} | {"time_bases": st.get("time_bases")},
        "node": {
            k: cell.node_status.get(k)
            for k in ("agents", "agents_refused", "queue_dropped", "log_lines_held")
        },  # fmt: skip
    }


def _inject(cell: Cell, sc, t: float) -> None:
    """The one-message attacks of the issue, at record time ``t``."""
    imu = next(r for r in sc.records if type(r) is ImuSample and r.t_s > t)
    det = next(r for r in sc.records if type(r) is CcdDetection and r.t_s > t)
    pose = codec.PoseMsg(t, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.eye(6))
    status = codec.encode_json(codec.STATUS, {"agent": "a1"})
    raw = codec.RawPsdBlock(t, 50_000.0, np.zeros((10, 4), np.float32))
    for kind, payload in [
        ("imu", status), ("ccd", cell.map_payload()),
        ("psd", codec.encode(codec.PoseBatch((pose, pose)))),
        ("imu", codec.encode(raw)), ("anchors", status),
        ("ccd", codec.encode(CcdDetection(1e300, det.anchor_id, det.readings_m, det.sigma_m))),
        ("imu", codec.encode(ImuSample(1e300, imu.gyro_rad_s, imu.accel_m_s2))),
        ("imu", codec.encode(ImuSample(1e9, imu.gyro_rad_s, imu.accel_m_s2))),
        ("imu", codec.encode(ImuSample(imu.t_s + 1e-4, np.full(3, 1e300), imu.accel_m_s2))),
        ("imu", codec.encode(ImuSample(imu.t_s + 2e-4, np.full(3, 1e6), imu.accel_m_s2))),
    ]:  # fmt: skip
        cell.put(kind, payload)


def run_cell(name: str, seconds: float, sensor: str = "ccd") -> dict:
    b = Bench()
    anchors_file = None
    node_args = ["--reorder-ms", "0"]  # latency: the node's own (the 50 ms window adds 50)
    if name == "shifted map first, --anchors":
        anchors_file = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
        node_args += ["--anchors", anchors_file.name]
    cell = Cell(b, seconds, node_args, sensor)
    if anchors_file is not None:
        json.dump(cell.doc, anchors_file)
        anchors_file.close()
    sc = cell.sc
    extra: dict = {}
    with open_session(listen=[b.hub]) as s:
        cell.open(s)
        segments = [(0, sc, T_FAULT_S)]
        if name.startswith("shifted map first"):
            shifted = {
                **cell.doc,
                "anchors": [{**e, "x": e["x"] + 0.5} for e in cell.doc["anchors"]],
            }
            # the attacker's map is the first the node sees: it answers the node's query
            real = cell.doc
            cell.doc = shifted
            cell.start_node()
            cell.pubs["anchors"].put(cell.map_payload())
            time.sleep(0.5)
            cell.doc = real
        elif name != "late join":
            cell.start_node()
        wall0 = time.perf_counter() + 0.2
        window = (wall0 + T_FAULT_S, wall0 + T_FAULT_S + 5.0)
        if name == "late join":  # the node starts 4 s into the flight
            threading.Timer(T_FAULT_S, cell.start_node).start()
            cell.play(sc.records, 0.0, seconds, wall0)
            extra["outage_s"] = cell.poses[0][0] - cell.t_ready if cell.poses else None
        elif name == "reboot, clock at 0":
            w = cell.play(sc.records, 0.0, T_FAULT_S, wall0)
            second = simulate(preset("flight", sensor, seconds), 2)
            cell.session = "s2"
            with cell.lock:
                cell.sent.clear()  # the new clock's times are the old one's again
            cell.pubs["anchors"].put(cell.map_payload())
            cell.play(second.records, 0.0, seconds - T_FAULT_S, w)
            # the new time base's poses: after the last backward step of the pose times
            t = [p.t_s for _, p in cell.poses]
            i0 = 1 + max((i for i in range(len(t) - 1) if t[i + 1] < t[i]), default=-1)
            segments = [(0, sc, T_FAULT_S), (i0, second, 0.0)] if i0 else segments
            # the outage: from the reboot to the new time base's first pose (record time)
            extra["outage_s"] = t[i0] if i0 else None
        elif name == "restart, clock continuing":
            w = cell.play(sc.records, 0.0, T_FAULT_S, wall0)
            cell.session = "s2"
            time.sleep(1.0)  # a second of silence, then the publisher is back, 1 s on
            cell.pubs["anchors"].put(cell.map_payload())
            cell.play(sc.records, T_FAULT_S + 1.0, seconds, w + 1.0)
            back = [p.t_s for _, p in cell.poses if p.t_s >= T_FAULT_S + 1.0]
            extra["outage_s"] = min(back) - (T_FAULT_S + 1.0) if back else None
        elif name == "replay 8 s at once":
            capture = [r for r in sc.records if r.t_s < 8.0]
            w = cell.play(sc.records, 0.0, 9.0, wall0)
            window = (w, w + 3.0)

            def replay_all() -> None:
                for r in capture:
                    cell.put("imu" if type(r) is ImuSample else sensor, codec.encode(r))

            burst = threading.Thread(target=replay_all)
            burst.start()
            cell.play(sc.records, 9.0, seconds, w)
            burst.join()
        elif name in ("flood 20k random/s", "10k made-up agents"):
            kind, rate, n_s = (
                ("random", 20_000.0, 5.0) if name.startswith("flood") else ("agents", 5000.0, 2.0)
            )
            w = cell.play(sc.records, 0.0, T_FAULT_S - 0.5, wall0)
            fl = cell.flood(kind, rate, n_s)
            cell.play(sc.records, T_FAULT_S - 0.5, seconds, w)
            out, _ = fl.communicate(timeout=60)
            n_sent, fl_s = (float(x) for x in out.split())
            extra["flood_sent_per_s"] = n_sent / fl_s
            window = (w + 0.5, w + 0.5 + n_s)
        else:
            w = cell.play(sc.records, 0.0, T_FAULT_S, wall0)
            if name == "one-message attacks":
                _inject(cell, sc, T_FAULT_S)
            cell.play(sc.records, T_FAULT_S, seconds, w)
        extra.update(cell.finish())
    return {"cell": name, "sensor": sensor, **_metrics(cell, segments, window, extra)}


PSD_CELLS = ("baseline", "reboot, clock at 0", "restart, clock continuing", "late join")
CELLS = (
    "baseline",
    "one-message attacks",
    "shifted map first",
    "shifted map first, --anchors",
    "reboot, clock at 0",
    "restart, clock continuing",
    "late join",
    "replay 8 s at once",
    "flood 20k random/s",
    "10k made-up agents",
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--only", nargs="*", help="cells to run (names as in the table)")
    ap.add_argument(
        "--psd",
        nargs="*",
        default=list(PSD_CELLS),
        help="cells also run on the PSD flight (one emitter at a time is not covered)",
    )
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    runs = [(n, "ccd") for n in CELLS] + [(n, "psd") for n in args.psd]
    for name, sensor in runs:
        if args.only and name not in args.only:
            continue
        r = run_cell(name, args.seconds, sensor)
        rows.append(r)
        print(json.dumps(r), flush=True)
    header = ["cell", "up", "non-finite", "outage s", "RMSE mm", "max mm", "pose rate",
              "p99 ms", "refused", "conflicts", "time bases", "RSS MiB"]  # fmt: skip
    table = [
        [f"{r['cell']} ({r['sensor']})",
         "yes" if r.get("node_alive") and r.get("exit_code") == 0 else "NO",
         r.get("nonfinite_poses"), r.get("outage_s"), r.get("pos_rmse_mm"), r.get("pos_max_mm"),
         r.get("pose_rate_fraction"), r.get("latency_ms_p99"),
         (r["status"]["refused_payloads"] or 0) + (r["status"]["refused_records"] or 0)
         if "status" in r else None,
         r.get("status", {}).get("map_conflicts"),
         json.dumps(r.get("status", {}).get("time_bases")),
         f"{r.get('rss_mib_start') or 0:.0f} -> {r.get('rss_mib_end') or 0:.0f}"]
        for r in rows
    ]  # fmt: skip
    print(f"\nfaults, live ({args.seconds:g} s flights, fault at {T_FAULT_S:g} s)")
    print(fmt_table(header, table))
    path = write_results(
        "faults",
        {
            "seconds": args.seconds,
            "t_fault_s": T_FAULT_S,
            "cells": rows,
            "wall_s": time.perf_counter() - t0,
        },  # fmt: skip
    )
    print(f"\nwrote {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
