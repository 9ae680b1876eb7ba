"""Configuration files: one schema for the site file, the calibration and the map; the order
of precedence defaults < --config < --calibration < flags (docs/configuration.md)."""

import json
from pathlib import Path

import numpy as np
import pytest
from agents import ccd_agent

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.layouts import ccd_paper_layout
from lumenpose.sensors.uwb import UwbSystem
from lumenpose.transport.anchors import agent_doc, config_from_doc
from lumenpose.transport.cli import main, parse
from lumenpose.transport.configfile import ConfigError, Settings, dumps, from_args, overlay
from lumenpose.transport.device import device_config

SITE = Path(__file__).resolve().parents[2] / "examples" / "site.toml"


def _two_sensor_agent() -> FusionConfig:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg yaw
    ccd = ccd_agent(mounting=Mounting(R, [0.0, 0.0, 0.05]), time_offset_s=-2e-3,
                    estimate_time_offset=True)  # fmt: skip
    tag = SensorSetup("uwb", UwbSystem.loco(bias_m=0.05), Mounting(t_m=[0.03, -0.02, 0.05]),
                      noise_scale=2.0)  # fmt: skip
    return FusionConfig(ccd.layout, ccd.imu, (*ccd.sensors, tag), gate_probability=0.99)


def _same_agent(a: FusionConfig, b: FusionConfig) -> None:
    assert a.kinds == b.kinds and a.imu == b.imu and a.imu_semantics == b.imu_semantics
    assert np.array_equal(a.layout.positions_m, b.layout.positions_m)
    for s, t in zip(a.sensors, b.sensors, strict=True):
        assert np.allclose(s.mounting.R, t.mounting.R, atol=1e-15)
        assert np.array_equal(s.mounting.t_m, t.mounting.t_m)
        assert (s.time_offset_s, s.estimate_time_offset, s.noise_scale) == (
            t.time_offset_s, t.estimate_time_offset, t.noise_scale)  # fmt: skip
    assert (
        a.sensor("ccd").spec.units[1].lens_a.tolist()
        == b.sensor("ccd").spec.units[1].lens_a.tolist()
    )
    ua, ub = a.sensor("uwb").spec, b.sensor("uwb").spec
    assert np.array_equal(ua.anchors.positions_m, ub.anchors.positions_m) and ua.bias_m == ub.bias_m


def test_an_agent_with_two_sensors_round_trips_through_json_and_toml(tmp_path):
    cfg = _two_sensor_agent()
    doc = agent_doc(cfg)
    _same_agent(config_from_doc(json.loads(json.dumps(doc))), cfg)  # the map, as it travels
    f = tmp_path / "agent.toml"
    f.write_text(dumps(doc, cfg.tuning()))  # a file, as calibrate writes one
    back = Settings.load(str(f)).config()
    _same_agent(back, cfg)
    assert back.tuning() == cfg.tuning() and back.gate_probability == 0.99


