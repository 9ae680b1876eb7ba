"""ROS 2 without ROS, live: the bridge process publishes each pose on rmw_zenoh's keys with
its attachment and liveliness tokens, and takes a ROS 2 ``sensor_msgs/msg/Imu`` topic as an
agent's IMU. Checked against rmw_zenoh's documented format with independent decoders:
``rosbags`` for the CDR, ``zenoh.ext`` for the attachment, ``xxhash`` for the GID."""

import time

import numpy as np
import xxhash
from nodes import record_feed, run_node
from procs import wait_until
from rosbags.typesys import Stores, get_typestore
from zenoh.ext import Int64, z_deserialize

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.records import ImuSample
from lumenpose.transport import codec
from lumenpose.transport.ros2 import attachment

TS = get_typestore(Stores.ROS2_HUMBLE)
POSE_T = "geometry_msgs/msg/PoseWithCovarianceStamped"
DDS_POSE = "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"


def _gid(token: str) -> bytes:
    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


def test_the_bridge_speaks_rmw_zenoh_both_ways(net):
    bridge = net.spawn("ros2-bridge", "--imu-topic", "/imu", "--imu-agent", "a1",
                       *net.flags(listen=True), "--max-s", "120")  # fmt: skip
    net.listening()
    got: dict[str, list] = {"ros": [], "imu": []}
    with net.session() as s:
        net.wait_ready(s, {"ros2-bridge": 1})
        s.declare_subscriber("0/lumenpose/a1/pose/**", lambda m: got["ros"].append(m))
        s.declare_subscriber(f"{net.prefix}/a1/imu", lambda m: got["imu"].append(m))
        pose = codec.PoseMsg(
            12.25, np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0]), np.zeros(3),
            np.diag([1e-6, 1e-6, 1e-6, 4e-8, 4e-8, 4e-8]),
        )  # fmt: skip
        pub = s.declare_publisher(f"{net.prefix}/a1/pose")

        def ros_pose():
            pub.put(codec.encode(pose))  # until the bridge's subscriber is matched
            return got["ros"]

        wait_until(ros_pose, "a ROS 2 pose from the bridge", poll_s=0.2)

        # the data key: <domain>/<topic>/<DDS type>/<RIHS01 hash>
        sample = got["ros"][0]
        rihs = TS.hash_rihs01(POSE_T)
        assert str(sample.key_expr) == f"0/lumenpose/a1/pose/{DDS_POSE}/{rihs}"
        msg = TS.deserialize_cdr(sample.payload.to_bytes(), POSE_T)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 250_000_000)
        assert msg.header.frame_id == "map" and msg.pose.pose.position.z == 3.0

        # the liveliness tokens: the node, and its publisher on that topic
        tokens = [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**") if r.ok]
        (nn,) = [t for t in tokens if t.split("/")[5] == "NN"]
        _, dom, zid, nid, eid, _, enclave, ns, name = nn.split("/")
        assert (dom, nid, eid, enclave, ns, name) == ("0", nid, nid, "%", "%", "lumenpose_bridge")
        (mp,) = [t for t in tokens if "%lumenpose%a1%pose" in t]
        parts = mp.split("/")
        assert parts[1:4] == ["0", zid, nid] and parts[5] == "MP"
        assert parts[9:] == ["%lumenpose%a1%pose", DDS_POSE, rihs, "::,:,:,:,,"]

        # the attachment: int64 sequence number, int64 source timestamp, uint8[16] GID
        seq, t_ns, gid = z_deserialize(tuple[Int64, Int64, bytes], sample.attachment)
        assert seq >= 1 and abs(t_ns - time.time_ns()) < 60e9 and gid == _gid(mp)
        seqs = [z_deserialize(tuple[Int64, Int64, bytes], m.attachment)[0] for m in got["ros"]]
        assert seqs == list(range(seq, seq + len(seqs)))

        # ROS 2 -> lumenpose: a sensor_msgs/msg/Imu as a ROS 2 publisher puts it
        Imu = TS.types["sensor_msgs/msg/Imu"]
        H, T, V3, Q = (TS.types[t] for t in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                                            "geometry_msgs/msg/Vector3",
                                            "geometry_msgs/msg/Quaternion"))  # fmt: skip
        imu = Imu(H(T(3, 500_000_000), "imu"), Q(0.0, 0.0, 0.0, 1.0), np.zeros(9),
                  V3(0.1, 0.2, 0.3), np.zeros(9), V3(0.0, 0.0, 9.81), np.zeros(9))  # fmt: skip
        imu_t = "sensor_msgs/msg/Imu"
        ros_pub = s.declare_publisher(f"0/imu/sensor_msgs::msg::dds_::Imu_/{TS.hash_rihs01(imu_t)}")
        cdr = bytes(TS.serialize_cdr(imu, imu_t))

        def lumenpose_imu():
            ros_pub.put(cdr, attachment=attachment(1, time.time_ns(), bytes(16)))
            ros_pub.put(b"not CDR")  # refused, counted; the bridge goes on
            return got["imu"]

        wait_until(lumenpose_imu, "the ROS 2 Imu as the agent's IMU record", poll_s=0.2)
        r = codec.decode(got["imu"][0].payload.to_bytes())
        assert isinstance(r, ImuSample) and r.t_s == 3.5
        assert np.array_equal(r.gyro_rad_s, [0.1, 0.2, 0.3])
        assert np.array_equal(r.accel_m_s2, [0.0, 0.0, 9.81])
    assert bridge.poll() is None  # alive after the garbage


def test_fuse_ros2_publishes_every_pose_for_ros2():
    """``lumenpose fuse --ros2``: the node's poses as Odometry too, in the node's session."""
    import os

    from lumenpose.sensors.scenario import preset, simulate
    from lumenpose.transport.anchors import map_doc
    from lumenpose.transport.fusion_node import FusionNode
    from lumenpose.transport.ros2 import Ros2Output, RosNode
    from lumenpose.transport.session import OWN_PORT, open_session

    sc = simulate(preset("hover", "ccd", 1.5), seed=5)
    doc = map_doc(FusionConfig.from_scenario(sc))
    prefix = "r" + os.urandom(4).hex()
    odom: list = []
    with open_session(listen=[OWN_PORT]) as s:
        s.declare_subscriber("0/lumenpose/a/odom/**", lambda m: odom.append(m.payload.to_bytes()))
        node = FusionNode(s, prefix, reorder_s=0.0, ros2=Ros2Output(RosNode(s, domain_id=0)))
        feed = [("anchors", codec.encode_json(codec.ANCHORS, doc)), *record_feed(sc)]
        poses = run_node(node, prefix, feed)
        wait_until(lambda: len(odom) == len(poses) > 100, "an Odometry per pose")
    last = TS.deserialize_cdr(odom[-1], "nav_msgs/msg/Odometry")
    assert last.child_frame_id == "a/base_link"
    assert np.allclose(
        [last.pose.pose.position.x, last.pose.pose.position.y], poses[-1].p_m[:2], atol=0
    )
