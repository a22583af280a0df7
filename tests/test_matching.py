"""Tests of pipeline.matching: exact branch and bound, hidden lines, partial HD, sub-pixel, errors."""
from __future__ import annotations

import math

import cv2

import numpy as np
import pytest
from scipy import ndimage

from pipeline import matching as M
from pipeline.camera import SimpleCamera
from pipeline.errors import CameraError, InputError, ParameterError
from pipeline.model_build import box_building, model_from_buildings

F = 9657.0  # ADS40 focal length in px
ALT = 2000.0  # flying height, m


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def random_boxes(rng, n, tile=512, margin=40.0):
    """``n`` random boxes whose projection fits in a ``tile`` px square with ``margin``."""
    extent = (tile - 2 * margin) * ALT / F - 20.0  # metres, leaving room for size and lean
    blds = []
    for i in range(n):
        x, y = rng.uniform(0, extent, 2)
        size = (rng.uniform(5, 14), rng.uniform(5, 14), rng.uniform(4, 30))
        blds.append(box_building((x, y, 0.0), size, f"b{i}", yaw_deg=rng.uniform(0, 90)))
    return model_from_buildings(blds)


def placed_camera(model, tile=(512, 512), margin=30.0, nadir=(-250.0, 60.0), frac=(0.37, 0.61)):
    """A camera whose projection puts the model's projected bbox at ``margin`` px in the tile."""
    cam = SimpleCamera(F, (nadir[0], nadir[1], ALT))
    tris, _ = model.triangles()
    uv, _ = cam.project(tris.reshape(-1, 3))
    u0 = margin - uv[:, 0].min() + frac[0]
    v0 = margin - uv[:, 1].min() + frac[1]
    return cam.with_offset(u0, v0)


def edge_image(model, cam, shape, params=M.MatchParams(), keep=None):
    """Edge mask: the visible model-edge samples at the camera's offset, rounded to pixels."""
    me = M.model_edge_samples(model, cam, params)
    uv = me.uv[me.visible]
    if keep is not None:
        uv = uv[keep(me.edge[me.visible])]
    p = np.rint(uv + [cam.u0, cam.v0]).astype(int)
    ok = (p[:, 0] >= 0) & (p[:, 0] < shape[1]) & (p[:, 1] >= 0) & (p[:, 1] < shape[0])
    mask = np.zeros(shape, bool)
    mask[p[ok, 1], p[ok, 0]] = True
    return mask


def add_clutter(rng, mask, n_lines, length=25, n_dots=0):
    import cv2

    m = mask.astype(np.uint8)
    h, w = mask.shape
    for _ in range(n_lines):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a = rng.uniform(0, np.pi)
        L = rng.uniform(0.3, 1) * length
        cv2.line(m, (int(x), int(y)), (int(x + L * np.cos(a)), int(y + L * np.sin(a))), 1, 1)
    if n_dots:
        m[rng.integers(0, h, n_dots), rng.integers(0, w, n_dots)] = 1
    return m.astype(bool)


# ---------------------------------------------------------------------------------------------
# distance field, pyramid, scoring kernel
# ---------------------------------------------------------------------------------------------

def test_distance_field_is_exact_squared_edt_on_the_padded_tile():
    rng = np.random.default_rng(11)
    mask = rng.random((37, 53)) < 0.01
    mask[5, 7] = True
    df = M.distance_field(mask, 6.5)
    assert df.pad == 8 and df.cap2 == 42 and df.planes == 1
    big = np.zeros(df.d2.shape[1:], bool)
    big[df.pad:-df.pad, df.pad:-df.pad] = mask
    ref = ndimage.distance_transform_edt(~big) ** 2
    np.testing.assert_array_equal(df.d2[0], np.minimum(np.rint(ref), 42))
    # d: the distance below the cap, the cap itself for the capped values
    np.testing.assert_allclose(df.d[0], np.where(ref >= 42, 6.5, np.sqrt(ref)), atol=1e-5)
    # beyond the padding everything is farther than the cap
    assert (df.d2[0, 0] == 42).all() and (df.d2[0, :, -1] == 42).all()


@pytest.mark.parametrize("cap2", [1, 9, 42, 225, 300, 10000])
def test_capped_edt_kernel_equals_scipy(cap2):
    rng = np.random.default_rng(cap2)
    for density in (0.0, 0.002, 0.05, 0.3):
        edge = rng.random((41, 67)) < density
        got = M.capped_squared_edt(edge, cap2)
        assert got.dtype == (np.uint8 if cap2 <= 255 else np.uint16)
        if edge.any():
            ref = np.rint(ndimage.distance_transform_edt(~edge) ** 2)
        else:
            ref = np.full(edge.shape, np.inf)
        np.testing.assert_array_equal(got, np.minimum(ref, cap2))


def test_plane_of_direction_is_the_nearest_centre():
    theta = np.radians([0.0, 10.0, 22.4, 22.6, 44.0, 46.0, 89.0, 91.0, 134.0, 136.0, 170.0, 179.9])
    np.testing.assert_array_equal(M.plane_of_direction(theta, 4),
                                  [0, 0, 0, 1, 1, 1, 2, 2, 3, 3, 0, 0])
    np.testing.assert_array_equal(M.plane_of_direction(theta + np.pi, 4),
                                  M.plane_of_direction(theta, 4))  # directions are modulo pi
    assert (M.plane_of_direction(theta, 1) == 0).all()


