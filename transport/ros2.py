"""ROS 2 without ROS: lumenpose poses as ROS 2 messages (CDR through ``rosbags``, the
``[ros2]`` extra, Apache-2.0) - in a bag (``lumenpose export LOG --ros2 DIR``, which
``ros2 bag``, ``rosbags`` and ``evo_ape bag2`` read) and live on zenoh the way rmw_zenoh
puts them (``lumenpose fuse --ros2``, ``lumenpose ros2-bridge``), where ROS 2 nodes on
``rmw_zenoh_cpp`` see them; the bridge also takes ``sensor_msgs/msg/Imu`` from ROS 2.

rmw_zenoh's wire (its ``docs/design.md`` and ``liveliness_utils.cpp``, ``attachment_helpers.cpp``):

- data key ``<domain>/<topic without its leading slash>/<DDS type>/<type hash>``, e.g.
  ``0/lumenpose/a1/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_...``
  (the type hash: REP 2011's RIHS01, from ``rosbags``); the payload: the CDR message with
  its 4-byte encapsulation header;
- attachment: zenoh-ext serialised ``int64 sequence_number``, ``int64 source_timestamp``
  (ns), ``uint8[16] source_gid`` (a sequence: its length, 16, then the bytes);
- liveliness tokens, so that ``ros2 node list`` / ``topic list`` see the entities:
  ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node name>`` and,
  per publisher or subscription, ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP|MS/
  <enclave>/<namespace>/<node name>/<topic>/<DDS type>/<type hash>/<qos>`` with every ``/``
  inside a name written ``%`` and the QoS as rmw_zenoh writes its defaults
  (reliable, volatile, keep last 10): ``::,:,:,:,,``;
- the GID of an entity: XXH3-128 of its liveliness key (low 64 bits, then high, little
  endian).

Per agent, from its ``pose`` channel (the live EKF), ``truth`` and ``pose/smoothed``::

    /lumenpose/<agent>/pose            geometry_msgs/msg/PoseWithCovarianceStamped  (frame_id)
    /lumenpose/<agent>/odom            nav_msgs/msg/Odometry  (frame_id -> child frame)
    /tf                                tf2_msgs/msg/TFMessage (frame_id -> child frame)
    /lumenpose/<agent>/truth           geometry_msgs/msg/PoseStamped (simulated agents)
    /lumenpose/<agent>/pose/smoothed   geometry_msgs/msg/PoseStamped (the fixed-lag process)

Header stamps are the poses' record times; the bag's own timestamps their log times.

Covariance: lumenpose's is ``[omega, p]`` in the body tangent (GTSAM's ``Pose3``: a
perturbation ``T exp(xi)``, so to first order ``p' = p + R dp``, ``R' = R exp([dtheta]x)``);
ROS wants ``[p, rotation]`` in the parent frame (``p' = p + dp_w``, ``R' = exp([dtheta_w]x) R``):
``dp_w = R dp``, ``dtheta_w = R dtheta``, so ``C_ros = J C J^T`` with
``J = [[0, R], [R, 0]]`` (:func:`ros_pose_covariance`, tested against the numerical
Jacobian of GTSAM's retraction). The POSE message carries no velocity covariance: the
Odometry twist (linear: the body-frame velocity; angular: not in POSE, zero) has the
covariance ``UNKNOWN_VARIANCE`` on its diagonal.
"""

from __future__ import annotations

import itertools
import struct
import time
from pathlib import Path

import numpy as np

from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz_to_matrix
from lumenpose.sensors.records import ImuSample

from . import codec
from .log_channels import time_ns
from .logs import log_prefix, read_log
from .topics import agent_of

UNKNOWN_VARIANCE = 1e6  # on the diagonal of what the POSE message does not estimate
FRAME_ID = "map"
CHILD_FRAME = "{agent}/base_link"  # formatted with the agent's name


class Ros2Unavailable(LumenposeError, ImportError):
    """``rosbags`` is not installed (``pip install 'lumenpose[ros2]'``)."""


def _typestore():
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise Ros2Unavailable("ROS 2 export needs rosbags: pip install 'lumenpose[ros2]'") from exc
    return get_typestore(Stores.ROS2_HUMBLE)


