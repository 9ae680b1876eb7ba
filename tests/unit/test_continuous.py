"""Continuous pose from the smoothers: between states far apart (a PSD agent seeing one
emitter at a time in fast flight), the IMU-predicted output is as good as the states."""

import numpy as np
import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate


@pytest.fixture(scope="module")
def one_at_a_time():
    sc = simulate(preset("flight", "psd", 6.0, psd=PsdSchedule(mode="sequential")), 2)
    cfg = FusionConfig.from_scenario(sc)
    batch = BatchEstimator(cfg, covariances=True)
    return sc, cfg, batch, batch.run(sc.records)


def test_200_hz_between_far_apart_states_is_as_good_as_the_states(one_at_a_time):
    sc, cfg, batch, states = one_at_a_time
    assert np.diff(states.times).max() > 0.3  # states up to 0.3 s+ (0.6 m) apart
    out = batch.poses_at(np.arange(0.0, 6.0, 1 / 200))
    at_states, between = ate(states, sc.truth_at, 3.0), ate(out, sc.truth_at, 3.0)
    assert between.n > 500 and between.pos_rmse_m < 2 * at_states.pos_rmse_m
    assert between.pos_max_m < 2 * at_states.pos_max_m
    assert between.nees_mean < 2 * 6  # the forward covariance: not overconfident
    # straight chords between the states are what the output replaces
    t = out.times[out.times > 3.0]
    chords = np.array([np.interp(t, states.times, states.positions[:, i]) for i in range(3)]).T
    truth = np.array([sc.truth_at(ti)[1] for ti in t])
    assert np.sqrt(np.mean(np.sum((chords - truth) ** 2, 1))) > 10 * between.pos_rmse_m


def test_the_output_meets_the_states_and_does_not_jump(one_at_a_time):
    sc, cfg, batch, states = one_at_a_time
    k = int(np.argmax(np.diff(states.times)))  # the widest interval
    t0, t1 = states.times[k], states.times[k + 1]
    out = batch.poses_at([t0, t0 + 1e-3, 0.5 * (t0 + t1), t1 - 1e-3, t1])
    assert np.array_equal(out.positions[0], states.positions[k])
    assert np.array_equal(out.positions[-1], states.positions[k + 1])
    speed = np.linalg.norm(states.v_m_s[k + 1])
    assert np.linalg.norm(out.positions[-2] - states.positions[k + 1]) < 1.5e-3 * speed + 1e-5
    assert np.linalg.norm(out.positions[1] - states.positions[k]) < 1.5e-3 * speed + 1e-5
    assert np.all(np.linalg.eigvalsh(out.cov[2]) > 0) and np.allclose(out.cov[2], out.cov[2].T)
    assert len(batch.poses_at([-1.0, 100.0])) == 0  # outside the states: nothing


def test_the_fixed_lag_smoother_gives_continuous_pose_too(one_at_a_time):
    sc, cfg, _, _ = one_at_a_time
    fl = FixedLagEstimator(cfg)
    states = fl.run(sc.records)
    out = fl.poses_at(np.arange(0.0, 6.0, 1 / 200), sc.records)
    assert len(out) > 500
    assert ate(out, sc.truth_at, 3.0).pos_rmse_m < 2 * ate(states, sc.truth_at, 3.0).pos_rmse_m


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_the_plot_reads_errors_against_their_bands(one_at_a_time, tmp_path):
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.transport.plots import plot_agent

    sc, cfg, batch, states = one_at_a_time
    out = batch.poses_at(np.arange(0.0, 6.0, 1 / 200))
    live = EkfEstimator(cfg).run(sc.records)
    gate = {"1": [120, 3], "2": [80, 0]}
    rep = plot_agent(
        tmp_path / "a.png", "a", out, sc.truth_at, (3.0, 6.0), {"live EKF": live}, gate
    )
    assert (tmp_path / "a.png").stat().st_size > 50_000
    # the continuous output's covariance (the forward bound) is not overconfident
    assert 0.8 < rep["nees_in_band_95"] <= 1.0 and rep["nees_mean"] < 12


def test_a_log_without_truth_still_gets_its_plot(one_at_a_time, tmp_path):
    from lumenpose.transport.plots import plot_agent

    _, _, batch, states = one_at_a_time
    rep = plot_agent(tmp_path / "real.png", "a", states, anchor_gate={"1": [5, 1]})
    assert (tmp_path / "real.png").stat().st_size > 20_000
    assert rep["nees_mean"] is None and rep["nees_in_band_95"] is None
