"""ROS 2 without ROS: the covariance in ROS's convention against a numerical reference, and a
log exported as a ROS 2 bag that ``rosbags`` and ``evo_ape bag2`` read."""

import json
import os
import subprocess
import sys
import zipfile

import gtsam
import numpy as np
import pytest
from agents import ccd_agent
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.cli import main
from lumenpose.transport.logs import McapLogWriter
from lumenpose.transport.ros2 import UNKNOWN_VARIANCE, ros_pose_covariance


def test_the_ros_covariance_is_the_body_tangent_one_mapped_to_the_parent_frame():
    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=4).as_matrix()
    T = gtsam.Pose3(gtsam.Rot3(R), np.array([1.0, 2.0, 3.0]))
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 1e-4  # [omega, p], body tangent

    def ros_error(xi):  # [p (world), rotation vector (world, left)] of T exp(xi)
        Tp = T.retract(xi)
        dth = Rotation.from_matrix(Tp.rotation().matrix() @ R.T).as_rotvec()
        return np.concatenate([Tp.translation() - T.translation(), dth])

    J = numerical_jacobian(ros_error, np.zeros(6))
    assert np.allclose(ros_pose_covariance(R, C), J @ C @ J.T, atol=1e-12, rtol=1e-6)


def _pose(t, p, q, cov=None, flags=0):
    cov = np.diag([1e-6, 2e-6, 3e-6, 4e-8, 5e-8, 6e-8]) if cov is None else cov
    return codec.PoseMsg(t, np.asarray(p, float), q, np.array([1.0, 0.0, 0.0]), cov, flags)


@pytest.fixture
def log(tmp_path):
    """Poses at 1 kHz (one batch), truth at 100 Hz on the same times, 1 mm off in x."""
    path = tmp_path / "run.mcap"
    q = quat_wxyz(Rotation.from_euler("z", 90, degrees=True).as_matrix())
    with McapLogWriter(path) as w:
        for i in range(200):
            t = 1.0 + i * 1e-3
            w.write("p/a1/pose", codec.encode(_pose(t, [t, 2.0, 1.0], q)), 10**18 + i * 10**6)
            if i % 10 == 0:
                truth = _pose(t, [t - 1e-3, 2.0, 1.0], q, np.zeros((6, 6)), codec.TRUTH)
                w.write("p/a1/truth", codec.encode(truth), 10**18 + i * 10**6)
        doc = map_doc(ccd_agent())
        w.write("p/a1/anchors", codec.encode_json(codec.ANCHORS, doc), 10**18)
    return path


def test_a_log_exports_as_a_ros2_bag_rosbags_and_evo_read(log, tmp_path, capsys):
    bag = tmp_path / "bag"
    assert main(["export", str(log), "--ros2", str(bag)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["topics"] == {"/lumenpose/a1/pose": 200, "/lumenpose/a1/odom": 200,
                             "/tf": 200, "/lumenpose/a1/truth": 20}  # fmt: skip
    got = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            got.setdefault(conn.topic, []).append(
                (conn.msgtype, reader.deserialize(raw, conn.msgtype))
            )
    msgtype, pwc = got["/lumenpose/a1/pose"][5]
    assert msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert pwc.header.frame_id == "map" and (pwc.header.stamp.sec, pwc.header.stamp.nanosec) == (
        1,
        5_000_000,
    )
    assert pwc.pose.pose.position.x == pytest.approx(1.005, abs=1e-12)
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    want = ros_pose_covariance(R, np.diag([1e-6, 2e-6, 3e-6, 4e-8, 5e-8, 6e-8]))
    assert np.allclose(pwc.pose.covariance.reshape(6, 6), want)
    _, odom = got["/lumenpose/a1/odom"][5]
    assert odom.child_frame_id == "a1/base_link"
    assert np.allclose([odom.twist.twist.linear.x, odom.twist.twist.linear.y], [0.0, -1.0])
    assert odom.twist.covariance[0] == UNKNOWN_VARIANCE
    _, tf = got["/tf"][0]
    assert tf.transforms[0].child_frame_id == "a1/base_link"
    assert tf.transforms[0].header.frame_id == "map"
    assert main(["export", str(log), "--ros2", str(bag)]) == 2  # never over a bag

    evo = os.path.join(os.path.dirname(sys.executable), "evo_ape")
    res = tmp_path / "ape.zip"
    out = subprocess.run(
        [evo, "bag2", str(bag), "/lumenpose/a1/truth", "/lumenpose/a1/pose",
         "--save_results", str(res), "--no_warnings"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    with zipfile.ZipFile(res) as z:
        stats = json.loads(z.read("stats.json"))
    assert stats["rmse"] == pytest.approx(1e-3, rel=1e-6)  # the 1 mm, at each truth time