def ros_pose_covariance(R: np.ndarray, cov_omega_p: np.ndarray) -> np.ndarray:
    """The 6x6 ``[omega, p]`` body-tangent covariance as ROS's ``[p, rotation]`` in the
    parent frame (module docstring)."""
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R
    J[3:6, 0:3] = R
    return J @ cov_omega_p @ J.T


class Ros2Messages:
    """Builds the ROS 2 messages of a pose (``rosbags`` dataclasses)."""

    def __init__(self, frame_id: str = FRAME_ID, child_frame: str = CHILD_FRAME):
        self.ts = _typestore()
        self.frame_id, self.child_frame = frame_id, child_frame
        t = self.ts.types
        self._Time, self._Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        self._Pose, self._Point = t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"]
        self._Q, self._V3 = t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Vector3"]
        self._PWC = t["geometry_msgs/msg/PoseWithCovariance"]
        self._PWCS = t["geometry_msgs/msg/PoseWithCovarianceStamped"]
        self._PS = t["geometry_msgs/msg/PoseStamped"]
        self._Twist = t["geometry_msgs/msg/Twist"]
        self._TWC = t["geometry_msgs/msg/TwistWithCovariance"]
        self._Odom = t["nav_msgs/msg/Odometry"]
        self._TF = t["geometry_msgs/msg/Transform"]
        self._TFS = t["geometry_msgs/msg/TransformStamped"]
        self._TFM = t["tf2_msgs/msg/TFMessage"]

    def _header(self, t_s: float):
        sec, nanosec = divmod(time_ns(t_s), 10**9)
        return self._Header(self._Time(sec, nanosec), self.frame_id)

    def _pose(self, m: codec.PoseMsg):
        w, x, y, z = (float(v) for v in m.q_wxyz)
        return self._Pose(self._Point(*map(float, m.p_m)), self._Q(x, y, z, w))

    def pose_stamped(self, m: codec.PoseMsg):
        return self._PS(self._header(m.t_s), self._pose(m))

    def of_pose(self, agent: str, m: codec.PoseMsg) -> tuple:
        """An EKF pose of ``agent`` as ROS 2 takes it: ``(PoseWithCovarianceStamped,
        Odometry, TFMessage)``, on one converted pose and covariance."""
        R = quat_wxyz_to_matrix(m.q_wxyz)
        header, child = self._header(m.t_s), self.child_frame.format(agent=agent)
        pose = self._pose(m)
        pwc = self._PWC(pose, ros_pose_covariance(R, m.cov).ravel())
        v_body = R.T @ m.v_m_s  # ROS: the twist in the child frame
        twist = self._TWC(
            self._Twist(self._V3(*map(float, v_body)), self._V3(0.0, 0.0, 0.0)),
            (UNKNOWN_VARIANCE * np.eye(6)).ravel(),
        )
        p = pose.position
        tf = self._TFS(header, child, self._TF(self._V3(p.x, p.y, p.z), pose.orientation))
        return self._PWCS(header, pwc), self._Odom(header, child, pwc, twist), self._TFM([tf])

    def cdr(self, msg) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))


# -- live, rmw_zenoh's way --------------------------------------------------------------------
DOMAIN_ID = 0
DEFAULT_QOS = "::,:,:,:,,"  # rmw_zenoh's string for its default QoS (module docstring)


