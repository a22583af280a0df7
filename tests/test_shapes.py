"""Tests of pipeline.shapes: corners, U-shapes, parallelograms and the conflict rules (paper II.C).

Inputs are plain arrays of segments (known geometry) wrapped in a SimpleNamespace, so the tests do
not depend on the line extractor; the evidence stage gets gradients of small rendered scenes
(flat-shaded polygons, Sobel / 8 computed here), so they do not depend on the edge detector
either.
"""
from __future__ import annotations

import math
import time
from dataclasses import fields, replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipeline.camera import SimpleCamera
from pipeline.errors import InputError, ParameterError
from pipeline.params import parse_params
from pipeline.shapes import (
    SHAPE_PARAM_CLASSES,
    SOURCE_CLOSED,
    SOURCE_COMPLEMENTED,
    SOURCE_FACADE,
    ShapeParams,
    _Evidence,
    _greedy_keep_nb,
    _greedy_keep_py,
    _quad_inter_py,
    _ray_runs_nb,
    _ray_runs_py,
    _roof_leans_nb,
    _roof_leans_py,
    _segment_hits_nb,
    _segment_hits_py,
    _segment_support_nb,
    _segment_support_py,
    _sweep_side_nb,
    _best_bottoms_nb,
    _best_bottoms_py,
    _farthest_bottoms_nb,
    _farthest_bottoms_py,
    _outer_contour,
    _sweep_side_py,
    organise as _organise,
    part_sides,
    quad_intersection_areas,
    vertical_vanishing_point,
)

# The rules of the evidence stage (semantics, facades, conflicts) are tested here on crafted
# scenes with the learned ranking off: its tree ensemble judges simulated imagery, and has its
# own tests (tests/test_ranker.py).
P0 = ShapeParams(ranker=False)


def organise(lines, params: ShapeParams = P0, *args, **kwargs):
    """pipeline.shapes.organise with the rules' parameters P0 by default."""
    return _organise(lines, params, *args, **kwargs)


def segs(*rows) -> SimpleNamespace:
    a = np.array(rows, float).reshape(-1, 4)
    return SimpleNamespace(p1=a[:, :2].copy(), p2=a[:, 2:].copy())


def join(*parts: SimpleNamespace) -> SimpleNamespace:
    return SimpleNamespace(p1=np.concatenate([p.p1 for p in parts]),
                           p2=np.concatenate([p.p2 for p in parts]))


def polygon_lines(v, shrink: float = 0.0) -> SimpleNamespace:
    """The sides of polygon v as segments, each shortened by ``shrink`` px at both ends."""
    v = np.asarray(v, float)
    rows = []
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        u = (b - a) / np.linalg.norm(b - a)
        rows.append((*(a + shrink * u), *(b - shrink * u)))
    return segs(*rows)


def shoelace(v) -> float:
    v = np.asarray(v, float)
    return 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))


