"""Every state's marginal covariance in one sweep along the chain, against GTSAM's."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.factors import gtsam_state_marginals, state_marginals
from lumenpose.fusion.graph import BatchEstimator
from lumenpose.fusion.marginals import NotAChainError, chain_marginals
from lumenpose.sensors.scenario import preset, simulate


def _rel(a, ref):
    """Largest error relative to sqrt(P_ii P_jj): the scale of each entry."""
    s = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
    return np.abs((a - ref) / s).max()


@pytest.fixture(scope="module", params=["ccd", "psd"])
def smoothed(request):
    sc = simulate(preset("flight", request.param, 2.0), seed=3)
    b = BatchEstimator(FusionConfig.from_scenario(sc), covariances=False)
    tr = b.run(sc.records)
    return b, len(tr.t_s)


def test_chain_marginals_equal_gtsams_for_every_state_cross_terms_included(smoothed):
    """Pose, velocity, bias and their cross terms, anchors (uncertain, with priors) and
    the robust kernel's weights included: the same numbers as GTSAM's Bayes tree (the system's
    condition number is ~1e10: a few 1e-9 is the precision of either)."""
    b, n = smoothed
    cov = chain_marginals(b.graph, b.result, n)
    assert cov.shape == (n, 15, 15) and n > 100
    ks = list(range(0, n, 7)) + [n - 1]
    worst = max(
        _rel(cov[k], ref)
        for k, ref in zip(ks, gtsam_state_marginals(b.graph, b.result, ks), strict=True)
    )
    assert worst < 1e-7
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_the_anchor_terms_checkpoints_change_no_bit(smoothed):
    """``Z`` kept at every ``seg``-th state and recomputed segment by segment (O(sqrt n)
    memory): the same result to the last bit for every segment length, uneven last
    segment included; one state per segment is the plain sweep."""
    b, n = smoothed
    ref = chain_marginals(b.graph, b.result, n, seg=1)
    for seg in (2, 7, int(np.sqrt(n)), n - 1, n, 10 * n):
        assert np.array_equal(chain_marginals(b.graph, b.result, n, seg=seg), ref), seg
    assert np.array_equal(chain_marginals(b.graph, b.result, n), ref)


def test_a_graph_that_is_no_chain_is_refused_and_gtsam_answers_instead(smoothed):
    b, n = smoothed
    g = gtsam.NonlinearFactorGraph(b.graph)  # a loop closure: state 0 to state 2
    rel = b.result.atPose3(X(0)).between(b.result.atPose3(X(2)))
    g.add(gtsam.BetweenFactorPose3(X(0), X(2), rel, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    with pytest.raises(NotAChainError, match="not neighbours"):
        chain_marginals(g, b.result, n)
    cov = state_marginals(g, b.result, n)  # GTSAM's Marginals, every state
    ref = gtsam_state_marginals(g, b.result, [0, 2, n - 1])
    assert all(_rel(cov[k], r) < 1e-12 for k, r in zip([0, 2, n - 1], ref, strict=True))
    plain = state_marginals(b.graph, b.result, n)
    assert _rel(cov[1], plain[1]) > 1e-6  # the closure did change the marginals