def test_orientation_planes_keep_every_edge_within_the_tolerance():
    # A model edge's plane holds every image edge within the tolerance of the edge's direction
    # (and the planes are no wider than needed: a perpendicular edge is never in it).
    rng = np.random.default_rng(14)
    phi = rng.uniform(0, np.pi, 4000)
    mask = np.ones((40, 100), bool)
    for planes, tol in ((2, 10.0), (4, 11.25), (8, 5.0)):
        member = M.orientation_planes(mask, phi.reshape(mask.shape), planes, tol)
        theta = rng.uniform(0, np.pi, 300)  # model edge directions
        p = M.plane_of_direction(theta, planes)
        diff = np.abs((phi[None] - theta[:, None] + np.pi / 2) % np.pi - np.pi / 2)
        m = member.reshape(planes, -1)[p]  # (300, 4000): in the sample's plane?
        assert m[diff <= np.radians(tol)].all()
        assert not m[diff > np.pi / (2 * planes) * 2 + np.radians(tol) + 1e-9].any()


def test_oriented_distance_field_from_gradients_equals_the_reference_planes():
    rng = np.random.default_rng(15)
    mask = rng.random((50, 60)) < 0.08
    gx = rng.normal(size=mask.shape).astype(np.float32)
    gy = rng.normal(size=mask.shape).astype(np.float32)
    df = M.distance_field(mask, 7.0, planes=4, gradients=(gx, gy), tolerance_deg=11.25)
    ref_planes = M.orientation_planes(mask, M.edge_directions(gx, gy), 4, 11.25)
    assert df.planes == 4 and df.tolerance_deg == 11.25
    for p in range(4):
        big = np.zeros(df.d2.shape[1:], bool)
        big[df.pad:-df.pad, df.pad:-df.pad] = ref_planes[p]
        ref = np.rint(ndimage.distance_transform_edt(~big) ** 2)
        np.testing.assert_array_equal(df.d2[p], np.minimum(ref, df.cap2))
    # an edge pixel is in 1 or 2 planes (they overlap by twice the tolerance)
    n = ref_planes.sum(axis=0)[mask]
    assert n.min() >= 1 and n.max() <= 2


def test_edge_directions_from_a_bare_mask():
    m = np.zeros((60, 60), bool)
    m[20, 5:55] = True  # horizontal
    m[5:55, 40] = True  # vertical
    rr = np.arange(5, 35)
    m[rr + 20, rr - 2] = True  # diagonal (down-right in image coordinates: 45 deg)
    d = np.full(m.shape, np.nan)
    d[m] = M.edge_directions_from_mask(m)
    assert np.allclose(np.degrees(d[20, 10:30]), 0, atol=2) or np.allclose(
        np.degrees(d[20, 10:30]), 180, atol=2)
    assert np.allclose(np.degrees(d[30:50, 40]), 90, atol=2)
    assert np.allclose(np.degrees(d[rr[8:-8] + 20, rr[8:-8] - 2]), 45, atol=3)


def test_box_min_pyramid_matches_brute_force():
    rng = np.random.default_rng(12)
    d2 = rng.integers(0, 50, (23, 31)).astype(np.uint8)
    E, sizes = M._pyramid(d2, [3, 6, 12, 16], 49)
    assert list(sizes) == [1, 2, 3, 4, 6, 8, 12, 16]
    big = np.full((23 + 16, 31 + 16), 49, np.uint8)
    big[:23, :31] = d2
    for j, s in enumerate(sizes):
        ref = np.array([[big[y:y + s, x:x + s].min() for x in range(31)] for y in range(23)])
        np.testing.assert_array_equal(E[j], ref)


def test_codes_are_the_thermometer_of_the_box_min_of_each_plane():
    rng = np.random.default_rng(16)
    P = 4
    d2 = rng.integers(0, 50, (P, 23, 31)).astype(np.uint8)
    taus = np.array([5, 20])
    codes = M._codes(d2, [2, 5, 8], taus, 49)
    my, mx = M._code_margins(codes.sizes)
    for j, side in enumerate(codes.sizes):
        for p in range(P):
            E, sizes = M._pyramid(d2[p], [side], 49)
            bm = E[list(sizes).index(side)]
            code = codes.C[j, my:my + 23, mx:mx + 31].astype(int)
            cls = codes.POP[(code >> (p * 2)) & 3]
            np.testing.assert_array_equal(cls, (bm > 5).astype(int) + (bm > 20))
        # the margins hold the code of the cap (above both thresholds, every plane)
        assert (codes.C[j, 0] == 0xFF).all() and (codes.C[j, :, -1] == 0xFF).all()
    np.testing.assert_array_equal(codes.LB, [0, 6, 21])
    assert codes.cls_out == 2


@pytest.mark.parametrize("planes", [1, 4])
def test_score_kernel_equals_numpy_reference(planes):
    rng = np.random.default_rng(13)
    mask = rng.random((60, 80)) < 0.02
    g = rng.normal(size=(2,) + mask.shape)
    df = M.distance_field(mask, 9.0, planes=planes, gradients=(g[0], g[1]))
    samples = np.column_stack([rng.integers(-30, 110, (400, 2)), rng.integers(0, planes, 400)])
    offsets = rng.integers(-60, 60, (300, 2))
    for k in (1, 57, 300, 400):
        h2, tt = M.score_offsets(df, samples, offsets, k)
        r2, rt = M.score_offsets_reference(df, samples, offsets, k)
        np.testing.assert_array_equal(h2, r2)
        np.testing.assert_array_equal(tt, rt)


# ---------------------------------------------------------------------------------------------
# branch and bound == exhaustive
# ---------------------------------------------------------------------------------------------