def same_quad(a, b, tol=1e-6) -> bool:
    """Same vertices in the same cyclic order (any start)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return any(np.allclose(np.roll(a, k, axis=0), b, atol=tol) for k in range(4))


def iou(a, b) -> float:
    inter, _ = cv2.intersectConvexConvex(np.float32(a), np.float32(b))
    return inter / (abs(shoelace(a)) + abs(shoelace(b)) - inter)


def dist_to_line(p, lines, i) -> float:
    a, b = lines.p1[i], lines.p2[i]
    d = (b - a) / np.linalg.norm(b - a)
    w = np.asarray(p, float) - a
    return abs(w[0] * d[1] - w[1] * d[0])


def check_side_convention(P, lines, k):
    """Clockwise in the image, and side j (vertex j -> j+1) lies on line lines[k][j]."""
    v = P.vertices[k]
    assert shoelace(v) > 0
    for j, lid in enumerate(P.lines[k]):
        mid = 0.5 * (v[j] + v[(j + 1) % 4])
        assert dist_to_line(mid, lines, lid) < 1e-6


RECT = np.array([[20, 30], [140, 30], [140, 110], [20, 110]], float)


# ---------------------------------------------------------------------------------------------
# Parts and corners
# ---------------------------------------------------------------------------------------------


def test_part_sides_follow_the_paper_definition():
    # steep line (|dx| < |dy|): left / right by x; flat line: above / below by y
    p1 = np.array([[0, 0], [0, 0], [10, 0], [10, 0]], float)
    p2 = np.array([[1, 10], [1, 10], [0, 1], [0, 1]], float)
    pts = np.array([[5, 5], [-5, 5], [5, 10], [5, -10]], float)
    np.testing.assert_array_equal(part_sides(p1, p2, pts), [1, -1, 1, -1])


def test_corner_belief_numbers():
    lines = segs((0, 0, 100, 0), (104, 5, 104, 80))
    c = organise(lines).corners
    assert len(c) == 1
    np.testing.assert_allclose(c.vertex[0], [104, 0], atol=1e-9)
    np.testing.assert_array_equal(c.lines[0], [0, 1])
    # gaps 4 and 5 px against min(extent, corner_gap_px = 32): min(1 - 4/32, 1 - 5/32)
    assert c.belief[0] == pytest.approx(1 - 5 / 32, abs=1e-6)
    # with a huge absolute gap scale the paper's relative belief remains: 1 - 5 / 80
    c = organise(lines, replace(P0, corner_gap_px=200.0)).corners
    assert c.belief[0] == pytest.approx(1 - 5 / 80, abs=1e-6)


def test_corner_min_side_and_angle_and_threshold():
    short = segs((0, 0, 100, 0), (100, 2, 100, 20))  # reaches 20 px from the vertex
    assert len(organise(short).corners) == 0  # lenTh = 20 needs more than 20
    assert len(organise(short, replace(P0, corner_min_side_px=10.0)).corners) == 1
    a = math.radians(15)
    narrow = segs((0, 0, 100, 0), (100, 0, 100 - 80 * math.cos(a), 80 * math.sin(a)))
    assert len(organise(narrow).corners) == 0  # 15 degrees < corner_min_angle_deg
    assert len(organise(narrow, replace(P0, corner_min_angle_deg=10.0)).corners) == 1
    gappy = segs((0, 0, 100, 0), (120, 0, 120, 80))  # 20 px gap: belief 1 - 20/32 = 0.375
    assert len(organise(gappy).corners) == 0
    c = organise(gappy, replace(P0, corner_belief_min=0.3)).corners
    assert c.belief[0] == pytest.approx(1 - 20 / 32, abs=1e-6)


def test_crossing_lines_are_not_corners_but_t_junctions_can_be():
    cross = segs((0, 50, 100, 50), (50, 0, 50, 100))
    assert len(organise(cross).corners) == 0
    tee = segs((0, 50, 100, 50), (50, 52, 50, 120))  # stem ends 2 px short of the long line
    assert len(organise(tee).corners) == 0  # the paper's corners need an end at the vertex
    c = organise(tee, replace(P0, corner_t_belief=0.8)).corners
    assert len(c) == 1 and c.belief[0] == pytest.approx(0.8, abs=1e-6)
    np.testing.assert_allclose(c.vertex[0], [50, 50], atol=1e-9)


def test_block_off_rule():
    a = (0, 0, 100, 0)
    b = (103, 0, 103, 80)   # corner with a, 3 px beyond a's end
    c = (110, 0, 110, 80)   # corner with a, 10 px beyond: belief 1 - 10/32 > 0.5
    without = organise(segs(a, c)).corners
    assert [tuple(x) for x in without.lines] == [(0, 1)]
    with_b = organise(segs(a, c, b)).corners
    pairs = {tuple(x) for x in with_b.lines}
    assert (0, 2) in pairs and (0, 1) not in pairs  # b blocks a and c
    # a line beyond c does not block c
    d = (125, 0, 125, 80)
    pairs = {tuple(x) for x in organise(segs(a, c, d)).corners.lines}
    assert (0, 1) in pairs


# ---------------------------------------------------------------------------------------------
# Parallelograms
# ---------------------------------------------------------------------------------------------


def test_rectangle_gives_one_parallelogram_and_its_four_corners():
    lines = polygon_lines(RECT)
    # shuffle the order and flip two segments' directions
    order = [2, 0, 3, 1]
    lines = SimpleNamespace(p1=lines.p1[order].copy(), p2=lines.p2[order].copy())
    lines.p1[[0, 3]], lines.p2[[0, 3]] = lines.p2[[0, 3]].copy(), lines.p1[[0, 3]].copy()
    sh = organise(lines, image_shape=(200, 200))
    P = sh.parallelograms
    assert len(P) == 1 and not P.complemented[0] and not P.absorbed[0]
    assert P.belief[0] == pytest.approx(1.0, abs=1e-5)
    assert sorted(P.lines[0]) == [0, 1, 2, 3]
    np.testing.assert_allclose(P.vertices[0], RECT, atol=1e-9)  # clockwise from the top-left
    check_side_convention(P, lines, 0)
    c = sh.corners
    assert len(c) == 4 and np.all(c.belief > 0.999)
    got = sorted(map(tuple, np.round(c.vertex, 6)))
    assert got == sorted(map(tuple, RECT))


@pytest.mark.parametrize("seed", range(4))
def test_rotated_parallelograms_with_gaps(seed):
    rng = np.random.default_rng(seed)
    o = rng.uniform(150, 250, 2)
    th = rng.uniform(0, 2 * math.pi)
    alpha = math.radians(rng.uniform(55, 85))  # a non-right interior angle
    e1 = rng.uniform(80, 140) * np.array([math.cos(th), math.sin(th)])
    e2 = rng.uniform(60, 100) * np.array([math.cos(th + alpha), math.sin(th + alpha)])
    v = np.array([o, o + e1, o + e1 + e2, o + e2])
    if shoelace(v) < 0:
        v = v[::-1]
    lines = polygon_lines(v, shrink=3.0)  # every corner has a 3 px gap on both lines
    P = organise(lines).parallelograms
    assert len(P) == 1 and not P.complemented[0]
    assert same_quad(P.vertices[0], v, tol=1e-6)
    assert P.belief[0] == pytest.approx(1 - 3 / 32, abs=1e-5)
    check_side_convention(P, lines, 0)


def test_u_shape_is_complemented_at_the_arm_ends():
    left, base, right = (20, 110, 20, 30), (20, 30, 140, 30), (140, 30, 140, 110)
    lines = segs(left, base, right)
    P = organise(lines).parallelograms
    assert len(P) == 1 and P.complemented[0] and not P.absorbed[0]
    assert len(P.lines[0]) == 3 and P.lines[0][1] == 1  # arm, base, arm
    assert P.belief[0] == pytest.approx(1.0, abs=1e-6)
    assert same_quad(P.vertices[0], RECT)
    check_side_convention(P, lines, 0)
    # the synthetic side (vertex 3 -> 0) closes the arms' ends, at y = 110
    np.testing.assert_allclose(P.vertices[0][[3, 0], 1], [110, 110], atol=1e-9)


def test_unequal_arms_complement_at_the_longer_arm():
    lines = segs((20, 110, 20, 30), (20, 30, 140, 30), (140, 30, 140, 90))
    P = organise(lines).parallelograms
    assert len(P) == 1 and P.complemented[0]
    assert same_quad(P.vertices[0], RECT)
    # belief 1 - weight * (1 - 60 / 80) with complement_agreement_weight = 0.25
    assert P.belief[0] == pytest.approx(1 - 0.25 * (1 - 60 / 80), abs=1e-6)
    # complementation can be switched off
    assert len(organise(lines, replace(P0, complement_belief_min=1.0)).parallelograms) == 0


def test_neighbour_absorb_replaces_the_complemented_side():
    u = segs((20, 20, 20, 120), (20, 20, 160, 20), (160, 20, 160, 120))
    e = segs((60, 123, 120, 123))  # 3 px beyond the arm ends, too far from them for corners
    lines = join(u, e)
    sh = organise(lines)
    assert len(sh.corners) == 2  # only the U's corners
    P = sh.parallelograms
    assert len(P) == 1 and P.complemented[0] and P.absorbed[0]
    assert len(P.lines[0]) == 4 and P.lines[0][3] == 3  # the absorbing line is the last side
    expect = np.array([[20, 20], [160, 20], [160, 123], [20, 123]], float)
    assert same_quad(P.vertices[0], expect, tol=1e-6)
    check_side_convention(P, lines, 0)
    # a line too far away (10 px > absorb_distance_px) is not absorbed
    far = join(u, segs((60, 130, 120, 130)))
    P = organise(far).parallelograms
    assert len(P) == 1 and not P.absorbed[0] and len(P.lines[0]) == 3


def test_outer_contour_rule_deletes_the_inner_parallelogram():
    T, R, B, Lf = (20, 20, 220, 20), (220, 20, 220, 140), (220, 140, 20, 140), (20, 140, 20, 20)
    R1, M, L1 = (220, 20, 220, 70), (220, 70, 20, 70), (20, 70, 20, 20)
    lines = segs(T, R, B, Lf, R1, M, L1)
    # the higher-belief rule off (IoU of inner and outer is 0.42 anyway), so only the outer
    # contour rule can remove the inner one
    p = replace(P0, overlap_iou_max=1.0)
    P = organise(lines, p).parallelograms
    assert len(P) == 1 and not P.complemented[0]
    assert sorted(P.lines[0]) == [0, 1, 2, 3]
    # a nested rectangle sharing no line (a roof-top structure) is kept
    inner = polygon_lines([[80, 60], [160, 60], [160, 110], [80, 110]])
    P = organise(join(segs(T, R, B, Lf), inner), p).parallelograms
    assert len(P) == 2
    # without the bottom line the outer one is only complemented: its guessed side does not
    # delete the closed inner one (without twin sides: R1 and L1 are collinear pieces of R and
    # Lf, twins of them, and with twins the inner one may be closed on R and Lf instead)
    lines = segs(T, R, Lf, R1, M, L1)
    P = organise(lines, replace(p, twin_distance_px=0.0)).parallelograms
    closed = [k for k in range(len(P)) if not P.complemented[k]]
    assert len(closed) == 1 and sorted(P.lines[closed[0]]) == [0, 3, 4, 5]
    P = organise(lines, p).parallelograms
    closed = [k for k in range(len(P)) if not P.complemented[k]]
    assert len(closed) == 1
    assert same_quad(P.vertices[closed[0]], [[20, 20], [220, 20], [220, 70], [20, 70]])
    check_side_convention(P, lines, closed[0])
    assert any(same_quad(P.vertices[k], [[20, 20], [220, 20], [220, 140], [20, 140]])
               for k in range(len(P)) if P.complemented[k])


def test_higher_belief_rule_keeps_the_better_of_overlapping_parallelograms():
    A = np.array([[20, 20], [140, 20], [140, 100], [20, 100]], float)
    Bq = A + [10, 8]
    lines = join(polygon_lines(A), polygon_lines(Bq, shrink=6.0))
    assert iou(A, Bq) > 0.6
    P = organise(lines).parallelograms
    assert len(P) == 1
    assert same_quad(P.vertices[0], A) and P.belief[0] == pytest.approx(1.0, abs=1e-5)
    # without the conflict both are there, B with its lower belief
    P = organise(lines, replace(P0, overlap_iou_max=1.0)).parallelograms
    found = [k for k in range(len(P)) if same_quad(P.vertices[k], Bq, 1e-6)]
    assert len(found) == 1 and P.belief[found[0]] == pytest.approx(1 - 6 / 32, abs=1e-5)


def test_duplicated_lines_give_one_parallelogram():
    r = polygon_lines(RECT)
    P = organise(join(r, r)).parallelograms
    assert len(P) == 1 and same_quad(P.vertices[0], RECT)


def test_oblique_box_gives_roof_and_two_facades():
    cam = SimpleCamera(focal_px=9657.0, center=(0.0, 0.0, 1931.4), u0=-3000.0, v0=-1500.0)
    # A 40 m x 30 m x 30 m box about 3000 px east and 2000 px south of the nadir.
    x0, x1, y0, y1, h = 620.0, 660.0, -420.0, -390.0, 30.0
    foot = np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]])  # NW, NE, SE, SW
    low, _ = cam.project(np.c_[foot, np.zeros(4)])
    top, _ = cam.project(np.c_[foot, np.full(4, h)])
    # Nadir to the north-west: the west and north walls face it and show.
    # West wall: SW-NW; north wall: NW-NE (indices into foot).
    roof = top
    west = np.array([top[3], top[0], low[0], low[3]])
    north = np.array([top[0], top[1], low[1], low[0]])
    rows = [(*top[i], *top[(i + 1) % 4]) for i in range(4)]          # roof outline
    rows += [(*low[3], *low[0]), (*low[0], *low[1])]                  # footprint edges
    rows += [(*low[i], *top[i]) for i in (3, 0, 1)]                   # vertical edges
    lines = segs(*rows)
    sh = organise(lines, image_shape=(1024, 1024))
    P = sh.parallelograms
    assert len(P) == 3 and not P.complemented.any()
    for truth in (roof, west, north):
        assert max(iou(P.vertices[k], truth) for k in range(3)) > 0.99
    for k in range(3):
        check_side_convention(P, lines, k)
    # roof and facades share roof edges (on opposite sides), none was deleted as a conflict
    shared = set(P.lines[0]) & set(P.lines[1]) | set(P.lines[0]) & set(P.lines[2])
    assert shared


def test_image_shape_drops_shapes_outside_the_image():
    lines = polygon_lines(RECT + [150, 0])  # x up to 290
    assert len(organise(lines, image_shape=(200, 400)).parallelograms) == 1
    assert len(organise(lines, image_shape=(200, 200)).parallelograms) == 0
    with pytest.raises(InputError):
        organise(lines, image_shape=(0, 10))


def test_permutation_invariance():
    rng = np.random.default_rng(3)
    base = join(polygon_lines(RECT), polygon_lines(RECT + [200, 40], shrink=2.0),
                segs((20, 300, 20, 200), (20, 200, 160, 200), (160, 200, 160, 300)))
    perm = rng.permutation(len(base.p1))
    shuffled = SimpleNamespace(p1=base.p1[perm], p2=base.p2[perm])
    a = organise(base).parallelograms
    b = organise(shuffled).parallelograms
    assert len(a) == len(b) == 3

    def key(P, ids):
        return sorted((round(float(P.belief[k]), 5), tuple(sorted(ids[i] for i in P.lines[k])))
                      for k in range(len(P)))

    assert key(a, np.arange(len(perm))) == key(b, perm)


# ---------------------------------------------------------------------------------------------
# Noise, scaling, inputs
# ---------------------------------------------------------------------------------------------


def random_segments(rng, n, size, lmin=10.0, lmax=120.0) -> SimpleNamespace:
    c = rng.uniform(0, size, (n, 2))
    a = rng.uniform(0, math.pi, n)
    ln = rng.uniform(lmin, lmax, n)
    d = np.column_stack([np.cos(a), np.sin(a)]) * ln[:, None] / 2
    return SimpleNamespace(p1=c - d, p2=c + d)


def test_noise_lines_do_not_create_parallelograms():
    found = 0
    for seed in range(10):
        lines = random_segments(np.random.default_rng(seed), 100, 1024)
        sh = organise(lines, image_shape=(1024, 1024))
        found += len(sh.parallelograms)
    assert found == 0
    # and a rectangle among noise is found with its own lines
    rng = np.random.default_rng(11)
    noise = random_segments(rng, 100, 1024, lmax=60)
    lines = join(polygon_lines(RECT + [400, 400], shrink=2.0), noise)
    P = organise(lines).parallelograms
    hits = [k for k in range(len(P)) if sorted(P.lines[k]) == [0, 1, 2, 3]]
    assert len(hits) == 1 and same_quad(P.vertices[hits[0]], RECT + [400, 400], 1e-6)


def test_twenty_thousand_segments_do_not_blow_up():
    rng = np.random.default_rng(0)
    lines = random_segments(rng, 20_000, 4096)
    organise(random_segments(rng, 500, 1024))  # numba kernels loaded
    t0 = time.perf_counter()
    sh = organise(lines, image_shape=(4096, 4096))
    dt = time.perf_counter() - t0
    assert dt < 3.0  # generous; the real timing is bench/bench_shapes.py
    assert len(sh.corners) < 3 * len(lines.p1)
    assert len(sh.parallelograms) < len(lines.p1) // 10


def test_dense_clutter_is_bounded():
    # 5,000 long overlapping segments in a 300 px square: every end point is near hundreds.
    lines = random_segments(np.random.default_rng(1), 5_000, 300, lmin=30, lmax=200)
    t0 = time.perf_counter()
    sh = organise(lines)
    assert time.perf_counter() - t0 < 10.0
    assert len(sh.corners) <= 5_000 * P0.corner_neighbours * 2


def test_empty_and_degenerate_inputs():
    sh = organise(segs())
    assert len(sh.corners) == 0 and len(sh.parallelograms) == 0
    assert sh.parallelograms.vertices.shape == (0, 4, 2) and sh.corners.lines.shape == (0, 2)
    assert len(organise(segs((0, 0, 10, 10))).parallelograms) == 0
    zero = join(polygon_lines(RECT), segs((50, 50, 50, 50), (20, 30, 20, 30)))
    P = organise(zero).parallelograms
    assert len(P) == 1 and same_quad(P.vertices[0], RECT)


@pytest.mark.parametrize("bad", [
    SimpleNamespace(p1=np.zeros((3, 2))),
    SimpleNamespace(p1=np.zeros((3, 2)), p2=np.zeros((4, 2))),
    SimpleNamespace(p1=np.zeros((3, 3)), p2=np.zeros((3, 3))),
    SimpleNamespace(p1=np.full((2, 2), np.nan), p2=np.zeros((2, 2))),
    SimpleNamespace(p1=np.full((2, 2), 1e12), p2=np.zeros((2, 2))),
    SimpleNamespace(p1=[["a", "b"]], p2=[[0, 0]]),
])
def test_invalid_lines_raise_input_error(bad):
    with pytest.raises(InputError):
        organise(bad)


def test_parameters_are_documented_and_parse():
    names = [f.name for c in SHAPE_PARAM_CLASSES for f in fields(c)]
    assert all(fields(ShapeParams)[i].metadata["doc"] for i in range(len(names)))
    (p,) = parse_params(SHAPE_PARAM_CLASSES, {"corner_gap_px": 20, "complement_belief_min": 1})
    assert p.corner_gap_px == 20.0
    with pytest.raises(ParameterError):
        parse_params(SHAPE_PARAM_CLASSES, {"corner_belief_min": 1.0})
    try:
        from pipeline.lines import LINE_PARAM_CLASSES
    except ImportError:  # pragma: no cover - the line extractor is another module
        return
    parse_params((*LINE_PARAM_CLASSES, *SHAPE_PARAM_CLASSES), {})  # no name collisions


# ---------------------------------------------------------------------------------------------
# numba kernels against their references
# ---------------------------------------------------------------------------------------------


def random_convex_quads(rng, n):
    out = []
    while len(out) < n:
        c = rng.uniform(0, 100, 2)
        ang = np.sort(rng.uniform(0, 2 * math.pi, 4))
        r = rng.uniform(5, 40, 4)
        q = c + np.c_[r * np.cos(ang), r * np.sin(ang)]
        e = np.roll(q, -1, 0) - q
        turn = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
        if (turn > 1e-3).all():  # convex, positive (clockwise-in-the-image) orientation
            out.append(q)
    return np.array(out)


def test_quad_intersection_matches_reference_and_opencv():
    rng = np.random.default_rng(0)
    A = random_convex_quads(rng, 300)
    B = random_convex_quads(rng, 300)
    got = quad_intersection_areas(A, B)
    np.testing.assert_allclose(got, _quad_inter_py(A, B), rtol=1e-9, atol=1e-9)
    ref = np.array([cv2.intersectConvexConvex(np.float32(a), np.float32(b))[0]
                    for a, b in zip(A, B)])
    np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-2)
    assert (got > 0).sum() > 50  # the sample exercises real overlaps
    np.testing.assert_allclose(quad_intersection_areas(A, A), [shoelace(a) for a in A], rtol=1e-9)


def test_greedy_suppression_matches_reference():
    rng = np.random.default_rng(1)
    n = 200
    i = rng.integers(0, n, 400)
    j = rng.integers(0, n, 400)
    ok = i != j
    a = np.r_[i[ok], j[ok]]
    b = np.r_[j[ok], i[ok]]
    o = np.argsort(a, kind="stable")
    indptr = np.r_[0, np.cumsum(np.bincount(a, minlength=n))].astype(np.int64)
    indices = b[o].astype(np.int64)
    order = rng.permutation(n).astype(np.int64)
    alive = rng.random(n) > 0.1
    got = _greedy_keep_nb(order, indptr, indices, alive.copy())
    np.testing.assert_array_equal(got, _greedy_keep_py(order, indptr, indices, alive.copy()))
    # kept ones never conflict with each other, and every removed alive one has a kept neighbour
    for k in np.flatnonzero(got):
        assert not got[indices[indptr[k]:indptr[k + 1]]].any()
    for k in np.flatnonzero(alive & ~got):
        assert got[indices[indptr[k]:indptr[k + 1]]].any()


def window_grid(n=8, pitch=30.0, size=20.0, o=(50.0, 50.0)):
    """Rows of window-like rectangles: many corners, U-shapes and nested candidates."""
    rects = []
    for i in range(n):
        for j in range(n):
            x, y = o[0] + i * pitch, o[1] + j * pitch
            rects.append(polygon_lines([[x, y], [x + size, y], [x + size, y + size], [x, y + size]],
                                       shrink=1.0))
    return join(*rects)


@pytest.mark.parametrize("make", [
    lambda: window_grid(),
    lambda: join(window_grid(pitch=24.0, size=22.0),
                 random_segments(np.random.default_rng(2), 300, 400)),
    lambda: random_segments(np.random.default_rng(4), 3000, 800),
    lambda: join(*[polygon_lines(RECT * s + [300 * s, 0]) for s in (1.0, 1.5, 2.0, 2.5)]),
])
def test_outputs_are_well_formed(make):
    lines = make()
    sh = organise(lines, replace(P0, corner_min_side_px=10.0), image_shape=(1024, 1024))
    P, C = sh.parallelograms, sh.corners
    n = len(lines.p1)
    assert C.vertex.shape == (len(C), 2) and np.isfinite(C.vertex).all()
    assert (C.lines[:, 0] < C.lines[:, 1]).all() and (C.lines < n).all()
    assert np.all((C.belief > P0.corner_belief_min) & (C.belief <= 1))
    assert len(set(map(tuple, C.lines))) == len(C)
    assert P.vertices.shape == (len(P), 4, 2) and np.isfinite(P.vertices).all()
    assert np.all((P.belief > 0) & (P.belief <= 1)) and np.all(np.diff(P.belief) <= 1e-7)
    for k in range(len(P)):
        ids = P.lines[k]
        assert len(set(ids)) == len(ids) and all(0 <= i < n for i in ids)
        assert len(ids) == (3 if P.complemented[k] and not P.absorbed[k] else 4)
        assert not P.absorbed[k] or P.complemented[k]
        check_side_convention(P, lines, k)


# ---------------------------------------------------------------------------------------------
# Evidence stage (edges=): edge support, vanishing point, facades, roof / facade semantics
# ---------------------------------------------------------------------------------------------

VP = np.array([-3000.0, 260.0])  # vanishing point of verticals, far left of the tiles below


def gradients(img: np.ndarray, sigma: float = 0.7) -> SimpleNamespace:
    """Sobel / 8 of the smoothed image (grey levels per px, the convention of pipeline.edges),
    computed here so that these tests do not depend on the edge detector."""
    b = cv2.GaussianBlur(np.float32(img), (0, 0), sigma)
    return SimpleNamespace(gx=cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=3) / 8,
                           gy=cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=3) / 8)


def render(shape, faces, bg=60.0, noise=1.5, seed=0) -> np.ndarray:
    """Flat-shaded polygons (later ones on top) with anti-aliased edges and Gaussian noise."""
    img = np.full(shape, bg, np.uint8)
    for poly, value in faces:
        cv2.fillPoly(img, [np.round(np.asarray(poly) * 16).astype(np.int32)], int(value),
                     lineType=cv2.LINE_AA, shift=4)
    rng = np.random.default_rng(seed)
    return img.astype(np.float32) + rng.normal(0, noise, shape).astype(np.float32)


def rotated_rect(c, w, h, deg) -> np.ndarray:
    a = math.radians(deg)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    q = np.array([c - w / 2 * u - h / 2 * v, c + w / 2 * u - h / 2 * v,
                  c + w / 2 * u + h / 2 * v, c - w / 2 * u + h / 2 * v])
    return q if shoelace(q) > 0 else q[::-1]


def hanging_facade(top_a, top_b, lean, vp=VP) -> np.ndarray:
    """The facade under a roof edge: bottom = homothety of the top about the vanishing point,
    ``lean`` px down at top_a."""
    k = 1 - lean / np.linalg.norm(vp - top_a)
    q = np.array([top_a, top_b, vp + k * (top_b - vp), vp + k * (top_a - vp)])
    return q if shoelace(q) > 0 else q[::-1]


def building(c=(300.0, 260.0), w=110.0, h=80.0, deg=30.0, lean=45.0):
    """A box building: its roof and the facades under the roof sides facing the nadir."""
    roof = rotated_rect(np.asarray(c), w, h, deg)
    facades = []
    for k in range(4):
        a, b = roof[k], roof[(k + 1) % 4]
        n = np.array([b[1] - a[1], -(b[0] - a[0])])  # outward normal of a clockwise quad
        if np.dot(n, VP - 0.5 * (a + b)) > 0:      # the side faces the nadir
            facades.append(hanging_facade(a, b, lean))
    return roof, facades


def best_iou(P, q) -> float:
    return max((iou(v, q) for v in P.vertices), default=0.0)


def best_clipped_iou(P, q, shape) -> float:
    """best_iou of the parts inside an (H, W) tile (a face cut by the tile counts with the
    part the tile shows, as in bench/bench_shapes.py)."""
    h, w = shape
    tile = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]],
                    np.float32)
    _, pb = cv2.intersectConvexConvex(np.float32(q), tile)
    best = 0.0
    for v in P.vertices:
        _, pa = cv2.intersectConvexConvex(np.float32(v), tile)
        if pa is not None and pb is not None:
            best = max(best, iou(pa.reshape(-1, 2), pb.reshape(-1, 2)))
    return best


def test_segment_hits_kernel_matches_reference():
    rng = np.random.default_rng(3)
    gx = rng.normal(0, 4, (120, 150)).astype(np.float32)
    gy = rng.normal(0, 4, (120, 150)).astype(np.float32)
    A = rng.uniform(-20, 170, (300, 2))
    B = A + rng.normal(0, 40, (300, 2))
    counts = rng.integers(1, 60, 300).astype(np.int64)
    for trim, band in ((0.0, 0), (2.0, 1), (1.0, 2)):
        got = _segment_hits_nb(gx, gy, A, B, counts, trim, band, 3.0, 0.9)
        ref = _segment_hits_py(gx, gy, A, B, counts, trim, band, 3.0, 0.9)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
        assert 0.05 < got[0].mean() < 0.95  # the sample exercises both outcomes


def test_segment_support_kernel_is_exact_above_its_floor():
    rng = np.random.default_rng(13)
    img = render((120, 150), [(rotated_rect(np.array([75.0, 60.0]), 90, 60, 0), 190)])
    g = gradients(img, 0.7)
    g.gx += rng.normal(0, 1.5, g.gx.shape).astype(np.float32)
    # sides of the rectangle, shifted copies, and random segments (some outside the image)
    A = np.r_[rng.uniform(-20, 170, (200, 2)), [[30.0, 30.0], [120.0, 30.0], [30.0, 33.0]]]
    B = np.r_[A[:200] + rng.normal(0, 40, (200, 2)), [[120.0, 30.0], [120.0, 90.0],
                                                      [120.0, 33.0]]]
    counts = np.maximum(np.ceil(np.hypot(*(B - A).T) - 4), 1).astype(np.int64)
    for floor in (0.0, 0.3, 0.5, 0.9):
        got = _segment_support_nb(g.gx, g.gy, A, B, counts, 2.0, 1, 2.0, 0.95, floor)
        ref = _segment_support_py(g.gx, g.gy, A, B, counts, 2.0, 1, 2.0, 0.95, floor)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        m = ~np.isnan(ref)
        above = ref[m] > floor
        np.testing.assert_allclose(got[m][above], ref[m][above], rtol=0, atol=1e-12)
        assert (got[m][~above] <= floor + 1e-12).all()
        assert (got[m][~above] >= ref[m][~above] - 1e-12).all()  # an upper bound of the truth
    assert ref[-3] > 0.95 and ref[-1] < 0.2  # a real side, a side 3 px off the edge


def test_ray_runs_kernel_matches_reference():
    rng = np.random.default_rng(4)
    img = render((160, 160), [(rotated_rect(np.array([80.0, 80.0]), 90, 60, 20), 190)])
    g = gradients(img)
    S = rng.uniform(0, 160, (400, 2))
    ang = rng.uniform(0, 2 * math.pi, 400)
    R = np.column_stack([np.cos(ang), np.sin(ang)])
    lmax = rng.integers(0, 80, 400).astype(np.int64)
    args = (2, 3.0, 0.95, 6, 0.6, 5)
    got = _ray_runs_nb(g.gx, g.gy, S, R, lmax, *args)
    ref = _ray_runs_py(g.gx, g.gy, S, R, lmax, *args)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
    assert (got[0] > 0).sum() >= 5  # some rays start on the rectangle's edges


def test_edge_support_is_the_fraction_of_a_side_crossed_by_an_edge():
    rect = np.array([[40, 30], [160, 30], [160, 110], [40, 110]], float)
    g = gradients(render((150, 200), [(rect, 200)]))
    ev = _Evidence(g.gx, g.gy, tau=4.0, cos_min=math.cos(math.radians(10)), band=1)
    s = ev.quad_support(rect)[0]
    np.testing.assert_array_less(0.97, s)                      # all four sides are edges
    inner = ev.support(np.array([[60.0, 70.0]]), np.array([[140.0, 70.0]]))
    assert inner[0] < 0.05                                     # flat inside: no edge
    half = ev.support(np.array([[100.0, 30.0]]), np.array([[220.0, 30.0]]))  # half outside
    assert half[0] == pytest.approx((160 - 100 - 2) / (199.5 - 100 - 2), abs=0.05)
    tilted = ev.support(np.array([[40.0, 30.0]]), np.array([[160.0, 30.0 + 120 * 0.36]]))
    assert tilted[0] < 0.1                                     # 20 degrees off the edge
    out = ev.support(np.array([[300.0, 30.0]]), np.array([[400.0, 30.0]]))
    assert np.isnan(out[0])                                    # no evidence either way


def test_vanishing_point_of_converging_verticals():
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(60):  # street-grid edges in two perpendicular families (25 and 115 deg)
        a = math.radians(25 + 90 * rng.integers(0, 2))
        c = rng.uniform(0, 1024, 2)
        d = rng.uniform(20, 150) / 2 * np.array([math.cos(a), math.sin(a)])
        rows.append((*(c - d), *(c + d)))
    vp = np.array([-2500.0, 300.0])
    for _ in range(25):  # vertical edges: on rays to the vanishing point
        c = rng.uniform(0, 1024, 2)
        r = (vp - c) / np.linalg.norm(vp - c)
        rows.append((*c, *(c + rng.uniform(20, 90) * r)))
    lines = segs(*rows)
    got, support = vertical_vanishing_point(lines, (1024, 1024))
    assert got is not None and support > 0.9
    assert np.linalg.norm(got - vp) < 0.01 * np.linalg.norm(vp - 512)
    grid_only = SimpleNamespace(p1=lines.p1[:60], p2=lines.p2[:60])
    assert vertical_vanishing_point(grid_only, (1024, 1024))[0] is None


def test_the_vanishing_point_as_parameters():
    # params.vanishing_point_x/_y (a client's known nadir) act as the vanishing_point argument;
    # the argument wins when both are given; one without the other is refused.
    from pipeline.errors import ParameterError
    from pipeline.params import parse_params

    roof, facades = building()
    img = render((520, 600), [(facades[0], 125), (facades[1], 95), (roof, 205)])
    g = gradients(img)
    lines = polygon_lines(roof, shrink=2.0)
    (prm,) = parse_params([ShapeParams], {"vanishing_point_x": VP[0],
                                           "vanishing_point_y": VP[1], "ranker": False})
    assert prm.vanishing_point == (VP[0], VP[1])
    a = organise(lines, prm, edges=g)
    b = organise(lines, edges=g, vanishing_point=VP)
    np.testing.assert_allclose(a.vanishing_point, VP)
    np.testing.assert_array_equal(a.parallelograms.vertices, b.parallelograms.vertices)
    assert len(a.parallelograms) == 3  # the roof and both facades
    assert len(organise(lines, edges=g).parallelograms) == 1  # too few lines to estimate one
    far = (VP[0] + 5000.0, VP[1])
    np.testing.assert_allclose(organise(lines, prm, edges=g, vanishing_point=far).vanishing_point,
                               far)
    with pytest.raises(ParameterError, match="vanishing_point_y"):
        parse_params([ShapeParams], {"vanishing_point_x": 1.0})
    assert ShapeParams().vanishing_point is None


def test_facades_hang_from_the_roof_with_image_evidence():
    roof, facades = building()
    assert len(facades) == 2
    img = render((520, 600), [(facades[0], 125), (facades[1], 95), (roof, 205)])
    g = gradients(img)
    lines = polygon_lines(roof, shrink=2.0)  # only the roof outline was extracted as lines
    paper = organise(lines, image_shape=img.shape).parallelograms
    assert len(paper) == 1 and best_iou(paper, roof) > 0.98
    sh = organise(lines, edges=g, vanishing_point=VP)
    P = sh.parallelograms
    np.testing.assert_allclose(sh.vanishing_point, VP)
    assert best_iou(P, roof) > 0.98
    for f in facades:
        k = int(np.argmax([iou(v, f) for v in P.vertices]))
        assert iou(P.vertices[k], f) > 0.9
        assert P.source[k] == SOURCE_FACADE and P.complemented[k] and not P.absorbed[k]
        # a facade reports its top line (a roof side), as side 0
        assert len(P.lines[k]) == 1 and P.sides[k, 0] == P.lines[k][0]
        assert (P.sides[k, 1:] < 0).all()
        check_side_convention(P, lines, k)
    roof_k = int(np.argmax([iou(v, roof) for v in P.vertices]))
    assert P.source[roof_k] == SOURCE_CLOSED and sorted(P.lines[roof_k]) == [0, 1, 2, 3]


def parked_cars(lot_c, deg, rows=2, per_row=7, pitch=15.0, spacing=26.0):
    """Dark and bright car-sized rectangles in rows inside a lot (clutter, no lines)."""
    a = math.radians(deg)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    cars = []
    for r in range(rows):
        for k in range(per_row):
            c = lot_c + (k - (per_row - 1) / 2) * pitch * u + (r - (rows - 1) / 2) * spacing * v
            cars.append((rotated_rect(c, 9, 18, deg), 30 if (r + k) % 2 else 190))
    return cars


def test_horizontal_parallelogram_without_facade_is_ground():
    roof, facades = building()
    lot_c = np.array([320.0, 90.0])
    lot = rotated_rect(lot_c, 120, 60, 30)  # a parking lot on the ground, no walls
    img = render((520, 600), [(lot, 100), *parked_cars(lot_c, 30), (facades[0], 125),
                              (facades[1], 95), (roof, 205)])
    g = gradients(img)
    lines = join(polygon_lines(roof, shrink=2.0), polygon_lines(lot, shrink=2.0))
    assert best_iou(organise(lines).parallelograms, lot) > 0.98  # the paper keeps it
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) > 0.98 and best_iou(P, lot) < 0.5
    P = organise(lines, replace(P0, unattached_belief=1.0), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, lot) > 0.98


def test_smooth_horizontal_parallelogram_without_facade_may_be_a_roof():
    # The same quad, but smooth inside (a roof whose walls were not found, or a bare lot): it
    # is kept, believed at most smooth_roof_belief; with clutter inside it is not (above).
    roof, facades = building()
    lot_c = np.array([320.0, 90.0])
    lot = rotated_rect(lot_c, 120, 60, 30)
    img = render((520, 600), [(lot, 150), (facades[0], 125), (facades[1], 95), (roof, 205)])
    g = gradients(img)
    lines = join(polygon_lines(roof, shrink=2.0), polygon_lines(lot, shrink=2.0))
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    k = int(np.argmax([iou(v, lot) for v in P.vertices]))
    assert iou(P.vertices[k], lot) > 0.98 and P.belief[k] == pytest.approx(P0.smooth_roof_belief)
    assert best_iou(P, roof) > 0.98
    k = int(np.argmax([iou(v, roof) for v in P.vertices]))
    assert P.belief[k] > P0.smooth_roof_belief  # the attached roof is believed more
    off = replace(P0, smooth_roof_belief=0.0)
    assert best_iou(organise(lines, off, edges=g, vanishing_point=VP).parallelograms, lot) < 0.5


def test_clutter_kernel_matches_reference_and_measures_edges_inside():
    from pipeline.shapes import _clutter_nb, _clutter_py
    lot_c = np.array([100.0, 80.0])
    lot = rotated_rect(lot_c, 120, 60, 30)
    busy = gradients(render((170, 220), [(lot, 100), *parked_cars(lot_c, 30)]))
    flat = gradients(render((170, 220), [(lot, 100)]))
    rng = np.random.default_rng(21)
    V = np.concatenate([lot[None], rng.uniform(-30, 250, (60, 4, 2))])
    n = rng.integers(1, 17, len(V)).astype(np.int64)
    n[0] = 16
    for g in (busy, flat):
        got = _clutter_nb(g.gx, g.gy, V, n, 0.05, 4.0)
        ref = _clutter_py(g.gx, g.gy, V, n, 0.05, 4.0)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        np.testing.assert_allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], atol=1e-12)
    assert _clutter_nb(busy.gx, busy.gy, V[:1], n[:1], 0.05, 4.0)[0] > 0.3  # the cars
    assert _clutter_nb(flat.gx, flat.gy, V[:1], n[:1], 0.05, 4.0)[0] < 0.02  # noise only


def test_complemented_side_needs_edge_evidence():
    left, base, right = (20, 110, 20, 30), (20, 30, 140, 30), (140, 30, 140, 110)
    lines = segs(left, base, right)
    closed = render((160, 200), [(RECT, 180)])
    open_u = closed.copy()
    open_u[100:, :] = 60.0 + np.random.default_rng(1).normal(0, 1.5, open_u[100:].shape)
    for img, kept in ((closed, True), (open_u, False)):
        P = organise(lines, edges=gradients(img)).parallelograms
        assert (len(P) == 1 and same_quad(P.vertices[0], RECT)) == kept
    # closed parallelograms need no evidence for their real sides by default ...
    four = polygon_lines(RECT)
    flat = np.full((160, 200), 60.0, np.float32)
    assert len(organise(four, edges=gradients(flat)).parallelograms) == 1
    # ... and all four with evidence_sides = "all"
    assert len(organise(four, replace(P0, evidence_sides="all"),
                        edges=gradients(flat)).parallelograms) == 0


def test_evidence_inputs_are_checked():
    lines = polygon_lines(RECT)
    g = gradients(np.zeros((160, 200), np.float32))
    with pytest.raises(InputError):
        organise(lines, edges=SimpleNamespace(gx=g.gx))
    with pytest.raises(InputError):
        organise(lines, edges=SimpleNamespace(gx=g.gx, gy=g.gy[:10]))
    with pytest.raises(InputError):
        organise(lines, image_shape=(100, 100), edges=g)
    with pytest.raises(InputError):
        organise(lines, edges=g, vanishing_point=(1.0, np.nan))
    with pytest.raises(InputError):
        organise(lines, edges=g, vanishing_point="left")
    sh = organise(lines, edges=g)  # image_shape defaults to the gradients' shape
    assert len(sh.parallelograms) == 1


def test_evidence_stage_outputs_are_well_formed_and_bounded():
    rng = np.random.default_rng(6)
    roof, facades = building()
    img = render((520, 600), [(facades[0], 125), (facades[1], 95), (roof, 205)])
    img += rng.normal(0, 6, img.shape).astype(np.float32)
    lines = join(polygon_lines(roof, shrink=2.0), random_segments(rng, 3000, 600, lmax=60))
    t0 = time.perf_counter()
    sh = organise(lines, edges=gradients(img), vanishing_point=VP)
    assert time.perf_counter() - t0 < 5.0
    P = sh.parallelograms
    n = len(lines.p1)
    assert np.all((P.belief > P0.evidence_belief_min) & (P.belief <= 1))
    assert np.all(np.diff(P.belief) <= 1e-7)
    assert set(np.unique(P.source)) <= {SOURCE_CLOSED, SOURCE_COMPLEMENTED, SOURCE_FACADE}
    for k in range(len(P)):
        assert shoelace(P.vertices[k]) > 0
        assert [i for i in P.sides[k] if i >= 0] == list(P.lines[k])
        assert all(0 <= i < n for i in P.lines[k])
        check_side_convention(P, lines, k)


def test_facade_under_a_fragmented_roof_edge():
    roof, facades = building()
    img = render((520, 600), [(facades[0], 125), (facades[1], 95), (roof, 205)])
    g = gradients(img)
    sides = polygon_lines(roof, shrink=2.0)
    # the roof side above facade 0 is cut into two pieces with a 12 px gap
    k = int(np.argmin([np.linalg.norm(0.5 * (sides.p1[i] + sides.p2[i]) - facades[0].mean(0))
                       for i in range(4)]))
    a, b = sides.p1[k], sides.p2[k]
    u = (b - a) / np.linalg.norm(b - a)
    m = 0.5 * (a + b)
    keep = [i for i in range(4) if i != k]
    lines = join(SimpleNamespace(p1=sides.p1[keep], p2=sides.p2[keep]),
                 segs((*a, *(m - 6 * u)), (*(m + 6 * u), *b)))
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, facades[0]) > 0.9
    P = organise(lines, replace(P0, facade_top_gap_px=0.0, facade_extend_px=0), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, facades[0]) < 0.75  # each piece alone gives a narrower facade
    # ... unless the facade hung from a piece is extended along the top's edge evidence
    P = organise(lines, replace(P0, facade_top_gap_px=0.0), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, facades[0]) > 0.9


# ---------------------------------------------------------------------------------------------
# Beyond the paper, with the image: shared lean, extended tops, swept and border sides
# ---------------------------------------------------------------------------------------------


def _occluded_building(f1_value=95.0, nb_value=95.0):
    """The box building with facade 1's far vertical edge against a same-coloured neighbour
    and a tree over the vertical edge the two facades share: facade 1 cannot measure its lean
    by itself (its only vertical edges are broken or invisible)."""
    roof, facades = building(lean=45.0)
    f0, f1 = facades
    nb = np.array([[226.8, 198.7], [272.4, 197.9], [262.0, 170.0], [215.0, 172.0]])
    tree = np.array([[203.0, 258.0], [216.0, 258.0], [216.0, 276.0], [203.0, 276.0]])
    img = render((520, 600), [(nb, nb_value), (f0, 125), (f1, f1_value), (roof, 205),
                              (tree, 160)])
    return roof, f0, f1, gradients(img)


def test_wall_hung_with_the_lean_of_its_neighbour():
    roof, f0, f1, g = _occluded_building()
    lines = polygon_lines(roof, shrink=2.0)
    P = organise(lines, replace(P0, shared_lean=False, roof_walls=False), edges=g,
                 vanishing_point=VP)
    P = P.parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5
    # the roof walls alone (the roof's visible side, facade 0's lean) find it too
    P = organise(lines, replace(P0, shared_lean=False), edges=g, vanishing_point=VP)
    assert best_iou(P.parallelograms, f1) > 0.9
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, roof) > 0.98
    k = int(np.argmax([iou(v, f1) for v in P.vertices]))
    assert iou(P.vertices[k], f1) > 0.9 and P.source[k] == SOURCE_FACADE
    check_side_convention(P, lines, k)


def test_shared_lean_hypothesis_needs_edges_of_its_own():
    # facade 1 has the ground's colour: no bottom, no far vertical edge -> no wall there
    roof, f0, f1, g = _occluded_building(f1_value=60.0, nb_value=60.0)
    P = organise(polygon_lines(roof, shrink=2.0), edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5



def _vertical_edges(roof, f, lean):
    """(top, bottom) of each vertical edge of the hanging facade f (top on a roof corner)."""
    out = []
    for a in roof:
        if np.linalg.norm(f - a, axis=1).min() < 1e-6:
            out.append((a, VP + (1 - lean / np.linalg.norm(VP - a)) * (a - VP)))
    return out


def test_wall_hung_from_its_top_and_one_vertical_line():
    # Discs over the upper end of every vertical edge: no ray run starts at any top end (and
    # no hanging vertical proves the roof), so neither the facade stage nor the shared lean
    # finds a wall. One extracted vertical line on facade 0's outer edge, starting 12 px below
    # the corner, gives the lean: facade 0 is hung from it, facade 1 then shares its lean.
    lean = 90.0
    roof, (f0, f1) = building(lean=lean)
    faces = [(f0, 125), (f1, 95), (roof, 205)]
    v0, v1 = _vertical_edges(roof, f0, lean), _vertical_edges(roof, f1, lean)
    for a, b in v0 + v1:
        u = (b - a) / np.linalg.norm(b - a)
        t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        faces.append((a + 8 * u + 7 * np.column_stack([np.cos(t), np.sin(t)]), 160))
    g = gradients(render((520, 600), faces))
    shared = {tuple(np.round(a, 6)) for a, _ in v1}
    (a, b), = [(a, b) for a, b in v0 if tuple(np.round(a, 6)) not in shared]
    u = (b - a) / np.linalg.norm(b - a)
    lines = join(polygon_lines(roof, shrink=2.0), segs((*(a + 12 * u), *(b - 2 * u))))
    P = organise(lines, replace(P0, vline_facades=False), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, f0) < 0.5 and best_iou(P, f1) < 0.5
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) > 0.98 and best_iou(P, f0) > 0.9 and best_iou(P, f1) > 0.9
    k = int(np.argmax([iou(v, f0) for v in P.vertices]))
    assert P.source[k] == SOURCE_FACADE and len(P.lines[k]) == 1
    check_side_convention(P, lines, k)
    # a vertical line shorter than vline_min_px is not used
    P = organise(lines, replace(P0, vline_min_px=100.0), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, f0) < 0.5
    # the wall must show in the image: a facade of the ground's colour has no edges
    faces[0] = (f0, 60)
    g = gradients(render((520, 600), faces))
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, f0) < 0.5

def _roof_without_a_line(f0_value=125.0):
    """The box building with no line on the roof side above facade 1 (the roof is only a
    complemented parallelogram there, and no line facade can hang from it)."""
    roof, (f0, f1) = building(lean=50.0)
    g = gradients(render((520, 600), [(f0, f0_value), (f1, 95), (roof, 205)]))
    sides = polygon_lines(roof, shrink=2.0)
    k = int(np.argmin([np.linalg.norm(0.5 * (sides.p1[i] + sides.p2[i]) - f1.mean(0))
                       for i in range(4)]))
    keep = [i for i in range(4) if i != k]
    return roof, f0, f1, g, SimpleNamespace(p1=sides.p1[keep], p2=sides.p2[keep])


def test_wall_hung_from_a_roof_side_with_no_line():
    roof, f0, f1, g, lines = _roof_without_a_line()
    off = replace(P0, roof_walls=False)
    P = organise(lines, off, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) > 0.95 and best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5
    # the roof's synthetic side is a top: hung with facade 0's lean (the roof's one ratio)
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) > 0.95 and best_iou(P, f0) > 0.9
    k = int(np.argmax([iou(v, f1) for v in P.vertices]))
    # (the roof's synthetic side, hence the wall's top, lies ~1-2 px off the true edge)
    assert iou(P.vertices[k], f1) > 0.85 and P.source[k] == SOURCE_FACADE
    assert P.lines[k] == () and shoelace(P.vertices[k]) > 0
    # its top (vertex 0 -> 1) is the roof side, its bottom the side's homothety
    top = 0.5 * (P.vertices[k][0] + P.vertices[k][1])
    assert np.linalg.norm(VP - top) > np.linalg.norm(VP - 0.5 * (P.vertices[k][2]
                                                                 + P.vertices[k][3]))
    # the same with the facade-to-side test by geometry, 1 px candidate steps, accepted roofs
    for prm in (replace(P0, roof_wall_donors="geometry"), replace(P0, roof_wall_step="px"),
                replace(P0, roof_wall_roofs="accepted")):
        P = organise(lines, prm, edges=g, vanishing_point=VP).parallelograms
        assert best_iou(P, f1) > 0.85 and best_iou(P, f0) > 0.9
    # facade 0 of the ground's colour: no accepted facade gives the lean; the vertical edges
    # hanging from the side's ends do (the ray runs)
    roof, f0, f1, g, lines = _roof_without_a_line(f0_value=60.0)
    P = organise(lines, off, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, f1) < 0.5
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) > 0.95 and best_iou(P, f1) > 0.85 and best_iou(P, f0) < 0.5


def test_roof_wall_needs_edges_of_its_own():
    # facade 1 of the ground's colour under the line-less side: no bottom edge -> no wall
    roof, (f0, f1) = building(lean=50.0)
    g = gradients(render((520, 600), [(f0, 125), (f1, 60), (roof, 205)]))
    _, _, _, _, lines = _roof_without_a_line()
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5


def lean_band(a, b, l0, l1, widen=0.0) -> np.ndarray:
    """The strip under the top a -> b (widened by ``widen`` px at both ends) between the leans
    l0 and l1 (px at a; homotheties about the vanishing point)."""
    u = (b - a) / np.linalg.norm(b - a)

    def at(p, lean):
        return VP + (1 - lean / np.linalg.norm(VP - a)) * (p - VP)
    p, q = a - widen * u, b + widen * u
    return np.array([at(p, l0), at(q, l0), at(q, l1), at(p, l1)])


def _edges_running_on(window_row: bool = False):
    """A box building whose facade 1 has a darker strip continuing its vertical edges to twice
    its lean (leans 45-90), into a wider block of the strip's colour (90-140); with
    ``window_row`` also a darker row of windows across facade 1 (leans 12-22). Returns
    (roof, f0, f1, gradients, the roof's lines)."""
    roof, (f0, f1) = building(lean=45.0)
    a, b = [v for v in f1 if np.linalg.norm(roof - v, axis=1).min() < 1e-6]
    faces = [(lean_band(a, b, 90, 140, 30.0), 80), (lean_band(a, b, 45, 90), 80), (f0, 125),
             (f1, 95)]
    if window_row:
        faces.append((lean_band(a, b, 12, 22, -10.0), 70))
    g = gradients(render((520, 600), faces + [(roof, 205)]))
    return roof, f0, f1, g, polygon_lines(roof, shrink=2.0)


def test_facade_lean_searched_below_vertical_edges_that_run_on():
    # Under facade 1 a darker strip continues its vertical edges to twice its lean, into a
    # wider block of the strip's colour: the edges' runs end at no bottom edge, so the line
    # facade (leans at the runs' end) fails; the lean searched below them finds the bottom.
    roof, f0, f1, g, lines = _edges_running_on()
    # (the shared lean and the roof walls would take facade 0's lean: off here)
    # (the lean search is off by default: on tuning with all stages it cost 0.010 precision
    # for 0.003 recall; here it is tested on)
    # (the farthest-bottom facades find this wall too: off here, see the test below)
    base = replace(P0, shared_lean=False, roof_walls=False, facade_lean_search=True,
                   farthest_facades=False)
    P = organise(lines, replace(base, facade_lean_search=False), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5
    P = organise(lines, base, edges=g, vanishing_point=VP).parallelograms
    k = int(np.argmax([iou(v, f1) for v in P.vertices]))
    assert iou(P.vertices[k], f1) > 0.85 and P.source[k] == SOURCE_FACADE
    check_side_convention(P, lines, k)
    assert best_iou(P, f0) > 0.9


def test_wall_bottom_farthest_below_floor_lines_where_the_edges_run_on():
    # As above (the vertical edges of facade 1 run on to twice its lean into a darker strip),
    # and a darker row of windows across facade 1 (leans 12-22) gives bottoms inside the wall
    # better supported than its own bottom. The roof is accepted (facade 0 hangs from it) and
    # the side above facade 1 carries no facade: the farthest well-supported bottom within
    # the runs is the wall's.
    roof, f0, f1, g, lines = _edges_running_on(window_row=True)
    base = replace(P0, shared_lean=False, roof_walls=False)
    P = organise(lines, replace(base, farthest_facades=False), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5
    for step in (4, 2, 1):
        P = organise(lines, replace(base, farthest_step_px=step), edges=g,
                     vanishing_point=VP).parallelograms
        k = int(np.argmax([iou(v, f1) for v in P.vertices]))
        assert iou(P.vertices[k], f1) > 0.85 and P.source[k] == SOURCE_FACADE
        check_side_convention(P, lines, k)
        # its bottom is the wall's (45 px down), not the window row's (12 or 22 px)
        lean = np.linalg.norm(P.vertices[k][3] - P.vertices[k][0])
        assert abs(lean - 45.0) < 3.0
        assert best_iou(P, f0) > 0.9 and best_iou(P, roof) > 0.9
    # (where the wall's own bottom shows no edge, the window row's bottom is the farthest
    # supported one: a false, too short facade -- the rule's known weakness)


def test_top_chained_from_fragments_shorter_than_a_top():
    # The roof edge above facade 1 is extracted as fragments of 20-24 px (shadows, trees), each
    # shorter than facade_min_top_px, 8 px apart: chained, they span the whole edge.
    roof, (f0, f1) = building(lean=45.0)
    g = gradients(render((520, 600), [(f0, 125), (f1, 95), (roof, 205)]))
    sides = polygon_lines(roof, shrink=2.0)
    k = int(np.argmin([np.linalg.norm(0.5 * (sides.p1[i] + sides.p2[i]) - f1.mean(0))
                       for i in range(4)]))
    a, b = sides.p1[k], sides.p2[k]
    ls = np.linalg.norm(b - a)
    gap = 8.0
    n = int(math.ceil((ls + gap) / (24.0 + gap)))
    piece = (ls - (n - 1) * gap) / n
    assert 18.0 <= piece < P0.facade_min_top_px
    u = (b - a) / ls
    t0 = np.arange(n) * (piece + gap)
    p1 = np.concatenate([np.delete(sides.p1, k, 0), a + t0[:, None] * u])
    p2 = np.concatenate([np.delete(sides.p2, k, 0), a + (t0 + piece)[:, None] * u])
    lines = SimpleNamespace(p1=p1, p2=p2)
    # (the other stages would hang facade 1 from facade 0's lean or the roof: off here)
    base = replace(P0, shared_lean=False, roof_walls=False, farthest_facades=False)
    P = organise(lines, replace(base, facade_chain_min_px=P0.facade_min_top_px), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, f0) > 0.9 and best_iou(P, f1) < 0.5
    P = organise(lines, base, edges=g, vanishing_point=VP).parallelograms
    j = int(np.argmax([iou(v, f1) for v in P.vertices]))
    assert iou(P.vertices[j], f1) > 0.85 and P.source[j] == SOURCE_FACADE
    assert best_iou(P, f0) > 0.9
    # its top spans the chain (the first fragment's start to the last one's end)
    top = P.vertices[j][:2]
    assert abs(np.linalg.norm(top[1] - top[0]) - ls) < 4.0


def test_farthest_bottoms_kernel_matches_reference():
    rng = np.random.default_rng(11)
    roof, (f0, f1) = building(lean=50.0)
    g = gradients(render((520, 600), [(f0, 125), (f1, 95), (roof, 205)]))
    n = 300
    A = rng.uniform(50, 550, (n, 2))
    A[: n // 3] = roof[rng.integers(0, 4, n // 3)] + rng.normal(0, 1, (n // 3, 2))
    B = A + rng.normal(0, 50, (n, 2))
    B[:10] = A[:10]  # zero length: no support
    owner = np.sort(rng.integers(0, 60, n)).astype(np.int64)
    for need in (0.05, 0.3, 0.6, 1.0):
        args = (g.gx, g.gy, A, B, owner, 2.0, 2, 2.0, math.cos(math.radians(10)), need)
        got, want = _farthest_bottoms_nb(*args), _farthest_bottoms_py(*args)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_allclose(got[1], want[1], atol=1e-12)
        # one per owner at most, the first in the given order reaching `need`
        assert len(np.unique(owner[got[0]])) == len(got[0])
        assert (got[1] >= need).all()


def test_outer_contour_keeps_a_better_believed_facade_of_the_same_top():
    # Two facades hung from line 7 (the same top, two leans): the smaller, better believed one
    # inside the larger is another lean of the wall, not its outer contour.
    big = np.array([[0.0, 0], [100, 0], [100, 60], [0, 60]])
    small = np.array([[0.0, 0], [100, 0], [100, 30], [0, 30]])
    V = np.stack([small, big])
    area = np.abs(np.array([shoelace(small), shoelace(big)]))
    lines = np.array([[7, -1, -1, -1], [7, -1, -1, -1]])
    comp = np.ones(2, bool)
    for bel, margin, facade, want in (
            ([0.88, 0.56], 0.0, [True, True], [False, False]),   # kept: the higher belief
            ([0.88, 0.56], 0.4, [True, True], [True, False]),    # not by the margin: deleted
            ([0.88, 0.56], -1.0, [True, True], [True, False]),   # the paper's rule (off)
            ([0.50, 0.56], 0.0, [True, True], [True, False]),    # less believed: deleted
            ([0.88, 0.56], 0.0, [False, False], [True, False])):  # not facades: the rule
        # (outer_belief_margin off: the facades' own margin alone)
        prm = replace(P0, facade_outer_margin=margin, outer_belief_margin=-1.0)
        got = _outer_contour(V, area, np.array(bel), lines, comp, prm, np.array(facade))
        np.testing.assert_array_equal(got, want)
    # without facade flags: the paper's rule (and without the ranking's beliefs, whatever
    # outer_belief_margin says)
    got = _outer_contour(V, area, np.array([0.88, 0.56]), lines, comp,
                         replace(P0, outer_belief_margin=-1.0))
    np.testing.assert_array_equal(got, [True, False])
    got = _outer_contour(V, area, np.array([0.88, 0.56]), lines, comp, P0, ranked=False)
    np.testing.assert_array_equal(got, [True, False])


def test_roof_leans_kernel_matches_reference():
    rng = np.random.default_rng(8)
    roof, (f0, f1) = building(lean=50.0)
    g = gradients(render((520, 600), [(f0, 125), (f1, 95), (roof, 205)]))
    # roofs of 1-2 sides: the true visible sides and random ones, with random candidate leans
    SA, SB, first, nside, cfirst, ncand, tc = [], [], [], [], [], [], []
    for r in range(40):
        n = int(rng.integers(1, 3))
        first.append(len(SA))
        nside.append(n)
        for _ in range(n):
            if rng.random() < 0.5:
                a = roof[int(rng.integers(0, 4))]
                b = roof[(int(np.flatnonzero((roof == a).all(1))[0]) + 1) % 4]
            else:
                a = rng.uniform(100, 500, 2)
                b = a + rng.normal(0, 60, 2)
            SA.append(a)
            SB.append(b)
        m = int(rng.integers(0, 12))
        cfirst.append(len(tc))
        ncand.append(m)
        d = np.linalg.norm(VP - np.array(SA[-1]))
        # decreasing leans, with exact repeats (ties keep the first, the longest lean)
        j = np.sort(rng.integers(5, 90, m))[::-1]
        tc.extend(j / d)
    SA, SB = np.array(SA), np.array(SB)
    w = np.hypot(*(SB - SA).T)
    for floor in (-1.0, 0.3, 0.6):
        args = (g.gx, g.gy, SA, SB, w, np.array(first), np.array(nside), np.array(cfirst),
                np.array(ncand), np.array(tc, float), VP, 2.0, 2, 2.0,
                math.cos(math.radians(10)), floor)
        got = _roof_leans_nb(*args)
        ref = _roof_leans_py(*args)
        assert np.array_equal(got[0], ref[0])
        found = ref[0] >= 0
        assert found.sum() > (20 if floor < 0 else 3)
        assert np.allclose(got[1][found], ref[1][found], atol=1e-12)
        assert np.all(ref[1][found] > floor)


def test_sweep_side_kernel_matches_reference():
    rng = np.random.default_rng(21)
    img = render((160, 200), [(RECT, 180), (rotated_rect(np.array([120.0, 60.0]), 50, 30, 10),
                                            120)])
    g = gradients(img)
    n = 120
    P = rng.uniform(0, 200, (n, 2))
    Q = P + rng.normal(0, 40, (n, 2))
    a = rng.uniform(0, 2 * math.pi, n)
    d = np.column_stack([np.cos(a), np.sin(a)])
    # half of them horizontal sides swept up or down across the rectangle's edges
    h = n // 2
    P[:h] = np.column_stack([rng.uniform(10, 60, h), rng.uniform(0, 160, h)])
    Q[:h] = P[:h] + np.column_stack([rng.uniform(20, 90, h), rng.normal(0, 1, h)])
    d[:h] = np.column_stack([np.zeros(h), rng.choice([-1.0, 1.0], h)])
    steps = rng.integers(0, 60, n).astype(np.int64)
    for floor, step in ((0.5, 1), (0.75, 1), (0.6, 2)):
        args = (2.0, 1, 2.0, math.cos(math.radians(10)), 8, floor, step)
        got = _sweep_side_nb(g.gx, g.gy, P, Q, d, d, steps, *args)
        ref = _sweep_side_py(g.gx, g.gy, P, Q, d, d, steps, *args)
        np.testing.assert_array_equal(got, ref)
        assert (got > 0).sum() >= 5 and (got < 0).sum() >= 5


def test_complement_swept_out_to_the_real_side():
    # a U whose arms stop 35 px short of the rectangle's real bottom side
    rect = np.array([[40, 30], [160, 30], [160, 130], [40, 130]], float)
    lines = segs((40, 95, 40, 30), (40, 30, 160, 30), (160, 30, 160, 95))
    img = render((170, 200), [(rect, 180)])
    P = organise(lines, replace(P0, complement_reach_px=0), edges=gradients(img)).parallelograms
    assert best_iou(P, rect) < 0.5  # the side at the arms' reach has no edge
    P = organise(lines, edges=gradients(img)).parallelograms
    assert len(P) == 1 and best_iou(P, rect) > 0.97 and P.complemented[0]
    # no real side within reach (the region runs on out of the tile): nothing
    longer = rect + [[0, 0], [0, 0], [0, 100], [0, 100]]
    P = organise(lines, edges=gradients(render((170, 200), [(longer, 180)]))).parallelograms
    assert len(P) == 0


def test_face_cut_by_the_tile_border_needs_no_edge_there():
    # a roof running out of the tile at the bottom: its synthetic side lies on the border
    rect = np.array([[40, 30], [160, 30], [160, 169], [40, 169]], float)
    lines = segs((40, 169, 40, 30), (40, 30, 160, 30), (160, 30, 160, 169))
    img = render((170, 200), [(rect + [[0, 0], [0, 0], [0, 40], [0, 40]], 180)])
    g = gradients(img)
    P = organise(lines, edges=g).parallelograms
    assert len(P) == 1 and best_iou(P, rect) > 0.97
    P = organise(lines, replace(P0, evidence_border_px=-1.0), edges=g).parallelograms
    assert len(P) == 0


def test_best_bottoms_kernel_matches_reference():
    rng = np.random.default_rng(22)
    img = render((160, 200), [(RECT, 180), (rotated_rect(np.array([120.0, 60.0]), 50, 30, 10),
                                            120)])
    g = gradients(img)
    n = 400
    owner = np.sort(rng.integers(0, 60, n)).astype(np.int64)
    A = np.column_stack([rng.uniform(0, 80, n), rng.choice([30.0, 110.0, 70.0], n)])
    A[:, 1] += rng.integers(-3, 4, n)
    B = A + np.column_stack([rng.uniform(20, 120, n), rng.normal(0, 1, n)])
    s_v = np.round(rng.uniform(0.3, 1.0, n), 1)     # rounded: ties happen
    lean = rng.integers(12, 20, n).astype(np.float64)
    for floor in (0.5, 0.7):
        args = (2.0, 1, 2.0, math.cos(math.radians(10)), floor)
        got = _best_bottoms_nb(g.gx, g.gy, A, B, owner, s_v, lean, *args)
        ref = _best_bottoms_py(g.gx, g.gy, A, B, owner, s_v, lean, *args)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], rtol=0, atol=1e-12)
        assert 5 <= len(got[0]) < len(np.unique(owner))


def test_segment_grid_candidates_match_reference():
    from pipeline.shapes import _prepare, _SegmentGrid

    rng = np.random.default_rng(23)
    c = rng.uniform(0, 800, (3000, 2))
    grid = _SegmentGrid(_prepare(SimpleNamespace(p1=c, p2=c + rng.normal(0, 30, (3000, 2)))),
                        16.0)
    q1 = rng.uniform(0, 800, (500, 2))
    q2 = q1 + rng.normal(0, 60, (500, 2))
    for max_pairs in (None, 5000):
        got = grid.candidates(q1, q2, max_pairs)
        ref = grid._candidates_py(q1, q2, max_pairs)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
        assert len(got[0]) > 100


def test_vanishing_point_scores_kernel_matches_reference():
    from pipeline.shapes import _vp_scores_nb, _vp_scores_py

    rng = np.random.default_rng(24)
    mid = rng.uniform(0, 1000, (300, 2))
    a = rng.uniform(0, math.pi, 300)
    u = np.column_stack([np.cos(a), np.sin(a)])
    v = np.r_[rng.uniform(-3000, 3000, (100, 2)), mid[:5]]  # some on a line's midpoint
    ln = rng.uniform(10, 100, 300)
    cos_tol = math.cos(math.radians(2.0))
    np.testing.assert_allclose(_vp_scores_nb(v, mid, u, ln, cos_tol),
                               _vp_scores_py(v, mid, u, ln, cos_tol), rtol=1e-12)


def test_end_point_grid_pairs_match_the_kd_tree():
    from pipeline.shapes import _grid_pair_keys_nb, _grid_pair_keys_py, _prepare, _unique_int

    rng = np.random.default_rng(25)
    c = np.r_[rng.uniform(-50, 900, (1500, 2)), rng.normal(300, 8, (300, 2))]  # and a cluster
    L = _prepare(SimpleNamespace(p1=c, p2=c + rng.normal(0, 25, c.shape)))
    n = len(L)
    pts = np.concatenate([L.p1, L.p2])
    pts[:40] = np.round(pts[:40])  # exact distances at the radius occur
    line = np.arange(len(pts)) % n
    for radius, sin_min, reach in ((20.0, -2.0, np.inf), (7.0, -2.0, np.inf),
                                   (32.0, math.sin(math.radians(20)), 16.0)):
        args = (pts, line, radius, n, L.u, L.p1, L.length, sin_min, reach)
        keys, sparse = _grid_pair_keys_nb(*args)
        assert sparse
        got = _unique_int(keys)
        ref = _grid_pair_keys_py(*args)
        if reach == np.inf:
            np.testing.assert_array_equal(got, ref)
        else:  # the gate keeps a superset (its margin), within the ungated pairs
            ung = _grid_pair_keys_py(pts, line, radius, n, L.u, L.p1, L.length, -2.0, np.inf)
            assert np.isin(ref, got).all() and np.isin(got, ung).all()
            assert len(got) <= len(ref) + 5 and len(got) < len(ung)
        assert len(ref) > 100
    # Too dense for the bound: no keys, the caller takes the k-nearest query instead.
    assert not _grid_pair_keys_nb(pts, line, 20.0, n, L.u, L.p1, L.length, -2.0, np.inf, 100.0)[1]


def test_absorb_kernel_matches_reference():
    from pipeline.shapes import (_absorb_pick_nb, _absorb_pick_py, _prepare, _SegmentGrid,
                                 _USet)

    rng = np.random.default_rng(26)
    c = rng.uniform(0, 400, (1500, 2))
    a = rng.choice([0.0, 0.5 * math.pi], 1500) + rng.normal(0, 0.05, 1500)
    d = np.column_stack([np.cos(a), np.sin(a)]) * rng.uniform(10, 60, 1500)[:, None]
    L = _prepare(SimpleNamespace(p1=c, p2=c + d))
    P = 300
    q1 = rng.uniform(0, 400, (P, 2))
    b = rng.choice([0.0, 0.5 * math.pi], P) + rng.normal(0, 0.05, P)
    q2 = q1 + np.column_stack([np.cos(b), np.sin(b)]) * rng.uniform(20, 80, P)[:, None]
    lines = rng.integers(0, 1500, (P, 3))
    base = rng.integers(0, 1500, P)
    z = np.zeros(P, np.int64)
    U = _USet(base, rng.choice([-1, 1], P).astype(np.int8), z, z.astype(np.int8), z, z,
              z.astype(np.int8), z, z, z, np.round(rng.uniform(0.5, 1.0, P), 1).astype(np.float32))
    qi, e = _SegmentGrid(L, 32.0).candidates(q1, q2)
    prm = replace(P0, absorb_distance_px=8.0, absorb_max_angle_deg=15.0)
    got = _absorb_pick_nb(qi, e, q1, q2, lines, L.p1, L.p2, L.u, L.n, L.mid, base,
                          U.side_base.astype(np.float64), U.belief, prm.absorb_max_angle_deg,
                          prm.absorb_min_overlap, prm.absorb_distance_px,
                          prm.parallel_max_angle_deg, 0.3)
    ref = _absorb_pick_py(L, qi, e, q1, q2, lines, U, replace(prm, complement_belief_min=0.3))
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_allclose(got[2], ref[2], rtol=0, atol=1e-12)
    assert len(got[0]) > 20


def test_corner_kernel_matches_reference():
    from pipeline.shapes import _corners, _corners_py, _endpoint_line_pairs, _prepare

    rng = np.random.default_rng(27)
    c = rng.uniform(0, 600, (2500, 2))
    a = rng.uniform(0, math.pi, 2500)
    d = np.column_stack([np.cos(a), np.sin(a)]) * rng.uniform(5, 80, 2500)[:, None]
    L = _prepare(SimpleNamespace(p1=np.round(c), p2=np.round(c + d)))  # exact ties occur
    i, j = _endpoint_line_pairs(L, 32.0, 16)
    for prm in (P0, replace(P0, corner_min_side_px=5.0, corner_belief_min=0.2)):
        got, ref = _corners(L, i, j, prm), _corners_py(L, i, j, prm)
        assert len(got.belief) > 200
        for f in got.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(got, f), getattr(ref, f), err_msg=f)


def test_lines_near_boxes_keeps_every_line_that_comes_near():
    from pipeline.shapes import _lines_near_boxes, _prepare

    rng = np.random.default_rng(28)
    c = rng.uniform(0, 1000, (4000, 2))
    L = _prepare(SimpleNamespace(p1=c, p2=c + rng.normal(0, 30, c.shape)))
    lo = rng.uniform(0, 1000, (40, 2))
    hi = lo + rng.uniform(0, 60, (40, 2))
    got = _lines_near_boxes(L, lo, hi, 7.0)
    # Reference: sample every line densely, keep it if a sample lies in a grown box.
    t = np.linspace(0, 1, 200)
    pts = L.p1[:, None, :] + t[None, :, None] * L.d[:, None, :]
    near = ((pts[:, :, None, :] >= lo - 7.0) & (pts[:, :, None, :] <= hi + 7.0)).all(-1)
    ref = np.flatnonzero(near.any(axis=(1, 2)))
    assert np.isin(ref, got).all()
    assert len(ref) > 50 and len(got) < 0.6 * len(L)


def test_end_point_grid_pairs_collinear_gate_keeps_the_collinear_pairs():
    from pipeline.shapes import _grid_pair_keys_nb, _grid_pair_keys_py, _prepare, _unique_int

    rng = np.random.default_rng(29)
    c = rng.uniform(0, 500, (1500, 2))
    a = rng.choice([0.0, 0.02, 1.0], 1500)
    d = np.column_stack([np.cos(a), np.sin(a)]) * rng.uniform(10, 40, 1500)[:, None]
    L = _prepare(SimpleNamespace(p1=c, p2=c + d))
    n = len(L)
    pts = np.concatenate([L.p1, L.p2])
    line = np.arange(len(pts)) % n
    cos_min = math.cos(math.radians(2.0))
    keys, sparse = _grid_pair_keys_nb(pts, line, 24.0, n, L.u, L.p1, L.length, -2.0, np.inf,
                                      np.inf, cos_min)
    got = _unique_int(keys)
    ung = _grid_pair_keys_py(pts, line, 24.0, n, L.u, L.p1, L.length, -2.0, np.inf)
    par = np.abs(_dot_u(L.u[ung // n], L.u[ung % n])) >= cos_min
    np.testing.assert_array_equal(got, ung[par])
    assert sparse and 100 < len(got) < len(ung)


def _dot_u(a, b):
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]


def test_block_off_kernel_matches_reference():
    from pipeline.shapes import (_block_off, _block_off_py, _corners, _endpoint_line_pairs,
                                 _prepare)

    rng = np.random.default_rng(30)
    c = rng.uniform(0, 400, (3000, 2))
    a = rng.choice([0.0, 0.5 * math.pi, 0.25 * math.pi], 3000) + rng.normal(0, 0.03, 3000)
    d = np.column_stack([np.cos(a), np.sin(a)]) * rng.uniform(15, 60, 3000)[:, None]
    L = _prepare(SimpleNamespace(p1=c, p2=c + d))
    C = _corners(L, *_endpoint_line_pairs(L, 32.0, 16), P0)
    for tol in (0.0, 2.0, 5.0):
        prm = replace(P0, block_tolerance_px=tol)
        got, ref = _block_off(L, C, prm), _block_off_py(L, C, prm)
        np.testing.assert_array_equal(got, ref)
        assert 20 < ref.sum() < len(ref)


def test_segment_grid_entries_kernel_matches_reference():
    from pipeline.shapes import _prepare, _segment_cells_nb, _SegmentGrid

    rng = np.random.default_rng(31)
    for spread in (800.0, 5e6):  # a dense rectangle of cells (counting sort) and a sparse one
        c = rng.uniform(-spread, spread, (2000, 2))
        L = _prepare(SimpleNamespace(p1=c, p2=c + rng.normal(0, 40, (2000, 2))))
        ids = np.flatnonzero(L.valid)[::2]
        for cell in (12.0, 32.0):
            got = _segment_cells_nb(L.p1, L.p2, ids, cell)
            ref = _SegmentGrid._grid_entries_py(L, cell, ids)
            np.testing.assert_array_equal(got[0], ref[0])
            np.testing.assert_array_equal(got[1], ref[1])
    assert len(_segment_cells_nb(L.p1, L.p2, ids[:0], 32.0)[0]) == 0


def test_bbox_pairs_kernel_matches_reference():
    from pipeline.shapes import _bbox_pairs, _bbox_pairs_py

    rng = np.random.default_rng(32)
    c = np.round(rng.uniform(0, 500, (700, 1, 2)))
    V = c + np.round(rng.uniform(0, 40, (700, 4, 2)))  # integer boxes: touching edges occur
    got, ref = _bbox_pairs(V), _bbox_pairs_py(V)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
    assert len(ref[0]) > 500
    assert len(_bbox_pairs(V[:0])[0]) == 0


def test_group_max_support_kernel_is_exact_near_each_groups_best():
    from pipeline.shapes import _group_max_support_nb

    rng = np.random.default_rng(33)
    img = render((120, 150), [(rotated_rect(np.array([75.0, 60.0]), 90, 60, 0), 190)])
    g = gradients(img, 0.7)
    g.gx += rng.normal(0, 1.5, g.gx.shape).astype(np.float32)
    # groups of 8 parallel sides 1 px apart across the rectangle's top edge, and random ones
    off = np.arange(-4, 4, dtype=np.float64)
    x0 = rng.uniform(20, 40, 30)
    A = np.column_stack([np.repeat(x0, 8), 30.0 + np.tile(off, 30) + np.repeat(rng.normal(0, 2, 30), 8)])
    B = A + np.column_stack([np.repeat(rng.uniform(40, 90, 30), 8), np.zeros(240)])
    A = np.r_[A, rng.uniform(-20, 170, (80, 2))]
    B = np.r_[B, A[240:] + rng.normal(0, 40, (80, 2))]
    ev = _Evidence(g.gx, g.gy, 2.0, 0.95, 1)
    ref = np.nan_to_num(ev.support(A, B), nan=0.0).reshape(-1, 8)
    got = _group_max_support_nb(g.gx, g.gy, A, B, 8, 2.0, 1, 2.0, 0.95, 1e-9).reshape(-1, 8)
    best = ref.max(axis=1, keepdims=True)
    near = ref >= best - 1e-9
    np.testing.assert_allclose(got[near], ref[near], rtol=0, atol=1e-12)
    assert (got[~near] < np.broadcast_to(best, got.shape)[~near] - 1e-9).all()
    assert (got[~near] >= ref[~near] - 1e-12).all() and (~near).sum() > 100
    assert (best[:30] > 0.9).sum() > 20


def test_bench_why_sides_with_lines_and_offsets():
    """The bench's --why diagnosis: lines on a truth quad's sides (within 3 px, 10 degrees,
    covering 30 %), and the signed offset (+ outwards) of a detection's sides."""
    from bench.bench_shapes import _side_labels, _side_offsets, _sides_with_lines

    sq = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 160.0], [100.0, 160.0]])
    # top: a full line 1 px off; right: a 40 % piece; bottom: two 20 % pieces (40 % together);
    # left: a line 6 px away (too far) and one at 30 degrees (too steep).
    p1 = np.array([[95.0, 101.0], [201.0, 110.0], [110.0, 160.5], [150.0, 159.5],
                   [94.0, 100.0], [100.0, 120.0]])
    p2 = np.array([[205.0, 101.0], [201.0, 134.0], [130.0, 160.5], [170.0, 159.5],
                   [94.0, 160.0], [100.0 + 20 * math.tan(math.radians(30)), 140.0]])
    np.testing.assert_array_equal(_sides_with_lines(sq, p1, p2), [True, True, True, False])
    # one 25 % piece is not enough
    assert not _sides_with_lines(sq, p1[2:3], p2[2:3])[2]

    # a detection whose right side is 8 px inside and bottom 5 px outside
    det = sq + np.array([[0, 0], [-8, 0], [-8, 5], [0, 5]], float)
    np.testing.assert_allclose(_side_offsets(sq, det), [0.0, -8.0, 5.0, 0.0], atol=1e-9)

    # a wall seen from a vanishing point far below: the side farther from it is the top
    lab = _side_labels(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 30.0], [0.0, 30.0]]), "wall",
                       (50.0, 5000.0))
    assert lab == ["top", "vertical", "bottom", "vertical"]


