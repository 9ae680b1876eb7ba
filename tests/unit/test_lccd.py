import numpy as np
import pytest

from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.errors import GeometryError, InputError
from lumenpose.sensors.frames import transform_to
from lumenpose.sensors.layouts import ccd_paper_anchors
from lumenpose.sensors.lccd import LinearCcdSensor, Odiu
from lumenpose.sensors.paper_tables import CCD_TABLE3_MM, CCD_TABLE4_MM, CCD_TABLE5, ccd_pose_set

SENSOR = LinearCcdSensor.paper()
ANCHORS = ccd_paper_anchors()


def test_table1_geometry_focal_length_and_ranges():
    for u in SENSOR.units:
        assert u.focal_length_m == pytest.approx(0.050)
        lo, hi = u.range_m
        assert hi - lo == pytest.approx(0.030)
        assert min(abs(lo), abs(hi)) == pytest.approx(0.060)


def test_table3_readings_at_p1_within_0p011_mm():
    R, t = ccd_pose_set(0)
    for anchor, expected in CCD_TABLE3_MM.items():
        p = transform_to(R, t, ANCHORS[anchor - 1])
        got = SENSOR.project_raw(p)[0] * 1e3
        assert np.abs(got - np.array(expected)).max() < 0.011, (anchor, got, expected)


def test_table3_validity_only_p4_is_out_of_range():
    R, t = ccd_pose_set(0)
    _, valid = SENSOR.project(transform_to(R, t, ANCHORS[[0, 1, 6]]))
    assert valid.tolist() == [[True] * 4, [True] * 4, [True, True, True, False]]


def test_table4_anchor_points_in_sensor_frame_at_p1():
    R, t = ccd_pose_set(0)
    for anchor, expected in CCD_TABLE4_MM.items():
        p = transform_to(R, t, ANCHORS[[anchor - 1]])[0] * 1e3
        assert np.abs(p - np.array(expected)).max() < 0.011
        # Table 3's printed (2-decimal) readings of CCD1-3 give Table 4 back to within
        # their resolution: errors below 3 sigma for a 0.01 mm reading uncertainty
        r = np.array(CCD_TABLE3_MM[anchor]) * 1e-3
        r[3] = np.nan
        tri = SENSOR.triangulate(r, sigma_m=1e-5)
        err = tri.point_m * 1e3 - np.array(expected)
        assert np.all(np.abs(err) < 3e3 * np.sqrt(np.diag(tri.covariance_m2)))


@pytest.mark.parametrize("k", range(10))
def test_table5_anchors_in_view_exactly(k):
    R, t = ccd_pose_set(k)
    seen = np.flatnonzero(SENSOR.measurable(transform_to(R, t, ANCHORS))) + 1
    assert tuple(seen.tolist()) == CCD_TABLE5[k]


def test_figure4_closest_distance_300_mm_and_square_layers():
    assert SENSOR.closest_measurable_height() == pytest.approx(0.300, abs=2e-4)
    assert SENSOR.closest_measurable_height(min_units=4) == pytest.approx(0.300, abs=2e-4)
    assert not SENSOR.measurable(np.array([0.0, 0.0, 0.29]))[0]
    for h in (0.5, 1.0, 2.0, 3.0):
        w4 = SENSOR.fov_half_width(h, 0, min_units=4)
        assert w4 == pytest.approx(0.3 * (h - 0.05) - 0.075, abs=1e-9)
        assert SENSOR.fov_half_width(h, 1, min_units=4) == pytest.approx(w4, abs=1e-9)
        xy, ok = SENSOR.fov_layer(h, n=41, min_units=4)
        inside = np.all(np.abs(xy) < w4 - 1e-9, axis=1)
        edge = np.any(np.abs(np.abs(xy) - w4) < 1e-9, axis=1)
        assert np.array_equal(ok[~edge], inside[~edge])  # the 4-unit layer is a square
        # the Table 5 rule (>= 3 units) adds 150 mm-wide arms along the axes
        assert SENSOR.fov_half_width(h, 0) == pytest.approx(w4 + 0.150, abs=1e-9)


