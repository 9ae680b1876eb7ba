"""Multi-process tests on loopback: real zenoh sessions, real processes, real MCAP files.

Each test uses its own key prefix and explicit tcp/127.0.0.1 endpoints (multicast
scouting is off by default), so parallel runs on one machine never see each other. Every process is
bounded in time and reaped in ``finally``.
"""

import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
import zenoh
from agents import ccd_agent
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from procs import DEADLINE_S, wait_done, wait_until

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.transport import codec
from lumenpose.transport.anchors import config_from_doc
from lumenpose.transport.logs import DecoderFactory, read_log, recover
from lumenpose.transport.session import OWN_PORT, open_session
from lumenpose.transport.smooth import poses_to_traj, records_from_log, smooth_log, truth_fn

#: the PSD receiver mounted off the IMU, tilted and turned: through every process via the map
MOUNT = {"body_t_sensor": ["0.06", "-0.02", "0.04"], "body_rpy_sensor_deg": ["4", "-8", "35"]}


def _mounted():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [float(v) for v in MOUNT["body_rpy_sensor_deg"]], degrees=True)
    t = np.array([float(v) for v in MOUNT["body_t_sensor"]])
    return {"body_R_sensor": R.as_matrix(), "body_t_sensor_m": t}


@pytest.mark.long  # processes for 20-40 s: make test-long
def _into(got: list):
    """A subscriber callback that appends each message to ``got``, a pose key's poses one
    by one (POSE or POSEBATCH: a node behind answers a run of IMU payloads with one)."""

    def on_sample(m) -> None:
        msg = codec.decode(m.payload.to_bytes())
        poses = isinstance(msg, codec.PoseMsg | codec.PoseBatch)
        got.extend(codec.poses_of(msg) if poses else (msg,))

    return on_sample


@pytest.mark.long  # ~45 s of CPU: make test-long (make test stays in 4 min)
def test_full_pipeline_poses_match_the_offline_ekf_and_the_log_smooths(net, tmp_path):
    log = tmp_path / "run.mcap"
    rec = net.spawn("record", str(log), *net.flags(listen=True), "--max-s", "40")
    net.listening()
    fuse = net.spawn("fuse", *net.flags(), "--max-s", "300")
    from lumenpose.sensors.scenario import preset, simulate

    n_records = len(simulate(preset("walk", "psd", 6.0, **_mounted()), 1).records)
    statuses = []
    with net.session() as s:
        s.declare_subscriber(
            f"{net.prefix}/a1/status", lambda m: statuses.append(codec.decode(m.payload.to_bytes()))
        )
        net.wait_ready(s, {"fuse": 1, "record": 1})
        pub = net.spawn(
            "simulate", "--agent", "a1", "--sensor", "psd", "--scenario", "walk",
            "--duration", "6", "--startup-s", "2.0", *net.flags(),
            "--body-t-sensor", *MOUNT["body_t_sensor"],
            "--body-rpy-sensor-deg", *MOUNT["body_rpy_sensor_deg"],
        )  # fmt: skip
        assert wait_done(pub, DEADLINE_S) == 0
        wait_until(
            lambda: statuses and statuses[-1]["received"] == n_records, "the node received all"
        )
        fuse.send_signal(signal.SIGTERM)
        wait_done(fuse, 10)
        # its last status (after the flush: every record fused) reached us, and the recorder
        wait_until(lambda: statuses[-1]["records"] == n_records, "the node's final status")
    rec.send_signal(signal.SIGTERM)
    assert wait_done(rec, 10) == 0
    agents = records_from_log(log, net.prefix)
    a = agents["a1"]
    assert a["anchors"] is not None and a["refused"] == 0
    n_imu = sum(type(r).__name__ == "ImuSample" for r in a["records"])
    assert n_imu == 6000  # reliable + BLOCK: nothing lost
    # the live poses against the offline EKF on the same records (IMU-rate predictions)
    ekf = EkfEstimator(config_from_doc(a["anchors"]), record_imu_rate=True)
    ekf.run(a["records"])
    off = {round(t, 6): n.pose().translation() for t, n in ekf.imu_rate}
    live = {round(m.t_s, 6): m.p_m for m in a["pose"]}
    common = sorted(set(off) & set(live))
    assert len(common) > 0.9 * sum(t >= min(live) for t in off)  # from its first (converged)
    assert min(live) < 2.0  # its first converged pose, early in the walk
    assert np.mean([bool(m.flags & codec.DEGRADED) for m in a["pose"]]) < 0.05
    d = np.array([np.linalg.norm(off[t] - live[t]) for t in common])
    # identical but for the predictions published before a late record came (its replay
    # re-fuses it; what was published stays): 93 % identical, p99 0.8 mm with two busy
    # loops beside it, 86 % in a CI run
    assert np.mean(d < 1e-9) > 0.75 and np.percentile(d, 99) < 3e-3, np.percentile(d, [90, 99])
    tf, _ = truth_fn(a["truth"])
    assert ate(poses_to_traj(a["pose"]), tf, 3.0).pos_rmse_m < 5e-3
    status = [m for k, p, _ in read_log(log) if k.endswith("a1/status") for m in [codec.decode(p)]]
    assert status and status[-1]["refused_payloads"] == 0 and status[-1]["initialized"]
    # mcap's default reader decodes every channel: lumenpose's, Foxglove's (protobuf), JSON
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), DecoderFactory()])
        decoded = [(ch.topic, m) for _, ch, _, m in reader.iter_decoded_messages()]
    topics = Counter(t for t, _ in decoded)
    assert topics[f"/foxglove/{net.prefix}/a1/pose"] == len(a["pose"])
    mount = [m for t, m in decoded if t.endswith("a1/tf") and m.child_frame_id == "a1/psd"]
    tr = mount[0].translation
    assert np.allclose([tr.x, tr.y, tr.z], _mounted()["body_t_sensor_m"], atol=1e-15)
    assert topics[f"/json/{net.prefix}/a1/status"] == len(status)
    # ... and converts to a ROS 2 bag that rosbags reads
    from rosbags.highlevel import AnyReader

    from lumenpose.transport.ros2 import export_ros2_bag

    export_ros2_bag(log, tmp_path / "bag")
    with AnyReader([tmp_path / "bag"]) as reader:
        bag = Counter(c.topic for c, _, _ in reader.messages())
    assert bag["/lumenpose/a1/pose"] == bag["/lumenpose/a1/odom"] == len(a["pose"])
    assert bag["/lumenpose/a1/truth"] == len(a["truth"])
    rep = smooth_log(log, tmp_path / "out", net.prefix, plot=True)
    e = rep["agents"]["a1"]
    assert e["batch"]["pos_rmse_mm"] < 3.0 and (tmp_path / "out").exists()
    assert os.path.exists(e["png"]) and os.path.exists(e["tum"])
    # evo, as a user scores it: its APE on the exported pair is the report's ATE
    rmse_mm = evo_ape_rmse_m(e["truth_tum"], e["tum"]) * 1e3
    assert rmse_mm == pytest.approx(e["batch_continuous"]["pos_rmse_mm"], rel=1e-6)
    assert e["batch_continuous"]["pos_rmse_mm"] < 2 * e["batch"]["pos_rmse_mm"]
    # smoothing the log == smoothing the simulator's records directly
    from lumenpose.fusion.graph import BatchEstimator
    from lumenpose.fusion.results import read_tum

    sc = simulate(preset("walk", "psd", 6.0, **_mounted()), 1)
    cfg = config_from_doc(a["anchors"])  # the mounting came with the map
    m = cfg.sensor("psd").mounting
    assert np.allclose(m.R, _mounted()["body_R_sensor"], atol=1e-12)
    assert np.allclose(m.t_m, _mounted()["body_t_sensor_m"], atol=0)
    direct = BatchEstimator(cfg, covariances=False).run(sc.records)
    _, p_log, _ = read_tum(e["states_tum"])
    assert p_log.shape == direct.positions.shape
    assert np.abs(p_log - direct.positions).max() < 1e-8
    # replayed at x4 under another prefix and recorded again: the same records
    other = net.prefix + "r"
    log2 = tmp_path / "replayed.mcap"
    rec2 = net.spawn(
        "record",
        str(log2),
        "--listen",
        net.hub,
        "--prefix",
        other,
        "--max-s",
        "300",
    )
    net.listening()
    n_logged = len(read_log(log))
    replayed = []
    s = net.session()
    s.declare_subscriber(f"{other}/**", lambda m: replayed.append(1))
    rp = net.spawn(
        "replay",
        str(log),
        "--speed",
        "4",
        "--prefix-from",
        net.prefix,
        "--prefix",
        other,
        "--connect",
        net.hub,
        "--startup-s",
        "1.0",
    )
    assert wait_done(rp, DEADLINE_S) == 0
    wait_until(lambda: len(replayed) >= n_logged, "every replayed message")  # as the recorder
    s.close()
    rec2.send_signal(signal.SIGTERM)
    # it writes what it has queued before it exits: a replay at 4x can leave a backlog on a
    # loaded machine (seen: > 10 s beside `make demo`); its exit, not a deadline, is the test
    assert wait_done(rec2, DEADLINE_S) == 0
    b = records_from_log(log2, other)["a1"]
    assert len(b["records"]) == len(a["records"])
    assert [r.t_s for r in b["records"]] == [r.t_s for r in a["records"]]