def dds_type(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type name rmw_zenoh keys carry)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment (module docstring)."""
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, len(gid)) + gid


class RosNode:
    """A ROS 2 node as rmw_zenoh shows one: its liveliness token, and the publishers and
    subscriptions declared through it (each with its own token)."""

    def __init__(self, session, name: str = "lumenpose", namespace: str = "/",
                 domain_id: int = DOMAIN_ID, enclave: str = "/"):  # fmt: skip
        self.s, self.ts = session, _typestore()
        self.domain_id, self.name = domain_id, name
        self.zid = str(session.info.zid())
        self._ids = itertools.count(1)
        self.nid = next(self._ids)
        self._node = f"{mangle(enclave)}/{mangle(namespace)}/{mangle(name)}"
        self.refused = 0  # payloads on subscribed topics that were no such message
        self._tokens = [self._token(self.nid, "NN")]

    def _token(self, eid: int, kind: str, topic_part: str = ""):
        k = f"@ros2_lv/{self.domain_id}/{self.zid}/{self.nid}/{eid}/{kind}/{self._node}"
        k += f"/{topic_part}" if topic_part else ""
        return k, self.s.liveliness().declare_token(k)

    def _topic(self, topic: str, msgtype: str) -> tuple[str, str]:
        """``(data key, the liveliness token's topic part)``."""
        h = self.ts.hash_rihs01(msgtype)
        key = f"{self.domain_id}/{topic.strip('/')}/{dds_type(msgtype)}/{h}"
        return key, f"{mangle(topic)}/{dds_type(msgtype)}/{h}/{DEFAULT_QOS}"

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        key, part = self._topic(topic, msgtype)
        token, handle = self._token(next(self._ids), "MP", part)
        self._tokens.append((token, handle))
        return RosPublisher(self, key, token)

    def subscribe(self, topic: str, msgtype: str, callback) -> None:
        """``callback(message)`` for each message on ``topic`` (any type hash: a publisher on
        another ROS 2 release hashes the same type alike, or not at all)."""
        key, part = self._topic(topic, msgtype)
        token, handle = self._token(next(self._ids), "MS", part)
        self._tokens.append((token, handle))

        def on_sample(sample) -> None:  # zenoh thread: a payload that is no such message
            try:  # raises whatever the CDR reader trips on; it is refused and counted
                msg = self.ts.deserialize_cdr(sample.payload.to_bytes(), msgtype)
            except Exception:  # noqa: BLE001
                self.refused += 1
                return
            callback(msg)

        self._tokens.append(
            (key, self.s.declare_subscriber(key.rsplit("/", 1)[0] + "/*", on_sample))
        )

    @property
    def tokens(self) -> list[str]:
        return [k for k, _ in self._tokens if k.startswith("@ros2_lv/")]


class RosPublisher:
    """Puts CDR messages on a rmw_zenoh data key, each with its attachment."""

    def __init__(self, node: RosNode, key: str, token: str):
        import xxhash

        self.key, self.token = key, token
        h = xxhash.xxh3_128_intdigest(token.encode())
        self.gid = struct.pack("<QQ", h & (2**64 - 1), h >> 64)
        self._pub = node.s.declare_publisher(key)
        self._seq = itertools.count(1)

    def put(self, cdr: bytes) -> None:
        att = attachment(next(self._seq), time.time_ns(), self.gid)
        self._pub.put(cdr, attachment=att)


class Ros2Output:
    """Each pose of each agent as ``PoseWithCovarianceStamped``, ``Odometry`` and ``/tf`` on
    a :class:`RosNode` (``lumenpose fuse --ros2``, ``lumenpose ros2-bridge``)."""

    def __init__(self, node: RosNode, frame_id: str = FRAME_ID, child_frame: str = CHILD_FRAME):
        self.node, self.msgs = node, Ros2Messages(frame_id, child_frame)
        self._tf = node.publisher("/tf", "tf2_msgs/msg/TFMessage")
        self._pubs: dict[str, tuple[RosPublisher, RosPublisher]] = {}

    def publish(self, agent: str, pose: codec.PoseMsg) -> None:
        pubs = self._pubs.get(agent)
        if pubs is None:
            pubs = self._pubs[agent] = (
                self.node.publisher(f"/lumenpose/{agent}/pose",
                                    "geometry_msgs/msg/PoseWithCovarianceStamped"),
                self.node.publisher(f"/lumenpose/{agent}/odom", "nav_msgs/msg/Odometry"),
            )  # fmt: skip
        cdr = self.msgs.cdr
        pwcs, odom, tf = self.msgs.of_pose(agent, pose)
        pubs[0].put(cdr(pwcs))
        pubs[1].put(cdr(odom))
        self._tf.put(cdr(tf))


def imu_sample(msg) -> ImuSample:
    """A ``sensor_msgs/msg/Imu`` as an :class:`ImuSample` (header stamp; rad/s, m/s^2)."""
    t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    w, a = msg.angular_velocity, msg.linear_acceleration
    return ImuSample(t, np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z]))


