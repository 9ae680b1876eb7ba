"""Hostile but well-formed payloads against the fusion node (a real zenoh session): each
is refused and counted, no pose is non-finite, the node and the agent go on."""

import os
import time

import numpy as np
import pytest
from nodes import record_feed, run_node

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc, map_hash
from lumenpose.transport.fusion_node import FusionNode
from lumenpose.transport.ratelog import TokenBucket
from lumenpose.transport.session import OWN_PORT, open_session


def _hostile(sc, t: float) -> list[tuple[str, bytes]]:
    """(kind, payload) for agent ``a`` at record time ``t``, plus two bad maps for ``b``."""
    imu = next(r for r in sc.records if type(r) is ImuSample and r.t_s > t)
    det = next(r for r in sc.records if type(r) is CcdDetection and r.t_s > t)
    pose = codec.PoseMsg(t, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.eye(6))
    status = codec.encode_json(codec.STATUS, {"agent": "a"})
    doc = map_doc(FusionConfig.from_scenario(sc))
    return [
        ("a/imu", status),  # wrong type on each record key
        ("a/ccd", codec.encode_json(codec.ANCHORS, doc)),
        ("a/psd", codec.encode(codec.PoseBatch((pose, pose)))),
        ("a/imu", codec.encode(pose)),
        ("a/anchors", status),
        # plausible types, implausible values
        ("a/ccd", codec.encode(CcdDetection(1e300, det.anchor_id, det.readings_m, det.sigma_m))),
        ("a/imu", codec.encode(ImuSample(1e9, imu.gyro_rad_s, imu.accel_m_s2))),
        ("a/imu", codec.encode(ImuSample(imu.t_s + 1e-4, np.full(3, 1e300), imu.accel_m_s2))),
        ("a/imu", codec.encode(ImuSample(imu.t_s + 2e-4, np.full(3, 1e6), imu.accel_m_s2))),
        # maps no estimator can take, for a new agent
        (
            "b/anchors",
            codec.encode_json(
                codec.ANCHORS,
                {**doc, "imu": {**doc["imu"], "name": 3, "gyro_noise_rad_s_rthz": "x"}},
            ),
        ),
        (
            "b/anchors",
            codec.encode_json(
                codec.ANCHORS, {**doc, "anchors": [{"id": 1e30, "x": 0, "y": 0, "z": 1}]}
            ),
        ),
    ]


def test_hostile_payloads_are_refused_counted_and_the_agent_goes_on():
    sc = simulate(preset("flight", "ccd", 4.0), seed=2)
    doc = map_doc(FusionConfig.from_scenario(sc))
    prefix = "h" + os.urandom(4).hex()
    hostile = _hostile(sc, 2.0)
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix, reorder_s=0.01)
        poses = []
        publish = node._publish_poses

        def keep(batch: bool) -> None:
            poses.extend((m.t_s, m.p_m, m.cov) for _, m, _ in node._out)
            publish(batch)

        node._publish_poses = keep
        node.q.put((f"{prefix}/a/anchors", codec.encode_json(codec.ANCHORS, doc), None))
        injected = False
        for r in sc.records:
            if not injected and r.t_s > 2.0:
                for k, payload in hostile:
                    node.q.put((f"{prefix}/{k}", payload, None))
                injected = True
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
        while node.step(0.0):
            pass
        node.flush()
    a, b = node.agents["a"], node.agents["b"]
    assert a.refused_payloads == 5  # the five of the wrong type
    assert a.refused_records >= 3  # two far ahead, the 1e300 rad/s sample out of range
    assert a.ekf.counters.out_of_range == 2  # 1e300 and 1e6 rad/s
    assert a.estimator_failures == 0 and a.ekf.counters.resets == 0
    assert b.refused_payloads == 2 and b.ekf is None
    t = np.array([p[0] for p in poses])
    assert np.all(np.isfinite([p[1] for p in poses])) and np.all(np.diff(t) > 0)
    after = [np.linalg.norm(p - sc.truth_at(tp)[1]) for tp, p, _ in poses if tp > 2.5]
    assert len(after) > 1000 and np.sqrt(np.mean(np.square(after))) < 1e-3
    status = node.status(a, 0.0, node._latency_ms())
    assert status["refused_payloads"] == 5 and status["imu_out_of_range"] == 2


