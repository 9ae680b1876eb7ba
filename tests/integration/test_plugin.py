"""A sensor kind from outside the package flows through every process with no other change.

``tests/plugins`` holds a toy altimeter (``toy_altimeter.py``) and the metadata of a
distribution that lists it in the ``lumenpose.sensors`` entry-point group; with that folder
on ``PYTHONPATH`` every ``lumenpose`` process loads it: the simulated publisher carries it
beside a CCD unit (``--with-sensor altimeter``), the node fuses it, the recorder logs it,
``smooth`` smooths it.
"""

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from procs import DEADLINE_S, wait_done, wait_until

from lumenpose.transport import codec
from lumenpose.transport.logs import read_log

PLUGINS = Path(__file__).resolve().parents[1] / "plugins"


@pytest.fixture
def plugin_env(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(PLUGINS))


@pytest.mark.long  # four processes for ~20 s: make test-long (CI runs it)
def test_a_plugin_sensor_flows_from_publisher_through_node_to_log_and_smooth(
    net, tmp_path, plugin_env
):
    log = tmp_path / "run.mcap"
    rec = net.spawn("record", str(log), *net.flags(listen=True), "--max-s", "120")
    net.listening()
    fuse = net.spawn("fuse", *net.flags(), "--max-s", "300")
    statuses = []
    with net.session() as s:
        s.declare_subscriber(
            f"{net.prefix}/a1/status", lambda m: statuses.append(codec.decode(m.payload.to_bytes()))
        )
        net.wait_ready(s, {"fuse": 1, "record": 1})
        pub = net.spawn(
            "simulate", "--agent", "a1", "--sensor", "ccd", "--scenario", "walk",
            "--duration", "4", "--startup-s", "2.0", "--imu-batch", "10",
            "--with-sensor", "altimeter", *net.flags(),
        )  # fmt: skip
        assert wait_done(pub, DEADLINE_S) == 0
        wait_until(lambda: statuses and statuses[-1].get("altimeter", 0) >= 190,
                   "the node fused the altimeter's readings")  # fmt: skip
        fuse.send_signal(signal.SIGTERM)
        wait_done(fuse, 10)
    rec.send_signal(signal.SIGTERM)
    assert wait_done(rec, 10) == 0
    last = statuses[-1]
    assert last["refused_payloads"] == 0 and last["refused_records"] == 0
    assert 190 <= last["altimeter"] <= 200  # 4 s at 50 Hz: all but the start-up window
    assert last["initialized"] and last["ccd"] > 0
    keys = [k for k, _, _ in read_log(log)]
    assert keys.count(f"{net.prefix}/a1/altimeter") == 200  # the recorder lost none
    out = subprocess.run(
        [sys.executable, "-m", "lumenpose.transport.cli", "smooth", str(log),
         "--out", str(tmp_path / "out"), "--no-plot"],
        capture_output=True, text=True, timeout=DEADLINE_S, check=True,
    ).stdout  # fmt: skip
    a = json.loads(out)["agents"]["a1"]
    assert a["readings"]["altimeter"] == 200 and a["left_out"]["refused"] == 0
    assert a["batch"]["pos_rmse_mm"] < 3.0


def test_the_sensors_command_lists_the_plugin_beside_the_built_in_kinds(plugin_env):
    out = subprocess.run([sys.executable, "-m", "lumenpose.transport.cli", "sensors"],
                         capture_output=True, text=True, timeout=60, check=True).stdout  # fmt: skip
    names = [line.split()[0] for line in out.splitlines()]
    assert names == ["ccd", "psd", "lighthouse", "uwb", "altimeter"]
    assert "toy altimeter" in out and "no estimator model" not in out
