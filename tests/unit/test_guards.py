"""The node's guards on their own: plausible clocks, rate-limited logs, anchor-map checks."""

import logging
from dataclasses import replace

import numpy as np
import pytest
from agents import ccd_agent, psd_agent

from lumenpose.sensors.imu import ImuSpec
from lumenpose.transport.anchors import config_from_doc, map_doc, map_hash, new_session
from lumenpose.transport.clocks import AHEAD, BEHIND, NOT_FINITE, SourceClock
from lumenpose.transport.codec import DecodeError
from lumenpose.transport.ratelog import RateLimitedLog, TokenBucket


def test_one_implausible_time_is_refused_and_changes_nothing():
    c = SourceClock(max_lead_s=10.0, max_back_s=0.5, rebase_after=5)
    assert [c.check(t) for t in (1.0, 1.001, 0.7, 1.002)] == [None] * 4  # 0.3 s late: taken
    assert c.check(float("nan")) == NOT_FINITE and c.check(np.inf) == NOT_FINITE
    assert c.check(1e300) == AHEAD and c.check(0.0) == BEHIND and c.check(11.1) == AHEAD
    assert c.newest_s == 1.002 and c.rebases == 0
    assert c.check(11.0) is None  # 10 s ahead: the bound itself is plausible


def test_a_consistent_new_clock_becomes_the_time_base():
    c = SourceClock(max_lead_s=10.0, max_back_s=0.0, rebase_after=5)
    c.check(100.0)
    got = [c.check(0.001 * k) for k in range(1, 6)]  # a reboot: the clock starts again
    assert got == [BEHIND] * 4 + [None] and c.rebased and c.rebases == 1
    assert c.newest_s == 0.005 and c.check(0.006) is None and not c.rebased
    # refusals that are not in order among themselves never make a time base
    c = SourceClock(rebase_after=3)
    c.check(100.0)
    assert [c.check(t) for t in (0.0, 1e300, 0.1, 0.0, 0.2, 1e300)] == [
        BEHIND, AHEAD, BEHIND, BEHIND, BEHIND, AHEAD,
    ]  # fmt: skip
    assert c.rebases == 0 and c.newest_s == 100.0


def test_a_burst_of_old_records_is_no_new_clock_but_a_reboot_is():
    """Captured traffic replayed at once is thousands of old records in a row, in order, but
    within milliseconds and between live ones; a rebooted device's are alone on the link."""
    now = [0.0]
    c = SourceClock(max_back_s=2.0, rebase_after=50, rebase_s=0.5, clock=lambda: now[0])
    c.check(10.0)
    for k in range(5000):  # 5 s of 1 kHz records, 8 s old, delivered in 50 ms
        now[0] = 1e-5 * k
        assert c.check(2.0 + 1e-3 * k) == BEHIND
    assert c.check(10.001) is None and c.rebases == 0  # a live record: the streak is over
    for k in range(600):  # a reboot: the old clock is silent, the new one alone for 0.6 s
        now[0] = 1.0 + 1e-3 * k
        why = c.check(1e-3 * k)
        if why is None:
            break
    assert c.rebased and c.rebases == 1 and 0.5 <= now[0] - 1.0 < 0.51


def test_rate_limited_log_says_how_many_lines_it_held(caplog):
    now = [0.0]
    log = RateLimitedLog(logging.getLogger("lumenpose.test"), 1.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="lumenpose.test"):
        for k in range(1000):  # a flood: 1000 in 0.5 s, of two causes
            now[0] = 5e-4 * k
            log(logging.WARNING, "a" if k % 2 else "b", "bad %d", k)
        now[0] = 1.2
        log(logging.WARNING, "a", "bad %d", 1000)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["bad 0", "bad 1", "bad 1000 (and 499 more since the last)"]
    assert log.held == {"b": 499}


def _doc(**over):
    doc = map_doc(ccd_agent())
    return {**doc, **over}


def test_anchor_maps_are_checked_and_their_hash_ignores_the_session():
    doc = _doc()
    config_from_doc(doc)
    a, b = new_session(), new_session()
    assert a != b and map_hash({**doc, "session": a}) == map_hash({**doc, "session": b})
    moved = _doc(anchors=[{**e, "x": e["x"] + 1e-3} for e in doc["anchors"]])
    assert map_hash(moved) != map_hash(doc)
    far = _doc(anchors=[{**doc["anchors"][0], "z": 5000.0}])
    for bad, says in [
        (far, "beyond 1000 m"),
        (_doc(anchors=[{**doc["anchors"][0], "x": "1"}]), "must be numbers"),
        (_doc(anchors=[{**doc["anchors"][0], "x": float("nan")}]), "not finite"),
        (_doc(anchors=[{**doc["anchors"][0], "id": 0}]), "not an integer in 1"),
        (_doc(imu={**doc["imu"], "gyro_range_rad_s": -1.0}), "non-negative number"),
    ]:
        with pytest.raises(DecodeError, match=says):
            config_from_doc(bad)
    config_from_doc(far, room_half_size_m=6000.0)  # a bigger room, when configured


