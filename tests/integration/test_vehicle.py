"""Pose out to the vehicle: ``lumenpose mavlink`` and ``lumenpose crazyflie``, each a real
process following a real zenoh pose stream, decoded on loopback by the same libraries the
vehicle side uses (pymavlink; cflib's CRTP packet)."""

import signal
import socket
import struct

import numpy as np
import pytest
from procs import DEADLINE_S, free_port, wait_done, wait_until

from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix, so3_exp
from lumenpose.transport import codec
from lumenpose.transport.ros2 import ros_pose_covariance
from lumenpose.transport.topics import key
from lumenpose.transport.vehicle import F, LatestPose, odometry

R0 = so3_exp(np.array([0.1, -0.2, 0.7]))
COV = np.diag([1e-6, 2e-6, 3e-6, 4e-8, 5e-8, 6e-8])


def _pose(t: float, flags: int = 0) -> codec.PoseMsg:
    p = np.array([1.0 + t, 2.0, 0.5 + 0.1 * t])
    return codec.PoseMsg(t, p, quat_wxyz(R0), np.array([1.0, 0.0, 0.1]), COV, flags)


def test_odometry_is_the_pose_in_mavlinks_z_down_frames():
    pose = _pose(1.25, codec.DEGRADED)
    o = odometry(pose, 3)
    assert o.time_usec == 1_250_000 and o.reset_counter == 3 and o.quality == 10
    assert [o.x, o.y, o.z] == [2.25, -2.0, -0.625]
    R_frd = quat_wxyz_to_matrix(np.array(o.q))
    x_body = np.array([0.3, -0.1, 0.2])  # a body point, both ways round
    assert np.allclose(F @ (R0 @ x_body + pose.p_m), R_frd @ (F @ x_body) + [o.x, o.y, o.z])
    assert np.allclose([o.vx, o.vy, o.vz], F @ R0.T @ pose.v_m_s)
    C = np.zeros((6, 6))
    C[np.triu_indices(6)] = o.pose_covariance
    C = C + np.triu(C, 1).T
    T = np.kron(np.eye(2), F)
    assert np.allclose(C, T @ ros_pose_covariance(R0, COV) @ T.T, rtol=1e-12, atol=0)

    # the position block against the numerical Jacobian of p_frd by the body tangent
    def p_frd(dx):
        return F @ (pose.p_m + R0 @ dx[3:])

    J = numerical_jacobian(p_frd, np.zeros(6))
    assert np.allclose(C[:3, :3], J @ COV @ J.T, rtol=1e-6)


def test_latest_pose_takes_each_pose_once_never_backwards_and_counts_new_tracks():
    lp = LatestPose()
    lp.on_payload(codec.encode(codec.PoseBatch((_pose(0.0, codec.NEW_TRACK), _pose(0.1)))))
    lp.on_payload(codec.encode(_pose(0.05)))  # older: not taken
    lp.on_payload(codec.encode(_pose(0.2, codec.TRUTH)))  # not an estimate
    pose, resets, _ = lp.take()
    assert pose.t_s == 0.1 and resets == 1 and lp.take()[0] is None
    lp.on_payload(codec.encode(_pose(0.3, codec.NEW_TRACK)))
    lp.on_payload(codec.encode(_pose(0.4, codec.NEW_TRACK)))  # the same new track
    assert lp.take()[:2][1] == 2
    lp.on_payload(b"garbage")
    assert lp.received == 4


def _stream(net, s, agent: str, n: int, every_s: float = 0.01) -> list[codec.PoseMsg]:
    pub = s.declare_publisher(key(net.prefix, agent, "pose"))
    poses = [_pose(k * every_s, codec.NEW_TRACK if k < 3 else 0) for k in range(n)]
    import time

    for p in poses:
        pub.put(codec.encode(p))
        time.sleep(every_s)  # a live node's rate: the forwarder takes the newest
    return poses


def test_mavlink_forwards_odometry_that_pymavlink_decodes(net):
    pytest.importorskip("pymavlink")
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    port = free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    fwd = net.spawn("mavlink", *net.flags(listen=True), "--agent", "a1",
                    "--url", f"udpout:127.0.0.1:{port}", "--rate", "50")  # fmt: skip
    net.listening()
    got = []
    try:
        with net.session() as s:
            net.wait_ready(s, {"vehicle": 1})
            sent = {round(p.t_s * 1e6): p for p in _stream(net, s, "a1", 100)}
            wait_until(lambda: _drain(rx, got) and got[-1].time_usec == max(sent),
                       "the last pose forwarded")  # fmt: skip
        fwd.send_signal(signal.SIGTERM)
        assert wait_done(fwd, DEADLINE_S) == 0
    finally:
        rx.close()
    assert 20 <= len(got) <= 100  # at 50 Hz of a 100 Hz stream: the newest each time
    times = [m.time_usec for m in got]
    assert times == sorted(set(times)) and set(times) <= set(sent)
    for m in got:
        want = odometry(sent[m.time_usec], 1)
        assert m.frame_id == 20 and m.child_frame_id == 12 and m.reset_counter == 1
        assert np.allclose([m.x, m.y, m.z], [want.x, want.y, want.z], atol=1e-6)
        assert np.allclose(m.q, want.q, atol=1e-6) and m.quality == 100
        assert np.allclose(m.pose_covariance, want.pose_covariance, rtol=1e-6, atol=0)
        assert np.isnan(m.velocity_covariance[0])


def _drain(rx, got: list) -> bool:
    while (m := rx.recv_match(type="ODOMETRY", blocking=False)) is not None:
        got.append(m)
    return bool(got)


def test_crazyflie_forwards_the_external_pose_cflib_packs(net):
    pytest.importorskip("cflib")
    from cflib.crazyflie.localization import Localization
    from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    port = sock.getsockname()[1]
    fwd = net.spawn("crazyflie", *net.flags(listen=True), "--agent", "cf1",
                    "--uri", f"udp://127.0.0.1:{port}", "--rate", "50")  # fmt: skip
    net.listening()
    packets = []

    def drain() -> bool:
        try:
            while True:
                data = sock.recv(64)
                pk = CRTPPacket(data[0], data[1:])
                if pk.port == CRTPPort.LOCALIZATION and pk.channel == Localization.GENERIC_CH:
                    packets.append(pk)
        except TimeoutError:
            return bool(packets)

    try:
        with net.session() as s:
            net.wait_ready(s, {"vehicle": 1})
            sent = _stream(net, s, "cf1", 100)
            last = sent[-1].p_m.astype(np.float32)
            wait_until(lambda: drain() and np.array_equal(_xyz(packets[-1]), last),
                       "the last pose forwarded")  # fmt: skip
        fwd.send_signal(signal.SIGTERM)
        assert wait_done(fwd, DEADLINE_S) == 0
    finally:
        sock.close()
    assert 20 <= len(packets) <= 100
    positions = {tuple(p.p_m.astype(np.float32)) for p in sent}
    for pk in packets:
        kind, x, y, z, qx, qy, qz, qw = struct.unpack("<Bfffffff", pk.data)
        assert (
            kind == Localization.EXT_POSE
            and (np.float32(x), np.float32(y), np.float32(z)) in positions
        )
        assert np.allclose([qw, qx, qy, qz], quat_wxyz(R0), atol=1e-6)


def _xyz(pk) -> np.ndarray:
    return np.array(struct.unpack("<Bfffffff", pk.data)[1:4], dtype=np.float32)
