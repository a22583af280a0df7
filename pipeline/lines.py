"""Line segments from line-support chains: local Hough transform, sub-pixel refit, fusion (II.B).

For every straight chain of :mod:`pipeline.tracking` the paper applies a *local* Hough transform:
coordinates centred on the chain, an angle range limited by the chain's retained direction codes,
the maximum vote, its voters, and the end points from the extreme voters, expressed back in image
coordinates. Neighbouring collinear segments are then fused into line sets, and short isolated
lines dropped (paper Figure 2): whatever is still shorter than ``min_length`` after fusion.

Chains are processed in batches of ~16k pixels (cache-sized temporaries), every chain of a batch
at once: their votes go into one concatenated accumulator (``bincount``), the per-chain maxima are
found with ``reduceat``; nothing loops over chains or pixels in Python.

Departures from the paper, and why:

* Angle range: the paper's range from the direction codes is 45 degrees wide. It is intersected
  with the chord of the chain (first to last pixel) widened by ``hough_chord_margin`` px, which a
  straight chain cannot violate; the angle step adapts to the chain's radius (one rho bin across
  the chain). Together this is 4-5 angle bins a chain (YorkUrban and the 4096 px bench tile)
  instead of ~50 at one degree, around the same maximum.
* Rho: votes are counted in windows of two adjacent rho bins, so a line lying on a bin boundary
  does not split its votes (which would let a slightly wrong angle win).
* Shortcut: a chain whose pixels all lie within the voter distance of its own least-squares line
  skips the accumulator - that line collects every vote (about 90% of the chains on YorkUrban).
* Sub-pixel refit (not in the paper): the Hough line is quantised to its bins; the segment is refit
  by total least squares on the voters at their sub-pixel edge positions (parabola fit of the
  gradient magnitude across the edge), weighted by gradient magnitude.
* Fusion: end points are found with a k-d tree (``cKDTree.query_pairs``), pairs are tested for
  direction, polarity (mean gradient direction), perpendicular offset and gap, and line sets are the
  connected components of the accepted pairs (the paper's "a line set can be combined"). A set is
  refit from the pooled second moments of all its voters (exact TLS of the union), and accepted
  only if its RMS residual stays small; otherwise its members stay separate, which stops chains of
  slightly bent pieces from fusing into a wrong long line.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .edges import EdgeMap, EdgeParams, detect_edges, subpixel_positions
from .errors import InputError
from .params import param
from .tracking import CODE_ANGLE_DEG, Chains, TrackingParams, extract_chains

__all__ = [
    "LineParams",
    "LineSegments",
    "LINE_PARAM_CLASSES",
    "detect_lines",
    "detect_edges",
    "hough_segments",
    "fuse_segments",
]


@dataclass(frozen=True)
class LineParams:
    """Parameters of the Hough, refit and fusion stage.

    Defaults were chosen on YorkUrban-dev (``bench/bench_lines.py`` measures them): pixel F at 2 px
    moved by less than 0.005 over fuse_gap 4..12, fuse_angle_deg 2..7, fuse_offset 1..2 and
    hough_chord_margin 1..2.5; min_length trades precision for recall (8: P .80 R .86,
    10: P .82 R .83, 14: P .85 R .79).
    """

    hough_rho_step: float = param(1.0, "rho bin size of the local Hough transform, px", gt=0.0,
                                  le=4.0)
    hough_margin_deg: float = param(5.0, "margin added on each side of the angle range given by "
                                         "the direction codes, degrees", ge=0.0, le=45.0)
    hough_chord_margin: float = param(1.5, "the line may deviate by this much (px) from the "
                                           "chain's chord at either end; limits the angle range",
                                      gt=0.0)
    hough_voter_distance: float = param(1.0, "a chain pixel votes for the maximum if it lies "
                                             "within this distance (px) of its line", gt=0.0)
    subpixel: bool = param(True, "refit on sub-pixel edge positions (parabola fit across the "
                                 "edge) instead of pixel centres")
    fuse: bool = param(True, "fuse neighbouring collinear segments (paper Figure 2)")
    fuse_gap: float = param(10.0, "largest end-point gap bridged by fusion, px", ge=0.0)
    fuse_angle_deg: float = param(4.0, "largest direction difference of fused segments, degrees",
                                  ge=0.0, le=45.0)
    fuse_offset: float = param(2.0, "largest perpendicular offset between fused segments, px",
                               ge=0.0)
    fuse_max_rms: float = param(1.0, "a fused line set is kept only if its voters' RMS "
                                     "distance from the refit line is at most this, px", gt=0.0)
    min_length: float = param(10.0, "segments shorter than this (px) after fusion are dropped",
                              ge=0.0)


LINE_PARAM_CLASSES = (EdgeParams, TrackingParams, LineParams)


@dataclass(frozen=True)
class LineSegments:
    """Detected line segments, image frame (x = column, y = row, pixel centres at integers).

    Attributes
    ----------
    p1, p2 : (N, 2) float64 ndarray
        End points, x, y.
    support : (N,) int32 ndarray
        Number of edge pixels that voted for the segment.
    contrast : (N,) float32 ndarray
        Mean gradient magnitude of the voters, grey levels per px.
    normal : (N, 2) float32 ndarray
        Mean unit gradient direction of the voters (points from dark to bright).
    """

    p1: np.ndarray
    p2: np.ndarray
    support: np.ndarray
    contrast: np.ndarray
    normal: np.ndarray

    def __len__(self) -> int:
        return len(self.p1)

    @property
    def length(self) -> np.ndarray:
        return np.hypot(*(self.p2 - self.p1).T)

    def as_array(self) -> np.ndarray:
        """(N, 4) float64 array x1, y1, x2, y2."""
        return np.hstack([self.p1, self.p2])

    @staticmethod
    def empty() -> "LineSegments":
        return LineSegments(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int32),
                            np.zeros(0, np.float32), np.zeros((0, 2), np.float32))


@dataclass(frozen=True)
class _Fitted:
    """Segments plus the pooled voter moments needed to refit unions of them (internal)."""

    segs: LineSegments
    w: np.ndarray      # (N,) sum of weights
    mean: np.ndarray   # (N, 2) weighted mean of voter positions
    cov: np.ndarray    # (N, 3) weighted central moments cxx, cxy, cyy (divided by w)


# 16-entry tables over the retained-code bit mask: centre angle of the line direction (deg, mod
# 180) of the direction-code sector. A single code c spans its 45-degree sector; two adjacent
# codes span the 45 degrees between their directions. Invalid masks fall back to the full range.
_CODE_CENTRE = np.zeros(16)
_CODE_HALF = np.full(16, 90.0)
for _m in range(1, 16):
    _cs = [c for c in range(4) if _m >> c & 1]
    if len(_cs) == 1:
        _CODE_CENTRE[_m], _CODE_HALF[_m] = CODE_ANGLE_DEG[_cs[0]], 22.5
    elif len(_cs) == 2 and sum(_cs) % 2 == 1:
        a, b = (float(CODE_ANGLE_DEG[c]) for c in _cs)
        if abs(a - b) > 90:  # {0 deg, 135 deg}: the sector between them wraps through 180
            a += 180.0
        _CODE_CENTRE[_m], _CODE_HALF[_m] = ((a + b) / 2) % 180.0, 22.5
del _m, _cs


def _cross(a, b):
    """z component of the cross product of rows of two (N, 2) arrays."""
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _tls(cxx, cxy, cyy):
    """Direction (unit, (N, 2)) and residual variance (smallest eigenvalue) of 2-D moments."""
    ang = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    tr = cxx + cyy
    disc = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    lam_min = np.maximum(0.5 * tr - disc, 0.0)
    return u, lam_min


#: Chains are processed in batches of about this many pixels: every temporary array then stays
#: cache-sized (a 16-Mpixel tile has ~0.5 M chain pixels, x ~7 angles, in ~20 such arrays), which
#: on a loaded machine is several times faster than one pass over all chains at once.
_BATCH_PIXELS = 1 << 14


def hough_segments(chains: Chains, edges: EdgeMap, line: LineParams = LineParams()) -> _Fitted:
    """Local Hough transform of every chain, voters, sub-pixel TLS refit and end points.

    Parameters
    ----------
    chains : Chains
        Straight line-support chains with retained direction codes.
    edges : EdgeMap
        Supplies gradients for sub-pixel positions, contrast and normals.
    line : LineParams

    Returns
    -------
    _Fitted
        One segment per chain that keeps at least two voters, in chain order.
    """
    n = len(chains)
    if n == 0:
        return _Fitted(LineSegments.empty(), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 3)))
    # batch boundaries (in chains) every ~_BATCH_PIXELS pixels
    cuts = np.searchsorted(chains.offsets, np.arange(_BATCH_PIXELS, chains.offsets[-1],
                                                     _BATCH_PIXELS))
    bounds = np.unique(np.concatenate([[0], cuts, [n]]))
    parts = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        o = chains.offsets[a:b + 1]
        sub = Chains(chains.xs[o[0]:o[-1]], chains.ys[o[0]:o[-1]], o - o[0], chains.codes[a:b])
        parts.append(_hough_batch(sub, edges, line))
    if len(parts) == 1:
        return parts[0]
    cat = np.concatenate
    return _Fitted(
        LineSegments(cat([p.segs.p1 for p in parts]), cat([p.segs.p2 for p in parts]),
                     cat([p.segs.support for p in parts]), cat([p.segs.contrast for p in parts]),
                     cat([p.segs.normal for p in parts])),
        cat([p.w for p in parts]), cat([p.mean for p in parts]), cat([p.cov for p in parts]))


def _hough_maxima(chains: Chains, dx: np.ndarray, dy: np.ndarray, line: LineParams):
    """Line (direction angle, signed offset from the chain centre) of each chain's Hough maximum.

    ``dx, dy`` are the chain pixels relative to their chain's centre (mean pixel).
    """
    n = len(chains)
    lens = chains.lengths
    cid = np.repeat(np.arange(n), lens)
    starts = chains.offsets[:-1]
    x = chains.xs.astype(np.float64)
    y = chains.ys.astype(np.float64)
    radius = np.sqrt(np.maximum.reduceat(dx * dx + dy * dy, starts)) + 1.0

    # Angle range of the line direction (radians): code sector (paper) intersected with the chord.
    rs = line.hough_rho_step
    centre = np.deg2rad(_CODE_CENTRE[chains.codes])
    half = np.deg2rad(_CODE_HALF[chains.codes] + line.hough_margin_deg)
    last = chains.offsets[1:] - 1
    ch_dx = x[last] - x[starts]
    ch_dy = y[last] - y[starts]
    chord = np.arctan2(ch_dy, ch_dx)
    ch_len = np.hypot(ch_dx, ch_dy)
    ch_half = np.arctan2(2.0 * line.hough_chord_margin, np.maximum(ch_len, 1.0))
    rel = (chord - centre + np.pi / 2) % np.pi - np.pi / 2  # chord relative to centre, mod pi
    lo = np.maximum(-half, rel - ch_half)
    hi = np.minimum(half, rel + ch_half)
    # Disjoint only when tolerated faults made the chain drift out of its code sector: the chord
    # is the stronger evidence then.
    bad = lo > hi
    lo = np.where(bad, rel - ch_half, lo) + centre
    hi = np.where(bad, rel + ch_half, hi) + centre
    step = np.arctan2(rs, radius)  # one rho bin across the chain's radius
    nk = np.floor((hi - lo) / step).astype(np.int64) + 1

    # Votes of every chain pixel at each of its chain's angles, as a (pixels, K) array. A chain
    # with fewer than K angles repeats its last one: the duplicate rows hold duplicate votes, so
    # the maximum (and the first cell reaching it) is unchanged, and no mask is needed.
    kmax = int(nk.max())
    kk = np.minimum(np.arange(kmax)[None, :], nk[:, None] - 1)
    phis = lo[:, None] + kk * step[:, None]
    cos_t = np.cos(phis).astype(np.float32)
    sin_t = np.sin(phis).astype(np.float32)
    dx32 = dx.astype(np.float32)[:, None]
    dy32 = dy.astype(np.float32)[:, None]
    rho = dy32 * cos_t[cid]
    rho -= dx32 * sin_t[cid]  # signed distance along the normal, chain-centred
    if rs != 1.0:
        rho *= np.float32(1.0 / rs)
    cell = np.floor(rho).astype(np.int64)
    del rho
    # The rho range actually hit (small: the angle range hugs the chain) sizes each accumulator;
    # one empty bin on either side keeps the angle rows apart for the two-bin window below.
    flat_starts = starts * kmax  # a chain's rows are contiguous in the flattened (P, K) array
    o = np.minimum.reduceat(cell.ravel(), flat_starts) - 1
    nr = np.maximum.reduceat(cell.ravel(), flat_starts) - o + 2
    size = kmax * nr
    base = np.zeros(n + 1, np.int64)
    np.cumsum(size, out=base[1:])
    row_off = base[:-1, None] + np.arange(kmax)[None, :] * nr[:, None] - o[:, None]
    cell += row_off[cid]
    acc = np.bincount(cell.ravel(), minlength=base[-1]).astype(np.int64)
    del cell
    acc[:-1] += acc[1:]  # window of two rho bins
    # Per-chain argmax in one reduceat: the count in the high bits, the reversed flat index in the
    # low 32 bits, so the maximum key is the largest count at its first cell.
    key = (acc << 32) | (0xFFFFFFFF - np.arange(base[-1], dtype=np.int64))
    best = (0xFFFFFFFF - (np.maximum.reduceat(key, base[:-1]) & 0xFFFFFFFF)) - base[:-1]
    phi_b = lo + np.minimum(best // nr, nk - 1) * step
    rho_b = ((best % nr) + o + 1.0) * rs  # the boundary between the two bins of the window

    return phi_b, rho_b


def _hough_batch(chains: Chains, edges: EdgeMap, line: LineParams) -> _Fitted:
    """:func:`hough_segments` on one batch of (non-empty) chains, all at once."""
    n = len(chains)
    lens = chains.lengths
    cid = np.repeat(np.arange(n), lens)
    starts = chains.offsets[:-1]
    x = chains.xs.astype(np.float64)
    y = chains.ys.astype(np.float64)
    cx = np.add.reduceat(x, starts) / lens
    cy = np.add.reduceat(y, starts) / lens
    dx = x - cx[cid]
    dy = y - cy[cid]

    # Shortcut (not in the paper, same result): when every pixel of a chain lies within the voter
    # distance of the chain's own least-squares line, that line collects every vote, so it is the
    # Hough maximum (up to the accumulator's quantisation) and all pixels are its voters. Most
    # direction-filtered chains are such; only the others go through the accumulator.
    u0, _ = _tls(np.bincount(cid, dx * dx, n) / lens, np.bincount(cid, dx * dy, n) / lens,
                 np.bincount(cid, dy * dy, n) / lens)
    res = np.abs(dx * u0[cid, 1] - dy * u0[cid, 0])
    hough = np.maximum.reduceat(res, starts) > line.hough_voter_distance
    phi_b = np.arctan2(u0[:, 1], u0[:, 0])
    rho_b = np.zeros(n)  # the least-squares line passes through the chain centre
    if hough.any():
        px = hough[cid]
        sub = Chains(chains.xs[px], chains.ys[px], np.concatenate([[0], np.cumsum(lens[hough])]),
                     chains.codes[hough])
        phi_b[hough], rho_b[hough] = _hough_maxima(sub, dx[px], dy[px], line)

    # Voters: pixels within hough_voter_distance of the winning line.
    d = dy * np.cos(phi_b[cid]) - dx * np.sin(phi_b[cid]) - rho_b[cid]
    vote = np.abs(d) <= line.hough_voter_distance
    vx, vy, vc = chains.xs[vote], chains.ys[vote], cid[vote]
    if line.subpixel:
        pos = subpixel_positions(edges, vx, vy)
    else:
        pos = np.column_stack([vx, vy]).astype(np.float64)
    fidx = vy.astype(np.int64) * edges.shape[1] + vx  # flat gathers beat 2-D fancy indexing
    gxv = edges.gx.ravel()[fidx].astype(np.float64)
    gyv = edges.gy.ravel()[fidx].astype(np.float64)
    mag = edges.magnitude.ravel()[fidx].astype(np.float64)
    wv = np.maximum(mag, 1e-12)
    nv = np.bincount(vc, minlength=n)
    keep = nv >= 2
    # voters are grouped by chain: chain c's are [vfirst[c], vfirst[c] + nv[c]); clipped so that
    # reduceat accepts them (chains without voters get garbage, and are not kept)
    vfirst = np.minimum(np.cumsum(nv) - nv, max(len(vc) - 1, 0))

    # Weighted moments per chain about the chain centre (small numbers, no cancellation).
    px = pos[:, 0] - cx[vc]
    py = pos[:, 1] - cy[vc]
    sw = np.bincount(vc, wv, n)
    sw_safe = np.where(sw > 0, sw, 1.0)
    mx = np.bincount(vc, wv * px, n) / sw_safe
    my = np.bincount(vc, wv * py, n) / sw_safe
    cxx = np.bincount(vc, wv * px * px, n) / sw_safe - mx * mx
    cxy = np.bincount(vc, wv * px * py, n) / sw_safe - mx * my
    cyy = np.bincount(vc, wv * py * py, n) / sw_safe - my * my
    u, _ = _tls(cxx, cxy, cyy)

    # End points: extreme projections of the voters on the refit line.
    t = (px - mx[vc]) * u[vc, 0] + (py - my[vc]) * u[vc, 1]
    if len(t) == 0:
        return _Fitted(LineSegments.empty(), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 3)))
    tmin = np.minimum.reduceat(t, vfirst)
    tmax = np.maximum.reduceat(t, vfirst)
    mean = np.column_stack([cx + mx, cy + my])
    p1 = mean + tmin[:, None] * u
    p2 = mean + tmax[:, None] * u

    contrast = np.bincount(vc, mag, n) / np.maximum(nv, 1)
    nx = np.bincount(vc, gxv / wv, n)
    ny = np.bincount(vc, gyv / wv, n)
    nn = np.maximum(np.hypot(nx, ny), 1e-12)
    segs = LineSegments(p1[keep], p2[keep], nv[keep].astype(np.int32),
                        contrast[keep].astype(np.float32),
                        np.column_stack([nx / nn, ny / nn])[keep].astype(np.float32))
    return _Fitted(segs, sw[keep], mean[keep], np.column_stack([cxx, cxy, cyy])[keep])


def fuse_segments(fitted: _Fitted, line: LineParams = LineParams()) -> _Fitted:
    """Fuse neighbouring collinear segments into line sets and refit each set (paper Fig. 2).

    Parameters
    ----------
    fitted : _Fitted
        Output of :func:`hough_segments`.
    line : LineParams
        ``fuse_gap``, ``fuse_angle_deg``, ``fuse_offset`` and ``fuse_max_rms`` are used.

    Returns
    -------
    _Fitted
        One segment per accepted line set, plus the members of rejected sets unchanged.
    """
    s = fitted.segs
    n = len(s)
    if n < 2:
        return fitted
    d = s.p2 - s.p1
    ln = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    u = d / ln[:, None]
    ends = np.vstack([s.p1, s.p2])
    pairs = cKDTree(ends).query_pairs(max(line.fuse_gap, 1e-9), output_type="ndarray")
    if len(pairs) == 0:
        return fitted
    i, j = pairs[:, 0], pairs[:, 1]
    a, b = i % n, j % n
    ok = a != b
    cos_tol = math.cos(math.radians(line.fuse_angle_deg))
    ok &= np.abs(np.einsum("ij,ij->i", u[a], u[b])) >= cos_tol
    ok &= np.einsum("ij,ij->i", s.normal[a].astype(np.float64), s.normal[b]) > 0  # same polarity
    # perpendicular distance of each involved end point from the other segment's line
    da = np.abs(_cross(u[a], ends[j] - fitted.mean[a]))
    db = np.abs(_cross(u[b], ends[i] - fitted.mean[b]))
    ok &= (da <= line.fuse_offset) & (db <= line.fuse_offset)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return fitted
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    ng, grp = connected_components(graph, directed=False)
    if ng == n:
        return fitted

    gw, gm, gcov = _pool(fitted, grp, ng)
    _, lam = _tls(gcov[:, 0], gcov[:, 1], gcov[:, 2])
    size = np.bincount(grp, minlength=ng)
    good = (np.sqrt(lam) <= line.fuse_max_rms) | (size == 1)
    # members of rejected sets stay on their own: give each its own group again
    solo = ~good[grp]
    grp = np.where(solo, ng + np.arange(n), grp)
    grp = np.unique(grp, return_inverse=True)[1]
    ng = grp.max() + 1
    return _merge_groups(fitted, grp, ng)


def _pool(fitted: _Fitted, grp: np.ndarray, ng: int):
    """Weight, mean and central second moments of the union of each group's voters.

    Exact (parallel-axis theorem): the moments of a union are the weighted members' moments
    shifted to the union's mean.
    """
    w = fitted.w
    gw = np.bincount(grp, w, ng)
    gm = np.column_stack([np.bincount(grp, w * fitted.mean[:, 0], ng),
                          np.bincount(grp, w * fitted.mean[:, 1], ng)]) / gw[:, None]
    off = fitted.mean - gm[grp]
    cov = np.column_stack([
        np.bincount(grp, w * (fitted.cov[:, 0] + off[:, 0] ** 2), ng),
        np.bincount(grp, w * (fitted.cov[:, 1] + off[:, 0] * off[:, 1]), ng),
        np.bincount(grp, w * (fitted.cov[:, 2] + off[:, 1] ** 2), ng),
    ]) / gw[:, None]
    return gw, gm, cov


def _merge_groups(fitted: _Fitted, grp: np.ndarray, ng: int) -> _Fitted:
    """Refit every group of segments from pooled moments; end points from members' end points."""
    s = fitted.segs
    gw, gm, cov = _pool(fitted, grp, ng)
    u, _ = _tls(cov[:, 0], cov[:, 1], cov[:, 2])
    t1 = np.einsum("ij,ij->i", s.p1 - gm[grp], u[grp])
    t2 = np.einsum("ij,ij->i", s.p2 - gm[grp], u[grp])
    tmin = np.full(ng, np.inf)
    tmax = np.full(ng, -np.inf)
    np.minimum.at(tmin, grp, np.minimum(t1, t2))
    np.maximum.at(tmax, grp, np.maximum(t1, t2))
    support = np.bincount(grp, s.support, ng)
    contrast = np.bincount(grp, s.contrast.astype(np.float64) * s.support, ng) / support
    nrm = np.column_stack([np.bincount(grp, s.normal[:, 0].astype(np.float64) * s.support, ng),
                           np.bincount(grp, s.normal[:, 1].astype(np.float64) * s.support, ng)])
    nrm /= np.maximum(np.hypot(nrm[:, 0], nrm[:, 1]), 1e-12)[:, None]
    segs = LineSegments(gm + tmin[:, None] * u, gm + tmax[:, None] * u,
                        support.astype(np.int32), contrast.astype(np.float32),
                        nrm.astype(np.float32))
    return _Fitted(segs, gw, gm, cov)