def test_bench_why_wall_groups():
    """--why's wall groups: seen edge-on (no top side), else by the building's roof outline."""
    from bench.bench_shapes import wall_groups

    nadir = (500.0, 5000.0)  # far below: rays nearly vertical in the image
    front = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 30.0], [0.0, 30.0]])  # top faces away
    # a wall seen edge-on: its top and bottom 8 degrees off the (vertical) rays, its vertical
    # edges 20 px long on them
    edge_on = np.array([[300.0, 0.0], [311.0, 79.0], [311.0, 99.0], [300.0, 20.0]])
    L_roof = np.array([[0, 0], [50, 0], [50, 20], [20, 20], [20, 50], [0, 50]], float)
    quad_roof = np.array([[0, 0], [50, 0], [50, 50], [0, 50]], float)
    sc = {
        "kinds": np.array(["wall", "wall", "wall", "roof"]),
        "quads": np.stack([front, front + 200.0, edge_on, quad_roof]),
        "quad_face": np.array([10, 11, 12, 21]),
        "nadir": nadir,
        "out_face": np.array([10, 11, 12, 20, 21]),
        "out_building": np.array([1, 2, 2, 1, 2]),
        "out_kind": np.array(["wall", "wall", "wall", "roof", "roof"]),
        "out_poly": [front, front + 200.0, edge_on, L_roof, quad_roof],
    }
    assert wall_groups(sc).tolist() == ["under L roof", "under quad roof", "edge-on", ""]


