"""Line segments from line-support chains: local Hough transform, sub-pixel refit, fusion (II.B).

For every straight chain of :mod:`pipeline.tracking` the paper applies a *local* Hough transform:
coordinates centred on the chain, an angle range limited by the chain's retained direction codes,
the maximum vote, its voters, and the end points from the extreme voters, expressed back in image
coordinates. Neighbouring collinear segments are then fused into line sets, and short isolated
lines dropped (paper Figure 2): whatever is still shorter than ``min_length`` after fusion.

Implementation: the work per chain is small and sequential (a dense 4096^2 tile has ~100k
chains of ~10 pixels), so it runs in compiled kernels, one pass over the chains each:
:func:`_hough_kernel` (each chain's pixels sampled as :func:`pipeline.edges.sample_edges`
does -- sub-pixel position, gradient -- then centre, shortcut or accumulator, voters, refit),
and :func:`_fusion_kernel` / :func:`_fuse_kernel` for the fusion. The earlier numpy versions,
vectorised over batches of chains (``bincount`` accumulators, ``reduceat`` maxima, a k-d tree),
are kept as the references the tests compare against (``_hough_segments_numpy``,
``_fuse_segments_reference``); the results agree to rounding, in the same order.

Departures from the paper, and why:

* Angle range and step: the paper's range from the direction codes (45 degrees plus
  ``hough_margin_deg`` on each side) is intersected with a bound around the least-squares
  direction of the chain's pixels that the inlier line cannot leave (see ``_hough_maxima``);
  the step adapts to the chain (one rho bin across its radius, not finer than
  ``hough_min_step_deg``). That is ~10 angles a chain instead of ~50 at one degree.
* Rho: votes are counted in windows of two adjacent rho bins, so a line lying on a bin boundary
  does not split its votes (which would let a slightly wrong angle win).
* Shortcut: a chain whose pixels all lie within the voter distance of its own least-squares line
  skips the accumulator - that line collects every vote (about 90% of the chains on YorkUrban).
  For long chains whose angle step was capped, the voters are chosen again around the refit
  line and refit once more.
* Sub-pixel refit (not in the paper): the Hough line is quantised to its bins; the segment is refit
  by total least squares on the voters at their sub-pixel edge positions (parabola fit of the
  gradient magnitude across the edge), weighted by gradient magnitude.
* Voter distance: pixels sit on the integer lattice, so one often lies at exactly the voter
  distance from an axis-aligned line; such ties count as within it (``_LATTICE_SLACK``), rather
  than being left to last-bit rounding.
* Fusion: end points within ``fuse_gap`` of each other are found on a grid of cells (the
  reference: a k-d tree), pairs are tested for direction, polarity (mean gradient direction),
  perpendicular offset and gap, and line sets are the connected components of the accepted pairs
  (union-find; the paper's "a line set can be combined"). A set is
  refit from the pooled second moments of all its voters (exact TLS of the union), and accepted
  only if its RMS residual stays small; otherwise its members stay separate, which stops chains of
  slightly bent pieces from fusing into a wrong long line.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .edges import (_PREFETCH_AHEAD, EdgeMap, EdgeParams, _prefetch_pixel, _sample_pixel,
                    _subpixel_positions_numpy, detect_edges)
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
    moved by less than 0.005 over fuse_gap 7..12, fuse_angle_deg 2..7 and fuse_offset 1..2
    (fuse_gap 5: -0.005); min_length trades precision for recall (8: P .80 R .86,
    10: P .82 R .83, 14: P .85 R .79).
    """

    hough_rho_step: float = param(1.0, "rho bin size of the local Hough transform, px", gt=0.0,
                                  le=4.0)
    hough_margin_deg: float = param(5.0, "margin added on each side of the angle range given by "
                                         "the direction codes, degrees", ge=0.0, le=45.0)
    hough_min_step_deg: float = param(0.25, "finest angle step of the local Hough transform "
                                            "(the step is one rho bin across the chain's "
                                            "radius, but not finer), degrees", gt=0.0, le=10.0)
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

    @staticmethod
    def empty() -> "_Fitted":
        return _Fitted(LineSegments.empty(), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 3)))

    def take(self, keep: np.ndarray) -> "_Fitted":
        s = self.segs
        return _Fitted(LineSegments(s.p1[keep], s.p2[keep], s.support[keep], s.contrast[keep],
                                    s.normal[keep]), self.w[keep], self.mean[keep], self.cov[keep])

    @staticmethod
    def concat(parts: list) -> "_Fitted":
        if len(parts) == 1:
            return parts[0]
        cat = np.concatenate
        return _Fitted(
            LineSegments(*(cat([getattr(p.segs, f) for p in parts])
                           for f in ("p1", "p2", "support", "contrast", "normal"))),
            cat([p.w for p in parts]), cat([p.mean for p in parts]), cat([p.cov for p in parts]))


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


def _tls(cxx, cxy, cyy):
    """Direction (unit, (N, 2)) and residual variance (smallest eigenvalue) of 2-D moments."""
    ang = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    u = np.column_stack([np.cos(ang), np.sin(ang)])
    tr = cxx + cyy
    disc = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy**2, 0.0))
    lam_min = np.maximum(0.5 * tr - disc, 0.0)
    return u, lam_min