def _select(fitted: _Fitted, keep: np.ndarray) -> LineSegments:
    s = fitted.segs
    return LineSegments(s.p1[keep], s.p2[keep], s.support[keep], s.contrast[keep], s.normal[keep])


def detect_lines(
    intensity: np.ndarray,
    edge: EdgeParams = EdgeParams(),
    tracking: TrackingParams = TrackingParams(),
    line: LineParams = LineParams(),
    timings: dict | None = None,
    *,
    edge_map: EdgeMap | None = None,
) -> LineSegments:
    """Detect straight line segments in an intensity image (paper II.A and II.B).

    Parameters
    ----------
    intensity : (H, W) array_like
        Grey levels, nominally on a 0..255 scale, float (stretch 16-bit tiles before).
    edge, tracking, line : EdgeParams, TrackingParams, LineParams
        Stage parameters.
    timings : dict, optional
        Receives ``"edges"`` and ``"lines"`` in milliseconds.
    edge_map : EdgeMap, optional
        The result of ``detect_edges(intensity, edge)`` if the caller already has it (the
        matcher does): it is used instead of detecting the edges again (``edge`` is then unused).

    Returns
    -------
    LineSegments

    Raises
    ------
    InputError
        On a non-2-D, too small or non-finite image, or an ``edge_map`` of another shape.
    """
    t0 = time.perf_counter()
    if edge_map is None:
        em = detect_edges(intensity, edge)
    else:
        shape = np.shape(intensity)
        if tuple(edge_map.shape) != tuple(shape):
            raise InputError(f"edge_map has shape {edge_map.shape}, the image {shape}")
        em = edge_map
    t1 = time.perf_counter()
    chains = extract_chains(em.mask, em.labels, tracking)
    fitted = hough_segments(chains, em, line)
    if line.fuse:
        fitted = fuse_segments(fitted, line)
    segs = _select(fitted, fitted.segs.length >= line.min_length)
    t2 = time.perf_counter()
    if timings is not None:
        timings["edges"] = (t1 - t0) * 1e3
        timings["lines"] = (t2 - t1) * 1e3
    return segs
