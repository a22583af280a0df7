"""Triangle z-buffer rasteriser (paper section II.E: "an image-space ray casting algorithm, which is
efficiently implemented using z-buffer hardware").

Used by the scene simulator (what the camera sees, and the sun's shadow map), by matching
(hidden-line removal) and by texture mapping (visibility of every face).

Conventions (CONVENTIONS.md section 1): x = column, y = row, pixel centres at integer coordinates.
A pixel belongs to a triangle when its centre is inside it. Centres exactly on an edge follow the
top-left fill rule (as in Direct3D/OpenGL), so a pixel centre on an edge shared by two triangles
belongs to exactly one of them: meshes are neither double-covered nor left open along their
diagonals.

Robustness. Edge functions are evaluated in float64 with a canonical vertex order per edge (the
lexicographically smaller endpoint first), so the two triangles that share an edge compute exactly
negated values and the tie rule is exact even though the arithmetic is not. Triangles with zero
screen area (a wall seen edge-on), non-finite vertices, or no overlap with the tile are skipped.
Triangles partly behind the camera are clipped against the plane ``depth = near`` in homogeneous
coordinates before rasterising: for the pinhole camera ``(u d, v d, d)`` is linear in model
coordinates, so the clipped vertex is exact even when a vertex is behind the camera (and its
``u, v`` are mirrored).

Depth is interpolated perspective-correctly: ``1 / depth`` is affine in screen space for a planar
triangle under a pinhole camera, so it is interpolated linearly with the screen barycentrics. The
orthographic sun camera of the shadow map interpolates depth itself linearly
(``perspective=False``).

The rasteriser proper is a numba kernel looping over triangles and the pixels of their bounding box
clipped to the tile (inherently sequential: later triangles test against earlier ones); the plain
numpy :func:`rasterize_triangles_reference` does exactly the same arithmetic one triangle at a time
and is what the tests compare the kernel against.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .errors import ParameterError

__all__ = [
    "ZBuffer",
    "rasterize_triangles",
    "rasterize_triangles_reference",
    "render_zbuffer",
    "coverage_counts",
    "clip_near",
    "DEFAULT_NEAR",
]

#: Depth of the near clipping plane (model units, metres). Anything closer to the camera plane
#: than 1 mm is clipped; with ADS40 flying heights (~2 km) only degenerate input gets there.
DEFAULT_NEAR = 1e-3


@dataclass(frozen=True)
class ZBuffer:
    """What a camera sees: the nearest triangle's id and depth at every pixel centre.

    Attributes
    ----------
    face_id : (H, W) int32
        Id of the nearest triangle (e.g. a face id of the city model); -1 = background.
    depth : (H, W) float32
        Camera depth ``Cz - Z`` of that surface point (metres); ``+inf`` on the background.
    """

    face_id: np.ndarray
    depth: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.face_id.shape

    def visible_counts(self, n: int) -> np.ndarray:
        """Number of visible pixels of every id ``0 .. n-1`` (int64, length ``n``)."""
        ids = self.face_id[self.face_id >= 0]
        return np.bincount(ids[ids < n], minlength=n).astype(np.int64)


# --------------------------------------------------------------------------------------------
# input checks and near-plane clipping (shared by the kernel and the reference)
# --------------------------------------------------------------------------------------------

def _check_shape(shape) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ParameterError(f"shape must be (H, W), got {shape!r}") from None
    if h <= 0 or w <= 0:
        raise ParameterError(f"shape must be positive, got {(h, w)}")
    return h, w


def _check_inputs(uv, depth, ids):
    uv = np.asarray(uv, np.float64)
    depth = np.asarray(depth, np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2):
        raise ParameterError(f"uv must have shape (T, 3, 2), got {uv.shape}")
    if depth.shape != uv.shape[:2]:
        raise ParameterError(f"depth must have shape {uv.shape[:2]}, got {depth.shape}")
    if ids is None:
        ids = np.arange(len(uv), dtype=np.int32)
    ids = np.asarray(ids)
    if ids.shape != (len(uv),):
        raise ParameterError(f"ids must have shape ({len(uv)},), got {ids.shape}")
    if len(ids) and (ids.min() < np.iinfo(np.int32).min or ids.max() > np.iinfo(np.int32).max):
        raise ParameterError("ids must fit in int32")
    return uv, depth, ids.astype(np.int32)


def clip_near(uv: np.ndarray, depth: np.ndarray, ids: np.ndarray, near: float = DEFAULT_NEAR):
    """Clip triangles against the plane ``depth = near`` (keep ``depth >= near``).

    Works in homogeneous coordinates ``h = (u d, v d, d)``, which are affine in model coordinates
    for a pinhole camera, so vertices behind the camera (mirrored ``u, v``) are handled exactly.
    A triangle with one vertex in front becomes one triangle, with two vertices in front two.
    Triangles with a non-finite coordinate are dropped.

    Parameters
    ----------
    uv : (T, 3, 2) float64
    depth : (T, 3) float64
    ids : (T,) int32
    near : float
        Depth of the clipping plane, > 0.

    Returns
    -------
    uv, depth, ids
        The clipped triangles (``depth >= near`` everywhere), in input order for the triangles
        that needed no clipping followed by the clipped pieces.
    """
    finite = np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(depth).all(axis=1)
    inside = depth >= near
    n_in = inside.sum(axis=1)
    keep = finite & (n_in == 3)
    out_uv, out_d, out_id = [uv[keep]], [depth[keep]], [ids[keep]]

    h_all = np.concatenate([uv * depth[..., None], depth[..., None]], axis=2)  # (T, 3, 3)
    rows = np.arange(3)

    def rolled(sel, first):
        # Roll each selected triangle so that vertex `first[i]` comes first (keeps the winding).
        idx = (first[:, None] + rows[None, :]) % 3
        return np.take_along_axis(h_all[sel], idx[:, :, None], axis=1), ids[sel]

    def cut(a, b):
        # Point on segment a-b (homogeneous) where depth == near.
        t = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
        return a + t[:, None] * (b - a)

    def emit(h):
        d = h[:, :, 2]
        out_uv.append(h[:, :, :2] / d[..., None])
        out_d.append(d)

    # One vertex in front: the triangle (a, ab, ac).
    sel = finite & (n_in == 1)
    if sel.any():
        first = np.argmax(inside[sel], axis=1)
        h, tid = rolled(sel, first)
        a, b, c = h[:, 0], h[:, 1], h[:, 2]
        emit(np.stack([a, cut(a, b), cut(a, c)], axis=1))
        out_id.append(tid)
    # Two vertices in front: the quad (a, b, bc, ca) as two triangles.
    sel = finite & (n_in == 2)
    if sel.any():
        first = (np.argmin(inside[sel], axis=1) + 1) % 3  # the vertex after the one behind
        h, tid = rolled(sel, first)
        a, b, c = h[:, 0], h[:, 1], h[:, 2]
        bc, ca = cut(b, c), cut(a, c)
        emit(np.stack([a, b, bc], axis=1))
        emit(np.stack([a, bc, ca], axis=1))
        out_id.extend([tid, tid])
    return np.concatenate(out_uv), np.concatenate(out_d), np.concatenate(out_id).astype(np.int32)


def _prepare(uv, depth, ids, shape, perspective, near):
    uv, depth, ids = _check_inputs(uv, depth, ids)
    shape = _check_shape(shape)
    if perspective:
        if not near > 0:
            raise ParameterError(f"near must be > 0, got {near!r}")
        uv, depth, ids = clip_near(uv, depth, ids, near)
    else:
        finite = np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(depth).all(axis=1)
        uv, depth, ids = uv[finite], depth[finite], ids[finite]
    return np.ascontiguousarray(uv), np.ascontiguousarray(depth), ids, shape


# --------------------------------------------------------------------------------------------
# numba kernel
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _edge_setup(ax, ay, bx, by):
    """Canonical form of the directed edge a->b: origin, direction, sign and top-left ownership."""
    if ax < bx or (ax == bx and ay < by):
        ox, oy, dx, dy, sgn = ax, ay, bx - ax, by - ay, 1.0
    else:
        ox, oy, dx, dy, sgn = bx, by, ax - bx, ay - by, -1.0
    # Directed edge (triangle oriented so that the interior has positive edge functions, y down):
    # a "left" edge goes up the image (dy < 0), a "top" edge is horizontal going right.
    ddy, ddx = by - ay, bx - ax
    owns = ddy < 0.0 or (ddy == 0.0 and ddx > 0.0)
    return ox, oy, dx, dy, sgn, owns


@numba.njit(cache=True, nogil=True)
def _raster_kernel(uv, depth, ids, h, w, face_id, zbuf, counts, perspective, count_only):
    for t in range(uv.shape[0]):
        x0, y0 = uv[t, 0, 0], uv[t, 0, 1]
        x1, y1 = uv[t, 1, 0], uv[t, 1, 1]
        x2, y2 = uv[t, 2, 0], uv[t, 2, 1]
        d0, d1, d2 = depth[t, 0], depth[t, 1], depth[t, 2]
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if not (area > 0.0 or area < 0.0):  # zero area (edge-on) or NaN
            continue
        if area < 0.0:  # orient so that the interior has positive edge functions
            x1, y1, x2, y2 = x2, y2, x1, y1
            d1, d2 = d2, d1
            area = -area
        fxmin = max(0.0, np.ceil(min(x0, x1, x2)))
        fxmax = min(w - 1.0, np.floor(max(x0, x1, x2)))
        fymin = max(0.0, np.ceil(min(y0, y1, y2)))
        fymax = min(h - 1.0, np.floor(max(y0, y1, y2)))
        if fxmin > fxmax or fymin > fymax:
            continue
        ymin, ymax = int(fymin), int(fymax)
        # Edge i is opposite vertex i: e0 = 1->2, e1 = 2->0, e2 = 0->1.
        o0x, o0y, e0x, e0y, s0, w0own = _edge_setup(x1, y1, x2, y2)
        o1x, o1y, e1x, e1y, s1, w1own = _edge_setup(x2, y2, x0, y0)
        o2x, o2y, e2x, e2y, s2, w2own = _edge_setup(x0, y0, x1, y1)
        if perspective:
            a0, a1, a2 = 1.0 / d0, 1.0 / d1, 1.0 / d2
        else:
            a0, a1, a2 = d0, d1, d2
        tid = ids[t]
        n = 0
        for y in range(ymin, ymax + 1):
            py = float(y)
            # Span of this row inside the triangle, widened by a pixel so that rounding can only
            # add candidates; the exact edge tests below decide (same result as the full box).
            xl, xr = fxmin, fxmax
            empty = False
            for ox_, oy_, ex_, ey_, s_ in ((o0x, o0y, e0x, e0y, s0), (o1x, o1y, e1x, e1y, s1),
                                           (o2x, o2y, e2x, e2y, s2)):
                a_ = s_ * (ex_ * (py - oy_) + ey_ * ox_)
                b_ = -s_ * ey_
                if b_ > 0.0:
                    xl = max(xl, -a_ / b_ - 1.0)
                elif b_ < 0.0:
                    xr = min(xr, -a_ / b_ + 1.0)
                elif a_ < 0.0:
                    empty = True
            if empty or not xl <= xr:
                continue
            for x in range(int(np.ceil(xl)), int(np.floor(xr)) + 1):
                px = float(x)
                l0 = s0 * (e0x * (py - o0y) - e0y * (px - o0x))
                if l0 < 0.0 or (l0 == 0.0 and not w0own):
                    continue
                l1 = s1 * (e1x * (py - o1y) - e1y * (px - o1x))
                if l1 < 0.0 or (l1 == 0.0 and not w1own):
                    continue
                l2 = s2 * (e2x * (py - o2y) - e2y * (px - o2x))
                if l2 < 0.0 or (l2 == 0.0 and not w2own):
                    continue
                n += 1
                if count_only:
                    continue
                v = (l0 * a0 + l1 * a1 + l2 * a2) / area
                d = np.float32(1.0 / v) if perspective else np.float32(v)
                if d < zbuf[y, x]:
                    zbuf[y, x] = d
                    face_id[y, x] = tid
        counts[t] = n


def _new_buffers(shape):
    return np.full(shape, -1, np.int32), np.full(shape, np.inf, np.float32)


def rasterize_triangles(
    uv: np.ndarray,
    depth: np.ndarray,
    ids: np.ndarray,
    shape: tuple[int, int],
    *,
    perspective: bool = True,
    near: float = DEFAULT_NEAR,
) -> ZBuffer:
    """Rasterise triangles into a z-buffer (numba kernel).

    Parameters
    ----------
    uv : (T, 3, 2) float
        Vertex pixel coordinates (x = column, y = row, pixel centres at integers).
    depth : (T, 3) float
        Vertex depths (camera: ``Cz - Z``; nearer = smaller).
    ids : (T,) int
        Id written for each triangle (e.g. its face id); must fit in int32.
    shape : (H, W)
        Tile size.
    perspective : bool
        True (pinhole camera): interpolate ``1 / depth`` linearly in screen space and clip at
        ``depth = near``. False (orthographic, e.g. the sun's shadow map): interpolate depth
        linearly, no clipping.
    near : float
        Near clipping depth for ``perspective=True``.

    Returns
    -------
    ZBuffer
        ``face_id`` (-1 = background) and ``depth`` (+inf = background) of the nearest triangle
        at every pixel centre. Where two triangles have exactly the same float32 depth the one
        given first wins.

    Raises
    ------
    ParameterError
        On arrays of the wrong shape or a non-positive tile size.
    """
    uv, depth, ids, shape = _prepare(uv, depth, ids, shape, perspective, near)
    face_id, zbuf = _new_buffers(shape)
    counts = np.zeros(len(uv), np.int64)
    _raster_kernel(uv, depth, ids, shape[0], shape[1], face_id, zbuf, counts, bool(perspective),
                   False)
    return ZBuffer(face_id=face_id, depth=zbuf)


def coverage_counts(
    uv: np.ndarray,
    ids: np.ndarray,
    shape: tuple[int, int],
    n: int | None = None,
    *,
    near: float = DEFAULT_NEAR,
    depth: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels of the tile each id would cover if nothing occluded it.

    The per-triangle pixel counts of the same fill rule as :func:`rasterize_triangles` summed by
    id; the triangles of one planar face do not overlap, so this is the face's unoccluded
    in-tile pixel count (the denominator of a visible fraction).

    Parameters
    ----------
    uv : (T, 3, 2) float
    ids : (T,) int, >= 0
    shape : (H, W)
    n : int, optional
        Length of the result (default ``ids.max() + 1``).
    near : float
        Near clipping depth, used when ``depth`` is given.
    depth : (T, 3) float, optional
        Vertex depths; when given, triangles are clipped at ``near`` first.

    Returns
    -------
    (n,) int64
    """
    uv = np.asarray(uv, np.float64)
    d = np.ones(uv.shape[:2]) if depth is None else depth
    uv, d, ids, shape = _prepare(uv, d, ids, shape, depth is not None, near)
    if len(ids) and ids.min() < 0:
        raise ParameterError("coverage_counts needs ids >= 0")
    n = int(ids.max()) + 1 if n is None and len(ids) else int(n or 0)
    face_id, zbuf = _new_buffers((1, 1))  # not touched in count mode
    counts = np.zeros(len(uv), np.int64)
    _raster_kernel(uv, d, ids, shape[0], shape[1], face_id, zbuf, counts, True, True)
    return np.bincount(ids, weights=counts, minlength=n)[:n].astype(np.int64)


# --------------------------------------------------------------------------------------------
# plain numpy reference (for tests)
# --------------------------------------------------------------------------------------------

def _edge_setup_np(ax, ay, bx, by):
    if ax < bx or (ax == bx and ay < by):
        ox, oy, dx, dy, sgn = ax, ay, bx - ax, by - ay, 1.0
    else:
        ox, oy, dx, dy, sgn = bx, by, ax - bx, ay - by, -1.0
    ddy, ddx = by - ay, bx - ax
    return ox, oy, dx, dy, sgn, (ddy < 0.0 or (ddy == 0.0 and ddx > 0.0))


def rasterize_triangles_reference(
    uv: np.ndarray,
    depth: np.ndarray,
    ids: np.ndarray,
    shape: tuple[int, int],
    *,
    perspective: bool = True,
    near: float = DEFAULT_NEAR,
) -> ZBuffer:
    """Plain-numpy twin of :func:`rasterize_triangles` (one triangle at a time), for tests."""
    uv, depth, ids, shape = _prepare(uv, depth, ids, shape, perspective, near)
    face_id, zbuf = _new_buffers(shape)
    h, w = shape
    for t in range(len(uv)):
        (x0, y0), (x1, y1), (x2, y2) = (tuple(map(float, p)) for p in uv[t])
        d0, d1, d2 = map(float, depth[t])
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if not (area > 0.0 or area < 0.0):
            continue
        if area < 0.0:
            x1, y1, x2, y2 = x2, y2, x1, y1
            d1, d2 = d2, d1
            area = -area
        xmin = max(0.0, np.ceil(min(x0, x1, x2)))
        xmax = min(w - 1.0, np.floor(max(x0, x1, x2)))
        ymin = max(0.0, np.ceil(min(y0, y1, y2)))
        ymax = min(h - 1.0, np.floor(max(y0, y1, y2)))
        if xmin > xmax or ymin > ymax:
            continue
        px, py = np.meshgrid(np.arange(xmin, xmax + 1.0), np.arange(ymin, ymax + 1.0))
        inside = np.ones(px.shape, bool)
        lam = []
        for ax, ay, bx, by in ((x1, y1, x2, y2), (x2, y2, x0, y0), (x0, y0, x1, y1)):
            ox, oy, dx, dy, sgn, owns = _edge_setup_np(ax, ay, bx, by)
            l = sgn * (dx * (py - oy) - dy * (px - ox))
            inside &= (l > 0.0) | ((l == 0.0) & owns)
            lam.append(l)
        a = (1.0 / d0, 1.0 / d1, 1.0 / d2) if perspective else (d0, d1, d2)
        v = (lam[0] * a[0] + lam[1] * a[1] + lam[2] * a[2]) / area
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (1.0 / v if perspective else v).astype(np.float32)
        ys, xs = py.astype(np.intp), px.astype(np.intp)
        sub = zbuf[ys, xs]
        win = inside & (d < sub)
        zbuf[ys[win], xs[win]] = d[win]
        face_id[ys[win], xs[win]] = ids[t]
    return ZBuffer(face_id=face_id, depth=zbuf)


# --------------------------------------------------------------------------------------------
# model convenience
# --------------------------------------------------------------------------------------------

def render_zbuffer(model, camera, shape: tuple[int, int], *, near: float = DEFAULT_NEAR) -> ZBuffer:
    """Rasterise every face of a city model as seen by a camera.

    Parameters
    ----------
    model : CityModel
    camera : SimpleCamera (or anything with ``project(points) -> (uv, depth)``)
    shape : (H, W)

    Returns
    -------
    ZBuffer
        ``face_id`` holds :attr:`Face.id` values (-1 = no face), ``depth`` is ``Cz - Z``.
    """
    tris, ids = model.triangles()
    uv, d = camera.project(tris.reshape(-1, 3))
    return rasterize_triangles(uv.reshape(-1, 3, 2), d.reshape(-1, 3), ids, shape, near=near)
