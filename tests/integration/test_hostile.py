"""Hostile but well-formed payloads against the fusion node (a real zenoh session): each
is refused and counted, no pose is non-finite, the node and the agent go on."""

import os

import numpy as np
import zenoh

from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.fusion_node import FusionNode
from lumenpose.transport.session import make_config


def _hostile(sc, t: float) -> list[tuple[str, bytes]]:
    """(kind, payload) for agent ``a`` at record time ``t``, plus two bad maps for ``b``."""
    imu = next(r for r in sc.records if type(r) is ImuSample and r.t_s > t)
    det = next(r for r in sc.records if type(r) is CcdDetection and r.t_s > t)
    pose = codec.PoseMsg(t, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.eye(6))
    status = codec.encode_json(codec.STATUS, {"agent": "a"})
    doc = map_doc(sc.layout, "ccd", sc.config.imu, sc.config.imu_semantics)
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
    doc = map_doc(sc.layout, "ccd", sc.config.imu, sc.config.imu_semantics)
    prefix = "h" + os.urandom(4).hex()
    hostile = _hostile(sc, 2.0)
    with zenoh.open(make_config("peer", multicast=False)) as s:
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
