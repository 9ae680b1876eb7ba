"""Wire format: round trips and precise refusals (no zenoh needed)."""

import json
import struct

import numpy as np
import pytest
from agents import ccd_agent

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.agent import SensorSetup
from lumenpose.sensors.imu import INSTANTANEOUS, INTERVAL_AVERAGE, ImuSpec
from lumenpose.sensors.records import CcdDetection, ImuSample, LighthouseSweep, PsdObservation
from lumenpose.transport import codec
from lumenpose.transport.anchors import config_from_doc, map_doc


def _round(msg):
    return codec.decode(codec.encode(msg))


def test_every_record_round_trips_exactly():
    imu = ImuSample(1.25, np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.1, 9.81]))
    back = _round(imu)
    assert back.t_s == imu.t_s and np.array_equal(back.gyro_rad_s, imu.gyro_rad_s)
    assert np.array_equal(back.accel_m_s2, imu.accel_m_s2)
    assert len(codec.encode(imu)) == 4 + 56
    assert back.gyro_rad_s.dtype == np.float64 and back.gyro_rad_s.shape == (3,)
    ccd = CcdDetection(2.5, 17, np.array([0.071, np.nan, -0.08, np.nan]), 1e-6)
    back = _round(ccd)
    assert back.anchor_id == 17 and back.sigma_m == 1e-6
    assert np.array_equal(np.isnan(back.readings_m), np.isnan(ccd.readings_m))
    assert np.allclose(back.readings_m[[0, 2]], ccd.readings_m[[0, 2]], rtol=0, atol=0)
    psd = PsdObservation(
        3.0,
        np.array([1, 4]),
        np.array([[1e-3, -2e-3], [5e-4, 0.0]]),
        np.array([np.diag([4e-11, 5e-11]), [[4e-11, 1e-12], [1e-12, 6e-11]]]),
    )
    back = _round(psd)
    assert back.emitter_ids.tolist() == [1, 4]
    assert np.array_equal(back.impacts_m, psd.impacts_m)
    assert np.array_equal(back.covariances_m2, psd.covariances_m2)
    cov = np.diag(np.arange(1, 7) * 1e-6)
    cov[0, 3] = cov[3, 0] = 1e-7
    pose = codec.PoseMsg(4.0, np.array([1.0, 2, 3]), np.array([1.0, 0, 0, 0]), np.zeros(3), cov)
    back = _round(pose)
    assert np.array_equal(back.cov, cov) and len(codec.encode(pose)) == 4 + 257
    line = codec.RawCcdLine(5.0, 7, 2, np.arange(3648, dtype=np.uint16))
    assert np.array_equal(_round(line).pixels, line.pixels)
    blk = codec.RawPsdBlock(6.0, 50_000.0, np.ones((500, 4), np.float32))
    assert _round(blk).samples_v.shape == (500, 4)
    doc = {"agent": "a", "n": 3}
    assert codec.decode(codec.encode_json(codec.STATUS, doc)) == doc
    sweep = LighthouseSweep(7.0, 1, [0, 3], [1, 0], [0.125, -0.5], 2e-4)
    back = _round(sweep)
    assert (back.t_s, back.base_station, back.sigma_rad) == (7.0, 1, 2e-4)
    assert back.sensors.tolist() == [0, 3] and back.sweeps.tolist() == [1, 0]
    assert np.array_equal(back.angles_rad, sweep.angles_rad) and len(codec.encode(sweep)) == 4 + 38


GOOD = codec.encode(ImuSample(1.0, np.zeros(3), np.array([0, 0, 9.81])))
SWEEP = codec.encode(LighthouseSweep(1.0, 0, [0, 1], [0, 1], [0.1, -0.2]))


def _sweep(k: int, items: bytes, sigma: float = 5e-4) -> bytes:
    return SWEEP[:4] + struct.pack("<dBdB", 1.0, 0, sigma, k) + items


