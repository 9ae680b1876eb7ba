"""IMU samples in batches (``EkfEstimator.process_batch``, and ``run``, which batches the
samples between detections): the result of one ``process`` per sample, to the last bit."""

from dataclasses import replace

import numpy as np
import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.sensors.errors import InputError, LumenposeError
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import preset, simulate


@pytest.fixture(scope="module")
def flight():
    sc = simulate(preset("flight", "ccd", 2.5), seed=12)
    return sc, FusionConfig.from_scenario(sc)


def _one_by_one(cfg, records):
    ekf = EkfEstimator(cfg)
    states = []
    for r in records:
        try:
            ekf.process(r)
        except LumenposeError as exc:
            ekf.refused.append((r, exc))
        if type(r) is ImuSample and ekf.initialized:
            states.append((ekf.t_now_s, ekf.state_now()))
    ekf.flush()
    return ekf, states


def _in_batches(cfg, records, n: int):
    """As a node takes a wire stream: IMU samples in batches of up to ``n``, each batch
    sent before any detection after it."""
    ekf = EkfEstimator(cfg)
    states, held = [], []

    def send():
        if not held:
            return
        t = np.array([s.t_s for s in held])
        g = np.array([s.gyro_rad_s for s in held])
        a = np.array([s.accel_m_s2 for s in held])
        res = ekf.process_batch(t, g, a, states=True)
        states.extend((s.t_s, s) for s in res.states if s is not None)
        held.clear()
        return res

    refused = 0
    for r in records:
        if type(r) is ImuSample:
            held.append(r)
            if len(held) == n:
                refused += len(send().refused)
            continue
        res = send()
        refused += len(res.refused) if res else 0
        try:
            ekf.process(r)
        except LumenposeError:
            pass
    res = send()
    refused += len(res.refused) if res else 0
    ekf.flush()
    return ekf, states, refused


def _assert_same(e1, e2):
    t1, t2 = e1.trajectory(), e2.trajectory()
    assert len(t1) == len(t2) > 100
    np.testing.assert_array_equal(t1.times, t2.times)
    np.testing.assert_array_equal(np.array(t1.p_m), np.array(t2.p_m))  # to the last bit
    np.testing.assert_array_equal(np.array(t1.cov), np.array(t2.cov))
    assert e1.counters == e2.counters


def test_batches_of_ten_give_the_one_by_one_result_and_states(flight):
    sc, cfg = flight
    e1, s1 = _one_by_one(cfg, sc.records)
    e2, s2, refused = _in_batches(cfg, sc.records, 10)
    _assert_same(e1, e2)
    assert refused == 0
    # the state after every sample, at its time: the one-by-one state_now there
    by_t = {t: s for t, s in s1}
    for t, s in s2:
        ref = by_t[t]
        np.testing.assert_array_equal(s.p_m, ref.p_m)
        np.testing.assert_array_equal(s.cov, ref.cov)
    assert len(s2) == len(s1)


def test_run_batches_the_samples_between_detections_with_the_same_result(flight):
    sc, cfg = flight
    e1, _ = _one_by_one(cfg, sc.records)
    e2 = EkfEstimator(cfg)
    e2.run(sc.records)
    _assert_same(e1, e2)


def test_late_and_clipped_samples_in_a_batch_take_the_one_sample_path(flight):
    """A batch with a sample beyond the IMU's range (refused alone, counted), and every
    50th IMU sample arriving 15 ms late, after the detections and samples after it (a
    replay each)."""
    sc, cfg = flight
    recs = list(sc.records)
    imu = [i for i, r in enumerate(recs) if type(r) is ImuSample]
    clip = imu[len(imu) // 2]
    recs[clip] = replace(recs[clip], accel_m_s2=np.full(3, 2 * cfg.imu.accel_range_m_s2))
    late = {id(recs[i]) for i in imu[::50]}
    arrival = sorted(recs, key=lambda r: r.t_s + (0.015 if id(r) in late else 0.0))
    e1, _ = _one_by_one(cfg, arrival)
    e2, _, refused = _in_batches(cfg, arrival, 10)
    _assert_same(e1, e2)
    imu_refused = [type(e).__name__ for r, e in e1.refused if type(r) is ImuSample]
    assert refused == len(imu_refused) and "InputError" in imu_refused
    assert e2.counters.out_of_range == 1 and e2.counters.replays > 10


def test_a_malformed_batch_is_refused_whole_with_a_clear_error(flight):
    _, cfg = flight
    ekf = EkfEstimator(cfg)
    with pytest.raises(InputError, match="non-finite"):
        ekf.process_batch([0.0, 0.001], [[0, 0, 0], [0, np.nan, 0]], np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"shape \(2, 3\)"):
        ekf.process_batch([0.0, 0.001], np.zeros((2, 2)), np.zeros((2, 3)))
    assert ekf.counters.imu == 0
