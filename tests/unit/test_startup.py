"""The start-up graph: few anchors, untriangulable readings, symmetric layouts, restarts."""

import numpy as np
import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate, pose_error
from lumenpose.fusion.snapshot import ccd_levelled_poses, ccd_ml_pose
from lumenpose.fusion.startup import GraphInitializer
from lumenpose.sensors.frames import so3_exp, so3_log
from lumenpose.sensors.imu import INSTANTANEOUS
from lumenpose.sensors.layouts import Layout, sparse_room
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import CcdSchedule, preset, sensor_pose, simulate

INST200 = {"imu_rate_hz": 200.0, "imu_semantics": INSTANTANEOUS}


def _rot_err_deg(A, B) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(A.T @ B))))


def _three_anchors() -> Layout:
    room = sparse_room()
    keep = [2, 4, 5]  # three of the four above the room's centre
    return Layout(np.array(keep), np.array([room.position(i) for i in keep]), np.full(3, np.nan))


def test_levelled_seeds_recover_the_pose_from_two_units_per_anchor():
    """The sparse room's readings: each anchor on two units only, so nothing can be
    triangulated. From the up axis (tilted by 3 deg, as motion in the window would) the
    levelled solve's best seed refines to the true pose; the room's symmetry about its
    centre leaves a second yaw 180 deg away that fits as well."""
    cfg = preset("walk", "ccd", 1.0, layout=sparse_room(), **INST200)
    sc = simulate(cfg, seed=1)
    dets = [r for r in sc.records if isinstance(r, CcdDetection)][:8]
    assert all(int(r.valid.sum()) == 2 for r in dets)
    R, t = sensor_pose(cfg, dets[0].t_s)
    X = np.array([sc.layout.position(r.anchor_id) for r in dets])
    U = np.array([r.readings_m for r in dets])
    with pytest.raises(Exception, match="read by >= 3 units"):
        ccd_ml_pose(sc.ccd_sensor, X, U, 1e-6)
    up = so3_exp([0.05, 0.0, 0.0]) @ R.T @ np.array([0.0, 0.0, 1.0])
    seeds = ccd_levelled_poses(sc.ccd_sensor, X, U, up, candidates=2)
    sols = [ccd_ml_pose(sc.ccd_sensor, X, U, 1e-6, init=s) for s in seeds]
    yaws = sorted(_rot_err_deg(s.R, R) for s in sols)
    assert yaws[0] < 0.05 and abs(yaws[1] - 180.0) < 1.0
    best = min(sols, key=lambda s: _rot_err_deg(s.R, R))
    assert np.linalg.norm(best.t - t) < 1e-3
    assert abs(sols[0].cost - sols[1].cost) < 5.0  # the two fit equally well


def test_the_sparse_room_starts_once_the_motion_breaks_its_symmetry():
    """Eight anchors, four in view, each read by two units: the start-up graph refuses
    the window at the room's centre (two yaws fit), starts once the walk has moved, and
    the filter's first state is within its covariance."""
    cfg = preset("walk", "ccd", 3.0, layout=sparse_room(), **INST200)
    sc = simulate(cfg, seed=1)
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    tr = ekf.run(sc.records)
    assert ekf.counters.resets == 0
    assert 0.2 < tr.t_s[0] < 1.0
    s = cfg.trajectory.state(tr.t_s[0])
    e = tr.p_m[0] - s.p_m
    P = tr.R[0] @ tr.cov[0][3:6, 3:6] @ tr.R[0].T  # body -> world
    assert e @ np.linalg.solve(P, e) < 16.0  # chi2(3) at 99.9 %
    assert ate(tr, sc.truth_at, tr.t_s[0]).pos_rmse_m < 0.5e-3


def test_three_anchors_in_view_at_30_detections_per_s_start_the_filter():
    """Three anchors, each read by two units, one detection every 33 ms: 6 readings per
    0.1 s for 6 unknowns, no snapshot can start. The IMU-aided graph starts within half a
    second, with a covariance that holds (mean NEES near its 6 dof)."""
    lay = _three_anchors()
    cfg = preset("hover", "ccd", 3.0, layout=lay, ccd=CcdSchedule(slot_s=1 / 30), **INST200)
    sc = simulate(cfg, seed=2)
    n_det = sum(isinstance(r, CcdDetection) for r in sc.records)
    assert 28 <= n_det / 3.0 <= 31
    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    tr = ekf.run(sc.records)
    assert ekf.counters.resets == 0 and tr.t_s[0] < 0.5
    acc = ate(tr, sc.truth_at, tr.t_s[0])
    assert acc.pos_rmse_m < 2e-3
    assert 2.0 < acc.nees_mean < 12.0


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_a_restart_waits_for_a_window_that_determines_the_state():
    """A restart in the 2 m/s, 200 deg/s flight where 30 ms hold three detections of one
    or two units each: the start-up graph refuses the first tries (doubling the window
    inside each), and starts on a window that determines the state: sub-millimetre, with
    a covariance that covers the error, velocity within 5 cm/s."""
    sc = simulate(preset("flight", "ccd", 4.5), seed=1)
    cfg = FusionConfig.from_scenario(sc)
    g = GraphInitializer(cfg, restart=True)
    init = None
    for r in (r for r in sc.records if 3.84 <= r.t_s <= 4.2):
        init = g.add(r)
        if init is not None:
            break
    assert init is not None and g.failures["DegenerateGeometryError"] >= 1  # refused first
    s = sc.config.trajectory.state(init.t_s)
    e = init.nav.pose().translation() - s.p_m
    assert np.linalg.norm(e) < 1e-3
    P = s.R @ init.P[3:6, 3:6] @ s.R.T
    assert e @ np.linalg.solve(P, e) < 16.0
    assert np.linalg.norm(init.nav.velocity() - s.v_m_s) < 0.05


