"""Standard channels: what a log carries beside its raw ``lumenpose-binary`` channels, so
that tools that know nothing of lumenpose (Foxglove, ``mcap``'s readers) open it.

For each raw payload the recorder writes (:class:`StandardChannels.add`)::

    raw key (under <prefix>/<agent>/)   standard channel (P = /foxglove/<prefix>/<agent>)
    pose            P/pose (foxglove.PoseInFrame), P/tf (foxglove.FrameTransform)
    pose/smoothed   P/pose/smoothed (foxglove.PoseInFrame)
    truth           P/truth (foxglove.PoseInFrame)
    anchors         P/anchors (foxglove.SceneUpdate), P/tf (foxglove.FrameTransform),
                    /json/<prefix>/<agent>/anchors (lumenpose.AnchorMap, JSON)
    any STATUS payload on <key>: /json/<key> (lumenpose.Status, JSON)

Foxglove channels are protobuf (``foxglove-schemas-protobuf``, the schema a
``FileDescriptorSet``); status and anchor maps are plain JSON with a JSON schema.

Frames: ``world`` (docs/design.md: the room, z up); ``<agent>`` its body (the IMU frame), from
``world`` at every EKF pose; ``<agent>/<kind>`` each of its sensors (``<agent>/ccd``,
``<agent>/uwb``), from the body by the sensor's ``body_T_sensor`` (identity without one),
once per map.

Time: a pose's ``timestamp`` is the time it estimates, on the agent's clock (the records'
``t_s``, as integer nanoseconds ``round(t_s * 1e9)``): the same stamp as the raw POSE, the
ROS 2 bag's header and the TUM files. A map's scene and mounting are stamped 0 (valid from
the start of the agent's clock). MCAP's ``log_time`` stays the receive time (UTC, ns), the
clock Foxglove plays the log on; the metadata record ``lumenpose.clock`` gives per agent
``<agent>.utc_minus_record_ns``: the receive time less the estimate's time of its first pose
(the mapping of its clock to UTC, once).
"""

from __future__ import annotations

import json
from typing import Any

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.writer import Writer

from lumenpose.sensors.frames import quat_wxyz

from . import codec
from .anchors import config_from_doc

WORLD = "world"
ANCHOR_DIAMETER_M = 0.04  # the spheres drawn at the anchors
_POSE_KINDS = ("pose", "pose/smoothed", "truth")

STATUS_SCHEMA = {
    "title": "lumenpose.Status",
    "description": "A node's or an agent's status, once a second (lumenpose README: Status).",
    "type": "object",
}
ANCHOR_MAP_SCHEMA = {
    "title": "lumenpose.AnchorMap",
    "description": "The anchor map a publisher serves (lumenpose.transport.anchors.map_doc).",
    "type": "object",
    "required": ["version", "imu", "imu_semantics", "anchors", "sensors"],
    "properties": {
        "version": {"type": "integer"},  # 2 (lumenpose.transport.anchors.VERSION)
        "sensors": {  # the agent's sensors, one per kind
            "type": "array",
            "items": {
                "type": "object",
                "required": ["kind"],
                "properties": {
                    "kind": {"type": "string"},  # lumenpose.sensors.registry
                    "spec": {"type": "object"},  # the kind's own
                    "body_T_sensor": {"type": "object"},
                    "time_offset_s": {"type": "number"},
                    "estimate_time_offset": {"type": "boolean"},
                    "noise_scale": {"type": "number"},
                },
            },
        },
        "imu": {"type": "object"},
        "imu_semantics": {"type": "string"},
        "session": {"type": "string"},
        "anchors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "x", "y", "z"],
                "properties": {
                    "id": {"type": "integer"},
                    "x": {"type": "number"},
                    "y": {"type": "number"},
                    "z": {"type": "number"},
                    "freq_hz": {"type": "number"},
                },
            },
        },
    },
}


def file_descriptor_set(message_class) -> bytes:
    """The ``FileDescriptorSet`` of a protobuf message class with every file it imports,
    dependencies first: the schema data MCAP and Foxglove expect for ``protobuf``."""
    fds, seen = FileDescriptorSet(), set()

    def add(fd) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


