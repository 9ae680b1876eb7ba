"""Pose out to the vehicle: ``lumenpose mavlink`` and ``lumenpose crazyflie``.

Each follows one agent's ``<prefix>/<agent>/pose`` and forwards its newest pose at
``--rate`` Hz (a pose is sent once; none is sent while none is new):

- **MAVLink** (``pymavlink``, the ``[mavlink]`` extra, LGPL-3): ``ODOMETRY`` (#331) to
  PX4 or ArduPilot over UDP or serial (any ``mavutil`` URL: ``udpout:HOST:PORT``,
  ``/dev/ttyACM0,921600``), MAVLink 2. Frames: lumenpose's world is z up, MAVLink's local
  frame z down, so both the world and the body are turned by 180 deg about x
  (``LOCAL_FRD`` / ``BODY_FRD``: forward-right-down of the room's x axis and of the body's):
  ``p_frd = F p``, ``R_frd = F R F`` with ``F = diag(1, -1, -1)``; the velocity in the body
  frame (``BODY_FRD``); the pose covariance as ``[x, y, z, roll, pitch, yaw]`` in the
  local frame (ROS's ``[p, rotation]`` convention of ``ros2.ros_pose_covariance``, turned
  by ``F``), its upper triangle row-major; no velocity covariance (its first entry NaN, as
  the message defines). ``time_usec`` is the time the pose is for (the agent's clock, us);
  ``reset_counter`` counts the estimator's new tracks (``NEW_TRACK``); ``quality`` is 100,
  or 10 for a ``DEGRADED`` pose.
- **Crazyflie** (``cflib``, the ``[crazyflie]`` extra, GPL-3): the external pose (CRTP
  localization ``EXT_POSE``: position, quaternion ``x, y, z, w``, in lumenpose's world,
  the Crazyflie's own z-up convention) through ``cflib``'s ``Localization`` on a link
  opened by URI (``radio://0/80/2M/E7E7E7E7E7``, ``udp://HOST:PORT``). The packet carries
  no time: a pose older than ``--max-age-ms`` when its turn comes is not sent.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix

from . import codec
from .ros2 import ros_pose_covariance
from .topics import key

F = np.diag([1.0, -1.0, -1.0])  # z up <-> z down: 180 deg about x
_IU = np.triu_indices(6)
MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD = 20, 12
MAV_ESTIMATOR_TYPE_VISION = 1
QUALITY_OK, QUALITY_DEGRADED = 100, 10


class LatestPose:
    """The newest pose of an agent (from POSE or POSEBATCH payloads) and the count of its
    new tracks; thread-safe (zenoh's callback writes, the sending loop takes)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._pose: codec.PoseMsg | None = None
        self._rx = 0.0  # when the newest arrived (monotonic s)
        self._new = False
        self.resets = 0
        self.received = 0

    def on_payload(self, payload: bytes) -> None:
        try:
            msg = codec.decode(payload)
        except codec.DecodeError:
            return
        poses = codec.poses_of(msg)
        with self._lock:
            for p in poses:
                if not isinstance(p, codec.PoseMsg) or p.flags & (codec.TRUTH | codec.SMOOTHED):
                    continue
                if self._pose is not None and p.t_s <= self._pose.t_s:
                    continue  # never backwards
                was_new = self._pose is not None and self._pose.flags & codec.NEW_TRACK
                if p.flags & codec.NEW_TRACK and not was_new:
                    self.resets += 1  # the first pose of a new track
                self._pose, self._new, self._rx = p, True, time.monotonic()
                self.received += 1

    def take(self) -> tuple[codec.PoseMsg | None, int, float]:
        """The newest pose if not taken yet (else None), the reset count, and the pose's
        age (s since it arrived)."""
        with self._lock:
            if not self._new:
                return None, self.resets, 0.0
            self._new = False
            return self._pose, self.resets, time.monotonic() - self._rx


@dataclass(frozen=True)
class Odometry:
    """The fields of a MAVLink ``ODOMETRY`` message (module docstring)."""

    time_usec: int
    x: float
    y: float
    z: float
    q: list  # w, x, y, z
    vx: float
    vy: float
    vz: float
    pose_covariance: list  # 21
    reset_counter: int
    quality: int


def odometry(pose: codec.PoseMsg, reset_counter: int) -> Odometry:
    """A lumenpose pose as ``ODOMETRY`` in ``LOCAL_FRD`` / ``BODY_FRD``."""
    R = quat_wxyz_to_matrix(pose.q_wxyz)
    p, R_frd = F @ pose.p_m, F @ R @ F
    v_body = F @ (R.T @ pose.v_m_s)
    C = ros_pose_covariance(R, pose.cov)  # [p, rotation], world z up
    T = np.zeros((6, 6))
    T[:3, :3] = T[3:, 3:] = F
    C = T @ C @ T.T
    quality = QUALITY_DEGRADED if pose.flags & codec.DEGRADED else QUALITY_OK
    return Odometry(int(round(pose.t_s * 1e6)), *map(float, p), quat_wxyz(R_frd).tolist(),
                    *map(float, v_body), C[_IU].tolist(), reset_counter % 256, quality)  # fmt: skip


def mavlink_connection(url: str, system_id: int, component_id: int):
    """A ``pymavlink`` connection speaking MAVLink 2."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil.mavlink_connection(url, source_system=system_id,
                                      source_component=component_id)  # fmt: skip


def send_odometry(conn, o: Odometry) -> None:
    nan = float("nan")
    conn.mav.odometry_send(
        o.time_usec, MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD, o.x, o.y, o.z, o.q,
        o.vx, o.vy, o.vz, nan, nan, nan, o.pose_covariance, [nan] + [0.0] * 20,
        o.reset_counter, MAV_ESTIMATOR_TYPE_VISION, o.quality,
    )  # fmt: skip


class _LinkOnly:
    """What ``cflib``'s ``Localization`` needs of a ``Crazyflie``: a link to send on."""

    def __init__(self, link):
        self.link = link

    def add_port_callback(self, port, cb) -> None:  # nothing comes back on this path
        pass

    def send_packet(self, pk) -> None:
        self.link.send_packet(pk)


def crazyflie_link(uri: str):
    """``(cflib Localization, link)`` on a CRTP link to ``uri``; ``ValueError`` if no
    driver takes it."""
    import cflib.crtp
    from cflib.crazyflie.localization import Localization

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    link = cflib.crtp.get_link_driver(uri)
    if link is None:
        raise ValueError(f"no Crazyflie link driver takes {uri!r}")
    return Localization(_LinkOnly(link)), link


def _forward(args, send, max_age_s: float | None = None) -> int:
    """Follow ``args.agent``'s poses and ``send(pose, resets)`` the newest at ``args.rate``
    Hz until stopped (or ``--max-s``); a JSON line of counts at the end."""
    import json

    from .session import announce_ready, session_from_args, stop_event

    stop = stop_event()
    latest = LatestPose()
    sent = stale = 0
    t_end = time.monotonic() + args.max_s if args.max_s else np.inf
    with session_from_args(args) as s:
        sub = s.declare_subscriber(key(args.prefix, args.agent, "pose"),
                                   lambda m: latest.on_payload(m.payload.to_bytes()))  # fmt: skip
        token = announce_ready(s, args.prefix, "vehicle")  # noqa: F841 - forwarding from now on
        period, t_next = 1.0 / args.rate, time.monotonic()
        while not stop.is_set() and time.monotonic() < t_end:
            t_next += period
            stop.wait(max(0.0, t_next - time.monotonic()))
            pose, resets, age_s = latest.take()
            if pose is None:
                continue
            if max_age_s is not None and age_s > max_age_s:
                stale += 1
                continue
            send(pose, resets)
            sent += 1
        sub.undeclare()
    print(json.dumps({"agent": args.agent, "received": latest.received, "sent": sent,
                      "stale": stale, "resets": latest.resets}), flush=True)  # fmt: skip
    return 0


def run_mavlink(args) -> int:
    """``lumenpose mavlink``: the agent's poses as ODOMETRY to ``--url``."""
    conn = mavlink_connection(args.url, args.system_id, args.component_id)
    try:
        return _forward(args, lambda pose, resets: send_odometry(conn, odometry(pose, resets)))
    finally:
        conn.close()


def run_crazyflie(args) -> int:
    """``lumenpose crazyflie``: the agent's poses as the Crazyflie's external pose."""
    loc, link = crazyflie_link(args.uri)

    def send(pose: codec.PoseMsg, resets: int) -> None:
        w, x, y, z = (float(v) for v in pose.q_wxyz)
        loc.send_extpose([float(v) for v in pose.p_m], [x, y, z, w])

    try:
        return _forward(args, send, args.max_age_ms * 1e-3)
    finally:
        link.close()
