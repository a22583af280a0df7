"""Phase-similarity edge tracking and the fault-tolerant direction filter (paper II.A).

Two sequential pixel-by-pixel steps, each a numba kernel with a plain-Python reference that the
tests compare against:

1. :func:`track_edges` - 8-neighbour tracking of edge pixels whose phase label (0..7) is similar
   (circular label difference at most ``phase_tolerance``) to the current pixel's, producing ordered
   chains; chains shorter than ``min_chain_pixels`` are noise (paper "Tracking the edge"). Not in
   the paper: a closed chain (a roof outline) is rotated to start at its sharpest turn, so that
   its raster-order seed does not cut a side in two.
2. :func:`direction_filter` - the paper's Table 1 undirected chain codes between successive pixels
   with the fault counter ``C`` and a temporary buffer (paper steps 1-3), splitting chains where the
   direction really changes and dropping pieces shorter than ``min_line_pixels``.

Table 1 codes of a step (dx, dy)::

    (-1,-1) 0   (0,-1) 1   (1,-1) 2
    (-1, 0) 3              (1, 0) 3
    (-1, 1) 2   (0, 1) 1   (1, 1) 0

A digital straight line uses at most two codes, and only adjacent ones (a slanted line oscillates
between them, paper Figure 1): the filter *retains* the set of codes seen and counts a step whose
code would make that set invalid as a fault.

Departure from the paper, and why: the code test alone cannot split a chain that bends by 45
degrees (a horizontal run then a diagonal run uses the two adjacent codes {3, 0}, a valid set) nor a
gentle arc. A step is therefore also a fault when its pixel lies more than ``max_deviation`` px from
the total-least-squares line of the piece accepted so far (kept as running moments, O(1) a step).
Faults are tolerated exactly as the paper says: buffered, and flushed into the piece as soon as an
accepted step follows; after more than ``max_faults`` consecutive faults the buffer is abandoned,
the piece ends at its last accepted pixel and a new piece starts right after it (starting *at* it
would tie the corner pixel of the old direction to the new piece and tilt its first fit). A piece
too short to keep is retried from its second pixel: near a corner the first steps of a piece can
fix a wrong code set, and its pixels would otherwise be lost to the next side.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .params import param
from .scratch import scratch_array

__all__ = [
    "TrackingParams",
    "Chains",
    "track_edges",
    "direction_filter",
    "extract_chains",
    "track_reference",
    "direction_filter_reference",
    "DIRECTIONS",
    "CODE_ANGLE_DEG",
]

#: Step (dx, dy) of direction index k = 0..7, counter-clockwise on screen from +x.
DIRECTIONS = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]],
                      dtype=np.int64)
#: Line direction angle (degrees, image frame, y down, modulo 180) of each Table 1 code.
CODE_ANGLE_DEG = np.array([45.0, 90.0, 135.0, 0.0])
# Neighbour search order relative to the previous step: straight on first, then ever wider turns.
_TURN_ORDER = np.array([0, 1, -1, 2, -2, 3, -3, 4], dtype=np.int64)
# Search order when there is no previous step: 4-neighbours before diagonals.
_START_ORDER = np.array([0, 2, 4, 6, 1, 3, 5, 7], dtype=np.int64)


@dataclass(frozen=True)
class TrackingParams:
    """Parameters of the tracking and direction-filter stage."""

    phase_tolerance: int = param(1, "largest circular difference of phase labels (0..7) that "
                                    "still counts as similar (0 = same label only)", ge=0, le=3)
    min_chain_pixels: int = param(6, "tracked chains with fewer pixels are noise", ge=2)
    max_faults: int = param(2, "direction fault counter threshold C: more consecutive faulty "
                               "steps than this split the chain", ge=0)
    max_deviation: float = param(1.2, "a step whose pixel lies farther than this (px) from the "
                                      "least-squares line of the piece so far is a fault",
                                 gt=0.0)
    min_line_pixels: int = param(6, "straight pieces with fewer pixels do not support a line",
                                 ge=2)


@dataclass(frozen=True)
class Chains:
    """Ordered pixel chains, concatenated.

    Attributes
    ----------
    xs, ys : (P,) int32 ndarray
        Column and row of every chain pixel, chain after chain, each in tracking order.
    offsets : (N + 1,) int64 ndarray
        Chain ``i`` is ``xs[offsets[i]:offsets[i + 1]]``.
    codes : (N,) uint8 ndarray
        Retained Table 1 direction codes of each chain as a bit mask (bit c set = code c seen);
        0 when the chains were not direction-filtered.
    """

    xs: np.ndarray
    ys: np.ndarray
    offsets: np.ndarray
    codes: np.ndarray

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def select(self, keep: np.ndarray) -> "Chains":
        """The chains where the boolean ``keep`` (one per chain) is True, in order."""
        px = np.repeat(keep, self.lengths)
        offsets = np.zeros(int(np.count_nonzero(keep)) + 1, np.int64)
        np.cumsum(self.lengths[keep], out=offsets[1:])
        return Chains(self.xs[px], self.ys[px], offsets, self.codes[keep])

    def chain(self, i: int) -> np.ndarray:
        """(n, 2) int array of x, y of chain ``i``."""
        s, e = self.offsets[i], self.offsets[i + 1]
        return np.column_stack([self.xs[s:e], self.ys[s:e]])


# --------------------------------------------------------------------------------- tracking


#: Tracking state of a pixel (uint8): 0 = not an edge pixel, else ``_UNVISITED + label``, and
#: ``_VISITED`` set once the pixel is in a chain: one byte read answers "edge, unvisited, label?"
_UNVISITED = 1
_VISITED = 0x80


@numba.njit(cache=True, nogil=True)
def _grow(st, h, w, sx, sy, prev, phase_tol, dirs, doff, turn_order, start_order, out_x, out_y):
    """Grow a chain from (sx, sy) into out_x/out_y; returns (count, direction of first step).

    Off the 1-px border the neighbours are read by flat offsets ``doff``, without bounds checks.
    """
    cx = sx
    cy = sy
    p = cy * w + cx
    n = 0
    first = -1
    while True:
        lab = np.int64(st[p] & 0x0F) - _UNVISITED
        interior = cx > 0 and cy > 0 and cx < w - 1 and cy < h - 1
        found = -1
        for j in range(8):
            k = start_order[j] if prev < 0 else (prev + turn_order[j]) & 7
            if interior:
                s = st[p + doff[k]]
            else:
                nx = cx + dirs[k, 0]
                ny = cy + dirs[k, 1]
                if nx < 0 or ny < 0 or nx >= w or ny >= h:
                    continue
                s = st[ny * w + nx]
            if s == 0 or s & _VISITED:
                continue
            d = abs(np.int64(s) - _UNVISITED - lab)
            if min(d, 8 - d) <= phase_tol:
                found = k
                break
        if found < 0:
            return n, first
        cx += dirs[found, 0]
        cy += dirs[found, 1]
        p += doff[found]
        st[p] |= _VISITED
        if first < 0:
            first = found
        prev = found
        out_x[n] = cx
        out_y[n] = cy
        n += 1


@numba.njit(cache=True, nogil=True)
def _track_kernel(labels, h, w, seeds, phase_tol, min_pixels, dirs, turn_order, start_order,
                  st, buf):
    # st: (h * w,) zeros, the state of the edge pixels; buf: (6, len(seeds)) int32 scratch for
    # the chains' x and y and the two growing directions' pixels
    n_edge = len(seeds)
    doff = dirs[:, 0] + dirs[:, 1] * w
    for p in seeds:
        if labels[p] > 7:
            raise ValueError("phase labels must be 0..7")
        st[p] = _UNVISITED + labels[p]
    xs = buf[0]
    ys = buf[1]
    offsets = np.zeros(n_edge + 1, np.int64)
    bx = buf[2]
    by = buf[3]
    fx = buf[4]
    fy = buf[5]
    n_chain = 0
    pos = 0
    for seed in seeds:  # the edge pixels in raster order
        if st[seed] & _VISITED:
            continue
        st[seed] |= _VISITED
        sy = seed // w
        sx = seed - sy * w
        nb, first = _grow(st, h, w, sx, sy, -1, phase_tol, dirs, doff, turn_order, start_order,
                          bx, by)
        nf = 0
        if nb > 0:  # then the other way, starting opposite to the first step
            nf, _ = _grow(st, h, w, sx, sy, (first + 4) % 8, phase_tol, dirs, doff, turn_order,
                          start_order, fx, fy)
        n = nb + 1 + nf
        if n < min_pixels:
            continue
        for i in range(nb):
            xs[pos + i] = bx[nb - 1 - i]
            ys[pos + i] = by[nb - 1 - i]
        xs[pos + nb] = sx
        ys[pos + nb] = sy
        for i in range(nf):
            xs[pos + nb + 1 + i] = fx[i]
            ys[pos + nb + 1 + i] = fy[i]
        _rotate_closed(xs, ys, pos, n, bx, by)
        pos += n
        n_chain += 1
        offsets[n_chain] = pos
    # xs, ys as views (most edge pixels end up in chains); offsets copied (sized for the worst case)
    return xs[:pos], ys[:pos], offsets[: n_chain + 1].copy()


#: Half-width (pixels) of the turning-angle estimate used to find a closed chain's sharpest corner.
_CORNER_SPAN = 4


@numba.njit(cache=True, nogil=True)
def _rotate_closed(xs, ys, s, n, tmp_x, tmp_y):
    """Rotate a closed chain xs[s:s+n] in place to start at its sharpest turn.

    A closed contour (a roof outline) is tracked from its raster-first pixel, usually in the middle
    of a side; left there, the direction filter would cut that side in two, and the shorter part
    may fall under ``min_line_pixels``. Starting at the sharpest turn keeps every side whole.
    """
    k = _CORNER_SPAN
    if n < 4 * k or max(abs(xs[s] - xs[s + n - 1]), abs(ys[s] - ys[s + n - 1])) > 1:
        return
    best = 0
    best_cos = 2.0
    for i in range(n):
        a = i - k
        if a < 0:
            a += n
        b = i + k
        if b >= n:
            b -= n
        ax = float(xs[s + i] - xs[s + a])
        ay = float(ys[s + i] - ys[s + a])
        bx = float(xs[s + b] - xs[s + i])
        by = float(ys[s + b] - ys[s + i])
        den = math.sqrt((ax * ax + ay * ay) * (bx * bx + by * by))
        if den > 0:
            c = (ax * bx + ay * by) / den
            if c < best_cos:
                best_cos = c
                best = i
    if best == 0:
        return
    for i in range(n):
        j = best + i
        if j >= n:
            j -= n
        tmp_x[i] = xs[s + j]
        tmp_y[i] = ys[s + j]
    for i in range(n):
        xs[s + i] = tmp_x[i]
        ys[s + i] = tmp_y[i]


def track_edges(mask: np.ndarray, labels: np.ndarray, tracking: TrackingParams = TrackingParams(),
                *, pixels: np.ndarray | None = None) -> Chains:
    """Track 8-connected edge pixels of similar phase into ordered chains.

    Seeds are taken in raster order; from a seed the chain is grown in one direction and then in
    the opposite one, each step taking the first unvisited edge neighbour of similar phase in the
    order "straight on, then ever wider turns" (4-neighbours first at the seed), so that a chain
    runs along the edge rather than zig-zagging across a two-pixel-thick spot.

    Parameters
    ----------
    mask : (H, W) bool ndarray
        Edge pixels.
    labels : (H, W) uint8 ndarray
        Phase labels 0..7.
    tracking : TrackingParams
        ``phase_tolerance`` and ``min_chain_pixels`` are used.
    pixels : (N,) int ndarray, optional
        ``np.flatnonzero(mask)`` if the caller has it (:attr:`pipeline.edges.EdgeMap.indices`):
        saves a scan of the whole mask. Not checked against ``mask``.

    Returns
    -------
    Chains
        With ``codes`` all 0.
    """
    mask = np.asarray(mask)
    labels = np.ascontiguousarray(labels, dtype=np.uint8)
    if mask.shape != labels.shape or mask.ndim != 2:
        raise ValueError("mask and labels must be 2-D arrays of one shape")
    h, w = mask.shape
    if pixels is None:
        pixels = np.flatnonzero(mask)  # raster order; the kernel then never scans empty pixels
    seeds = np.asarray(pixels, np.int64)
    # scratch memory (pipeline.scratch): pages a warm process owns, not ~50 MB of fresh ones
    st = scratch_array("tracking.state", h * w, np.uint8, zero=True)
    buf = scratch_array("tracking.pixels", (6, len(seeds)), np.int32)
    xs, ys, offsets = _track_kernel(labels.ravel(), h, w, seeds, int(tracking.phase_tolerance),
                                    int(tracking.min_chain_pixels), DIRECTIONS, _TURN_ORDER,
                                    _START_ORDER, st, buf)
    return Chains(xs, ys, offsets, np.zeros(len(offsets) - 1, np.uint8))


def track_reference(mask: np.ndarray, labels: np.ndarray,
                    tracking: TrackingParams = TrackingParams()) -> Chains:
    """Plain-Python reference of :func:`track_edges` (same rules, for tests; slow)."""
    h, w = mask.shape
    visited = set()
    edge = {(int(x), int(y)) for y, x in zip(*np.nonzero(mask))}
    dirs = [tuple(int(v) for v in d) for d in DIRECTIONS]

    def similar(a, b):
        d = abs(int(labels[a[1], a[0]]) - int(labels[b[1], b[0]])) % 8
        return min(d, 8 - d) <= tracking.phase_tolerance

    def grow(seed, prev):
        out, cur = [], seed
        while True:
            order = list(_START_ORDER) if prev is None else [(prev + t) % 8 for t in _TURN_ORDER]
            nxt = None
            for k in order:
                p = (cur[0] + dirs[k][0], cur[1] + dirs[k][1])
                if p in edge and p not in visited and similar(cur, p):
                    nxt = (p, int(k))
                    break
            if nxt is None:
                return out
            cur, prev = nxt
            visited.add(cur)
            out.append((cur, prev))

    chains = []
    for y in range(h):
        for x in range(w):
            seed = (x, y)
            if seed not in edge or seed in visited:
                continue
            visited.add(seed)
            back = grow(seed, None)
            chain = [p for p, _ in reversed(back)] + [seed]
            if back:
                chain += [p for p, _ in grow(seed, (back[0][1] + 4) % 8)]
            if len(chain) >= tracking.min_chain_pixels:
                chains.append(_rotate_closed_reference(chain))
    return _chains_from_lists(chains, [0] * len(chains))


def _rotate_closed_reference(chain):
    n, k = len(chain), _CORNER_SPAN
    if n < 4 * k or max(abs(chain[0][0] - chain[-1][0]), abs(chain[0][1] - chain[-1][1])) > 1:
        return chain
    p = np.array(chain, float)
    a = p - np.roll(p, k, axis=0)
    b = np.roll(p, -k, axis=0) - p
    den = np.sqrt((a * a).sum(1) * (b * b).sum(1))
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(den > 0, (a * b).sum(1) / den, 2.0)
    best = int(np.argmin(cos)) if cos.min() < 2.0 else 0
    return chain[best:] + chain[:best]


def _chains_from_lists(chains, codes) -> Chains:
    lens = [len(c) for c in chains]
    offsets = np.zeros(len(chains) + 1, np.int64)
    offsets[1:] = np.cumsum(lens)
    pts = np.array([p for c in chains for p in c], dtype=np.int32).reshape(-1, 2)
    return Chains(pts[:, 0].copy(), pts[:, 1].copy(), offsets, np.asarray(codes, np.uint8))


# ------------------------------------------------------------------------- direction filter


#: The deviation test starts once a piece has this many pixels: a line fitted to fewer pixels of a
#: noisy edge (or of a corner's last pixels) is too unstable to judge the next one.
_MIN_FIT_PIXELS = 5


@numba.njit(cache=True, inline="always")
def _codes_ok(mask):
    """A retained code set is valid if it holds one code, or two adjacent ones (not 0+2, 1+3)."""
    if mask == 0b0101 or mask == 0b1010:
        return False
    c = 0
    m = mask
    while m:
        c += m & 1
        m >>= 1
    return c <= 2


@numba.njit(cache=True, nogil=True)
def _direction_kernel(xs, ys, offsets, max_faults, max_dev, min_pixels, code_of):
    n_chain = len(offsets) - 1
    cap = len(xs)
    out_s = np.empty(cap, np.int64)
    out_e = np.empty(cap, np.int64)
    out_c = np.empty(cap, np.uint8)
    n_out = 0
    max_dev2 = max_dev * max_dev
    for c in range(n_chain):
        lo = offsets[c]
        hi = offsets[c + 1]
        start = lo
        while start < hi - 1:
            # piece state: accepted pixels [start, last], buffer (last, i), running moments
            last = start
            codes = 0
            faults = 0
            x0 = float(xs[start])
            y0 = float(ys[start])
            sw = 1.0
            sx = 0.0
            sy = 0.0
            sxx = 0.0
            sxy = 0.0
            syy = 0.0
            i = start + 1
            split = False
            while i < hi:
                dx = xs[i] - xs[i - 1]
                dy = ys[i] - ys[i - 1]
                k = (dy + 1) * 3 + (dx + 1)
                code = code_of[k]
                new_codes = codes | (1 << code)
                ok = _codes_ok(new_codes)
                if ok and sw >= _MIN_FIT_PIXELS:
                    # distance of pixel i from the TLS line of the accepted pixels (moments
                    # about pixel `start` keep the sums small and exact)
                    mx = sx / sw
                    my = sy / sw
                    cxx = sxx / sw - mx * mx
                    cxy = sxy / sw - mx * my
                    cyy = syy / sw - my * my
                    tr = cxx + cyy
                    det = cxx * cyy - cxy * cxy
                    disc = math.sqrt(max(tr * tr * 0.25 - det, 0.0))
                    lam = tr * 0.5 + disc  # largest eigenvalue: direction of the line
                    if abs(cxy) > 1e-12:
                        ux = lam - cyy
                        uy = cxy
                    elif cxx >= cyy:
                        ux = 1.0
                        uy = 0.0
                    else:
                        ux = 0.0
                        uy = 1.0
                    nrm = math.sqrt(ux * ux + uy * uy)
                    px = xs[i] - x0 - mx
                    py = ys[i] - y0 - my
                    dist = (px * uy - py * ux) / nrm
                    if dist * dist > max_dev2:
                        ok = False
                if ok:
                    codes = new_codes
                    faults = 0
                    for j in range(last + 1, i + 1):  # flush buffer and pixel i into the piece
                        px = xs[j] - x0
                        py = ys[j] - y0
                        sw += 1.0
                        sx += px
                        sy += py
                        sxx += px * px
                        sxy += px * py
                        syy += py * py
                    last = i
                else:
                    faults += 1
                    if faults > max_faults:
                        split = True
                        break
                i += 1
            kept = last - start + 1 >= min_pixels
            if kept:
                out_s[n_out] = start
                out_e[n_out] = last + 1
                out_c[n_out] = codes
                n_out += 1
            if not split:
                break
            # The direction really changed: the next piece starts after the last accepted pixel.
            # A piece too short to keep was most likely started on a corner, whose first steps
            # fixed a wrong code set: retry from its second pixel instead of losing its pixels.
            start = last + 1 if kept else start + 1
    return out_s[:n_out].copy(), out_e[:n_out].copy(), out_c[:n_out].copy()


# code of a step indexed by (dy + 1) * 3 + (dx + 1), from Table 1 (centre unused)
_CODE_OF_STEP = np.array([0, 1, 2, 3, 0, 3, 2, 1, 0], dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _gather_kernel(xs, ys, starts, ends):
    offsets = np.zeros(len(starts) + 1, np.int64)
    for i in range(len(starts)):
        offsets[i + 1] = offsets[i] + ends[i] - starts[i]
    ox = np.empty(offsets[-1], xs.dtype)
    oy = np.empty(offsets[-1], ys.dtype)
    for i in range(len(starts)):
        o = offsets[i] - starts[i]
        for j in range(starts[i], ends[i]):
            ox[o + j] = xs[j]
            oy[o + j] = ys[j]
    return ox, oy, offsets


def _gather(chains: Chains, starts, ends, codes) -> Chains:
    xs, ys, offsets = _gather_kernel(chains.xs, chains.ys, starts, ends)
    return Chains(xs, ys, offsets, np.asarray(codes, np.uint8))


def direction_filter(chains: Chains, tracking: TrackingParams = TrackingParams()) -> Chains:
    """Split chains into straight pieces with the fault-tolerant direction filter.

    Parameters
    ----------
    chains : Chains
        Output of :func:`track_edges`.
    tracking : TrackingParams
        ``max_faults``, ``max_deviation`` and ``min_line_pixels`` are used.

    Returns
    -------
    Chains
        The straight pieces (contiguous, non-overlapping runs of the chains), with the
        retained Table 1 codes of each as a bit mask.
    """
    s, e, c = _direction_kernel(chains.xs, chains.ys, chains.offsets, int(tracking.max_faults),
                                float(tracking.max_deviation), int(tracking.min_line_pixels),
                                _CODE_OF_STEP)
    return _gather(chains, s, e, c)


def direction_filter_reference(chains: Chains, tracking: TrackingParams = TrackingParams()
                               ) -> Chains:
    """Plain-Python reference of :func:`direction_filter` (same rules, for tests; slow)."""
    pieces, codes_out = [], []
    for ci in range(len(chains)):
        pts = [tuple(int(v) for v in p) for p in chains.chain(ci)]
        start = 0
        while start < len(pts) - 1:
            accepted = [pts[start]]
            codes, faults, i, split = set(), 0, start + 1, False
            last = start
            while i < len(pts):
                step = (pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1])
                code = int(_CODE_OF_STEP[(step[1] + 1) * 3 + step[0] + 1])
                new = codes | {code}
                ok = len(new) == 1 or (len(new) == 2 and sum(new) % 2 == 1)
                if ok and len(accepted) >= _MIN_FIT_PIXELS:
                    a = np.array(accepted, float)
                    mu = a.mean(axis=0)
                    _, vec = np.linalg.eigh(np.cov((a - mu).T, bias=True))
                    u = vec[:, 1]  # direction of largest spread
                    d = np.array(pts[i], float) - mu
                    ok = abs(d[0] * u[1] - d[1] * u[0]) <= tracking.max_deviation
                if ok:
                    codes, faults = new, 0
                    accepted += pts[last + 1:i + 1]
                    last = i
                else:
                    faults += 1
                    if faults > tracking.max_faults:
                        split = True
                        break
                i += 1
            kept = len(accepted) >= tracking.min_line_pixels
            if kept:
                pieces.append(accepted)
                codes_out.append(sum(1 << c for c in codes))
            if not split:
                break
            start = last + 1 if kept else start + 1
    return _chains_from_lists(pieces, codes_out)


def extract_chains(mask: np.ndarray, labels: np.ndarray,
                   tracking: TrackingParams = TrackingParams(), *,
                   pixels: np.ndarray | None = None) -> Chains:
    """Tracking followed by the direction filter: the line-support chains of paper II.A.

    ``pixels`` as in :func:`track_edges`.
    """
    return direction_filter(track_edges(mask, labels, tracking, pixels=pixels), tracking)