def _random_case(rng, planes=1):
    import cv2

    h, w = int(rng.integers(60, 110)), int(rng.integers(60, 110))
    m = np.zeros((h, w), np.uint8)
    segs = rng.uniform(0, 1, (int(rng.integers(4, 12)), 4)) * [w, h, w, h]
    for x0, y0, x1, y1 in segs:
        cv2.line(m, (int(x0), int(y0)), (int(x1), int(y1)), 1, 1)
    m[rng.integers(0, h, 20), rng.integers(0, w, 20)] = 1
    # samples: the same segments (a subset), shifted by an unknown offset, plus junk; each with
    # the orientation plane of its segment (the junk with random ones)
    true = rng.integers(-15, 16, 2)
    pts = []
    for x0, y0, x1, y1 in segs[: max(2, len(segs) - 3)]:
        n = int(max(2, math.hypot(x1 - x0, y1 - y0)))
        t = np.linspace(0, 1, n)
        p = M.plane_of_direction(np.arctan2(y1 - y0, x1 - x0), planes)
        pts.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), np.full(n, p)]))
    pts.append(np.column_stack([rng.uniform(0, 1, (30, 2)) * [w, h], rng.integers(0, planes, 30)]))
    pts = np.concatenate(pts)
    samples = np.unique(np.column_stack([np.rint(pts[:, :2] - true), pts[:, 2]]).astype(np.int64),
                        axis=0)
    return m.astype(bool), samples, true


@pytest.mark.parametrize("planes", [1, 4])
@pytest.mark.parametrize("seed", range(8))
def test_branch_and_bound_equals_exhaustive(seed, planes):
    rng = np.random.default_rng(100 + seed)
    mask, samples, true = _random_case(rng, planes)
    cap = float(rng.choice([5.0, 8.0, 12.5]))
    df = M.distance_field(mask, cap, planes=planes)  # directions from the mask itself
    frac = float(rng.choice([0.5, 0.75, 0.9, 1.0]))
    k = max(1, int(math.ceil(frac * len(samples))))
    margin = float(rng.choice([1.0, 2.0, 4.0]))
    rho = float(rng.choice([2.0, 4.0]))
    if seed % 2:
        win = M.search_window(samples[:, :2], mask.shape, guess=None, radius=None)  # whole tile
    else:
        g = true + rng.uniform(-6, 6, 2)
        win = M.search_window(samples[:, :2], mask.shape, guess=tuple(g),
                              radius=float(rng.uniform(8, 30)))
    ref, _ = M.search_exhaustive(df, samples, win, k, margin=margin, basin_radius=rho,
                                 max_candidates=4)
    for group_from, assume in ((2, 0), (3, 2), (99, 9), (4, 1)):
        got, evals, exact = M.search_bnb(df, samples, win, k, margin=margin, basin_radius=rho,
                                         max_candidates=4, group_from=group_from,
                                         first_assume=assume)
        assert exact
        np.testing.assert_array_equal(got, ref)
    n_off = len(win.offsets())
    if n_off > 2000 and ref[0, 2] < df.cap2:
        # (at the cap nothing can be pruned: the order then rests on the tie-break alone, whose
        # class-code bound is weak -- see search_bnb)
        assert evals < n_off / 2  # it did prune


@pytest.mark.parametrize("seed", range(3))
def test_branch_and_bound_equals_exhaustive_with_large_optimum(seed):
    # Clutter-free image, far-off samples: h2* well above the first assumptions, so the search
    # goes through several assumption rounds and their deferred cells.
    rng = np.random.default_rng(300 + seed)
    mask, samples, _ = _random_case(rng, 4)
    samples[:40, :2] += rng.integers(-6, 7, (40, 2))  # a part of the model does not match
    df = M.distance_field(mask, 10.0, planes=4)
    k = int(0.95 * len(samples))
    win = M.search_window(samples[:, :2], mask.shape, guess=None, radius=None)
    ref, _ = M.search_exhaustive(df, samples, win, k, max_candidates=3)
    got, _, exact = M.search_bnb(df, samples, win, k, max_candidates=3)
    assert exact and ref[0, 2] > 9
    np.testing.assert_array_equal(got, ref)


def _periodic_case(rng, pitch=20, rows=3, cols=8):
    """Rows of nearly equal rectangles (widths 12-14 px, pitch 20 px) and a model of the inner
    ones: the true offset matches exactly and the shifts by a pitch nearly (h2 = 1 or 2), well
    inside the confidence margin -- the periodic layouts where the runner-up proof is costly."""
    import cv2

    h, w = 40 + rows * 30, 80 + cols * pitch
    m = np.zeros((h, w), np.uint8)
    rects = []
    for r in range(rows):
        for c in range(cols):
            x0, y0 = 20 + c * pitch, 20 + r * 30
            rw, rh = 12 + (c % 2) + int(rng.integers(0, 2)), 18 + int(rng.integers(0, 2))
            cv2.rectangle(m, (x0, y0), (x0 + rw, y0 + rh), 1, 1)
            rects.append((x0, y0, rw, rh))
    m[rng.integers(0, h, 40), rng.integers(0, w, 40)] = 1
    true = np.array([7, -5])
    pts = []
    for x0, y0, rw, rh in rects[2:-2]:
        xs, ys = np.arange(x0, x0 + rw + 1), np.arange(y0, y0 + rh + 1)
        for y in (y0, y0 + rh):  # horizontal sides: plane 0, vertical sides: plane 2 (of 4)
            pts.append(np.column_stack([xs, np.full_like(xs, y), np.zeros_like(xs)]))
        for x in (x0, x0 + rw):
            pts.append(np.column_stack([np.full_like(ys, x), ys, np.full_like(ys, 2)]))
    s = np.unique(np.concatenate(pts), axis=0)
    s[:, :2] -= true
    return m.astype(bool), s, true


