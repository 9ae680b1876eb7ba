"""The one epoch rule (fusion/epochs.py): the EKF and the graphs make the same states, and a
graph leaves no record out without counting it."""

from dataclasses import replace

import numpy as np
import pytest

from lumenpose.fusion import epochs
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.fusion.models import models_for
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import preset, simulate


@pytest.mark.parametrize(
    "t, t_integrated, t_imu, expected",
    [
        (1.0005, 1.0, 1.0, epochs.WAIT),  # inside the next IMU interval: wait for its sample
        (1.0, 1.0, 1.0, epochs.NOW),  # at the integrated time: a state at once
        (0.9995, 1.0, 1.0, epochs.NOW),  # an IMU sample after it came first
        (1.06, 1.0, 1.0, epochs.GAP),  # more than imu_gap_s (0.05) after the newest sample
        (1.04, 1.0, 1.0, epochs.WAIT),  # within imu_gap_s of it: still waits
    ],
)
def test_placement_waits_for_the_closing_sample_unless_the_imu_is_in_a_gap(
    t, t_integrated, t_imu, expected
):
    assert epochs.placement(t, t_integrated, t_imu, 0.05) == expected


@pytest.fixture(scope="module")
def flight():
    sc = simulate(preset("walk", "ccd", 3.0), seed=31)
    return sc, FusionConfig.from_scenario(sc)


def test_the_batch_makes_a_state_of_every_record_the_ekf_made_an_epoch_of(flight):
    sc, cfg = flight
    ekf = EkfEstimator(cfg)
    ekf.run(sc.records)
    assert ekf.counters.resets == 0
    batch = BatchEstimator(cfg, covariances=False)
    tr = batch.run(sc.records)
    # the same states, made from the records by the one rule, not copied from the EKF
    np.testing.assert_array_equal(tr.times, ekf.trajectory().times)
    rep = batch.report
    n_optical = sum(type(r) is not ImuSample for r in sc.records)
    assert rep.states == len(tr) == rep.optical + 1
    assert rep.refused == rep.not_in_epochs == 0
    assert rep.before_start == n_optical - rep.optical > 0  # the start-up's records


def test_a_record_no_model_takes_and_a_clipped_imu_sample_are_counted_not_fused(flight):
    sc, cfg = flight
    recs = list(sc.records)
    optical = [i for i, r in enumerate(recs) if type(r) is CcdDetection]
    i_unknown = optical[len(optical) // 2]
    recs[i_unknown] = replace(recs[i_unknown], anchor_id=999)  # no such anchor
    imu = [i for i, r in enumerate(recs) if type(r) is ImuSample]
    i_clip = imu[len(imu) // 2]
    far = np.full(3, 10 * cfg.imu.gyro_range_rad_s)
    recs[i_clip] = replace(recs[i_clip], gyro_rad_s=far)
    models = models_for(cfg)
    assert not epochs.accepts(models, cfg, recs[i_unknown])
    assert not epochs.accepts(models, cfg, recs[i_clip])
    batch = BatchEstimator(cfg, covariances=False)
    tr = batch.run(recs)
    assert batch.report.refused == 2
    assert recs[i_unknown].t_s not in set(tr.t_s)
    # the EKF refused the same two; the states are still the same
    ekf = EkfEstimator(cfg)
    ekf.run(recs)
    assert len(ekf.refused) == 2
    np.testing.assert_array_equal(tr.times, ekf.trajectory().times)


def test_epoch_times_are_the_start_and_each_accepted_optical_record_after_it(flight):
    sc, cfg = flight
    t0 = 1.0
    times = epochs.epoch_times(sc.records, t0, models_for(cfg), cfg)
    expected = [t0] + [r.t_s for r in sc.records if type(r) is not ImuSample and r.t_s > t0]
    assert times == expected


def test_the_fixed_lag_smoother_makes_its_states_by_the_same_rule(flight):
    """The smoother decides its states itself (the rule over the records as they come);
    the EKF alongside gives their initial values: the same states as the EKF's epochs, every
    optical record accounted for."""
    sc, cfg = flight
    fl = FixedLagEstimator(cfg)
    tr = fl.run(sc.records)
    ekf_times = fl.ekf.trajectory().times
    np.testing.assert_array_equal(tr.times, ekf_times[ekf_times >= tr.times[0]])
    rep = fl.report
    n_optical = sum(type(r) is not ImuSample for r in sc.records)
    assert rep.states == len(tr) and rep.optical == rep.states - 1
    assert rep.optical + rep.before_start + rep.not_in_epochs == n_optical
    assert rep.before_start > 0  # the EKF's start-up window