def test_bench_reach_tally():
    """--why's oracle reach: per group and in all, the truth quads, those found and those some
    candidate matches (found ones are reached too), summed over scenes."""
    from bench.bench_shapes import tally_reach

    out = {}
    g = np.array(["roof", "edge-on", "edge-on", "under L roof"])
    tally_reach(out, g, np.array([True, False, False, True]), np.array([True, True, False, True]))
    tally_reach(out, g[:2], np.array([False, True]), np.array([False, True]))
    assert out == {"roof": [2, 1, 1], "edge-on": [3, 1, 2], "under L roof": [1, 1, 1],
                   "all": [6, 3, 4]}


def test_bench_scene_of_a_given_model(tmp_path, monkeypatch):
    """bench_shapes --model: the simulator renders the given DXF (its quads are that model's
    faces), cached apart from the procedural scene of the same seed."""
    from pathlib import Path

    import bench.bench_shapes as bs
    from pipeline.dxf import load_dxf
    from pipeline.simulate import simulate_scene

    monkeypatch.setattr(bs, "CACHE", tmp_path)
    dxf = Path(__file__).resolve().parents[1] / "examples" / "model.dxf"
    sc = bs.load_scene(3, 256, (3000.0, 0.0), dxf)
    ref = simulate_scene(3, size=(256, 256), offset=(3000.0, 0.0), model=load_dxf(dxf.read_bytes()))
    np.testing.assert_array_equal(sc["quad_face"], [q.face for q in ref.quads])
    assert len(list(tmp_path.glob("scene_*.npz"))) == 1
    bs.load_scene(3, 256, (3000.0, 0.0))  # the procedural city: another file
    assert len(list(tmp_path.glob("scene_*.npz"))) == 2
    again = bs.load_scene(3, 256, (3000.0, 0.0), dxf)  # from the cache
    np.testing.assert_array_equal(again["quads"], sc["quads"])


