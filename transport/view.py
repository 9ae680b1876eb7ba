"""``lumenpose view``: the live pipeline in Foxglove, over foxglove-sdk's WebSocket server on
loopback (the ``[viz]`` extra; foxglove-sdk is MIT). Open Foxglove, "Open connection",
``ws://127.0.0.1:8765``.

Channels (protobuf Foxglove schemas), per agent under ``<prefix>``:

    /<agent>/pose      foxglove.PoseInFrame     every EKF pose, in ``world``
    /tf                foxglove.FrameTransform  world -> <agent> (every pose)
    /<agent>/scene     foxglove.SceneUpdate     the position's 3-sigma ellipsoid and the
                                                last TRAIL_S of track, at SCENE_HZ
    /<agent>/anchors   foxglove.SceneUpdate     the anchors, coloured by the node's gate
                                                since its last status (``anchor_gate``):
                                                red a reading rejected, green accepted
                                                only, grey none

Time: each pose is stamped with the time it estimates, its agent's clock mapped to UTC
once (at the agent's first pose: ``utc_minus_record_ns``), so that a live session plays on
the wall clock and the stamps keep the estimate's spacing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix

from . import codec
from .log_channels import (
    WORLD,
    _stamp,
    anchor_scene,
    file_descriptor_set,
    frame_transform,
    pose_in_frame,
    time_ns,
)
from .topics import agent_of

TRAIL_S = 5.0  # seconds of track drawn behind each agent
SCENE_HZ = 20.0  # ellipsoid and trail updates per second
#: an anchor's colour by the gate since the last status: rejected, accepted only, unseen
GATE_RGB = {"rejected": (1.0, 0.2, 0.2), "accepted": (0.2, 1.0, 0.3), "unseen": (0.5, 0.5, 0.5)}
log = logging.getLogger("lumenpose")


def _foxglove():
    try:
        import foxglove
    except ImportError as exc:
        from lumenpose.sensors.errors import LumenposeError

        raise LumenposeError(
            "lumenpose view needs foxglove-sdk: pip install 'lumenpose[viz]'"
        ) from exc
    return foxglove


def ellipsoid(p_m, q_wxyz, cov_omega_p, sigmas: float = 3.0):
    """``(centre, orientation q_wxyz, diameters)`` of the position's ``sigmas`` ellipsoid in
    the world: ``R P_pp R^T`` (the POSE covariance's position block is body-frame)."""
    R = quat_wxyz_to_matrix(q_wxyz)
    C = R @ np.asarray(cov_omega_p)[3:6, 3:6] @ R.T
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return np.asarray(p_m), quat_wxyz(V), 2.0 * sigmas * np.sqrt(np.clip(w, 0.0, None))


def track_scene(name: str, m: codec.PoseMsg, trail, t_ns: int) -> SceneUpdate:
    """The pose's 3-sigma ellipsoid and the ``trail`` of positions behind it, in ``world``."""
    c, q, d = ellipsoid(m.p_m, m.q_wxyz, m.cov)
    scene = SceneUpdate()
    e = scene.entities.add(frame_id=WORLD, id=f"{name}/track")
    _stamp(e, t_ns)
    s = e.spheres.add()
    s.pose.position.x, s.pose.position.y, s.pose.position.z = map(float, c)
    s.pose.orientation.w, s.pose.orientation.x, s.pose.orientation.y, s.pose.orientation.z = map(
        float, q
    )
    s.size.x, s.size.y, s.size.z = map(float, d)
    s.color.r, s.color.g, s.color.b, s.color.a = 0.2, 0.6, 1.0, 0.5
    line = e.lines.add(type=LinePrimitive.LINE_STRIP, thickness=2.0, scale_invariant=True)
    line.pose.orientation.w = 1.0
    for _, p in trail:
        pt = line.points.add()
        pt.x, pt.y, pt.z = map(float, p)
    line.color.r = line.color.g = line.color.b = 1.0
    line.color.a = 0.8
    return scene


def _gate_rgb(gate: dict) -> dict:
    """Each anchor's colour (GATE_RGB) from ``{id: (accepted, rejected)}`` since a status."""
    out = {}
    for k, (acc, rej) in gate.items():
        if not str(k).isdigit():
            continue  # not an anchor id: nothing to colour
        out[int(k)] = GATE_RGB["rejected" if rej else "accepted" if acc else "unseen"]
    return out


class LiveView:
    """Turns zenoh payloads into Foxglove channels (thread-safe: zenoh calls it). The
    messages are the logs' own (:mod:`.log_channels`), serialised to protobuf."""

    def __init__(self, prefix: str):
        self.foxglove = _foxglove()
        self.prefix = prefix
        self._lock = threading.Lock()
        self._channels: dict[str, object] = {}
        self._agents: dict[str, dict] = {}
        self.counts = {"poses": 0, "refused": 0}

    def _log(self, topic: str, msg, t_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self.foxglove
            schema = fg.Schema(name=msg.DESCRIPTOR.full_name, encoding="protobuf",
                               data=file_descriptor_set(type(msg)))  # fmt: skip
            ch = self._channels[topic] = fg.Channel(topic, schema=schema,
                                                    message_encoding="protobuf")  # fmt: skip
        ch.log(msg.SerializeToString(), log_time=t_ns)

    def _agent(self, name: str) -> dict:
        a = self._agents.get(name)
        if a is None:
            a = self._agents[name] = {
                "trail": deque(),
                "next_scene_s": 0.0,
                "map": None,
                "gate": {},  # the last status's anchor_gate
                "utc_minus_record_ns": None,  # its clock mapped to UTC, at its first pose
            }
        return a

    def on_sample(self, sample) -> None:
        name, kind = agent_of(self.prefix, str(sample.key_expr))
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except codec.DecodeError:
            self.counts["refused"] += 1
            return
        t_ns = time.time_ns()
        with self._lock:
            a = self._agent(name)
            if kind == "pose" and isinstance(msg, codec.PoseMsg | codec.PoseBatch):
                for m in codec.poses_of(msg):
                    self._on_pose(name, a, m, t_ns)
            elif kind == "anchors" and isinstance(msg, dict):
                a["map"] = msg
                self._anchors(name, a, {}, t_ns)
            elif kind == "status" and isinstance(msg, dict) and a["map"] is not None:
                now = msg.get("anchor_gate")
                if isinstance(now, dict):
                    before, a["gate"] = a["gate"], now
                    since = {k: _since(v, before.get(k)) for k, v in now.items()}
                    self._anchors(name, a, since, t_ns)

    def _on_pose(self, name: str, a: dict, m: codec.PoseMsg, t_ns: int) -> None:
        if a["utc_minus_record_ns"] is None:
            a["utc_minus_record_ns"] = t_ns - time_ns(m.t_s)
        at_ns = time_ns(m.t_s) + a["utc_minus_record_ns"]
        self._log(f"/{name}/pose", pose_in_frame(m.p_m, m.q_wxyz, at_ns), t_ns)
        self._log("/tf", frame_transform(WORLD, name, m.p_m, m.q_wxyz, at_ns), t_ns)
        self.counts["poses"] += 1
        trail = a["trail"]
        trail.append((m.t_s, m.p_m))
        while trail and trail[0][0] < m.t_s - TRAIL_S:
            trail.popleft()
        if time.monotonic() < a["next_scene_s"]:
            return
        a["next_scene_s"] = time.monotonic() + 1.0 / SCENE_HZ
        self._log(f"/{name}/scene", track_scene(name, m, trail, at_ns), t_ns)

    def _anchors(self, name: str, a: dict, gate: dict, t_ns: int) -> None:
        anchors = [e for e in a["map"].get("anchors", []) if isinstance(e, dict)]
        rgb = {e.get("id"): GATE_RGB["unseen"] for e in anchors} | _gate_rgb(gate)
        try:
            scene = anchor_scene(name, anchors, t_ns, rgb)
        except (KeyError, TypeError, ValueError):  # a map the node would refuse
            self.counts["refused"] += 1
            return
        self._log(f"/{name}/anchors", scene, t_ns)


def _since(now, before) -> tuple[int, int]:
    """``[accepted, rejected]`` since ``before`` (a status's counts; nonsense counts as 0)."""
    try:
        b = before or (0, 0)
        return max(0, int(now[0]) - int(b[0])), max(0, int(now[1]) - int(b[1]))
    except (TypeError, ValueError, IndexError):
        return 0, 0


def run_view(args) -> int:
    from .session import announce_ready, session_from_args, stop_event

    stop = stop_event()
    view = LiveView(args.prefix)
    server = view.foxglove.start_server(name="lumenpose", host=args.host, port=args.port)
    print(f"Foxglove: open ws://{args.host}:{server.port}", flush=True)
    try:
        with session_from_args(args) as s:
            for k in ("pose", "anchors", "status"):
                s.declare_subscriber(f"{args.prefix}/*/{k}", view.on_sample)
            token = announce_ready(s, args.prefix, "view")  # noqa: F841 - alive while we run
            deadline = time.monotonic() + args.max_s if args.max_s else None
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                time.sleep(0.05)
    finally:
        server.stop()
    log.info("view: %s", view.counts)
    return 0