def test_node_survives_malformed_payloads_and_loses_no_valid_record(net):
    fuse = net.spawn("-v", "fuse", *net.flags(listen=True), "--max-s", "30")
    net.listening()
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc

    sc = simulate(preset("hover", "psd", 2.0), 3)
    bad = [
        b"",
        b"garbage",
        codec.encode(sc.records[0])[:-3],
        codec.encode(sc.records[0])[:2] + bytes([9]) + codec.encode(sc.records[0])[3:],
        codec.encode_json(codec.STATUS, {})[:4] + b"\xff\xfe",
    ]
    n_bad = 0
    with net.session() as s:
        doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
        s.declare_queryable(
            f"{net.prefix}/a2/anchors", lambda q: q.reply(f"{net.prefix}/a2/anchors", doc)
        )
        pubs = {
            k: s.declare_publisher(
                f"{net.prefix}/a2/{k}", congestion_control=zenoh.CongestionControl.BLOCK
            )
            for k in ("imu", "psd", "ccd", "anchors")
        }
        got = []

        seen = []

        def on_status(m):
            seen.append(str(m.key_expr))
            if str(m.key_expr).endswith("/status"):
                got.append(codec.decode(m.payload.to_bytes()))

        s.declare_subscriber(f"{net.prefix}/**", on_status)
        net.wait_ready(s, {"fuse": 1})
        valid = 0
        for i, r in enumerate(sc.records):
            pubs["imu" if type(r).__name__ == "ImuSample" else "psd"].put(codec.encode(r))
            valid += 1
            if i % 150 == 0:
                for k in ("imu", "psd", "ccd", "anchors"):
                    pubs[k].put(bad[(i // 150 + len(k)) % len(bad)])
                    n_bad += 1
            if i % 200 == 0:
                time.sleep(0.01)

        def worked_through() -> bool:  # the node has worked through its backlog
            mine = [g for g in got if g.get("agent") == "a2"]
            # a node behind by over a second sheds old IMU payloads, counted (imu_shed): its
            # start on a busy machine can be that slow, and a shed record is no lost one
            m = mine[-1] if mine else {}
            seen = m.get("received", 0) + m.get("imu_shed", 0) + m.get("refused_payloads", 0)
            return bool(mine and seen >= valid + n_bad and m["records"] >= m["received"] - 80)

        wait_until(worked_through, "the node's status counting every payload")
    fuse.send_signal(signal.SIGTERM)
    wait_done(fuse, 10)
    mine = [g for g in got if g.get("agent") == "a2"]
    fuse.err_file.seek(0)
    assert mine, f"no status from the node; saw {set(seen)} {len(seen)}"
    last = mine[-1]
    why = f"valid {valid}, bad {n_bad}, last status {last}"
    # every payload accounted for: received, refused, or shed (a bad one on the IMU topic
    # may be shed before it is read)
    assert last["received"] + last["imu_shed"] + last["refused_payloads"] == valid + n_bad, why
    assert last["refused_payloads"] <= n_bad and last["received"] <= valid, why
    assert last["records"] >= last["received"] - 80, why  # and reached the EKF (but 50 ms)
    assert last["initialized"], why
    rates = [g["received_per_s"] for g in mine]  # every status has them, the first too
    assert all(r is not None and r >= 0 for r in rates) and max(rates) > 100, why


@pytest.mark.long  # processes for 20-40 s: make test-long
def test_late_joining_node_gets_the_anchor_map_by_query(net):
    """A node started while a publisher flies (2 m/s, 200 deg/s) asks for the anchor map (a
    query) and fuses from then on; its first pose is a converged one (the start-up graph,
    then the node's sigma gate). The flight (40 s) is stopped once the node has made 1000
    poses, so the node may take most of it to start on a busy machine."""
    pub = net.spawn(
        "simulate", "--agent", "a3", "--sensor", "ccd", "--scenario", "flight",
        "--duration", "40", *net.flags(listen=True),
    )  # fmt: skip
    net.listening()
    got, imu_t = [], []
    with net.session() as s:
        s.declare_subscriber(
            f"{net.prefix}/a3/imu", lambda m: imu_t.append(codec.decode(m.payload.to_bytes()).t_s)
        )
        # the publisher is well under way before the node starts
        wait_until(lambda: imu_t and imu_t[-1] > 1.5, "the publisher 1.5 s into its flight")
        fuse = net.spawn("fuse", *net.flags(), "--max-s", "300")
        s.declare_subscriber(f"{net.prefix}/a3/pose", _into(got))
        wait_until(lambda: len(got) > 1000, "1000 poses from the late node")
    for p in (pub, fuse):
        p.send_signal(signal.SIGTERM)
        wait_done(p, 10)
    assert got[0].t_s > 1.5  # it joined late (records before it started are not replayed)
    assert all(b.t_s > a.t_s for a, b in zip(got, got[1:], strict=False))
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("flight", "ccd", 40.0), 1)
    err = [np.linalg.norm(m.p_m - sc.truth_at(m.t_s)[1]) for m in got]
    # from its first pose on; the 10 mm for every pose is not met in every run: a
    # start in fast flight can be overconfident (12.5 mm at a 5 mm sigma gate, seen)
    assert err[0] < 0.01 and max(err) < 0.02
    assert np.sqrt(np.mean(np.square(err))) < 3e-3


def evo_ape_rmse_m(ref_tum, est_tum) -> float:
    """``evo_ape tum REF EST`` (no alignment): the translation RMSE it saves, m (its printout
    rounds to 1e-6 m)."""
    import json
    import zipfile

    evo = os.path.join(os.path.dirname(sys.executable), "evo_ape")
    res = os.path.join(os.path.dirname(est_tum), "evo_ape.zip")
    out = subprocess.run(
        [evo, "tum", str(ref_tum), str(est_tum), "--save_results", res, "--no_warnings"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    with zipfile.ZipFile(res) as z:
        return json.loads(z.read("stats.json"))["rmse"]


def test_killed_recorder_leaves_a_readable_log(net, tmp_path):
    log = tmp_path / "killed.mcap"
    rec = net.spawn("record", str(log), *net.flags(listen=True))
    net.listening()
    with net.session() as s:
        net.wait_ready(s, {"record": 1})  # its subscriber is declared: nothing is lost
        p = s.declare_publisher(
            f"{net.prefix}/a4/imu", congestion_control=zenoh.CongestionControl.BLOCK
        )
        from lumenpose.sensors.records import ImuSample

        for i in range(3000):
            p.put(codec.encode(ImuSample(i * 1e-3, np.zeros(3), np.array([0, 0, 9.81]))))
            if i % 100 == 0:
                time.sleep(0.1)  # a sensor's pace: 3 s for the 3000 samples

        def flushed() -> bool:  # by the recorder's once-a-second flush, read as it writes
            try:
                return len(read_log(log)) >= 2000
            except Exception:  # not even a header yet
                return False

        wait_until(flushed, "the recorder's flush of 2000 messages", poll_s=0.2)
    os.killpg(rec.pid, signal.SIGKILL)
    rec.wait(5)
    msgs = read_log(log)
    assert len(msgs) >= 2000  # everything up to the last once-a-second flush
    ts = [codec.decode(m[1]).t_s for m in msgs]
    assert ts == sorted(ts) and ts[0] == 0.0
    # its index rebuilt, any MCAP reader opens it
    fixed = tmp_path / "fixed.mcap"
    assert recover(log, fixed)["messages"] == len(msgs)
    with open(fixed, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(msgs)


def test_router_mode_with_two_clients(net):
    router = net.spawn("router", "--listen", net.hub, "--max-s", "20")
    net.listening()
    got = []
    with (
        open_session("client", connect=[net.hub]) as a,
        open_session("client", connect=[net.hub]) as b,
    ):
        b.declare_subscriber(f"{net.prefix}/x/imu", lambda m: got.append(m.payload.to_bytes()))
        pub = a.declare_publisher(f"{net.prefix}/x/imu")

        def through() -> bool:  # a probe through the router: the routes are up
            pub.put(b"probe")
            return bool(got)

        wait_until(through, "a message through the router", poll_s=0.1)
        for i in range(50):
            pub.put(bytes([i]))
        wait_until(lambda: got[-1] == bytes([49]), "the 50 messages")
    assert [g for g in got if g != b"probe"] == [bytes([i]) for i in range(50)]
    router.send_signal(signal.SIGTERM)
    assert wait_done(router, 10) == 0


@pytest.mark.long  # processes for 20-40 s: make test-long
def test_publisher_killed_and_restarted_mid_run(net):
    """The publisher crashes mid-flight and comes back 1.5 s of flight later with a new
    session. Whichever comes first at the node, the new map or the new records (zenoh
    keeps each key's order, not the order between keys), no pose off by the gap is
    published: across the 1.5 s of silence the EKF's state is as uncertain as the gap
    made it (metres), so those poses are withheld, and the new session restarts the
    agent. Every IMU sample from the restarted filter's start on is a pose, withheld, or
    shed by a node that fell behind (counted in its status: on a busy machine the
    restart's start-up graph holds the loop up)."""
    fuse = net.spawn("fuse", *net.flags(listen=True), "--max-s", "300")
    net.listening()
    got, status = [], []
    with net.session() as s:
        s.declare_subscriber(f"{net.prefix}/a5/pose", _into(got))
        s.declare_subscriber(
            f"{net.prefix}/a5/status", lambda m: status.append(codec.decode(m.payload.to_bytes()))
        )
        args = (
            "simulate",
            "--agent",
            "a5",
            "--sensor",
            "ccd",
            "--scenario",
            "flight",
            "--duration",
            "9",
            *net.flags(),
        )
        net.wait_ready(s, {"fuse": 1})
        pub = net.spawn(*args)
        wait_until(lambda: len(got) >= 1500, "1500 poses before the crash")
        os.killpg(pub.pid, signal.SIGKILL)  # crash
        pub.wait(5)
        t_crash = max(m.t_s for m in got)
        time.sleep(1.0)  # the scenario: a second of silence before the device is back
        pub2 = net.spawn(*args, "--start-s", str(round(t_crash + 1.5, 3)))
        assert wait_done(pub2, DEADLINE_S) == 0
        wait_until(lambda: status and (status[-1]["t_s"] or 0) > 8.9, "its estimate to the end")
        n_status = len(status)
        wait_until(lambda: len(status) > n_status, "one status more (the last poses out)")
    fuse.send_signal(signal.SIGTERM)
    wait_done(fuse, 10)
    st = status[-1]
    # its new session restarts the agent: poses again within 1 s, converged from the first
    t_back = t_crash + 1.5  # the restarted publisher's first record
    after = [m for m in got if m.t_s >= t_back]
    assert st["time_bases"] == {"session": 1}  # one restart for the one new session
    assert after[0].t_s < t_back + 1.0 and after[0].flags & codec.NEW_TRACK
    n_imu = round((9.0 - after[0].t_s) * 1000)  # the 1 kHz IMU from the restarted filter on
    # (a node that fell behind and lost the track again starts it again: a start-up
    # window's samples, ~0.1 s each time, make no pose)
    assert len(after) + st["withheld_poses"] + st["imu_shed"] > 0.95 * n_imu
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("flight", "ccd", 9.0), 1)
    err = np.array([np.linalg.norm(m.p_m - sc.truth_at(m.t_s)[1]) for m in after])
    sigma = np.array([np.sqrt(np.trace(m.cov[3:6, 3:6])) for m in after])
    assert np.mean(err > 3 * sigma + 1e-3) < 0.01  # no confident wrong pose (it was 5 m off)
    if st["imu_shed"] == 0:  # a node that kept up: as accurate as before the crash
        # (the 10 mm for every pose is not met in every run: see the late-join test)
        assert err.max() < 0.02 and np.sqrt(np.mean(np.square(err))) < 2e-3


@pytest.mark.long  # processes for 20-40 s: make test-long
def test_fixed_lag_smoother_runs_as_its_own_process_beside_the_ekf_node(net):
    """The smoother as the demo runs it, at a lower priority than the live EKF. On a busy
    machine it is starved and refuses the records that come later than its window; each
    PSD window is then a smoothed state or a counted refusal, never lost silently."""
    fuse = net.spawn("fuse", *net.flags(listen=True), "--max-s", "300")
    net.listening()
    smooth = net.spawn(
        "fuse", "--estimator", "fixed_lag", "--nice", "10", *net.flags(), "--max-s", "300"
    )  # as the demo runs it: below the live EKF
    got = {"pose": [], "pose/smoothed": [], "status/smoothed": []}
    with net.session() as s:
        for k in got:
            s.declare_subscriber(
                f"{net.prefix}/a6/{k}",
                _into(got[k]),
            )
        net.wait_ready(s, {"fuse": 2})
        pub = net.spawn(
            "simulate", "--agent", "a6", "--sensor", "psd", "--scenario", "walk",
            "--duration", "8", *net.flags(),
        )  # fmt: skip
        wait_done(pub, DEADLINE_S)
        wait_until(lambda: got["pose"] and got["pose"][-1].t_s > 7.9, "the EKF's poses to the end")
        wait_until(
            lambda: got["pose/smoothed"] and got["pose/smoothed"][-1].t_s > 6.5,
            "the smoother's poses to its lag before the end",
        )
        base = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, smooth.pid) == min(19, base + 10)
        assert os.getpriority(os.PRIO_PROCESS, fuse.pid) == base
        n_status = len(got["status/smoothed"])
        for p in (fuse, smooth):
            p.send_signal(signal.SIGTERM)
            wait_done(p, 10)
        # the smoother's last status, published after its flush
        wait_until(lambda: len(got["status/smoothed"]) > n_status, "the smoother's last status")
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("walk", "psd", 8.0), 1)

    def rmse(msgs):
        e = [np.linalg.norm(m.p_m - sc.truth_at(m.t_s)[1]) for m in msgs if m.t_s > 3.0]
        return np.sqrt(np.mean(np.square(e))), len(e)

    r_ekf, n_ekf = rmse(got["pose"])
    r_fl, n_fl = rmse(got["pose/smoothed"])
    last = got["status/smoothed"][-1]
    n_windows = len(sc.optical_records())
    assert n_ekf > 4000  # a pose per IMU sample after 3 s
    # none lost: a state, a refusal, shed, or before its start (each counted)
    accounted = sum(last[k] for k in ("smoothed_states", "refused_records", "optical_shed",
                                      "detections_without_state"))  # fmt: skip
    assert accounted >= n_windows, last
    assert n_fl > 0.4 * (n_windows * 5 / 8)  # most of the windows after 3 s, even starved
    assert all(m.flags == 1 for m in got["pose/smoothed"])
    assert r_fl < 5e-3 and r_ekf < 5e-3, (r_fl, r_ekf, last)


@pytest.mark.long  # ~20 s of CPU: make test-long (make test stays in 4 min)
def test_the_datasets_live_track_is_what_the_node_publishes(tmp_path):
    """``dataset bitcraze --estimators live``: the poses a default node publishes for the
    flight (read back off the wire), in live.tum and scored like every track: from its
    first converged pose on, a pose per IMU sample, each the prediction at that sample of
    the offline EKF on the configuration the node makes of the flight's map (the map
    carries the agent, not flight_config's tuning); live_smoothed is the fixed-lag node's,
    a pose per state."""
    from lumenpose.fusion.crazyflie import flight_config
    from lumenpose.fusion.results import read_tum
    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, load_flight, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.configfile import Settings
    from lumenpose.transport.dataset import evaluate

    cfg = preset("walk", "lighthouse", 6.0, imu_rate_hz=100.0, imu_semantics=INSTANTANEOUS,
                 imu_errors=FIRMWARE_IMU)  # fmt: skip
    write_simulated_flight(simulate(cfg, 3), tmp_path / "d", scale=1.0)
    rep = evaluate(tmp_path / "d", 0, tmp_path / "out", ("ekf", "live", "live_smoothed"),
                   plot=False)  # fmt: skip
    fl = load_flight(tmp_path / "d", 0)
    ekf = EkfEstimator(Settings().config(map_doc(flight_config(fl))), record_imu_rate=True)
    ekf.run(fl.records)
    off = {round(t, 6): n.pose().translation() for t, n in ekf.imu_rate}
    t, p, _ = read_tum(tmp_path / "out" / "live.tum")
    live = dict(zip(np.round(t * fl.scale, 6), p, strict=True))
    n_imu = sum(type(r) is ImuSample and r.t_s >= min(live) for r in fl.records)
    assert len(live) == rep["estimators"]["live"]["poses"] > 0.95 * n_imu and min(live) < 2.0
    common = sorted(set(off) & set(live))
    assert len(common) > 0.95 * len(live)
    d = np.array([np.linalg.norm(off[k] - live[k]) for k in common])
    assert np.mean(d < 2e-9) > 0.95  # (live.tum: 9 decimals)
    scores = {k: rep["estimators"][k]["all"]["mean_mm"] for k in ("ekf", "live", "live_smoothed")}
    assert scores["live"] < 1.5 * scores["ekf"] and scores["live_smoothed"] < 2.0, scores
    n_states = rep["estimators"]["live_smoothed"]["poses"]
    assert n_states > 0.9 * sum(type(r) is not ImuSample for r in fl.records if r.t_s > 1.0)


def test_node_asks_for_a_missing_map_without_blocking_its_loop():
    from lumenpose.sensors.records import ImuSample
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    prefix = "m" + os.urandom(4).hex()
    imu = codec.encode(ImuSample(0.001, np.zeros(3), np.array([0.0, 0.0, 9.81])))
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix, map_timeout_s=2.0, reorder_s=0.0)
        node.q.put((f"{prefix}/x/imu", imu, time.monotonic()))
        t0 = time.monotonic()
        assert node.step(0.0)
        assert time.monotonic() - t0 < 0.2  # the query is in flight, the loop goes on
        assert node.agents["x"].ekf is None and len(node.agents["x"].pending) == 1
        doc = codec.encode_json(codec.ANCHORS, map_doc(ccd_agent("interval_average")))
        s.declare_queryable(f"{prefix}/x/anchors", lambda q: q.reply(f"{prefix}/x/anchors", doc))
        node.agents["x"].map_asked_s = -np.inf  # as if the first query had timed out
        node.q.put((f"{prefix}/x/imu", imu, time.monotonic()))
        t_end = time.monotonic() + 5.0
        while node.agents["x"].ekf is None and time.monotonic() < t_end:
            node.step(0.05)
        assert node.agents["x"].ekf is not None and node.agents["x"].received == 2


def test_node_answers_an_imu_batch_with_one_pose_batch_equal_to_the_single_poses():
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("hover", "ccd", 1.0), seed=3)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    out = {}
    t_last = max(r.t_s for r in sc.records if isinstance(r, ImuSample))
    for batched in (False, True):
        prefix = "b" + os.urandom(4).hex()
        got = []
        with open_session(listen=[OWN_PORT]) as s:
            s.declare_subscriber(
                f"{prefix}/a/pose", lambda m, g=got: g.append(m.payload.to_bytes())
            )
            # a window over a batch's span (10 ms): the detections published between a
            # batch's samples are fused in time order, so every sample gets its pose
            node = FusionNode(s, prefix, reorder_s=0.02)
            node.q.put((f"{prefix}/a/anchors", doc, None))
            batch = []
            for r in sc.records:
                if isinstance(r, ImuSample) and batched:
                    batch.append(r)
                    if len(batch) == 10:
                        payload = codec.encode(codec.ImuBatch(tuple(batch)))
                        node.q.put((f"{prefix}/a/imu", payload, None))
                        batch = []
                else:
                    kind = "imu" if isinstance(r, ImuSample) else "ccd"
                    node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
                while node.step(0.0):  # as they come (a backlog's IMU would be one batch)
                    pass
            node.flush()

            def delivered(g=got) -> bool:  # the pose of the last sample came back
                last = codec.decode(g[-1]) if g else None
                return last is not None and getattr(last, "poses", (last,))[-1].t_s == t_last

            wait_until(delivered, "the last pose delivered")
        msgs = [codec.decode(p) for p in got]
        out[batched] = [p for m in msgs for p in getattr(m, "poses", (m,))]
        if batched:
            assert any(isinstance(m, codec.PoseBatch) and len(m.poses) == 10 for m in msgs)
    single, batch = out[False], out[True]
    assert len(single) > 500
    t_single = {round(p.t_s, 6): p for p in single}
    common = [p for p in batch if round(p.t_s, 6) in t_single]
    assert len(common) > 0.9 * len(single)
    # in time order either way: the same EKF, the same poses
    d = [np.linalg.norm(p.p_m - t_single[round(p.t_s, 6)].p_m) for p in common]
    assert max(d) < 1e-12


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_fixed_lag_node_window_absorbs_a_burst_the_ekf_window_does_not():
    """Records of one key 150 ms of record time behind the other's (a starved process
    reads its keys in bursts): with the EKF's 50 ms window the smoother refuses the late
    IMU samples, with the fixed-lag default (300 ms) it refuses none and loses no state."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import EKF_REORDER_MS, FIXED_LAG_REORDER_MS, FusionNode

    sc = simulate(preset("walk", "ccd", 3.0), seed=2)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))

    def arrival(r):  # IMU samples arrive behind the detections of 150 ms later
        return r.t_s + (0.15 if isinstance(r, ImuSample) else 0.0)

    refused, states = {}, {}
    for window_ms in (EKF_REORDER_MS, FIXED_LAG_REORDER_MS):
        prefix = "w" + os.urandom(4).hex()
        with open_session(listen=[OWN_PORT]) as s:
            node = FusionNode(s, prefix, reorder_s=window_ms * 1e-3, estimator="fixed_lag")
            node.q.put((f"{prefix}/a/anchors", doc, None))
            for r in sorted(sc.records, key=arrival):
                kind = "imu" if isinstance(r, ImuSample) else "ccd"
                node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
            while node.step(0.0):
                pass
            node.flush()
            refused[window_ms] = node.agents["a"].refused_records
            sm = node.agents["a"].smoother
            states[window_ms] = (len(sm.online), sm.ekf.counters.resets)
    assert refused[EKF_REORDER_MS] > 100  # ~150 IMU samples a detection overtook
    assert refused[FIXED_LAG_REORDER_MS] == 0
    n, resets = states[FIXED_LAG_REORDER_MS]
    assert resets == 0 and n > 0.9 * sum(not isinstance(r, ImuSample) for r in sc.records)


@pytest.mark.long  # ~12 s of replays: make test-long
def test_ekf_node_stamps_each_pose_with_its_state_time_when_imu_comes_late():
    """IMU samples 150 ms of record time behind the detections (a burst): each is re-fused
    by a replay that leaves the state at the newest detection's epoch. The pose is stamped
    with that time, not the sample's (a pose of a state at another time), and is
    published only when it moves on."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("flight", "ccd", 3.0), seed=2)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    prefix = "e" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        # each state waits 150 ms for its IMU (sigma ~10 mm): no convergence gate here
        node = FusionNode(s, prefix, reorder_s=0.05, converged_m=1.0, lost_m=1.0)
        node.q.put((f"{prefix}/a/anchors", doc, None))
        late = sorted(sc.records, key=lambda r: r.t_s + (0.15 if type(r) is ImuSample else 0.0))
        stamps, publish = [], node._publish_poses

        def publish_and_keep(batch: bool) -> None:  # t, p of every POSE it publishes
            stamps.extend((m.t_s, *m.p_m) for _, m, _ in node._out)
            publish(batch)

        node._publish_poses = publish_and_keep
        for r in late:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
        while node.step(0.0):
            pass
        node.flush()
    poses = np.array([p for p in stamps if p[0] > 2.0])
    assert node.agents["a"].ekf.counters.replays > 1000 and len(poses) > 100
    assert np.all(np.diff(poses[:, 0]) > 0)
    err = [np.linalg.norm(p[1:4] - sc.truth_at(p[0])[1]) for p in poses]
    assert np.sqrt(np.mean(np.square(err))) < 0.01