def test_the_map_carries_the_tuning_its_source_states_and_the_nodes_overrides_it():
    """A Crazyflie log's configuration (its IMU gaps, its lost and iterate sigmas) reaches
    a node through its map: the node's configuration is the publisher's, unless its own
    tuning says otherwise; a map's tuning is checked like a [tuning] table."""
    from dataclasses import replace

    from lumenpose.transport.configfile import Settings

    own = replace(ccd_agent(), imu_gap_s=0.1, lost_sigma_m=1.0, iterate_above_m=0.02)
    doc = map_doc(own)
    assert doc["tuning"] == {"imu_gap_s": 0.1, "lost_sigma_m": 1.0, "iterate_above_m": 0.02}
    assert "tuning" not in map_doc(ccd_agent())  # only what is not the default
    assert Settings().config(doc).tuning() == own.tuning()
    assert config_from_doc(doc, tuning={"lost_sigma_m": 0.3}).lost_sigma_m == 0.3
    for bad, says in [
        ({"lost_sigma_m": "1"}, r"tuning.lost_sigma_m = '1': must be a number"),
        ({"lost_sigmam": 1.0}, "tuning.lost_sigmam: not a tuning field"),
        ({"adapt_noise": 1}, "tuning.adapt_noise = 1: must be true or false"),
        ([1.0], "tuning must be a table"),
    ]:
        with pytest.raises(DecodeError, match=says):
            config_from_doc({**doc, "tuning": bad})


def _with_sensor(**over):
    """The map with its CCD sensor's entry changed."""
    doc = map_doc(ccd_agent())
    return {**doc, "sensors": [{**doc["sensors"][0], **over}]}


def test_the_map_carries_the_time_offset_and_whether_to_estimate_it():
    import json

    from lumenpose.transport.cli import build_parser
    from lumenpose.transport.configfile import ConfigError
    from lumenpose.transport.publisher import clock_from_args

    assert "time_offset_s" not in _doc()["sensors"][0]  # 0 and not estimated: nothing to say
    setup = config_from_doc(_doc()).sensor("ccd")
    assert setup.time_offset_s == 0.0 and not setup.estimate_time_offset
    args = build_parser().parse_args(
        ["simulate", "--time-offset-ms", "-4.5", "--estimate-time-offset"]
    )
    doc = map_doc(ccd_agent(**clock_from_args(args)))
    setup = config_from_doc(json.loads(json.dumps(doc))).sensor("ccd")
    assert setup.time_offset_s == pytest.approx(-4.5e-3, abs=1e-15) and setup.estimate_time_offset
    assert map_hash(doc) != map_hash(_doc())
    for bad, says in [
        (
            {"time_offset_s": 0.5},
            r"sensors\[0\]\.time_offset_s: must be a number of seconds within 0.1",
        ),
        ({"time_offset_s": "1"}, "within 0.1"),
        ({"estimate_time_offset": 1}, r"sensors\[0\]\.estimate_time_offset: must be true or false"),
    ]:
        with pytest.raises(DecodeError, match=says):
            config_from_doc(_with_sensor(**bad))
    with pytest.raises(ConfigError, match="beyond 100 ms"):
        clock_from_args(build_parser().parse_args(["simulate", "--time-offset-ms", "200"]))


def test_token_bucket_allows_its_burst_then_its_rate():
    now = [0.0]
    bucket = TokenBucket(10.0, burst=5, clock=lambda: now[0])
    assert [bucket.take() for _ in range(7)] == [True] * 5 + [False] * 2
    now[0] = 0.35  # 3.5 tokens back
    assert [bucket.take() for _ in range(5)] == [True] * 3 + [False] * 2
    now[0] = 100.0  # never more than the burst
    assert not bucket.take(6) and bucket.take(4) and bucket.take() and not bucket.take()


