import numpy as np
import pytest

from lumenpose.fusion.numerical import numerical_jacobian
from lumenpose.sensors.errors import GeometryError, InputError
from lumenpose.sensors.psd import (
    PsdCamera,
    anode_split,
    impact_from_anodes,
    impact_from_anodes_jacobian,
)

CAM = PsdCamera.paper()


def test_paper_defaults():
    assert CAM.focal_length_m == 7.08e-3
    assert CAM.usable_radius_m == 3.5e-3
    assert (CAM.size_x_m, CAM.size_y_m) == (9e-3, 9e-3)


def test_projection_convention_is_f_px_over_pz_plus_c():
    cam = PsdCamera(focal_length_m=7e-3, cx_m=1e-4, cy_m=-2e-4)
    m = cam.project(np.array([0.3, -0.2, 2.0]))[0]
    assert m == pytest.approx([7e-3 * 0.15 + 1e-4, 7e-3 * -0.1 - 2e-4])


def test_bearing_and_impact_round_trip():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 3, 50)])
    m = CAM.project(pts)
    b = CAM.bearing(m)
    assert np.allclose(b, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-12)
    assert np.allclose(CAM.impact_from_bearing(b), m, atol=1e-15)


def test_projection_jacobian_matches_numerical():
    p = np.array([0.4, -0.3, 2.2])
    assert np.allclose(
        CAM.jacobian(p)[0],
        numerical_jacobian(lambda q: CAM.project(q)[0], p),
        rtol=1e-6,
        atol=1e-12,
    )


def test_distortion_round_trip_and_it_moves_points():
    cam = PsdCamera(k1=-0.12, k2=0.03, k3=-0.004, p1=1e-3, p2=-5e-4)
    rng = np.random.default_rng(1)
    m = rng.uniform(-3.4e-3, 3.4e-3, (200, 2))
    d = cam.distort(m)
    assert np.abs(d - m).max() > 1e-5
    assert np.allclose(cam.undistort(d), m, atol=1e-12)


def test_in_view_uses_usable_radius_and_front():
    H = 2.478
    r_edge = CAM.footprint_radius_m(H)  # R = l H / f
    assert r_edge == pytest.approx(3.5e-3 * H / 7.08e-3)
    ok = CAM.in_view(np.array([[0.99 * r_edge, 0, H], [1.01 * r_edge, 0, H], [0, 0, -H]]))
    assert ok.tolist() == [True, False, False]


def test_anode_model_inverts_exactly_with_corrected_eq1_eq2():
    rng = np.random.default_rng(2)
    m = rng.uniform(-4e-3, 4e-3, (100, 2))
    frac = anode_split(m)
    assert np.allclose(frac.sum(axis=1), 1.0)
    assert np.all(frac > 0)
    for gain in (1.0, 3.7e-6):
        assert np.allclose(impact_from_anodes(gain * frac), m, atol=1e-15)


def test_anode_printed_formula_without_brackets_is_wrong():
    # seed 001's printed Eq. (1) reads L_X (V_X2+V_Y1) - (V_X1+V_Y2) / (2 sum V): off by far
    m = np.array([[1e-3, -2e-3]])
    V = anode_split(m)[0]
    x1, x2, y1, y2 = V
    printed = (9e-3 * (x2 + y1) - (x1 + y2)) / (2 * V.sum())
    assert abs(printed - 1e-3) > 1e-1
    assert impact_from_anodes(V)[0, 0] == pytest.approx(1e-3)


def test_anode_jacobian_matches_numerical():
    V = anode_split(np.array([[1e-3, 2e-3]]))[0] * 2.0
    Jn = numerical_jacobian(lambda v: impact_from_anodes(v)[0], V, 1e-8)
    assert np.allclose(impact_from_anodes_jacobian(V)[0], Jn, rtol=1e-6, atol=1e-12)


def test_bad_input():
    with pytest.raises(InputError, match=r"\(N, 4\)"):
        impact_from_anodes(np.ones((2, 3)))
    with pytest.raises(InputError, match="positive sum"):
        impact_from_anodes(np.zeros(4))
    with pytest.raises(InputError, match="non-finite"):
        impact_from_anodes(np.array([1.0, np.nan, 1, 1]))
    with pytest.raises(GeometryError):
        PsdCamera(focal_length_m=-1.0)
    with pytest.raises(InputError):
        CAM.project(np.array([1.0, 2.0]))
