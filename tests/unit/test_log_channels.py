"""Logs that tools outside lumenpose open: ``mcap``'s default reader reads every channel, the
Foxglove channels decode from the schemas in the file (``mcap_protobuf``), the JSON ones as
JSON; a log cut where a killed recorder leaves it is recovered for those readers."""

import json

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.cli import main
from lumenpose.transport.log_channels import ANCHOR_MAP_SCHEMA
from lumenpose.transport.logs import DecoderFactory, McapLogWriter, log_info, read_log, recover

_T0_NS = 1_765_000_000_000_000_000  # log times: wall clock, ns


def _pose(sc, t: float, flags: int = 0) -> codec.PoseMsg:
    st = sc.truth_at(t)
    return codec.PoseMsg(t, st[1], quat_wxyz(st[0]), np.zeros(3), np.eye(6) * 1e-6, flags)


def _write(path, sc, doc, chunk_size=4096) -> list[codec.PoseMsg]:
    """A log as the recorder writes it: a map, records, poses (single and batched), truth,
    the agent's and the node's status."""
    poses = []
    with McapLogWriter(path, chunk_size=chunk_size) as w:
        w.write("p/x/a1/anchors", codec.encode_json(codec.ANCHORS, doc), _T0_NS)
        for i, r in enumerate(sc.records[:400]):
            t_ns = _T0_NS + 1000 * (i + 1)
            kind = "imu" if type(r) is ImuSample else "ccd"
            w.write(f"p/x/a1/{kind}", codec.encode(r), t_ns)
            if kind == "imu" and i % 4 == 0:
                batch = [_pose(sc, r.t_s), _pose(sc, r.t_s + 5e-4)]
                poses += batch
                w.write("p/x/a1/pose", codec.encode(codec.PoseBatch(tuple(batch))), t_ns)
            elif kind == "imu":
                poses.append(_pose(sc, r.t_s))
                w.write("p/x/a1/pose", codec.encode(poses[-1]), t_ns)
        w.write("p/x/a1/truth", codec.encode(_pose(sc, 0.1, codec.TRUTH)), t_ns)
        w.write("p/x/a1/status", codec.encode_json(codec.STATUS, {"agent": "a1"}), t_ns)
        w.write("p/x/_node/fuse/7/status", codec.encode_json(codec.STATUS, {"pid": 7}), t_ns)
    return poses


@pytest.fixture(scope="module")
def flight():
    sc = simulate(preset("hover", "ccd", 0.5), 1)
    return sc, map_doc(FusionConfig.from_scenario(sc))


def _decoded(path) -> dict[str, list]:
    """topic -> (schema name, decoded message) of every message, by mcap's default reader."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, msg))
    return out


def test_every_channel_decodes_with_mcaps_reader_and_foxglove_schemas(tmp_path, flight):
    sc, doc = flight
    log = tmp_path / "run.mcap"
    poses = _write(log, sc, doc)
    got = _decoded(log)
    P = "/foxglove/p/x/a1"
    assert {f"{P}/pose", f"{P}/tf", f"{P}/truth", f"{P}/anchors"} <= set(got)
    assert {"/json/p/x/a1/status", "/json/p/x/_node/fuse/7/status"} <= set(got)

    fox = got[f"{P}/pose"]
    assert {name for name, _ in fox} == {"foxglove.PoseInFrame"} and len(fox) == len(poses)
    for (_, m), want in zip(fox, poses, strict=True):
        assert m.frame_id == "world"
        p, q = m.pose.position, m.pose.orientation
        assert np.allclose([p.x, p.y, p.z], want.p_m, atol=0, rtol=1e-15)
        assert np.allclose([q.w, q.x, q.y, q.z], want.q_wxyz, atol=1e-15)
    raw = [m for _, m in got["p/x/a1/pose"]]  # the raw channel, by lumenpose's decoder
    assert sum(len(m.poses) if isinstance(m, codec.PoseBatch) else 1 for m in raw) == len(poses)

    tfs = [m for _, m in got[f"{P}/tf"]]
    body = [m for m in tfs if m.child_frame_id == "a1"]
    assert len(body) == len(poses) and {m.parent_frame_id for m in body} == {"world"}
    sensor = [m for m in tfs if m.child_frame_id == "a1/ccd"]  # body_T_ccd
    assert len(sensor) == 1 and sensor[0].parent_frame_id == "a1"
    assert sensor[0].rotation.w == 1.0 and sensor[0].translation.x == 0.0
    assert _ns(body[3].timestamp) == round(poses[3].t_s * 1e9) and _ns(sensor[0].timestamp) == 0

    ((name, scene),) = got[f"{P}/anchors"]
    assert name == "foxglove.SceneUpdate" and len(scene.entities) == 1
    spheres = scene.entities[0].spheres
    at = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in spheres])
    assert np.array_equal(at, sc.layout.positions_m)
    assert [t.text for t in scene.entities[0].texts] == [str(i) for i in sc.layout.ids]

    ((name, amap),) = got["/json/p/x/a1/anchors"]
    assert name == "lumenpose.AnchorMap" and amap == doc
    assert set(ANCHOR_MAP_SCHEMA["required"]) <= set(amap)
    assert got["/json/p/x/a1/status"] == [("lumenpose.Status", {"agent": "a1"})]
    # lumenpose's own reader sees the raw channels only
    assert all(not k.startswith("/") for k, _, _ in read_log(log))


def _ns(stamp) -> int:
    return stamp.seconds * 10**9 + stamp.nanos


def test_every_output_stamps_a_pose_with_the_time_it_estimates(tmp_path, flight):
    """One time base: the raw POSE, the Foxglove pose and transform, the ROS 2 bag's
    header and the TUM file give each pose the same stamp (the records' clock; ns, TUM to
    the microsecond); MCAP's log time stays the receive time, and the log's metadata maps
    the agent's clock to it."""
    from mcap.reader import make_reader as reader_of
    from rosbags.highlevel import AnyReader

    from lumenpose.transport.ros2 import export_ros2_bag
    from lumenpose.transport.smooth import poses_to_traj

    sc, doc = flight
    log = tmp_path / "run.mcap"
    poses = _write(log, sc, doc)
    want = [round(p.t_s * 1e9) for p in poses]
    got = _decoded(log)
    assert [_ns(m.timestamp) for _, m in got["/foxglove/p/x/a1/pose"]] == want
    body = [m for _, m in got["/foxglove/p/x/a1/tf"] if m.child_frame_id == "a1"]
    assert [_ns(m.timestamp) for m in body] == want
    export_ros2_bag(log, tmp_path / "bag")
    with AnyReader([tmp_path / "bag"]) as bag:
        conns = [c for c in bag.connections if c.topic == "/lumenpose/a1/pose"]
        header = [bag.deserialize(raw, c.msgtype).header.stamp
                  for c, _, raw in bag.messages(connections=conns)]  # fmt: skip
    assert [h.sec * 10**9 + h.nanosec for h in header] == want
    tum = poses_to_traj(poses).to_tum(tmp_path / "live.tum")
    t_tum = [float(line.split()[0]) for line in tum.splitlines()]
    assert np.allclose(t_tum, np.array(want) * 1e-9, atol=1e-6, rtol=0)
    with open(log, "rb") as f:
        r = reader_of(f)
        (meta,) = [m for m in r.iter_metadata() if m.name == "lumenpose.clock"]
        log_times = [m.log_time for _, ch, m in r.iter_messages() if ch.topic == "p/x/a1/pose"]
    assert int(meta.metadata["a1.utc_minus_record_ns"]) == log_times[0] - want[0]
    assert min(log_times) > _T0_NS > max(want)  # log time: the receive time