def test_the_example_site_file_describes_a_ccd_unit_and_a_uwb_tag():
    cfg = Settings.load(str(SITE)).config()
    ccd, uwb = cfg.sensors
    assert cfg.kinds == ("ccd", "uwb") and len(cfg.layout) == 5
    assert np.allclose(ccd.mounting.R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # yaw 90
    assert ccd.estimate_time_offset and cfg.offset_estimated is ccd
    assert uwb.noise_scale == 1.5 and uwb.mounting.t_m.tolist() == [0.03, -0.02, 0.05]
    assert len(uwb.spec.anchors) == 8 and cfg.gate_probability == 0.999
    assert parse(["fuse", "--config", str(SITE)]).max_agents == 8  # and a flag default


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_errors_name_the_file_and_the_field(tmp_path, capsys):
    def refused(text, says, calibration=None):
        f = _write(tmp_path / "c.toml", text)
        with pytest.raises(ConfigError, match=says):
            Settings.load(f, calibration).config()

    site = SITE.read_text()
    refused(
        "[tuning]\ngate_probabilty = 0.9\n",
        r"c.toml: tuning.gate_probabilty: not a tuning field \(did you mean 'gate_pro",
    )
    refused("[tuning]\nnoise_window = 2.5\n", r"tuning.noise_window = 2.5: must be an integer")
    refused("[tuning]\nadapt_noise = 1\n", "must be true or false")
    refused(
        site.replace("t_m = [0.0, 0.0, 0.05]", "t_m = [0.0, 0.05]"),
        r"c.toml: sensors\[0\]\.body_T_sensor\.t_m: t_m must be a list of 3",
    )
    two = '[agent]\nimu = "bmi088"\nanchors = []\n' + '[[agent.sensors]]\nkind = "ccd"\n' * 2
    refused(two, r"c.toml: sensors\[1\]: a second ccd sensor \(sensors\[0\]\)")
    refused(site.replace("noise_scale = 1.5", "noise_scale = 0.5"), r"sensors\[1\]\.noise_scale")
    refused(site.replace("bias_m = 0.0", "bias_mm = 0.0"),
            r"sensors\[1\]\.spec: unknown field\(s\) bias_mm")  # fmt: skip
    refused("[agent]\nimu = 'bmi088'\nanchors = []\n", "c.toml: missing field 'sensors'")
    refused("[agent]\nimu = 'bmi088'\nanchors = []\nsensors = []\n", "sensors: must be a non-empty")
    cal = _write(tmp_path / "cal.toml", "[agent]\n[[agent.sensors]]\nkind = 'psd'\n")
    refused(site, r"cal.toml: agent.sensors\[0\]: kind 'psd' is not in the configuration", cal)
    cal = _write(tmp_path / "cal.toml", "[agent]\nanchors = [{id = 99, x = 0, y = 0, z = 3}]\n")
    refused(site, r"cal.toml: agent.anchors\[0\]: id 99 is not in the configuration", cal)
    with pytest.raises(
        ConfigError,
        match=r"cal.toml: a calibration holds \[agent\], \[agents.<name>\] and \[tuning\] only",
    ):
        Settings.load(None, _write(tmp_path / "cal.toml", "[fuse]\nmax-agents = 2\n"))
    # at the command line: one line naming the file and the field, exit 2
    bad = _write(tmp_path / "bad.toml", site.replace('kind = "uwb"', 'kind = "sonar"'))
    frames = tmp_path / "none.lpf"
    assert main(["publish-device", "--config", bad, "--source", f"file:{frames}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.toml" in err and "sensors[1].kind: unknown sensor kind 'sonar'" in err
    assert len(err.splitlines()) == 1
    pinned = tmp_path / "map.json"
    pinned.write_text(json.dumps(agent_doc(ccd_agent())))
    assert main(["fuse", "--config", str(SITE), "--anchors", str(pinned), "--max-s", "0.1"]) == 2
    assert "give one map" in capsys.readouterr().err


def test_a_calibration_overlays_anchors_by_id_and_sensors_by_kind():
    base = agent_doc(_two_sensor_agent())
    over = {
        "anchors": [{"id": 5, "z": 2.75}],
        "sensors": [{"kind": "uwb", "body_T_sensor": {"t_m": [0.0, 0.0, 0.1]}},
                    {"kind": "ccd", "time_offset_s": -1e-3}],
        "imu": {"gyro_noise_rad_s_rthz": 2e-4},
    }  # fmt: skip
    cfg = config_from_doc(overlay(base, over))
    assert (
        cfg.layout.position(5)[2] == 2.75 and cfg.layout.position(5)[0] == base["anchors"][4]["x"]
    )
    assert cfg.layout.position(6)[2] == base["anchors"][5]["z"]  # the others as they were
    assert cfg.sensor("uwb").mounting.t_m.tolist() == [0.0, 0.0, 0.1]
    assert cfg.sensor("uwb").noise_scale == 2.0  # the fields not given: the base's
    assert cfg.sensor("ccd").time_offset_s == -1e-3 and cfg.sensor("ccd").estimate_time_offset
    assert cfg.imu.gyro_noise_rad_s_rthz == 2e-4 and cfg.imu.accel_noise_m_s2_rthz > 0
    assert overlay(base, None) is base


def test_precedence_defaults_then_config_then_calibration_then_flags(tmp_path):
    """The main sensor's time offset and mounting and the tuning, stated at every level:
    each level wins over the ones before it, and only where it says something."""
    site = tmp_path / "site.toml"
    cal = tmp_path / "cal.toml"

    def agent(argv, site_text, cal_text=None):
        site.write_text(site_text)
        line = ["publish-device", "--config", str(site), "--source", "file:x", *argv]
        if cal_text is not None:
            cal.write_text(cal_text)
            line += ["--calibration", str(cal)]
        return device_config(*from_args(parse(line)))

    base = ('[agent]\nimu = "bmi088"\nanchors = ' + _toml_anchors() + "\n"
            '[[agent.sensors]]\nkind = "ccd"\ntime_offset_s = 0.001\n'
            '[agent.sensors.body_T_sensor]\nrpy_deg = [0, 0, 90]\nt_m = [0.1, 0, 0]\n'
            '[tuning]\ngate_probability = 0.99\n')  # fmt: skip
    flag_key = "[publish-device]\ntime-offset-ms = 2.0\n"
    calib = ("[agent]\n[[agent.sensors]]\nkind = \"ccd\"\ntime_offset_s = 0.003\n"
             "[agent.sensors.body_T_sensor]\nt_m = [0.2, 0, 0]\n"
             "[tuning]\ngate_probability = 0.995\n")  # fmt: skip

    def td(cfg):
        return cfg.sensor("ccd").time_offset_s

    default = agent([], "")  # no [agent]: the paper's CCD room, a BMI088, no offset
    assert td(default) == 0.0 and default.gate_probability == FusionConfig.gate_probability
    assert len(default.layout) == len(ccd_paper_layout())
    got = agent([], base)
    assert td(got) == 1e-3 and got.gate_probability == 0.99  # the site file
    assert td(agent([], base + flag_key)) == 2e-3  # its flag key: still --config
    got = agent([], base + flag_key, calib)
    assert td(got) == 3e-3 and got.gate_probability == 0.995  # the calibration over both
    m = got.sensor("ccd").mounting
    assert m.t_m.tolist() == [0.2, 0.0, 0.0] and np.allclose(m.R @ [1, 0, 0], [0, 1, 0])
    got = agent(["--time-offset-ms", "4", "--body-t-sensor", "0.3", "0", "0"], base + flag_key,
                calib)  # fmt: skip
    assert td(got) == 4e-3 and got.sensor("ccd").mounting.t_m.tolist() == [0.3, 0.0, 0.0]
    assert np.allclose(got.sensor("ccd").mounting.R @ [1, 0, 0], [0, 1, 0])  # rotation kept
    assert agent(["--sensor", "psd"], base).kinds == ("psd",)  # another kind: its defaults


def _toml_anchors() -> str:
    return "[" + ", ".join(f"{{id = {e['id']}, x = {e['x']}, y = {e['y']}, z = {e['z']}}}"
                           for e in ccd_paper_layout().entries()) + "]"  # fmt: skip


@pytest.mark.long
def test_smooth_takes_a_calibration_over_the_logs_map(tmp_path):
    """The room moved 2 cm by a calibration for one agent (``[agents.ccd1]``): the log's
    map is overlaid (the batch's states move), the other agent's is not; a calibration
    that does not fit the map is refused naming it."""
    from lumenpose.fusion.results import read_tum
    from lumenpose.transport.smooth import smooth_log

    log = Path(__file__).resolve().parents[1] / "fixtures" / "logs" / "wire-v2.mcap"

    def states(settings=None):
        rep = smooth_log(log, tmp_path / "out", plot=False, settings=settings)["agents"]
        return {k: read_tum(e["states_tum"])[1] for k, e in rep.items()}

    before = states()
    shifted = ", ".join(f"{{id = {e['id']}, x = {e['x'] + 0.02}}}"
                        for e in ccd_paper_layout().entries())  # fmt: skip
    cal = _write(tmp_path / "cal.toml", f"[agents.ccd1]\nanchors = [{shifted}]\n")
    after = states(Settings.load(None, cal))
    shift = after["ccd1"] - before["ccd1"]  # the room moved 2 cm along x: so did the agent
    assert np.allclose(shift, [0.02, 0.0, 0.0], atol=2e-4)
    assert np.array_equal(after["lh1"], before["lh1"])
    cal = _write(tmp_path / "cal.toml", "[agent]\nanchors = [{id = 15, x = 2.0}]\n")
    with pytest.raises(ConfigError, match=r"cal.toml: agent.anchors\[0\]: id 15 is not in"):
        states(Settings.load(None, cal))  # lh1's map has no anchor 15
