"""UWB two-way ranging, the fourth sensor: its physics, row, factor and its place in fusion."""

import gtsam
import numpy as np
import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.models.uwb_range import UwbRangeModel, predict
from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_exp
from lumenpose.sensors.imu import ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.sensors.trajectory import hover
from lumenpose.sensors.uwb import UwbRange, UwbSystem, simulate_ranges

TAG = np.array([0.03, -0.02, 0.05])


def _system(**kw) -> UwbSystem:
    return UwbSystem.loco(bias_m=0.08, **kw)


def _tag(system: UwbSystem) -> SensorSetup:
    """The tag at TAG on the body."""
    return SensorSetup("uwb", system, Mounting(t_m=TAG))


def test_loco_layout_is_eight_corners_of_a_4_by_4_by_2p5_m_room():
    a = UwbSystem.loco().anchors.positions_m
    assert a.shape == (8, 3)
    assert np.ptp(a, axis=0).tolist() == [4.0, 4.0, 2.5]
    assert len({tuple(p) for p in a}) == 8


def test_the_row_is_the_numerical_derivative_of_the_range_with_a_lever_arm():
    s = _system()
    R, p = so3_exp(np.array([0.3, -0.2, 1.1])), np.array([1.2, 2.9, 0.8])
    x_a = s.anchors.position(5)
    h, H, Ha = predict(s.bias_m, TAG, R, p, x_a)
    assert h == pytest.approx(np.linalg.norm(p + R @ TAG - x_a) + 0.08, abs=1e-12)

    def at(dx):  # GTSAM's right perturbation (R Exp(w), p + R v)
        return np.array([predict(s.bias_m, TAG, R @ so3_exp(dx[:3]), p + R @ dx[3:], x_a)[0]])

    assert np.allclose(H, numerical_jacobian(at, np.zeros(6))[0], atol=1e-7)
    J_a = numerical_jacobian(
        lambda d: np.array([predict(s.bias_m, TAG, R, p, x_a + d)[0]]), np.zeros(3)
    )
    assert np.allclose(Ha, J_a[0], atol=1e-7)


def test_the_gtsam_factor_agrees_with_the_ekf_row():
    s = _system()
    cfg = FusionConfig(Layout(np.zeros(0), np.zeros((0, 3)), np.zeros(0)), ImuSpec.bmi088(),
                       sensors=(_tag(s),), robust_k=None)  # fmt: skip
    model = UwbRangeModel.of(cfg)
    R, p = so3_exp(np.array([-0.4, 0.1, 2.0])), np.array([3.1, 1.4, 1.7])
    rec = UwbRange(1.0, 6, 2.2, 0.1)
    rows = model.ekf_rows(rec, R, p)
    (f,) = model.factors(rec, 1, lambda a: model.anchor_symbol(a))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(gtsam.Rot3(R), p))
    v.insert(model.anchor_symbol(6), model.anchor_value(6))
    assert f.unwhitenedError(v)[0] == pytest.approx(rows.h[0] - rows.z[0], abs=1e-12)
    J = f.linearize(v).jacobian()[0] * 0.1  # whitened by 1 / sigma
    assert np.allclose(J[:, :6], rows.H, atol=1e-9)  # A = H / sigma, pose block first
    assert model.anchor_symbol(6) != gtsam.symbol("l", 6)  # never an LED anchor's variable


def test_simulated_ranges_are_round_robin_at_100_hz_with_5_percent_nlos():
    s = _system()
    traj = hover((2.5, 2.5, 1.0), 60.0)
    r = simulate_ranges(traj, _tag(s), np.random.default_rng(4), 60.0)
    assert len(r) == 6000 and [x.anchor_id for x in r[:9]] == [0, 1, 2, 3, 4, 5, 6, 7, 0]
    st = traj.state(0.0)
    tag = st.p_m + st.R @ TAG
    err = np.array([x.range_m - s.true_range(x.anchor_id, tag) - s.bias_m for x in r])
    nlos = err > 0.3 + 4 * 0.1  # beyond any Gaussian draw: the NLOS excess of U(0.3, 1)
    assert np.mean(nlos) == pytest.approx(0.05 * 0.6, abs=0.01)  # the share above 0.7 m
    clean = err[np.abs(err) < 0.25]
    assert np.std(clean) == pytest.approx(0.1, rel=0.05)
    assert np.mean(clean) == pytest.approx(0.0, abs=0.01)


def test_bad_systems_and_ranges_are_refused():
    with pytest.raises(InputError, match="sigma_m must be finite and > 0"):
        UwbSystem.loco(sigma_m=0.0)
    with pytest.raises(InputError, match="t_m must be 3 finite numbers within 10 m"):
        Mounting(t_m=(20.0, 0.0, 0.0))
    with pytest.raises(InputError, match="range_m must be in"):
        UwbRange(0.0, 1, -0.5)


