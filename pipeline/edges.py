"""Canny edge detection on a float intensity image, keeping gradient and phase (paper II.A).

The paper runs a Canny detector and keeps, besides the edge mask, the gradient phase of every edge
pixel, labelled 0..7 without any inverse trigonometric function. This module does exactly that:

1. Gaussian smoothing and a 3x3 Sobel derivative, composed into one separable filter, on a
   *float32* image: ``cv2.Canny`` on an image takes 8-bit input only, which would quantise a
   stretched 16-bit tile back to 256 grey levels. Up to 9 taps (sigma <= ~0.68, the default
   included) a compiled filter computes both derivatives from one pass of the row filters
   (the numbers of ``cv2.sepFilter2D`` to float32 rounding); longer kernels use
   ``cv2.sepFilter2D``.
2. Non-maximum suppression and hysteresis, three interchangeable ways (``edge_nms``):

   * ``"numba"`` (default): a compiled pass over the rows, fused with the gradient pass (the
     magnitude kept for three rows only, the phase label from the same comparisons as
     :func:`label_phase`, NMS along the label's sector, vectorised within a row), then
     hysteresis by a flood fill from the weak pixels that touch strong ones. The same rules
     and the same float32 numbers as ``"numpy"``, so the same edges (the tests check
     equality), and no full-size float temporaries: on a 16-Mpixel tile the page faults of
     such temporaries cost as much as the arithmetic.
   * ``"numpy"`` (the reference): NMS vectorised over the candidate pixels (those above the low
     threshold) along the gradient sector given by the phase label itself (``label % 4``), and
     hysteresis through ``cv2.connectedComponents`` of the thinned mask: a component is kept
     when it holds at least one pixel above the high threshold.
   * ``"opencv"``: ``cv2.Canny``'s (dx, dy) overload, fed with the float gradients scaled to
     int16 (1/16000 of the largest gradient: exact enough, see :func:`_nms_hysteresis_opencv`);
     its sector test differs from the label's at ties, so ~0.01% of the pixels differ.
3. Not in the paper: the redundant pixel of each stair step of the 2-px thick diagonal edges that
   sector NMS leaves is removed (``edge_thin``), so a diagonal edge is an 8-connected 1-px line
   that the tracking can follow straight.

The gradient magnitude is ``float32(sqrt(float64(gx)**2 + float64(gy)**2))`` everywhere (a
correctly rounded hypot, so the compiled and the numpy paths agree bit for bit);
:attr:`EdgeMap.magnitude` is computed only when first read, since the line extractor needs it at
the edge pixels only.

Gradients are Sobel / 8, i.e. grey levels per pixel: a step of height ``h`` blurred to a total
sigma ``s`` peaks at ``h / 2 * erf(1 / (s sqrt 2))`` (about ``h / (sqrt(2 pi) s)`` for s > 1.5).

Departures from the paper (which gives no thresholds): the thresholds are either absolute
(grey levels per pixel, the default) or, with ``edge_threshold_mode="relative"``, multiples of a
robust noise estimate of the image itself (the median gradient magnitude), which makes the detector
invariant to an affine intensity change (useful for tiles whose radiometry varies). The relative
pair and the smoothing were tuned on YorkUrban-dev by small grid searches scored with
``../shared/tools/line_eval.py`` (pixel F at 2 px through ``detect_lines`` with all other
defaults): relative (1.2, 2.2) F 0.819; a small smoothing sigma (0.65) scored best there (0.8:
-0.006, 1.0: -0.02). The absolute pair scored best there at (3, 6), F 0.827, but the product's
images are aerial tiles, whose roof edges are often dark on dark (a shadowed wall under a dark
roof): (2, 4) gives the parallelogram stage (simulated tiles, validation seeds 29-40) candidates
for 0.818 of the true roofs and walls instead of 0.799 and, with the ranker retrained on it,
recall 0.781 at strict precision 0.537 instead of 0.768 at 0.541 (held-out tiles: 0.750 at
0.537 instead of 0.732 at 0.527), for F 0.816 on YorkUrban (OpenCV's LSD: 0.797) and ~10 % more
time in /features; (1.5, 3) and (2, 5) scored alike there. The matcher keeps (3, 6) for its own
edge map (``MatchParams.match_edge_low`` / ``match_edge_high``).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np
from llvmlite import ir as _ir
from numba.core import cgutils as _cgutils
from numba.extending import intrinsic as _intrinsic

from .errors import InputError, ParameterError
from .params import param
from .scratch import scratch_array

__all__ = [
    "EdgeParams",
    "EdgeMap",
    "detect_edges",
    "mask_edges",
    "label_phase",
    "label_phase_reference",
    "gradient_magnitude",
    "subpixel_positions",
    "sample_edges",
    "validate_intensity",
    "SECTOR_STEPS",
]

#: tan(pi/8): the only constant the phase labelling needs.
TAN_PI_8 = math.tan(math.pi / 8)

#: (dx, dy) unit step along the gradient for each NMS sector ``label % 4``: label 0/4 is a
#: horizontal gradient, 1/5 the down-right diagonal, 2/6 vertical, 3/7 the down-left diagonal.
SECTOR_STEPS = np.array([[1, 0], [1, 1], [0, 1], [-1, 1]], dtype=np.int64)
_SECTOR_OFFSET_X = SECTOR_STEPS[:, 0].copy()
_SECTOR_OFFSET_Y = SECTOR_STEPS[:, 1].copy()

# Lookup for label_phase: key = horiz + 2*vert + 4*(gx<0) + 8*(gy<0); 'horiz' wins when both hold
# (only at gx = gy = 0).
_PHASE_LUT = np.zeros(16, dtype=np.uint8)
for _key in range(16):
    _h, _v, _sx, _sy = _key & 1, (_key >> 1) & 1, (_key >> 2) & 1, (_key >> 3) & 1
    if _h:
        _PHASE_LUT[_key] = 4 if _sx else 0
    elif _v:
        _PHASE_LUT[_key] = 6 if _sy else 2
    else:
        _PHASE_LUT[_key] = {(0, 0): 1, (1, 0): 3, (1, 1): 5, (0, 1): 7}[(_sx, _sy)]
del _key, _h, _v, _sx, _sy


@dataclass(frozen=True)
class EdgeParams:
    """Parameters of the Canny stage."""

    edge_sigma: float = param(0.65, "Gaussian smoothing sigma before the Sobel derivative, px",
                              ge=0.0, le=10.0)
    edge_threshold_mode: str = param(
        "absolute",
        "'absolute': hysteresis thresholds edge_low/edge_high in grey levels per px; "
        "'relative': edge_low_rel/edge_high_rel times the image's robust gradient-noise "
        "estimate (invariant to an affine intensity change)",
        choices=("absolute", "relative"),
    )
    edge_low: float = param(2.0, "absolute mode: hysteresis low threshold on the gradient "
                                 "magnitude, grey levels per px", gt=0.0)
    edge_high: float = param(4.0, "absolute mode: hysteresis high threshold on the gradient "
                                  "magnitude, grey levels per px", gt=0.0)
    edge_low_rel: float = param(1.2, "relative mode: low threshold as a multiple of the median "
                                     "gradient magnitude", gt=0.0)
    edge_high_rel: float = param(2.2, "relative mode: high threshold as a multiple of the median "
                                      "gradient magnitude", gt=0.0)
    edge_nms: str = param(
        "numba",
        "non-maximum suppression and hysteresis: 'numba' (compiled, fastest; the same edges as "
        "'numpy'), 'numpy' (the vectorised reference implementation) or 'opencv' (cv2.Canny "
        "fed with the float gradients scaled to int16)",
        choices=("numba", "numpy", "opencv"),
    )
    edge_thin: bool = param(True, "remove the redundant pixel of each step of 2-px thick "
                                  "diagonal edges left by sector NMS")
    edge_noise_floor: float = param(
        1e-3,
        "relative mode only: lower bound of the noise estimate as a fraction of the image's "
        "1..99 percentile intensity range (keeps noise-free synthetic images usable)",
        gt=0.0, le=1.0,
    )

    def validate(self) -> None:
        """Cross-field rule: the low threshold may not exceed the high one."""
        for lo, hi in (("edge_low", "edge_high"), ("edge_low_rel", "edge_high_rel")):
            if getattr(self, lo) > getattr(self, hi):
                raise ParameterError(f"params.{lo} ({getattr(self, lo)}) must be <= "
                                     f"params.{hi} ({getattr(self, hi)})")


@dataclass(frozen=True)
class EdgeMap:
    """Result of :func:`detect_edges`.

    Attributes
    ----------
    mask : (H, W) bool ndarray
        Thin edge pixels after NMS and hysteresis.
    gx, gy : (H, W) float32 ndarray
        Smoothed Sobel derivatives along x (columns) and y (rows), grey levels per px.
    labels : (H, W) uint8 ndarray
        Phase label 0..7 of each edge pixel (see :func:`label_phase`); 0 where ``mask`` is False.
    low, high : float
        The absolute thresholds actually applied (grey levels per px).
    indices : (N,) int64 ndarray or None
        Flat indices ``row * W + column`` of the ``mask`` pixels in raster order, if known
        (:func:`detect_edges` always sets them; the tracking then needs no image scan).
    magnitude : (H, W) float32 ndarray
        :func:`gradient_magnitude` of ``gx, gy``; computed on first access and cached.
    """

    mask: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    labels: np.ndarray
    low: float
    high: float
    indices: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    # Lazy: a full-size float32 image costs ~25 ms on a 16-Mpixel tile and the line extractor
    # reads it at the edge pixels only (it computes those values itself). cached_property writes
    # the instance __dict__ directly, which a frozen dataclass allows.
    @functools.cached_property
    def magnitude(self) -> np.ndarray:
        return gradient_magnitude(self.gx, self.gy)


def mask_edges(edge_map: EdgeMap, valid: np.ndarray, margin_px: int = 3) -> EdgeMap:
    """Drop edges, phase labels and gradient within ``margin_px`` of a pixel that holds no
    data (beyond the paper: a strip's collar or a mosaic's gap is no scene), IN PLACE.

    The boundary of the data is a long straight step in the intensity whatever fills the
    no-data pixels; it would give lines, corners, parallelograms along the collar and edge
    support to sides lying on it. Distance is the chessboard distance (a square dilation).
    The arrays of ``edge_map`` are modified in place (a 4096^2 tile's two float gradients
    are 128 MB: copying them cost ~300 ms, zeroing in place ~30 ms); pass a copy to keep them.

    Parameters
    ----------
    edge_map : EdgeMap
        Typically straight from :func:`detect_edges`.
    valid : (H, W) bool
        Pixels holding data (:func:`pipeline.imageio.valid_mask`).
    margin_px : int
        Dropped within this distance of no-data pixels (Canny's smoothing spreads the step
        over ~2 px).

    Returns
    -------
    EdgeMap
        The same arrays, with ``indices`` of the edges kept.
    """
    valid = np.asarray(valid, bool)
    if valid.shape != edge_map.shape:
        raise ParameterError(f"valid must have the edge map's shape {edge_map.shape}, "
                             f"got {valid.shape}")
    if margin_px < 0:
        raise ParameterError(f"margin_px must be >= 0, got {margin_px}")
    bad = ~valid
    if margin_px > 0 and bad.any():
        k = 2 * int(margin_px) + 1
        bad = cv2.dilate(bad.view(np.uint8), np.ones((k, k), np.uint8)).view(bool)
    np.copyto(edge_map.mask, False, where=bad)
    np.copyto(edge_map.labels, 0, where=bad)
    np.copyto(edge_map.gx, 0.0, where=bad)
    np.copyto(edge_map.gy, 0.0, where=bad)
    idx = edge_map.indices
    if idx is not None:
        idx = idx[edge_map.mask.reshape(-1)[idx]]
    edge_map.__dict__.pop("magnitude", None)  # (a cached magnitude would be stale)
    return EdgeMap(edge_map.mask, edge_map.gx, edge_map.gy, edge_map.labels, edge_map.low,
                   edge_map.high, idx)


def validate_intensity(intensity: np.ndarray) -> np.ndarray:
    """Check a single-band intensity image and return it as C-contiguous float32.

    Raises
    ------
    InputError
        If it is not a non-empty 2-D real array of finite values.
    """
    a = _as_intensity(intensity)
    # A float64 sum of float32 values cannot overflow, so it is finite exactly when every value
    # is: one pass and no 16-Mpixel boolean temporary.
    if not math.isfinite(float(np.add.reduce(a, axis=None, dtype=np.float64))):
        raise InputError(_NON_FINITE)
    return a


_NON_FINITE = "intensity image holds NaN or infinite values (or values beyond float32)"


def _as_intensity(intensity: np.ndarray) -> np.ndarray:
    """:func:`validate_intensity` without the finiteness pass (the gradient kernel checks)."""
    a = np.asarray(intensity)
    if a.ndim != 2:
        raise InputError(f"intensity image must be 2-D (one band), got shape {a.shape}")
    if a.shape[0] < 3 or a.shape[1] < 3:
        raise InputError(f"intensity image must be at least 3 x 3 pixels, got {a.shape}")
    real = np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
    if a.dtype == bool or not real:
        raise InputError(f"intensity image must be of a real numeric dtype, got {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


def label_phase(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Phase label 0..7 of gradients, without any inverse trigonometric function (paper II.A).

    Label ``k`` is the 45-degree sector centred on the direction ``k * 45`` degrees of the
    gradient (x right, y down, so label 2 points down the image). Only absolute values,
    multiplications by tan(pi/8) and comparisons are used, as the paper prescribes.

    Parameters
    ----------
    gx, gy : array_like
        Gradient components, any (equal) shape.

    Returns
    -------
    uint8 ndarray
        Labels, same shape.
    """
    gx = np.asarray(gx)
    gy = np.asarray(gy)
    ax = np.abs(gx)
    ay = np.abs(gy)
    key = (ay <= TAN_PI_8 * ax).astype(np.uint8)
    key |= (ax <= TAN_PI_8 * ay).astype(np.uint8) << 1
    key |= (gx < 0).astype(np.uint8) << 2
    key |= (gy < 0).astype(np.uint8) << 3
    return _PHASE_LUT[key]