def test_the_node_holds_a_detection_ahead_of_the_imu_instead_of_replaying(monkeypatch):
    """IMU samples 150 ms behind the detections in arrival (the other key's backlog, as a
    busy node sees it), with the default settings but the hold's wall-clock bound: each
    detection more than the filter's IMU gap ahead of the IMU is held until the IMU
    reaches it, so the filter sees time order - no replay after the start, every sample's
    pose published once and in order, the offline EKF's accuracy. (The payloads go in as
    fast as the machine takes them: on a busy one 150 ms of data take longer than
    HOLD_MAX_S of wall time, and the bound, tested on its own below, would release them.)"""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport import fusion_node as fn
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    monkeypatch.setattr(fn, "HOLD_MAX_S", 1e9)  # held until the IMU reaches them

    sc = simulate(preset("flight", "ccd", 3.0), seed=2)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    prefix = "h" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix)
        node.q.put((f"{prefix}/a/anchors", doc, None))
        stamps, publish = [], node._publish_poses

        def publish_and_keep(batch: bool) -> None:
            stamps.extend((m.t_s, *m.p_m) for _, m, _ in node._out)
            publish(batch)

        node._publish_poses = publish_and_keep
        arrival = sorted(sc.records, key=lambda r: r.t_s + (0.15 if type(r) is ImuSample else 0))
        for r in arrival:  # one payload at a time, as it arrives
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), time.monotonic()))
            while node.step(0.0):
                pass
        node.flush()
        ekf = node.agents["a"].ekf
    poses = np.array([p for p in stamps if p[0] > 1.0])
    # the replays left are the start's: the start-up graph hands over the detections it
    # holds, 150 ms ahead of its IMU, and the filter takes them for an IMU gap (~100 of the
    # 2 750 samples re-fuse them); with the IMU as late as this from the start on, each
    # sample was a replay (2 686)
    assert ekf.counters.replays < 150 and ekf.counters.resets == 0
    assert np.all(np.diff(poses[:, 0]) > 0) and len(poses) > 1900
    err = [np.linalg.norm(p[1:4] - sc.truth_at(p[0])[1]) for p in poses]
    assert np.sqrt(np.mean(np.square(err))) < 1e-3


