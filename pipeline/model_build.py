"""Geometry of city models: from planar polygons or a triangle soup to a :class:`CityModel`.

This module holds the geometry that reading and writing DXF (:mod:`pipeline.dxf`) and the tests'
and simulators' synthetic scenes share, kept apart from the exchange code (as trimesh and ezdxf
keep theirs):

- :func:`box_building`, :func:`prism_building`, :func:`gable_building` -- simple buildings as lists
  of planar polygons, and :func:`model_from_buildings`, which triangulates planar polygons
  (mapbox_earcut in the polygon's plane) into a :class:`~pipeline.model.CityModel`.
- :func:`model_from_triangles` -- the loader's back end: weld vertices, drop degenerate triangles,
  merge coplanar adjacent triangles into planar faces, orient and classify the faces.

Merging departs from plain plane binning (quantised normal + offset, then connected components):
binning splits a flat roof whose triangles' normals straddle a bin edge, which slightly
non-planar CityGML/CityJSON polygons do all the time. Instead neighbours across a shared edge are
compared directly (angle and distance tolerances), and quantised plane bins are only used to
re-split the rare face that drifted off planarity through a chain of small bends.

Orientation and classification (:func:`orient_and_classify`): the paper only needs outlines, but
texturing needs to know which side of a face is outside. Faces are first made consistent with their
neighbours (a breadth-first walk over shared edges flips faces whose winding disagrees); each
connected shell is then flipped as a whole so its signed volume is positive (normals outward),
if it is closed (watertight within ``max_open_edge_frac``). An open shell (T-junctions, missing
ground, a lone wall) is flipped as a whole by an area-weighted vote of per-face heuristics: walls
face away from the building's centroid, other faces face up, except faces at the building's
lowest level, which face down. ``kind`` is then decided by geometry only (a ``WALL`` layer in the
source does not override it): ``wall`` when ``|nz| < wall_max_abs_nz``, ``roof`` when the face
points up, ``ground`` when it points down.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import mapbox_earcut
import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import ModelError
from .model import Building, CityModel, Face
from .params import param

__all__ = [
    "GeometryParams",
    "BuildingSpec",
    "box_building",
    "prism_building",
    "gable_building",
    "model_from_buildings",
    "model_from_triangles",
    "triangulate_polygon",
    "orient_and_classify",
    "newell_normal",
]

#: A building as its builders return it: ``(name, [polygon, ...])``; a polygon is a ``(k, 3)``
#: ring or a sequence of rings ``[outer, hole, ...]``.
BuildingSpec = tuple[str, list]


@dataclass(frozen=True)
class GeometryParams:
    """Tolerances for welding, degeneracy, coplanar merging and face classification."""

    weld_tol_m: float = param(
        1e-3, "vertices on the same grid cell of this size are one vertex (m)", ge=1e-6, le=1.0
    )
    min_triangle_area_m2: float = param(
        1e-6, "triangles with a smaller area are degenerate and dropped (m^2)", ge=0
    )
    min_triangle_height_m: float = param(
        1e-4,
        "triangles whose smallest height (2 area / longest edge) is below this are collinear "
        "slivers: they join a neighbouring face they lie in, or are dropped (m)",
        ge=0,
    )
    plane_angle_tol_deg: float = param(
        1.0, "adjacent triangles whose normals differ by less than this are coplanar (deg)",
        gt=0, lt=45,
    )
    plane_dist_tol_m: float = param(
        0.01, "... and whose vertices lie within this distance of each other's plane (m)",
        ge=1e-5, le=1.0,
    )
    max_face_deviation_m: float = param(
        0.05,
        "a merged face whose vertices stray further than this from its mean plane (slow drift "
        "over a finely tessellated curved surface) is re-split by quantised plane (m)",
        gt=0,
    )
    wall_max_abs_nz: float = param(
        0.3, "faces with |normal z| below this are walls (0.3 = walls within ~17 deg of vertical)",
        gt=0, lt=1,
    )
    ground_level_tol_m: float = param(
        0.05,
        "a near-horizontal face whose highest point is within this of the building's lowest "
        "point is at ground level (m)",
        ge=0,
    )
    max_open_edge_frac: float = param(
        0.05,
        "a shell counts as closed (oriented by its signed volume) only if at most this fraction "
        "of its edge length is open (used by one triangle); other shells use the heuristics",
        ge=0, le=1,
    )
    min_shell_volume_frac: float = param(
        1e-3,
        "a shell whose |signed volume| is below this fraction of its bounding-box volume encloses "
        "nothing, and is oriented by heuristics instead",
        ge=0, lt=1,
    )


# --------------------------------------------------------------------------------------------
# Small vector helpers
# --------------------------------------------------------------------------------------------


def newell_normal(ring: np.ndarray) -> np.ndarray:
    """Area vector of a closed 3-D ring by Newell's method (length = 2 x area... see below).

    Parameters
    ----------
    ring : (k, 3) float
        Polygon vertices in order, not repeating the first.

    Returns
    -------
    (3,) float
        ``sum(p_i x p_{i+1}) / 2``: direction = the normal given by the winding (right-hand rule),
        length = the polygon's area. Robust for non-convex and slightly non-planar rings.
    """
    p = np.asarray(ring, float)
    p = p - p.mean(axis=0)  # centring keeps precision at RD / UTM magnitudes
    q = np.roll(p, -1, axis=0)
    return 0.5 * cross3(p, q).sum(axis=0)


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) with (u, v, n) right-handed, so CCW in (u, v) = positive about n."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = cross3(a, n)
    u /= np.linalg.norm(u)
    v = cross3(n, u)
    return u, v


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` for (..., 3) arrays without its axis juggling (several times faster here)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _tri_normals(tri: np.ndarray) -> np.ndarray:
    """Area vectors ``(b - a) x (c - a)`` (twice the area) of ``(T, 3, 3)`` triangles."""
    return cross3(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


# --------------------------------------------------------------------------------------------
# Planar polygons
# --------------------------------------------------------------------------------------------


def _as_rings(polygon) -> list[np.ndarray]:
    """A ``(k, 3)`` ring or a sequence of rings -> list of ``(k, 3)`` arrays without closing dup."""
    try:
        arr = np.asarray(polygon, float)
        rings = [arr] if arr.ndim == 2 else None
    except ValueError:  # ragged: a list of rings of different lengths
        rings = None
    if rings is None:
        rings = [np.asarray(r, float) for r in polygon]
    out = []
    for r in rings:
        if r.ndim != 2 or r.shape[1] != 3:
            raise ModelError(f"a polygon ring must be (k, 3) coordinates, got shape {r.shape}")
        if len(r) > 1 and np.abs(r[0] - r[-1]).max() <= 1e-9:  # absolute: rtol fails at 1e5 m
            r = r[:-1]  # a closed ring repeats its first vertex
        if not np.isfinite(r).all():
            raise ModelError("a polygon has NaN or infinite coordinates")
        out.append(r)
    if len(out[0]) < 3:
        raise ModelError(f"a polygon needs at least 3 vertices, got {len(out[0])}")
    return out


def triangulate_polygon(polygon) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate one planar polygon (with optional holes) in its own plane.

    Parameters
    ----------
    polygon : (k, 3) array or sequence of (k_i, 3) arrays
        The outer ring, or ``[outer, hole, ...]``. The outer ring's winding gives the normal.

    Returns
    -------
    vertices : (n, 3) float64
        The rings' vertices, concatenated.
    triangles : (m, 3) int32
        Ear-cut triangles, each wound like the outer ring.
    boundary : (n, 2) int32
        The rings' edges.
    normal : (3,) float64
        Unit normal (right-hand rule on the outer ring).

    Raises
    ------
    ModelError
        If the polygon has fewer than 3 vertices, non-finite coordinates or no area.
    """
    rings = _as_rings(polygon)
    area_vec = newell_normal(rings[0])
    area = np.linalg.norm(area_vec)
    scale = max(np.ptp(rings[0], axis=0).max(), 1e-12)
    if area <= 1e-12 * scale * scale:
        raise ModelError("a polygon has no area (collinear or repeated vertices)")
    normal = area_vec / area
    verts = np.concatenate(rings)
    u, v = _plane_basis(normal)
    c = verts.mean(axis=0)
    uv = np.stack([(verts - c) @ u, (verts - c) @ v], axis=1)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = mapbox_earcut.triangulate_float64(uv, ends).astype(np.int32).reshape(-1, 3)
    if len(tri) == 0:
        raise ModelError("a polygon could not be triangulated (self-intersecting?)")
    # earcut's output winding is its own; make every triangle wind like the outer ring
    flip = _tri_normals(verts[tri]) @ normal < 0
    tri[flip] = tri[flip][:, ::-1]
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    boundary = np.concatenate(
        [np.stack([np.arange(s, e), np.r_[np.arange(s + 1, e), s]], axis=1)
         for s, e in zip(starts, ends.astype(np.int64))]
    ).astype(np.int32)
    return verts, tri, boundary, normal


