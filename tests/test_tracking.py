"""Tests of pipeline.tracking: numba kernels against the plain-Python references, and the
direction filter's splitting behaviour (paper Table 1, Figure 1)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.edges import detect_edges
from pipeline.tracking import (Chains, TrackingParams, direction_filter,
                               direction_filter_reference, extract_chains, track_edges,
                               track_reference)


def _same(a: Chains, b: Chains):
    assert np.array_equal(a.offsets, b.offsets)
    assert np.array_equal(a.xs, b.xs) and np.array_equal(a.ys, b.ys)
    assert np.array_equal(a.codes, b.codes)


def _scene(seed, shape=(120, 160)):
    """Random polygons and circles, blurred and noisy: edges with corners, curves, junctions."""
    rng = np.random.default_rng(seed)
    img = np.full(shape, 100, np.float32)
    for _ in range(6):
        pts = rng.uniform([0, 0], [shape[1], shape[0]], size=(int(rng.integers(3, 6)), 2))
        cv2.fillPoly(img, [pts.astype(np.int32)], float(rng.uniform(0, 255)))
    for _ in range(3):
        c = rng.uniform([0, 0], [shape[1], shape[0]]).astype(int)
        r = int(rng.integers(5, 40))
        cv2.circle(img, (int(c[0]), int(c[1])), r, float(rng.uniform(0, 255)), -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.2) + rng.normal(0, 3, shape).astype(np.float32)
    return img


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracking_numba_equals_reference(seed):
    em = detect_edges(_scene(seed))
    for p in (TrackingParams(), TrackingParams(phase_tolerance=0, min_chain_pixels=3)):
        fast = track_edges(em.mask, em.labels, p)
        _same(fast, track_reference(em.mask, em.labels, p))
        assert len(fast) > 5
        # every chain is 8-connected in order, and no pixel is used twice
        inner = np.ones(len(fast.xs) - 1, bool)
        inner[fast.offsets[1:-1] - 1] = False  # steps from one chain's end to the next's start
        step = np.maximum(np.abs(np.diff(fast.xs)), np.abs(np.diff(fast.ys)))
        assert np.all(step[inner] == 1)
        assert len(set(zip(fast.xs.tolist(), fast.ys.tolist()))) == len(fast.xs)


def test_tracking_numba_equals_reference_random_mask():
    rng = np.random.default_rng(5)
    mask = rng.random((60, 70)) < 0.35
    labels = rng.integers(0, 8, mask.shape).astype(np.uint8)
    p = TrackingParams(min_chain_pixels=2)
    _same(track_edges(mask, labels, p), track_reference(mask, labels, p))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_direction_filter_numba_equals_reference(seed):
    em = detect_edges(_scene(seed))
    chains = track_edges(em.mask, em.labels)
    for p in (TrackingParams(), TrackingParams(max_faults=0, max_deviation=0.7, min_line_pixels=4)):
        fast = direction_filter(chains, p)
        _same(fast, direction_filter_reference(chains, p))
        assert len(fast) > 5


def _chain(points) -> Chains:
    pts = np.asarray(points, np.int32)
    return Chains(pts[:, 0].copy(), pts[:, 1].copy(), np.array([0, len(pts)]),
                  np.zeros(1, np.uint8))


def _digital_line(p0, p1):
    """8-connected pixels of a straight segment (cv2.line), ordered from p0 to p1."""
    n = int(max(abs(p1[0] - p0[0]), abs(p1[1] - p0[1]))) + 1
    t = np.linspace(0, 1, n)
    return np.round(np.outer(1 - t, p0) + np.outer(t, p1)).astype(int)


def test_l_shaped_chain_splits_in_two():
    pts = np.vstack([_digital_line((10, 10), (40, 10)), _digital_line((40, 11), (40, 45))])
    out = direction_filter(_chain(pts))
    assert len(out) == 2
    a, b = out.chain(0), out.chain(1)
    assert np.ptp(a[:, 1]) <= 1 and len(a) >= 28  # horizontal arm
    assert np.ptp(b[:, 0]) <= 1 and len(b) >= 32  # vertical arm
    assert out.codes.tolist() == [1 << 3, 1 << 1]


def test_45_degree_bend_splits_although_codes_stay_adjacent():
    # codes {3, 0} form a valid Table 1 pair: only the deviation test can split this chain
    pts = np.vstack([_digital_line((10, 10), (40, 10)), _digital_line((41, 11), (70, 40))])
    out = direction_filter(_chain(pts))
    assert len(out) == 2
    _same(out, direction_filter_reference(_chain(pts)))


@pytest.mark.parametrize("end", [(90, 31), (90, 47), (55, 90), (-60, 22), (23, 70)])
def test_slanted_line_with_oscillating_codes_stays_one(end):
    pts = _digital_line((0, 0), end)
    codes = set((np.diff(pts, axis=0) @ [1, 3]).tolist())
    assert len(codes) == 2  # the codes oscillate between two directions (paper Figure 1)
    out = direction_filter(_chain(pts))
    assert len(out) == 1 and len(out.chain(0)) == len(pts)
    assert bin(int(out.codes[0])).count("1") == 2


def test_fault_tolerance_bridges_a_one_pixel_kink():
    pts = _digital_line((0, 20), (60, 20)).tolist()
    pts[30][1] = 21  # one pixel off the line: a fault that a later good step forgives
    assert len(direction_filter(_chain(pts), TrackingParams(max_deviation=0.5, max_faults=2))) == 1
    assert len(direction_filter(_chain(pts), TrackingParams(max_deviation=0.5, max_faults=0))) == 2


def test_short_pieces_and_chains_dropped():
    p = TrackingParams(min_chain_pixels=10, min_line_pixels=10)
    arm = _digital_line((10, 10), (16, 10))  # 7 pixels < min_line_pixels
    assert len(direction_filter(_chain(arm), p)) == 0
    assert len(direction_filter(_chain(arm), TrackingParams(min_line_pixels=7))) == 1
    mask = np.zeros((30, 30), bool)
    mask[5, 3:9] = True  # 6 pixels < min_chain_pixels
    mask[20, 3:25] = True
    labels = np.full(mask.shape, 2, np.uint8)
    ch = extract_chains(mask, labels, p)
    assert len(ch) == 1 and ch.lengths.tolist() == [22]


def test_phase_similarity_separates_opposite_polarity():
    mask = np.zeros((20, 40), bool)
    mask[10, 2:38] = True
    labels = np.full(mask.shape, 2, np.uint8)
    labels[10, 20:] = 6  # gradient reverses: a different edge
    ch = track_edges(mask, labels, TrackingParams(min_chain_pixels=5))
    assert sorted(ch.lengths.tolist()) == [18, 18]
    labels[10, 20:] = 3  # adjacent label: similar with phase_tolerance=1
    assert track_edges(mask, labels, TrackingParams(min_chain_pixels=5)).lengths.tolist() == [36]


def test_given_pixels_equal_a_mask_scan():
    em = detect_edges(_scene(3))
    assert np.array_equal(em.indices, np.flatnonzero(em.mask))
    _same(track_edges(em.mask, em.labels, pixels=em.indices), track_edges(em.mask, em.labels))
    _same(extract_chains(em.mask, em.labels, pixels=em.indices),
          extract_chains(em.mask, em.labels))


def test_edge_pixels_on_the_border_are_tracked():
    # the compiled tracking reads neighbours without bounds checks off the border only
    mask = np.zeros((12, 15), bool)
    mask[0, :] = mask[:, -1] = True  # along the top row, then down the right column
    labels = np.zeros(mask.shape, np.uint8)
    p = TrackingParams(min_chain_pixels=2, phase_tolerance=3)
    fast = track_edges(mask, labels, p)
    _same(fast, track_reference(mask, labels, p))
    assert fast.lengths.tolist() == [15 + 11]


def test_labels_out_of_range_raise():
    mask = np.zeros((8, 8), bool)
    mask[4, 1:7] = True
    labels = np.zeros(mask.shape, np.uint8)
    labels[4, 3] = 9
    with pytest.raises(ValueError):
        track_edges(mask, labels)
