"""The one time-ordering mechanism: the reorder window (node, fixed-lag smoother) and the
EKF's replay history, tested here once."""

from dataclasses import dataclass

import numpy as np
import pytest

from lumenpose.fusion.errors import DuplicateRecordError, LateRecordError
from lumenpose.fusion.ordering import ReorderWindow
from lumenpose.fusion.replay import ReplayHistory
from lumenpose.sensors.records import CcdDetection, ImuSample, time_order


def _imu(t):
    return ImuSample(t, np.zeros(3), np.array([0.0, 0.0, 9.81]))


def _ccd(t):
    return CcdDetection(t, 1, np.array([0.07, np.nan, -0.08, 0.07]))


def test_time_order_puts_an_imu_sample_before_an_optical_record_at_the_same_time():
    recs = [_ccd(1.0), _imu(1.0), _imu(0.999), _ccd(1.001)]
    assert [(r.t_s, type(r).__name__) for r in sorted(recs, key=time_order)] == [
        (0.999, "ImuSample"),
        (1.0, "ImuSample"),
        (1.0, "CcdDetection"),
        (1.001, "CcdDetection"),
    ]


def test_reorder_window_releases_in_time_order_once_the_window_has_passed():
    w = ReorderWindow(0.05)
    arrivals = [_imu(0.00), _imu(0.01), _ccd(0.005), _imu(0.02), _ccd(0.02), _imu(0.06)]
    out = [w.push(r, k) for k, r in enumerate(arrivals)]
    assert [len(o) for o in out] == [0, 0, 0, 0, 0, 2]  # 0.06 - 0.05: 0.00 and 0.005 due
    assert [tag for _, tag in out[-1]] == [0, 2]
    rest = w.flush()
    assert [(r.t_s, tag) for r, tag in rest] == [(0.01, 1), (0.02, 3), (0.02, 4), (0.06, 5)]
    assert len(w) == 0
    # a record older than what has left passes at once (the estimator decides)
    late = _imu(0.001)
    assert w.push(late, "late") == [(late, "late")]


def test_reorder_window_of_zero_passes_records_in_arrival_order():
    w = ReorderWindow(0.0)
    recs = [_imu(0.02), _ccd(0.01), _imu(0.03)]
    out = [r for x in recs for r, _ in w.push(x)]
    assert out == recs
    with pytest.raises(ValueError, match="window_s"):
        ReorderWindow(-1.0)


@dataclass
class _Cp:
    t_s: float


def test_replay_history_rewinds_to_the_checkpoint_before_the_late_record():
    h = ReplayHistory(history_s=0.5, keep_max_s=5.0)
    recs = []
    for k in range(1, 101):  # 10 ms epochs, an IMU sample 5 ms before each
        imu, ccd = _imu(0.01 * k - 0.005), _ccd(0.01 * k)
        for r in (imu, ccd):
            h.remember(r, r.t_s)
            recs.append(r)
        h.checkpoint(_Cp(ccd.t_s), ccd.t_s)
    late = _ccd(0.9553)
    cp, again = h.rewind(late)
    assert cp.t_s == pytest.approx(0.95)
    want = [0.955, 0.9553, 0.96, 0.965, 0.97, 0.975, 0.98, 0.985, 0.99, 0.995, 1.0]
    assert [r.t_s for r in again] == pytest.approx(want)
    assert again[1] is late
    # an IMU sample at an epoch's time belongs before that epoch
    cp, _ = h.rewind(_imu(0.95))
    assert cp.t_s == pytest.approx(0.94)
    with pytest.raises(LateRecordError, match="older than the history horizon"):
        h.rewind(_ccd(0.1))


def test_a_record_held_already_is_a_duplicate_not_a_late_one():
    """Captured traffic played again: a copy of a record the history holds is refused
    (fused twice it would halve its variance); the same time on another anchor is not."""
    h = ReplayHistory(history_s=0.5, keep_max_s=5.0)
    for k in range(1, 51):
        for r in (_imu(0.01 * k - 0.005), _ccd(0.01 * k)):
            h.remember(r, r.t_s)
        h.checkpoint(_Cp(0.01 * k), 0.01 * k)
    with pytest.raises(DuplicateRecordError, match="held already"):
        h.rewind(_ccd(0.45))
    with pytest.raises(DuplicateRecordError):
        h.rewind(_imu(0.445))
    other = CcdDetection(0.45, 2, np.array([0.07, np.nan, -0.08, 0.07]))
    cp, again = h.rewind(other)
    assert cp.t_s == pytest.approx(0.45) and other in again


def test_ekf_refuses_a_replayed_copy_and_its_state_is_unchanged():
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("hover", "ccd", 1.5), seed=3)
    ref, ekf = (EkfEstimator(FusionConfig.from_scenario(sc)) for _ in range(2))
    ref.run(sc.records)
    copies = [r for r in sc.records if isinstance(r, CcdDetection) and 1.2 < r.t_s < 1.3]
    n = 0
    for r in sc.records:
        ekf.process(r)
        if r.t_s > 1.4 and n < len(copies):  # the copies come back 0.1-0.2 s late
            with pytest.raises(DuplicateRecordError):
                ekf.process(copies[n])
            n += 1
    assert n == len(copies) > 5 and ekf.counters.duplicates == n
    assert np.array_equal(ekf.P, ref.P) and np.array_equal(ekf.trajectory().p_m[-1],
                                                           ref.trajectory().p_m[-1])  # fmt: skip