def _bilinear(q, s0, s1, t0, t1) -> np.ndarray:
    """The sub-quad [s0, s1] x [t0, t1] of quad q (s along q[0] -> q[1], t towards q[3])."""
    def at(s, t):
        return (1 - s) * (1 - t) * q[0] + s * (1 - t) * q[1] + s * t * q[2] + (1 - s) * t * q[3]
    return np.array([at(s0, t0), at(s1, t0), at(s1, t1), at(s0, t1)])


def _corner_only_facade(texture: str):
    """A facade under a roof edge whose roof was not closed (two roof lines forming a corner,
    the roof corner rule alone believes the facade), with window rows or with stripes along
    the rays (a strip of ground between kerbs) inside."""
    roof, facades = building()
    f = facades[0]
    k = next(k for k in range(4) if iou(hanging_facade(roof[k], roof[(k + 1) % 4], 45.0), f)
             > 0.99)
    top_a, top_b = roof[k], roof[(k + 1) % 4]
    kk = 1 - 45.0 / np.linalg.norm(VP - top_a)  # q: top a -> b, bottom under b, under a
    q = np.array([top_a, top_b, VP + kk * (top_b - VP), VP + kk * (top_a - VP)])
    faces = [(f, 125)]
    if texture == "windows":
        for r in range(3):
            for c in range(6):
                faces.append((_bilinear(q, 0.06 + c / 6.3, 0.06 + c / 6.3 + 0.09,
                                        0.15 + r * 0.27, 0.15 + r * 0.27 + 0.14), 60))
    else:
        for c in range(5):
            faces.append((_bilinear(q, 0.1 + c / 5.5, 0.1 + c / 5.5 + 0.04, 0.0, 1.0), 200))
    img = render((520, 600), faces + [(roof, 205)])
    lines = polygon_lines(roof, shrink=2.0)
    two = SimpleNamespace(p1=lines.p1[[k, (k + 1) % 4]], p2=lines.p2[[k, (k + 1) % 4]])
    return two, gradients(img), f, q


