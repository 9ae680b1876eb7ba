"""Old logs stay readable: the wire-version policy (docs/design.md: Wire versions).

``tests/fixtures/logs/wire-v<N>.mcap`` is a log as the recorder wrote it when wire version
N was current (``tests/fixtures/make_logs.py``; committed, never rewritten). After every
change to the wire each must still decode payload by payload to the same bytes, smooth
and export; a new version needs its own fixture beside the old ones."""

from pathlib import Path

import numpy as np
import pytest

from lumenpose.fusion.results import read_tum
from lumenpose.transport import codec
from lumenpose.transport.anchors import config_from_doc
from lumenpose.transport.logs import read_log
from lumenpose.transport.smooth import records_from_log, smooth_log, truth_fn

LOGS = sorted((Path(__file__).resolve().parents[1] / "fixtures" / "logs").glob("wire-v*.mcap"))


def test_every_wire_version_up_to_this_one_has_its_fixture_log():
    have = {int(p.stem.removeprefix("wire-v")) for p in LOGS}
    assert have == set(range(1, codec.VERSION + 1))


@pytest.mark.long  # ~10 s of CPU: make test-long (make test stays in 4 min)
@pytest.mark.parametrize("log", LOGS, ids=lambda p: p.stem)
def test_an_old_log_decodes_to_the_same_bytes_smooths_and_exports(log, tmp_path):
    contents = read_log(log)
    assert contents.bytes_lost == 0 and len(contents) > 2000
    version = int(log.stem.removeprefix("wire-v"))
    for key, payload, _ in contents:
        msg = codec.decode(payload)
        assert payload[2] == version, key
        if codec.peek_type(payload) not in (codec.STATUS, codec.ANCHORS):  # the same body
            again = codec.encode(msg)
            assert again[3:] == payload[3:] and again[:2] == payload[:2], key
    agents = records_from_log(contents)
    assert set(agents) == {"ccd1", "lh1"} and all(a["refused"] == 0 for a in agents.values())
    cfg = config_from_doc(agents["ccd1"]["anchors"])  # a version-1 map upgraded as it is read
    assert cfg.kinds == ("ccd", "uwb") and config_from_doc(agents["lh1"]["anchors"]).lighthouse
    lever = cfg.sensor("uwb").mounting.t_m
    assert np.array_equal(lever, [0.0, 0.0, 0.0] if version == 1 else [0.03, -0.02, 0.05])
    rep = smooth_log(log, tmp_path / "out", plot=False)
    for name, entry in rep["agents"].items():  # the smoothed states against the log's truth
        assert entry["left_out"]["refused"] == 0, name
        tf, t_truth = truth_fn(agents[name]["truth"])
        t, p, _ = read_tum(entry["states_tum"])
        keep = (t > 0.3) & (t < t_truth[-1])
        err = [np.linalg.norm(p_k - tf(t_k)[1]) for t_k, p_k in zip(t[keep], p[keep], strict=True)]
        assert len(err) > 100 and np.sqrt(np.mean(np.square(err))) < 1e-3, name  # a hover
    assert rep["agents"]["ccd1"]["readings"]["uwb"] == 200  # 2 s of ranges at 100 Hz
    from rosbags.highlevel import AnyReader

    from lumenpose.transport.ros2 import export_ros2_bag

    export_ros2_bag(log, tmp_path / "bag")
    with AnyReader([tmp_path / "bag"]) as bag:
        topics = {c.topic for c in bag.connections}
    assert {"/lumenpose/ccd1/odom", "/lumenpose/lh1/odom"} <= topics