# --------------------------------------------------------------------------------------------
# Simple buildings
# --------------------------------------------------------------------------------------------


def _rotate_xy(pts: np.ndarray, pivot: np.ndarray, yaw_deg: float) -> np.ndarray:
    if yaw_deg == 0.0:
        return pts
    t = math.radians(yaw_deg)
    c, s = math.cos(t), math.sin(t)
    out = pts.copy()
    d = pts[..., :2] - pivot[:2]
    out[..., 0] = pivot[0] + c * d[..., 0] - s * d[..., 1]
    out[..., 1] = pivot[1] + s * d[..., 0] + c * d[..., 1]
    return out


def prism_building(
    footprint: np.ndarray, z0: float, height: float, name: str = "prism"
) -> BuildingSpec:
    """A prismatic building: a footprint extruded vertically, flat roof, ground polygon.

    Parameters
    ----------
    footprint : (k, 2) float
        Footprint ring in metres (either winding; it is made counter-clockwise).
    z0 : float
        Ground height (m).
    height : float
        Height above ground (m), > 0.
    name : str
        Building name.

    Returns
    -------
    (name, polygons)
        Roof, ground and one wall quad per footprint edge, wound outward.
    """
    fp = np.asarray(footprint, float)
    if fp.ndim != 2 or fp.shape[1] != 2 or len(fp) < 3:
        raise ModelError(f"footprint must be (k>=3, 2), got shape {fp.shape}")
    if len(fp) > 3 and np.abs(fp[0] - fp[-1]).max() <= 1e-9:
        fp = fp[:-1]
    if not (height > 0 and math.isfinite(height) and math.isfinite(z0)):
        raise ModelError(f"height must be finite and > 0, got {height}")
    signed = 0.5 * np.sum(fp[:, 0] * np.roll(fp[:, 1], -1) - np.roll(fp[:, 0], -1) * fp[:, 1])
    if signed < 0:
        fp = fp[::-1]
    z1 = z0 + height
    bottom = np.column_stack([fp, np.full(len(fp), z0)])
    top = np.column_stack([fp, np.full(len(fp), z1)])
    polys = [top, bottom[::-1].copy()]
    nxt = np.roll(np.arange(len(fp)), -1)
    for i, j in zip(range(len(fp)), nxt):
        polys.append(np.array([bottom[i], bottom[j], top[j], top[i]]))
    return name, polys