def test_outages_drop_one_kind_in_windows_and_nothing_else():
    from lumenpose.sensors import faults
    from lumenpose.sensors.records import CcdDetection, ImuSample

    t = np.arange(0.0, 14.0, 0.01)
    recs = [CcdDetection(x, 1, np.zeros(4)) for x in t] + [UwbRange(x, 1, 2.0) for x in t]
    recs += [ImuSample(x, np.zeros(3), np.zeros(3)) for x in t]
    cut = faults.outages(recs, CcdDetection, 6.0, 2.0, 5.0)
    gone = [r for r in recs if r not in cut]
    assert gone and all(type(r) is CcdDetection for r in gone)
    t_gone = np.array([r.t_s for r in gone])
    assert set(np.floor((t_gone - 5.0) / 6.0)) == {0.0, 1.0}
    assert np.all((t_gone - 5.0) % 6.0 < 2.0) and len(gone) == 400  # [5, 7) and [11, 13)


@pytest.mark.long
@pytest.mark.parametrize("sensor", ["ccd", "lighthouse"])
def test_an_agent_with_an_optical_sensor_and_a_uwb_tag_fuses_both(sensor):
    """The optical sensor starts the filter (a range cannot), the tag's ranges join it:
    every range is fused or refused by the gate, the NLOS ones refused (their excess is
    3 to 10 sigma), and the estimate stays as good as the optical sensor's alone."""
    center = (2.5, 2.5, 0.0) if sensor == "ccd" else (0.0, 0.0, 0.0)
    uwb = (_tag(UwbSystem.loco(center_m=center)),)
    out = {}
    for extra in ((), uwb):
        sc = simulate(preset("walk", sensor, 4.5, sensors=extra), 3)
        cfg = FusionConfig.from_scenario(sc)
        ekf = EkfEstimator(cfg)
        tr = ekf.run(sc.records)
        batch = BatchEstimator(cfg).run(sc.records)
        out[bool(extra)] = (ekf, ate(tr, sc.truth_at, 2.0), ate(batch, sc.truth_at, 2.0))
    ekf, a_ekf, a_batch = out[True]
    n = sum(isinstance(r, UwbRange) for r in sc.records)
    assert ekf.counters.optical["uwb"] > 0.99 * n - 100  # all but the start-up's
    rejected = sum(st.rejected for k, st in ekf.status.items() if k[0] == "uwb")
    assert 0.02 < rejected / ekf.counters.optical["uwb"] < 0.06  # ~ the NLOS share
    assert a_ekf.pos_rmse_m < 1.2 * out[False][1].pos_rmse_m
    assert a_batch.pos_rmse_m < 1.2 * out[False][2].pos_rmse_m


@pytest.mark.long
def test_the_filtering_bound_takes_the_tags_ranges_noise_free_and_is_no_worse_with_them():
    from lumenpose.fusion.evaluation import filtering_bound
    from lumenpose.sensors import registry

    uwb = UwbSystem.loco(bias_m=0.08)
    sc = simulate(preset("walk", "ccd", 3.5, sensors=(_tag(uwb),)), 1)
    r = next(x for x in sc.records if isinstance(x, UwbRange))
    st = sc.trajectory.state(r.t_s)
    exact = registry.get("uwb").exact(r, sc, st.R, st.p_m)
    tag = st.p_m + st.R @ TAG
    assert exact.range_m == pytest.approx(uwb.true_range(r.anchor_id, tag) + 0.08)
    plain = preset("walk", "ccd", 3.5)
    plain_cfg = FusionConfig.from_scenario(simulate(plain, 1))
    tagged = filtering_bound(sc.config, 1, FusionConfig.from_scenario(sc))
    alone = filtering_bound(plain, 1, plain_cfg)
    # at the epochs both have (the CCD's): each position sigma no larger with the ranges
    t_a, t_t = np.round(alone.times, 9), np.round(tagged.times, 9)
    common = np.intersect1d(t_a[t_a > 2.5], t_t)
    assert len(common) > 150  # the last second
    var = {id(tr): np.trace(tr.pose_covariances()[np.isin(t, common)][:, 3:, 3:], axis1=1, axis2=2)
           for tr, t in ((alone, t_a), (tagged, t_t))}  # fmt: skip
    assert np.all(var[id(tagged)] <= var[id(alone)] * (1 + 1e-6))
    assert np.mean(var[id(tagged)]) < np.mean(var[id(alone)])