@pytest.mark.parametrize("seed", range(4))
def test_branch_and_bound_equals_exhaustive_with_runner_ups_inside_the_margin(seed,
                                                                             monkeypatch):
    rng = np.random.default_rng(400 + seed)
    mask, samples, true = _periodic_case(rng)
    df = M.distance_field(mask, 8.0, planes=4)
    k = int(math.ceil(0.7 * len(samples)))
    win = M.search_window(samples[:, :2], mask.shape, guess=tuple(true + [3.0, -2.0]),
                          radius=40.0)
    for mc, rho in ((3, 6.0), (4, 6.0), (2, 9.0)):
        ref, _ = M.search_exhaustive(df, samples, win, k, margin=2.0, basin_radius=rho,
                                     max_candidates=mc)
        assert ref[0, 2] == 0 and len(ref) == mc and ref[1:, 2].max() <= 2  # within the margin
        for group_from, min_cells in ((4, M.WITNESS_MIN_CELLS), (4, 0), (2, 0)):
            # (min_cells 0: switch whenever the witnesses allow, however few cells are left)
            monkeypatch.setattr(M, "WITNESS_MIN_CELLS", min_cells)
            got, evals, exact = M.search_bnb(df, samples, win, k, margin=2.0, basin_radius=rho,
                                             max_candidates=mc, group_from=group_from)
            assert exact
            np.testing.assert_array_equal(got, ref)
            if mc == 3 and min_cells == 0:
                # the runner-ups' witnesses lowered the pruning threshold below the margin's 4
                assert M.search_bnb.last_switches and M.search_bnb.last_switches[-1][0] <= 2
            plain, evals0, _ = M.search_bnb(df, samples, win, k, margin=2.0, basin_radius=rho,
                                            max_candidates=mc, group_from=group_from,
                                            witnesses=False)
            np.testing.assert_array_equal(plain, ref)
            assert not M.search_bnb.last_switches