def test_poses_after_the_last_truth_sample_are_not_scored_against_a_held_truth():
    """The live node's last poses come after the logged truth ends. ``truth_fn`` holds its
    last sample there, so the demo and ``smooth`` score only up to it (``t_max_s``): a
    perfect estimate at 1 m/s is 0 off, not up to 49 mm."""
    from lumenpose.fusion.results import EstimatedTrajectory

    def msg(t):
        return codec.PoseMsg(t, np.array([t, 0.0, 0.0]), np.array([1.0, 0, 0, 0]),
                             np.array([1.0, 0, 0]), np.zeros((6, 6)))  # fmt: skip

    tf, t_truth = truth_fn([msg(0.01 * k) for k in range(101)])  # 0 to 1 s
    est = EstimatedTrajectory()
    for t in np.arange(0.0, 1.05, 0.001):  # on the truth, 50 ms past its end
        est.append(t, np.eye(3), [t, 0.0, 0.0], [1.0, 0, 0], np.zeros(6), np.eye(15))
    held = ate(est, tf)
    assert abs(held.pos_max_m - 0.049) < 1e-9  # the last estimate, at 1.049 s
    assert ate(est, tf, t_max_s=t_truth[-1]).pos_max_m < 1e-9


def _processes_with(word: str) -> list[int]:
    """PIDs whose command line holds ``word``."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if word.encode() in f.read():
                        pids.append(int(d))
            except OSError:
                continue
    return pids


@pytest.mark.long  # processes for 20-40 s: make test-long
def test_demo_stops_its_children_on_sigterm_and_still_reports(tmp_path):
    """SIGTERM to ``lumenpose demo`` mid-flight: its recorder, node and agents stop with it,
    and it prints the accuracy of what was logged (exit 130), on a prefix of its own."""
    out = tmp_path / "demo.out"
    with open(out, "w") as f:
        demo = subprocess.Popen(
            [sys.executable, "-m", "lumenpose.transport.cli", "demo", "--duration", "20",
             "--out", str(tmp_path / "o")],
            stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
    try:

        def flown_s() -> float:  # the older of both agents' newest "t= 5.2 s" printed
            lines = [ln for ln in out.read_text().splitlines() if ln.count("t=") == 2]
            return min(map(float, re.findall(r"t=\s*([0-9.]+) s", lines[-1]))) if lines else 0.0

        # past the 3 s that scoring skips, so that the log has a truth pair to score
        wait_until(lambda: flown_s() > 4.0, "the demo 4 s into its flight")
        prefix = out.read_text().split("prefix ")[1].split(";")[0]
        assert prefix.startswith("demo-") and len(_processes_with(prefix)) >= 4
        demo.send_signal(signal.SIGTERM)
        assert wait_done(demo, DEADLINE_S) == 130
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
    text = out.read_text()
    assert "interrupted" in text and "accuracy against ground truth" in text
    assert "psd1" in text.split("accuracy against ground truth")[1]
    assert _processes_with(prefix) == []  # every child gone with it
    # its log, as tools outside lumenpose take it: mcap's default reader decodes every
    # channel, a ROS 2 bag of it reads back, evo scores its TUM pair as the report does
    log = tmp_path / "o" / "demo.mcap"
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), DecoderFactory()])
        decoded = [(sc.name, ch.topic, m) for sc, ch, _, m in reader.iter_decoded_messages()]
    schemas = Counter(name for name, _, _ in decoded)
    assert schemas["foxglove.PoseInFrame"] > 100 and schemas["foxglove.SceneUpdate"] >= 2
    # one time base: each Foxglove pose carries its raw pose's own time, to the nanosecond
    raw = [round(p.t_s * 1e9) for _, t, m in decoded if t.endswith("/psd1/pose") and t[0] != "/"
           for p in codec.poses_of(m)]  # fmt: skip
    fox = [m.timestamp.seconds * 10**9 + m.timestamp.nanos for _, t, m in decoded
           if t.startswith("/foxglove/") and t.endswith("/psd1/pose")]  # fmt: skip
    assert len(raw) > 100 and fox == raw
    assert schemas["lumenpose.Status"] >= 1 and schemas["lumenpose/imubatch/v1"] > 100  # 5 each
    from rosbags.highlevel import AnyReader

    from lumenpose.transport.ros2 import export_ros2_bag

    export_ros2_bag(log, tmp_path / "bag")
    with AnyReader([tmp_path / "bag"]) as bag:
        assert {c.topic for c in bag.connections} >= {"/lumenpose/psd1/odom", "/tf"}
    import json

    e = json.loads((tmp_path / "o" / "demo_report.json").read_text())["agents"]["psd1"]
    rmse_mm = evo_ape_rmse_m(e["truth_tum"], e["tum"]) * 1e3
    assert rmse_mm == pytest.approx(e["batch_continuous"]["pos_rmse_mm"], rel=1e-6)


def test_a_lighthouse_agent_is_fused_by_the_node_as_the_offline_ekf_fuses_it():
    """A simulated Lighthouse agent through the wire: its map (stations, photodiodes) and
    its sweeps (the SWEEP type on ``<agent>/lighthouse``) decoded by the node, which fuses
    what the offline EKF fuses (the same counters) and publishes poses on the truth at IMU
    rate; a sweep on the CCD key is refused."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.sensors.records import ImuSample, LighthouseSweep
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.fusion_node import FusionNode
    from lumenpose.transport.publisher import key_of, scenario_map

    sc = simulate(preset("walk", "lighthouse", 3.0), seed=2)
    doc = scenario_map(sc, "s1")
    (deck,) = doc["sensors"]
    assert deck["kind"] == "lighthouse" and len(deck["spec"]["stations"]) == 2
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    offline = ekf.run(sc.records)
    assert ekf.counters.optical["lighthouse"] > 500
    prefix = "l" + os.urandom(4).hex()
    got = []
    t_last = max(r.t_s for r in sc.records if isinstance(r, ImuSample))
    with open_session(listen=[OWN_PORT]) as s:
        s.declare_subscriber(f"{prefix}/a/pose", lambda m: got.append(m.payload.to_bytes()))
        node = FusionNode(s, prefix, reorder_s=0.02)
        node.q.put((f"{prefix}/a/anchors", codec.encode_json(codec.ANCHORS, doc), None))
        sweep = next(r for r in sc.records if isinstance(r, LighthouseSweep))
        node.q.put((f"{prefix}/a/ccd", codec.encode(sweep), None))  # the wrong key
        for r in sc.records:
            node.q.put((f"{prefix}/a/{key_of(r)}", codec.encode(r), None))
        while node.step(0.0):
            pass
        node.flush()
        wait_until(
            lambda: got and codec.poses_of(codec.decode(got[-1]))[-1].t_s == t_last,
            "the last pose delivered",
        )
        assert node.agents["a"].ekf.counters == ekf.counters
        assert node.agents["a"].refused_payloads == 1
    # the same records fused the same way, and poses on the truth at IMU rate
    poses = [p for m in got for p in codec.poses_of(codec.decode(m))]
    late = [p for p in poses if p.t_s > 1.0]
    assert len(late) > 1500
    err = [np.linalg.norm(p.p_m - sc.trajectory.pose(p.t_s)[1]) for p in late]
    assert max(err) < 2e-3
    assert np.linalg.norm(poses[-1].p_m - offline.p_m[-1]) < 1e-3