def test_row_texture_kernel_matches_reference():
    from pipeline.shapes import _row_texture_nb, _row_texture_py
    _, g, _, q = _corner_only_facade("windows")
    rng = np.random.default_rng(22)
    V = np.concatenate([q[None], rng.uniform(-30, 630, (60, 4, 2))])
    ncols = rng.integers(2, 17, len(V)).astype(np.int64)
    for nmax in (4, 32, 1000):
        args = (V[:, 0].copy(), V[:, 1].copy(), V[:, 3].copy(), V[:, 2].copy(), ncols, nmax,
                3.0, 2.0, math.cos(math.radians(25)))
        got = _row_texture_nb(g.gx, g.gy, *args)
        ref = _row_texture_py(g.gx, g.gy, *args)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        np.testing.assert_allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], atol=1e-12)


def test_facade_believed_for_a_roof_corner_alone_needs_rows_parallel_to_its_top():
    from pipeline.shapes import _Evidence, _row_texture
    for texture, kept in (("windows", True), ("stripes", False)):
        lines, g, f, q = _corner_only_facade(texture)
        ev = _Evidence(g.gx, g.gy, P0.evidence_gradient_min, 0.98, 2)
        tex = _row_texture(q[None], np.zeros(1, np.int64), ev, P0)[0]
        assert (tex > 0.3) if kept else (tex < 0.15)
        P = organise(lines, edges=g, vanishing_point=VP).parallelograms
        assert (best_iou(P, f) > 0.9) == kept
        off = replace(P0, facade_texture_min=0.0)  # the roof corner alone: both kept
        assert best_iou(organise(lines, off, edges=g, vanishing_point=VP).parallelograms,
                        f) > 0.8


def test_cluttered_horizontal_parallelogram_is_ground_even_with_a_facade_hanging():
    # A box whose top is cluttered like a parking lot (cars, no lines): the walls hanging from
    # it do not make it a roof (roof_clutter_ground); without the rule it is one.
    roof, facades = building()
    c = roof.mean(axis=0)
    img = render((520, 600), [(facades[0], 125), (facades[1], 95), (roof, 150),
                              *parked_cars(c, 30, rows=3, per_row=6, spacing=22.0)])
    g = gradients(img)
    lines = polygon_lines(roof, shrink=2.0)
    P = organise(lines, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, roof) < 0.5
    off = replace(P0, roof_clutter_ground=1.0)
    assert best_iou(organise(lines, off, edges=g, vanishing_point=VP).parallelograms, roof) > 0.98


def test_facade_with_no_roof_above_is_believed_a_little_for_its_rows():
    # A facade hypothesis (belief 0.9 from its sides' evidence) whose top line has no roof quad
    # and no roof corner: window rows make it believed up to textured_facade_belief, stripes
    # along the rays leave it at unattached_facade_belief (not accepted).
    from pipeline.shapes import _evidence_beliefs, _make_evidence
    got = {}
    # The roof beyond the top is smooth: without facade_roof_smooth_max it does not attach.
    base = replace(P0, facade_roof_smooth_max=0.0)
    for texture in ("windows", "stripes"):
        _, g, _, q = _corner_only_facade(texture)
        ev = _make_evidence(g, P0)
        for name, prm in (("on", base), ("off", replace(base, textured_facade_belief=0.0))):
            bel, fac = _evidence_beliefs(q[None].copy(), np.array([0.9], np.float32),
                                         np.array([[0, -1, -1, -1]]),
                                         np.array([SOURCE_FACADE], np.int8), np.array([True]),
                                         ev, VP, prm, np.array([False]))
            assert fac[0]
            got[texture, name] = float(bel[0])
    assert got["windows", "on"] == pytest.approx(P0.textured_facade_belief)
    assert got["stripes", "on"] == pytest.approx(P0.unattached_facade_belief)
    assert got["windows", "off"] == pytest.approx(P0.unattached_facade_belief)
    assert P0.textured_facade_belief > P0.evidence_belief_min >= P0.unattached_facade_belief


def test_facade_inside_a_larger_facade_believed_as_much_is_deleted():
    from pipeline.shapes import _facade_contour
    wall = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 160.0], [100.0, 160.0]])
    # hung from a window row: 75 % inside the wall, 0.4 of its area
    row = np.array([[120.0, 130.0], [180.0, 130.0], [180.0, 170.0], [120.0, 170.0]])
    # the same wall hung 12 px lower: 86 % inside, 0.93 of its area (the higher belief decides)
    lean = np.array([[100.0, 112.0], [200.0, 112.0], [200.0, 168.0], [100.0, 168.0]])
    for inner, b_inner, deleted in ((row, 0.6, True), (row, 0.7, True), (row, 0.8, False),
                                    (lean, 0.6, False)):
        V = np.stack([wall, inner])
        area = np.abs(np.array([shoelace(wall), shoelace(inner)]))
        got = _facade_contour(V, area, np.array([0.7, b_inner]), np.array([True, True]), P0)
        assert not got[0] and got[1] == deleted
        off = replace(P0, facade_contain_believed_fraction=1.0)
        assert not _facade_contour(V, area, np.array([0.7, b_inner]), np.array([True, True]),
                                   off).any()


def test_twin_sides_close_a_roof_whose_side_is_two_parapet_lines():
    # Outline x 20..220, y 20..140. The right side is seen as two lines 3 px apart: the inner
    # one runs on into a neighbour (a T-junction at the bottom right, no corner there) and
    # blocks the outer one's corner with the (inner) top line; the outer one ends at the
    # bottom corner. Each corner is found, but on different lines of the right side.
    top, left = (24, 23, 216, 23), (20, 22, 20, 138)
    inner, outer, bottom = (217, 24, 217, 300), (220, 27, 220, 139), (22, 140, 218, 140)
    lines = segs(top, inner, outer, bottom, left)
    rect = np.array([[20, 20], [220, 20], [220, 140], [20, 140]], float)

    def closed(p):
        P = organise(lines, p).parallelograms
        return P, [k for k in range(len(P)) if P.source[k] == SOURCE_CLOSED]

    P, k = closed(replace(P0, twin_distance_px=0.0))
    assert max((iou(P.vertices[i], rect) for i in k), default=0.0) < 0.5
    P, k = closed(P0)
    assert len(k) == 1 and iou(P.vertices[k[0]], rect) > 0.95
    assert sorted(P.lines[k[0]]) in ([0, 1, 3, 4], [0, 2, 3, 4])
    # the vertices lie on the lines the sides are named by (not on the twin's corner)
    check_side_convention(P, lines, k[0])
    x = 217.0 if 1 in P.lines[k[0]] else 220.0
    assert same_quad(P.vertices[k[0]], [[20, 23], [x, 23], [x, 140], [20, 140]], tol=1e-6)
    # lines farther apart than twin_distance_px are two sides
    P, k = closed(replace(P0, twin_distance_px=2.5))
    assert max((iou(P.vertices[i], rect) for i in k), default=0.0) < 0.5