@pytest.mark.parametrize("seed", range(20))
def test_witness_bound_kernel_equals_reference(seed):
    rng = np.random.default_rng(500 + seed)
    rho2 = float(rng.choice([4.0, 16.0, 64.0]))
    cands = np.zeros((4, 4), np.int64)
    nc = int(rng.integers(1, 4))
    cands[:nc, :2] = rng.integers(-20, 21, (nc, 2))
    leaves = np.column_stack([rng.integers(-30, 31, (30, 2)), rng.integers(0, 6, 30),
                              rng.integers(0, 4, 30)]).astype(np.int64)
    leaves[rng.integers(0, 30, 5)] = leaves[0]  # duplicates (a leaf pushed twice)
    W = np.zeros((32, 4), np.int64)
    nw = 0
    for u, v, a, b in leaves:
        nw = M._witness_add(W, nw, u, v, a, b, cands, nc, rho2)
    outside = [x for x in leaves if all((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 > rho2
                                        for c in cands[:nc])]
    assert nw == len(outside)
    keys = [(int(a), int(b)) for a, b in W[:nw, 2:]]
    assert keys == sorted(keys)
    for r in range(1, 4):
        got = M._witness_bound(W, nw, cands, nc, rho2, r)
        assert got == M._witness_bound_reference(leaves, cands[:nc], rho2, r)
        if got >= 0:
            # the proof the search relies on: r leaves outside the basins, pairwise > 2 rho
            # apart, none above the bound
            sel = [x for x in outside if x[2] <= got]
            assert len(sel) >= r


def test_oriented_objective_ignores_clutter_of_other_directions():
    # Vertical model edges; the image has them at the true offset, plus horizontal lines every
    # 3 rows. To the plain distance every offset then looks nearly as good as the true one; with
    # orientation planes, only the true offset matches.
    h, w = 90, 120
    mask = np.zeros((h, w), bool)
    mask[::3, :] = True
    true = np.array([7, -4])
    xs = np.array([20, 37, 55, 81, 98])
    ys = np.arange(10, 80)
    X, Y = np.meshgrid(xs, ys)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    mask[pts[:, 1] + true[1], pts[:, 0] + true[0]] = True
    gx = np.zeros(mask.shape, np.float32)
    gy = np.ones(mask.shape, np.float32)  # horizontal edges: vertical gradient ...
    gx[pts[:, 1] + true[1], pts[:, 0] + true[0]] = 1.0  # ... but on the model's vertical ones
    gy[pts[:, 1] + true[1], pts[:, 0] + true[0]] = 0.0
    win = M.search_window(pts, mask.shape, guess=tuple(true + [3.3, -2.1]), radius=12.0)
    k = len(pts) - 2  # (a vertical slide must not pass for a match by dropping its ends)
    plain = M.distance_field(mask, 10.0)
    orient = M.distance_field(mask, 10.0, planes=4, gradients=(gx, gy))
    s4 = np.column_stack([pts, np.full(len(pts), 2)])  # plane 2 = 90 deg
    got, _, exact = M.search_bnb(orient, s4, win, k)
    assert exact and list(got[0, :2]) == list(true) and got[0, 2] == 0
    # the oriented runner-up is far worse than the optimum; the plain one is not
    if len(got) > 1:
        assert got[1, 2] >= 4
    offs = win.offsets()
    h_plain, _ = M.score_offsets(plain, pts, offs, k)
    h_orient, _ = M.score_offsets(orient, s4, offs, k)
    off = np.hypot(*(offs - true).T) > 2
    assert h_plain[off].min() <= 1  # clutter within a pixel of every sample, somewhere else
    assert h_orient[off].min() >= 4


def test_branch_and_bound_work_bound_reports_inexact():
    rng = np.random.default_rng(7)
    mask, samples, _ = _random_case(rng)
    df = M.distance_field(mask, 10.0)
    win = M.search_window(samples[:, :2], mask.shape, guess=None, radius=None)
    k = int(0.75 * len(samples))
    got, evals, exact = M.search_bnb(df, samples, win, k, max_evaluations=30)
    assert not exact and evals <= 30 and len(got) >= 1


# ---------------------------------------------------------------------------------------------
# hidden lines
# ---------------------------------------------------------------------------------------------

def test_hidden_line_removal_removes_far_side_edges_of_a_box():
    # A 20 x 20 x 40 m box ~300 m north-east of the nadir leans away from it: its north and east
    # ground lines and its north-east corner are behind it; the south and west ones are seen.
    model = model_from_buildings([box_building((300.0, 290.0, 0.0), (20.0, 20.0, 40.0), "A")])
    cam = SimpleCamera(F, (0.0, 0.0, ALT))
    me = M.model_edge_samples(model, cam, M.MatchParams())
    seg = me.segments
    assert len(seg) == 12  # roof 4 + ground 4 + vertical 4, each once

    def frac_visible(sel):
        assert sel.any()
        return me.visible[np.isin(me.edge, np.flatnonzero(sel))].mean()

    z0 = (seg[:, :, 2] == 0).all(axis=1)
    z1 = (seg[:, :, 2] == 40).all(axis=1)
    vertical = seg[:, 0, 2] != seg[:, 1, 2]
    x, y = seg[:, :, 0], seg[:, :, 1]
    far = (x == 320).all(axis=1) | (y == 310).all(axis=1)
    near = (x == 300).all(axis=1) | (y == 290).all(axis=1)
    ne = vertical & (x == 320).all(axis=1) & (y == 310).all(axis=1)
    sw = vertical & (x == 300).all(axis=1) & (y == 290).all(axis=1)
    assert frac_visible(z0 & far) < 0.05  # far ground lines hidden
    assert frac_visible(ne) < 0.1  # the far corner hidden (but for its top end)
    assert frac_visible(z0 & near) > 0.95  # near ground lines seen
    assert frac_visible(sw) > 0.95
    assert frac_visible(z1) > 0.95  # the roof outline is seen all round


def test_visibility_kernel_equals_numpy_reference():
    rng = np.random.default_rng(41)
    zh, zw = 40, 60
    face_id = rng.integers(0, 40, (zh, zw))
    face_id[rng.random((zh, zw)) < 0.02] = -1  # background
    zdepth = rng.uniform(10, 20, (zh, zw)).astype(np.float32)
    p = rng.uniform(-1.5, 60.5, (3000, 2))  # a few next to or beyond the border
    p[:50] = rng.integers(0, 59, (50, 2))  # integer positions
    depth = rng.uniform(14, 30, 3000)
    efaces = rng.integers(-1, 40, (25, 4))
    edge = rng.integers(0, 25, 3000)
    for tol in (0.0, 0.5, 3.0):
        ref = M._visible(face_id, zdepth, p, depth, edge, efaces, tol)
        got = M._visible_kernel(face_id, zdepth, p, depth, edge, efaces, tol)
        np.testing.assert_array_equal(got, ref)
        assert 0.05 < ref.mean() < 0.98  # both outcomes occur


def test_hidden_line_removal_behind_a_taller_building():
    # B (low) is directly behind tall A as seen from a camera to the west: B's west edges hide.
    a = box_building((300.0, -10.0, 0.0), (10.0, 20.0, 60.0), "A")
    b = box_building((312.0, -5.0, 0.0), (4.0, 10.0, 5.0), "B")
    model = model_from_buildings([a, b])
    cam = SimpleCamera(F, (0.0, 0.0, ALT))
    me = M.model_edge_samples(model, cam, M.MatchParams())
    fb = np.array([f.building for f in model.faces])
    on_b = (me.edge_faces[me.edge] >= 0) & (fb[np.maximum(me.edge_faces[me.edge], 0)] == 1)
    assert me.visible[on_b.any(axis=1)].mean() < 0.2
    assert me.visible[~on_b.any(axis=1)].mean() > 0.6


def test_coplanar_edges_are_dropped():
    # Two boxes side by side with a common wall plane on the south and flush roofs: the shared
    # vertical edge between the coplanar south walls and the roof seam are not image edges.
    a = box_building((0.0, 0.0, 0.0), (10.0, 10.0, 10.0), "A")
    b = box_building((10.0, 0.0, 0.0), (10.0, 10.0, 10.0), "B")
    model = model_from_buildings([a, b])
    cam = SimpleCamera(F, (-100.0, -100.0, ALT))
    me = M.model_edge_samples(model, cam, M.MatchParams())
    seam = (me.segments[:, :, 0] == 10.0).all(axis=1)
    assert me.n_dropped_coplanar >= 3  # south seam, north seam, roof seam (and ground seam)
    assert not (seam & (me.segments[:, 0, 2] != me.segments[:, 1, 2])).any()


# ---------------------------------------------------------------------------------------------
# whole match: sub-pixel, robustness, confidence
# ---------------------------------------------------------------------------------------------

def test_known_subpixel_shift_is_recovered():
    rng = np.random.default_rng(21)
    model = random_boxes(rng, 25)
    for frac in ((0.37, 0.61), (0.85, 0.1), (0.5, 0.5)):
        cam = placed_camera(model, (512, 512), frac=frac)
        mask = edge_image(model, cam, (512, 512))
        guess = cam.with_offset(cam.u0 + 23.4, cam.v0 - 31.7)
        r = M.match_edges(mask, model, guess, has_guess=True, search_radius_px=64)
        assert r.exact
        assert abs(r.u0 - cam.u0) < 0.25 and abs(r.v0 - cam.v0) < 0.25, (r, cam)
        assert r.distance_px < 1.0


def test_partial_hausdorff_survives_clutter_and_occlusion_where_the_max_fails():
    rng = np.random.default_rng(22)
    model = random_boxes(rng, 25)
    cam = placed_camera(model, (512, 512))
    # 30 % of the model edges missing from the image (occluded by trees, low contrast ...)
    me = M.model_edge_samples(model, cam, M.MatchParams())
    lost = rng.random(len(me.segments)) < 0.3
    mask = edge_image(model, cam, (512, 512), keep=lambda e: ~lost[e])
    mask = add_clutter(rng, mask, 150, n_dots=400)
    guess = cam.with_offset(cam.u0 - 35.0, cam.v0 + 28.0)
    r = M.match_edges(mask, model, guess, has_guess=True, search_radius_px=64)
    assert abs(r.u0 - cam.u0) < 1.0 and abs(r.v0 - cam.v0) < 1.0
    # the plain (directed) Hausdorff distance: one missing edge dominates
    r_max = M.match_edges(mask, model, guess, has_guess=True, search_radius_px=64,
                          params=M.MatchParams(match_rank_fraction=1.0, match_subpixel=False))
    assert math.hypot(r_max.u0 - cam.u0, r_max.v0 - cam.v0) > 1.5 or r_max.confidence < 0.1


def test_confidence_high_when_clean_low_when_periodic():
    rng = np.random.default_rng(23)
    model = random_boxes(rng, 20)
    cam = placed_camera(model, (512, 512))
    mask = edge_image(model, cam, (512, 512))
    r = M.match_edges(mask, model, cam.with_offset(cam.u0 + 10, cam.v0 + 5), has_guess=True,
                      search_radius_px=40)
    assert r.confidence > 0.8
    # a regular grid of identical flat buildings larger than the tile: every period matches
    blds = [box_building((x * 12.0, y * 12.0, 0.0), (6.0, 6.0, 0.5), f"g{x}_{y}")
            for x in range(16) for y in range(16)]
    grid = model_from_buildings(blds)
    cam = SimpleCamera(F, (0.0, 0.0, 20000.0))  # near-orthographic: all cells look the same
    tris, _ = grid.triangles()
    uv, _ = cam.project(tris.reshape(-1, 3))
    cam = cam.with_offset(-uv[:, 0].min() - 20.3, -uv[:, 1].min() - 20.7)
    mask = edge_image(grid, cam, (40, 40))
    period = 12.0 * F / 20000.0  # ~5.8 px
    r = M.match_edges(mask, grid, cam.with_offset(cam.u0 + 1, cam.v0 - 1), has_guess=True,
                      search_radius_px=3 * period,
                      params=M.MatchParams(match_basin_radius_px=period / 2))
    assert r.confidence < 0.3
    assert len(r.candidates) >= 2


def test_whole_tile_search_without_guess_is_exact_and_uses_parallelograms():
    rng = np.random.default_rng(24)
    model = random_boxes(rng, 20, 400)
    cam = placed_camera(model, (400, 400))
    mask = add_clutter(rng, edge_image(model, cam, (400, 400)), 60)
    me = M.model_edge_samples(model, cam, M.MatchParams())
    para = me.quads[: 20] + [cam.u0, cam.v0]  # the extractor would find some of the quads
    blind = cam.with_offset(0.0, 0.0)
    with_para = M.MatchParams(match_use_parallelograms=True)
    r = M.match_edges(mask, model, blind, has_guess=False, search_radius_px=None,
                      parallelograms=para, params=with_para)
    assert r.exact
    assert abs(r.u0 - cam.u0) < 1.0 and abs(r.v0 - cam.v0) < 1.0
    # the seeds cannot change the (exact) answer; by default they are not even used
    r0 = M.match_edges(mask, model, blind, has_guess=False, search_radius_px=None,
                       parallelograms=para)
    assert (r0.u0, r0.v0, r0.candidates) == (r.u0, r.v0, r.candidates)
    win = M.search_window(np.rint(me.uv[me.visible]), (400, 400), guess=None, radius=None)
    assert r.offsets_evaluated < win.nu * win.nv / 20
    # the cursory seeds alone point at the answer
    seeds = M.cursory_offsets(para, me.quads, win)
    assert np.hypot(*(seeds[0] - [cam.u0, cam.v0])) < 6


def test_cursory_offsets_vote_for_the_shift():
    rng = np.random.default_rng(25)
    quads = rng.uniform(0, 300, (30, 1, 2)) + np.array([[0, 0], [20, 2], [22, 30], [2, 28]])
    shift = np.array([-123.0, 47.0])
    para = quads[rng.permutation(30)[:12]] + shift + rng.normal(0, 0.7, (12, 4, 2))
    win = M.SearchWindow(-400, -400, 800, 800)
    seeds = M.cursory_offsets(para, quads, win)
    assert len(seeds) and np.hypot(*(seeds[0] - shift)) < 6


def test_match_image_runs_edges_then_matches():
    from pipeline.zbuffer import render_zbuffer

    rng = np.random.default_rng(26)
    model = random_boxes(rng, 15, 384)
    cam = placed_camera(model, (384, 384))
    zb = render_zbuffer(model, cam, (384, 384))
    shade = rng.uniform(90, 240, len(model.faces)).astype(np.float32)
    img = np.where(zb.face_id >= 0, shade[np.maximum(zb.face_id, 0)], 60.0).astype(np.float32)
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    stages = []
    tm: dict = {}
    r = M.match_image(img, model, cam.with_offset(cam.u0 + 20, cam.v0 - 15), has_guess=True,
                      search_radius_px=48, timings=tm, progress=lambda s, f: stages.append(s))
    assert abs(r.u0 - cam.u0) < 1.0 and abs(r.v0 - cam.v0) < 1.0
    assert {"edges", "model_edges", "search"} <= set(tm) and stages[0] == "edges"


# ---------------------------------------------------------------------------------------------
# bad inputs
# ---------------------------------------------------------------------------------------------

def test_bad_inputs_raise_clear_errors():
    rng = np.random.default_rng(27)
    model = random_boxes(rng, 5, 256)
    cam = placed_camera(model, (256, 256))
    mask = edge_image(model, cam, (256, 256))
    with pytest.raises(InputError, match="no edges"):
        M.match_edges(np.zeros((256, 256), bool), model, cam, has_guess=True, search_radius_px=10)
    with pytest.raises(InputError, match="search radius|come into view"):
        M.match_edges(mask, model, cam.with_offset(cam.u0 + 5000, cam.v0), has_guess=True,
                      search_radius_px=64)
    with pytest.raises(ParameterError):
        M.match_edges(np.zeros(10, bool), model, cam, has_guess=True, search_radius_px=10)
    with pytest.raises(CameraError):
        M.match_edges(mask, model, cam, has_guess=True, search_radius_px=-1.0)
    with pytest.raises(CameraError, match="above"):
        M.match_edges(mask, model, SimpleCamera(F, (0.0, 0.0, 10.0)), has_guess=False,
                      search_radius_px=None)
    empty = model_from_buildings([])
    with pytest.raises(InputError):
        M.match_edges(mask, empty, cam, has_guess=False, search_radius_px=None)
    assert issubclass(M.NoMatchError, InputError)


def test_params_are_declared_and_prefixed():
    from pipeline.params import describe_params, parse_params

    desc = describe_params(M.MATCH_PARAM_CLASSES)
    assert all(name.startswith("match_") for name in desc)
    assert all(d["doc"] for d in desc.values())
    (p,) = parse_params(M.MATCH_PARAM_CLASSES, {"match_rank_fraction": 0.8})
    assert p.match_rank_fraction == 0.8
    with pytest.raises(ParameterError):
        parse_params(M.MATCH_PARAM_CLASSES, {"match_rank_fraction": 1.5})


def test_surrogate_kernel_equals_reference():
    rng = np.random.default_rng(28)
    df = M.distance_field(rng.random((50, 70)) < 0.03, 7.0)
    pts = rng.uniform(-20, 90, (300, 2))
    offs = rng.uniform(-10, 10, (7, 2))
    m, k = M._surrogate(df, pts, offs, 200)
    rm, rk = M._surrogate_reference(df, pts, offs, 200)
    np.testing.assert_allclose(m, rm, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(k, rk, rtol=1e-5, atol=1e-5)


def test_surrogate_kernel_equals_reference_with_planes():
    rng = np.random.default_rng(29)
    mask = rng.random((50, 70)) < 0.03
    g = rng.normal(size=(2,) + mask.shape)
    df = M.distance_field(mask, 7.0, planes=4, gradients=(g[0], g[1]))
    pts = np.column_stack([rng.uniform(-20, 90, (300, 2)), rng.integers(0, 4, 300)])
    offs = rng.uniform(-10, 10, (7, 2))
    m, k = M._surrogate(df, pts, offs, 200)
    rm, rk = M._surrogate_reference(df, pts, offs, 200)
    np.testing.assert_allclose(m, rm, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(k, rk, rtol=1e-5, atol=1e-5)


def test_match_problem_is_what_match_edges_searches():
    rng = np.random.default_rng(30)
    model = random_boxes(rng, 20)
    cam = placed_camera(model, (512, 512))
    mask = add_clutter(rng, edge_image(model, cam, (512, 512)), 80)
    guess = cam.with_offset(cam.u0 + 17.2, cam.v0 - 9.6)
    r = M.match_edges(mask, model, guess, has_guess=True, search_radius_px=40)
    df, s, win, k = M.match_problem(mask, model, guess, has_guess=True, search_radius_px=40)
    assert s.shape[1] == 3 and df.planes == M.MatchParams().match_orientation_planes
    cands, _, exact = M.search_bnb(df, s, win, k, seeds=np.array([[round(guess.u0),
                                                                   round(guess.v0)]]))
    assert exact and r.exact
    assert abs(r.u0 - cands[0, 0]) <= 1.0 and abs(r.v0 - cands[0, 1]) <= 1.0  # sub-pixel
    # the runner-ups are reported at their grid optimum and grid distance
    for (u, v, d), c in zip(r.candidates[1:], cands[1:]):
        assert (u, v) == (c[0], c[1]) and d == pytest.approx(math.sqrt(c[2]))


def test_plain_and_oriented_objectives_both_match_a_clean_tile():
    rng = np.random.default_rng(31)
    model = random_boxes(rng, 20)
    cam = placed_camera(model, (512, 512), frac=(0.2, 0.7))
    mask = edge_image(model, cam, (512, 512))
    guess = cam.with_offset(cam.u0 - 21.0, cam.v0 + 14.0)
    for planes in (1, 2, 4, 8):
        p = M.MatchParams(match_orientation_planes=planes)
        r = M.match_edges(mask, model, guess, has_guess=True, search_radius_px=48, params=p)
        assert r.exact and abs(r.u0 - cam.u0) < 0.3 and abs(r.v0 - cam.v0) < 0.3, planes


def test_match_image_detects_the_edges_once_with_the_cursory_step(monkeypatch):
    from pipeline import edges
    from pipeline.zbuffer import render_zbuffer

    rng = np.random.default_rng(32)
    model = random_boxes(rng, 12, 320)
    cam = placed_camera(model, (320, 320))
    zb = render_zbuffer(model, cam, (320, 320))
    shade = rng.uniform(90, 240, len(model.faces)).astype(np.float32)
    img = np.where(zb.face_id >= 0, shade[np.maximum(zb.face_id, 0)], 60.0).astype(np.float32)
    calls = []
    real = edges.detect_edges
    monkeypatch.setattr(edges, "detect_edges", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    tm: dict = {}
    r = M.match_image(img, model, cam.with_offset(0.0, 0.0), has_guess=False,
                      search_radius_px=None, timings=tm,
                      params=M.MatchParams(match_use_parallelograms=True))
    assert "lines" in tm and "shapes" in tm  # the cursory step ran ...
    assert len(calls) == 1  # ... on the same edge map
    assert abs(r.u0 - cam.u0) < 1.0 and abs(r.v0 - cam.v0) < 1.0


def rendered_tile(rng, n: int, shape, noise: float = 0.0):
    """``n`` random boxes, their placed camera and an intensity tile: one random grey per face
    (z-buffer), 110 for the ground, a slight blur and optional Gaussian noise."""
    from pipeline.zbuffer import render_zbuffer

    model = random_boxes(rng, n, shape[0])
    cam = placed_camera(model, shape)
    fid = render_zbuffer(model, cam, shape).face_id
    palette = rng.uniform(40, 220, len(model.faces) + 1).astype(np.float32)
    img = np.where(fid >= 0, palette[np.maximum(fid, 0)], np.float32(110.0)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    if noise:
        img = img + rng.normal(0, noise, shape).astype(np.float32)
    return model, cam, img


def test_match_image_with_a_no_data_collar():
    """A rendered tile whose west 40 % is a no-data collar (zeros, cutting buildings): given
    the mask, the collar's straight boundary gives no image edge, the model's edges over the
    collar are out of the rank's count, and the match is within 1 px and confident."""
    from pipeline.edges import detect_edges, mask_edges

    shape = (400, 400)
    model, cam, img = rendered_tile(np.random.default_rng(11), 16, shape)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    valid = xx > 130 + 0.15 * yy
    img[~valid] = 0.0
    guess = cam.with_offset(cam.u0 + 9.0, cam.v0 - 7.0)
    r = M.match_image(img, model, guess, has_guess=True, search_radius_px=24, valid=valid)
    assert abs(r.u0 - cam.u0) < 1.0 and abs(r.v0 - cam.v0) < 1.0
    assert r.distance_px < 2.0 and r.confidence > 0.5
    # Unmasked, the 58 % of the model's edges that lie over the collar at the true offset
    # are counted into the rank: the partial distance is at the cap, the match unconfident.
    r0 = M.match_image(img, model, guess, has_guess=True, search_radius_px=24)
    assert r0.distance_px == M.MatchParams().match_max_distance_px and r0.confidence < 0.1
    # the whole-tile search too (the rank sized over its lattice of offsets)
    rn = M.match_image(img, model, cam.with_offset(0.0, 0.0), has_guess=False,
                       search_radius_px=None, valid=valid)
    assert abs(rn.u0 - cam.u0) < 1.0 and abs(rn.v0 - cam.v0) < 1.0 and rn.distance_px < 2.0
    em = detect_edges(img)
    near = (np.abs(xx - 130 - 0.15 * yy) < 2) & (yy > 5) & (yy < shape[0] - 5)
    assert em.mask[near].sum() > 200  # the boundary is a strong edge of the image ...
    assert not mask_edges(em, valid).mask[near].any()  # ... that the matcher is not shown


def test_the_matcher_keeps_its_own_edge_thresholds():
    """match_image detects its edges with MatchParams.match_edge_low / match_edge_high (3, 6),
    not the feature extractor's (2, 4): the same result whatever edge_low / edge_high say,
    another with other match_edge_*; low above high is a ParameterError."""
    from pipeline.edges import EdgeParams
    from pipeline.params import parse_params

    model, cam, img = rendered_tile(np.random.default_rng(5), 10, (300, 300), noise=1.5)
    guess = cam.with_offset(cam.u0 + 6.0, cam.v0 - 5.0)
    run = lambda ep, mp=M.MatchParams(): M.match_image(  # noqa: E731
        img, model, guess, has_guess=True, search_radius_px=16, edge_params=ep, params=mp)
    a = run(EdgeParams())
    b = run(EdgeParams(edge_low=1.0, edge_high=9.0))
    assert (a.u0, a.v0, a.distance_px) == (b.u0, b.v0, b.distance_px)
    assert abs(a.u0 - cam.u0) < 1.0 and abs(a.v0 - cam.v0) < 1.0
    c = run(EdgeParams(), M.MatchParams(match_edge_low=1.0, match_edge_high=2.0))
    assert (c.u0, c.v0, c.distance_px) != (a.u0, a.v0, a.distance_px)
    with pytest.raises(ParameterError):
        parse_params([M.MatchParams], {"match_edge_low": 7.0})