#: Pixels are on the integer lattice, so a pixel lies at exactly the voter distance from an
#: axis-aligned (or 45-degree) line quite often; rounding in the last bit (numpy's and the
#: compiled trigonometry differ there) would then decide whether it votes. Distances within
#: this slack (px) of the voter distance count as within it, in both implementations.
_LATTICE_SLACK = 1e-9

#: The numpy reference processes chains in batches of about this many pixels: every temporary
#: array then stays cache-sized (a 16-Mpixel tile has ~1 M chain pixels, x ~7 angles, in ~20
#: such arrays), several times faster than one pass over all chains at once.
_BATCH_PIXELS = 1 << 14


def hough_segments(chains: Chains, edges: EdgeMap, line: LineParams = LineParams()) -> _Fitted:
    """Local Hough transform of every chain, voters, sub-pixel TLS refit and end points.

    One compiled pass over the chains (:func:`_hough_kernel`), which first samples the
    sub-pixel position, gradient and magnitude of each chain's pixels (the numbers of
    :func:`sample_edges`) into chain-sized buffers.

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
        return _Fitted.empty()
    codes = np.asarray(chains.codes, np.int64) & 15
    xs, ys = chains.xs, chains.ys
    if xs.dtype != np.int32 or ys.dtype != np.int32:
        xs, ys = np.asarray(xs, np.int64), np.asarray(ys, np.int64)
    f = _hough_kernel(
        xs, ys, np.asarray(chains.offsets, np.int64), codes, edges.gx, edges.gy, edges.labels,
        bool(line.subpixel),
        np.deg2rad(_CODE_CENTRE), np.deg2rad(_CODE_HALF + line.hough_margin_deg),
        float(line.hough_rho_step), float(np.deg2rad(line.hough_min_step_deg)),
        float(line.hough_voter_distance) + _LATTICE_SLACK)
    p1, p2, support, contrast, normal, w, mean, cov, m = f  # the first m rows: kept chains
    segs = LineSegments(p1[:m], p2[:m], support[:m], contrast[:m], normal[:m])
    return _Fitted(segs, w[:m], mean[:m], cov[:m])


@numba.njit(cache=True, nogil=True, inline="always")
def _tls_dir(cxx, cxy, cyy):
    """Unit direction of the largest spread of 2-D central moments, as :func:`_tls`.

    ``theta = atan2(2 cxy, cxx - cyy) / 2`` by the half-angle formulas (square roots, no
    trigonometric call: this runs ~3 times per chain), each branch free of cancellation; the
    same (cos, sin) to a few ulp, signed zeros included (theta in (-pi/2, pi/2]).
    """
    c = cxx - cyy
    s2 = 2.0 * cxy
    r = math.sqrt(c * c + s2 * s2)
    if not r > 0:
        return 1.0, 0.0
    cc = c / r
    if cc >= 0:
        ct = math.sqrt(0.5 * (1.0 + cc))
        return ct, (s2 / r) / (2.0 * ct)
    st = math.copysign(math.sqrt(0.5 * (1.0 - cc)), s2)
    return (s2 / r) / (2.0 * st), st


@numba.njit(cache=True, nogil=True)
def _fit_chain(s, n, cx, cy, vote, pos, gxv, gyv, mag):
    """Weighted TLS refit of a chain (pixels ``s .. s+n``) on its voters.

    The same sums in the same order as the reference's ``bincount`` per chain. Returns
    scalars only (the caller writes its row): the direction, the mean, the voters' extent
    along the direction, their number, magnitude sum and normal sums, the weight sum and
    the central moments.

    A plain call that takes five arrays and returns scalars: numba counts the references of
    arrays with atomic operations, per array unpacked from a tuple and, in an inlined helper
    with loops, per use; the first form (a tuple of the eight output arrays unpacked here)
    spent half of the dense 4096^2 tile's Hough pass on them (96,000 chains: 118 -> 78 ms).
    """
    nv = 0
    sw = 0.0
    swx = 0.0
    swy = 0.0
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    smag = 0.0
    snx = 0.0
    sny = 0.0
    for i in range(n):
        if vote[i]:
            px = pos[s + i, 0] - cx
            py = pos[s + i, 1] - cy
            m = np.float64(mag[s + i])
            wv = max(m, 1e-12)
            sw += wv
            swx += wv * px
            swy += wv * py
            sxx += wv * px * px
            sxy += wv * px * py
            syy += wv * py * py
            smag += m
            snx += np.float64(gxv[s + i]) / wv
            sny += np.float64(gyv[s + i]) / wv
            nv += 1
    sws = sw if sw > 0 else 1.0
    mx = swx / sws
    my = swy / sws
    cxx = sxx / sws - mx * mx
    cxy = sxy / sws - mx * my
    cyy = syy / sws - my * my
    ux, uy = _tls_dir(cxx, cxy, cyy)
    tmin = np.inf
    tmax = -np.inf
    for i in range(n):
        if vote[i]:
            t = (pos[s + i, 0] - cx - mx) * ux + (pos[s + i, 1] - cy - my) * uy
            tmin = min(tmin, t)
            tmax = max(tmax, t)
    return ux, uy, cx + mx, cy + my, tmin, tmax, nv, smag, snx, sny, sw, cxx, cxy, cyy


@numba.njit(cache=True, nogil=True)
def _hough_max(dx, dy, n, centre, half, ls_angle, ls_res, rs, min_step, vd, cells, acc):
    """Local Hough maximum of one chain (see :func:`_hough_maxima`); (phi, rho, coarse, bufs).

    ``cells`` and ``acc`` are scratch buffers, grown (and returned) when too small.
    """
    r2 = 0.0
    for i in range(n):
        r2 = max(r2, dx[i] * dx[i] + dy[i] * dy[i])
    radius = math.sqrt(r2) + 1.0
    ls_half = math.atan2(4.0 * (ls_res + vd), 2.0 * radius)
    rel = (ls_angle - centre + math.pi / 2) % math.pi - math.pi / 2  # relative to the sector
    lo = max(-half, rel - ls_half)
    hi = min(half, rel + ls_half)
    if lo > hi:  # the faults made the chain leave its code sector: trust the pixels
        lo = rel - ls_half
        hi = rel + ls_half
    lo += centre
    hi += centre
    fine = math.atan2(rs, radius)
    step = max(fine, min_step)
    nk = np.int64(math.floor((hi - lo) / step)) + 1
    if len(cells) < nk * n:
        cells = np.empty(2 * nk * n, np.int64)
    inv = 1.0 / rs
    cmin = np.int64(1) << 62
    cmax = -cmin
    for k in range(nk):
        phi = lo + k * step
        ct = math.cos(phi)
        st = math.sin(phi)
        for i in range(n):
            cell = np.int64(math.floor((dy[i] * ct - dx[i] * st) * inv))
            cells[k * n + i] = cell
            cmin = min(cmin, cell)
            cmax = max(cmax, cell)
    # the rho range hit, with one empty bin on either side: the two-bin windows below then
    # never reach into the next angle's row
    o = cmin - 1
    nr = cmax - o + 2
    size = nk * nr
    if len(acc) < size:
        acc = np.empty(2 * size, np.int64)
    acc[:size] = 0
    for k in range(nk):
        for i in range(n):
            acc[k * nr + cells[k * n + i] - o] += 1
    best = 0
    best_v = -1
    for j in range(size):  # window of two rho bins; the first largest wins
        v = acc[j] + (acc[j + 1] if j + 1 < size else 0)
        if v > best_v:
            best_v = v
            best = j
    phi_b = lo + (best // nr) * step
    rho_b = ((best % nr) + o + 1.0) * rs  # the boundary between the two bins of the window
    return phi_b, rho_b, step > fine, cells, acc


@numba.njit(cache=True, nogil=True)
def _hough_kernel(xs, ys, offsets, codes, gx, gy, labels, subpixel, centre_rad, half_rad, rs,
                  min_step, vd):
    """Every chain: centre, least-squares shortcut or local Hough maximum, voters, refit.

    The kept chains' rows are written in order at the front of the outputs; returns them and
    their number. Each chain's pixels are first sampled as :func:`pipeline.edges.sample_edges`
    does (the same numbers, into chain-sized buffers that stay in cache, with the same
    prefetching ahead), instead of reading them from a 40 MB array written by a separate pass.
    """
    nc = len(offsets) - 1
    p1 = np.zeros((nc, 2))
    p2 = np.zeros((nc, 2))
    support = np.zeros(nc, np.int32)
    contrast = np.zeros(nc, np.float32)
    normal = np.zeros((nc, 2), np.float32)
    wsum = np.zeros(nc)
    mean = np.zeros((nc, 2))
    cov = np.zeros((nc, 3))
    m = 0  # rows written (kept chains)
    longest = 0
    for c in range(nc):
        longest = max(longest, offsets[c + 1] - offsets[c])
    dx = np.empty(longest)
    dy = np.empty(longest)
    vote = np.empty(longest, np.bool_)
    pos = np.empty((longest, 2))
    gxv = np.empty(longest, np.float32)
    gyv = np.empty(longest, np.float32)
    mag = np.empty(longest, np.float32)
    h, w = gx.shape
    npx = len(xs)
    cells = np.empty(1024, np.int64)
    acc = np.empty(1024, np.int64)
    for c in range(nc):
        s = offsets[c]
        n = offsets[c + 1] - s
        if n == 0:
            continue
        for i in range(n):  # sample_edges' numbers (pipeline.edges._sample_kernel)
            j = s + i + _PREFETCH_AHEAD
            if j < npx and h > 2:
                _prefetch_pixel(gx, gy, labels, np.int64(xs[j]), np.int64(ys[j]), h, w)
            a, b, m0, px_, py_ = _sample_pixel(gx, gy, labels, np.int64(xs[s + i]),
                                               np.int64(ys[s + i]), subpixel, h, w)
            gxv[i] = a
            gyv[i] = b
            mag[i] = m0
            pos[i, 0] = px_
            pos[i, 1] = py_
        # 1. the chain centre as origin (paper step 1)
        sx = 0.0
        sy = 0.0
        for i in range(n):
            sx += xs[s + i]
            sy += ys[s + i]
        cx = sx / n
        cy = sy / n
        sxx = 0.0
        sxy = 0.0
        syy = 0.0
        for i in range(n):
            dx[i] = xs[s + i] - cx
            dy[i] = ys[s + i] - cy
            sxx += dx[i] * dx[i]
            sxy += dx[i] * dy[i]
            syy += dy[i] * dy[i]
        ux, uy = _tls_dir(sxx / n, sxy / n, syy / n)
        res = 0.0
        for i in range(n):
            res = max(res, abs(dx[i] * uy - dy[i] * ux))
        # 2.-3. shortcut or local Hough maximum (see hough_segments' module notes)
        coarse = False
        if res > vd:
            phi, rho, coarse, cells, acc = _hough_max(
                dx, dy, n, centre_rad[codes[c]], half_rad[codes[c]], math.atan2(uy, ux), res,
                rs, min_step, vd, cells, acc)
            ct = math.cos(phi)
            st = math.sin(phi)
            for i in range(n):
                vote[i] = abs(dy[i] * ct - dx[i] * st - rho) <= vd
        else:
            # the least-squares line (through the centre) holds every pixel within vd: all vote
            vote[:n] = True
        f = _fit_chain(0, n, cx, cy, vote, pos, gxv, gyv, mag)
        if coarse:
            # a capped angle step (long chains) leaves the far voters of the Hough line up to a
            # pixel off: choose the voters again around the refit line, and refit
            fx, fy, ox, oy = f[0], f[1], f[2] - cx, f[3] - cy
            for i in range(n):
                vote[i] = abs((dx[i] - ox) * fy - (dy[i] - oy) * fx) <= vd
            f = _fit_chain(0, n, cx, cy, vote, pos, gxv, gyv, mag)
        ux, uy, ex, ey, tmin, tmax, nv, smag, snx, sny, sw, cxx, cxy, cyy = f
        p1[m, 0] = ex + tmin * ux
        p1[m, 1] = ey + tmin * uy
        p2[m, 0] = ex + tmax * ux
        p2[m, 1] = ey + tmax * uy
        support[m] = nv
        contrast[m] = smag / max(nv, 1)
        nn = max(math.hypot(snx, sny), 1e-12)
        normal[m, 0] = snx / nn
        normal[m, 1] = sny / nn
        wsum[m] = sw
        mean[m, 0] = ex
        mean[m, 1] = ey
        cov[m, 0] = cxx
        cov[m, 1] = cxy
        cov[m, 2] = cyy
        m += nv >= 2  # rows of dropped chains are overwritten by the next kept one
    return p1, p2, support, contrast, normal, wsum, mean, cov, m


def _hough_segments_numpy(chains: Chains, edges: EdgeMap, line: LineParams = LineParams()
                          ) -> _Fitted:
    """Reference of :func:`hough_segments`: numpy, vectorised over batches of chains.

    Chains are processed in batches of ~16k pixels (cache-sized temporaries), every chain of a
    batch at once: their votes go into one concatenated accumulator (``bincount``), the
    per-chain maxima are found with ``reduceat``. Same rules as the kernel; the results agree
    to rounding (the trigonometric functions of numpy and of the compiled code may differ in
    the last bit), in the same chain order.
    """
    n = len(chains)
    if n == 0:
        return _Fitted.empty()
    # batch boundaries (in chains) every ~_BATCH_PIXELS pixels
    cuts = np.searchsorted(chains.offsets, np.arange(_BATCH_PIXELS, chains.offsets[-1],
                                                     _BATCH_PIXELS))
    bounds = np.unique(np.concatenate([[0], cuts, [n]]))
    parts, ids = [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        o = chains.offsets[a:b + 1]
        sub = Chains(chains.xs[o[0]:o[-1]], chains.ys[o[0]:o[-1]], o - o[0], chains.codes[a:b])
        fit, which = _hough_batch(sub, edges, line)
        parts.append(fit)
        ids.append(which + a)
    order = np.argsort(np.concatenate(ids), kind="stable")
    return _Fitted.concat(parts).take(order)


def _hough_maxima(chains: Chains, dx: np.ndarray, dy: np.ndarray, ls_angle: np.ndarray,
                  ls_res: np.ndarray, line: LineParams):
    """Line (direction angle, signed offset from the chain centre) of each chain's Hough maximum.

    ``dx, dy`` are the chain pixels relative to their chain's centre (mean pixel), the paper's
    step 1. The angle range is the one the retained direction codes allow (step 2), narrowed
    around the least-squares direction ``ls_angle`` of all the chain's pixels: a line within
    ``d`` px of the majority of pixels spanning half the chain's extent ``2 r`` is within
    ``atan(4 d / 2 r)`` of it, ``d`` being the largest residual ``ls_res`` plus the voter
    distance. Scanned in steps of one rho bin across the radius, not finer than
    ``hough_min_step_deg``.
    """
    n = len(chains)
    lens = chains.lengths
    cid = np.repeat(np.arange(n), lens)
    starts = chains.offsets[:-1]
    radius = np.sqrt(np.maximum.reduceat(dx * dx + dy * dy, starts)) + 1.0
    rs = line.hough_rho_step
    centre = np.deg2rad(_CODE_CENTRE[chains.codes])
    half = np.deg2rad(_CODE_HALF[chains.codes] + line.hough_margin_deg)
    ls_half = np.arctan2(4.0 * (ls_res + line.hough_voter_distance + _LATTICE_SLACK),
                         2.0 * radius)
    rel = (ls_angle - centre + np.pi / 2) % np.pi - np.pi / 2  # relative to the sector, mod pi
    lo = np.maximum(-half, rel - ls_half)
    hi = np.minimum(half, rel + ls_half)
    bad = lo > hi  # the faults made the chain leave its code sector: trust the pixels
    lo = np.where(bad, rel - ls_half, lo) + centre
    hi = np.where(bad, rel + ls_half, hi) + centre
    fine = np.arctan2(rs, radius)
    step = np.maximum(fine, np.deg2rad(line.hough_min_step_deg))
    nk = np.floor((hi - lo) / step).astype(np.int64) + 1

    # Table of cos/sin per (chain, angle) row; votes of every pixel at each angle of its chain.
    kbase = np.zeros(n + 1, np.int64)
    np.cumsum(nk, out=kbase[1:])
    kc = np.repeat(np.arange(n), nk)
    kidx = np.arange(kbase[-1]) - kbase[kc]
    phis = lo[kc] + kidx * step[kc]
    cos_t, sin_t = np.cos(phis), np.sin(phis)
    rep = nk[cid]
    first = np.zeros(len(dx) + 1, np.int64)
    np.cumsum(rep, out=first[1:])
    pix = np.repeat(np.arange(len(dx)), rep)
    row = np.arange(first[-1]) - np.repeat(first[:-1] - kbase[cid], rep)
    rho = dy[pix] * cos_t[row] - dx[pix] * sin_t[row]  # signed distance along the normal
    cell = np.floor(rho * (1.0 / rs)).astype(np.int64)
    # The rho range actually hit sizes each chain's accumulator; one empty bin on either side
    # keeps the angle rows apart for the two-bin window below. Votes are grouped by chain.
    vstart = first[starts]
    o = np.minimum.reduceat(cell, vstart) - 1
    nr = np.maximum.reduceat(cell, vstart) - o + 2
    base = np.zeros(n + 1, np.int64)
    np.cumsum(nk * nr, out=base[1:])
    cell += (base[kc] + kidx * nr[kc] - o[kc])[row]
    acc = np.bincount(cell, minlength=base[-1]).astype(np.int64)
    acc[:-1] += acc[1:]  # window of two rho bins
    # Per-chain argmax in one reduceat: the count in the high bits, the reversed flat index in the
    # low 32 bits, so the maximum key is the largest count at its first cell.
    key = (acc << 32) | (0xFFFFFFFF - np.arange(base[-1], dtype=np.int64))
    best = (0xFFFFFFFF - (np.maximum.reduceat(key, base[:-1]) & 0xFFFFFFFF)) - base[:-1]
    phi_b = lo + (best // nr) * step
    rho_b = ((best % nr) + o + 1.0) * rs  # the boundary between the two bins of the window
    return phi_b, rho_b, step > fine


def _hough_batch(chains: Chains, edges: EdgeMap, line: LineParams):
    """The reference on one batch of (non-empty) chains, all at once; (fit, chain of each row)."""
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

    # Shortcut (not in the paper; the same voters): when every pixel of a chain lies within the
    # voter distance of the chain's own least-squares line, that line collects every vote, so it
    # is the Hough maximum (up to the accumulator's quantisation) and all pixels are its voters.
    # Most direction-filtered chains are such; only the others go through the accumulator.
    u0, _ = _tls(np.bincount(cid, dx * dx, n) / lens, np.bincount(cid, dx * dy, n) / lens,
                 np.bincount(cid, dy * dy, n) / lens)
    res = np.maximum.reduceat(np.abs(dx * u0[cid, 1] - dy * u0[cid, 0]), starts)
    vd = line.hough_voter_distance + _LATTICE_SLACK
    hough = res > vd
    phi_b = np.arctan2(u0[:, 1], u0[:, 0])
    rho_b = np.zeros(n)  # the least-squares line passes through the chain centre
    coarse = np.zeros(n, bool)  # chains whose Hough angle step was capped
    if hough.any():
        px = hough[cid]
        phi_b[hough], rho_b[hough], coarse[hough] = _hough_maxima(
            chains.select(hough), dx[px], dy[px], phi_b[hough], res[hough], line)

    # Voters: pixels within hough_voter_distance of the winning line.
    d = dy * np.cos(phi_b[cid]) - dx * np.sin(phi_b[cid]) - rho_b[cid]
    vote = np.abs(d) <= vd
    u, mean, keep, fit = _fit_voters(chains, edges, cid, cx, cy, vote, line.subpixel)
    if not coarse.any():
        return fit, np.flatnonzero(keep)
    # A capped angle step (long chains) leaves the far voters of the Hough line up to a pixel
    # off: those chains choose their voters again around the refit line, and are refit.
    d = (dx - (mean[cid, 0] - cx[cid])) * u[cid, 1] - (dy - (mean[cid, 1] - cy[cid])) * u[cid, 0]
    px = coarse[cid]
    sub = chains.select(coarse)
    sub_cid = np.repeat(np.arange(len(sub)), sub.lengths)
    _, _, keep2, fit2 = _fit_voters(sub, edges, sub_cid, cx[coarse], cy[coarse],
                                    np.abs(d[px]) <= vd, line.subpixel)
    ids = np.concatenate([np.flatnonzero(keep & ~coarse), np.flatnonzero(coarse)[keep2]])
    return _Fitted.concat([fit.take(~coarse[keep]), fit2]), ids  # fit's rows: the kept chains


def _fit_voters(chains, edges, cid, cx, cy, vote, subpixel):
    """Weighted TLS refit of each chain on its voters.

    Returns the direction (n, 2) and mean (n, 2) of every chain, the mask of chains kept (at
    least two voters) and their _Fitted.
    """
    n = len(chains)
    vx, vy, vc = chains.xs[vote], chains.ys[vote], cid[vote]
    if len(vc) == 0:
        return (np.tile([1.0, 0.0], (n, 1)), np.column_stack([cx, cy]), np.zeros(n, bool),
                _Fitted.empty())
    if subpixel:
        pos = _subpixel_positions_numpy(edges, vx, vy)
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
    vfirst = np.minimum(np.cumsum(nv) - nv, len(vc) - 1)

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
    return u, mean, keep, _Fitted(segs, sw[keep], mean[keep],
                                  np.column_stack([cxx, cxy, cyy])[keep])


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
    n = len(fitted.segs)
    if n < 2:
        return fitted
    ng, grp = _fusion_components(fitted, line)
    if ng == n:
        return fitted
    s = fitted.segs
    out = _fuse_kernel(s.p1, s.p2, s.support, s.contrast, s.normal, fitted.w, fitted.mean,
                       fitted.cov, grp, ng, float(line.fuse_max_rms))
    p1, p2, support, contrast, normal, gw, gm, gcov = out
    return _Fitted(LineSegments(p1, p2, support, contrast, normal), gw, gm, gcov)


def _fuse_segments_reference(fitted: _Fitted, line: LineParams = LineParams()) -> _Fitted:
    """Reference of :func:`fuse_segments` (k-d tree, scipy components, numpy pooling)."""
    n = len(fitted.segs)
    if n < 2:
        return fitted
    ng, grp = _fusion_components_reference(fitted, line)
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


@numba.njit(cache=True, nogil=True)
def _pool_kernel(w, mean, cov, grp, ng):
    """Compiled :func:`_pool`: the same sums, in the same (member) order."""
    gw = np.zeros(ng)
    gm = np.zeros((ng, 2))
    gc = np.zeros((ng, 3))
    for i in range(len(grp)):
        g = grp[i]
        gw[g] += w[i]
        gm[g, 0] += w[i] * mean[i, 0]
        gm[g, 1] += w[i] * mean[i, 1]
    for g in range(ng):
        gm[g, 0] /= gw[g]
        gm[g, 1] /= gw[g]
    for i in range(len(grp)):
        g = grp[i]
        ox = mean[i, 0] - gm[g, 0]
        oy = mean[i, 1] - gm[g, 1]
        gc[g, 0] += w[i] * (cov[i, 0] + ox * ox)
        gc[g, 1] += w[i] * (cov[i, 1] + ox * oy)
        gc[g, 2] += w[i] * (cov[i, 2] + oy * oy)
    for g in range(ng):
        gc[g, 0] /= gw[g]
        gc[g, 1] /= gw[g]
        gc[g, 2] /= gw[g]
    return gw, gm, gc


@numba.njit(cache=True, nogil=True)
def _fuse_kernel(p1, p2, support, contrast, normal, w, mean, cov, grp, ng, max_rms):
    """Accept or reject each line set by its pooled RMS residual, then refit the sets.

    The numbering of the result is the reference's ``np.unique`` of "set if accepted, else
    ``ng`` + own index": the accepted sets in their order, then the members of rejected sets
    (and nothing else changes) in segment order.
    """
    n = len(grp)
    _, _, gc = _pool_kernel(w, mean, cov, grp, ng)
    size = np.zeros(ng, np.int64)
    for i in range(n):
        size[grp[i]] += 1
    rank = np.full(ng, -1, np.int64)
    n_good = 0
    for g in range(ng):
        cxx = gc[g, 0]
        cxy = gc[g, 1]
        cyy = gc[g, 2]
        disc = math.sqrt(max(0.25 * (cxx - cyy) ** 2 + cxy ** 2, 0.0))
        lam = max(0.5 * (cxx + cyy) - disc, 0.0)
        if math.sqrt(lam) <= max_rms or size[g] == 1:
            rank[g] = n_good
            n_good += 1
    new = np.empty(n, np.int64)
    m = n_good
    for i in range(n):
        if rank[grp[i]] >= 0:
            new[i] = rank[grp[i]]
        else:
            new[i] = m
            m += 1
    gw, gm, gcov = _pool_kernel(w, mean, cov, new, m)
    q1 = np.empty((m, 2))
    q2 = np.empty((m, 2))
    ux = np.empty(m)
    uy = np.empty(m)
    tmin = np.full(m, np.inf)
    tmax = np.full(m, -np.inf)
    sup = np.zeros(m)
    con = np.zeros(m)
    nrm = np.zeros((m, 2))
    for g in range(m):
        ux[g], uy[g] = _tls_dir(gcov[g, 0], gcov[g, 1], gcov[g, 2])
    for i in range(n):
        g = new[i]
        t1 = (p1[i, 0] - gm[g, 0]) * ux[g] + (p1[i, 1] - gm[g, 1]) * uy[g]
        t2 = (p2[i, 0] - gm[g, 0]) * ux[g] + (p2[i, 1] - gm[g, 1]) * uy[g]
        tmin[g] = min(tmin[g], min(t1, t2))
        tmax[g] = max(tmax[g], max(t1, t2))
        sp = np.float64(support[i])
        sup[g] += sp
        con[g] += np.float64(contrast[i]) * sp
        nrm[g, 0] += np.float64(normal[i, 0]) * sp
        nrm[g, 1] += np.float64(normal[i, 1]) * sp
    out_sup = np.empty(m, np.int32)
    out_con = np.empty(m, np.float32)
    out_nrm = np.empty((m, 2), np.float32)
    for g in range(m):
        q1[g, 0] = gm[g, 0] + tmin[g] * ux[g]
        q1[g, 1] = gm[g, 1] + tmin[g] * uy[g]
        q2[g, 0] = gm[g, 0] + tmax[g] * ux[g]
        q2[g, 1] = gm[g, 1] + tmax[g] * uy[g]
        out_sup[g] = np.int32(sup[g])
        out_con[g] = con[g] / sup[g]
        nn = max(math.hypot(nrm[g, 0], nrm[g, 1]), 1e-12)
        out_nrm[g, 0] = nrm[g, 0] / nn
        out_nrm[g, 1] = nrm[g, 1] / nn
    return q1, q2, out_sup, out_con, out_nrm, gw, gm, gcov


def _fusion_components(fitted: _Fitted, line: LineParams) -> tuple[int, np.ndarray]:
    """Line sets: connected components of the segment pairs that pass the fusion tests.

    Returns the number of sets and the set of each segment, numbered in the order of their
    first member (as ``scipy.sparse.csgraph.connected_components`` numbers them, which
    :func:`_fusion_components_reference` uses).
    """
    s = fitted.segs
    # column by column (the same float64 operations as on the (N, 2) arrays), and the
    # normals and means as strided views: no copies of 2-column arrays to make them contiguous
    dx = s.p2[:, 0] - s.p1[:, 0]
    dy = s.p2[:, 1] - s.p1[:, 1]
    ln = np.maximum(np.hypot(dx, dy), 1e-12)
    grp = _fusion_kernel(
        np.concatenate((s.p1[:, 0], s.p2[:, 0])), np.concatenate((s.p1[:, 1], s.p2[:, 1])),
        dx / ln, dy / ln, s.normal[:, 0], s.normal[:, 1], fitted.mean[:, 0], fitted.mean[:, 1],
        max(float(line.fuse_gap), 1e-9), math.cos(math.radians(line.fuse_angle_deg)),
        float(line.fuse_offset))
    return int(grp.max()) + 1, grp


@numba.njit(cache=True, nogil=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@numba.njit(cache=True, nogil=True, inline="always")
def _fuse_pairs(qi, q0, q1, sx, sy, sd, seg, parent, r2, cos_tol, max_off):
    """The fusion tests of end ``qi`` against the ends ``q0 .. q1`` (cell order), and the
    union of the segments of every pair that passes (see :func:`_fusion_kernel`)."""
    xi = sx[qi]
    yi = sy[qi]
    uxa = sd[qi, 0]
    uya = sd[qi, 1]
    a = seg[qi]
    for qj in range(q0, q1):
        ddx = xi - sx[qj]
        ddy = yi - sy[qj]
        # near and parallel, in one (rarely taken, so well predicted) branch
        near = ddx * ddx + ddy * ddy <= r2
        para = abs(uxa * sd[qj, 0] + uya * sd[qj, 1]) >= cos_tol
        if not (near & para):
            continue
        b = seg[qj]
        if a == b:
            continue
        uxb = sd[qj, 0]
        uyb = sd[qj, 1]
        pol = (np.float32(sd[qi, 4]) * np.float32(sd[qj, 4])
               + np.float32(sd[qi, 5]) * np.float32(sd[qj, 5]))
        if not pol > 0:  # same polarity
            continue
        # perpendicular distance of each end from the other segment's line
        da = abs(uxa * (sy[qj] - sd[qi, 3]) - uya * (sx[qj] - sd[qi, 2]))
        db = abs(uxb * (yi - sd[qj, 3]) - uyb * (xi - sd[qj, 2]))
        if da <= max_off and db <= max_off:
            ra = _find(parent, a)
            rb = _find(parent, b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)


@numba.njit(cache=True, nogil=True)
def _fusion_kernel(ex, ey, ux, uy, nx, ny, mx, my, r, cos_tol, max_off):
    """End-point pairs within ``r``, the reference's fusion tests, union-find components.

    The ends are sorted into a grid of cells no smaller than ``r``, so that an end's partners
    lie in its own or one of the 8 neighbouring cells; each unordered pair is visited once
    (its own cell forward, and 4 of the 8 neighbours). The tests are symmetric in the two
    ends, so the visiting order does not matter; they are the reference's, with the same
    arithmetic (the polarity product in float32, as numpy computes it for float32 normals).
    """
    m = len(ex)
    n = m // 2
    x0 = ex.min()
    y0 = ey.min()
    extent = max(ex.max() - x0, ey.max() - y0)
    cell = max(r, extent / 2048.0)  # >= r; at most ~2049^2 cells even for a tiny r
    ncx = np.int64(extent / cell) + 1
    ncy = ncx
    key = np.empty(m, np.int64)
    start = np.zeros(ncx * ncy + 1, np.int64)
    for i in range(m):
        k = np.int64((ey[i] - y0) / cell) * ncx + np.int64((ex[i] - x0) / cell)
        key[i] = k
        start[k + 1] += 1
    for k in range(ncx * ncy):
        start[k + 1] += start[k]
    # the ends in cell order, with their segment's data beside them (local reads below)
    fill = start[:-1].copy()
    sx = np.empty(m)
    sy = np.empty(m)
    # each end's segment data beside it, in cell order: the tests read memory in order
    sd = np.empty((m, 6))  # ux, uy, mx, my, nx, ny (the float32 normals exactly)
    seg = np.empty(m, np.int64)
    for i in range(m):
        q = fill[key[i]]
        fill[key[i]] = q + 1
        a = i if i < n else i - n
        sx[q] = ex[i]
        sy[q] = ey[i]
        sd[q, 0] = ux[a]
        sd[q, 1] = uy[a]
        sd[q, 2] = mx[a]
        sd[q, 3] = my[a]
        sd[q, 4] = nx[a]
        sd[q, 5] = ny[a]
        seg[q] = a
    parent = np.arange(n)
    r2 = r * r
    for cyy in range(ncy):
        for cxx in range(ncx):
            k0 = cyy * ncx + cxx
            if start[k0] == start[k0 + 1]:
                continue
            # The partner cells are consecutive in the row-major cell order: own cell (forward)
            # and east in one run, south-west, south and south-east in another; two loops an
            # end instead of five short ones (their exits are what mispredicts)
            e1 = start[k0 + 2] if cxx + 1 < ncx else start[k0 + 1]
            s2 = start[k0 + ncx - 1] if cxx > 0 else start[k0 + ncx]
            e2 = start[k0 + ncx + 2] if cxx + 1 < ncx else start[k0 + ncx + 1]
            south = cyy + 1 < ncy
            for qi in range(start[k0], start[k0 + 1]):
                _fuse_pairs(qi, qi + 1, e1, sx, sy, sd, seg, parent, r2, cos_tol, max_off)
                if south:
                    _fuse_pairs(qi, s2, e2, sx, sy, sd, seg, parent, r2, cos_tol, max_off)
    # number the components in the order of their first member
    grp = np.empty(n, np.int64)
    label = np.full(n, -1, np.int64)
    ng = 0
    for i in range(n):
        root = _find(parent, i)
        if label[root] < 0:
            label[root] = ng
            ng += 1
        grp[i] = label[root]
    return grp


def _fusion_components_reference(fitted: _Fitted, line: LineParams) -> tuple[int, np.ndarray]:
    """Reference of :func:`_fusion_components`: ``cKDTree.query_pairs`` and scipy components.

    Pairs are tested from the most selective and cheapest test on, keeping only the surviving
    pairs each time (most end points near each other belong to segments of other directions).
    """
    s = fitted.segs
    n = len(s)
    d = s.p2 - s.p1
    ln = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    u = d / ln[:, None]
    ends = np.vstack([s.p1, s.p2])
    pairs = cKDTree(ends).query_pairs(max(line.fuse_gap, 1e-9), output_type="ndarray")
    if len(pairs) == 0:
        return n, np.arange(n)
    i, j = pairs[:, 0], pairs[:, 1]
    a, b = i % n, j % n
    ux, uy = u[:, 0], u[:, 1]
    cos_tol = math.cos(math.radians(line.fuse_angle_deg))
    ok = (np.abs(ux[a] * ux[b] + uy[a] * uy[b]) >= cos_tol) & (a != b)
    i, j, a, b = i[ok], j[ok], a[ok], b[ok]
    nx, ny = s.normal[:, 0], s.normal[:, 1]
    ok = nx[a] * nx[b] + ny[a] * ny[b] > 0  # same polarity
    i, j, a, b = i[ok], j[ok], a[ok], b[ok]
    ex, ey = ends[:, 0], ends[:, 1]
    mx, my = fitted.mean[:, 0], fitted.mean[:, 1]
    da = np.abs(ux[a] * (ey[j] - my[a]) - uy[a] * (ex[j] - mx[a]))
    db = np.abs(ux[b] * (ey[i] - my[b]) - uy[b] * (ex[i] - mx[b]))
    ok = (da <= line.fuse_offset) & (db <= line.fuse_offset)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return n, np.arange(n)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    ng, grp = connected_components(graph, directed=False)
    return int(ng), grp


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
    chains = extract_chains(em.mask, em.labels, tracking, pixels=em.indices)
    fitted = hough_segments(chains, em, line)
    if line.fuse:
        fitted = fuse_segments(fitted, line)
    # only the segments are returned: their five arrays gathered by index (np.take), ~5x
    # faster than boolean-mask indexing of all eight _Fitted arrays (84k rows: 5 -> 1 ms)
    s = fitted.segs
    keep = np.flatnonzero(s.length >= line.min_length)
    segs = LineSegments(*(np.take(getattr(s, f), keep, axis=0)
                          for f in ("p1", "p2", "support", "contrast", "normal")))
    t2 = time.perf_counter()
    if timings is not None:
        timings["edges"] = (t1 - t0) * 1e3
        timings["lines"] = (t2 - t1) * 1e3
    return segs