def test_twin_pairs_kernel_matches_reference():
    from pipeline.shapes import (_corners, _endpoint_line_pairs, _pairs_within_groups,
                                 _prepare, _twin_pairs_nb, _twin_pairs_py)

    rng = np.random.default_rng(31)
    n = 1500
    c = rng.uniform(0, 300, (n, 2))
    a = rng.choice([0.0, 0.5 * math.pi], n) + rng.normal(0, 0.02, n)
    d = np.column_stack([np.cos(a), np.sin(a)]) * rng.uniform(20, 90, n)[:, None]
    # a third of the lines get a twin 1-4 px to the side, shifted along
    t = rng.random(n) < 0.33
    nrm = np.column_stack([-np.sin(a), np.cos(a)])
    c2 = (c[t] + nrm[t] * rng.uniform(1, 4, t.sum())[:, None]
          + d[t] * rng.uniform(-0.5, 0.5, t.sum())[:, None])
    L = _prepare(SimpleNamespace(p1=np.r_[c, c2], p2=np.r_[c + d, c2 + d[t]]))
    C = _corners(L, *_endpoint_line_pairs(L, 32.0, 16), P0)
    line = np.r_[C.a, C.b].astype(np.int64)
    end = np.r_[C.end_a, C.end_b]
    other = np.r_[C.b, C.a].astype(np.int64)
    gkey = 2 * line + end
    for prm in (P0, replace(P0, twin_min_length_px=0.0, twin_distance_px=2.0)):
        x, y = _twin_pairs_nb(np.argsort(gkey, kind="stable"), gkey, other, L.p1, L.p2, L.u,
                              L.n, L.length, math.cos(math.radians(prm.twin_max_angle_deg)),
                              prm.twin_distance_px, prm.twin_min_overlap,
                              prm.twin_min_length_px)
        rx, ry = _twin_pairs_py(L, *_pairs_within_groups(gkey), other, prm)
        key = lambda x, y: set(zip(np.minimum(x, y).tolist(), np.maximum(x, y).tolist()))  # noqa
        assert key(x, y) == key(rx, ry) and len(key(rx, ry)) > 20


def test_roof_cut_by_the_tile_on_its_nadir_side_needs_no_facade():
    # Roofs with no facade in the image: one running out of the tile on the side facing the
    # vanishing point (far left; its facades lie beyond the border), one running out on the
    # far side (the facade would be in the tile: none there is evidence of ground).
    near = np.array([[0, 40], [150, 40], [150, 150], [0, 150]], float)
    far = np.array([[450, 40], [599, 40], [599, 150], [450, 150]], float)
    img = render((200, 600), [(near + [[-30, 0], [0, 0], [0, 0], [-30, 0]], 190),
                              (far + [[0, 0], [30, 0], [30, 0], [0, 0]], 190)])
    g = gradients(img)
    lines = segs((0, 40, 150, 40), (150, 40, 150, 150), (150, 150, 0, 150),
                 (599, 40, 450, 40), (450, 40, 450, 150), (450, 150, 599, 150))
    # Both roofs are smooth (a plain quad on a plain ground): the smooth-roof cap would let
    # both pass, so it is off here to see the border rule alone.
    base = replace(P0, smooth_roof_belief=P0.unattached_belief)
    P = organise(lines, base, edges=g, vanishing_point=VP).parallelograms
    assert best_iou(P, near) > 0.95 and best_iou(P, far) < 0.5
    P = organise(lines, replace(base, roof_border_facing=False), edges=g,
                 vanishing_point=VP).parallelograms
    assert best_iou(P, near) < 0.5


def test_corner_gaps_bridged_by_edge_evidence():
    # A bright roof x 40..160, y 30..130 whose top, left and right lines stop 12 px short of
    # the top corners (corner belief 1 - 12/32 = 0.625: the U-shape is not complemented);
    # the edges run on to the corners, so with the gap evidence the corners are believed and
    # the U-shape is closed at its arms' ends, on the bottom edge.
    rect = np.array([[40, 30], [160, 30], [160, 130], [40, 130]], float)
    lines = segs((52, 30, 148, 30), (40, 42, 40, 130), (160, 42, 160, 130))
    g = gradients(render((170, 200), [(rect, 180)]))
    P = organise(lines, edges=g).parallelograms
    assert len(P) == 1 and best_iou(P, rect) > 0.97 and P.complemented[0]
    off = replace(P0, corner_gap_evidence=False)
    assert len(organise(lines, off, edges=g).parallelograms) == 0
    # the edges stop where the lines do (a notch at each top corner): no evidence, no roof
    notch = np.array([[39, 29], [53, 29], [53, 43], [39, 43]], float)
    notched = render((170, 200), [(rect, 180), (notch, 60), (notch + [108, 0], 60)])
    assert len(organise(lines, edges=gradients(notched)).parallelograms) == 0


def test_thin_facade_inside_a_larger_less_believed_facade_stays():
    from pipeline.shapes import _facade_contour
    # a 60 px tall facade hung from a roof edge and, from the same edge, a thin wall (8 px)
    # or a thick one (30 px) wholly inside it
    big = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 160.0], [100.0, 160.0]])
    thin = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 108.0], [100.0, 108.0]])
    thick = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 130.0], [100.0, 130.0]])
    margin = P0.facade_contour_thin_margin
    for inner, b_inner, deleted in ((thin, 0.6 + margin + 0.05, False),  # clearly better: stays
                                    (thin, 0.6 + margin - 0.05, True),   # not clearly: goes
                                    (thick, 0.95, True)):                # not thin: goes
        V = np.stack([big, inner])
        area = np.abs(np.array([shoelace(big), shoelace(inner)]))
        bel = np.array([0.6, b_inner])
        got = _facade_contour(V, area, bel, np.array([True, True]), P0)
        assert not got[0] and got[1] == deleted
        off = replace(P0, facade_contour_thin_px=0.0)
        assert _facade_contour(V, area, bel, np.array([True, True]), off)[1]


def test_facade_size_rules_hold_for_every_lean_hypothesis():
    from pipeline.shapes import _facade_size_ok, _lean_walls
    # known geometry: a 100 x 4 sliver is under facade_min_thickness_px, 100 x 8 is not,
    # 20 x 10 is under facade_min_area_px
    A = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    B = np.array([[100.0, 0.0], [100.0, 0.0], [20.0, 0.0]])
    h = np.array([4.0, 8.0, 10.0])
    bA = A + np.column_stack([np.zeros(3), h])
    bB = B + np.column_stack([np.zeros(3), h])
    prm = replace(P0, facade_min_thickness_px=5.0, facade_min_area_px=300.0)
    assert _facade_size_ok(A, B, bB, bA, prm).tolist() == [False, True, False]
    # A wall seen at a grazing angle: its top makes 20 degrees with the rays, so a lean of
    # l px puts the bottom l sin 20 px from the top. A dark stripe 3-5 px under the top (a
    # parapet's shadow) supports the sliver bottoms fully; the real bottom, 60 px of lean
    # (20.5 px from the top), is hidden over a third of its length (a car). A thickness floor
    # of 11 px keeps the bottoms near the stripe (its strong lower edge, 5 px from the top, is
    # seen up to 10 px from the top through the blur and the band) out of the test.
    C = np.array([300.0, 200.0])
    r = (VP - C) / np.linalg.norm(VP - C)
    a = math.radians(20.0)
    t = -np.array([r[0] * math.cos(a) - r[1] * math.sin(a),
                   r[0] * math.sin(a) + r[1] * math.cos(a)])  # the top: the ray turned 20 deg
    Ef = C + 120.0 * t
    n = np.array([-t[1], t[0]]) * (1 if np.dot([-t[1], t[0]], VP - C) > 0 else -1)  # to the VP
    wall = hanging_facade(C, Ef, 60.0)
    roof = np.array([C, Ef, Ef - 60 * n, C - 60 * n])
    stripe = np.array([C + 3 * n, Ef + 3 * n, Ef + 5 * n, C + 5 * n])
    car = np.array([C + 15 * n - 40 * t, C + 15 * n, C + 27 * n, C + 27 * n - 40 * t])
    img = render((420, 520), [(wall, 120), (car, 120), (stripe, 60), (roof, 205)], bg=70)
    from pipeline.shapes import _make_evidence
    ev = _make_evidence(gradients(img), P0)
    dC, dF = np.linalg.norm(VP - C), np.linalg.norm(VP - Ef)
    sep = {}
    for first in (True, False):
        prm = replace(P0, facade_size_first=first, facade_min_thickness_px=11.0)
        own, V, s_bot, _, _ = _lean_walls(C[None], Ef[None], np.array([dC]), np.array([dF]),
                                          np.array([36.0]), 28, VP, ev, prm)
        assert len(own) == 1
        sep[first] = abs(np.dot(V[0, 3] - C, n))  # bottom's distance from the top line
        assert _facade_size_ok(V[:, 0], V[:, 1], V[:, 2], V[:, 3], prm)[0] == first
    assert sep[False] < 5.0                            # without: the sliver wins the top
    assert abs(sep[True] - 60.0 * math.sin(a)) < 2.0  # with: the wall's own bottom


def test_facade_whose_roof_lies_beyond_the_tile_border():
    # A tall wall at the right border of a (200, 260) tile, its roof edge beyond the tile: the
    # tile shows its bottom x = 150 (y 60..130), its two vertical edges (rays away from the
    # vanishing point) running into the border x = 259.5, and nothing of a roof.
    e = np.array([[150.0, 60.0], [150.0, 130.0]])
    R = (e - VP) / np.linalg.norm(e - VP, axis=1)[:, None]
    t = (259.5 - e[:, 0]) / R[:, 0]
    b = e + t[:, None] * R
    wall = np.array([e[0], b[0], b[1], e[1]])
    beyond = np.array([e[0], e[0] + 2 * t[0] * R[0], e[1] + 2 * t[1] * R[1], e[1]])
    g = gradients(render((200, 260), [(beyond, 170)]))
    # the bottom line, and vertical lines on both vertical edges (the candidates' work bound)
    lines = segs((150, 62, 150, 128), (*(e[0] + 4 * R[0]), *(e[0] + 90 * R[0])),
                 (*(e[1] + 4 * R[1]), *(e[1] + 90 * R[1])))
    on = replace(P0, border_facades=True, border_top_attached=True)  # off by default
    P = organise(lines, on, edges=g, vanishing_point=VP).parallelograms
    k = int(np.argmax([iou(v, wall) for v in P.vertices])) if len(P) else -1
    assert k >= 0 and iou(P.vertices[k], wall) > 0.95
    assert P.source[k] == SOURCE_FACADE and P.belief[k] > 0.9
    # its top lies on the border: within evidence_border_px of x = 259
    top = np.sort(P.vertices[k][:, 0])[2:]
    assert np.all(np.abs(top - 259.5) <= 1.0)
    # without the step, or without the border exemption of its top, no such wall
    for off in (dict(border_facades=False), dict(border_top_attached=False)):
        P = organise(lines, replace(on, **off), edges=g, vanishing_point=VP).parallelograms
        assert best_iou(P, wall) < 0.5
    # the wall's vertical edges stop short of the border (its roof is inside the tile, a
    # facade hung from the roof edge is the other steps' job): no border facade
    short = np.array([e[0], e[0] + 0.6 * t[0] * R[0], e[1] + 0.6 * t[1] * R[1], e[1]])
    g2 = gradients(render((200, 260), [(short, 170)]))
    P = organise(lines, on, edges=g2, vanishing_point=VP).parallelograms
    assert best_iou(P, wall) < 0.5


def test_roof_cut_by_the_border_with_its_far_vertex_well_outside():
    # A roof at the left border of a (260, 200) tile whose left vertex lies 35 px outside: the
    # U-shape of its three visible sides is closed at the longer arm's reach, the vertex where
    # that side meets the shorter arm's extension, beyond corner_gap_px (32) out.
    roof = np.array([[-35.0, 85.0], [66.0, 53.0], [101.0, 163.0], [1.0, 195.0]])
    lines = segs((66, 53, 0, 73.9), (66, 53, 101, 163), (101, 163, 1, 195))
    g = gradients(render((260, 200), [(roof, 180)]))
    P = organise(lines, edges=g).parallelograms
    assert best_clipped_iou(P, roof, (260, 200)) > 0.95
    assert P.vertices[:, :, 0].min() < -32.0
    # at the previous bound (the corners' corner_gap_px) it was dropped
    P = organise(lines, replace(P0, parallelogram_outside_px=32.0), edges=g).parallelograms
    assert best_clipped_iou(P, roof, (260, 200)) < 0.5


def test_corner_completed_along_the_edges_into_a_roof():
    # One corner of a bright rectangle (140 x 100) has lines, 60 and 40 px of its 140 and
    # 100 px sides; the other sides show in the image only: no second corner, no U-shape.
    rect = np.array([[40, 30], [180, 30], [180, 130], [40, 130]], float)
    lines = segs((40, 30, 100, 30), (40, 30, 40, 70))
    img = render((170, 230), [(rect, 180)])
    g = gradients(img)
    assert len(organise(lines, replace(P0, lcomp=False), edges=g).parallelograms) == 0
    P = organise(lines, edges=g).parallelograms
    assert len(P) == 1 and P.complemented[0] and not P.absorbed[0]
    assert best_iou(P, rect) > 0.97
    assert sorted(P.lines[0]) == [0, 1]  # two real sides; the other two are synthetic
    assert (P.sides[0, :2] >= 0).all() and (P.sides[0, 2:] == -1).all()
    assert np.linalg.norm(P.vertices[0][:, None] - rect[None], axis=2).min(axis=1).max() < 2.0
    # a long thin block (a street section between kerbs) is not completed from one corner
    long = np.array([[20, 60], [220, 60], [220, 120], [20, 120]], float)
    lines = segs((20, 60, 80, 60), (20, 60, 20, 100))
    P = organise(lines, edges=gradients(render((170, 240), [(long, 180)]))).parallelograms
    assert len(P) == 0
    # an L-shaped region: the arms run to its ends, but its far sides are not the completed
    # rectangle's (edges under 40 % and 36 % of them): nothing
    ell = np.array([[40, 30], [180, 30], [180, 70], [90, 70], [90, 130], [40, 130]], float)
    lines = segs((40, 30, 100, 30), (40, 30, 40, 70))
    P = organise(lines, edges=gradients(render((170, 230), [(ell, 180)]))).parallelograms
    assert len(P) == 0

