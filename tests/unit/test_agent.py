"""An agent with several sensors: each model is built from its own sensor's setup (mounting,
clock, noise scale), and the estimators keep them apart."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.models import models_for
from lumenpose.sensors.agent import Mounting, SensorSetup, check_setups
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.imu import INSTANTANEOUS
from lumenpose.sensors.records import CcdDetection
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.sensors.uwb import UwbRange, UwbSystem

CCD_MOUNT = Mounting(Rotation.from_euler("xyz", [4, -8, 35], degrees=True).as_matrix(),
                     [0.06, -0.02, 0.04])  # fmt: skip
TAG = Mounting(t_m=[-0.15, 0.10, 0.20])  # a big drone's: 27 cm from the IMU
T0, T1 = 2.0, 6.0


def _tagged(clock_offset_s: float = 0.0, **kw):
    """A 6 s flight (2 m/s, 200 deg/s) with the CCD unit mounted off the IMU and a UWB tag
    on a lever arm of its own; the CCD's stamps ``clock_offset_s`` late, the tag's not."""
    tag = SensorSetup("uwb", UwbSystem.loco(center_m=(2.5, 2.5, 0.0)), TAG)
    cfg = preset(
        "flight", "ccd", 6.0, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS,
        body_R_sensor=CCD_MOUNT.R, body_t_sensor_m=CCD_MOUNT.t_m, sensors=(tag,),
        clock_offset_s=clock_offset_s, **kw,
    )  # fmt: skip
    return simulate(cfg, seed=4)


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_each_model_takes_its_own_sensors_mounting():
    sc = _tagged()
    cfg = FusionConfig.from_scenario(sc)
    models = models_for(cfg)
    assert np.array_equal(models[CcdDetection].R_bs, CCD_MOUNT.R)
    assert np.array_equal(models[CcdDetection].t_bs, CCD_MOUNT.t_m)
    assert np.array_equal(models[UwbRange].t_bs, TAG.t_m) and models[UwbRange].setup.kind == "uwb"
    # and fused: as good as the paper's CCD unit at the IMU (~0.1-0.2 mm on this flight)
    ekf = EkfEstimator(cfg)
    acc = ate(ekf.run(sc.records), sc.truth_at, T0, T1)
    assert ekf.counters.resets == 0 and acc.pos_rmse_m < 0.5e-3 and acc.nees_mean < 9.0
    assert ekf.counters.optical["uwb"] > 500
    # the tag's lever arm stated wrongly (at the IMU): its ranges no longer fit
    wrong = cfg.with_sensor("uwb", mounting=Mounting())
    ekf_w = EkfEstimator(wrong)
    ekf_w.run(sc.records)
    assert ekf_w.noise_scales["uwb"] > 1.5 * ekf.noise_scales["uwb"]


@pytest.mark.long
def test_each_sensor_has_its_own_clock():
    """The CCD's readings stamped 5 ms late, the tag's on time: the CCD's offset estimated
    (to 0.1 ms) or stated leaves the track as good as without the offset, the tag's rows
    taken at their stamps; the smoothers move each kind by its own offset."""
    sc = _tagged(clock_offset_s=5e-3)
    base = FusionConfig.from_scenario(sc)
    estimated = base.with_sensor("ccd", estimate_time_offset=True)
    ekf = EkfEstimator(estimated)
    acc = ate(ekf.run(sc.records), sc.truth_at, T0, T1)
    td, sigma = ekf.time_offset_s
    assert abs(td + 5e-3) < 1e-4 and abs(td + 5e-3) < 5 * sigma
    assert acc.pos_rmse_m < 0.5e-3 and acc.nees_mean < 9.0
    cols, uwb_td = ekf._clocks["uwb"]
    assert len(cols) == 6 and uwb_td == 0.0  # the tag's rows: at the stamp, the pose only
    stated = base.with_sensor("ccd", time_offset_s=-5e-3)
    for est in (EkfEstimator(stated), BatchEstimator(stated, covariances=False),
                FixedLagEstimator(stated)):  # fmt: skip
        a = ate(est.run(sc.records), sc.truth_at, T0, T1)
        assert a.pos_rmse_m < 0.5e-3, type(est).__name__
    unstated = ate(EkfEstimator(base).run(sc.records), sc.truth_at, T0, T1)
    assert unstated.pos_rmse_m > 5 * acc.pos_rmse_m


def test_a_stated_noise_scale_is_the_floor_of_the_adaptive_one():
    sc = _tagged()
    cfg = FusionConfig.from_scenario(sc).with_sensor("uwb", noise_scale=9.0)
    ekf = EkfEstimator(cfg)
    ekf.run(sc.records)
    assert ekf.noise_scales["uwb"] >= 9.0 and ekf.noise_scales["ccd"] < 9.0
    fixed = EkfEstimator(FusionConfig.from_scenario(sc, adapt_noise=False).with_sensor(
        "uwb", noise_scale=4.0))  # fmt: skip
    fixed.run(sc.records[:4000])
    assert fixed.noise_scales["uwb"] == 4.0 and fixed.noise_scales["ccd"] == 1.0


def test_an_agent_carries_one_sensor_of_each_kind_and_one_estimated_offset():
    ccd = SensorSetup("ccd")
    with pytest.raises(InputError, match=r"sensors\[1\]: a second ccd sensor \(sensors\[0\]\)"):
        check_setups([ccd, SensorSetup("ccd")])
    with pytest.raises(InputError, match=r"sensors\[1\].estimate_time_offset: sensors\[0\]"):
        check_setups([SensorSetup("ccd", estimate_time_offset=True),
                      SensorSetup("uwb", estimate_time_offset=True)])  # fmt: skip
    with pytest.raises(InputError, match="noise_scale must be a number >= 1"):
        SensorSetup("ccd", noise_scale=0.5)
    with pytest.raises(InputError, match="R is not a rotation"):
        Mounting(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InputError, match="a list of SensorSetup"):
        FusionConfig.from_scenario(_tagged(), sensors={"ccd": ccd})
