"""The smoothers' own noise: variance components of a solved graph (fusion/components.py)."""

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from lumenpose.fusion import components
from lumenpose.fusion.components import IMU
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.epochs import epoch_times
from lumenpose.fusion.evaluation import ate
from lumenpose.fusion.factors import build_batch_graph
from lumenpose.fusion.graph import BatchEstimator, FixedLagEstimator, initial_at
from lumenpose.fusion.models import models_for
from lumenpose.sensors.imu import INSTANTANEOUS, ImuErrors
from lumenpose.sensors.records import time_order
from lumenpose.sensors.scenario import CcdSchedule, preset, simulate


def _flight(duration_s, imu_noise=1.0, sigma=1.0, seed=1):
    kw = {"imu_rate_hz": 200.0, "imu_semantics": INSTANTANEOUS}
    kw["imu_errors"] = ImuErrors(noise_factor=imu_noise)
    kw["ccd"] = CcdSchedule(true_sigma_factor=sigma)
    sc = simulate(preset("flight", "ccd", duration_s, **kw), seed=seed)
    return sc, FusionConfig.from_scenario(sc)


def _solved(sc, cfg, scales, q):
    """The batch graph on the EKF's epochs, built with ``scales`` and ``q``, solved."""
    recs = sorted(sc.records, key=time_order)
    tr = EkfEstimator(cfg).run(recs)
    init = initial_at(tr, epoch_times(recs, tr.t_s[0], models_for(cfg), cfg))
    labels: list = []
    graph, values, _ = build_batch_graph(
        cfg, recs, init, gated=False, scales=scales, q=q, labels=labels
    )
    params = gtsam.LevenbergMarquardtParams()
    return graph, gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize(), labels


@pytest.fixture(scope="module")
def both_wrong():
    """8 s flight, the IMU 5x noisier than its datasheet and the readings 10x their sigma."""
    return _flight(8.0, imu_noise=5.0, sigma=10.0)


@pytest.mark.long  # two more solves and 12 iterations from the far start: make test-long
def test_the_components_find_both_scales_from_a_start_far_from_either(both_wrong):
    """Built with the stated noise (q = lambda = 1) or with every reading blamed
    (lambda = 1000): the estimate is the same, near the truth (variance 100 for the
    readings; ~25 for the IMU's white-noise share, less its integration floor)."""
    sc, cfg = both_wrong
    for lam0 in (1.0, 1000.0):
        graph, values, labels = _solved(sc, cfg, {"ccd": lam0}, 1.0)
        got = components.estimate(graph, values, labels, {"ccd": lam0, IMU: 1.0}, {})
        assert 75.0 < got.scales["ccd"] < 130.0, (lam0, got)
        assert 10.0 < got.scales[IMU] < 35.0, (lam0, got)
        assert got.redundancy["ccd"] > 500 and got.redundancy[IMU] > 200


@pytest.mark.long  # ~5 s of CPU: make test-long (make test stays in 4 min)
def test_hutchinsons_redundancy_is_the_hat_matrix_trace():
    """The probes' redundancy of each group against the exact one, ``n_g -
    tr(A_g Lambda^-1 A_g^T)`` from the dense inverse, on a 1.5 s flight; and the groups'
    redundancies add up to rows minus unknowns."""
    sc, cfg = _flight(1.0)
    graph, values, labels = _solved(sc, cfg, {"ccd": 1.0}, 1.0)
    system = components._System(graph, values, labels)
    rng = np.random.default_rng(0)
    _, red = system.statistics(["ccd", IMU], np.ones(2), 100, rng)
    A = system.A.toarray()[system.weighted]
    g = system.group_of_row[system.weighted]
    hat = np.einsum("ij,ji->i", A, np.linalg.solve(A.T @ A, A.T))
    exact = [np.sum(g == system.groups.index(k)) - hat[g == system.groups.index(k)].sum()
             for k in ("ccd", IMU)]  # fmt: skip
    assert red == pytest.approx(exact, rel=0.05)
    assert hat.sum() == pytest.approx(A.shape[1], rel=1e-6)


@pytest.mark.long  # ~8 s of CPU: make test-long (make test stays in 4 min)
def test_the_batch_takes_its_own_noise_not_the_ekfs(both_wrong):
    """The batch solves again with the scales its residuals give: its covariance is honest
    (pose NEES near its 6 dof) and its track at least as good as with the EKF's scales."""
    sc, cfg = both_wrong
    own = BatchEstimator(cfg)
    acc = ate(own.run(sc.records), sc.truth_at, 4.0, 7.9)
    ekf_scales = BatchEstimator(cfg, noise_rounds=1)
    ref = ate(ekf_scales.run(sc.records), sc.truth_at, 4.0, 7.9)
    assert own.noise_rounds >= 2 and 75.0 < own.noise_scales["ccd"] < 130.0
    assert 10.0 < own.process_noise_scale < 35.0
    assert acc.nees_mean < 9.0 and acc.pos_rmse_m <= 1.05 * ref.pos_rmse_m, (acc, ref)


@pytest.mark.long  # ~6 s of CPU: make test-long (make test stays in 4 min)
def test_the_fixed_lag_window_judges_its_own_noise(both_wrong):
    """Every second the window's residuals set the scales of the factors that follow (and
    of its EKF alongside): both found (as by the batch, from 1 s of data at a time), the
    covariance honest."""
    sc, cfg = both_wrong
    fl = FixedLagEstimator(cfg, covariance_every=25)
    acc = ate(fl.run(sc.records), sc.truth_at, 4.0, 7.9)
    assert 60.0 < fl.noise_scales["ccd"] < 150.0 and 8.0 < fl.process_noise_scale < 40.0
    assert fl.noise_skipped == 0 and fl.resets == 0
    # the EKF alongside adapts nothing itself: it is handed the window's scales
    assert fl.ekf.process_noise_scale == pytest.approx(fl.process_noise_scale)
    assert fl.ekf.noise_scales["ccd"] == pytest.approx(fl.noise_scales["ccd"])
    n = acc.nees_n  # the pose NEES of every 25th state, inside its 99 % band
    assert n > 20 and acc.nees_mean < chi2.ppf(0.99, 6 * n) / n, acc


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="noise_rounds"):
        BatchEstimator(FusionConfig.from_scenario(simulate(preset("hover", "ccd", 0.2), 0)),
                       noise_rounds=0)  # fmt: skip
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPoint3(1, np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
    values = gtsam.Values()
    values.insert(1, np.zeros(3))
    with pytest.raises(ValueError, match="labels"):
        components.estimate(graph, values, [], {}, {})