def test_the_map_carries_the_sensor_model_and_its_mounting(tmp_path, capsys):
    import json

    from scipy.spatial.transform import Rotation

    from lumenpose.sensors.agent import Mounting
    from lumenpose.sensors.lccd import LinearCcdSensor
    from lumenpose.sensors.psd import PsdCamera
    from lumenpose.transport.anchors import load_sensor_model
    from lumenpose.transport.cli import main

    R = Rotation.from_euler("xyz", [3, -7, 40], degrees=True).as_matrix()
    ccd = LinearCcdSensor.paper(pixel_pitch_m=1e-5)
    doc = map_doc(ccd_agent(spec=ccd, mounting=Mounting(R, [0.05, 0.0, -0.02])))
    m = config_from_doc(json.loads(json.dumps(doc))).sensor("ccd")  # as it travels
    assert np.allclose(m.mounting.R, R, atol=1e-15) and m.mounting.t_m[0] == 0.05
    assert [u.pixel_pitch_m for u in m.spec.units] == [1e-5] * 4
    assert np.array_equal(m.spec.units[2].lens_a, ccd.units[2].lens_a)
    assert map_hash(doc) != map_hash(_doc())  # a different sensor is a different map
    cam = PsdCamera.paper(k1=-0.02, p2=1e-4, focal_length_m=7.1e-3)
    pdoc = map_doc(psd_agent(spec=cam))
    assert config_from_doc(pdoc).psd_camera == cam
    assert config_from_doc(pdoc).sensor("psd").mounting.is_identity  # none: identity
    # by roll, pitch and yaw as a hand-written file gives it: the same rotation
    rpy = _with_sensor(body_T_sensor={"rpy_deg": [3, -7, 40], "t_m": [0.05, 0, -0.02]})
    assert np.allclose(config_from_doc(rpy).sensor("ccd").mounting.R, R, atol=1e-12)
    bt = doc["sensors"][0]["body_T_sensor"]
    pspec = pdoc["sensors"][0]["spec"]
    for bad, says in [
        (_with_sensor(body_T_sensor={**bt, "q_wxyz": [1.0, 0.1, 0.0, 0.0]}),
         r"sensors\[0\]\.body_T_sensor\.q_wxyz: must be a unit quaternion"),
        (_with_sensor(body_T_sensor={**bt, "t_m": [0.0, 0.0, 50.0]}), "within 10"),
        (_with_sensor(body_T_sensor={**bt, "rpy_deg": [0, 0, 0]}), "q_wxyz or rpy_deg"),
        ({**pdoc, "sensors": [{"kind": "psd", "spec": {**pspec, "focal_length_m": -1.0}}]},
         "positive"),
        (_with_sensor(spec={"units": doc["sensors"][0]["spec"]["units"][:2]}), "at least 3"),
    ]:  # fmt: skip
        with pytest.raises(DecodeError, match=says):
            config_from_doc(bad)

    f = tmp_path / "psd.json"
    f.write_text(json.dumps({"psd_camera": pspec}))
    assert load_sensor_model(f, "psd") == cam
    with pytest.raises(DecodeError, match="psd.json: not a sensor model"):
        load_sensor_model(f, "ccd")
    # the mounting from a TOML config, as on the command line: a list of numbers
    toml = tmp_path / "c.toml"
    toml.write_text("[device-frames]\nbody_t_sensor = [0.1, 0, 0]\nduration = 0.2\n")
    out = tmp_path / "f.lpf"
    assert main(["device-frames", "--config", str(toml), str(out)]) == 0
    toml.write_text("[device-frames]\nbody_t_sensor = [0.1, 0]\n")
    assert main(["device-frames", "--config", str(toml), str(out)]) == 2
    assert "must be a list of 3 numbers" in capsys.readouterr().err


def test_an_imu_spec_comes_by_name_or_from_a_file(tmp_path, capsys):
    import json
    from dataclasses import asdict

    from lumenpose.transport.anchors import load_imu
    from lumenpose.transport.cli import main

    assert load_imu("adis16470") == ImuSpec.adis16470()
    mine = {**asdict(ImuSpec.bmi088()), "name": "mine", "gyro_noise_rad_s_rthz": 1e-4}
    f = tmp_path / "imu.json"
    f.write_text(json.dumps(mine))
    assert load_imu(str(f)).gyro_noise_rad_s_rthz == 1e-4
    f.write_text(json.dumps({**mine, "accel_noise_m_s2_rthz": -1}))
    with pytest.raises(DecodeError, match="imu.json: not an IMU spec"):
        load_imu(str(f))
    frames = tmp_path / "none.lpf"
    assert main(["publish-device", "--source", f"file:{frames}", "--imu", str(f)]) == 2
    assert "imu.json: not an IMU spec" in capsys.readouterr().err


def test_the_map_carries_a_filtered_imus_lag():
    """``imu_lag_s`` (a Crazyflie's firmware filters) reaches the fusion configuration
    through JSON; absent, no lag; out of [0, 0.1] s or not a number: refused, naming it."""
    import json

    assert "imu_lag_s" not in _doc()
    assert config_from_doc(_doc()).imu_lag_accel_s == 0.0
    doc = map_doc(replace(ccd_agent(), imu_lag_gyro_s=2.8e-3, imu_lag_accel_s=7.5e-3))
    cfg = config_from_doc(json.loads(json.dumps(doc)))
    assert (cfg.imu_lag_gyro_s, cfg.imu_lag_accel_s) == (2.8e-3, 7.5e-3)
    for bad, says in [
        ({"gyro": -1e-3}, "imu_lag_s.gyro"),
        ({"accel": 0.5}, "imu_lag_s.accel"),
        ({"accel": "7"}, r"in \[0, 0.1\]"),
        ({"gyro": True}, "imu_lag_s.gyro"),
    ]:
        with pytest.raises(DecodeError, match=says):
            config_from_doc(_doc(imu_lag_s=bad))
