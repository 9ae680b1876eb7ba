"""The sensor registry: every layer reads the kinds from it, and the layers stay apart."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from agents import ccd_agent

from lumenpose.fusion.models import models_for
from lumenpose.fusion.models.registry import model_classes
from lumenpose.sensors import registry
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.records import CcdDetection
from lumenpose.sensors.uwb import UwbRange, UwbSystem
from lumenpose.transport import codec
from lumenpose.transport.anchors import config_from_doc, map_doc
from lumenpose.transport.topics import record_kinds

_LAYERS = """
import importlib, pkgutil, sys
def loaded():
    return sorted(m for m in sys.modules if m.startswith(("lumenpose.fusion",
                                                          "lumenpose.transport")))
for layer in ("sensors", "fusion"):
    pkg = importlib.import_module(f"lumenpose.{layer}")
    for m in pkgutil.walk_packages(pkg.__path__, f"lumenpose.{layer}."):
        importlib.import_module(m.name)
    if layer == "sensors":
        from lumenpose.sensors import registry
        registry.load()
    print(" ".join(loaded()))
"""


def test_sensors_import_neither_fusion_nor_transport_and_fusion_not_transport():
    out = subprocess.run([sys.executable, "-c", _LAYERS], capture_output=True, text=True,
                         timeout=120, check=True).stdout.split("\n")  # fmt: skip
    after_sensors, after_fusion = set(out[0].split()), set(out[1].split())
    assert after_sensors == set()
    assert after_fusion and not any(m.startswith("lumenpose.transport") for m in after_fusion)


def test_a_node_and_the_cli_do_not_import_scipy_stats():
    """~0.9 s of import in every process for what fusion.chi2 gives from scipy.special."""
    code = ("import sys, lumenpose.transport.fusion_node, lumenpose.transport.cli, "
            "lumenpose.transport.plots; print('scipy.stats' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout  # fmt: skip
    assert out.strip() == "False"


def test_chi2_is_scipy_stats_chi2():
    from scipy import stats

    from lumenpose.fusion import chi2

    q, m = np.array([1e-6, 0.025, 0.5, 0.975, 0.999999]), np.array([1e-3, 0.5, 2.0, 9.0, 60.0])
    for dof in (1, 2, 3, 6, 15, 600):
        assert np.allclose(chi2.ppf(q, dof), stats.chi2.ppf(q, dof), rtol=1e-12, atol=0)
        assert np.allclose(chi2.pdf(m, dof), stats.chi2.pdf(m, dof), rtol=1e-10, atol=1e-300)
    # the noise adaptation's consistency constants, written out, are the integrals
    # c_d = E[w m] / d, m ~ chi2(d), w = (nu + d) / (nu + m)
    from scipy import integrate

    from lumenpose.fusion import adaptive

    def c_d(d: int, nu: float = adaptive.NU) -> float:
        f = lambda m: (nu + d) * m / (nu + m) * chi2.pdf(m, d)  # noqa: E731
        return integrate.quad(f, 0.0, np.inf)[0] / d

    assert adaptive._C_D[1:] == pytest.approx([c_d(1), c_d(2)], rel=1e-14)


def test_every_kind_has_one_name_type_and_wire_id_and_an_estimator_model():
    kinds = registry.kinds()
    assert [k.name for k in kinds][:4] == ["ccd", "psd", "lighthouse", "uwb"]
    for field in ("name", "record_type", "wire_id"):
        values = [getattr(k, field) for k in kinds]
        assert len(set(values)) == len(values), field
    assert {k.wire_id for k in kinds}.isdisjoint(codec.CORE_TYPE_NAMES)
    assert [c.kind for c in model_classes()] == [k.name for k in kinds]
    assert record_kinds() == ("imu", *registry.names())
    assert registry.of_record(UwbRange(0.0, 1, 2.0)).name == "uwb"
    assert codec.type_name(codec.SWEEP) == "sweep" and codec.encoding_schema(12) == (
        "lumenpose/uwb/v1"
    )


def test_register_refuses_a_taken_name_type_or_wire_id():
    ccd = registry.get("ccd")
    new = registry.SensorKind("other", type("Other", (), {}), ccd.wire_id, ccd.encode, ccd.decode)
    with pytest.raises(InputError, match="wire id is taken by kind 'ccd'"):
        registry.register(new)
    with pytest.raises(InputError, match="record type is taken"):
        registry.register(registry.SensorKind("other", CcdDetection, 200, ccd.encode, ccd.decode))
    with pytest.raises(InputError, match="unknown sensor kind 'nope'.*known: ccd, psd"):
        registry.get("nope")
    with pytest.raises(InputError, match="without '/'"):
        registry.SensorKind("raw/x", object, 201, ccd.encode, ccd.decode)
    assert registry.of_wire(200) is None and "other" not in registry.names()


def test_uwb_range_on_the_wire_and_its_refusals():
    r = UwbRange(12.5, 3, 4.25, 0.12)
    back = codec.decode(codec.encode(r))
    assert (back.t_s, back.anchor_id, back.range_m, back.sigma_m) == (12.5, 3, 4.25, 0.12)
    payload = codec.encode(r)
    assert len(payload) == 4 + 28
    with pytest.raises(codec.DecodeError, match="^uwb: body is 27 bytes, expected 28"):
        codec.decode(payload[:-1])
    bad = bytearray(payload)
    bad[-8:] = np.float64(-1.0).tobytes()  # sigma
    with pytest.raises(codec.DecodeError, match="^uwb: sigma_m must be positive"):
        codec.decode(bytes(bad))
    bad[-16:-8] = np.float64(np.nan).tobytes()  # range
    with pytest.raises(codec.DecodeError, match="^uwb: range_m"):
        codec.decode(bytes(bad))


def test_a_map_carries_several_sensors_and_names_a_bad_one():
    uwb = SensorSetup("uwb", UwbSystem.loco(bias_m=0.1), Mounting(t_m=[0.0, 0.0, 0.05]))
    cfg0 = ccd_agent("interval_average")
    doc = map_doc(replace(cfg0, sensors=(*cfg0.sensors, uwb)))
    cfg = config_from_doc(json.loads(json.dumps(doc)))  # as it travels
    got = cfg.sensor("uwb")
    assert np.array_equal(got.spec.anchors.positions_m, uwb.spec.anchors.positions_m)
    assert got.spec.bias_m == 0.1 and np.array_equal(got.mounting.t_m, [0.0, 0.0, 0.05])
    assert [type(m).kind for m in models_for(cfg).values()] == ["ccd", "uwb"]

    def refused(edit, match):
        d = json.loads(json.dumps(doc))
        edit(d)
        with pytest.raises(codec.DecodeError, match=match):
            config_from_doc(d)

    refused(lambda d: d["sensors"][1]["spec"].update(colour=1),
            r"sensors\[1\]\.spec: unknown field\(s\) colour")  # fmt: skip
    refused(lambda d: d["sensors"].append({"kind": "sonar"}),
            r"sensors\[2\]\.kind: unknown sensor kind 'sonar'")  # fmt: skip
    refused(lambda d: d["sensors"].append({"kind": "ccd"}),
            r"sensors\[2\]: a second ccd sensor \(sensors\[0\]\)")  # fmt: skip
    refused(lambda d: d["sensors"][1].pop("spec"), r"sensors\[1\]\.spec: a uwb sensor needs")
    refused(lambda d: d["sensors"][1]["body_T_sensor"].update(t_m=[0, 0, "x"]),
            r"sensors\[1\]\.body_T_sensor\.t_m: t_m must be a list of 3 numbers")  # fmt: skip
    refused(lambda d: d["sensors"][0].update(time_offset_s=0.5),
            r"sensors\[0\]\.time_offset_s: must be a number of seconds within 0.1")  # fmt: skip
    refused(lambda d: d["sensors"][0].update(noise_scale=0.5),
            r"sensors\[0\]\.noise_scale: must be a number >= 1")  # fmt: skip
    refused(lambda d: [s.update(estimate_time_offset=True) for s in d["sensors"]],
            r"sensors\[1\]\.estimate_time_offset: sensors\[0\] already estimates")  # fmt: skip
    refused(lambda d: d["sensors"][0].update(colour=1), r"sensors\[0\]: unknown field\(s\) colour")
    assert LinearCcdSensor.paper().n_units == 4  # the map's CCD model: the paper's


def test_the_sensors_command_lists_every_kind_with_its_wire_id(capsys):
    from lumenpose.transport.cli import main

    assert main(["sensors"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(registry.names())
    assert lines[3].split()[:4] == ["uwb", "wire", "12", "UwbRange"]
    assert not any("no estimator model" in line for line in lines)
