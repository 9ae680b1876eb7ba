"""Transport: end-to-end latency, throughput and agents per node, on loopback.

    python benchmarks/transport.py [--seconds 6] [--rounds 9] [--quick]

Processes: the fusion node (``lumenpose fuse``) and, in the same run, a do-nothing relay
(``lumenpose relay``: subscribe, republish) as the baseline. This process publishes
simulated agents' records (1 kHz IMU + CCD detections) in real time and subscribes to the
poses; latency = pose received - IMU sample published, on this process's clock.
- latency: median and p99, node (reorder window 0, and the default settings) beside the relay,
  the relay and the window-0 node in alternation over ``--rounds`` rounds (ratio per round);
- throughput: one agent fed at x10 (window 500 ms of record time = 50 ms of wall time);
- agents: how many real-time agents one node process (one core) keeps up with, and two node
  processes (the 2-core machine, this publisher included), with and without IMU batches;
  kept up = > 99 % of the records received by the node's last status and its newest fused
  record < 0.25 s behind the last one published;
- node work alone: a FusionNode in this process fed from its queue (no network).
Results: benchmarks/results/transport.json.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import zenoh

try:
    from benchmarks._common import fmt_table, write_results
except ModuleNotFoundError:  # run as a script
    from _common import fmt_table, write_results  # noqa: I001

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.session import OWN_PORT, open_session


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Bench:
    def __init__(self):
        self.port = _port()
        self.prefix = "b" + uuid.uuid4().hex[:8]
        self.hub = f"tcp/127.0.0.1:{self.port}"

    def spawn(self, *args):
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lumenpose.transport.cli",
                *args,
                "--prefix",
                self.prefix,
                "--connect",
                self.hub,
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    @staticmethod
    def stop(p):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def run_agents(
    b: Bench,
    n_agents: int,
    seconds: float,
    node_args,
    speed: float = 1.0,
    poses: bool = True,
    shards: int = 1,
    imu_batch: int = 1,
):
    """Publish ``n_agents`` simulated CCD flights at ``speed`` x real time. With ``poses``:
    pose latencies (IMU sample published -> pose received). Always: the node's last status
    per agent (records received, newest fused time) to judge whether it kept up. ``shards``
    node processes split the agents by name (``--agent s<i>a$*``: zenoh's in-chunk wildcard).
    ``imu_batch``: IMU samples per message (IMUBATCH; the node answers with POSEBATCH)."""
    sc = simulate(preset("flight", "ccd", seconds + 1.0), 1)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    conf = open_session(listen=[b.hub])
    sent: dict[tuple[str, float], float] = {}
    lat, lock = [], threading.Lock()
    status: dict[str, dict] = {}
    with conf as s:
        if shards == 1:
            nodes = [b.spawn(*node_args)]
            agents = [f"a{i}" for i in range(n_agents)]
        else:
            nodes = [b.spawn(*node_args, "--agent", f"s{j}a$*") for j in range(shards)]
            agents = [f"s{i % shards}a{i}" for i in range(n_agents)]
        for a in agents:
            s.declare_queryable(
                f"{b.prefix}/{a}/anchors", lambda q, a=a: q.reply(f"{b.prefix}/{a}/anchors", doc)
            )

        def on_pose(m):
            t_rx = time.perf_counter()
            msg = codec.decode(m.payload.to_bytes())
            agent = str(m.key_expr).split("/")[-2]
            poses = codec.poses_of(msg)
            with lock:
                t_tx = [sent.get((agent, round(p.t_s, 6))) for p in poses]
            lat.extend(t_rx - t for t in t_tx if t is not None)

        if poses:
            s.declare_subscriber(f"{b.prefix}/*/pose", on_pose)
        s.declare_subscriber(
            f"{b.prefix}/*/status",
            lambda m: status.__setitem__(
                str(m.key_expr).split("/")[-2], codec.decode(m.payload.to_bytes())
            ),
        )
        pubs = {
            (a, k): s.declare_publisher(
                f"{b.prefix}/{a}/{k}", congestion_control=zenoh.CongestionControl.BLOCK
            )
            for a in agents
            for k in ("imu", "ccd")
        }
        # start when every node subscribes (after its imports and warm-up: 2-3 s, more on a
        # busy machine; a fixed 2.5 s wait once queued the first records: p99 240 ms)
        t_ready = time.monotonic() + 30.0
        while not all(p.matching_status.matching for (a, k), p in pubs.items() if k == "imu"):
            if time.monotonic() > t_ready:
                raise RuntimeError("the node processes did not subscribe within 30 s")
            time.sleep(0.05)
        time.sleep(0.3)
        n_imu, n_rec, t_last = 0, 0, 0.0
        batcher = codec.ImuBatcher(imu_batch)  # as lumenpose simulate --imu-batch

        def send(msgs) -> None:
            for m in msgs:
                imu = isinstance(m, ImuSample | codec.ImuBatch)
                payload = codec.encode(m)
                t_s = m.samples[-1].t_s if isinstance(m, codec.ImuBatch) else m.t_s
                for a in agents:
                    if imu and poses:  # a batch: timed by its newest sample
                        with lock:
                            sent[(a, round(t_s, 6))] = time.perf_counter()
                    pubs[(a, "imu" if imu else "ccd")].put(payload)

        t0 = time.perf_counter()
        for r in sc.records:
            if r.t_s > seconds:
                break
            wait = t0 + r.t_s / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            n_imu += isinstance(r, ImuSample)
            n_rec += 1
            t_last = r.t_s
            send(batcher.add(r))
        send(batcher.flush())
        wall = time.perf_counter() - t0
        time.sleep(1.2)  # one status period
        snap = {a: dict(status.get(a, {})) for a in agents}
        for node in nodes:
            Bench.stop(node)
    lat_ms = np.array(lat) * 1e3
    lag = [t_last - (v.get("t_s") or 0.0) for v in snap.values()]
    recv = [v.get("received", 0) / n_rec for v in snap.values()]
    return {
        "agents": n_agents,
        "records_per_agent": n_rec,
        "wall_s": wall,
        "publisher_realtime": seconds / speed / wall,
        "received_fraction_min": float(min(recv)),
        "lag_s_max": float(max(lag)),
        "records_per_s_fused": float(
            sum(v.get("records", 0) for v in snap.values()) / (wall + 1.2)
        ),
        "replays": int(sum(v.get("replays") or 0 for v in snap.values())),
        "node_internal_latency_ms_median": next(
            (v.get("latency_ms_median") for v in snap.values()), None
        ),
        "latency_ms_median": float(np.median(lat_ms)) if lat else None,
        "latency_ms_p99": float(np.percentile(lat_ms, 99)) if lat else None,
    }


def latency_rounds(b: Bench, rounds: int, seconds: float) -> dict:
    """The relay and the node (no reorder window) in alternation, ``rounds`` times: on a
    shared machine the relay's own median moves by +-20 % from run to run, so the ratio is
    taken per round (a relay run and the node run right after it) and its median (and
    quartiles: single rounds spread by +-0.2) reported, as well as each one's median over
    the rounds."""
    out = []
    for _ in range(rounds):
        rnd = {}
        for name, node_args in (("relay", ["relay"]), ("node", ["fuse", "--reorder-ms", "0"])):
            r = run_agents(b, 1, seconds, node_args)
            rnd[name] = {
                "latency_ms_median": r["latency_ms_median"],
                "latency_ms_p99": r["latency_ms_p99"],
                "in_node_ms_median": r["node_internal_latency_ms_median"],
            }
        rnd["ratio"] = rnd["node"]["latency_ms_median"] / rnd["relay"]["latency_ms_median"]
        out.append(rnd)
    med = {k: float(np.median([r[k]["latency_ms_median"] for r in out])) for k in ("relay", "node")}
    return {
        "rounds": out,
        "ratios": [r["ratio"] for r in out],
        "ratio_median": float(np.median([r["ratio"] for r in out])),
        "ratio_quartiles": [float(q) for q in np.percentile([r["ratio"] for r in out], [25, 75])],
        "relay_ms_median": med["relay"],
        "node_ms_median": med["node"],
    }


def node_ceiling(seconds: float) -> dict:
    """The node's own work without the network: a FusionNode in this process fed from its
    queue (one CCD flight), poses put on a session nobody listens to. Records/s, and the
    agents (1 kHz IMU + detections) that would make one core busy; also the same once the
    agent has started (``steady_*``: the start-up graph, a one-time cost of ~0.1 s, left
    out)."""
    from lumenpose.transport.fusion_node import FusionNode, warm_up_estimators

    warm_up_estimators()  # as the node process does before it subscribes (kernels loaded)
    sc = simulate(preset("flight", "ccd", seconds), 1)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, "ceiling", reorder_s=0.0)
        # no arrival times: the whole flight is queued at once, and a node sheds what waited
        # for more than a second (SHED_AFTER_S); this measures its work, not its shedding
        node.q.put(("ceiling/a0/anchors", doc, None))
        for r in sc.records:
            kind = "imu" if isinstance(r, ImuSample) else "ccd"
            node.q.put((f"ceiling/a0/{kind}", codec.encode(r), None))
        n = node.pending()
        t0 = time.perf_counter()
        t_started, left = None, 0
        while node.step(0.0):
            a = node.agents.get("a0")
            if t_started is None and a is not None and a.ekf is not None and a.ekf.initialized:
                t_started, left = time.perf_counter(), node.pending()
        wall = time.perf_counter() - t0
    per_agent = n / seconds
    steady = left / (t0 + wall - t_started) if t_started else None
    return {
        "records": n,
        "wall_s": wall,
        "records_per_s": n / wall,
        "agents_per_core": n / wall / per_agent,
        "steady_records_per_s": steady,
        "steady_agents_per_core": steady / per_agent if steady else None,
    }


def _agents_table(rows: list[dict], title: str) -> int:
    """Print the rows; return the most agents kept up with (> 99 % of the records received
    by the node's last status, and its newest fused record < 0.25 s behind the last one
    published: a node behind by less than that has not fallen behind)."""
    print(f"\n{title}; kept up: > 99 % received by the last status, lag < 0.25 s")
    cols = ["agents", "received_fraction_min", "lag_s_max", "records_per_s_fused"]
    print(
        fmt_table(
            ["agents", "received", "lag s", "records/s fused", "publisher x rt"],
            [[a[c] for c in cols] + [a["publisher_realtime"]] for a in rows],
        )
    )
    ok = [a["agents"] for a in rows if a["received_fraction_min"] > 0.99 and a["lag_s_max"] < 0.25]
    return max(ok) if ok else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=9, help="relay / node latency rounds")
    args = ap.parse_args(argv)
    sec = 3.0 if args.quick else args.seconds
    b = Bench()
    res = {}
    res["latency_rounds"] = latency_rounds(b, 1 if args.quick else args.rounds, sec)
    res["node_default"] = run_agents(b, 1, sec, ["fuse"])
    print("End-to-end latency, IMU sample published -> pose received (1 agent, 1 kHz IMU)")
    rows = [
        [f"round {i}: {k}", v["latency_ms_median"], v["latency_ms_p99"], v["in_node_ms_median"]]
        for i, rnd in enumerate(res["latency_rounds"]["rounds"])
        for k, v in rnd.items()
        if k != "ratio"
    ]
    nd = res["node_default"]
    rows.append(
        ["node, default settings", nd["latency_ms_median"], nd["latency_ms_p99"],
         nd["node_internal_latency_ms_median"]]
    )  # fmt: skip
    print(fmt_table(["run", "median ms", "p99 ms", "in-node median ms"], rows))
    lr = res["latency_rounds"]
    print(
        f"node (no reorder window) / relay median latency, per round: "
        f"{', '.join(f'{r:.2f}' for r in lr['ratios'])}; median {lr['ratio_median']:.2f}x, "
        f"quartiles {lr['ratio_quartiles'][0]:.2f}-{lr['ratio_quartiles'][1]:.2f} "
        f"(node median {lr['node_ms_median']:.3f} ms, relay {lr['relay_ms_median']:.3f} ms)"
    )
    # the window is record time: at x10 the default 50 ms is 5 ms of wall time, less than
    # zenoh's skew between the imu and ccd keys, and the detections' replays (not the
    # fusion) become the cost - the node falls behind. 500 ms = the default's 50 ms wall.
    res["throughput"] = run_agents(
        b, 1, sec, ["fuse", "--reorder-ms", "500"], speed=10.0, poses=False
    )
    th = res["throughput"]
    print(
        f"\nthroughput, one agent fed at x10 (500 ms window, no pose subscriber): "
        f"{th['records_per_s_fused']:.0f} records/s fused over the run + 1.2 s; received "
        f"{th['received_fraction_min']:.2f}, lag at the end {th['lag_s_max']:.2f} s, "
        f"{th['replays']} replays (publisher reached x{10 * th['publisher_realtime']:.1f})"
    )
    res["ceiling"] = ce = node_ceiling(sec)
    print(
        f"node work alone (no network, one core): {ce['records_per_s']:.0f} records/s = "
        f"{ce['agents_per_core']:.1f} agents' worth (CCD flight, 1 kHz IMU + detections); "
        f"once started {ce['steady_records_per_s']:.0f} records/s = "
        f"{ce['steady_agents_per_core']:.1f} agents"
    )
    counts = (1, 2, 4) if args.quick else (1, 2, 4, 8, 12, 16)
    res["agents"] = [run_agents(b, n, sec, ["fuse"], poses=False) for n in counts]
    res["agents_kept_up"] = _agents_table(
        res["agents"], "Agents in real time on one node (one process, one core)"
    )
    print(f"one node keeps up with {res['agents_kept_up']} agent(s) (goal >= 20)")
    counts1b = (4, 8) if args.quick else (12, 16, 20)
    res["agents_batched"] = [
        run_agents(b, n, sec, ["fuse"], poses=False, imu_batch=10) for n in counts1b
    ]
    res["agents_batched_kept_up"] = _agents_table(
        res["agents_batched"], "The same with IMU in batches of 10 (IMUBATCH / POSEBATCH)"
    )
    print(f"one node, IMU batched: {res['agents_batched_kept_up']} agent(s)")
    counts2 = (4, 8) if args.quick else (8, 12, 16, 20)
    res["machine"] = [run_agents(b, n, sec, ["fuse"], poses=False, shards=2) for n in counts2]
    res["machine_agents_kept_up"] = _agents_table(
        res["machine"], "Agents on the 2-core machine: two node processes, agents split by name"
    )
    print(
        f"two node processes keep up with {res['machine_agents_kept_up']} agent(s) "
        "(this process publishes them all, on the same 2 cores)"
    )
    counts3 = (8, 12) if args.quick else (16, 20, 24, 28, 32)
    res["machine_batched"] = [
        run_agents(b, n, sec, ["fuse"], poses=False, shards=2, imu_batch=10) for n in counts3
    ]
    res["machine_batched_agents_kept_up"] = _agents_table(
        res["machine_batched"], "The same with IMU in batches of 10 (IMUBATCH / POSEBATCH)"
    )
    print(f"two node processes, IMU batched: {res['machine_batched_agents_kept_up']} agent(s)")
    res["batched_latency"] = run_agents(b, 1, sec, ["fuse", "--reorder-ms", "0"], imu_batch=10)
    bl = res["batched_latency"]
    print(
        f"latency with IMU batches of 10 (batch published -> its poses received; samples "
        f"also wait up to 9 ms for their batch): median {bl['latency_ms_median']:.2f} ms, "
        f"p99 {bl['latency_ms_p99']:.2f} ms"
    )
    print(f"wrote {write_results('transport', res)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
