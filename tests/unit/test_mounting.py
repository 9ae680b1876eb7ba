"""A sensor's mounting ``body_T_sensor`` estimated as a state block
(``lumenpose.fusion.blocks.Mountings``): its rows against numerical differentiation for
each sensor kind, and the EKF learning a mounting stated wrongly."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lumenpose.fusion.blocks import Mountings
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator, _shifted
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.models import models_for
from lumenpose.fusion.state import StateLayout
from lumenpose.sensors.agent import Mounting, SensorSetup
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import so3_exp
from lumenpose.sensors.imu import INSTANTANEOUS
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.sensors.uwb import UwbSystem
from lumenpose.transport.anchors import sensor_doc, setup_from_doc

M0 = Mounting(
    Rotation.from_euler("xyz", [4, -8, 35], degrees=True).as_matrix(), [0.06, -0.02, 0.04]
)
#: the estimate the rows are taken at: 2 cm and 3 degrees from the stated one
M_HAT = Mounting(M0.R @ so3_exp(np.array([0.02, -0.04, 0.03])), M0.t_m + [0.01, 0.015, -0.01])


def _with(config, kind, mounting):
    return models_for(config.with_sensor(kind, mounting=mounting))


def _scenario(kind):
    """A 1 s hover whose ``kind`` sensor is mounted at ``M0`` (a UWB tag beside a CCD)."""
    if kind == "uwb":
        tag = SensorSetup("uwb", UwbSystem.loco(center_m=(2.5, 2.5, 0.0)), M0)
        return simulate(preset("hover", "ccd", 1.0, sensors=(tag,)), 0)
    return simulate(preset("hover", kind, 1.0, body_R_sensor=M0.R, body_t_sensor_m=M0.t_m), 0)


def _h(models, record, R, p):
    return models[type(record)].ekf_rows(record, R, p).h


@pytest.mark.parametrize("kind", ["ccd", "psd", "lighthouse", "uwb"])
def test_the_mounting_rows_are_the_numerical_derivatives(kind):
    """The model, predicting through its stated ``M0`` at the shifted body pose ``B D``,
    gives the readings of a sensor at ``M_hat``; its rows mapped by ``Ad(D^-1)`` are their
    derivative by the body pose, by ``Ad(M0)`` by the mounting (``M_hat Exp(dm)``): both
    against central differences of the model rebuilt at the perturbed mounting."""
    sc = _scenario(kind)
    cfg = FusionConfig.from_scenario(sc).with_sensor(kind, mounting=M0, mounting_sigma_rad=0.05,
                                                     mounting_sigma_m=0.05)  # fmt: skip
    model = models_for(cfg)
    record = next(r for r in sc.records if type(r) in model and model[type(r)].kind == kind)
    m = model[type(record)]
    R, p = sc.truth_at(record.t_s)[:2]
    blk = Mountings(cfg, StateLayout.for_filter(mountings=[kind]))
    assert np.allclose(blk.cov0, np.eye(6) * 0.05**2)
    value = {kind: M_HAT}
    shift = blk.shift(m, value)
    R1, p1 = _shifted(R, p, shift)
    rows = m.ekf_rows(record, R1, p1)
    assert rows.usable.all()
    at_hat = _with(cfg, kind, M_HAT)
    assert np.allclose(rows.h, _h(at_hat, record, R, p), atol=1e-12)

    H_m, cols = blk.extra_rows(m, record, R1, p1, value, rows)
    assert list(cols) == list(range(15, 21))
    H_b = rows.H @ shift[2]
    eps = 1e-6
    num_b, num_m = np.zeros_like(H_b), np.zeros_like(H_m)
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        up = _h(at_hat, record, R @ so3_exp(d[:3]), p + R @ d[3:])
        dn = _h(at_hat, record, R @ so3_exp(-d[:3]), p - R @ d[3:])
        num_b[:, i] = (up - dn) / (2 * eps)
        moved = [blk.retract(value, np.concatenate([np.zeros(15), s * d]))[kind] for s in (1, -1)]
        up, dn = (_h(_with(cfg, kind, M), record, R, p) for M in moved)
        num_m[:, i] = (up - dn) / (2 * eps)
    scale = np.abs(num_b).max()
    assert np.abs(H_b - num_b).max() < 1e-6 * scale
    assert np.abs(H_m - num_m).max() < 1e-6 * scale
    if kind == "uwb":  # a range does not orient the tag: its mounting's rotation is unseen
        assert np.abs(H_m[:, :3]).max() < 1e-9 * scale
    else:
        assert np.abs(H_m[:, :3]).max() > 1e-3 * scale


def test_no_mounting_is_estimated_without_its_sigmas_and_they_are_bounded():
    s = SensorSetup("ccd")
    assert not s.estimates_mounting
    assert SensorSetup("ccd", mounting_sigma_m=0.01).estimates_mounting
    for bad in (-0.01, 0.5, float("nan")):
        with pytest.raises(InputError, match="mounting_sigma_rad"):
            SensorSetup("ccd", mounting_sigma_rad=bad)
    sc = simulate(preset("hover", "ccd", 1.0), 0)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    assert ekf.layout.n == 15 and ekf.mountings == {}


def test_the_mounting_sigmas_round_trip_through_the_agent_document():
    s = SensorSetup("psd", mounting=M0, mounting_sigma_rad=0.02, mounting_sigma_m=0.01)
    doc = sensor_doc(s)
    assert doc["mounting_sigma_rad"] == 0.02 and doc["mounting_sigma_m"] == 0.01
    back = setup_from_doc(doc)
    assert back.mounting_sigma_rad == 0.02 and back.mounting_sigma_m == 0.01
    assert np.allclose(back.mounting.R, M0.R) and np.allclose(back.mounting.t_m, M0.t_m)
    assert "mounting_sigma_m" not in sensor_doc(SensorSetup("psd"))  # a default: not written


def _flight(name="flight", duration_s=6.0):
    cfg = preset(name, "ccd", duration_s, imu_rate_hz=200.0, imu_semantics=INSTANTANEOUS,
                 body_R_sensor=M0.R, body_t_sensor_m=M0.t_m)  # fmt: skip
    return simulate(cfg, seed=4)


#: the mounting stated 1 cm and 0.5 degree off the true one
STATED = Mounting(M0.R @ so3_exp(np.deg2rad([0.3, -0.3, 0.25])), M0.t_m + [0.006, -0.006, 0.005])


def _mounting_error(M: Mounting) -> tuple[float, float]:
    """(rotation error rad, translation error m) of ``M`` against the true ``M0``."""
    dR = Rotation.from_matrix(M0.R.T @ M.R).magnitude()
    return float(dR), float(np.linalg.norm(M.t_m - M0.t_m))


@pytest.mark.long  # two 6 s flights through the EKF and a batch, ~15 s: make test-long
def test_the_ekf_learns_a_mounting_stated_wrongly_on_a_rotating_flight():
    """The CCD unit's mounting stated 1 cm / 0.5 deg off: taken as given, the track carries
    the lever arm's error (> 3 mm); estimated from a prior of 2 cm / 1 deg, the mounting
    comes within 1 mm / 0.05 deg, inside 4 sigma of its own covariance, and the track
    after 3 s is as good as with the true mounting (< 0.5 mm), its NEES in band. Fails
    without the start's widened pose (the filter diverges) or the iterated mounting (NEES
    ~ 15)."""
    sc = _flight()
    true = FusionConfig.from_scenario(sc)
    stated = true.with_sensor("ccd", mounting=STATED)
    wrong = ate(EkfEstimator(stated).run(sc.records), sc.truth_at, 3.0, 6.0)
    ekf = EkfEstimator(stated.with_sensor("ccd", mounting_sigma_rad=np.deg2rad(1.0),
                                          mounting_sigma_m=0.02))  # fmt: skip
    acc = ate(ekf.run(sc.records), sc.truth_at, 3.0, 6.0)
    assert ekf.counters.resets == 0 and ekf.P.shape == (21, 21)
    M, P = ekf.mountings["ccd"]
    err_rad, err_m = _mounting_error(M)
    sig = np.sqrt(np.diag(P))
    assert err_m < 1e-3 and err_rad < np.deg2rad(0.05), (err_m, err_rad)
    assert np.all(sig[3:] < 2e-3) and np.all(sig[:3] < np.deg2rad(0.1))  # well below the prior
    dm = Mounting(M0.R.T @ M.R, M0.R.T @ (M.t_m - M0.t_m))  # the error, sensor frame
    e = np.concatenate([Rotation.from_matrix(dm.R).as_rotvec(), dm.t_m])
    assert float(e @ np.linalg.solve(P, e)) < 4.0**2 * 6
    assert wrong.pos_rmse_m > 3e-3 and acc.pos_rmse_m < 0.5e-3, (wrong.pos_rmse_m, acc.pos_rmse_m)
    assert 3.0 < acc.nees_mean < 9.0
    # the batch takes the EKF pass's mounting: as good as the EKF
    est_cfg = ekf.config
    batch = BatchEstimator(est_cfg, covariances=False)
    b = ate(batch.run(sc.records), sc.truth_at, 3.0, 6.0)
    assert set(batch.mountings) == {"ccd"} and b.pos_rmse_m < 0.5e-3, b.pos_rmse_m


@pytest.mark.long  # a 3 s hover, ~3 s: make test-long
def test_a_hover_leaves_the_unseen_lever_arm_at_its_prior():
    """Hovering, the lever arm cannot be told from the body's position: its sigma stays
    near the prior's and the estimate does not wander off it."""
    sc = simulate(preset("hover", "ccd", 3.0, body_R_sensor=M0.R, body_t_sensor_m=M0.t_m), 0)
    cfg = FusionConfig.from_scenario(sc).with_sensor("ccd", mounting_sigma_m=0.01,
                                                     mounting_sigma_rad=0.01)  # fmt: skip
    ekf = EkfEstimator(cfg)
    ekf.run(sc.records)
    M, P = ekf.mountings["ccd"]
    assert ekf.counters.resets == 0
    assert np.sqrt(P[3:, 3:].diagonal()).max() > 0.5 * 0.01
    assert np.linalg.norm(M.t_m - M0.t_m) < 3 * 0.01
