"""The simplified camera against hand-computed projections and against the paper's full matrix."""
import math

import numpy as np
import pytest

from pipeline.camera import PerspectiveCamera, SimpleCamera, parse_camera
from pipeline.errors import CameraError


def test_simple_camera_hand_computed():
    cam = SimpleCamera(focal_px=9657.0, center=(1000.0, 2000.0, 1931.4), u0=-2084.45, v0=-880.45)
    # A roof corner 30 m up, 100 m east and 50 m south of the nadir point.
    uv, depth = cam.project([[1100.0, 1950.0, 30.0]])
    d = 1931.4 - 30.0
    assert depth[0] == pytest.approx(d)
    assert uv[0, 0] == pytest.approx(-2084.45 + 9657.0 * 100.0 / d)
    assert uv[0, 1] == pytest.approx(-880.45 + 9657.0 * 50.0 / d)
    # The nadir point projects to (u0, v0) whatever its height.
    uv, _ = cam.project([[1000.0, 2000.0, 0.0], [1000.0, 2000.0, 120.0]])
    np.testing.assert_allclose(uv, [[-2084.45, -880.45]] * 2)


def test_offset_is_a_translation():
    cam = SimpleCamera(9657.0, (0.0, 0.0, 2000.0))
    pts = np.random.default_rng(0).uniform([-300, -300, 0], [300, 300, 150], (50, 3))
    a, _ = cam.project(pts)
    b, _ = cam.with_offset(12.5, -7.25).project(pts)
    np.testing.assert_allclose(b - a, np.tile([12.5, -7.25], (50, 1)))


def test_unproject_inverts_project():
    cam = SimpleCamera(9657.0, (10.0, 20.0, 2000.0), 300.0, 400.0)
    pts = np.random.default_rng(1).uniform([-300, -300, 0], [300, 300, 150], (20, 3))
    uv, _ = cam.project(pts)
    np.testing.assert_allclose(cam.unproject(uv, pts[:, 2]), pts, atol=1e-9)


def test_full_matrix_specialises_to_simple():
    cam = SimpleCamera(9657.0, (500.0, -250.0, 1931.0), -2084.45, -880.45)
    full = cam.to_perspective()
    pts = np.random.default_rng(2).uniform([0, -600, 0], [1000, 100, 150], (100, 3))
    np.testing.assert_allclose(full.project(pts)[0], cam.project(pts)[0], rtol=0, atol=1e-7)
    np.testing.assert_allclose(full.project(pts)[1], cam.project(pts)[1], atol=1e-9)


def test_full_matrix_hand_computed_with_skew():
    # K [R|t] with R = I, t = (0, 0, 10): M's rows per the paper's formula.
    cam = PerspectiveCamera(alpha=100.0, beta=200.0, u0=5.0, v0=7.0, theta=math.radians(60),
                            R=np.eye(3), t=np.array([0.0, 0.0, 10.0]))
    M = cam.matrix()
    cot, sin = 1 / math.tan(math.radians(60)), math.sin(math.radians(60))
    np.testing.assert_allclose(M[0], [100, -100 * cot, 5, 50])
    np.testing.assert_allclose(M[1], [0, 200 / sin, 7, 70])
    np.testing.assert_allclose(M[2], [0, 0, 1, 10])
    uv, depth = cam.project([[1.0, 2.0, 0.0]])
    assert depth[0] == 10
    assert uv[0, 0] == pytest.approx((100 - 200 * cot + 50) / 10)
    assert uv[0, 1] == pytest.approx((400 / sin + 70) / 10)


def test_parse_camera():
    cam, has, r = parse_camera({"focal_px": 9657, "center": [1, 2, 3000], "u0": 4, "v0": 5,
                                "search_radius_px": 32})
    assert has and r == 32 and cam.u0 == 4 and cam.center == (1.0, 2.0, 3000.0)
    cam, has, r = parse_camera({"focal_px": 9657, "center": [1, 2, 3000]})
    assert not has and r is None


@pytest.mark.parametrize("obj", [
    [], "x", {}, {"focal_px": 0, "center": [0, 0, 1]}, {"focal_px": -5, "center": [0, 0, 1]},
    {"focal_px": 9657}, {"focal_px": 9657, "center": [0, 0]}, {"focal_px": 9657, "center": [0, "a", 1]},
    {"focal_px": float("nan"), "center": [0, 0, 1]}, {"focal_px": 9657, "center": [0, 0, float("inf")]},
    {"focal_px": 9657, "center": [0, 0, 1], "u0": 3}, {"focal_px": 9657, "center": [0, 0, 1], "search_radius_px": 1e9},
    {"focal_px": 9657, "center": [0, 0, 1], "bogus": 1}, {"focal_px": True, "center": [0, 0, 1]},
])
def test_parse_camera_rejects(obj):
    with pytest.raises(CameraError):
        parse_camera(obj)