class StandardChannels:
    """Writes the standard channels of each raw payload into an MCAP ``writer`` (the
    recorder's). A payload that does not decode, or an anchor map the fusion node would
    refuse, adds nothing (the raw channel keeps it; counted in ``skipped``)."""

    def __init__(self, writer: Writer):
        self._w = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.skipped = 0
        #: per agent: its first pose's receive time less its estimate time (ns)
        self.utc_minus_record_ns: dict[str, int] = {}

    def add(self, key: str, payload: bytes, t_ns: int) -> None:
        try:
            t = codec.peek_type(payload)
            if t in (codec.POSE, codec.POSEBATCH):
                self._poses(key, codec.decode(payload), t_ns)
            elif t == codec.STATUS:
                codec.decode(payload)  # JSON, an object
                self._json(f"/json/{key}", STATUS_SCHEMA, payload[4:], t_ns)
            elif t == codec.ANCHORS and key.endswith("/anchors"):
                doc = codec.decode(payload)
                cfg = config_from_doc(doc)  # the node's checks: ids, coordinates, mounting
                self._anchors(key, doc, cfg, payload[4:], t_ns)
        except codec.DecodeError:
            self.skipped += 1

    # -- channels ------------------------------------------------------------------------
    def _channel(self, topic: str, schema: str, encoding: str, schema_data) -> int:
        """The channel of ``topic`` (registered the first time, with its schema named
        ``schema``, whose data ``schema_data()`` gives)."""
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._schemas[schema] = self._w.register_schema(
                    name=schema,
                    encoding="protobuf" if encoding == "protobuf" else "jsonschema",
                    data=schema_data(),
                )
            ch = self._channels[topic] = self._w.register_channel(
                topic=topic, message_encoding=encoding, schema_id=sid
            )
        return ch

    def _put(self, topic: str, msg, t_ns: int) -> None:
        ch = self._channel(
            topic, msg.DESCRIPTOR.full_name, "protobuf", lambda: file_descriptor_set(type(msg))
        )
        self._w.add_message(ch, log_time=t_ns, publish_time=t_ns, data=msg.SerializeToString())

    def _json(self, topic: str, schema: dict, body: bytes, t_ns: int) -> None:
        ch = self._channel(topic, schema["title"], "json", lambda: json.dumps(schema).encode())
        self._w.add_message(ch, log_time=t_ns, publish_time=t_ns, data=body)

    # -- conversions ---------------------------------------------------------------------
    def _poses(self, key: str, msg: Any, t_ns: int) -> None:
        agent, kind = _agent_kind(key)
        if kind not in _POSE_KINDS:
            return
        for pose in codec.poses_of(msg):
            at_ns = time_ns(pose.t_s)
            self._put(f"/foxglove/{key}", pose_in_frame(pose.p_m, pose.q_wxyz, at_ns), t_ns)
            if kind == "pose":
                self.utc_minus_record_ns.setdefault(agent, t_ns - at_ns)
                tf = frame_transform(WORLD, agent, pose.p_m, pose.q_wxyz, at_ns)
                self._put(f"/foxglove/{key.rsplit('/', 1)[0]}/tf", tf, t_ns)

    def clock_metadata(self) -> dict[str, str]:
        """The ``lumenpose.clock`` metadata record (module docstring)."""
        out = {"stamps": "each agent's record clock (the estimate's time), ns"}
        for agent, d in self.utc_minus_record_ns.items():
            out[f"{agent}.utc_minus_record_ns"] = str(d)
        return out

    def _anchors(self, key: str, doc: dict, cfg, body: bytes, t_ns: int) -> None:
        agent, _ = _agent_kind(key)
        self._json(f"/json/{key}", ANCHOR_MAP_SCHEMA, body, t_ns)
        self._put(f"/foxglove/{key}", anchor_scene(agent, doc["anchors"], 0), t_ns)
        for s in cfg.sensors:  # each sensor's mounting: body_T_<kind>
            m = s.mounting
            body_t_sensor = frame_transform(agent, f"{agent}/{s.kind}", m.t_m, quat_wxyz(m.R), 0)
            self._put(f"/foxglove/{key.rsplit('/', 1)[0]}/tf", body_t_sensor, t_ns)


def _agent_kind(key: str) -> tuple[str, str]:
    """``(agent, kind)`` of ``<prefix>/<agent>/<kind>`` where kind is one of the agent's
    channels (``pose/smoothed`` has two parts): the prefix may itself hold slashes."""
    for kind in (*_POSE_KINDS, "anchors"):
        if key.endswith("/" + kind):
            return key[: -len(kind) - 1].rsplit("/", 1)[-1], kind
    return "", ""


def time_ns(t_s: float) -> int:
    """A record time (float s) as the integer nanoseconds every output carries."""
    return int(round(t_s * 1e9))


def _stamp(m, t_ns: int) -> None:
    m.timestamp.seconds, m.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)


def pose_in_frame(p_m, q_wxyz, t_ns: int) -> PoseInFrame:
    """``world_T_body`` as a ``foxglove.PoseInFrame`` in ``world``."""
    m = PoseInFrame(frame_id=WORLD)
    _stamp(m, t_ns)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, p_m)
    q = m.pose.orientation
    q.w, q.x, q.y, q.z = map(float, q_wxyz)
    return m


def frame_transform(parent: str, child: str, p_m, q_wxyz, t_ns: int) -> FrameTransform:
    """``parent_T_child`` (a point in ``child`` mapped into ``parent``) as a
    ``foxglove.FrameTransform``."""
    m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    _stamp(m, t_ns)
    m.translation.x, m.translation.y, m.translation.z = map(float, p_m)
    m.rotation.w, m.rotation.x, m.rotation.y, m.rotation.z = map(float, q_wxyz)
    return m


ANCHOR_RGB = (1.0, 0.8, 0.1)


def anchor_scene(agent: str, anchors: list[dict], t_ns: int, rgb=None) -> SceneUpdate:
    """The anchors as spheres (and their ids as labels) in ``world``: one entity per agent's
    map, replaced by the next. ``rgb``: each anchor's colour by id (default ANCHOR_RGB)."""
    m = SceneUpdate()
    e = m.entities.add(frame_id=WORLD, id=f"anchors/{agent}")
    _stamp(e, t_ns)
    for a in anchors:
        s = e.spheres.add()
        s.pose.position.x, s.pose.position.y, s.pose.position.z = a["x"], a["y"], a["z"]
        s.pose.orientation.w = 1.0
        s.size.x = s.size.y = s.size.z = ANCHOR_DIAMETER_M
        s.color.r, s.color.g, s.color.b = (rgb or {}).get(a["id"], ANCHOR_RGB)
        s.color.a = 1.0
        label = e.texts.add(text=str(a["id"]), font_size=12.0, scale_invariant=True)
        label.pose.position.x, label.pose.position.y = a["x"], a["y"]
        label.pose.position.z = a["z"] - ANCHOR_DIAMETER_M
        label.pose.orientation.w = 1.0
        label.color.r = label.color.g = label.color.b = label.color.a = 1.0
    return m