def _facade_with_band_beyond(beyond: str):
    """A facade hypothesis q (top a -> b, bottom under b, under a) with window rows, under a top
    line with no roof quad, and beyond its top (away from the vanishing point) either a smooth
    roof or ground: a dense pattern of small dark and bright blobs (cars, gravel, markings)."""
    roof, facades = building()
    f = facades[0]
    k = next(k for k in range(4) if iou(hanging_facade(roof[k], roof[(k + 1) % 4], 45.0), f)
             > 0.99)
    top_a, top_b = roof[k], roof[(k + 1) % 4]
    kk = 1 - 45.0 / np.linalg.norm(VP - top_a)
    q = np.array([top_a, top_b, VP + kk * (top_b - VP), VP + kk * (top_a - VP)])
    faces = [(f, 125)]
    for r in range(3):
        for c in range(6):
            faces.append((_bilinear(q, 0.06 + c / 6.3, 0.06 + c / 6.3 + 0.09,
                                    0.15 + r * 0.27, 0.15 + r * 0.27 + 0.14), 60))
    if beyond == "roof":
        faces = [(roof, 205)] + faces
    else:
        u = (top_b - top_a) / np.linalg.norm(top_b - top_a)
        n = np.array([-u[1], u[0]])
        n = n if np.dot(0.5 * (top_a + top_b) - VP, n) > 0 else -n
        deg = math.degrees(math.atan2(u[1], u[0]))
        blobs = []
        for i, s in enumerate(np.arange(0.0, 1.0, 0.07)):
            for j, d in enumerate(np.arange(4.0, 48.0, 5.0)):
                c = top_a + s * (top_b - top_a) + d * n
                blobs.append((rotated_rect(c, 4, 3, deg), 20 if (i + j) % 2 else 220))
        faces = blobs + faces
    img = render((520, 600), faces)
    return gradients(img), q


def test_facade_believed_when_the_band_beyond_its_top_is_a_smooth_roof():
    # A facade hypothesis (belief 0.9 from its sides' evidence) whose top line has no roof quad
    # and no roof corner: a smooth roof beyond the top attaches it (facade_roof_smooth_max, both
    # vertical sides supported); ground beyond it caps it at facade_roof_ground_belief even with
    # a roof corner and window rows. With the rules off: the caps of before.
    from pipeline.shapes import _beyond_top_clutter, _evidence_beliefs, _make_evidence
    got = {}
    off = replace(P0, facade_roof_smooth_max=0.0, facade_roof_ground_min=1.0)
    for beyond in ("roof", "ground"):
        g, q = _facade_with_band_beyond(beyond)
        ev = _make_evidence(g, P0)
        band = _beyond_top_clutter(q[None], np.zeros(1, np.int64), VP, ev, P0)[0]
        assert (band < 0.02) if beyond == "roof" else (band > 0.8)
        for name, prm in (("on", P0), ("off", off)):
            for corner in (False, True):
                bel, fac = _evidence_beliefs(q[None].copy(), np.array([0.9], np.float32),
                                             np.array([[0, -1, -1, -1]]),
                                             np.array([SOURCE_FACADE], np.int8),
                                             np.array([True]), ev, VP, prm, np.array([corner]))
                assert fac[0]
                got[beyond, name, corner] = float(bel[0])
    assert P0.facade_roof_smooth_max > 0 and P0.facade_roof_ground_min < 1
    assert got["roof", "on", False] == pytest.approx(0.9)
    assert got["roof", "off", False] == pytest.approx(P0.textured_facade_belief)
    assert got["roof", "on", True] == got["roof", "off", True] == pytest.approx(0.9)
    assert got["ground", "on", True] == pytest.approx(P0.facade_roof_ground_belief)
    assert got["ground", "on", False] == pytest.approx(P0.facade_roof_ground_belief)
    assert got["ground", "off", True] == pytest.approx(0.9)
    assert P0.facade_roof_ground_belief <= P0.evidence_belief_min



def test_parallel_sides_along_the_rays_are_a_roof_not_a_facade():
    from pipeline.shapes import _quad_classes
    # a roof with two sides nearly along the rays to the vanishing point (0.7 deg off): the
    # ray tolerance alone calls it a facade; its sides are parallel, a wall's converge
    roof = rotated_rect(np.array([300.0, 260.0]), 110, 80, 0.0)[None]
    rule = (P0.parallel_sides_fraction, P0.parallel_sides_min_deg)
    facade, horizontal, _ = _quad_classes(roof, VP, P0.facade_ray_tolerance_deg)
    assert facade[0] and not horizontal[0]
    facade, horizontal, _ = _quad_classes(roof, VP, P0.facade_ray_tolerance_deg, rule)
    assert not facade[0] and horizontal[0]
    # a wall hung from a roof edge (verticals on the rays, converging) stays a facade
    wall = hanging_facade(np.array([300.0, 120.0]), np.array([300.0, 220.0]), 60.0)[None]
    wall = np.roll(wall, 1, axis=1)
    assert _quad_classes(wall, VP, P0.facade_ray_tolerance_deg, rule)[0][0]
    assert _quad_classes(wall, VP, P0.facade_ray_tolerance_deg)[0][0]


def test_corner_whose_gaps_the_edges_bridge():
    from pipeline.shapes import _gap_corners, _make_evidence, _prepare
    # A bright roof x 40..160, y 30..130; its top and left lines stop 24 px short of the
    # top-left corner (belief 1 - 24/32 = 0.25: no corner in the paper's reading); the edges
    # run on to the corner, so the gap corner forms there with full belief.
    rect = np.array([[40, 30], [160, 30], [160, 130], [40, 130]], float)
    lines = segs((64, 30, 150, 30), (40, 54, 40, 120))
    g = gradients(render((170, 200), [(rect, 180)]))
    ev = _make_evidence(g, P0)
    C = _gap_corners(_prepare(lines), ev, P0)
    assert len(C.belief) == 1 and C.belief[0] > 0.95
    assert np.allclose(C.vertex[0], [40, 30], atol=0.5)
    assert sorted([int(C.gap_a[0]), int(C.gap_b[0])]) == [24, 24]
    # the paper's corners leave the pair out; with the gap corners the corner completion
    # closes the roof on the other two edges
    P = organise(lines, replace(P0, corner_gap_corners=False), edges=g).parallelograms
    assert best_iou(P, rect) < 0.5
    P = organise(lines, edges=g).parallelograms
    assert best_iou(P, rect) > 0.95
    # a notch at the corner: the edges stop where the lines do, no corner
    notch = np.array([[38, 28], [65, 28], [65, 55], [38, 55]], float)
    ev = _make_evidence(gradients(render((170, 200), [(rect, 180), (notch, 60)])), P0)
    assert len(_gap_corners(_prepare(lines), ev, P0).belief) == 0
    # an overshoot is no gap: the top line runs 24 px on past the left edge's extension
    over = segs((16, 30, 150, 30), (40, 54, 40, 120))
    assert len(_gap_corners(_prepare(over), _make_evidence(g, P0), P0).belief) == 0
    # short lines (cars, stalls) are not paired
    short = segs((64, 30, 90, 30), (40, 54, 40, 80))
    assert len(_gap_corners(_prepare(short), _make_evidence(g, P0), P0).belief) == 0
    # and with short lines allowed, an arm must still reach lenTh (corner_min_side_px, 20)
    # from the vertex: 6 px lines 12 px from it reach 18
    tiny = segs((52, 30, 58, 30), (40, 42, 40, 48))
    loose = replace(P0, corner_gap_min_line_px=5.0)
    assert len(_gap_corners(_prepare(tiny), _make_evidence(g, loose), loose).belief) == 0
    near = segs((52, 30, 62, 30), (40, 42, 40, 52))  # 10 px lines: they reach 22
    assert len(_gap_corners(_prepare(near), _make_evidence(g, loose), loose).belief) == 1


def test_corner_completion_sweeps_the_far_sides():
    # A bright roof x 40..180, y 30..130 and, in line with its top and left sides, grey
    # neighbours' edges: the edge run from the corner's arms goes on past the roof's far
    # corners (to x 230, y 160), the corner's lines stop short of them (60 and 40 px). The
    # line reach and the run's end both miss the far sides; the sweep finds them.
    rect = np.array([[40, 30], [180, 30], [180, 130], [40, 130]], float)
    top_run = np.array([[180, 30], [230, 30], [230, 60], [180, 60]], float)
    left_run = np.array([[40, 130], [70, 130], [70, 160], [40, 160]], float)
    img = render((190, 260), [(rect, 180), (top_run, 125), (left_run, 125)], bg=70)
    g = gradients(img)
    lines = segs((40, 30, 100, 30), (40, 30, 40, 70))
    P = organise(lines, replace(P0, lcomp_sweep=False), edges=g).parallelograms
    assert best_iou(P, rect) < 0.5
    P = organise(lines, edges=g).parallelograms
    assert best_iou(P, rect) > 0.95
    # A roof turned by 20 degrees and cut by the tile: its corner nearest the border x = 0
    # lies 30 px beyond it. The line of its top side runs into the border, so does the edge;
    # the far side (the roof's left side) is seen only over its part inside the tile.
    cut = rotated_rect(np.array([52.0, 95.0]), 140, 100, 20.0)
    k = int(np.argmax(cut[:, 0] + cut[:, 1]))   # the corner with the lines: bottom right
    C, A, B = cut[k], cut[(k + 1) % 4], cut[(k - 1) % 4]
    Aa = A if A[0] < B[0] else B                # the side running to the border
    Bb = B if A[0] < B[0] else A
    img = render((190, 260), [(cut, 180)], bg=70)
    g = gradients(img)
    ua, ub = (Aa - C) / np.linalg.norm(Aa - C), (Bb - C) / np.linalg.norm(Bb - C)
    lines = segs((*C, *(C + 60 * ua)), (*C, *(C + 40 * ub)))
    assert cut[:, 0].min() < -25
    P = organise(lines, edges=g).parallelograms
    assert best_clipped_iou(P, cut, (190, 260)) > 0.9
    P = organise(lines, replace(P0, lcomp_border_px=0.0), edges=g).parallelograms
    assert best_clipped_iou(P, cut, (190, 260)) < 0.5


def test_corner_completion_sweep_starts_before_an_overshooting_line():
    # The corner's top line runs 10 px on past the roof's far corner (a parapet's outer edge):
    # neither its reach nor its edge run is the far side; the sweep, starting
    # lcomp_sweep_back_px before the line's end, finds it at x = 180.
    rect = np.array([[40, 30], [180, 30], [180, 130], [40, 130]], float)
    g = gradients(render((170, 230), [(rect, 180)]))
    lines = segs((40, 30, 190, 30), (40, 30, 40, 70))
    P = organise(lines, replace(P0, lcomp_sweep_back_px=0.0), edges=g).parallelograms
    assert best_iou(P, rect) < 0.9
    P = organise(lines, edges=g).parallelograms
    assert best_iou(P, rect) > 0.95


def test_vanishing_point_hypotheses_are_ranked_and_apart():
    from pipeline.shapes import _prepare, _vanishing_point, _vp_candidates

    # 40 lines on rays to a point 3,000 px left of a 1024^2 tile, 10 on rays to a second
    # point, below it, and clutter in the street grid's direction (set aside by the vote)
    rng = np.random.default_rng(5)
    vp1, vp2 = np.array([-2488.0, 512.0]), np.array([512.0, 4000.0])
    rows = []
    for vp, n in ((vp1, 40), (vp2, 12)):
        for _ in range(n):
            p = rng.uniform(100, 900, 2)
            u = (vp - p) / np.linalg.norm(vp - p)
            rows.append((*p, *(p + rng.uniform(30, 80) * u)))
    for _ in range(60):
        p = rng.uniform(0, 1000, 2)
        rows.append((*p, *(p + rng.uniform(20, 60) * np.array([1.0, 0.0]))))
    L = _prepare(segs(*rows))
    cands = _vp_candidates(L, (1024, 1024), P0, 3, min_sep_deg=20.0)
    assert len(cands) >= 2
    (best, support, n_in), (second, _, n2) = cands[0], cands[1]
    # (the rays within vp_grid_exclusion_deg of the grid's direction do not vote)
    assert np.linalg.norm(best - vp1) < 15 and n_in >= 25
    assert np.linalg.norm(second - vp2) < 60 and n2 >= 10
    c = np.array([511.5, 511.5])
    dirs = [math.degrees(math.atan2(*(v - c)[::-1])) for v, _, _ in cands]
    assert all(abs((a - b + 180) % 360 - 180) >= 20 for i, a in enumerate(dirs) for b in dirs[:i])
    got, sup = _vanishing_point(L, (1024, 1024), P0)
    assert np.allclose(got, best) and sup == support


def _simulated_lines(seed, offset):
    from pipeline.edges import detect_edges
    from pipeline.imageio import Tile, intensity_image
    from pipeline.lines import detect_lines
    from pipeline.simulate import simulate_scene

    s = simulate_scene(seed, size=(1024, 1024), offset=offset)
    g = intensity_image(Tile(s.image_rgb, "png"))
    em = detect_edges(g)
    return detect_lines(g, edge_map=em), em, s


def test_vanishing_point_verified_where_the_street_grid_runs_along_the_rays():
    # A simulated tile 3,000 px off the nadir whose street grid runs within ~5 degrees of the
    # rays (seed 72): the vertical edges lie along one family of roof edges and the vote
    # finds no point; the fallback tries the hypotheses along the grid by the facades each
    # yields and takes the true nadir (-2488, 512). A tile at the nadir (seed 17): no point.
    lines, em, s = _simulated_lines(72, (3000.0, 0.0))
    assert vertical_vanishing_point(lines, (1024, 1024))[0] is None
    params = ShapeParams()  # the ranker on: the fallback counts the facades it believes
    sh = _organise(lines, params, edges=em)
    nadir = np.array([511.5 - 3000.0, 511.5])
    assert sh.vanishing_point is not None
    c = np.array([511.5, 511.5])
    a = math.degrees(math.atan2(*(sh.vanishing_point - c)[::-1]) - math.atan2(*(nadir - c)[::-1]))
    assert abs((a + 180.0) % 360.0 - 180.0) < 0.5
    assert (sh.parallelograms.source == SOURCE_FACADE).sum() >= 20
    off = _organise(lines, replace(params, vp_verify_candidates=0), edges=em)
    assert off.vanishing_point is None and (off.parallelograms.source == SOURCE_FACADE).sum() == 0
    lines, em, _ = _simulated_lines(17, (0.0, 0.0))
    assert _organise(lines, params, edges=em).vanishing_point is None
    # A tile whose point the vote rejects for low support though 30+ lines pass through it,
    # off the grid's directions (seed 108, 4,500 / 1,500 px off): tried, found.
    lines, em, _ = _simulated_lines(108, (4500.0, 1500.0))
    assert vertical_vanishing_point(lines, (1024, 1024))[0] is None
    nadir = np.array([511.5 - 4500.0, 511.5 - 1500.0])
    got = _organise(lines, params, edges=em).vanishing_point
    assert got is not None
    a = math.degrees(math.atan2(*(got - c)[::-1]) - math.atan2(*(nadir - c)[::-1]))
    assert abs((a + 180.0) % 360.0 - 180.0) < 0.5
    off = replace(params, vp_verify_min_lines_off_grid=1000)
    assert _organise(lines, off, edges=em).vanishing_point is None


def test_outer_contour_spares_an_inner_parallelogram_believed_more():
    # A roof (closed, 100 x 80) inside a larger closed quad (a block, 200 x 80) sharing its top
    # line 0: the paper's rule deletes the inner one; believed more than the outer one by
    # more than outer_belief_margin it stays (the higher-belief rule judges the pair).
    inner = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 180.0], [100.0, 180.0]])
    outer = np.array([[100.0, 100.0], [300.0, 100.0], [300.0, 180.0], [100.0, 180.0]])
    V = np.stack([inner, outer])
    area = np.abs(np.array([shoelace(inner), shoelace(outer)]))
    lines = np.array([[0, 1, 2, 3], [0, 4, 5, 6]])
    comp = np.array([False, False])
    for b_in, b_out, margin, deleted in ((0.9, 0.5, 0.1, False), (0.55, 0.5, 0.1, True),
                                         (0.9, 0.5, -1.0, True)):
        prm = replace(P0, outer_belief_margin=margin)
        got = _outer_contour(V, area, np.array([b_in, b_out]), lines, comp, prm)
        assert got.tolist() == [deleted, False]