@pytest.mark.parametrize(
    ("payload", "msg"),
    [
        (b"", "shorter than the 4-byte header"),
        (b"XX" + GOOD[2:], "bad magic"),
        (GOOD[:2] + bytes([3]) + GOOD[3:], r"unsupported version 3 \(this reads 1, 2\)"),
        (GOOD[:3] + bytes([99]) + GOOD[4:], "unknown message type 99"),
        (GOOD[:-1], "imu: body is 55 bytes, expected 56"),
        (GOOD + b"\0", "imu: body is 57 bytes"),
        (GOOD[:4] + struct.pack("<d3d3d", 1.0, np.nan, 0, 0, 0, 0, 9.81), "imu: non-finite"),
        (GOOD[:4] + struct.pack("<d3d3d", np.nan, 0, 0, 0, 0, 0, 9.81), "imu: non-finite"),
        (GOOD[:4] + struct.pack("<d3d3d", 1.0, 0, 0, 0, 0, 0, np.inf), "imu: non-finite"),
        (codec.encode(CcdDetection(1.0, 3, np.array([0.07, np.nan])))[:-4], "ccd: body is"),
        (
            GOOD[:2]
            + bytes([1, codec.CCD])
            + struct.pack("<dIdB", 1.0, 3, 1e-6, 2)
            + np.array([np.nan, np.nan]).tobytes(),
            "every reading is NaN",
        ),
        (
            GOOD[:2]
            + bytes([1, codec.CCD])
            + struct.pack("<dIdB", 1.0, 3, -1.0, 1)
            + np.array([0.07]).tobytes(),
            "sigma_m must be positive",
        ),
        (
            GOOD[:2]
            + bytes([1, codec.PSD])
            + struct.pack("<dB", 1.0, 1)
            + struct.pack("<Iddddd", 1, 0, 0, 1e-12, 2e-12, 1e-12),
            "not positive definite",
        ),
        (SWEEP[:-1], "sweep: body is 37 bytes, expected 38"),
        (SWEEP[:10], "sweep: truncated header"),
        (_sweep(0, b""), "sweep: no readings"),
        (_sweep(1, struct.pack("<BBd", 0, 0, np.nan)), "sweep: sweep angles .* finite"),
        (_sweep(1, struct.pack("<BBd", 0, 2, 0.1)), "sweep: sweep numbers must be 0 or 1"),
        (_sweep(1, struct.pack("<BBd", 0, 0, 0.1), sigma=0.0), "sweep: sigma_rad must be"),
        (codec.encode_json(codec.STATUS, {})[:4] + b"{not json", "invalid JSON"),
        (codec.encode_json(codec.STATUS, {})[:4] + b"[1, 2]", "expected a JSON object"),
    ],
)
def test_malformed_payloads_are_refused_precisely(payload, msg):
    with pytest.raises(codec.DecodeError, match=msg):
        codec.decode(payload)


def test_fuzzed_payloads_never_crash_the_decoder():
    rng = np.random.default_rng(0)
    samples = [
        GOOD,
        codec.encode(CcdDetection(1.0, 3, np.array([0.07, np.nan, 0.08, 0.07]))),
        codec.encode(PsdObservation(1.0, [1], [[0, 0]], [np.eye(2) * 1e-12])),
        SWEEP,
    ]
    n_ok = 0
    for _ in range(3000):
        b = bytearray(samples[rng.integers(len(samples))])
        for _ in range(rng.integers(1, 4)):
            op = rng.integers(3)
            if op == 0 and b:
                b[rng.integers(len(b))] = rng.integers(256)
            elif op == 1 and b:
                del b[rng.integers(len(b)) :]
            else:
                b += bytes(rng.integers(0, 256, rng.integers(1, 9), dtype=np.uint8))
        try:
            codec.decode(bytes(b))
            n_ok += 1
        except codec.DecodeError:
            pass
    assert n_ok < 3000  # most mutations are refused, none raised anything else