def run_ros2_bridge(args) -> int:
    """``lumenpose ros2-bridge``: every agent's poses under ``--prefix`` as ROS 2 topics
    (:class:`Ros2Output`); with ``--imu-topic``, that ROS 2 ``sensor_msgs/msg/Imu`` topic
    published as ``--imu-agent``'s IMU records. Refused payloads are counted and logged at
    a bounded rate; the bridge goes on."""
    import logging

    from .ratelog import RateLimitedLog
    from .session import announce_ready, session_from_args, stop_event
    from .topics import key

    log = RateLimitedLog(logging.getLogger("lumenpose"))
    stop = stop_event()
    counts = {"poses": 0, "imu": 0, "refused": 0}
    with session_from_args(args) as s:
        node = RosNode(s, "lumenpose_bridge", domain_id=args.ros_domain)
        out = Ros2Output(node, args.frame_id, args.child_frame)

        def on_pose(sample) -> None:  # zenoh thread
            agent, kind = agent_of(args.prefix, str(sample.key_expr))
            try:
                msg = codec.decode(sample.payload.to_bytes())
                poses = codec.poses_of(msg)
                if not all(isinstance(m, codec.PoseMsg) for m in poses):
                    raise codec.DecodeError(f"{kind}: not a POSE")
            except codec.DecodeError as exc:
                counts["refused"] += 1
                log(logging.WARNING, "pose", "refused payload on %s: %s", sample.key_expr, exc)
                return
            for m in poses:
                out.publish(agent, m)
                counts["poses"] += 1

        s.declare_subscriber(f"{args.prefix}/*/pose", on_pose)
        if args.imu_topic:
            imu_pub = s.declare_publisher(key(args.prefix, args.imu_agent, "imu"))

            def on_imu(msg) -> None:
                try:
                    r = imu_sample(msg)
                    payload = codec.encode(r)
                    codec.decode(payload)  # what the node checks: finite values
                except (codec.DecodeError, AttributeError, ValueError) as exc:
                    counts["refused"] += 1
                    log(logging.WARNING, "imu", "refused ROS 2 Imu: %s", exc)
                    return
                imu_pub.put(payload)
                counts["imu"] += 1

            node.subscribe(args.imu_topic, "sensor_msgs/msg/Imu", on_imu)
        token = announce_ready(s, args.prefix, "ros2-bridge")  # noqa: F841 - alive while we run
        deadline = time.monotonic() + args.max_s if args.max_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.05)
    logging.getLogger("lumenpose").info("ros2-bridge: %s", counts)
    return 0


def export_ros2_bag(
    log, out_dir, prefix: str | None = None, frame_id=FRAME_ID, child_frame=CHILD_FRAME
) -> dict:
    """Write the log at ``log`` as a ROS 2 bag (sqlite3, version 8) in ``out_dir``, which
    must not exist (rosbags refuses to overwrite); returns the messages per topic."""
    from rosbags.rosbag2 import Writer

    msgs = read_log(log)
    prefix = log_prefix(msgs, prefix)
    ros = Ros2Messages(frame_id, child_frame)
    counts: dict[str, int] = {}
    with Writer(Path(out_dir), version=8) as w:
        conns: dict[str, object] = {}

        def put(topic: str, msg, t_ns: int) -> None:
            c = conns.get(topic)
            if c is None:
                c = conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=ros.ts)
            w.write(c, t_ns, ros.cdr(msg))
            counts[topic] = counts.get(topic, 0) + 1

        for key, payload, t_ns in msgs:
            if not key.startswith(prefix + "/"):
                continue
            agent, kind = agent_of(prefix, key)
            if kind not in ("pose", "truth", "pose/smoothed"):
                continue
            try:
                msg = codec.decode(payload)
            except codec.DecodeError:
                continue
            for m in codec.poses_of(msg):
                if kind == "pose":
                    pwcs, odom, tf = ros.of_pose(agent, m)
                    put(f"/lumenpose/{agent}/pose", pwcs, t_ns)
                    put(f"/lumenpose/{agent}/odom", odom, t_ns)
                    put("/tf", tf, t_ns)
                else:
                    put(f"/lumenpose/{agent}/{kind}", ros.pose_stamped(m), t_ns)
    return {"bag": str(out_dir), "prefix": prefix, "topics": counts}
