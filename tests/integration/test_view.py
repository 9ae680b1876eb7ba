"""``lumenpose view``: a WebSocket client (not Foxglove's own code) connects to the live
view, finds the advertised channels, subscribes to a pose and decodes it with Foxglove's
protobuf schema; the anchors are coloured by the node's gate."""

import json
import struct
import time

import numpy as np
from agents import ccd_agent
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from procs import free_port, wait_port, wait_until
from websockets.sync.client import connect

from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.view import ellipsoid


def test_the_ellipsoid_is_the_world_position_covariance():
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # 34 deg about z
    cov = np.zeros((6, 6))
    cov[3:6, 3:6] = np.diag([4e-6, 1e-6, 9e-6])  # body frame
    _, q_e, d = ellipsoid(np.zeros(3), q, cov)
    assert np.allclose(sorted(d), [6e-3, 12e-3, 18e-3])  # 2 x 3 sigma


def _recv_json(ws, op: str, timeout_s: float = 30.0) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        m = ws.recv(timeout=timeout_s)
        if isinstance(m, str) and json.loads(m).get("op") == op:
            return json.loads(m)
    raise AssertionError(f"no {op!r} in {timeout_s} s")


def test_a_websocket_client_sees_the_channels_and_decodes_a_pose(net):
    port = free_port()
    view = net.spawn("view", "--port", str(port), *net.flags(listen=True), "--max-s", "120")
    net.listening()
    wait_port(port)
    doc = map_doc(ccd_agent())
    first = doc["anchors"][0]["id"]
    cov = np.diag([1e-6, 1e-6, 1e-6, 4e-8, 4e-8, 4e-8])
    with net.session() as s:
        net.wait_ready(s, {"view": 1})
        pubs = {
            k: s.declare_publisher(f"{net.prefix}/a1/{k}") for k in ("pose", "anchors", "status")
        }
        # hostile first: garbage, a map no node takes, a status with nonsense counts
        pubs["pose"].put(b"junk")
        pubs["anchors"].put(codec.encode_json(codec.ANCHORS, {"anchors": [{"id": "x"}]}))
        pubs["status"].put(codec.encode_json(codec.STATUS, {"anchor_gate": {"x": "y"}}))
        pubs["anchors"].put(codec.encode_json(codec.ANCHORS, doc))
        status = {"agent": "a1", "anchor_gate": {str(first): [3, 0]}}
        with connect(f"ws://127.0.0.1:{port}",
                     subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:  # fmt: skip
            _recv_json(ws, "serverInfo")
            channels: dict[str, dict] = {}

            def advertised() -> bool:  # channels appear with their first message
                pose = codec.PoseMsg(2.5, np.array([1.0, 2.0, 0.5]), np.array([1.0, 0, 0, 0]),
                                     np.zeros(3), cov)  # fmt: skip
                pubs["pose"].put(codec.encode(pose))
                pubs["status"].put(codec.encode_json(codec.STATUS, status))
                try:
                    m = ws.recv(timeout=0.2)
                except TimeoutError:
                    return False
                if isinstance(m, str) and json.loads(m).get("op") == "advertise":
                    channels.update({c["topic"]: c for c in json.loads(m)["channels"]})
                return {"/a1/pose", "/a1/anchors", "/a1/scene", "/tf"} <= set(channels)

            wait_until(advertised, "the view's channels advertised", poll_s=0.0)
            ch = channels["/a1/pose"]
            assert ch["schemaName"] == "foxglove.PoseInFrame" and ch["encoding"] == "protobuf"
            subs = {1: "/a1/pose", 2: "/a1/anchors"}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()]}))  # fmt: skip
            # the newest of each; the anchors' first scenes may still be of statuses sent
            # before (the same counts again: nothing since, grey)
            got: dict[str, bytes] = {}
            rounds_after = 0
            t_end = time.monotonic() + 30.0
            while rounds_after < 10 and time.monotonic() < t_end:
                rounds_after += len(got) == 2
                pubs["pose"].put(
                    codec.encode(
                        codec.PoseMsg(
                            2.5,
                            np.array([1.0, 2.0, 0.5]),
                            np.array([1.0, 0, 0, 0]),
                            np.zeros(3),
                            cov,
                        )
                    )
                )
                status["anchor_gate"][str(first)][0] += 2  # accepted since the last status
                pubs["status"].put(codec.encode_json(codec.STATUS, status))
                try:
                    m = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01:  # message data
                    sub, _t_ns = struct.unpack_from("<IQ", m, 1)
                    got[subs[sub]] = m[13:]
    assert set(got) == {"/a1/pose", "/a1/anchors"}
    pose = PoseInFrame.FromString(got["/a1/pose"])
    assert pose.frame_id == "world" and pose.pose.position.y == 2.0
    scene = SceneUpdate.FromString(got["/a1/anchors"])
    colours = [(sp.color.r, sp.color.g) for sp in scene.entities[0].spheres]
    assert len(colours) == len(doc["anchors"]) and colours[0][1] > colours[0][0]  # green
    assert view.poll() is None