def test_anchor_maps_are_pinned_and_agents_bounded():
    """With ``anchors`` (``--anchors FILE``) a different map, even the first one received, is
    refused and counted; without, the first valid map is pinned. Agents beyond
    ``max_agents`` are refused and counted; idle ones are forgotten."""
    sc = simulate(preset("hover", "ccd", 3.0), seed=3)
    doc = map_doc(FusionConfig.from_scenario(sc))
    shifted = {**doc, "anchors": [{**e, "x": e["x"] + 0.5} for e in doc["anchors"]]}
    prefix = "m" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix, reorder_s=0.01, anchors=doc, max_agents=3)
        node.q.put((f"{prefix}/a/anchors", codec.encode_json(codec.ANCHORS, shifted), None))
        for r in sc.records:
            kind = "imu" if type(r) is ImuSample else "ccd"
            node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
        for name in "bcdef":  # b, c: the 2nd and 3rd agents; d, e, f: refused
            node.q.put((f"{prefix}/{name}/imu", codec.encode(sc.records[0]), None))
        while node.step(0.0):
            pass
        node.flush()
        a = node.agents["a"]
        assert a.map_conflicts == 1 and a.map_hash == map_hash(doc)
        err = np.linalg.norm(a.ekf.predict_now().position() - sc.truth_at(a.ekf.t_now_s)[1])
        assert a.ekf.initialized and err < 2e-3  # on the file's map, not the shifted one
        assert sorted(node.agents) == ["a", "b", "c"] and node.counts["agents_refused"] == 3
        st = node.node_status()
        assert st["agents"] == 3 and st["agents_refused"] == 3 and st["queued"] == 0
        assert node.status(a, 0.0, node._latency_ms())["map_conflicts"] == 1

        pinned = FusionNode(s, prefix + "p", reorder_s=0.01)  # no file: the first map is pinned
        for d in (doc, shifted, doc):
            pinned.q.put((f"{prefix}p/a/anchors", codec.encode_json(codec.ANCHORS, d), None))
        while pinned.step(0.0):
            pass
        pa = pinned.agents["a"]
        assert pa.map_hash == map_hash(doc) and pa.map_conflicts == 1 and pa.ekf is not None

        node.expire_idle(time.monotonic() + node.idle_s + 1.0)
        assert node.agents == {} and node.counts["agents_expired"] == 3


