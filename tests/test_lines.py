"""Tests of pipeline.lines: Hough + refit accuracy, fusion, 16-bit contrast, invariance, input."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.edges import EdgeParams, detect_edges
from pipeline.errors import InputError
from pipeline.lines import (LINE_PARAM_CLASSES, LineParams, LineSegments, _Fitted, detect_lines,
                            fuse_segments)
from pipeline.params import parse_params
from pipeline.tracking import extract_chains

from .test_edges import _rotated_rectangle


def _step_edge(shape, p, q, lo=60.0, hi=160.0, blur=1.0, noise=0.0, seed=0, ss=8):
    """Anti-aliased step edge along the line through p and q, bright on the side that
    (-d_y, d_x) points to, d the unit vector from p to q."""
    h, w = shape
    yy, xx = (np.mgrid[0:h * ss, 0:w * ss] - (ss - 1) / 2) / ss
    d = np.subtract(q, p) / np.hypot(*np.subtract(q, p))
    side = (xx - p[0]) * d[1] - (yy - p[1]) * d[0]
    img = np.where(side < 0, hi, lo).astype(np.float32)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), blur)
    rng = np.random.default_rng(seed)
    return img + rng.normal(0, noise, img.shape).astype(np.float32)


def _angle_deg(p1, p2):
    return math.degrees(math.atan2(p2[1] - p1[1], p2[0] - p1[0])) % 180.0


@pytest.mark.parametrize("angle", [0.0, 11.3, 27.0, 44.0, 45.0, 61.7, 90.0, 118.0, 163.0])
def test_hough_refit_recovers_known_segment(angle):
    # a noisy step edge crossing the image: the segment runs between the first and last pixel
    # columns (or rows) where an edge pixel can be (detect_edges keeps off the 1-px border)
    h = w = 121
    c = np.array([60.3, 59.8])
    u = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
    img = _step_edge((h, w), c - 200 * u, c + 200 * u, noise=2.0, seed=int(angle))
    segs = detect_lines(img)
    assert len(segs) >= 1
    i = int(np.argmax(segs.length))
    p1, p2 = segs.p1[i], segs.p2[i]
    da = abs(_angle_deg(p1, p2) - angle)
    assert min(da, 180 - da) < 0.5
    # perpendicular distance of both end points from the true line
    for p in (p1, p2):
        assert abs((p[0] - c[0]) * u[1] - (p[1] - c[1]) * u[0]) < 0.3
    # end points: where the true line leaves the box [1, w-2] x [1, h-2]
    t_lo, t_hi = -np.inf, np.inf
    for k, lim in ((0, w - 2), (1, h - 2)):
        if abs(u[k]) > 1e-9:
            ta, tb = sorted([(1 - c[k]) / u[k], (lim - c[k]) / u[k]])
            t_lo, t_hi = max(t_lo, ta), min(t_hi, tb)
    got = sorted([p1, p2], key=lambda p: (p - c) @ u)
    # At exactly 45 degrees the line's last stair step at the border is a single vertical step,
    # which the direction filter drops as a trailing fault: that end may lose one diagonal step.
    tol = 1.5 if angle == 45.0 else 0.5
    for t, g in zip((t_lo, t_hi), got):
        assert np.hypot(*(c + t * u - g)) < tol, (c + t * u, g)
    assert segs.support[i] > 0.9 * np.abs(p2 - p1).max()
    # Sobel/8 is a central difference: a step of 100 blurred to sigma s peaks at
    # 50 erf(1 / (s sqrt 2))
    s = math.sqrt(1.0 + 0.65**2 + 1 / 12)  # image blur, edge_sigma, anti-aliasing box
    assert segs.contrast[i] == pytest.approx(50 * math.erf(1 / (s * math.sqrt(2))), rel=0.1)
    # normal points from dark to bright
    n_true = np.array([-u[1], u[0]])
    assert segs.normal[i] @ n_true > 0.99


def _fitted_from(segs: list[tuple]) -> _Fitted:
    """Fitted segments with uniform voter moments along each (for fusion unit tests)."""
    p1 = np.array([s[0] for s in segs], float)
    p2 = np.array([s[1] for s in segs], float)
    nrm = np.array([s[2] for s in segs], np.float32)
    ln = np.hypot(*(p2 - p1).T)
    d = (p2 - p1) / ln[:, None]
    var = ln**2 / 12.0  # uniform along the segment, no spread across it
    cov = np.column_stack([var * d[:, 0] ** 2, var * d[:, 0] * d[:, 1], var * d[:, 1] ** 2])
    out = LineSegments(p1, p2, np.round(ln).astype(np.int32), np.full(len(p1), 20, np.float32), nrm)
    return _Fitted(out, ln.copy(), (p1 + p2) / 2, cov)


def test_fusion_merges_collinear_broken_pieces():
    n = (0.0, 1.0)
    f = _fitted_from([((10.0, 50.0), (60.0, 50.4), n), ((64.0, 50.5), (120.0, 51.0), n)])
    out = fuse_segments(f).segs
    assert len(out) == 1
    assert np.allclose(sorted([out.p1[0][0], out.p2[0][0]]), [10.0, 120.0], atol=0.1)
    assert out.support[0] == f.segs.support.sum()


def test_fusion_keeps_parallel_lines_apart():
    n = (0.0, 1.0)
    f = _fitted_from([((10.0, 50.0), (60.0, 50.0), n), ((62.0, 55.0), (120.0, 55.0), n),
                      ((10.0, 55.0), (60.0, 55.0), n)])
    out = fuse_segments(f).segs
    # the two at y = 55 fuse; the one at y = 50 (5 px away) stays alone
    assert len(out) == 2
    ys = sorted(np.round((out.p1[:, 1] + out.p2[:, 1]) / 2, 3).tolist())
    assert ys == [50.0, 55.0]


def test_fusion_respects_polarity_and_angle():
    up, down = (0.0, 1.0), (0.0, -1.0)
    f = _fitted_from([((10.0, 50.0), (60.0, 50.0), up), ((63.0, 50.0), (120.0, 50.0), down),
                      ((10.0, 90.0), (60.0, 90.0), up), ((62.0, 90.0), (110.0, 100.0), up)])
    assert len(fuse_segments(f).segs) == 4


def test_detect_lines_fuses_a_broken_edge():
    img = _step_edge((100, 200), (-50.0, 50.3), (250.0, 53.0), noise=1.0)
    img[:, 100:102] = 20.0  # a thin dark pole occludes the edge
    def horizontal(s):
        d = s.p2 - s.p1
        return s.length[np.abs(d[:, 1]) < 0.2 * np.abs(d[:, 0])]
    with_fuse = horizontal(detect_lines(img))
    without = horizontal(detect_lines(img, line=LineParams(fuse=False)))
    assert len(without) == 2 and len(with_fuse) == 1
    assert with_fuse[0] > 190


def test_sixteen_bit_tiny_contrast_after_stretch():
    # a 16-bit tile whose buildings differ by only 40 counts: the caller stretches to 0..255
    raw = _step_edge((120, 160), (-30.0, 20.0), (200.0, 95.0), lo=1000.0, hi=1040.0, noise=0.8)
    raw = np.round(raw).astype(np.uint16)
    lo, hi = np.percentile(raw, [0.5, 99.5])
    stretched = (raw.astype(np.float32) - lo) * (255.0 / (hi - lo))
    segs = detect_lines(stretched)
    assert len(segs) >= 1
    i = int(np.argmax(segs.length))
    assert segs.length[i] > 140
    assert abs(_angle_deg(segs.p1[i], segs.p2[i]) - math.degrees(math.atan2(75, 230))) < 0.5
    # without the stretch, 40 grey levels is still well above the absolute thresholds
    assert len(detect_lines(raw.astype(np.float32) - 1000.0)) >= 1


def test_relative_thresholds_make_detect_lines_affine_invariant():
    img = _step_edge((120, 160), (-30.0, 20.0), (200.0, 95.0), noise=2.0)
    img = np.maximum(img, _step_edge((120, 160), (50.0, -40.0), (90.0, 200.0), noise=0.0) - 40)
    p = EdgeParams(edge_threshold_mode="relative")
    a = detect_lines(img, p)
    # (float32 keeps ~1e-7 relative precision: a shift by 1000 of a 0.01-scaled image would
    # quantise the noise itself, so the change stays moderate)
    b = detect_lines(img * 0.25 + 300.0, p)
    assert len(a) == len(b) >= 2
    assert np.allclose(a.as_array(), b.as_array(), atol=0.05)
    assert np.allclose(b.contrast, a.contrast * 0.25, rtol=1e-3)


def test_timings_and_param_classes():
    img = _step_edge((60, 80), (-10.0, 20.0), (100.0, 40.0), noise=1.0)
    t: dict = {}
    detect_lines(img, timings=t)
    assert set(t) == {"edges", "lines"} and all(v >= 0 for v in t.values())
    e, tr, ln = parse_params(LINE_PARAM_CLASSES,
                             {"edge_sigma": 1.0, "max_faults": 3, "fuse_gap": 2})
    assert (e.edge_sigma, tr.max_faults, ln.fuse_gap) == (1.0, 3, 2.0)


def test_empty_and_flat_images():
    assert len(detect_lines(np.zeros((50, 50), np.float32))) == 0
    segs = detect_lines(np.full((5, 5), 7, np.uint8))
    assert segs.p1.shape == (0, 2) and segs.as_array().shape == (0, 4)


@pytest.mark.parametrize("bad", [np.zeros((4, 4, 2)), np.zeros((0, 10)), [[np.inf] * 5] * 5,
                                 np.ones(12), [[1, 2], [3, 4]]])
def test_bad_input_raises(bad):
    with pytest.raises(InputError):
        detect_lines(bad)


@pytest.mark.parametrize("angle", [0.0, 7.0, 23.0, 41.0, 66.0])
def test_rectangle_outline_gives_its_four_sides(angle):
    # a roof outline: one closed chain; each side must come out as one segment, the end points
    # short of the corners only by the blur's rounding of the corner
    img, corners = _rotated_rectangle(angle=angle)
    img = img + np.random.default_rng(int(angle)).normal(0, 3.0, img.shape).astype(np.float32)
    segs = detect_lines(img)
    assert len(segs) == 4
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        err = [min(np.hypot(*(p1 - a)) + np.hypot(*(p2 - b)),
                   np.hypot(*(p1 - b)) + np.hypot(*(p2 - a))) for p1, p2 in zip(segs.p1, segs.p2)]
        i = int(np.argmin(err))
        da = abs(_angle_deg(segs.p1[i], segs.p2[i]) - _angle_deg(a, b))
        assert min(da, 180 - da) < 0.5
        assert err[i] < 7.0  # both ends together
        assert segs.length[i] > 0.9 * np.hypot(*(b - a)) - 0.5


def test_detect_lines_reuses_a_given_edge_map():
    img = _step_edge((60, 80), (-10.0, 20.0), (100.0, 40.0), noise=1.0)
    em = detect_edges(img)
    a, b = detect_lines(img), detect_lines(img, edge_map=em)
    assert np.array_equal(a.as_array(), b.as_array())
    with pytest.raises(InputError):
        detect_lines(img[:50], edge_map=em)


@pytest.mark.parametrize("width", [120, 640])  # 640: long chain, capped Hough angle step
def test_hough_accumulator_rejects_off_line_pixels(width):
    # A straight chain with a hook of pixels 3 px off its line at one end (the lag of a corner):
    # the least-squares shortcut does not apply, the accumulator decides, and the hook does not
    # vote, so the refit line and its end points ignore it.
    from pipeline.lines import hough_segments
    from pipeline.tracking import Chains

    ang = math.radians(17.0 if width < 300 else 7.0)
    far = 2.0 * width
    img = _step_edge((80 + width // 8, width), (-20.0, 20.0),
                     (-20.0 + far * math.cos(ang), 20.0 + far * math.sin(ang)), noise=0.5, ss=4)
    em = detect_edges(img)
    ch = extract_chains(em.mask, em.labels)
    i = int(np.argmax(ch.lengths))
    pts = ch.chain(i)
    pts = pts[np.argsort(pts[:, 0])]
    end = pts[-1]
    hook = np.array([end + [1, -3], end + [2, -3], end + [3, -4], end + [4, -4], end + [5, -5]])
    allp = np.vstack([pts, hook]).astype(np.int32)
    chains = Chains(allp[:, 0].copy(), allp[:, 1].copy(), np.array([0, len(allp)]),
                    ch.codes[i:i + 1].copy())
    seg = hough_segments(chains, em).segs
    assert len(seg) == 1
    da = abs(_angle_deg(seg.p1[0], seg.p2[0]) - math.degrees(ang))
    assert min(da, 180 - da) < 0.5
    assert seg.support[0] == len(pts)
    assert max(seg.p1[0][0], seg.p2[0][0]) < end[0] + 1.0


# ------------------------------------------------------------------ compiled paths vs references

from pipeline.lines import (_fuse_segments_reference, _fusion_components,  # noqa: E402
                            _fusion_components_reference, _hough_segments_numpy, _tls, _tls_dir,
                            hough_segments)
from pipeline.tracking import Chains  # noqa: E402

from .test_tracking import _scene  # noqa: E402


def _same_fitted(a: _Fitted, b: _Fitted, atol=1e-9):
    assert len(a.segs) == len(b.segs)
    assert np.array_equal(a.segs.support, b.segs.support)
    for f in ("p1", "p2", "contrast", "normal"):
        assert np.allclose(getattr(a.segs, f), getattr(b.segs, f), rtol=0, atol=atol), f
    assert np.allclose(a.w, b.w, rtol=1e-12)
    assert np.allclose(a.mean, b.mean, rtol=0, atol=atol)
    assert np.allclose(a.cov, b.cov, rtol=1e-9, atol=atol)


def _long_chains(seed):
    """Long straight edges (capped Hough angle step, voters chosen again) plus clutter."""
    img = _step_edge((160, 700), (-20.0, 30.0), (720.0, 101.0), noise=1.5, seed=seed, ss=2)
    img = np.minimum(img, _step_edge((160, 700), (-20.0, 140.0), (720.0, 60.0), noise=0.0,
                                     ss=2) + 30)
    return img


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("subpixel", [True, False])
def test_hough_kernel_equals_numpy_reference(seed, subpixel):
    line = LineParams(subpixel=subpixel)
    for img in (_scene(seed, shape=(160, 200)), _long_chains(seed)):
        em = detect_edges(img)
        ch = extract_chains(em.mask, em.labels)
        a = hough_segments(ch, em, line)
        b = _hough_segments_numpy(ch, em, line)
        assert len(a.segs) >= 3
        _same_fitted(a, b)


def test_hough_kernel_takes_every_path():
    # chains through the accumulator (a hook), with a capped step (long), with fewer than two
    # voters (dropped), and of one pixel: the kernel and the reference agree on all
    em = detect_edges(_long_chains(3))
    ch = extract_chains(em.mask, em.labels)
    i = int(np.argmax(ch.lengths))
    pts = ch.chain(i)
    hook = pts[-1] + np.array([[1, -3], [2, -3], [3, -4], [4, -4], [5, -5]])
    parts = [np.vstack([pts, hook]), pts[:40], np.array([[50, 50], [58, 52]]), pts[:1]]
    codes = [ch.codes[i]] * 2 + [np.uint8(8), ch.codes[i]]
    allp = np.vstack(parts).astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    chains = Chains(allp[:, 0].copy(), allp[:, 1].copy(), offsets, np.array(codes, np.uint8))
    a, b = hough_segments(chains, em), _hough_segments_numpy(chains, em)
    _same_fitted(a, b)
    assert 2 <= len(a.segs) <= 3


def test_lattice_ties_vote():
    # a vertical chain with pixels exactly 1 px (the voter distance) off its least-squares line
    # x = 20 on both sides (balanced, so that the line is exactly vertical): every pixel votes,
    # although the computed distances come out a few ulp above 1 (cos(pi / 2) is not 0)
    ys = np.arange(10, 40, dtype=np.int32)
    xs = np.full(30, 20, np.int32)
    xs[[5, 24]] = 21
    xs[[10, 19]] = 19
    em = detect_edges(_step_edge((50, 40), (20.3, -10.0), (20.3, 60.0)))
    chains = Chains(xs, ys, np.array([0, 30]), np.array([1 << 1], np.uint8))
    for fn in (hough_segments, _hough_segments_numpy):
        assert fn(chains, em, LineParams(subpixel=False)).segs.support.tolist() == [30]


def test_tls_direction_without_trigonometry():
    rng = np.random.default_rng(11)
    c = rng.normal(size=(20000, 3)) * rng.choice([1e-6, 1.0, 1e4], (20000, 1))
    c[:, [0, 2]] = np.abs(c[:, [0, 2]])
    c[:500, 1] = 0.0  # axis-aligned: theta 0 or pi/2
    c[500:1000, 1] = -0.0
    c[1000:1500, 2] = c[1000:1500, 0]  # theta +-pi/4
    u, _ = _tls(c[:, 0], c[:, 1], c[:, 2])
    v = np.array([_tls_dir(*row) for row in c])
    assert np.allclose(u, v, rtol=0, atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1])
def test_fusion_kernels_equal_reference(seed):
    rng = np.random.default_rng(seed)
    # many short pieces of a few long lines (fusable), and clutter around them
    segs = []
    for _ in range(12):
        p = rng.uniform(0, 400, 2)
        ang = rng.uniform(0, np.pi)
        u = np.array([np.cos(ang), np.sin(ang)])
        nrm = (-u[1], u[0]) if rng.random() < 0.8 else (u[1], -u[0])
        t = 0.0
        for _ in range(int(rng.integers(3, 9))):
            ln = rng.uniform(5, 40)
            off = rng.normal(0, 0.6, 2)
            segs.append((p + t * u + off, p + (t + ln) * u + off, nrm))
            t += ln + rng.uniform(0.5, 12)
    for _ in range(150):
        p = rng.uniform(0, 400, 2)
        q = p + rng.normal(0, 15, 2)
        segs.append((p, q, tuple(rng.normal(size=2))))
    f = _fitted_from(segs)
    for line in (LineParams(), LineParams(fuse_gap=3.0, fuse_angle_deg=10.0),
                 LineParams(fuse_gap=0.0), LineParams(fuse_max_rms=0.2)):
        ng, grp = _fusion_components(f, line)
        ng2, grp2 = _fusion_components_reference(f, line)
        assert ng == ng2 and np.array_equal(grp, grp2)
        _same_fitted(fuse_segments(f, line), _fuse_segments_reference(f, line))
    assert _fusion_components(f, LineParams())[0] < len(f.segs) - 20  # many pieces fused


def test_fusion_of_detected_lines_equals_reference():
    em = detect_edges(_scene(4, shape=(200, 260)))
    f = hough_segments(extract_chains(em.mask, em.labels), em)
    a, b = fuse_segments(f), _fuse_segments_reference(f)
    assert len(a.segs) < len(f.segs)
    _same_fitted(a, b)
