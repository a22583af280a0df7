"""Tests of pipeline.edges: phase labelling, Canny geometry, validation."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.edges import (EdgeParams, detect_edges, label_phase, label_phase_reference,
                            subpixel_positions)
from pipeline.errors import InputError, ParameterError
from pipeline.params import parse_params


def test_label_phase_equals_arctan_reference():
    rng = np.random.default_rng(0)
    gx = rng.normal(size=200_000).astype(np.float32) * rng.choice([1e-3, 1.0, 1e3], 200_000)
    gy = rng.normal(size=200_000).astype(np.float32) * rng.choice([1e-3, 1.0, 1e3], 200_000)
    assert np.array_equal(label_phase(gx, gy), label_phase_reference(gx, gy))


def test_label_phase_axes_and_diagonals():
    # x right, y down: label k is the direction k * 45 degrees
    ang = np.deg2rad(np.arange(8) * 45.0 + 10.0)
    assert label_phase(np.cos(ang), np.sin(ang)).tolist() == list(range(8))
    assert label_phase(np.float32(0), np.float32(0)) == 0


def _rotated_rectangle(shape=(200, 240), centre=(121.3, 97.6), size=(120, 70), angle=23.0,
                       lo=60.0, hi=180.0, ss=8):
    """Supersampled anti-aliased rectangle, Gaussian-blurred: the true outline is known."""
    h, w = shape
    big = np.full((h * ss, w * ss), lo, np.float32)
    box = cv2.boxPoints(((centre[0] * ss + (ss - 1) / 2, centre[1] * ss + (ss - 1) / 2),
                         (size[0] * ss, size[1] * ss), angle))
    cv2.fillPoly(big, [np.round(box).astype(np.int32)], hi)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    corners = cv2.boxPoints((centre, size, angle))
    return img, corners


def _dist_to_polygon(pts, corners):
    d = np.full(len(pts), np.inf)
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        ab = b - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.hypot(*(pts - a - t[:, None] * ab).T))
    return d


def test_edges_of_blurred_rotated_rectangle_on_outline():
    img, corners = _rotated_rectangle()
    em = detect_edges(img)
    ys, xs = np.nonzero(em.mask)
    d = _dist_to_polygon(np.column_stack([xs, ys]).astype(float), corners)
    assert len(xs) > 0.9 * 2 * (120 + 70)  # the outline is found (nearly) completely
    assert d.max() <= 1.0
    sub = subpixel_positions(em, xs, ys)
    ds = _dist_to_polygon(sub, corners)
    assert np.median(ds) < 0.5 * np.median(d)  # sub-pixel positions are closer
    assert np.median(ds) < 0.15
    # thin: no 2x2 block of edge pixels
    m = em.mask
    blocks = m[:-1, :-1] & m[1:, :-1] & m[:-1, 1:] & m[1:, 1:]
    assert blocks.sum() == 0
    # labels: the gradient points from dark outside to the bright inside
    g = np.column_stack([em.gx[ys, xs], em.gy[ys, xs]])
    to_centre = np.array([121.3, 97.6]) - np.column_stack([xs, ys])
    assert np.mean(np.einsum("ij,ij->i", g, to_centre) > 0) > 0.99


def test_step_gradient_in_grey_levels_per_pixel():
    img = np.zeros((40, 40), np.float32)
    img[:, 20:] = 100.0
    em = detect_edges(img, EdgeParams(edge_sigma=0.0))
    # unsmoothed Sobel/8 of a step of 100 is 50 on the two columns beside it
    assert em.magnitude[20, 19] == pytest.approx(50.0)
    assert em.mask[5:35, 19:21].sum(axis=1).tolist() == [1] * 30
    assert set(em.labels[em.mask].tolist()) == {0}


def test_relative_thresholds_affine_invariant():
    img, _ = _rotated_rectangle()
    rng = np.random.default_rng(1)
    img = img + rng.normal(0, 2.0, img.shape).astype(np.float32)
    p = EdgeParams(edge_threshold_mode="relative")
    a = detect_edges(img, p)
    b = detect_edges(img * 0.05 + 1000.0, p)
    assert abs(int(a.mask.sum()) - int(b.mask.sum())) <= 0.01 * a.mask.sum()
    assert (a.mask & b.mask).sum() >= 0.99 * a.mask.sum()
    assert b.high == pytest.approx(a.high * 0.05, rel=1e-3)


@pytest.mark.parametrize("bad", [
    np.zeros((10,), np.float32), np.zeros((0, 5), np.float32), np.zeros((5, 5, 3)),
    np.array([[1.0, np.nan, 2.0]] * 3), np.array([["a"] * 4] * 4),
])
def test_bad_input_raises(bad):
    with pytest.raises(InputError):
        detect_edges(bad)


def test_params_validation():
    with pytest.raises(ParameterError):
        parse_params([EdgeParams], {"edge_low": 9.0, "edge_high": 3.0})
    with pytest.raises(ParameterError):
        parse_params([EdgeParams], {"edge_low_rel": 3.0})
    with pytest.raises(ParameterError):
        parse_params([EdgeParams], {"edge_threshold_mode": "quantile"})
    (p,) = parse_params([EdgeParams], {"edge_sigma": 1})
    assert p.edge_sigma == 1.0 and math.isclose(p.edge_low, 2.0)


def test_gradients_equal_blur_then_sobel():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (64, 80)).astype(np.float32), (0, 0), 1.5)
    for sigma in (0.0, 0.65, 1.7):
        em = detect_edges(img, EdgeParams(edge_sigma=sigma))
        s = cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0 else img
        assert np.allclose(em.gx, cv2.Sobel(s, cv2.CV_32F, 1, 0, scale=0.125), atol=1e-3)
        assert np.allclose(em.gy, cv2.Sobel(s, cv2.CV_32F, 0, 1, scale=0.125), atol=1e-3)


@pytest.mark.parametrize("angle", [0.0, 45.0, 30.0])
def test_opencv_and_numpy_nms_agree(angle):
    img, _ = _rotated_rectangle(angle=angle)
    rng = np.random.default_rng(2)
    img = img + rng.normal(0, 2.0, img.shape).astype(np.float32)
    img[150:190, 20:60] = 255.0  # a much stronger edge sets the int16 scale
    a = detect_edges(img, EdgeParams(edge_nms="numpy"))
    b = detect_edges(img, EdgeParams(edge_nms="opencv"))
    n = max(a.mask.sum(), b.mask.sum())
    assert (a.mask & b.mask).sum() >= 0.995 * n
    assert np.array_equal(a.labels[a.mask & b.mask], b.labels[a.mask & b.mask])
    # the strongest edge pixels survive the int16 scaling (no overflow in cv2.Canny's L2 norm)
    strong = a.mask & (a.magnitude > 0.8 * a.magnitude[a.mask].max())
    assert b.mask[strong].all()


def test_no_edges_when_high_threshold_unreachable():
    img, _ = _rotated_rectangle(lo=100.0, hi=101.0)
    for nms in ("numpy", "opencv"):
        assert not detect_edges(img, EdgeParams(edge_nms=nms)).mask.any()


@pytest.mark.parametrize("nms", ["numpy", "opencv"])
def test_diagonal_edges_thinned_to_one_pixel(nms):
    img, _ = _rotated_rectangle(angle=41.0)
    thick = detect_edges(img, EdgeParams(edge_nms=nms, edge_thin=False))
    thin = detect_edges(img, EdgeParams(edge_nms=nms))
    m = thin.mask
    assert thin.mask.sum() < 0.9 * thick.mask.sum()  # the stair steps were 2 px thick
    assert not (thin.mask & ~thick.mask).any()
    # no 4-connected L of diagonal-phase pixels with its diagonal corner set remains
    diag = m & (thin.labels % 2 == 1)
    l_shape = diag[1:-1, 1:-1] & m[1:-1, :-2] & m[2:, 1:-1] & ~m[:-2, 2:]
    assert l_shape.sum() <= 2  # (the rectangle's corners may keep one)
    # and the outline is still one 8-connected component
    n, _ = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
    assert n - 1 == 1


# ------------------------------------------------------------------ compiled paths vs references

from pipeline.edges import (_gradient_kernels, _gradients, _magnitude_numpy,  # noqa: E402
                            _subpixel_positions_numpy, _thin_list, _thin_staircases,
                            gradient_magnitude, sample_edges)


def _noisy_scene(seed, shape=(150, 190)):
    img, _ = _rotated_rectangle(shape=shape, centre=(95.3, 71.6), size=(90, 50),
                                angle=float(seed * 17 % 90))
    rng = np.random.default_rng(seed)
    return img + rng.normal(0, 2.0, img.shape).astype(np.float32)


@pytest.mark.parametrize("params", [
    dict(), dict(edge_sigma=0.0), dict(edge_sigma=1.7), dict(edge_threshold_mode="relative"),
    dict(edge_thin=False), dict(edge_low=0.5, edge_high=1.0),  # dense: survivor buffers grow
])
def test_numba_nms_equals_numpy_reference(params):
    img = _noisy_scene(4)
    a = detect_edges(img, EdgeParams(edge_nms="numpy", **params))
    b = detect_edges(img, EdgeParams(edge_nms="numba", **params))
    assert a.mask.sum() > 200
    assert np.array_equal(a.gx, b.gx) and np.array_equal(a.gy, b.gy)
    assert np.array_equal(a.mask, b.mask)
    assert np.array_equal(a.labels, b.labels)
    for em in (a, b, detect_edges(img, EdgeParams(edge_nms="opencv", **params))):
        assert np.array_equal(em.indices, np.flatnonzero(em.mask))
        assert not em.labels[~em.mask].any()


@pytest.mark.parametrize("shape", [(3, 3), (3, 8), (5, 4), (9, 13), (64, 80)])
@pytest.mark.parametrize("sigma", [0.0, 0.3, 0.65])
def test_compiled_gradients_match_opencv(shape, sigma):
    # the 9-tap compiled filter (kernels zero-padded) against cv2.sepFilter2D, borders included
    img = np.random.default_rng(7).uniform(0, 255, shape).astype(np.float32)
    smooth, diff = _gradient_kernels(sigma)
    gx, gy = _gradients(img, sigma)
    assert np.allclose(gx, cv2.sepFilter2D(img, cv2.CV_32F, diff, smooth), atol=2e-4)
    assert np.allclose(gy, cv2.sepFilter2D(img, cv2.CV_32F, smooth, diff), atol=2e-4)


@pytest.mark.parametrize("sigma", [0.65, 2.0])  # compiled and OpenCV gradients
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pixel_raises(sigma, bad):
    img = _noisy_scene(1)
    img[77, 150] = bad
    for nms in ("numba", "numpy"):
        with pytest.raises(InputError):
            detect_edges(img, EdgeParams(edge_sigma=sigma, edge_nms=nms))


def test_gradient_magnitude_is_correctly_rounded_hypot():
    rng = np.random.default_rng(8)
    gx = (rng.normal(size=(300, 200)) * rng.choice([1e-3, 1.0, 1e3], (300, 200))).astype(np.float32)
    gy = (rng.normal(size=(300, 200)) * rng.choice([1e-3, 1.0, 1e3], (300, 200))).astype(np.float32)
    m = gradient_magnitude(gx, gy)
    assert m.dtype == np.float32 and np.array_equal(m, _magnitude_numpy(gx, gy))
    assert np.allclose(m, np.hypot(gx.astype(float), gy.astype(float)), rtol=1e-7)
    em = detect_edges(_noisy_scene(2))
    assert np.array_equal(em.magnitude, _magnitude_numpy(em.gx, em.gy))  # the lazy attribute


@pytest.mark.parametrize("angle", [41.0, 45.0, 12.0])
def test_compiled_thinning_equals_numpy(angle):
    img, _ = _rotated_rectangle(angle=angle)
    img = img + np.random.default_rng(3).normal(0, 2.0, img.shape).astype(np.float32)
    em = detect_edges(img, EdgeParams(edge_thin=False))
    m1, l1 = em.mask.copy(), em.labels.copy()
    _thin_staircases(m1, l1)
    m2, l2 = em.mask.copy(), em.labels.copy()
    kept = _thin_list(m2.ravel(), l2.ravel(), em.indices, em.shape[1])
    assert m1.sum() < em.mask.sum()
    assert np.array_equal(m1, m2) and np.array_equal(l1, l2)
    assert np.array_equal(kept, np.flatnonzero(m1))


def test_sample_edges_equals_reference():
    em = detect_edges(_noisy_scene(5))
    ys, xs = np.nonzero(em.mask)
    pos, gx, gy, mag = sample_edges(em, xs, ys)
    assert np.array_equal(pos, _subpixel_positions_numpy(em, xs, ys))
    assert np.array_equal(subpixel_positions(em, xs.astype(np.int32), ys.astype(np.int32)), pos)
    assert np.array_equal(gx, em.gx[ys, xs]) and np.array_equal(gy, em.gy[ys, xs])
    assert np.array_equal(mag, em.magnitude[ys, xs])
    centres, *_ = sample_edges(em, xs, ys, subpixel=False)
    assert np.array_equal(centres, np.column_stack([xs, ys]).astype(float))
    # pixels on the border keep their centre; outside the image they get zero gradient
    h, w = em.shape
    bx, by = np.array([0, w - 1, 5, -1, w]), np.array([3, 7, h - 1, 2, 4])
    p, g1, g2, m = sample_edges(em, bx, by)
    assert np.array_equal(p, np.column_stack([bx, by]).astype(float))
    assert np.array_equal(p[:3], _subpixel_positions_numpy(em, bx[:3], by[:3]))
    assert not g1[3:].any() and not g2[3:].any() and not m[3:].any()


def test_mask_edges_drops_the_no_data_boundary_and_keeps_the_scene():
    """A bright rectangle beside a no-data collar (filled with a constant, which leaves a step
    at the boundary): mask_edges drops every edge within the margin of the collar, zeroes the
    gradient there, keeps the rectangle's edges and keeps indices in step with the mask."""
    from pipeline.edges import mask_edges

    img = np.full((120, 160), 60.0, np.float32)
    img[40:80, 90:140] = 180.0
    yy, xx = np.mgrid[:120, :160]
    valid = xx >= 30 + 0.2 * yy  # the collar left of a slanted boundary
    img[~valid] = 120.0
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    em = detect_edges(img)
    ref = detect_edges(img)  # mask_edges works in place: a second map to compare with
    m = mask_edges(em, valid, margin_px=3)
    assert m.mask is em.mask and m.gx is em.gx  # in place
    dist = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_C, 3)  # chessboard, to no data
    assert not m.mask[dist <= 3].any()
    assert (m.gx[dist <= 3] == 0).all() and (m.gy[dist <= 3] == 0).all()
    assert (m.labels[~m.mask] == 0).all()
    far = dist > 3
    np.testing.assert_array_equal(m.mask[far], ref.mask[far])  # the rectangle untouched
    np.testing.assert_array_equal(m.gx[far], ref.gx[far])
    assert m.mask[40:80, 90:140].any()
    np.testing.assert_array_equal(m.indices, np.flatnonzero(m.mask))
    # the boundary itself did give edges: it is the margin that removed them
    assert ref.mask[(dist > 0) & (dist <= 3)].any()
    with pytest.raises(ParameterError):
        mask_edges(em, valid[:-1])