def label_phase_reference(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Reference phase labelling with ``arctan2`` (for tests): ``round(angle / 45 deg) mod 8``."""
    ang = np.arctan2(np.asarray(gy, np.float64), np.asarray(gx, np.float64))
    return (np.floor(ang / (np.pi / 4) + 0.5).astype(np.int64) % 8).astype(np.uint8)


def gradient_magnitude(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Gradient magnitude ``float32(sqrt(float64(gx)**2 + float64(gy)**2))`` (compiled, one pass).

    A correctly rounded hypot: :func:`_magnitude_numpy` gives the same bits (the sub-pixel
    fits and the contrast use these; the NMS compares the squares, :func:`_sq32`).

    Parameters
    ----------
    gx, gy : (H, W) float32 ndarray

    Returns
    -------
    (H, W) float32 ndarray
    """
    gx = np.ascontiguousarray(gx, np.float32)
    gy = np.ascontiguousarray(gy, np.float32)
    if gx.shape != gy.shape or gx.ndim != 2:
        raise ValueError("gx and gy must be 2-D arrays of one shape")
    out = np.empty(gx.shape, np.float32)
    for y in range(0, gx.shape[0], 256):  # cache-sized row blocks, no f64 temporaries
        _magnitude_rows(gx[y:y + 256], gy[y:y + 256], out[y:y + 256])
    return out


def _magnitude_numpy(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Reference of :func:`gradient_magnitude` (numpy, float64 temporaries)."""
    a = np.asarray(gx, np.float64)
    b = np.asarray(gy, np.float64)
    return np.sqrt(a * a + b * b).astype(np.float32)


@numba.njit(cache=True, nogil=True, inline="always")
def _hypot32(a, b):
    fa = np.float64(a)
    fb = np.float64(b)
    return np.float32(math.sqrt(fa * fa + fb * fb))


@numba.njit(cache=True, nogil=True, inline="always")
def _sq32(a, b):
    """``float32(a**2 + b**2)`` of float32 ``a, b`` (exact float64 products, the sum rounded
    once to float64 and then to float32): what the NMS compares instead of the magnitude.

    Why: the correctly rounded magnitude needs a float64 square root per pixel (a quarter-rate
    instruction; ~14 ms of the fused Canny pass on a 4096^2 tile) and the NMS only compares
    magnitudes with each other and with the thresholds, which squares do in the same order.
    float32(m^2) is also the finer key: it resolves m to ~2^-25 relative, float32(m) to
    2^-24, so ties of the rounded magnitude are ties here only where m agrees more closely.
    """
    fa = np.float64(a)
    fb = np.float64(b)
    return np.float32(fa * fa + fb * fb)


def _threshold2(t: float) -> np.float32:
    """The squared threshold the NMS compares :func:`_sq32` with (``m >= t`` as ``m^2 >= t^2``)."""
    return np.float32(float(t) * float(t))


def _magnitude2_numpy(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Reference of :func:`_sq32` over whole arrays (numpy, float64 temporaries)."""
    a = np.asarray(gx, np.float64)
    b = np.asarray(gy, np.float64)
    return (a * a + b * b).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _magnitude_rows(gx, gy, out):
    for y in range(gx.shape[0]):
        for x in range(gx.shape[1]):
            out[y, x] = _hypot32(gx[y, x], gy[y, x])


def _noise_scale(img: np.ndarray, gx: np.ndarray, gy: np.ndarray, floor_frac: float) -> float:
    """Robust gradient-noise scale: median magnitude on a subsample, floored by the range.

    Both terms scale linearly with an affine intensity change, so thresholds derived from it make
    the detector affine-invariant. Subsampled (every 4th row and column) because a median over a
    16-Mpixel tile would cost more than the whole NMS.
    """
    sub = _magnitude_numpy(gx[::4, ::4], gy[::4, ::4])
    med = float(np.median(sub))
    lo, hi = np.percentile(img[::4, ::4], [1.0, 99.0])
    return max(med, floor_frac * float(hi - lo), np.finfo(np.float32).tiny)


def _gradient_kernels(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The separable pair (smooth, diff), float64, correlation order: Gaussian composed with
    the 3x3 Sobel / 8 (the same numbers as ``cv2.Sobel(cv2.GaussianBlur(img))``)."""
    diff = np.array([-0.5, 0.0, 0.5])  # central difference, correlation order
    smooth = np.array([0.25, 0.5, 0.25])
    if sigma > 0:
        g = cv2.getGaussianKernel(int(round(sigma * 8 + 1)) | 1, sigma, cv2.CV_64F).ravel()
        diff, smooth = np.convolve(g, diff), np.convolve(g, smooth)
    return smooth, diff


#: Compiled gradients take kernels of up to this many taps (zero-padded; sigma <= ~0.68, the
#: default 0.65 gives 9); larger ones go to cv2.sepFilter2D.
_FIR_TAPS = 9


def _fir9(smooth: np.ndarray, diff: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The kernels zero-padded to _FIR_TAPS as float32, or None when they are longer."""
    n = len(smooth)
    if n > _FIR_TAPS:
        return None
    pad = (_FIR_TAPS - n) // 2
    s = np.zeros(_FIR_TAPS, np.float32)
    d = np.zeros(_FIR_TAPS, np.float32)
    s[pad:pad + n] = smooth
    d[pad:pad + n] = diff
    return s, d


def _gradients(img: np.ndarray, sigma: float, checked: bool = True
               ) -> tuple[np.ndarray, np.ndarray]:
    """Sobel / 8 of the Gaussian-smoothed image: grey levels per pixel.

    The Gaussian and the Sobel kernels are composed into one separable kernel pair, which saves
    a full pass and a full-size intermediate image on a 16-Mpixel tile. Up to 9 taps (the
    default sigma) a compiled kernel computes both derivatives from one pass of the row filters
    (:func:`_gradient_rows`; float32 like OpenCV, to rounding the same numbers, borders
    reflected as OpenCV's default), else ``cv2.sepFilter2D`` does, twice. ``checked=False``:
    the image has not been checked for finite values yet (the compiled pass does it).
    """
    smooth, diff = _gradient_kernels(sigma)
    fir = _fir9(smooth, diff)
    if fir is None:
        if not checked:
            validate_intensity(img)
        gx = cv2.sepFilter2D(img, cv2.CV_32F, diff, smooth)
        gy = cv2.sepFilter2D(img, cv2.CV_32F, smooth, diff)
        return gx, gy
    gx = np.empty(img.shape, np.float32)
    gy = np.empty(img.shape, np.float32)
    if not _gradient_kernel(img, fir[0], fir[1], gx, gy):
        raise InputError(_NON_FINITE)
    return gx, gy


@numba.njit(cache=True, nogil=True)
def _reflect101(p, n):
    """OpenCV's BORDER_REFLECT_101 index (its default border), for any overshoot."""
    if n == 1:
        return 0
    while p < 0 or p >= n:
        if p < 0:
            p = -p
        if p >= n:
            p = 2 * (n - 1) - p
    return p


@numba.njit(cache=True, nogil=True)
def _row9(pad, s, d, a, b):
    """Row filters (9 taps, symmetric smooth ``s`` and antisymmetric diff ``d``) of a padded
    row; unrolled so that LLVM vectorises across the row."""
    for x in range(len(a)):
        p0 = pad[x]
        p1 = pad[x + 1]
        p2 = pad[x + 2]
        p3 = pad[x + 3]
        p4 = pad[x + 4]
        p5 = pad[x + 5]
        p6 = pad[x + 6]
        p7 = pad[x + 7]
        p8 = pad[x + 8]
        a[x] = (s[4] * p4 + s[0] * (p0 + p8) + s[1] * (p1 + p7) + s[2] * (p2 + p6)
                + s[3] * (p3 + p5))
        b[x] = d[0] * (p0 - p8) + d[1] * (p1 - p7) + d[2] * (p2 - p6) + d[3] * (p3 - p5)


@numba.njit(cache=True, nogil=True)
def _col9(hs, hd, sl, s, d, ox, oy):
    """Column filters over the 9 ring rows ``sl`` (top to bottom); False if a value is not
    finite (a NaN or infinite input pixel, or an overflow, reaches its neighbours' gradients)."""
    i0 = sl[0]
    i1 = sl[1]
    i2 = sl[2]
    i3 = sl[3]
    i4 = sl[4]
    i5 = sl[5]
    i6 = sl[6]
    i7 = sl[7]
    i8 = sl[8]
    big = np.float32(3.4028234e38)
    ok = True
    for x in range(len(ox)):
        vx = (s[4] * hd[i4, x] + s[0] * (hd[i0, x] + hd[i8, x]) + s[1] * (hd[i1, x] + hd[i7, x])
              + s[2] * (hd[i2, x] + hd[i6, x]) + s[3] * (hd[i3, x] + hd[i5, x]))
        vy = (d[0] * (hs[i0, x] - hs[i8, x]) + d[1] * (hs[i1, x] - hs[i7, x])
              + d[2] * (hs[i2, x] - hs[i6, x]) + d[3] * (hs[i3, x] - hs[i5, x]))
        ox[x] = vx
        oy[x] = vy
        ok &= (abs(vx) <= big) & (abs(vy) <= big)
    return ok


@numba.njit(cache=True, nogil=True)
def _gradient_rows(img, v, pad, hs, hd, s, d):
    """Row-filter virtual row ``v`` (-4 .. h + 3, reflected) into ring slot ``(v + 4) % 9``."""
    h, w = img.shape
    src = img[_reflect101(v, h)]
    pad[4:4 + w] = src
    for x in range(4):
        pad[3 - x] = src[_reflect101(-1 - x, w)]
        pad[4 + w + x] = src[_reflect101(w + x, w)]
    slot = (v + 4) % 9
    _row9(pad, s, d, hs[slot], hd[slot])


@numba.njit(cache=True, nogil=True)
def _gradient_kernel(img, s, d, gx, gy):
    """gx, gy of the whole image; False if a value is not finite."""
    h, w = img.shape
    pad = np.empty(w + 8, np.float32)
    hs = np.empty((9, w), np.float32)
    hd = np.empty((9, w), np.float32)
    sl = np.empty(9, np.int64)
    ok = True
    for v in range(-4, h + 4):
        _gradient_rows(img, v, pad, hs, hd, s, d)
        y = v - 4
        if y >= 0:
            for k in range(9):
                sl[k] = (y + k) % 9
            ok &= _col9(hs, hd, sl, s, d, gx[y], gy[y])
    return ok


def detect_edges(intensity: np.ndarray, edge: EdgeParams = EdgeParams()) -> EdgeMap:
    """Canny edges of a float intensity image, keeping gradient, magnitude and phase labels.

    Parameters
    ----------
    intensity : (H, W) array_like
        Grey levels, nominally on a 0..255 scale but float (a 16-bit tile stretched to 0..255
        keeps its sub-grey-level precision).
    edge : EdgeParams
        Smoothing and thresholds.

    Returns
    -------
    EdgeMap

    Raises
    ------
    InputError
        On a non-2-D, empty or non-finite image.
    """
    img = _as_intensity(intensity)
    fir = _fir9(*_gradient_kernels(edge.edge_sigma))
    if edge.edge_nms == "numba" and edge.edge_threshold_mode == "absolute" and fir is not None:
        # the default: gradients and NMS in one pass over the rows (the NMS of a row runs
        # while its gradients are still in cache), the same numbers as the separate passes
        low, high = edge.edge_low, edge.edge_high
        gx, gy, mask, labels, idx = _canny_fused(img, fir, low, high)
    else:
        gx, gy = _gradients(img, edge.edge_sigma, checked=False)
        if edge.edge_threshold_mode == "relative":
            s = _noise_scale(img, gx, gy, edge.edge_noise_floor)
            low, high = edge.edge_low_rel * s, edge.edge_high_rel * s
        else:
            low, high = edge.edge_low, edge.edge_high
        if edge.edge_nms == "numba":
            mask, labels, idx = _nms_hysteresis_numba(gx, gy, low, high)
        elif edge.edge_nms == "opencv":
            mask, labels, idx = _nms_hysteresis_opencv(gx, gy, low, high)
        else:
            mask, labels, idx = _nms_hysteresis_numpy(gx, gy, _magnitude2_numpy(gx, gy), low,
                                                      high)
    if edge.edge_thin:
        if edge.edge_nms == "numpy":
            _thin_staircases(mask, labels)  # the plain reference all the way
            idx = idx[mask.ravel()[idx]]
        else:
            idx = _thin_list(mask.ravel(), labels.ravel(), idx, mask.shape[1])
    return EdgeMap(mask=mask, gx=gx, gy=gy, labels=labels, low=float(low), high=float(high),
                   indices=idx)


# ------------------------------------------------------------------- compiled NMS + hysteresis


@numba.njit(cache=True, nogil=True)
def _nms_row(r0, rm, rp, ga, gb, low, high, tan8, code):
    """NMS of one row, branch-free so that LLVM vectorises it (the ternaries become selects).

    ``r0, rm, rp``: squared magnitudes (:func:`_sq32`) of the row, the one above and the one
    below; ``low, high``: the squared thresholds (:func:`_threshold2`); ``ga, gb``: the row's
    gradients. ``code[i]`` (pixel ``i + 1``) receives 0, or ``8 | 16 * strong | label``.
    The same float32 operations as the numpy path: the label by label_phase's comparisons
    (tan8 is float32, as numpy makes ``TAN_PI_8 * ax`` for a float32 ax), strict against the
    minus neighbour along the label's sector and non-strict against the plus one.
    """
    for i in range(len(r0) - 2):
        m0 = r0[i + 1]
        a = ga[i + 1]
        b = gb[i + 1]
        ax = abs(a)
        ay = abs(b)
        hz = ay <= tan8 * ax  # sector 0 (wins at a = b = 0, as in _PHASE_LUT)
        vt = ax <= tan8 * ay  # sector 2
        sa = a < 0
        sb = b < 0
        same = sa == sb  # diagonal sector 1 (step (1, 1)) if the signs agree, else 3 ((-1, 1))
        # All eight neighbours are compared and the sector picks among the comparisons: a
        # select between two loaded values was turned by LLVM into a load from a selected
        # address, i.e. a vector gather (~1 element a cycle); selects of comparisons are blends.
        k_h = (m0 > r0[i]) & (m0 >= r0[i + 2])
        k_v = (m0 > rm[i + 1]) & (m0 >= rp[i + 1])
        k_1 = (m0 > rm[i]) & (m0 >= rp[i + 2])
        k_3 = (m0 > rm[i + 2]) & (m0 >= rp[i])
        k_d = (k_1 & same) | (k_3 & (same ^ True))
        keep = (m0 >= low) & ((k_h & hz) | (k_v & vt & (hz ^ True))
                              | (k_d & ((hz | vt) ^ True)))
        lh = np.uint8(4) if sa else np.uint8(0)
        lv = np.uint8(6) if sb else np.uint8(2)
        ld = (np.uint8(5) if sb else np.uint8(3)) if sa else (np.uint8(7) if sb else np.uint8(1))
        lab = lh if hz else (lv if vt else ld)
        c = lab | np.uint8(8) | (np.uint8(16) if m0 >= high else np.uint8(0))
        code[i] = c if keep else np.uint8(0)


# Compaction tables over an 8-bit mask (bit i: byte i of a word holds a survivor): the count
# and the positions of the set bits (unused entries 0).
_BYTE_COUNT = np.array([bin(m).count("1") for m in range(256)], np.int64)
_BYTE_POS = np.zeros((256, 8), np.int64)
for _m in range(256):
    _p = [i for i in range(8) if _m >> i & 1]
    _BYTE_POS[_m, :len(_p)] = _p
del _m, _p


@numba.njit(cache=True, nogil=True)
def _nms_emit(y, w, code, surv, n, state, labels):
    """Write row ``y``'s state (0, 1 weak, 2 strong) and label from ``code`` (see
    :func:`_nms_row`; ``len(code)`` a multiple of 8, zero past ``w - 2``), and append its
    survivors' flat indices to ``surv[:n]`` (grown when full). Returns (surv, n).

    Branch-free where the survivors are dense: the row is written whole (vectorised), and the
    survivors are found 8 bytes at a time, through the tables above.
    """
    st = state[y, 1:w - 1]
    lb = labels[y, 1:w - 1]
    for i in range(w - 2):
        c = code[i]
        st[i] = ((c >> 3) & 1) + (c >> 4)
        lb[i] = c & 7
    if n + w + 8 > len(surv):
        grown = np.empty(2 * len(surv) + w + 8, np.int64)
        grown[:n] = surv[:n]
        surv = grown
    words = code.view(np.uint64)
    base = y * w + 1
    for k in range(len(words)):
        wd = words[k]
        if wd == 0:
            continue
        # every survivor's code has bit 3 set: gather those 8 bits into one byte
        m8 = (((wd >> np.uint64(3)) & np.uint64(0x0101010101010101))
              * np.uint64(0x0102040810204080)) >> np.uint64(56)
        b = base + 8 * k
        for j in range(8):  # unconditional stores; the count moves n
            surv[n + j] = b + _BYTE_POS[m8, j]
        n += _BYTE_COUNT[m8]
    return surv, n


@numba.njit(cache=True, nogil=True)
def _nms_kernel(gx, gy, low, high, tan8, state, labels):
    """Sector NMS of the pixels >= low, off the 1-px border, over a rolling 3-row magnitude.

    Writes ``state`` (1 = weak survivor, 2 = strong) and ``labels`` of the survivors; returns
    their flat indices in raster order.
    """
    h, w = gx.shape
    rows = np.empty((3, w), np.float32)
    code = np.zeros((w - 2 + 7) // 8 * 8, np.uint8)  # _nms_row writes the first w - 2
    # room for a quarter of the pixels: the survivors of a dense tile (~14%) then never need
    # the growing copies; untouched pages of the allocation cost nothing
    surv = np.empty(max(4096, (h * w) >> 2), np.int64)
    n = 0
    for r in range(min(2, h)):
        _magnitude2_row(gx[r], gy[r], rows[r])
    for y in range(1, h - 1):
        _magnitude2_row(gx[y + 1], gy[y + 1], rows[(y + 1) % 3])
        _nms_row(rows[y % 3], rows[(y - 1) % 3], rows[(y + 1) % 3], gx[y], gy[y], low, high,
                 tan8, code)
        surv, n = _nms_emit(y, w, code, surv, n, state, labels)
    return surv[:n]


@numba.njit(cache=True, nogil=True)
def _magnitude2_row(ga, gb, out):
    for x in range(len(out)):
        out[x] = _sq32(ga[x], gb[x])


@numba.njit(cache=True, nogil=True)
def _canny_fused_kernel(img, s, d, low, high, tan8, gx, gy, state, labels, surv):
    """:func:`_gradient_kernel` and :func:`_nms_kernel` in one pass: row ``y - 1`` is
    suppressed as soon as the gradients of row ``y`` exist. Returns (survivors, finite).

    ``surv`` is the survivors' buffer (grown when full: room for a quarter of the pixels
    means a dense tile's ~14 % never needs the growing copies)."""
    h, w = img.shape
    pad = np.empty(w + 8, np.float32)
    hs = np.empty((9, w), np.float32)
    hd = np.empty((9, w), np.float32)
    sl = np.empty(9, np.int64)
    rows = np.empty((3, w), np.float32)
    code = np.zeros((w - 2 + 7) // 8 * 8, np.uint8)  # _nms_row writes the first w - 2
    n = 0
    ok = True
    for v in range(-4, h + 4):
        _gradient_rows(img, v, pad, hs, hd, s, d)
        y = v - 4
        if y < 0:
            continue
        for k in range(9):
            sl[k] = (y + k) % 9
        ok &= _col9(hs, hd, sl, s, d, gx[y], gy[y])
        _magnitude2_row(gx[y], gy[y], rows[y % 3])
        if y >= 2:
            c = y - 1
            _nms_row(rows[c % 3], rows[(c - 1) % 3], rows[y % 3], gx[c], gy[c], low, high,
                     tan8, code)
            surv, n = _nms_emit(c, w, code, surv, n, state, labels)
    return surv[:n], ok


def _canny_fused(img, fir, low, high):
    """Gradients, NMS and hysteresis of the default path; (gx, gy, mask, labels, indices)."""
    h, w = img.shape
    # full-size arrays from the pipeline's scratch pool (pipeline.scratch: a warm process then
    # writes into pages it owns instead of faulting in and zeroing ~200 MB per tile)
    gx = scratch_array("edges.gx", (h, w), np.float32)
    gy = scratch_array("edges.gy", (h, w), np.float32)
    # The NMS writes every pixel off the 1-px border (rows 1 .. h - 2 whole, columns 1 ..
    # w - 2): only the border needs zeros, not all 33 MB of a 4096^2 tile.
    state = scratch_array("edges.state", (h, w), np.uint8)
    labels = scratch_array("edges.labels", (h, w), np.uint8)
    for a in (state, labels):
        a[0] = a[-1] = 0
        a[:, 0] = a[:, -1] = 0
    surv = scratch_array("edges.survivors", max(4096, (h * w) >> 2), np.int64)
    surv, ok = _canny_fused_kernel(img, fir[0], fir[1], _threshold2(low), _threshold2(high),
                                   np.float32(TAN_PI_8), gx, gy, state, labels, surv)
    if not ok:
        raise InputError(_NON_FINITE)
    stack = scratch_array("edges.stack", len(surv), np.int64)
    idx = _hysteresis_kernel(state, labels, surv, w, stack)
    return gx, gy, state.view(bool), labels, idx


@numba.njit(cache=True, nogil=True)
def _hysteresis_kernel(state, labels, surv, w, stack):
    """Keep the survivors 8-connected (through survivors) to a strong one; 0/1 state after.

    Only the weak survivors need a decision (most are strong): a weak one next to a strong
    (or already promoted) one is promoted and floods its weak neighbours, so that a whole
    weak run touching a strong pixel anywhere is kept, as the connected components of the
    reference keep it. Each pixel is pushed at most once; survivors keep off the border, so
    every neighbour index is in bounds. Returns the kept indices, still in raster order.
    ``stack``: scratch of at least ``len(surv)`` entries (each pixel is pushed at most once).
    """
    st = state.ravel()
    lab = labels.ravel()
    n = len(surv)
    nb = np.array([-w - 1, -w, -w + 1, -1, 1, w - 1, w, w + 1])
    for i in range(n):
        p = surv[i]
        if st[p] != 1:
            continue
        touch = False
        for k in range(8):
            touch |= st[p + nb[k]] == 2
        if not touch:
            continue
        st[p] = 2
        stack[0] = p
        top = 1
        while top > 0:
            top -= 1
            q = stack[top]
            for k in range(8):
                r = q + nb[k]
                if st[r] == 1:
                    st[r] = 2
                    stack[top] = r
                    top += 1
    m = 0
    for i in range(n):  # branch-free: 2 -> 1 and kept, 1 -> 0
        p = surv[i]
        s = st[p] >> 1
        st[p] = s
        lab[p] *= s
        surv[m] = p  # compacted in place (m <= i): no second 18 MB array of fresh pages
        m += s
    return surv[:m]  # a view (the ~10% unused tail is not worth a copy)


def _nms_hysteresis_numba(gx, gy, low, high):
    """Compiled NMS and hysteresis: the numpy path's rules, no full-size float temporaries."""
    h, w = gx.shape
    # np.zeros maps zero pages lazily: only the pages holding edges are ever written
    state = np.zeros((h, w), np.uint8)
    labels = np.zeros((h, w), np.uint8)
    surv = _nms_kernel(np.ascontiguousarray(gx), np.ascontiguousarray(gy), _threshold2(low),
                       _threshold2(high), np.float32(TAN_PI_8), state, labels)
    idx = _hysteresis_kernel(state, labels, surv, w, np.empty(len(surv), np.int64))
    return state.view(bool), labels, idx


def _nms_hysteresis_numpy(gx, gy, mag2, low, high):
    """Vectorised NMS over the candidates above ``low``, hysteresis by connected components.

    ``mag2``: the squared magnitude (:func:`_magnitude2_numpy`), compared as the compiled path
    compares it (with the squared thresholds)."""
    mag = mag2
    low, high = _threshold2(low), _threshold2(high)
    h, w = mag.shape
    # NMS reads neighbours at +-1 px: candidates keep off the 1-px border so every read is in
    # bounds (a boolean mask is edited, not a copy of the float magnitude: 16 Mpx tiles).
    above = mag >= low
    above[0, :] = above[-1, :] = False
    above[:, 0] = above[:, -1] = False
    cand = np.flatnonzero(above)
    del above
    flat = mag.ravel()

    labels_c = label_phase(gx.ravel()[cand], gy.ravel()[cand])
    off = (_SECTOR_OFFSET_X + _SECTOR_OFFSET_Y * w)[labels_c & 3]  # flat step along the gradient
    m0 = flat[cand]
    # Strict on one side, non-strict on the other: a two-pixel plateau keeps exactly one pixel.
    keep = (m0 > flat[cand - off]) & (m0 >= flat[cand + off])
    nms = cand[keep]
    labels_n = labels_c[keep]

    # Hysteresis: 8-connected components of the thinned mask holding at least one strong pixel.
    thin = np.zeros(h * w, np.uint8)
    thin[nms] = 1
    ncomp, comp = cv2.connectedComponents(thin.reshape(h, w), connectivity=8, ltype=cv2.CV_32S)
    comp_n = comp.ravel()[nms]
    del comp
    strong = np.zeros(ncomp, bool)
    strong[comp_n[flat[nms] >= high]] = True
    sel = strong[comp_n]
    final = nms[sel]

    thin[nms[~sel]] = 0  # the thinned mask becomes the final one
    labels = np.zeros(h * w, np.uint8)
    labels[final] = labels_n[sel]
    return thin.view(bool).reshape(h, w), labels.reshape(h, w), final


# The four kinds of redundant staircase pixel, as flat offsets (in units of (1, w)) of the two
# perpendicular 4-neighbours A and B it has, and of the pixel X diagonally beyond it that must be
# empty (X is the only neighbour of p adjacent to neither A nor B, so removing p keeps every other
# neighbour connected through A or B, and A with B through their common corner).
_STAIR_KINDS = (  # (A dx, A dy, B dx, B dy, X dx, X dy)
    (-1, 0, 0, 1, 1, -1),   # west + south, north-east empty
    (1, 0, 0, -1, -1, 1),   # east + north, south-west empty
    (1, 0, 0, 1, -1, -1),   # east + south, north-west empty
    (-1, 0, 0, -1, 1, 1),   # west + north, south-east empty
)


def _thin_staircases(mask: np.ndarray, labels: np.ndarray) -> None:
    """Remove the redundant pixel of every step of 2-px thick diagonal edges, in place.

    Sector NMS (both paths, as in cv2.Canny) compares a pixel of a near-45-degree edge with its
    diagonal neighbours only, so both pixels of each stair step survive: a 4-connected band two
    pixels thick. Tracked, such a band gives long pure-diagonal runs that swing by a pixel to
    either side of the edge, which the direction filter then splits. Only pixels of diagonal
    phase (odd labels) are candidates. The four kinds of step are removed one after the other,
    each kind in one vectorised pass; within a pass, the empty-X condition is what keeps
    simultaneous removals from cutting a line (if A is removed too, A's own X is p's neighbour
    next to A, which then must be empty). The tests check that an outline stays one
    8-connected component.
    """
    h, w = mask.shape
    m = mask.ravel()
    lab = labels.ravel()
    # both NMS paths keep off the 1-px border, so every neighbour read below is in bounds
    idx = np.flatnonzero(m)
    idx = idx[(lab[idx] & 1) == 1]
    for adx, ady, bdx, bdy, xdx, xdy in _STAIR_KINDS:
        a, b, x = adx + ady * w, bdx + bdy * w, xdx + xdy * w
        drop = m[idx + a] & m[idx + b] & ~m[idx + x]
        m[idx[drop]] = False
        lab[idx[drop]] = 0
        idx = idx[~drop]


_STAIR_TABLE = np.array(_STAIR_KINDS, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def _thin_kernel(m, lab, idx, w, kinds, cand):
    """Compiled :func:`_thin_staircases` on the list ``idx`` of edge pixels; returns the kept,
    compacted in place at the front of ``idx`` (a view of it: no 16 MB array of fresh pages).

    ``m`` is the mask as 0/1 uint8. Each kind is decided for all candidates on the mask as it
    was before that kind's pass and only then applied, exactly as the vectorised passes do.
    Candidates must also have a horizontal and a vertical 4-neighbour: removals only ever take
    neighbours away, so a pixel without both can never become removable (an exact pre-filter
    that leaves a third of the diagonal-phase pixels). ``cand``: scratch of ``len(idx)``.
    """
    nc = 0
    for p in idx:
        cand[nc] = p
        nc += lab[p] & 1 & (m[p - 1] | m[p + 1]) & (m[p - w] | m[p + w])
    drop = np.empty(nc, np.uint8)
    for k in range(kinds.shape[0]):
        a = kinds[k, 0] + kinds[k, 1] * w
        b = kinds[k, 2] + kinds[k, 3] * w
        x = kinds[k, 4] + kinds[k, 5] * w
        for i in range(nc):
            p = cand[i]
            drop[i] = m[p + a] & m[p + b] & (m[p + x] ^ 1)
        j = 0
        for i in range(nc):  # branch-free: clear the dropped, compact the others
            p = cand[i]
            d = drop[i]
            m[p] &= d ^ 1
            lab[p] &= d - np.uint8(1)
            cand[j] = p
            j += 1 - d
        nc = j
    n = 0
    for i in range(len(idx)):  # in place: n <= i, so idx[i] is read before any write there
        p = idx[i]
        idx[n] = p
        n += m[p]
    return idx[:n]


def _thin_list(m: np.ndarray, lab: np.ndarray, idx: np.ndarray, w: int) -> np.ndarray:
    """:func:`_thin_staircases` on flat views ``m`` (bool), ``lab`` given the edge pixels
    ``idx`` (overwritten: the kept pixels are returned as its front, in order)."""
    return _thin_kernel(m.view(np.uint8), lab, idx, w, _STAIR_TABLE,
                        scratch_array("edges.thin", len(idx), np.int64))


#: Largest gradient component handed to cv2.Canny as int16. Not 32767: OpenCV's L2 magnitude
#: (dx^2 + dy^2 in int arithmetic) overflows from about 23000 on, which silently drops the
#: strongest edge pixels; 16000 keeps a factor-2 margin and still quantises to 1/16000 of the
#: largest gradient.
_CANNY_INT16_MAX = 16000.0


def _nms_hysteresis_opencv(gx, gy, low, high):
    """NMS and hysteresis by ``cv2.Canny``'s (dx, dy) overload on the float gradients.

    The gradients are scaled so the largest component is ``_CANNY_INT16_MAX`` and rounded to
    int16: the quantisation is 1/16000 of the tile's largest gradient, far below any threshold,
    so the float dynamic range is kept. The edge pixels agree with the numpy path's to about
    0.01% on YorkUrban (ties and rounding; ``tests/test_edges.py`` checks 99.5%), and NMS plus
    hysteresis is about 3x faster there and 2x on a 16-Mpixel tile.
    """
    h, w = gx.shape
    lo_x, hi_x, _, _ = cv2.minMaxLoc(gx)  # no |g| temporaries
    lo_y, hi_y, _, _ = cv2.minMaxLoc(gy)
    gmax = max(-lo_x, hi_x, -lo_y, hi_y)
    if not gmax > 0 or high > math.sqrt(2.0) * gmax:  # no pixel can reach the high threshold
        return np.zeros((h, w), bool), np.zeros((h, w), np.uint8), np.zeros(0, np.int64)
    scale = _CANNY_INT16_MAX / gmax
    dx = cv2.multiply(gx, scale, dtype=cv2.CV_16S)  # one pass: scale, round, saturate
    dy = cv2.multiply(gy, scale, dtype=cv2.CV_16S)
    # Canny clamps (L2) thresholds at 32767 before squaring them; beyond that no pixel is strong
    lo_s, hi_s = min(low * scale, 32767.0), min(high * scale, 32767.0)
    edges = cv2.Canny(dx, dy, lo_s, hi_s, L2gradient=True)
    # keep off the 1-px border, as the numpy path does (tracking and sub-pixel fits need it)
    edges[0, :] = edges[-1, :] = 0
    edges[:, 0] = edges[:, -1] = 0
    np.minimum(edges, 1, out=edges)  # Canny writes 0/255: make it 0/1, a valid bool buffer
    mask = edges.view(bool)  # (and flatnonzero on bool is twice as fast as on uint8)
    idx = np.flatnonzero(mask)
    labels = np.zeros(h * w, np.uint8)
    labels[idx] = label_phase(gx.ravel()[idx], gy.ravel()[idx])
    return mask, labels.reshape(h, w), idx.astype(np.int64)


def subpixel_positions(edges: EdgeMap, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Sub-pixel edge positions of given edge pixels by a parabola fit across the edge.

    The magnitude at the pixel and its two NMS neighbours along the gradient sector is fitted by
    a parabola; its vertex (clipped to half a step) moves the pixel along that sector step.

    Parameters
    ----------
    edges : EdgeMap
    xs, ys : (N,) int ndarray
        Column and row of edge pixels (pixels on the image border keep their centre).

    Returns
    -------
    (N, 2) float64 ndarray
        x, y positions.
    """
    return sample_edges(edges, xs, ys)[0]


def sample_edges(edges: EdgeMap, xs: np.ndarray, ys: np.ndarray, subpixel: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions, gradients and magnitudes of given pixels, in one compiled pass.

    Parameters
    ----------
    edges : EdgeMap
    xs, ys : (N,) int ndarray
        Column and row of pixels (one outside the image gets zero gradient and its centre).
    subpixel : bool
        Positions by :func:`subpixel_positions`' parabola fit, else the pixel centres.

    Returns
    -------
    pos : (N, 2) float64 ndarray
    gx, gy, magnitude : (N,) float32 ndarray
        As in :class:`EdgeMap`, at the pixels (the magnitude computed there, the full image's
        :attr:`EdgeMap.magnitude` is not needed).
    """
    xs = np.asarray(xs)
    ys = np.asarray(ys)
    if xs.dtype != np.int32 or ys.dtype != np.int32:  # (chains' int32 are taken as they are)
        xs = xs.astype(np.int64)
        ys = ys.astype(np.int64)
    if xs.shape != ys.shape or xs.ndim != 1:
        raise ValueError("xs and ys must be 1-D arrays of one length")
    pos = np.empty((len(xs), 2))
    g = np.empty((3, len(xs)), np.float32)
    _sample_kernel(edges.gx, edges.gy, edges.labels, xs, ys, bool(subpixel), pos, g)
    return pos, g[0], g[1], g[2]


@_intrinsic
def _prefetch(typingctx, arr, i, j):
    """``prefetch(arr, i, j)``: a read hint for element ``arr[i, j]`` (LLVM's prefetch, high
    locality); no effect on results, no fault on any address (indices must be in bounds for
    the hint to be useful, not for safety)."""
    sig = numba.types.void(arr, numba.types.intp, numba.types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = _cgutils.get_item_pointer(context, builder, aryty, ary, [args[1], args[2]],
                                        wraparound=False, boundscheck=False)
        i8p = _ir.IntType(8).as_pointer()
        i32 = _ir.IntType(32)
        fnty = _ir.FunctionType(_ir.VoidType(), [i8p, i32, i32, i32])
        fn = _cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        # (address, read, locality 3 = keep in all cache levels, data cache)
        builder.call(fn, [builder.bitcast(ptr, i8p), _ir.Constant(i32, 0), _ir.Constant(i32, 3),
                          _ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


#: :func:`_sample_kernel` requests the gradients of the pixel this many places ahead in the
#: list: chain pixels follow edges, so a vertical run touches new cache lines of gx and gy
#: (three rows each) at every pixel, and the out-of-order window alone keeps only a few of
#: those misses in flight (dense 4096^2 tile, 1.4 M chain pixels: 66 -> 46 ms; 8..64 ahead
#: all within 2 ms of each other).
_PREFETCH_AHEAD = 16


@numba.njit(cache=True, nogil=True, inline="always")
def _prefetch_pixel(gx, gy, labels, x, y, h, w):  # pragma: no cover - compiled
    # The three gradient rows and the label :func:`_sample_pixel` reads at (x, y), clamped into
    # the image: a hint only, no effect on results (inlined: no call, no reference counting).
    qx = min(max(x, 0), w - 1)
    qy = min(max(y, 1), h - 2)
    _prefetch(gx, qy - 1, qx)
    _prefetch(gx, qy, qx)
    _prefetch(gx, qy + 1, qx)
    _prefetch(gy, qy - 1, qx)
    _prefetch(gy, qy, qx)
    _prefetch(gy, qy + 1, qx)
    _prefetch(labels, qy, qx)


@numba.njit(cache=True, nogil=True, inline="always")
def _sample_pixel(gx, gy, labels, x, y, subpixel, h, w):  # pragma: no cover - compiled
    # (gx, gy, |g|, px, py) of edge pixel (x, y): the gradient and, with subpixel, the position
    # moved across the edge to the parabola's maximum of |g| along the gradient sector (as
    # _subpixel_positions_numpy); outside the image zeros and the pixel itself. Inlined into
    # _sample_kernel and lines._hough_kernel.
    #
    # Every read is unconditional, at indices clamped into the image, and the results are
    # selected after, in one return: numba counts the references of the arrays an inlined
    # helper receives with atomic operations unless its body has one exit and no branch around
    # the reads, and with the reads under `if`s and two returns (as this was written first)
    # those took half of the sampling kernel's time (dense 4096^2 tile, 1.4 M chain pixels:
    # 109 -> 58 ms). The numbers are the same: the clamps change no index of a pixel whose
    # values are used.
    inside = x >= 0 and y >= 0 and x < w and y < h
    xc = min(max(x, 0), w - 1)
    yc = min(max(y, 0), h - 1)
    a = gx[yc, xc]
    b = gy[yc, xc]
    sec = labels[yc, xc] & 3
    ox = _SECTOR_OFFSET_X[sec]  # (global arrays: frozen into the kernel as constants)
    oy = _SECTOR_OFFSET_Y[sec]
    xm = min(max(xc - ox, 0), w - 1)
    ym = min(max(yc - oy, 0), h - 1)
    xp = min(max(xc + ox, 0), w - 1)
    yp = min(max(yc + oy, 0), h - 1)
    m0 = _hypot32(a, b)
    mm = np.float64(_hypot32(gx[ym, xm], gy[ym, xm]))
    mp = np.float64(_hypot32(gx[yp, xp], gy[yp, xp]))
    den = mm - 2.0 * np.float64(m0) + mp
    # den < 0 at a strict maximum; elsewhere (flat top) stay on the pixel centre
    s = min(max(0.5 * (mm - mp) / den, -0.5), 0.5) if den < 0 else 0.0
    s = s if subpixel and x > 0 and y > 0 and x < w - 1 and y < h - 1 else 0.0
    z = np.float32(0.0)
    return (a if inside else z, b if inside else z, m0 if inside else z,
            x + s * ox if inside else np.float64(x), y + s * oy if inside else np.float64(y))


@numba.njit(cache=True, nogil=True)
def _sample_kernel(gx, gy, labels, xs, ys, subpixel, pos, g):
    h, w = gx.shape
    n = len(xs)
    for i in range(n):
        j = i + _PREFETCH_AHEAD
        if j < n and h > 2:
            _prefetch_pixel(gx, gy, labels, np.int64(xs[j]), np.int64(ys[j]), h, w)
        a, b, m0, px, py = _sample_pixel(gx, gy, labels, np.int64(xs[i]), np.int64(ys[i]),
                                         subpixel, h, w)
        g[0, i] = a
        g[1, i] = b
        g[2, i] = m0
        pos[i, 0] = px
        pos[i, 1] = py


def _subpixel_positions_numpy(edges: EdgeMap, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Reference of :func:`subpixel_positions` (vectorised numpy over the full magnitude)."""
    xs = np.asarray(xs, np.int64)
    ys = np.asarray(ys, np.int64)
    h, w = edges.shape
    if len(xs) == 0:
        return np.zeros((0, 2))
    # flat indexing: several times faster than 2-D fancy indexing
    idx = ys * w + xs
    sec = edges.labels.ravel()[idx] & 3
    off = _SECTOR_OFFSET_X[sec] + _SECTOR_OFFSET_Y[sec] * w
    if xs.min() < 1 or ys.min() < 1 or xs.max() > w - 2 or ys.max() > h - 2:
        # border pixels (never produced by detect_edges) keep their centre
        inside = (xs > 0) & (xs < w - 1) & (ys > 0) & (ys < h - 1)
        off = np.where(inside, off, 0)
    m = edges.magnitude.ravel()
    mm = m[idx - off].astype(np.float64)
    m0 = m[idx].astype(np.float64)
    mp = m[idx + off].astype(np.float64)
    den = mm - 2.0 * m0 + mp
    num = 0.5 * (mm - mp)
    # den < 0 at a strict maximum; elsewhere (flat top) stay on the pixel centre
    s = np.where(den < 0, num / np.where(den < 0, den, -1.0), 0.0)
    np.clip(s, -0.5, 0.5, out=s)
    out = np.empty((len(xs), 2))
    out[:, 0] = xs + s * _SECTOR_OFFSET_X[sec]
    out[:, 1] = ys + s * _SECTOR_OFFSET_Y[sec]
    return out
