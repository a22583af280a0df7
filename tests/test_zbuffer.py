"""The triangle z-buffer: fill rule, perspective-correct depth, occlusion, clipping, robustness."""
import numpy as np
import pytest

from pipeline.camera import SimpleCamera
from pipeline.errors import ParameterError
from pipeline.model_build import box_building, model_from_buildings
from pipeline.zbuffer import (
    ZBuffer,
    clip_near,
    coverage_counts,
    rasterize_triangles,
    rasterize_triangles_reference,
    render_zbuffer,
)


def _grid_mesh(xs, ys):
    """Two triangles per cell of a grid of vertices (alternating diagonals)."""
    P = np.stack(np.meshgrid(xs, ys), -1)
    tris = []
    for i in range(len(ys) - 1):
        for j in range(len(xs) - 1):
            a, b, c, d = P[i, j], P[i, j + 1], P[i + 1, j + 1], P[i + 1, j]
            tris += [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, b, d], [b, c, d]]
    return np.array(tris, float)


def test_kernel_matches_reference_on_random_triangles():
    rng = np.random.default_rng(1)
    T = 400
    uv = rng.uniform(-30, 130, (T, 3, 2))
    uv[::7] = np.round(uv[::7])  # vertices on pixel centres exercise the tie rule
    depth = rng.uniform(1, 20, (T, 3))
    depth[::11, 0] = -rng.uniform(1, 5, len(depth[::11]))  # partly behind the camera
    uv[5, 2] = np.nan  # non-finite vertex: skipped
    uv[6, 2] = uv[6, 1]  # zero area: skipped
    ids = rng.integers(0, 50, T).astype(np.int32)
    for persp in (True, False):
        a = rasterize_triangles(uv, depth, ids, (100, 120), perspective=persp)
        b = rasterize_triangles_reference(uv, depth, ids, (100, 120), perspective=persp)
        assert np.array_equal(a.face_id, b.face_id)
        assert np.array_equal(a.depth, b.depth)
        assert (a.face_id >= 0).mean() > 0.5


def test_shared_edges_cover_every_pixel_exactly_once():
    rng = np.random.default_rng(2)
    # jittered grid plus a grid whose vertices sit exactly on pixel centres and half pixels
    for xs, ys in (
        (np.sort(rng.uniform(-5, 70, 9)), np.sort(rng.uniform(-5, 50, 7))),
        (np.array([-3.0, 10.0, 10.5, 22.0, 40.0, 70.0]), np.array([-2.0, 7.0, 7.5, 30.0, 50.0])),
    ):
        xs[0], xs[-1], ys[0], ys[-1] = -5.0, 70.0, -5.0, 50.0  # mesh covers the whole tile
        tris = _grid_mesh(xs, ys)
        counts = coverage_counts(tris, np.arange(len(tris)), (40, 60), len(tris))
        assert counts.sum() == 40 * 60
        zb = rasterize_triangles(tris, np.ones(tris.shape[:2]), np.arange(len(tris)), (40, 60))
        assert (zb.face_id >= 0).all()


def test_fan_around_a_pixel_centre_vertex():
    # 12 triangles meeting at the pixel centre (20, 20), with spokes through pixel centres
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    rim = np.column_stack([20 + 30 * np.cos(ang), 20 + 30 * np.sin(ang)])
    rim[::3] = np.round(rim[::3])
    c = np.array([20.0, 20.0])
    tris = np.array([[c, rim[i], rim[(i + 1) % 12]] for i in range(12)])
    counts = coverage_counts(tris, np.arange(12), (41, 41), 12)
    assert counts.sum() == 41 * 41  # the tile lies inside the fan's rim (radius 30 > 20 sqrt 2)


