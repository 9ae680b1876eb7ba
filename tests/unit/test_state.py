"""The error state's named blocks (``lumenpose.fusion.state``)."""

import numpy as np
import pytest

from lumenpose.fusion.state import POSE, StateLayout


def test_the_core_blocks_are_gtsams_tangent_order_and_the_extras_follow_in_order():
    L = StateLayout.for_filter(time_offset=True, stations=[0, 1], anchors=[7, 3])
    assert L.n_core == 15 and L.n == 15 + 1 + 12 + 6
    assert list(L.cols(*POSE)) == list(range(6))
    assert L.slice("velocity") == slice(6, 9) and L.bias == slice(9, 15) and L.nav == slice(0, 9)
    assert L.slice("time_offset") == slice(15, 16)
    assert list(L.cols(("station", 1))) == list(range(22, 28))
    assert list(L.cols(("anchor", 7))) == [28, 29, 30]  # in the order given, not sorted
    assert L.blocks("station") == [0, 1] and L.blocks("anchor") == [7, 3]
    assert ("anchor", 3) in L and "time_offset" not in StateLayout.for_filter()


def test_a_block_named_twice_or_empty_or_absent_is_refused_by_name():
    with pytest.raises(ValueError, match="'position' twice"):
        StateLayout([("position", 3), ("position", 3)])
    with pytest.raises(ValueError, match="'td'"):
        StateLayout([("td", 0)])
    with pytest.raises(KeyError, match="time_offset"):
        StateLayout.for_filter().slice("time_offset")


def test_the_ekf_indexes_its_covariance_through_its_layout():
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("hover", "ccd", 2.0), 0)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc).with_sensor("ccd", estimate_time_offset=True))
    ekf.run(sc.records)
    L = ekf.layout
    assert ekf.P.shape == (L.n, L.n) == (16, 16)
    td, sigma = ekf.time_offset_s
    i = L.slice("time_offset").start
    assert sigma == np.sqrt(ekf.P[i, i]) > 0
    now = ekf.state_now()
    assert now.t_s == ekf.t_now_s and now.cov.shape == (9, 9)
    assert now.position_sigma_m == pytest.approx(
        np.sqrt(np.trace(now.cov[L.slice("position")][:, L.slice("position")]))
    )