def box_building(
    origin=(0.0, 0.0, 0.0), size=(10.0, 20.0, 30.0), name: str = "box", *, yaw_deg: float = 0.0
) -> BuildingSpec:
    """An axis-aligned (or yawed) box: ``origin`` = its minimum corner, ``size`` = (dx, dy, dz).

    ``yaw_deg`` rotates it counter-clockwise about the vertical through ``origin``.
    """
    o = np.asarray(origin, float)
    dx, dy, dz = (float(s) for s in size)
    fp = o[:2] + np.array([[0, 0], [dx, 0], [dx, dy], [0, dy]], float)
    fp = _rotate_xy(np.column_stack([fp, np.zeros(4)]), o, yaw_deg)[:, :2]
    return prism_building(fp, o[2], dz, name)


def gable_building(
    origin=(0.0, 0.0, 0.0),
    size=(10.0, 20.0, 6.0),
    ridge_height: float = 4.0,
    name: str = "gable",
    *,
    yaw_deg: float = 0.0,
) -> BuildingSpec:
    """A box of eave height ``size[2]`` with a gable roof, ridge along the box's y axis.

    ``ridge_height`` is the ridge's height above the eaves; the two gable ends are pentagonal
    walls, the two roof planes slope to the long sides.
    """
    o = np.asarray(origin, float)
    dx, dy, h = (float(s) for s in size)
    x0, y0, z0 = o
    x1, y1, z1, zr, xm = x0 + dx, y0 + dy, z0 + h, z0 + h + ridge_height, x0 + dx / 2
    P = lambda *p: np.array(p, float)  # noqa: E731
    polys = [
        P((x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)),  # ground, facing down
        P((x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (xm, y0, zr), (x0, y0, z1)),  # gable south
        P((x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (xm, y1, zr), (x1, y1, z1)),  # gable north
        P((x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)),  # east wall
        P((x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)),  # west wall
        P((x1, y0, z1), (x1, y1, z1), (xm, y1, zr), (xm, y0, zr)),  # east roof plane
        P((x0, y1, z1), (x0, y0, z1), (xm, y0, zr), (xm, y1, zr)),  # west roof plane
    ]
    polys = [_rotate_xy(p, o, yaw_deg) for p in polys]
    return name, polys


# --------------------------------------------------------------------------------------------
# Orientation and classification
# --------------------------------------------------------------------------------------------


def unique_rows(keys: np.ndarray, *, return_index: bool = False, return_counts: bool = False):
    """``np.unique(keys, axis=0, return_inverse=True, ...)`` for small-range int rows, fast.

    Rows are packed into one int64 when their ranges allow (the usual case: metres on a mm grid
    over a city block), which turns the row sort into a plain 1-D sort.

    Returns ``(inverse,)`` plus ``index`` and / or ``counts`` when asked, like np.unique.
    """
    keys = np.asarray(keys, np.int64)
    if keys.ndim == 1:
        keys = keys[:, None]
    if len(keys) == 0:
        out = [np.zeros(0, np.int64)]
        if return_index:
            out.append(np.zeros(0, np.int64))
        if return_counts:
            out.append(np.zeros(0, np.int64))
        return tuple(out)
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    if np.prod(span.astype(float)) < 2.0**62:
        packed = np.zeros(len(keys), np.int64)
        for j in range(keys.shape[1]):
            packed = packed * int(span[j]) + (keys[:, j] - lo[j])
        res = np.unique(packed, return_index=return_index, return_inverse=True,
                        return_counts=return_counts)
    else:
        res = np.unique(keys, axis=0, return_index=return_index, return_inverse=True,
                        return_counts=return_counts)
    res = list(res[1:])
    k = 1 if return_index else 0
    res[k] = res[k].reshape(-1)
    if return_index:
        res[0], res[1] = res[1], res[0]  # -> (inverse, index, ...)
    return tuple(res)


def _gsum(idx: np.ndarray, vals: np.ndarray, n: int) -> np.ndarray:
    """Per-group sums of ``vals`` (1-D or (N, k)) over group ``idx`` (``np.add.at`` is slow)."""
    idx = np.asarray(idx, np.int64)
    vals = np.asarray(vals, float)
    if vals.ndim == 1:
        return np.bincount(idx, weights=vals, minlength=n)[:n]
    return np.stack([np.bincount(idx, weights=vals[:, j], minlength=n)[:n]
                     for j in range(vals.shape[1])], axis=1)


def _gext(idx: np.ndarray, vals: np.ndarray, n: int, ufunc) -> np.ndarray:
    """Per-group min or max (``ufunc`` = np.minimum / np.maximum) by sorting and ``reduceat``;
    empty groups get the ufunc's neutral value (+inf / -inf)."""
    idx = np.asarray(idx, np.int64)
    vals = np.asarray(vals, float)
    fill = np.inf if ufunc is np.minimum else -np.inf
    out = np.full((n,) + vals.shape[1:], fill)
    if len(idx) == 0:
        return out
    order = np.argsort(idx, kind="stable")
    si = idx[order]
    starts = np.flatnonzero(np.r_[True, si[1:] != si[:-1]])
    out[si[starts]] = ufunc.reduceat(vals[order], starts, axis=0)
    return out


def _weld(points: np.ndarray, tol: float) -> np.ndarray:
    """Vertex ids: points in the same ``tol`` grid cell get the same id."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    origin = points.min(axis=0)
    q = np.floor((points - origin) / tol + 0.5).astype(np.int64)
    return unique_rows(q)[0]


def _edge_pairs(tri_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of triangles that share an undirected edge.

    Returns ``(t1, t2, same_dir)``: for every edge used by two or more triangles, consecutive
    users are paired (enough for connectivity); ``same_dir`` is True when both traverse the edge
    in the same direction (inconsistent winding).
    """
    a = tri_ids.reshape(-1)
    b = tri_ids[:, [1, 2, 0]].reshape(-1)
    t = np.repeat(np.arange(len(tri_ids)), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    fwd = a < b
    order = np.lexsort((t, hi, lo))
    lo, hi, t, fwd = lo[order], hi[order], t[order], fwd[order]
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1]) & (t[1:] != t[:-1])
    i = np.nonzero(same)[0]
    return t[i], t[i + 1], fwd[i] == fwd[i + 1]


def _face_graph(F: int, f1: np.ndarray, f2: np.ndarray, same: np.ndarray):
    """CSR adjacency of faces (both directions) with the 'same direction' relation per edge."""
    a = np.concatenate([f1, f2]).astype(np.int64)
    b = np.concatenate([f2, f1]).astype(np.int64)
    r = np.concatenate([same, same]).astype(np.bool_)
    order = np.argsort(a, kind="stable")
    indptr = np.searchsorted(a[order], np.arange(F + 1)).astype(np.int64)
    return indptr, b[order], r[order]


@numba.njit(cache=True, nogil=True)
def _bfs_parity(indptr, nbr, rel):  # pragma: no cover - compiled; see _bfs_parity_py
    """Breadth-first walk over the face graph: shell id per face, and whether each face must be
    flipped to agree with its shell's first face (``rel`` True = the two faces traverse their
    shared edge in the same direction, i.e. opposite windings). Sequential by nature (each flip
    depends on the parent's), hence a compiled kernel."""
    F = len(indptr) - 1
    shell = np.full(F, -1, np.int64)
    flip = np.zeros(F, np.bool_)
    queue = np.empty(F, np.int64)
    n_shell = 0
    for start in range(F):
        if shell[start] >= 0:
            continue
        shell[start] = n_shell
        head = 0
        tail = 1
        queue[0] = start
        while head < tail:
            f = queue[head]
            head += 1
            for k in range(indptr[f], indptr[f + 1]):
                g = nbr[k]
                if shell[g] < 0:
                    shell[g] = n_shell
                    flip[g] = flip[f] ^ rel[k]
                    queue[tail] = g
                    tail += 1
        n_shell += 1
    return shell, flip


def _bfs_parity_py(indptr, nbr, rel):
    """Plain-Python reference of :func:`_bfs_parity` (for tests)."""
    F = len(indptr) - 1
    shell = np.full(F, -1, np.int64)
    flip = np.zeros(F, bool)
    n_shell = 0
    for start in range(F):
        if shell[start] >= 0:
            continue
        shell[start] = n_shell
        queue = deque([start])
        while queue:
            f = queue.popleft()
            for k in range(indptr[f], indptr[f + 1]):
                g = int(nbr[k])
                if shell[g] < 0:
                    shell[g] = n_shell
                    flip[g] = flip[f] ^ bool(rel[k])
                    queue.append(g)
        n_shell += 1
    return shell, flip


def orient_and_classify(
    tri_xyz: np.ndarray,
    tri_face: np.ndarray,
    face_building: np.ndarray,
    params: GeometryParams | None = None,
) -> tuple[np.ndarray, list[str]]:
    """Decide which faces to flip so normals point outward, and classify them.

    Parameters
    ----------
    tri_xyz : (T, 3, 3) float
        Triangles, each wound like its face (face-consistent winding).
    tri_face : (T,) int
        Face of each triangle, ``0..F-1``.
    face_building : (F,) int
        Building of each face.
    params : GeometryParams, optional

    Returns
    -------
    flip : (F,) bool
        True where the face's winding (and normal) must be reversed.
    kinds : list of str
        ``"roof"``, ``"wall"`` or ``"ground"`` per face, after flipping.
    normals : (F, 3) float
        Unit normals after flipping (area-weighted over the face's triangles).
    """
    p = params or GeometryParams()
    F = len(face_building)
    if F == 0:
        return np.zeros(0, bool), [], np.zeros((0, 3))
    tri_face = np.asarray(tri_face, np.int64)
    area_vec = _tri_normals(tri_xyz) * 0.5
    fn = _gsum(tri_face, area_vec, F)
    fnorm = np.linalg.norm(fn, axis=1)
    fn = fn / np.maximum(fnorm, 1e-300)[:, None]

    # 1. make faces consistent with their neighbours (BFS over the face adjacency graph)
    ids = _weld(tri_xyz.reshape(-1, 3), p.weld_tol_m).reshape(-1, 3)
    t1, t2, same = _edge_pairs(ids)
    f1, f2 = tri_face[t1], tri_face[t2]
    keep = (f1 != f2) & (face_building[f1] == face_building[f2])
    f1, f2, same = f1[keep], f2[keep], same[keep]
    # one relation per face pair (the first seen); conflicting ones (non-orientable) are ignored
    if len(f1):
        key = np.minimum(f1, f2) * F + np.maximum(f1, f2)
        _, first = np.unique(key, return_index=True)
        f1, f2, same = f1[first], f2[first], same[first]
    indptr, nbr, rel = _face_graph(F, f1, f2, same)
    shell, flip = _bfs_parity(indptr, nbr, rel)
    n_shell = int(shell.max()) + 1

    sign = np.where(flip, -1.0, 1.0)
    n = fn * sign[:, None]

    # building extents for the heuristics
    B = int(face_building.max()) + 1
    tf_b = face_building[tri_face]
    bmin = _gext(tf_b, tri_xyz.min(axis=1), B, np.minimum)
    tri_area = np.linalg.norm(area_vec, axis=1)
    tri_c = tri_xyz.mean(axis=1)
    bc = _gsum(tf_b, tri_c * tri_area[:, None], B)
    bc /= np.maximum(_gsum(tf_b, tri_area, B), 1e-300)[:, None]
    fc = _gsum(tri_face, tri_c * tri_area[:, None], F)
    fc /= np.maximum(_gsum(tri_face, tri_area, F), 1e-300)[:, None]
    fzmax = _gext(tri_face, tri_xyz[:, :, 2].max(axis=1), F, np.maximum)

    # 2. each shell: signed volume about its centroid -> flip the whole shell if negative
    tri_shell = shell[tri_face]
    sc = _gsum(tri_shell, tri_c * tri_area[:, None], n_shell)
    sc /= np.maximum(_gsum(tri_shell, tri_area, n_shell), 1e-300)[:, None]
    rel = tri_xyz - sc[tri_shell][:, None, :]
    vol6 = np.einsum("ij,ij->i", rel[:, 0], cross3(rel[:, 1], rel[:, 2])) * sign[tri_face]
    svol = _gsum(tri_shell, vol6 / 6.0, n_shell)
    smin = _gext(tri_shell, tri_xyz.min(axis=1), n_shell, np.minimum)
    smax = _gext(tri_shell, tri_xyz.max(axis=1), n_shell, np.maximum)
    box_vol = np.prod(np.maximum(smax - smin, 0.0), axis=1)
    closed = np.abs(svol) > p.min_shell_volume_frac * np.maximum(box_vol, 1e-300)
    closed &= box_vol > 0
    # watertightness: open (once-used) edge length per shell; a couple of faces that happen to
    # share an edge enclose a "volume" too, but their sign says nothing about outside
    ea = ids.reshape(-1)
    eb = ids[:, [1, 2, 0]].reshape(-1)
    es = np.repeat(tri_shell, 3)
    einv, ecnt = unique_rows(np.stack([es, np.minimum(ea, eb), np.maximum(ea, eb)], axis=1),
                             return_counts=True)
    elen = np.linalg.norm(tri_xyz[:, [1, 2, 0]] - tri_xyz, axis=2).reshape(-1)
    open_len = np.bincount(es, weights=elen * (ecnt[einv] == 1), minlength=n_shell)
    all_len = np.bincount(es, weights=elen, minlength=n_shell)
    closed &= open_len <= p.max_open_edge_frac * np.maximum(all_len, 1e-300)
    shell_flip = closed & (svol < 0)
    n = n * np.where(shell_flip[shell], -1.0, 1.0)[:, None]

    # 3. open shells: each face's heuristic (walls away from the building's centroid, other faces
    # up, or down at ground level) votes, weighted by area, on flipping its whole shell; the
    # shell's faces are already consistent with each other, so one wrong vote (the inner wall
    # of an L-shaped building faces the centroid) is outvoted instead of being followed
    heur = ~closed[shell]
    wall = np.abs(n[:, 2]) < p.wall_max_abs_nz
    fb = face_building
    at_bottom = fzmax <= bmin[fb, 2] + p.ground_level_tol_m
    out_xy = fc[:, :2] - bc[fb, :2]
    wants = np.zeros(F, bool)  # the face's heuristic wants it flipped
    wants[wall] = np.einsum("ij,ij->i", n[wall, :2], out_xy[wall]) < 0
    nw = ~wall
    wants[nw] = np.where(at_bottom[nw], n[nw, 2] > 0, n[nw, 2] < 0)
    face_area = _gsum(tri_face, tri_area, F)
    vote = _gsum(shell, np.where(wants, face_area, -face_area), n_shell)
    hflip = heur & (vote[shell] > 0)
    n[hflip] *= -1

    total_flip = flip ^ shell_flip[shell] ^ hflip
    kinds = np.where(wall, "wall", np.where(n[:, 2] > 0, "roof", "ground")).tolist()
    return total_flip, kinds, n


# --------------------------------------------------------------------------------------------
# Polygons -> CityModel
# --------------------------------------------------------------------------------------------


def _finish_model(
    names: Sequence[str],
    face_building: np.ndarray,
    face_parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    params: GeometryParams,
    stats: dict,
) -> CityModel:
    """Orient and classify faces given as ``(vertices, triangles, boundary)``, build the model."""
    if face_parts:
        tri_xyz = np.concatenate([v[t] for v, t, _ in face_parts])
        tri_face = np.concatenate(
            [np.full(len(t), i, np.int64) for i, (_, t, _) in enumerate(face_parts)]
        )
    else:
        tri_xyz, tri_face = np.zeros((0, 3, 3)), np.zeros(0, np.int64)
    flip, kinds, normals = orient_and_classify(tri_xyz, tri_face, face_building, params)
    parts = []
    for i, (v, t, e) in enumerate(face_parts):
        if flip[i]:
            t, e = t[:, ::-1], e[:, ::-1]
        parts.append((v, np.ascontiguousarray(t, np.int32), np.ascontiguousarray(e, np.int32)))
    return _assemble(names, face_building, parts, normals, kinds, stats)


def _assemble(names, face_building, parts, normals, kinds, stats) -> CityModel:
    """Face and Building objects from per-face ``(vertices, triangles, boundary)``."""
    fb = face_building.tolist()
    faces = [
        Face(i, fb[i], v, t, e, normals[i], kinds[i]) for i, (v, t, e) in enumerate(parts)
    ]
    per_b: list[list[int]] = [[] for _ in names]
    for i, b in enumerate(fb):
        per_b[b].append(i)
    buildings = [Building(b, str(nm), tuple(per_b[b])) for b, nm in enumerate(names)]
    return CityModel(buildings, faces, stats)


def newell_normal_tris(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit normal of a triangulated planar face (area-weighted sum of its triangles' normals)."""
    tri = vertices[triangles]
    a = (_tri_normals(tri - vertices.mean(axis=0))).sum(axis=0)
    nrm = np.linalg.norm(a)
    return a / nrm if nrm > 0 else np.array([0.0, 0.0, 1.0])


def model_from_buildings(
    buildings: Sequence[BuildingSpec], *, params: GeometryParams | None = None
) -> CityModel:
    """Build a :class:`CityModel` from buildings given as planar polygons.

    Each polygon becomes one face (no merging); it is triangulated in its plane with ear cutting,
    its ring edges are its boundary, and its normal is oriented outward as in
    :func:`orient_and_classify` (so the input winding does not matter for closed buildings).

    Parameters
    ----------
    buildings : sequence of (name, list of polygons)
        A polygon is a ``(k, 3)`` ring or ``[outer, hole, ...]`` rings, in metres.
    params : GeometryParams, optional

    Returns
    -------
    CityModel

    Examples
    --------
    >>> m = model_from_buildings([box_building((0, 0, 0), (10, 20, 30), "A")])
    >>> len(m.faces), sorted(f.kind for f in m.faces).count("wall")
    (6, 4)
    """
    p = params or GeometryParams()
    names, fb, parts = [], [], []
    for b, (name, polys) in enumerate(buildings):
        names.append(str(name))
        for poly in polys:
            v, t, e, _ = triangulate_polygon(poly)
            parts.append((v, t, e))
            fb.append(b)
    stats = {
        "source": "model_build",
        "buildings": len(names),
        "faces": len(parts),
        "triangles": int(sum(len(t) for _, t, _ in parts)),
    }
    return _finish_model(names, np.asarray(fb, np.int64), parts, p, stats)


# --------------------------------------------------------------------------------------------
# Triangle soup -> CityModel (the loaders' back end)
# --------------------------------------------------------------------------------------------


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if n == 0:
        return np.zeros(0, np.int64)
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    return connected_components(g, directed=False)[1]


def _plane_dist(s: np.ndarray, t: np.ndarray, tri_xyz: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """Largest distance of triangle ``s``'s vertices from triangle ``t``'s plane (per pair)."""
    if len(s) == 0:
        return np.zeros(0)
    d = np.einsum("ikj,ij->ik", tri_xyz[s] - tri_xyz[t][:, :1], unit[t])
    return np.abs(d).max(axis=1)


def _coplanar(a: np.ndarray, b: np.ndarray, tri_xyz, unit, p: GeometryParams) -> np.ndarray:
    """Pairs of triangles on one plane: normals within the angle tolerance (either sign) and
    each one's vertices within the distance tolerance of the other's plane."""
    if len(a) == 0:
        return np.zeros(0, bool)
    cos_tol = math.cos(math.radians(p.plane_angle_tol_deg))
    dot = np.einsum("ij,ij->i", unit[a], unit[b])
    dist = np.maximum(_plane_dist(b, a, tri_xyz, unit), _plane_dist(a, b, tri_xyz, unit))
    return (np.abs(dot) >= cos_tol) & (dist <= p.plane_dist_tol_m)


def model_from_triangles(
    tri_xyz: np.ndarray,
    tri_building: np.ndarray,
    names: Sequence[str],
    *,
    params: GeometryParams | None = None,
    stats: dict | None = None,
) -> CityModel:
    """Merge a triangle soup into planar faces per building and build the model.

    Steps (all vectorised over triangles; only the per-face object construction and the
    face-level orientation walk loop in Python):

    1. weld vertices on a ``weld_tol_m`` grid; drop degenerate triangles (repeated welded vertex,
       area below ``min_triangle_area_m2``) and duplicates (same welded vertices in the same
       building, either winding); slivers (height below ``min_triangle_height_m``) are kept only
       where they join a neighbouring face whose plane they lie in;
    2. pair triangles of the same building that share an edge and are coplanar (normals within
       ``plane_angle_tol_deg`` of each other, either sign, and each one's far vertex within
       ``plane_dist_tol_m`` of the other's plane); connected components are the faces. A face that
       drifted off its mean plane by more than ``max_face_deviation_m`` is re-split with the pairs
       further restricted to equal quantised planes (the spec's plane-grouping rule);
    3. within a face, triangles are re-wound to the face's area-weighted majority winding;
       boundary = undirected edges used once;
    4. :func:`orient_and_classify`.

    Parameters
    ----------
    tri_xyz : (T, 3, 3) float
        Triangles in metres.
    tri_building : (T,) int
        Building index of each triangle.
    names : sequence of str
        Building names; buildings left without triangles are dropped.
    params : GeometryParams, optional
    stats : dict, optional
        Updated in place with ``triangles_in``, ``dropped_degenerate``, ``dropped_duplicate``,
        ``triangles``, ``faces``, ``buildings``.

    Returns
    -------
    CityModel
    """
    p = params or GeometryParams()
    stats = {} if stats is None else stats
    tri_xyz = np.asarray(tri_xyz, float).reshape(-1, 3, 3)
    tri_building = np.asarray(tri_building, np.int64).reshape(-1)
    stats["triangles_in"] = int(len(tri_xyz))

    # 1. weld, drop degenerate (repeated welded vertex, no area) and duplicate triangles
    ids = _weld(tri_xyz.reshape(-1, 3), p.weld_tol_m).reshape(-1, 3)
    cross = _tri_normals(tri_xyz - tri_xyz[:, :1])  # relative coordinates keep precision
    dbl_area = np.linalg.norm(cross, axis=1)
    ok = (
        (ids[:, 0] != ids[:, 1]) & (ids[:, 1] != ids[:, 2]) & (ids[:, 0] != ids[:, 2])
        & (0.5 * dbl_area > p.min_triangle_area_m2)
    )
    n_degenerate = int((~ok).sum())
    tri_xyz, ids, cross, dbl_area, tri_building = (
        tri_xyz[ok], ids[ok], cross[ok], dbl_area[ok], tri_building[ok]
    )
    # duplicates (the same three welded vertices in one building, either winding: a face written
    # twice, or a zero-thickness membrane) would make every edge look interior: keep one
    if len(ids):
        _, first = unique_rows(np.column_stack([tri_building, np.sort(ids, axis=1)]),
                               return_index=True)
        keep = np.zeros(len(ids), bool)
        keep[first] = True
    else:
        keep = np.zeros(0, bool)
    stats["dropped_duplicate"] = int((~keep).sum())
    tri_xyz, ids, cross, dbl_area, tri_building = (
        tri_xyz[keep], ids[keep], cross[keep], dbl_area[keep], tri_building[keep]
    )
    T = len(tri_xyz)
    unit = cross / np.maximum(dbl_area, 1e-300)[:, None]
    # slivers: (nearly) collinear triangles, whose normal says nothing. Dropping them outright
    # would cut a roof in two where an ear-cutter left a sliver between its halves, so they only
    # join a neighbouring face they lie in, and are dropped when no neighbour takes them.
    longest = np.linalg.norm(tri_xyz[:, [1, 2, 0]] - tri_xyz, axis=2).max(axis=1)
    sliver = dbl_area <= p.min_triangle_height_m * np.maximum(longest, 1e-300)

    # 2. coplanar adjacency -> faces
    t1, t2, _ = _edge_pairs(ids)
    same_b = tri_building[t1] == tri_building[t2]
    t1, t2 = t1[same_b], t2[same_b]
    proper = ~sliver[t1] & ~sliver[t2]
    a, b = t1[proper], t2[proper]
    cop = _coplanar(a, b, tri_xyz, unit, p)
    ua, ub = [a[cop]], [b[cop]]
    one = sliver[t1] ^ sliver[t2]
    sl = np.where(sliver[t1], t1, t2)[one]
    nb = np.where(sliver[t1], t2, t1)[one]
    lies = _plane_dist(sl, nb, tri_xyz, unit) <= p.plane_dist_tol_m
    sl, nb = sl[lies], nb[lies]
    order = np.lexsort((nb, sl))
    sl, nb = sl[order], nb[order]
    # a sliver joins the neighbouring faces it lies in; on a crease (a sliver along a roof's
    # edge also lies in the wall below) it joins only the largest group of mutually coplanar
    # neighbours, so it never bridges two planes
    starts = np.flatnonzero(np.r_[True, sl[1:] != sl[:-1]]) if len(sl) else np.zeros(0, int)
    counts = np.diff(np.r_[starts, len(sl)])
    single = np.repeat(counts == 1, counts)
    ua.append(sl[single])
    ub.append(nb[single])
    for st, c in zip(starts[counts > 1].tolist(), counts[counts > 1].tolist()):  # rare
        cand = nb[st:st + c]
        ii, jj = np.triu_indices(c, 1)
        okp = _coplanar(cand[ii], cand[jj], tri_xyz, unit, p)
        adj = np.eye(c, dtype=bool)
        adj[ii[okp], jj[okp]] = adj[jj[okp], ii[okp]] = True
        group = cand[adj[np.argmax(adj.sum(axis=1))]]
        ua.append(np.full(len(group), sl[st]))
        ub.append(group)
    a, b = np.concatenate(ua), np.concatenate(ub)
    face = _components(T, a, b)
    # slivers that no face took are dropped
    taken = np.zeros(T, bool)
    taken[a] = True
    taken[b] = True
    lone = sliver & ~taken
    n_degenerate += int(lone.sum())
    stats["dropped_degenerate"] = n_degenerate
    if lone.any():
        keep = ~lone
        remap = np.cumsum(keep) - 1
        pair_ok = keep[a] & keep[b]
        a, b = remap[a[pair_ok]], remap[b[pair_ok]]
        tri_xyz, ids, unit, dbl_area, tri_building = (
            tri_xyz[keep], ids[keep], unit[keep], dbl_area[keep], tri_building[keep]
        )
        T = len(tri_xyz)
        face = _components(T, a, b)

    if T == 0:
        stats.update(triangles=0, faces=0, buildings=0)
        return CityModel([], [], stats)

    # guard against drift: re-split faces that are not planar within max_face_deviation_m
    face = _resplit_drifting(face, tri_xyz, unit, dbl_area, a, b, p)

    # 3. per-face winding: propagate relative winding along the pairs from a root... the pairs'
    # dot sign says whether two neighbours agree; majority vote against the face's mean normal
    # is equivalent for planar faces and vectorises: flip triangles against the face normal.
    F = int(face.max()) + 1 if T else 0
    # the face's reference direction: area-weighted sum of normals after aligning each to the
    # face's largest triangle (so opposite windings do not cancel)
    ref = np.zeros((F, 3))
    big = _gext(face, dbl_area, F, np.maximum)
    is_big = dbl_area >= big[face]
    ref[face[is_big]] = unit[is_big]
    align = np.sign(np.einsum("ij,ij->i", unit, ref[face]))
    align[align == 0] = 1.0
    vote = _gsum(face, align * dbl_area, F)
    # winding sign of each triangle relative to its face's majority
    rewind = align * np.where(vote[face] < 0, -1.0, 1.0) < 0
    ids = ids.copy()
    tri_xyz = tri_xyz.copy()
    ids[rewind] = ids[rewind][:, ::-1]
    tri_xyz[rewind] = tri_xyz[rewind][:, ::-1]

    # face building and per-face local indexing (vectorised, then sliced per face)
    face_b = np.zeros(F, np.int64)
    face_b[face] = tri_building
    order = np.argsort(face, kind="stable")
    face_s, ids_s, xyz_s = face[order], ids[order], tri_xyz[order]
    tstart = np.searchsorted(face_s, np.arange(F + 1))
    # unique (face, vertex) pairs -> local vertex numbers
    fv = np.stack([np.repeat(face_s, 3), ids_s.reshape(-1)], axis=1)
    inv, first = unique_rows(fv, return_index=True)
    uniq = fv[first]  # sorted by (face, vertex): packing keeps the lexicographic order
    vstart = np.searchsorted(uniq[:, 0], np.arange(F + 1))
    local = (np.arange(len(uniq)) - vstart[uniq[:, 0]])[inv].reshape(-1, 3)
    uv_xyz = xyz_s.reshape(-1, 3)[first]
    # boundary edges: undirected local edges used once within the face
    ea = local.reshape(-1)
    eb = local[:, [1, 2, 0]].reshape(-1)
    ef = np.repeat(face_s, 3)
    lo, hi = np.minimum(ea, eb), np.maximum(ea, eb)
    ekey = np.stack([ef, lo, hi], axis=1)
    einv, ecount = unique_rows(ekey, return_counts=True)
    once = ecount[einv] == 1
    bf, ba, bb = ef[once], ea[once], eb[once]  # directed as in the (re-wound) triangles
    border = np.argsort(bf, kind="stable")
    bf, ba, bb = bf[border], ba[border], bb[border]
    bstart = np.searchsorted(bf, np.arange(F + 1))

    # keep only buildings with faces, renumbered in their original order
    used = np.unique(face_b)
    remap = np.full(len(names), -1, np.int64)
    remap[used] = np.arange(len(used))
    kept_names = [names[i] for i in used.tolist()]
    face_b = remap[face_b]
    stats["triangles"] = int(T)
    stats["faces"] = int(F)
    stats["buildings"] = len(kept_names)

    # 4. orient and classify, then apply the flips to all faces at once and split per face
    flip, kinds, normals = orient_and_classify(xyz_s, face_s, face_b, p)
    tflip = flip[face_s]
    local = local.astype(np.int32)
    local[tflip] = local[tflip][:, ::-1]
    edges = np.stack([ba, bb], axis=1).astype(np.int32)
    eflip = flip[bf]
    edges[eflip] = edges[eflip][:, ::-1]
    vs = np.split(uv_xyz, vstart[1:-1])
    ts = np.split(local, tstart[1:-1])
    es = np.split(edges, bstart[1:-1])
    return _assemble(kept_names, face_b, list(zip(vs, ts, es)), normals, kinds, stats)


def _resplit_drifting(face, tri_xyz, unit, dbl_area, a, b, p: GeometryParams) -> np.ndarray:
    """Split faces whose vertices deviate from their mean plane by > ``max_face_deviation_m``."""
    T = len(face)
    if T == 0:
        return face
    F = int(face.max()) + 1
    # mean plane per face: normals aligned to the face's first triangle, area-weighted
    first = np.full(F, -1, np.int64)
    first[face[::-1]] = np.arange(T)[::-1]
    s = np.sign(np.einsum("ij,ij->i", unit, unit[first[face]]))
    s[s == 0] = 1
    nsum = _gsum(face, unit * (s * dbl_area)[:, None], F)
    nf = nsum / np.maximum(np.linalg.norm(nsum, axis=1), 1e-300)[:, None]
    cen = _gsum(face, tri_xyz.mean(axis=1) * dbl_area[:, None], F)
    cen /= np.maximum(_gsum(face, dbl_area, F), 1e-300)[:, None]
    dev = np.abs(np.einsum("ikj,ij->ik", tri_xyz - cen[face][:, None, :], nf[face])).max(axis=1)
    fdev = _gext(face, dev, F, np.maximum)
    bad = fdev[face] > p.max_face_deviation_m
    if not bad.any():
        return face
    # quantised plane per triangle: canonical normal sign, normal on an angle grid, offset on a
    # distance grid; pairs inside drifting faces must also agree on this key
    canon = unit * np.where(
        (unit[:, 2] < -1e-9)
        | ((np.abs(unit[:, 2]) <= 1e-9) & (unit[:, 1] < -1e-9))
        | ((np.abs(unit[:, 2]) <= 1e-9) & (np.abs(unit[:, 1]) <= 1e-9) & (unit[:, 0] < 0)),
        -1.0, 1.0,
    )[:, None]
    step = math.radians(p.plane_angle_tol_deg)
    qn = np.floor(canon / step + 0.5).astype(np.int64)
    off = np.einsum("ij,ij->i", canon, tri_xyz[:, 0])
    qd = np.floor(off / max(p.plane_dist_tol_m, 1e-9) + 0.5).astype(np.int64)
    key = np.column_stack([qn, qd])
    kid = unique_rows(key)[0]
    keep = ~(bad[a] | bad[b]) | (kid[a] == kid[b])
    return _components(T, a[keep], b[keep])