@pytest.mark.long  # ~10 s of CPU: make test-long (make test stays in 4 min)
def test_a_rebooted_publisher_gives_converged_poses_within_a_second(monkeypatch):
    """A device reboots: its clock starts again at 0. With a new session in its map the node
    restarts the agent at once; without one, the clock takes the new time base after
    ``rebase_after`` records (and REBASE_S of wall time: 0 here, where records come as fast
    as the loop takes them). Either way the first pose after it is within 10 mm, within
    1 s of record time; one stray record from another time base restarts nothing."""
    import lumenpose.transport.fusion_node as fusion_node

    monkeypatch.setattr(fusion_node, "REBASE_S", 0.0)
    before, after = (simulate(preset("walk", "ccd", 4.0), seed) for seed in (4, 5))
    doc = map_doc(FusionConfig.from_scenario(before))
    prefix = "r" + os.urandom(4).hex()
    stray = codec.encode(ImuSample(0.5, np.zeros(3), np.array([0.0, 0.0, 9.81])))
    with open_session(listen=[OWN_PORT]) as s:
        for session in (True, False):
            node = FusionNode(s, f"{prefix}{session:d}", reorder_s=0.01)

            def anchors(sid, session=session):
                d = {**doc, "session": sid} if session else doc
                return ("anchors", codec.encode_json(codec.ANCHORS, d))

            feed = [anchors("s1"), *record_feed(before)]
            feed.insert(len(feed) // 2, ("imu", stray))
            feed += [anchors("s2"), *record_feed(after)]
            poses = run_node(node, f"{prefix}{session:d}", feed)
            a = node.agents["a"]
            assert dict(a.time_bases) == ({"session": 1} if session else {"clock": 1})
            assert a.estimator_failures == 0 and a.refused_records >= 1  # the stray
            t = np.array([p.t_s for p in poses])
            first = int(np.argmax(np.diff(t) < 0)) + 1  # the new time base's first pose
            assert first > 1000 and np.all(np.diff(t[first:]) > 0)
            p0 = poses[first]
            assert p0.t_s < 1.0, p0.t_s
            assert np.linalg.norm(p0.p_m - after.truth_at(p0.t_s)[1]) < 0.01
            err = [np.linalg.norm(p.p_m - after.truth_at(p.t_s)[1]) for p in poses[first:]]
            assert max(err) < 0.01 and len(err) > 2500


def test_late_records_beyond_the_replay_budget_are_skipped_and_counted():
    """Late records are fused by replays only while the agent's budget of re-fused records
    lasts: the rest are skipped and counted."""
    sc = simulate(preset("hover", "ccd", 3.0), seed=4)
    doc = map_doc(FusionConfig.from_scenario(sc))
    held = [r for r in sc.records if type(r) is CcdDetection and 2.55 <= r.t_s < 2.8]
    skip = {id(r) for r in held}
    prefix = "r" + os.urandom(4).hex()
    budget = 2000  # re-fused records, no refill: a few replays from ~0.4 s back
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix, reorder_s=0.0)
        node.q.put((f"{prefix}/a/anchors", codec.encode_json(codec.ANCHORS, doc), None))
        for r in sc.records:
            if id(r) not in skip:
                kind = "imu" if type(r) is ImuSample else "ccd"
                node.q.put((f"{prefix}/a/{kind}", codec.encode(r), None))
        while node.step(0.0):
            pass
        a = node.agents["a"]
        asked = []

        class Watched(TokenBucket):
            def take(self, n: float = 1.0) -> bool:
                asked.append((n, super().take(n)))
                return asked[-1][1]

        a.replay_budget = Watched(1.0, burst=budget, clock=lambda: 0.0)  # no refill
        replays = a.ekf.counters.replays
        for r in held:
            node.q.put((f"{prefix}/a/ccd", codec.encode(r), None))
        while node.step(0.0):
            pass
    assert len(asked) == len(held) > 45
    left = budget
    for n, ok in asked:  # granted while the budget lasts, refused once it does not
        assert ok == (n <= left) and n > 100
        left -= n if ok else 0
    done = sum(ok for _, ok in asked)
    assert 1 < done < len(held) and a.ekf.counters.replays - replays == done
    assert a.ekf.counters.replays_skipped == len(held) - done
    assert node.status(a, 0.0, node._latency_ms())["replays_skipped"] == len(held) - done


@pytest.mark.long  # ~5 s of CPU: make test-long (make test stays in 4 min)
def test_a_confident_start_on_a_wrong_pose_publishes_nothing_until_it_is_right():
    """A start 0.3 m off under a 1 mm sigma (as a start-up on the wrong hypothesis can be):
    its readings are rejected, so none of its poses is published; the filter restarts on its
    own and the poses that follow are right."""
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.fusion.startup import initial_state_from_truth

    sc = simulate(preset("hover", "ccd", 6.0), seed=7)
    doc = map_doc(FusionConfig.from_scenario(sc))
    prefix = "w" + os.urandom(4).hex()
    with open_session(listen=[OWN_PORT]) as s:
        node = FusionNode(s, prefix, reorder_s=0.0)
        run_node(node, prefix, [("anchors", codec.encode_json(codec.ANCHORS, doc))])
        a = node.agents["a"]
        R, p = sc.truth_at(0.0)[:2]
        wrong = initial_state_from_truth(0.0, R, p + [0.3, 0.0, 0.0], np.zeros(3), [1e-3] * 15)
        a.ekf = EkfEstimator(a.ekf.config, initial=wrong)  # started, and sure of itself
        poses = run_node(node, prefix, record_feed(sc))
    # it found out: no noise level explains its innovations (the readings' scale at its
    # bound), or the process noise that tried to grew its prior past lost_sigma_m
    causes = a.ekf.counters.restart_causes
    assert a.ekf.counters.resets == 1 and causes["unexplained"] + causes["lost"] == 1
    err = [np.linalg.norm(m.p_m - sc.truth_at(m.t_s)[1]) for m in poses]
    assert len(poses) > 1000 and max(err) < 0.01  # none of the wrong start's
    assert poses[0].t_s > 2.0  # the hold-off: the wrong filter ran that long, unpublished