def test_replay_history_keeps_records_back_to_the_oldest_checkpoint_after_a_blackout():
    """No epoch for 2 s (an optical blackout, IMU going on): the oldest checkpoint is the
    one before the blackout, and the records after it are all kept, so a replay from it
    has every IMU sample; past ``keep_max_s`` they go and the replay is refused."""
    h = ReplayHistory(history_s=0.5, keep_max_s=3.0)
    h.checkpoint(_Cp(1.0), 1.0)
    for k in range(1, 2001):  # 2 s of 1 kHz IMU, no epoch
        r = _imu(1.0 + 1e-3 * k)
        h.remember(r, r.t_s)
    cp, again = h.rewind(_ccd(1.5))
    assert cp.t_s == 1.0 and len(again) == 2001  # every sample after it, and the late one
    for k in range(2001, 4500):  # past keep_max_s after the checkpoint
        r = _imu(1.0 + 1e-3 * k)
        h.remember(r, r.t_s)
    with pytest.raises(LateRecordError, match="older than the records kept"):
        h.rewind(_ccd(1.5))


def test_late_detections_are_counted_once_as_in_time_order():
    """Every detection 4 ms late (behind the IMU samples after it, as zenoh interleaves two
    keys): each is fused by a replay, waiting there for its closing sample, and counted -
    records, readings, rejects, per-anchor status - exactly as the in-order run counts it."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("flight", "ccd", 2.0), seed=1)
    ref, ekf = (EkfEstimator(FusionConfig.from_scenario(sc)) for _ in range(2))
    ref.run(sc.records)
    late = sorted(sc.records, key=lambda r: r.t_s + (0.0 if type(r) is ImuSample else 4e-3))
    ekf.run(late)
    a, b = ekf.counters, ref.counters
    assert a.replays > 300 and a.resets == b.resets == 0
    assert a.optical == b.optical and a.ccd > 300
    assert (a.readings_fused, a.gate_rejects, a.imu) == (b.readings_fused, b.gate_rejects, b.imu)
    assert {k: (s.accepted, s.rejected) for k, s in ekf.status.items()} == {
        k: (s.accepted, s.rejected) for k, s in ref.status.items()
    }
    assert np.array_equal(ekf.trajectory().p_m[-1], ref.trajectory().p_m[-1])


def test_imu_samples_behind_a_waiting_detection_are_in_order_not_late():
    """IMU samples 4 ms behind the detections (the other key delivered a little later):
    each detection waits for its closing sample, so the samples after it are still in time
    order - no replay, and the in-order run's result to the bit."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("flight", "ccd", 2.0), seed=1)
    ref, ekf = (EkfEstimator(FusionConfig.from_scenario(sc)) for _ in range(2))
    ref.run(sc.records)

    def arrival(r):  # from 1 s on (the start-up graph has started the filter), behind
        return r.t_s + (4e-3 if type(r) is ImuSample and r.t_s > 1.0 else 0.0)

    ekf.run(sorted(sc.records, key=arrival))
    assert ekf.trajectory().t_s[0] < 1.0
    assert ekf.counters.replays == 0 and ekf.counters.optical == ref.counters.optical
    assert ekf.counters.readings_fused == ref.counters.readings_fused
    assert np.array_equal(ekf.trajectory().p_m[-1], ref.trajectory().p_m[-1])
    assert np.array_equal(ekf.P, ref.P)


def test_a_detection_at_a_samples_own_time_that_comes_first_waits_for_it():
    """PSD windows end on IMU sample times: a window that arrives before its sample waits
    for it, its epoch made at the sample's time, and the sample's own segment is then
    empty - the in-order run's result, no failure."""
    from lumenpose.fusion.config import FusionConfig
    from lumenpose.fusion.ekf import EkfEstimator
    from lumenpose.sensors.records import ImuSample
    from lumenpose.sensors.scenario import preset, simulate

    sc = simulate(preset("hover", "psd", 2.0), seed=3)
    imu_times = {r.t_s for r in sc.records if type(r) is ImuSample}
    assert sum(r.t_s in imu_times for r in sc.records if type(r) is not ImuSample) > 50
    ref, ekf = (EkfEstimator(FusionConfig.from_scenario(sc)) for _ in range(2))
    ref.run(sc.records)

    def arrival(r):  # after the start, each window before the samples up to 4 ms before it
        return r.t_s + (4e-3 if type(r) is ImuSample and r.t_s > 1.0 else 0.0)

    ekf.run(sorted(sc.records, key=arrival))
    assert not ekf.refused and ekf.counters.replays == 0
    assert ekf.counters.optical == ref.counters.optical
    assert np.allclose(ekf.trajectory().p_m[-1], ref.trajectory().p_m[-1], rtol=0, atol=1e-12)