def test_pixel_centre_rule_for_a_rectangle():
    # pixel centres strictly inside belong to it; on the edge: left and top edges only
    quad = np.array([[[2.0, 3.0], [9.0, 3.0], [9.0, 8.0]], [[2.0, 3.0], [9.0, 8.0], [2.0, 8.0]]])
    zb = rasterize_triangles(quad, np.ones((2, 3)), np.array([0, 0]), (12, 12))
    mask = zb.face_id == 0
    expect = np.zeros((12, 12), bool)
    expect[3:8, 2:9] = True  # rows 3..7, cols 2..8: top/left edges in, bottom/right out
    assert np.array_equal(mask, expect)
    # sub-pixel corners: only centres strictly inside
    quad2 = quad + 0.3
    zb2 = rasterize_triangles(quad2, np.ones((2, 3)), np.array([0, 0]), (12, 12))
    expect2 = np.zeros((12, 12), bool)
    expect2[4:9, 3:10] = True
    assert np.array_equal(zb2.face_id == 0, expect2)


def test_depth_is_perspective_correct():
    cam = SimpleCamera(focal_px=500.0, center=(0.0, 0.0, 100.0), u0=32.0, v0=32.0)
    # a steep plane close to the camera: linear depth interpolation would be far off
    tri = np.array([[-10.0, -10.0, 0.0], [10.0, -10.0, 0.0], [0.0, 10.0, 80.0]])
    uv, d = cam.project(tri)
    zb = rasterize_triangles(uv[None], d[None], np.array([3]), (64, 64))
    ys, xs = np.nonzero(zb.face_id == 3)
    assert len(xs) > 200
    # exact: intersect each pixel ray with the plane
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    r = np.column_stack([(xs - cam.u0) / cam.focal_px, -(ys - cam.v0) / cam.focal_px,
                         -np.ones(len(xs))])
    C = np.array(cam.center)
    t = (n @ tri[0] - n @ C) / (r @ n)
    np.testing.assert_allclose(zb.depth[ys, xs], t, rtol=2e-6)
    lin_err = np.abs(zb.depth[ys, xs] - t).max()
    assert lin_err < 1e-3
    # what linear interpolation would have given differs by metres somewhere
    bary_lin = rasterize_triangles(uv[None], d[None], np.array([3]), (64, 64), perspective=False)
    assert np.abs(bary_lin.depth[ys, xs] - t).max() > 1.0


def test_nearer_wins_in_either_order():
    a = np.array([[[0, 0], [30, 0], [0, 30]]], float)
    b = np.array([[[5, 5], [40, 5], [5, 40]]], float)
    da, db = np.full((1, 3), 5.0), np.full((1, 3), 3.0)
    for order in ((0, 1), (1, 0)):
        uv = np.concatenate([a, b])[list(order)]
        d = np.concatenate([da, db])[list(order)]
        ids = np.array([10, 20])[list(order)]
        zb = rasterize_triangles(uv, d, ids, (40, 40))
        assert zb.face_id[10, 10] == 20 and zb.depth[10, 10] == np.float32(3.0)
        assert zb.face_id[1, 1] == 10 and zb.depth[1, 1] == np.float32(5.0)
        assert zb.face_id[39, 39] == -1 and np.isinf(zb.depth[39, 39])


def test_partly_behind_camera_equals_clipping_in_model_space():
    cam = SimpleCamera(focal_px=200.0, center=(0.0, 0.0, 10.0), u0=50.0, v0=50.0)
    tri = np.array([[-3.0, -2.0, 5.0], [3.0, -2.0, 5.0], [0.0, 4.0, 14.0]])  # apex above camera
    uv, d = cam.project(tri)
    assert d[2] < 0
    zb = rasterize_triangles(uv[None], d[None], np.array([1]), (100, 100))
    # clip in model space at depth = near (z = Cz - near), then project: a quad
    near = 1e-3
    zc = 10.0 - near
    t0 = (zc - tri[0, 2]) / (tri[2, 2] - tri[0, 2])
    t1 = (zc - tri[1, 2]) / (tri[2, 2] - tri[1, 2])
    p0, p1 = tri[0] + t0 * (tri[2] - tri[0]), tri[1] + t1 * (tri[2] - tri[1])
    quad = np.array([[tri[0], tri[1], p1], [tri[0], p1, p0]])
    uq, dq = cam.project(quad.reshape(-1, 3))
    ref = rasterize_triangles(uq.reshape(2, 3, 2), dq.reshape(2, 3), np.array([1, 1]), (100, 100))
    assert (zb.face_id == 1).sum() > 1000
    assert (zb.face_id != ref.face_id).sum() <= 2
    same = (zb.face_id == 1) & (ref.face_id == 1)
    np.testing.assert_allclose(zb.depth[same], ref.depth[same], rtol=1e-5)