def test_projection_triangulation_round_trip_random_points():
    rng = np.random.default_rng(3)
    pts = np.column_stack(
        [rng.uniform(-0.4, 0.4, 300), rng.uniform(-0.4, 0.4, 300), rng.uniform(0.8, 3.5, 300)]
    )
    r, valid = SENSOR.project(pts)
    n = 0
    for k in np.flatnonzero(valid.sum(axis=1) >= 3):
        tri = SENSOR.triangulate(r[k])
        assert np.allclose(tri.point_m, pts[k], atol=1e-9)
        n += 1
    assert n > 100


def test_reading_jacobian_matches_numerical_derivative():
    rng = np.random.default_rng(4)
    for _ in range(20):
        p = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.5, 3)])
        J = SENSOR.jacobian(p)[0]
        Jn = numerical_jacobian(lambda q: SENSOR.project_raw(q)[0], p)
        assert np.allclose(J, Jn, rtol=1e-6, atol=1e-10)


@pytest.mark.long  # ~3 s of CPU: make test-long (make test stays in 4 min)
def test_triangulation_covariance_matches_monte_carlo():
    rng = np.random.default_rng(5)
    p = np.array([0.1, -0.05, 2.0])
    r0 = SENSOR.project(p)[0][0]
    sigma = 1e-6
    samples = np.array(
        [SENSOR.triangulate(r0 + rng.normal(0, sigma, 4), sigma).point_m for _ in range(2000)]
    )
    cov_mc = np.cov(samples.T)
    cov = SENSOR.triangulate(r0, sigma).covariance_m2
    assert np.allclose(np.diag(cov_mc), np.diag(cov), rtol=0.1)
    # depth is the weak direction (~20x the lateral sigma for this geometry)
    assert np.sqrt(cov[2, 2]) > 10 * np.sqrt(cov[0, 0])


def test_three_units_suffice_dead_unit_is_just_absent():
    p = np.array([0.05, 0.02, 1.5])
    r = SENSOR.project(p)[0][0]
    for dead in range(4):
        rr = r.copy()
        rr[dead] = np.nan
        assert np.allclose(SENSOR.triangulate(rr).point_m, p, atol=1e-9)


def test_invalid_points_are_nan_never_an_exception():
    pts = np.array(
        [
            [0.0, 0.0, 0.03],  # between CCD and lens: behind the lens
            [0.0, 0.0, -1.0],  # below the sensor
            [5.0, 5.0, 1.0],
        ]
    )  # far outside the range
    r, valid = SENSOR.project(pts)
    assert not valid.any() and np.isnan(r).all()


def test_bad_input_raises_precise_errors():
    with pytest.raises(InputError, match=r"shape \(N, 3\)"):
        SENSOR.project(np.zeros((2, 2)))
    with pytest.raises(InputError, match="non-finite"):
        SENSOR.project(np.array([0.0, np.nan, 1.0]))
    with pytest.raises(InputError, match=">= 3 valid readings"):
        SENSOR.triangulate([0.07, np.nan, np.nan, -0.07])
    with pytest.raises(InputError, match="4 entries"):
        SENSOR.triangulate([0.07, 0.07, 0.07])
    with pytest.raises(GeometryError, match="perpendicular"):
        Odiu(np.zeros(3), np.array([0.03, 0, 0]), np.array([0, 0, 0.05]), np.array([0.01, 0, 0.05]))
    with pytest.raises(GeometryError, match="at least 3"):
        LinearCcdSensor(SENSOR.units[:2])


def test_quantised_sensor_rounds_to_pixel_centres():
    q = LinearCcdSensor.paper(pixel_pitch_m=1e-5)
    p = np.array([0.05, 0.02, 1.5])
    r_exact = SENSOR.project(p)[0][0]
    r_q = q.project(p)[0][0]
    assert np.abs(r_q - r_exact).max() <= 0.5e-5 + 1e-12
    assert not np.allclose(r_q, r_exact, atol=1e-8)


def test_pinhole_form_equals_the_plane_crossing_definition():
    # every point with reading s lies in the plane spanned by the lens axis and the CCD point
    rng = np.random.default_rng(9)
    pts = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 3, 50)])
    for u in SENSOR.units:
        s = u.reading_raw(pts)
        for p, si in zip(pts, s, strict=True):
            n, off = u.plane(si)
            assert abs(n @ p - off) < 1e-12