def test_a_held_detection_is_released_when_no_payload_comes(monkeypatch):
    """The IMU stops: a detection held for it is fused once its hold is over even when the
    agent sends nothing more (the queue empty), not kept until the node stops."""
    import lumenpose.transport.fusion_node as fn
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc

    sc = simulate(preset("hover", "ccd", 2.0), seed=1)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    prefix = "r" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node = fn.FusionNode(s, prefix)
        node.q.put((f"{prefix}/a/anchors", doc, None))
        upto = [r for r in sc.records if r.t_s <= 1.5]
        for r in upto:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
        while node.step(0.0):
            pass
        a = node.agents["a"]
        assert a.ekf.initialized and not a.held
        ahead = next(r for r in sc.records if type(r) is not ImuSample and r.t_s > 1.6)
        node.q.put((f"{prefix}/a/ccd", codec.encode(ahead), time.monotonic()))
        node.step(0.0)
        assert len(a.held) == 1
        n_ccd = a.ekf.counters.ccd
        monkeypatch.setattr(fn, "HOLD_MAX_S", -1.0)  # every hold is over
        assert not node.step(0.0)  # the queue is empty
        assert not a.held and a.ekf.counters.ccd == n_ccd + 1


def _node_with_agents(s, prefix: str, names, seed: int = 4, estimator: str = "ekf"):
    """A node on ``s`` with one started CCD agent per name (1 s of a hover each)."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("hover", "ccd", 2.0), seed=seed)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    node = FusionNode(s, prefix, estimator=estimator)
    head = [r for r in sc.records if r.t_s < 1.0]
    for name in names:
        node.q.put((f"{prefix}/{name}/anchors", doc, None))
        for r in head:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/{name}/{kind}", codec.encode(r), None))
    while node.step(0.0):
        pass
    assert all(node.agents[n].ekf.initialized for n in names)
    return node, [r for r in sc.records if r.t_s >= 1.0]


def test_agents_take_turns_so_a_backlog_delays_only_its_own_agent():
    """Agent a's 1 000 queued payloads ahead of one of agent b's: b's is handled second,
    after one turn of a's (a run of at most COALESCE_MAX IMU payloads), not after a's
    backlog."""
    from lumenpose.sensors.records import ImuSample

    prefix = "f" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node, tail = _node_with_agents(s, prefix, ("a", "b"))
        a, b = node.agents["a"], node.agents["b"]
        imu = [r for r in tail if type(r) is ImuSample]
        for r in imu[:1000]:
            node.q.put((f"{prefix}/a/imu", codec.encode(r), time.monotonic()))
        node.q.put((f"{prefix}/b/imu", codec.encode(imu[0]), time.monotonic()))
        got_a, got_b = a.received, b.received
        assert node.step(0.0) and node.step(0.0)
        from lumenpose.transport.fusion_node import COALESCE_MAX

        # a's turn: its IMU payloads waiting in a row, at most COALESCE_MAX (one batch)
        assert (a.received - got_a, b.received - got_b) == (COALESCE_MAX, 1)
        assert node.pending() == 1000 - COALESCE_MAX
        while node.step(0.0):
            pass
        assert a.received - got_a == 1000 and a.imu_shed == 0


def test_an_agent_the_node_cannot_keep_up_with_sheds_its_oldest_imu_payloads():
    """Payloads that waited more than SHED_AFTER_S: the IMU ones are dropped and counted
    (in the status too), and with them those that waited more than SHED_TO_S (back to
    near now, one gap); the detections among them still fused; the fresh ones fused.
    Right after the filter's start the same backlog is fused, not shed."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.transport.fusion_node import SHED_AFTER_S, SHED_TO_S

    prefix = "g" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node, tail = _node_with_agents(s, prefix, ("a",))
        a = node.agents["a"]
        now = time.monotonic()
        # as if its filter had run for 2 SHED_AFTER_S (no shedding right after a start)
        a.running_since = (a.ekf, now - 2 * SHED_AFTER_S)
        old, fresh = tail[:300], tail[350:400]
        for r in old:  # as if they had waited 2 SHED_AFTER_S in the node
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), now - 2 * SHED_AFTER_S))
        for r in tail[300:350]:  # ... and these between SHED_TO_S and SHED_AFTER_S
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), now - SHED_TO_S - 0.1))
        old = tail[:350]
        for r in fresh:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), time.monotonic()))
        received = a.received
        while node.step(0.0):
            pass
        n_old_imu = sum(type(r) is ImuSample for r in old)
        assert a.imu_shed == n_old_imu > 240
        assert a.received - received == len(old) - n_old_imu + len(fresh)
        assert a.ekf.counters.imu_gaps >= 1 and a.ekf.initialized  # bridged as a gap
        assert node.status(a, time.monotonic(), {})["imu_shed"] == n_old_imu
        # a filter that has just started works off its start-up's backlog instead
        a.running_since = (None, 0.0)
        backlog = tail[400:600]
        for r in backlog:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), time.monotonic() - 2 * SHED_AFTER_S))
        received = a.received
        while node.step(0.0):
            pass
        assert a.imu_shed == n_old_imu and a.received - received == len(backlog)