@pytest.mark.parametrize(
    "case, t0_s",
    [
        # an instantaneous IMU at 100 Hz: the first state's rate is its own sample's
        # (the graph held the one before it: 1.3 mrad off, NEES ~100)
        ("flight 100 Hz instantaneous", 3.1),
        # a snapshot 0.4 m off its 5 cm prior: the noise scale is the readings' own, the
        # second solve's prior on the first's solution (it was: scale 18, NEES 138)
        pytest.param("flight 1 kHz", 7.16, marks=pytest.mark.long),
        # 3-4 anchors on two units each: the levelled seed stands where the ML snapshot
        # is singular (only the 160 deg mirror was left: 1 m off, NEES 1e9)
        pytest.param("sparse walk 200 Hz", 5.7, marks=pytest.mark.long),
    ],
)
def test_a_late_start_hands_over_a_covariance_that_covers_its_error(case, t0_s):
    """A node that joins in flight: the start-up graph's last state, handed to the
    filter, is within its covariance (attitude, position, velocity: chi2(9) at 99.9 %) on
    two seeds, and its noise scale says the readings are as stated."""
    kw = {
        "flight 100 Hz instantaneous": ("flight", {"imu_rate_hz": 100.0,
                                                   "imu_semantics": INSTANTANEOUS}),
        "flight 1 kHz": ("flight", {}),
        "sparse walk 200 Hz": ("walk", {"layout": sparse_room(), **INST200}),
    }[case]  # fmt: skip
    for seed in (0, 1):
        sc = simulate(preset(kw[0], "ccd", t0_s + 1.5, **kw[1]), seed)
        g = GraphInitializer(FusionConfig.from_scenario(sc))
        init = None
        for r in (r for r in sc.records if r.t_s >= t0_s):
            if (init := g.add(r)) is not None:
                break
        assert init is not None
        R, p, v = sc.truth_at(init.t_s)[:3]
        pose = init.nav.pose()
        e = np.r_[
            pose_error(R, p, pose.rotation().matrix(), pose.translation()), init.nav.velocity() - v
        ]
        assert e @ np.linalg.solve(init.P[:9, :9], e) < 27.9, (seed, e)
        assert max(init.noise_scales.values()) < 1.5


def test_without_imu_the_start_is_the_snapshot_at_rest():
    """No IMU sample in the window: the paper's snapshot starts the filter at rest, with
    the motion sigmas in its covariance."""
    sc = simulate(preset("hover", "ccd", 1.0), seed=1)
    cfg = FusionConfig.from_scenario(sc)
    g = GraphInitializer(cfg)
    init = None
    for r in sc.records:
        if not isinstance(r, ImuSample):
            init = init or g.add(r)
    assert init is not None
    assert np.allclose(init.nav.velocity(), 0.0)
    assert np.sqrt(init.P[3, 3]) >= cfg.init_motion_sigma_m
    s = sc.config.trajectory.state(init.t_s)
    assert np.linalg.norm(init.nav.pose().translation() - s.p_m) < cfg.init_motion_sigma_m


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_a_first_start_in_flight_is_seen_by_the_imu_and_takes_the_restart_parameters():
    """A node that joins an agent in flight (2 m/s, 200 deg/s): its IMU shows the motion,
    so the start-up takes the restart's short window and wide priors and starts within
    0.2 s of records, on the truth; at rest it keeps the first start's."""
    sc = simulate(preset("flight", "ccd", 4.5), seed=1)
    cfg = FusionConfig.from_scenario(sc)
    g = GraphInitializer(cfg)
    init = None
    for r in (r for r in sc.records if r.t_s >= 4.0):
        init = g.add(r)
        if init is not None:
            break
    assert g.moving and g.window_s == cfg.restart_window_s
    assert init is not None and init.t_s < 4.2
    s = sc.config.trajectory.state(init.t_s)
    assert np.linalg.norm(init.nav.pose().translation() - s.p_m) < 2e-3
    at_rest = GraphInitializer(cfg)
    for r in sc.records[:100]:  # the first 0.1 s: still at rest
        at_rest.add(r)
    assert not at_rest.moving and at_rest.window_s == cfg.init_window_s