def test_a_killed_recorders_log_is_recovered_for_any_reader(tmp_path, flight, capsys):
    sc, doc = flight
    log = tmp_path / "run.mcap"
    _write(log, sc, doc, chunk_size=2048)
    killed = tmp_path / "killed.mcap"  # what SIGKILL leaves: complete chunks, no summary
    killed.write_bytes(log.read_bytes()[: int(log.stat().st_size * 0.6)])
    with open(killed, "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())  # the default reader needs the footer

    assert main(["recover", str(killed)]) == 0
    rep = json.loads(capsys.readouterr().out)
    fixed = tmp_path / "killed-recovered.mcap"
    assert rep["out"] == str(fixed) and rep["truncated"] and rep["bytes_lost"] > 0
    got = _decoded(fixed)
    assert sum(map(len, got.values())) == rep["messages"] > 100
    assert len(got["p/x/a1/imu"]) == sum(k == "p/x/a1/imu" for k, _, _ in read_log(killed))
    assert got["/foxglove/p/x/a1/pose"][0][0] == "foxglove.PoseInFrame"
    assert main(["recover", str(killed), "--out", str(killed)]) == 2
    assert "is the log itself" in capsys.readouterr().err

    assert recover(log, tmp_path / "whole.mcap")["bytes_lost"] == 0


def test_info_says_what_a_log_holds(tmp_path, flight, capsys):
    sc, doc = flight
    log = tmp_path / "run.mcap"
    _write(log, sc, doc)
    assert main(["info", str(log)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info == log_info(log)
    assert info["prefixes"] == ["p/x"] and info["agents"] == ["a1"] and not info["truncated"]
    rows = {r["topic"]: r for r in info["channels"]}
    imu = rows["p/x/a1/imu"]
    n_imu = sum(type(r) is ImuSample for r in sc.records[:400])
    assert imu["messages"] == n_imu and imu["message_encoding"] == "lumenpose-binary"
    assert imu["schema"] == "lumenpose/imu/v1" and imu["rate_hz"] > 0
    pose = rows["/foxglove/p/x/a1/pose"]
    assert pose["schema"] == "foxglove.PoseInFrame" and pose["schema_encoding"] == "protobuf"
    assert rows["/json/p/x/a1/status"]["schema_encoding"] == "jsonschema"
    assert info["messages"] == sum(r["messages"] for r in info["channels"])
    (tmp_path / "x.mcap").write_text("no")
    assert main(["info", str(tmp_path / "x.mcap")]) == 2


def test_a_hostile_payload_costs_the_standard_channels_nothing(tmp_path, flight):
    sc, doc = flight
    log = tmp_path / "run.mcap"
    bad = [
        ("p/a1/anchors", codec.encode_json(codec.ANCHORS, {"sensor": "ccd"})),
        ("p/a1/anchors", codec.encode_json(codec.ANCHORS, {**doc, "anchors": [{"id": "x"}]})),
        ("p/a1/pose", b"LP\x01\x04" + b"\x00" * 10),
        ("p/a1/status", b"LP\x01\x05{not json"),
    ]
    with McapLogWriter(log) as w:
        for k, payload in bad:
            w.write(k, payload, _T0_NS)
        assert w._standard.skipped == len(bad)
    assert len(read_log(log)) == len(bad)  # the raw channels keep them
    assert not [c for c in log_info(log)["channels"] if c["topic"].startswith("/")]