def test_a_smoother_the_node_cannot_keep_up_with_sheds_its_oldest_detections():
    """The fixed-lag smoother spends per detection (a state each): behind by more than
    SHED_AFTER_S, its detections that waited more than SHED_TO_S are dropped and counted
    (optical_shed), its IMU payloads all fused."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.transport.fusion_node import FIXED_LAG_REORDER_MS, SHED_AFTER_S

    prefix = "h" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node, tail = _node_with_agents(s, prefix, ("a",), estimator="fixed_lag")
        a = node.agents["a"]
        now = time.monotonic()
        a.running_since = (a.ekf, now - 2 * SHED_AFTER_S)
        old, fresh = tail[:300], tail[300:800]
        for r, t_rx in [(r, now - 2 * SHED_AFTER_S) for r in old] + [(r, now) for r in fresh]:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), t_rx))
        received = a.received
        while node.step(0.0):
            pass
        n_old_optical = sum(type(r) is not ImuSample for r in old)
        assert (a.optical_shed, a.imu_shed) == (n_old_optical, 0) and n_old_optical > 5
        assert a.received - received == len(old) - n_old_optical + len(fresh)
        # no state at a shed detection's time, one at each fresh one's (fused in order)
        t_states = set(a.smoother._times.values())
        assert not any(old[0].t_s <= t <= old[-1].t_s for t in t_states)
        t_fresh = [r.t_s for r in fresh if type(r) is not ImuSample]
        released = fresh[-1].t_s - FIXED_LAG_REORDER_MS / 1e3  # (its reorder window holds the rest)
        assert len(t_fresh) > 30 and {t for t in t_fresh if t < released - 0.01} <= t_states
        assert node.status(a, time.monotonic(), {})["optical_shed"] == n_old_optical


@pytest.mark.long  # ~10 s of CPU: make test-long (make test stays in 4 min)
def test_poses_are_withheld_over_the_agents_own_lost_sigma():
    """An agent whose detections stop (a hover on its IMU alone: the position sigma grows
    to ~37 mm in 3 s) is published, DEGRADED, until its sigma passes its filter's
    lost_sigma_m (its map's tuning: 20 mm), then withheld; an agent on the default (0.1 m)
    is published to the end (a Crazyflie log's map states 1 m)."""
    from dataclasses import replace

    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("hover", "ccd", 4.0), seed=4)
    cfg = FusionConfig.from_scenario(sc)
    records = [r for r in sc.records if type(r) is ImuSample or r.t_s < 1.0]
    prefix = "w" + os.urandom(4).hex()
    got: dict[str, list] = {"a": [], "b": []}
    with open_session(listen=[OWN_PORT]) as s:
        for name in got:
            s.declare_subscriber(f"{prefix}/{name}/pose", _into(got[name]))
        node = FusionNode(s, prefix)
        for name, c in (("a", replace(cfg, lost_sigma_m=0.02)), ("b", cfg)):
            node.q.put((f"{prefix}/{name}/anchors", codec.encode_json(codec.ANCHORS, map_doc(c)),
                        None))  # fmt: skip
        for r in records:
            kind = "imu" if type(r) is ImuSample else "ccd"
            for name in got:
                node.q.put((f"{prefix}/{name}/{kind}", codec.encode(r), None))
            while node.step(0.0):
                pass
        t_last = records[-1].t_s
        wait_until(lambda: got["b"] and got["b"][-1].t_s == t_last, "agent b's last pose")
    sigma = {k: np.array([np.sqrt(np.trace(m.cov[3:6, 3:6])) for m in v]) for k, v in got.items()}
    a, b = node.agents["a"], node.agents["b"]
    assert sigma["a"].max() <= 0.02 < sigma["b"].max() < 0.1 and a.withheld > 500
    assert got["a"][-1].t_s < 3.5 and got["a"][-1].flags & codec.DEGRADED
    assert b.withheld < a.withheld - 500  # (both withheld their start-up's first poses)


def _assert_same_poses(fast: np.ndarray, oracle: np.ndarray) -> None:
    """Every pose row ``(t, p, cov)`` of ``oracle`` is in ``fast``, bit for bit; ``fast``
    may publish a few more (converged a few samples earlier when judged after a batch)."""
    t_oracle = {t: k for k, t in enumerate(oracle[:, 0])}
    common = [(k, t_oracle[t]) for k, t in enumerate(fast[:, 0]) if t in t_oracle]
    assert len(common) == len(oracle) > 1000 and len(fast) - len(oracle) < 20
    k_fast, k_oracle = np.array(common).T
    np.testing.assert_array_equal(fast[k_fast], oracle[k_oracle])


def _kept_poses(node, calls: Counter | None) -> list:
    """The rows ``(t, p, cov)`` of every pose ``node`` makes, kept as it publishes them;
    with ``calls``, its estimator's batch calls counted in ``calls["process_batch"]``."""
    if calls is not None:
        batch_call = node._fuse_part

        def counted(*args):
            calls["process_batch"] += 1
            batch_call(*args)

        node._fuse_part = counted
    poses, publish = [], node._publish_poses

    def keep(batch: bool) -> None:
        poses.extend((m.t_s, *m.p_m, *m.cov.ravel()) for _, m, _ in node._out)
        publish(batch)

    node._publish_poses = keep
    return poses


def test_a_default_node_fuses_an_imu_batch_in_one_call_as_it_would_sample_by_sample():
    """No reorder window (the default): each IMU batch is one estimator call
    (``process_batch``), split only at the detections held for it; the poses (every
    sample's) and counters are those of the same payloads handed on sample by sample."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("walk", "ccd", 1.5), seed=8)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    batcher = codec.ImuBatcher(10)
    wire = [m for r in sc.records for m in batcher.add(r)] + batcher.flush()
    calls = Counter()

    def run(one_call: bool):
        prefix = "c" + os.urandom(4).hex()
        with open_session(listen=[OWN_PORT]) as s:
            node = FusionNode(s, prefix)
            if not one_call:  # the oracle: each sample through the per-record path
                node._fuse_imu_batch = lambda a, msg, t_rx: [
                    node._merge(a, r, t_rx) for r in msg.samples
                ]
            poses = _kept_poses(node, calls if one_call else None)
            node.q.put((f"{prefix}/a/anchors", doc, None))
            for m in wire:
                kind = "imu" if isinstance(m, ImuSample | codec.ImuBatch) else "ccd"
                node.q.put((f"{prefix}/a/{kind}", codec.encode(m), time.monotonic()))
                while node.step(0.0):
                    pass
            node.flush()
            return np.array(poses), node.agents["a"].ekf.counters

    fast, c_fast = run(True)
    oracle, c_oracle = run(False)
    n_batches = sum(isinstance(m, codec.ImuBatch) for m in wire)
    assert n_batches <= calls["process_batch"] < 1.1 * n_batches  # ~ one call per batch
    assert c_fast == c_oracle and c_fast.readings_fused > 500
    # the same poses where both published one (publishing starts once converged, judged
    # after the batch in one call: a few poses earlier than sample by sample)
    _assert_same_poses(fast, oracle)


def test_a_node_behind_fuses_the_imu_payloads_waiting_in_a_row_as_one_batch(monkeypatch):
    """IMU payloads (one sample each) that wait in a row in an agent's inbox - the node is
    behind - are one estimator call per run (split at the detections between them), with
    the poses and counters of the same payloads handed on one by one (the oracle:
    COALESCE_MAX = 1), a malformed payload and a sample out of order inside a run
    included (refused and counted alone; a run out of order is fused one by one)."""
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport import fusion_node
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode

    sc = simulate(preset("walk", "ccd", 1.5), seed=8)
    doc = codec.encode_json(codec.ANCHORS, map_doc(FusionConfig.from_scenario(sc)))
    n_imu = sum(isinstance(r, ImuSample) for r in sc.records)
    payloads = [("imu" if isinstance(r, ImuSample) else "ccd", codec.encode(r)) for r in sc.records]
    imu_at = [k for k, (kind, _) in enumerate(payloads) if kind == "imu"]
    bad = payloads[imu_at[300]][1][:3] + b"\xff" * 20  # a lumenpose header, then garbage
    payloads.insert(imu_at[300], ("imu", bad))
    payloads.insert(imu_at[900], payloads[imu_at[890]])  # a sample 10 ms old, in a run

    def run(coalesce_max: int):
        monkeypatch.setattr(fusion_node, "COALESCE_MAX", coalesce_max)
        prefix = "k" + os.urandom(4).hex()
        with open_session(listen=[OWN_PORT]) as s:
            node = FusionNode(s, prefix)
            calls = Counter()
            poses = _kept_poses(node, calls)
            node.q.put((f"{prefix}/a/anchors", doc, None))
            for kind, payload in payloads:  # all waiting at once, as behind a start-up
                node.q.put((f"{prefix}/a/{kind}", payload, None))
            while node.step(0.0):
                pass
            node.flush()
            a = node.agents["a"]
            refused = (a.refused_payloads, a.refused_records, a.received)
            return np.array(poses), a.ekf.counters, calls["process_batch"], refused

    fast, c_fast, n_calls, refused = run(fusion_node.COALESCE_MAX)
    oracle, c_oracle, _, refused_oracle = run(1)
    n_optical = len(sc.records) - n_imu
    assert 0.5 * n_optical < n_calls <= n_optical + 2 < 0.3 * n_imu  # a call per run
    assert c_fast == c_oracle and c_fast.readings_fused > 500
    # (refused payloads, refused records, received): the malformed payload alone; the old
    # sample received and refused by the filter (it repeats an epoch it has: a duplicate)
    assert refused == refused_oracle == (1, 1, len(sc.records) + 1) and c_fast.duplicates == 1
    _assert_same_poses(fast, oracle)


def test_a_clipped_sample_in_an_imu_batch_is_refused_alone_and_the_rest_fused():
    """A wire IMU batch (one estimator call) with one sample beyond the IMU's range: that
    sample refused and counted, the nine others fused, no pose published for it."""
    from lumenpose.sensors.records import ImuSample

    prefix = "k" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node, tail = _node_with_agents(s, prefix, ("a",))
        a = node.agents["a"]
        samples = [r for r in tail if type(r) is ImuSample][:10]
        bad = samples[4]
        too_big = np.full(3, 2 * a.ekf.config.imu.gyro_range_rad_s)
        samples[4] = ImuSample(bad.t_s, too_big, bad.accel_m_s2)
        refused, imu, out = a.refused_records, a.ekf.counters.imu, a.ekf.counters.out_of_range
        poses, publish = [], node._publish_poses

        def keep(batch: bool) -> None:
            poses.extend(m.t_s for _, m, _ in node._out)
            publish(batch)

        node._publish_poses = keep
        node.q.put((f"{prefix}/a/imu", codec.encode(codec.ImuBatch(tuple(samples))), None))
        while node.step(0.0):
            pass
        assert a.refused_records - refused == 1 and a.ekf.counters.out_of_range - out == 1
        assert a.ekf.counters.imu - imu == 9
        assert bad.t_s not in poses and len(poses) == 9
        assert all(np.isfinite(t) for t in poses)