def test_clip_near_pieces():
    uv = np.zeros((3, 3, 2))
    uv[:, :, 0] = [[0, 10, 0]] * 3
    uv[:, :, 1] = [[0, 0, 10]] * 3
    d = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, -1.0], [1.0, -1.0, -1.0]])
    cu, cd, cid = clip_near(uv, d, np.arange(3, dtype=np.int32), near=0.5)
    assert sorted(cid.tolist()) == [0, 1, 1, 2]
    assert (cd >= 0.5 - 1e-12).all()
    # all behind: dropped
    cu, cd, cid = clip_near(uv, -np.abs(d) - 1, np.arange(3, dtype=np.int32))
    assert len(cid) == 0


def test_degenerate_input_does_not_crash():
    uv = np.array([[[1, 1], [5, 5], [9, 9]], [[1, 1], [1, 1], [1, 1]],
                   [[np.inf, 0], [0, 0], [0, 5]], [[1e30, -1e30], [-1e30, 1e30], [0, 1e30]]], float)
    zb = rasterize_triangles(uv, np.ones((4, 3)), np.arange(4), (16, 16))
    assert (zb.face_id[(zb.face_id >= 0)] == 3).all()  # only the huge triangle can draw
    empty = rasterize_triangles(np.zeros((0, 3, 2)), np.zeros((0, 3)), np.zeros(0, np.int32),
                                (4, 5))
    assert empty.face_id.shape == (4, 5) and (empty.face_id == -1).all()
    assert np.isinf(empty.depth).all() and empty.depth.dtype == np.float32


def test_input_validation():
    with pytest.raises(ParameterError):
        rasterize_triangles(np.zeros((2, 4, 2)), np.zeros((2, 4)), np.zeros(2), (4, 4))
    with pytest.raises(ParameterError):
        rasterize_triangles(np.zeros((2, 3, 2)), np.zeros((2, 2)), np.zeros(2), (4, 4))
    with pytest.raises(ParameterError):
        rasterize_triangles(np.zeros((2, 3, 2)), np.zeros((2, 3)), np.zeros(3), (4, 4))
    with pytest.raises(ParameterError):
        rasterize_triangles(np.zeros((2, 3, 2)), np.zeros((2, 3)), np.zeros(2), (0, 4))


def test_render_zbuffer_box_roof_at_nadir():
    cam = SimpleCamera(focal_px=1000.0, center=(0.0, 0.0, 200.0), u0=40.0, v0=40.0)
    model = model_from_buildings([box_building((-4.0, -3.0, 0.0), (8.0, 6.0, 100.0), "A")])
    zb = render_zbuffer(model, cam, (80, 80))
    assert isinstance(zb, ZBuffer) and zb.face_id.dtype == np.int32
    roof = [f.id for f in model.faces if f.kind == "roof"][0]
    # the roof at depth 100 projects to u in [0, 80), v in [10, 70): the whole width
    ys, xs = np.nonzero(zb.face_id == roof)
    assert xs.min() == 0 and xs.max() == 79 and ys.min() == 10 and ys.max() == 69
    np.testing.assert_allclose(zb.depth[zb.face_id == roof], 100.0, rtol=1e-6)
    # at the nadir no wall shows: every box wall faces away from the centre of the view
    assert not np.isin(zb.face_id, [f.id for f in model.faces if f.kind == "wall"]).any()
    counts = zb.visible_counts(len(model.faces))
    assert counts[roof] == len(xs) and counts.sum() == (zb.face_id >= 0).sum()