def test_batches_round_trip_and_refuse_what_a_batch_cannot_be():
    s = [
        ImuSample(0.001 * k, np.array([0.1, 0.2, k]), np.array([0, 0, 9.81])) for k in range(1, 11)
    ]
    b = codec.decode(codec.encode(codec.ImuBatch(tuple(s))))
    assert isinstance(b, codec.ImuBatch) and len(b.samples) == 10
    assert all(
        x.t_s == y.t_s and np.array_equal(x.gyro_rad_s, y.gyro_rad_s)
        for x, y in zip(b.samples, s, strict=True)
    )
    pose = codec.PoseMsg(1.0, np.ones(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.eye(6) * 1e-6)
    pb = codec.decode(codec.encode(codec.PoseBatch((pose, pose))))
    assert len(pb.poses) == 2 and np.array_equal(pb.poses[1].cov, pose.cov)
    assert len(codec.encode(codec.ImuBatch(tuple(s)))) == 4 + 2 + 56 * 10
    good = codec.encode(codec.ImuBatch(tuple(s[:3])))
    with pytest.raises(codec.DecodeError, match="not increasing"):
        codec.decode(codec.encode(codec.ImuBatch((s[1], s[0]))))
    with pytest.raises(codec.DecodeError, match="empty batch"):
        codec.decode(good[:4] + b"\x00\x00")
    with pytest.raises(codec.DecodeError, match="expected"):
        codec.decode(good[:-8])
    nan = bytearray(good)
    nan[4 + 2 + 8 : 4 + 2 + 16] = np.array([np.nan]).tobytes()
    with pytest.raises(codec.DecodeError, match="non-finite"):
        codec.decode(bytes(nan))


def test_imu_batcher_keeps_wire_order_and_batch_sizes():
    imu = [ImuSample(0.001 * k, np.zeros(3), np.array([0, 0, 9.81])) for k in range(1, 24)]
    ccd = CcdDetection(0.0125, 3, np.array([0.07, np.nan, -0.08, 0.07]), 1e-6)
    recs = sorted(imu + [ccd], key=lambda r: r.t_s)
    b = codec.ImuBatcher(10)
    out = [m for r in recs for m in b.add(r)] + b.flush()
    sizes = [len(m.samples) if isinstance(m, codec.ImuBatch) else "ccd" for m in out]
    assert sizes == [10, 2, "ccd", 10, 1]  # the partial batch goes before the detection
    flat = [s for m in out for s in (m.samples if isinstance(m, codec.ImuBatch) else (m,))]
    assert [r.t_s for r in flat] == [r.t_s for r in recs]  # nothing overtaken, nothing lost
    assert [m for r in recs for m in codec.ImuBatcher(1).add(r)] == recs


def test_node_pose_message_is_gtsams_state_in_every_quaternion_branch():
    """The node's POSE of a ``NavState`` (:func:`fusion_node.pose_msg`) against gtsam's getters
    and ``Rot3.toQuaternion()`` (up to the sign: the wire's quaternion has ``w >= 0``), for
    rotations in every branch of the matrix-to-quaternion conversion, through the codec."""
    import gtsam

    from lumenpose.fusion.ekf import StateNow
    from lumenpose.transport.fusion_node import pose_msg

    rng = np.random.default_rng(3)
    rots = [gtsam.Rot3(), gtsam.Rot3.Rx(np.pi), gtsam.Rot3.Ry(np.pi - 1e-9)]
    rots += [gtsam.Rot3.Rz(np.pi - 1e-3), gtsam.Rot3.Expmap([2.0, -2.0, 1.0])]
    rots += [gtsam.Rot3.Expmap(rng.normal(size=3) * rng.uniform(0, 3)) for _ in range(300)]
    branches = set()
    P = np.diag(np.arange(1.0, 16.0)) * 1e-6
    for R in rots:
        nav = gtsam.NavState(R, rng.normal(size=3), rng.normal(size=3))
        state = StateNow(2.5, R.matrix(), nav.position(), nav.velocity(), P[:9, :9])
        back = _round(pose_msg(state, flags=1))
        q = R.toQuaternion()
        want = np.array([q.w(), q.x(), q.y(), q.z()]) * (1.0 if q.w() >= 0 else -1.0)
        assert back.t_s == 2.5 and back.flags == 1 and np.array_equal(back.cov, P[:6, :6])
        assert np.array_equal(back.p_m, nav.position())
        assert np.array_equal(back.v_m_s, nav.velocity())
        np.testing.assert_allclose(back.q_wxyz, want, rtol=0, atol=1e-15)
        M = R.matrix()
        branches.add(int(np.argmax([np.trace(M), *np.diag(M)])))
    assert branches == {0, 1, 2, 3}


def test_the_anchor_map_carries_the_imu_semantics_and_refuses_an_unknown_one():
    """The map says what its IMU samples mean; a map without the field means instantaneous
    samples (real IMUs); an unknown value is a DecodeError naming the field, which a node
    refuses and counts like any malformed map."""
    doc = map_doc(ccd_agent(INTERVAL_AVERAGE))
    assert config_from_doc(doc).imu_semantics == INTERVAL_AVERAGE
    del doc["imu_semantics"]
    assert config_from_doc(doc).imu_semantics == INSTANTANEOUS
    for bad in ("midpoint", 3, None):
        doc["imu_semantics"] = bad
        with pytest.raises(codec.DecodeError, match="imu_semantics"):
            config_from_doc(doc)


def test_a_lighthouse_map_round_trips_and_a_malformed_one_is_refused_naming_what():
    """A Lighthouse agent's map carries its stations and photodiodes into the fusion
    configuration; a missing object, a station id beyond 0..15 or repeated, a rotation
    that is not one, no photodiodes: a DecodeError saying which."""
    from lumenpose.sensors.frames import so3_exp
    from lumenpose.sensors.lighthouse import BaseStation, LighthouseSystem

    a = BaseStation(np.array([-2.0, -2, 2.6]), so3_exp([0, 0.5, 0.8]))
    b = BaseStation(np.array([2.0, 2, 2.6]), so3_exp([0, 0.5, -2.3]))
    system = LighthouseSystem({0: a, 3: b})
    deck = SensorSetup("lighthouse", system)
    doc = map_doc(FusionConfig(system.layout(), ImuSpec.bmi088(), (deck,)))
    got = config_from_doc(doc).lighthouse
    assert sorted(got.stations) == [0, 3]
    assert np.allclose(got.stations[3].R, system.stations[3].R, atol=1e-15)
    assert np.array_equal(got.stations[0].origin_m, system.stations[0].origin_m)
    assert np.array_equal(got.sensors_m, system.sensors_m)

    def bad(edit, match):
        d = json.loads(json.dumps(doc))
        edit(d)
        with pytest.raises(codec.DecodeError, match=match):
            config_from_doc(d)

    spec = lambda d: d["sensors"][0]["spec"]  # noqa: E731
    bad(lambda d: d["sensors"][0].pop("spec"), r"sensors\[0\]\.spec: a lighthouse sensor needs")
    bad(lambda d: spec(d)["stations"][1].update(id=16), "station id 16")
    bad(lambda d: spec(d)["stations"][1].update(id=0), "station id 0 is not a new")
    bad(lambda d: spec(d)["stations"][0]["rotation"][0].__setitem__(0, 0.5),
        "station 0: rotation is not a rotation")  # fmt: skip
    bad(lambda d: spec(d).update(photodiodes_m=[]), "1..32 photodiodes")
    bad(lambda d: spec(d)["stations"][0].update(origin_m=[0, 0, 1e3]), "within 100")
