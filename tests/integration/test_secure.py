"""``--zenoh-config`` end to end: TLS with mutual authentication and an access-control list,
certificates made in the test, real ``fuse`` and ``simulate`` processes on loopback.

The node listens on ``tls/127.0.0.1``; everyone else is a client that connects to it. Its
ACL lets only the sensor's identity put records and maps on ``<agent>/imu|ccd|psd|anchors``
and nobody but the node put on ``<agent>/pose``."""

import json

import numpy as np
import pytest
import zenoh
from certs import make_pki
from procs import DEADLINE_S, free_port, wait_done, wait_until

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.session import open_session, wait_for_nodes


def _zenoh_file(folder, cn, endpoint, mode="client", acl=None):
    """A zenoh JSON5 file for identity ``cn`` (None: no certificate) at ``endpoint``."""
    tls = {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True}
    if cn is not None:
        for side in ("listen", "connect"):
            tls[f"{side}_private_key"] = str(folder / f"{cn}.key")
            tls[f"{side}_certificate"] = str(folder / f"{cn}.pem")
    conf = {"mode": mode, "transport": {"link": {"tls": tls}}}
    conf["listen" if mode == "peer" else "connect"] = {"endpoints": [endpoint]}
    if acl is not None:
        conf["access_control"] = acl
    path = folder / f"{cn or 'anonymous'}.json5"
    path.write_text(json.dumps(conf, indent=1))
    return str(path)


def _acl(prefix: str) -> dict:
    def deny(rule_id, kinds):
        return {
            "id": rule_id,
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "deny",
            "key_exprs": [f"{prefix}/*/{k}" for k in kinds],
        }

    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [deny("records", ("imu", "ccd", "psd", "anchors")), deny("poses", ("pose",))],
        "subjects": [
            {"id": "not the sensor", "cert_common_names": ["intruder", "viewer"]},
            {"id": "not the node", "cert_common_names": ["sensor", "intruder", "viewer"]},
        ],
        "policies": [
            {"rules": ["records"], "subjects": ["not the sensor"]},
            {"rules": ["poses"], "subjects": ["not the node"]},
        ],
    }


@pytest.mark.long  # ~14 s of CPU: make test-long (make test stays in 4 min)
def test_tls_mtls_and_acl_let_only_the_sensor_feed_and_only_the_node_pose(net, tmp_path):
    make_pki(tmp_path, ["node", "sensor", "intruder", "viewer"])
    hub = f"tls/127.0.0.1:{free_port()}"
    node_cfg = _zenoh_file(tmp_path, "node", hub, mode="peer", acl=_acl(net.prefix))
    fuse = net.spawn("fuse", "--zenoh-config", node_cfg, "--prefix", net.prefix, "--max-s", "300")
    sc = simulate(preset("hover", "ccd", 5.0), 1)
    shifted = map_doc(FusionConfig.from_scenario(sc))
    shifted["anchors"] = [{**e, "x": e["x"] + 0.5} for e in shifted["anchors"]]
    fake = codec.PoseMsg(1.0, np.full(3, 99.0), np.array([1.0, 0, 0, 0]), np.zeros(3), np.eye(6))
    poses, statuses = [], []

    def viewer_open():
        try:
            return open_session(zenoh_config=_zenoh_file(tmp_path, "viewer", hub))
        except zenoh.ZError:  # the node is not listening yet
            return None

    with (
        wait_until(viewer_open, "the viewer connected to the node") as viewer,
        open_session(zenoh_config=_zenoh_file(tmp_path, "intruder", hub)) as intruder,
    ):
        viewer.declare_subscriber(
            f"{net.prefix}/a1/pose",
            lambda m: poses.extend(codec.poses_of(codec.decode(m.payload.to_bytes()))),
        )
        viewer.declare_subscriber(
            f"{net.prefix}/a1/status",
            lambda m: statuses.append(codec.decode(m.payload.to_bytes())),
        )
        assert wait_for_nodes(viewer, net.prefix, {"fuse": 1}, DEADLINE_S)
        # the intruder's map, records and poses come first: none may reach the node or viewer
        intruder.put(f"{net.prefix}/a1/anchors", codec.encode_json(codec.ANCHORS, shifted))
        for r in sc.records[:200]:
            kind = "imu" if type(r).__name__ == "ImuSample" else "ccd"
            intruder.put(f"{net.prefix}/a1/{kind}", codec.encode(r))
        intruder.put(f"{net.prefix}/a1/pose", codec.encode(fake))
        with pytest.raises(zenoh.ZError):  # no certificate: no connection at all
            open_session(zenoh_config=_zenoh_file(tmp_path, None, hub))
        sensor_cfg = _zenoh_file(tmp_path, "sensor", hub)
        pub = net.spawn(
            "simulate", "--agent", "a1", "--scenario", "hover", "--duration", "5",
            "--seed", "1", "--zenoh-config", sensor_cfg, "--prefix", net.prefix,
        )  # fmt: skip
        assert wait_done(pub, DEADLINE_S) == 0
        n = len(sc.records)
        wait_until(lambda: statuses and statuses[-1]["received"] == n, "the node received all")
        intruder.put(f"{net.prefix}/a1/pose", codec.encode(fake))
    fuse.terminate()
    wait_done(fuse, 10)
    st = statuses[-1]
    assert st["initialized"] and st["map_conflicts"] == 0 and st["refused_payloads"] == 0
    assert st["received"] == n  # exactly the sensor's records: none of the intruder's
    assert len(poses) > 3000 and not any(np.allclose(p.p_m, 99.0) for p in poses)
    err = [np.linalg.norm(p.p_m - sc.truth_at(p.t_s)[1]) for p in poses if p.t_s > 3.0]
    assert np.sqrt(np.mean(np.square(err))) < 2e-3  # on the sensor's map, not the shifted one
