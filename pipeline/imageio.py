"""Reading image tiles: PNG, JPEG, TIFF; 8- or 16-bit; 1, 3 or 4 bands.

Untrusted bytes are checked before they are decoded: the format is recognised from its magic
number, and the pixel count is read from the header (PNG IHDR, JPEG SOF, TIFF IFD) and compared
with the limit, so a decompression bomb is refused without allocating its pixels.

The intensity the edge detector sees is a float32 image on a 0..255 grey-level scale. It is float
so that 16-bit data keeps its dynamic range: a naive ``/256`` would quantise a 12-bit ADS40 band
with values 1000..1040 to ~ 4 grey levels; a robust percentile stretch to float keeps all 40.

Speed (a dense 4096^2 tile, single thread): plain PNGs are inflated by ISA-L when the optional
``isal`` package is installed (~135 ms instead of cv2's ~420 ms, inflated and unfiltered in
cache-sized chunks; see ``_decode_png_fast``), and the intensity is one compiled pass over the
interleaved pixels (8-bit RGB ~20 ms, other layouts ~25-40 ms, instead of ~150-190 ms for three
float copies and the arithmetic), bit-identical to :func:`intensity_image_reference`.
"""
from __future__ import annotations

import io
import math
import struct
import warnings
from dataclasses import dataclass

import numba
import numpy as np

from .errors import (ImageDecodeError, InputError, LimitExceededError, ParameterError,
                     UnsupportedMediaError)
from .params import param
from .scratch import scratch_array

__all__ = [
    "Tile",
    "ImageParams",
    "sniff_format",
    "read_header",
    "load_image",
    "band_names",
    "intensity_image",
    "intensity_image_reference",
    "valid_mask",
    "valid_mask_reference",
    "rgb_image",
    "DEFAULT_MAX_PIXELS",
]

DEFAULT_MAX_PIXELS = 100_000_000
BAND_NAMES = ("nir", "r", "g", "b", "gray", "alpha")
_DEFAULT_BANDS = {1: ("gray",), 3: ("r", "g", "b"), 4: ("nir", "r", "g", "b")}


@dataclass(frozen=True)
class ImageParams:
    """How a tile's bands are read and turned into the edge detector's intensity."""

    bands: str | None = param(
        None,
        "Comma-separated band names in file order, from nir, r, g, b, gray, alpha "
        "(default: gray for 1 band, r,g,b for 3, nir,r,g,b for 4: the ADS40 order)",
    )
    intensity: str = param(
        "luminance",
        "What the edge detector sees: 'luminance' (Rec. 601 luma of R, G, B) or one band name",
        choices=("luminance",) + BAND_NAMES[:5],
    )
    stretch: str = param(
        "auto",
        "Intensity scaling to the 0..255 float scale: 'auto' (8-bit as is; 16-bit by percentile), "
        "'percentile' (always), 'none' (8-bit as is, 16-bit divided by 257)",
        choices=("auto", "percentile", "none"),
    )
    stretch_low_pct: float = param(0.5, "Lower percentile of the stretch (%)", ge=0, lt=50)
    stretch_high_pct: float = param(99.5, "Upper percentile of the stretch (%)", gt=50, le=100)
    nodata: float | None = param(
        None,
        "Pixel value that marks 'no data' (a strip's collar, a mosaic's gaps) where EVERY band "
        "has it; null: the TIFF's GDAL_NODATA tag when there is one. No-data pixels (and "
        "pixels whose 'alpha' band is 0 or that the TIFF's internal mask marks) are left out "
        "of the stretch, give no edges, and are never projected onto the model (as if outside "
        "the tile)",
        ge=-1e12, le=1e12, kind=float)
    nodata_mask: bool = param(
        True, "Read a TIFF's internal mask (a mask page, as GDAL writes with "
              "GDAL_TIFF_INTERNAL_MASK): its 0 pixels hold no data")
    nodata_margin_px: int = param(
        3, "Edges within this distance (px) of a no-data pixel are dropped: the step at the "
           "data's boundary is no edge of the scene (Canny's smoothing spreads it ~2 px)",
        ge=0, le=32)

    def validate(self) -> None:
        if self.bands is not None:
            names = [b.strip().lower() for b in self.bands.split(",")]
            bad = [b for b in names if b not in BAND_NAMES]
            if bad or not names:
                raise ParameterError(
                    f"params.bands has unknown band name(s) {bad}; use {list(BAND_NAMES)}"
                )
            if len(set(names)) != len(names):
                raise ParameterError("params.bands names a band twice")


@dataclass(frozen=True)
class Tile:
    """A decoded tile.

    Attributes
    ----------
    pixels : (H, W, C) uint8 or uint16
        Bands in file order (RGB order for PNG/JPEG colour, not OpenCV's BGR).
    format : str
        ``"png"``, ``"jpeg"`` or ``"tiff"``.
    geotransform : tuple or None
        ``(x0, dx, y0, dy)`` when the TIFF is georeferenced by a tie point and pixel scale, or
        by a ModelTransformation without rotation: pixel ``(col, row)`` is at world
        ``(x0 + col * dx, y0 + row * dy)`` (pixel-centre frame; GTRasterTypeGeoKey
        PixelIsPoint honoured). None otherwise (a rotated raster stays in the pixel frame).
    nodata : float or None
        The TIFF's GDAL_NODATA value (tag 42113), when it declares one.
    mask : (H, W) bool ndarray or None
        The TIFF's internal transparency mask (a mask page of the image's size, as GDAL writes
        with GDAL_TIFF_INTERNAL_MASK): True where the pixel holds data.
    """

    pixels: np.ndarray
    format: str
    geotransform: tuple[float, float, float, float] | None = None
    nodata: float | None = None
    mask: np.ndarray | None = None

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def bands(self) -> int:
        return int(self.pixels.shape[2])

    @property
    def dtype(self) -> str:
        return str(self.pixels.dtype)


def sniff_format(data: bytes) -> str:
    """Recognise PNG, JPEG or TIFF from the magic number.

    Raises
    ------
    ImageDecodeError
        For empty data.
    UnsupportedMediaError
        For anything that is not PNG, JPEG or TIFF.
    """
    if not data:
        raise ImageDecodeError("the image part is empty")
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    raise UnsupportedMediaError(
        "the image part is not PNG, JPEG or TIFF (unrecognised magic number "
        f"{data[:8].hex()!r}); Sideview reads PNG, JPEG and TIFF"
    )


def _png_header(data: bytes) -> tuple[int, int]:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageDecodeError("truncated PNG: no IHDR chunk")
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def _jpeg_header(data: bytes) -> tuple[int, int]:
    # Walk the marker segments up to the first start-of-frame (SOF0..SOF15 except DHT, JPG, DAC).
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ImageDecodeError("corrupt JPEG: bad marker sequence")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seglen = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        if marker == 0xDA:
            break
        i += 2 + seglen
    raise ImageDecodeError("truncated or corrupt JPEG: no frame header found")


def _tiff_pages(data: bytes):
    import tifffile

    try:
        tf = tifffile.TiffFile(io.BytesIO(data))
    except Exception as exc:  # tifffile raises many types for hostile headers
        raise ImageDecodeError(f"truncated or corrupt TIFF: {exc}") from None
    if not tf.pages:
        tf.close()
        raise ImageDecodeError("the TIFF has no image")
    return tf


def read_header(data: bytes) -> tuple[str, int, int]:
    """Return ``(format, width, height)`` from the header alone, without decoding pixels."""
    fmt = sniff_format(data)
    if fmt == "png":
        w, h = _png_header(data)
    elif fmt == "jpeg":
        w, h = _jpeg_header(data)
    else:
        with _tiff_pages(data) as tf:
            page = tf.pages.first
            w, h = int(page.imagewidth), int(page.imagelength)
    return fmt, w, h


def _pixel_is_point(tf) -> bool:
    """GTRasterTypeGeoKey = RasterPixelIsPoint (2): the georeference refers to pixel centres,
    not corners. A GeoKey directory that cannot be read counts as the default (PixelIsArea)."""
    try:
        meta = tf.geotiff_metadata or {}
        return int(meta.get("GTRasterTypeGeoKey", 1)) == 2
    except Exception:  # a hostile or odd key directory: the GeoTIFF default
        return False


def _geotransform(tf) -> tuple[float, float, float, float] | None:
    """``(x0, dx, y0, dy)`` of the pixel centres from ModelPixelScale + ModelTiepoint, or from a
    ModelTransformation without rotation; None when absent, malformed or rotated (the output
    then stays in the pixel frame, ``georeferenced: false``)."""
    page = tf.pages.first
    tags = page.tags
    scale = tags.get(33550)  # ModelPixelScaleTag
    tie = tags.get(33922)  # ModelTiepointTag
    matrix = tags.get(34264)  # ModelTransformationTag (4 x 4, row-major)
    try:
        if scale is not None and tie is not None:
            sx, sy = float(scale.value[0]), float(scale.value[1])
            i, j, _, x, y, _ = (float(v) for v in tie.value[:6])
            # raster (i, j) -> model (x, y), y growing upwards (the tie point's convention)
            ax, ay, dx, dy = x - i * sx, y + j * sy, sx, -sy
        elif matrix is not None:
            m = [float(v) for v in matrix.value[:16]]
            if len(m) < 16 or m[1] != 0.0 or m[4] != 0.0:
                return None  # rotated or sheared: (x0, dx, y0, dy) cannot hold it
            ax, dx, ay, dy = m[3], m[0], m[7], m[5]
        else:
            return None
    except Exception:
        return None
    if not all(math.isfinite(v) for v in (ax, ay, dx, dy)) or dx == 0.0 or dy == 0.0:
        return None
    if _pixel_is_point(tf):
        return (ax, dx, ay, dy)  # already the pixel centres
    # PixelIsArea (the default): the georeference is the pixel's corner; shift to its centre.
    return (ax + 0.5 * dx, dx, ay + 0.5 * dy, dy)


def load_image(data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> Tile:
    """Decode an untrusted PNG, JPEG or TIFF tile.

    Parameters
    ----------
    data : bytes
        The file as posted.
    max_pixels : int
        Refuse images with more pixels than this, before decoding.

    Returns
    -------
    Tile

    Raises
    ------
    ImageDecodeError
        Empty, truncated or corrupt data; a layout other than 1, 3 or 4 bands of uint8/uint16.
    UnsupportedMediaError
        Not PNG, JPEG or TIFF.
    LimitExceededError
        More than ``max_pixels`` pixels.
    """
    fmt, w, h = read_header(data)
    if w <= 0 or h <= 0:
        raise ImageDecodeError(f"the image declares an empty size {w} x {h}")
    if w * h > max_pixels:
        raise LimitExceededError(
            f"the image declares {w} x {h} = {w * h:,} pixels, over the limit of {max_pixels:,}"
        )
    geo = nodata = mask = None
    if fmt == "tiff":
        pixels, geo, nodata, mask = _decode_tiff(data, w, h)
    else:
        pixels = _decode_png_fast(data) if fmt == "png" and _FAST_INFLATE else None
        if pixels is None:
            pixels = _decode_cv(data, fmt)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.dtype not in (np.uint8, np.uint16):
        raise ImageDecodeError(
            f"unsupported sample type {pixels.dtype}; Sideview reads 8- or 16-bit unsigned integers"
        )
    if pixels.shape[2] not in (1, 3, 4):
        raise ImageDecodeError(
            f"the image has {pixels.shape[2]} bands; Sideview reads 1 (grey), 3 (R, G, B) or "
            "4 (NIR, R, G, B, or as params.bands says)"
        )
    if pixels.shape[:2] != (h, w):
        raise ImageDecodeError("the decoded size differs from the declared size")
    return Tile(np.ascontiguousarray(pixels), fmt, geo, nodata, mask)


def _decode_cv(data: bytes, fmt: str) -> np.ndarray:
    import cv2

    buf = np.frombuffer(data, np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageDecodeError(f"truncated or corrupt {fmt.upper()} (the decoder gave up)")
    # cv2.cvtColor swaps the channels into a new contiguous array ~5x faster than numpy's
    # flipped view followed by the contiguous copy load_image needs (12 vs 64 ms at 4096^2)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    elif img.ndim == 3 and img.shape[2] == 2:
        pass  # grey + alpha: refused by the band check with a clear message
    return img


# ---------------------------------------------------------------- PNG: a fast path for plain files
#
# Decoding a dense 4096^2 RGB PNG is inflate-bound: cv2.imdecode spends ~420 ms, ~340 of them in
# zlib's inflate. ISA-L's inflate (the `isal` package) does the same stream in ~115 ms, and the
# PNG row filters are one compiled pass, so a *plain* PNG -- 8/16-bit grey, RGB or RGBA, not
# interlaced, no palette or tRNS, not animated, well-formed to the last byte (chunk lengths,
# CRCs, one complete zlib stream of exactly the expected size, IEND last) -- is decoded here, to
# the same pixels as cv2.imdecode(IMREAD_UNCHANGED) gives (tests/test_imageio.py compares every
# filter type). Anything else, including every malformed file, goes to cv2 as before, so errors
# and unusual layouts keep cv2's behaviour. Without `isal` this path is off (zlib's inflate
# would make it no faster than cv2).
try:  # optional dependency
    from isal import isal_zlib as _FAST_INFLATE
except ImportError:  # pragma: no cover - depends on the environment
    _FAST_INFLATE = None

_PNG_BANDS = {0: 1, 2: 3, 6: 4}  # colour type -> samples per pixel (grey, RGB, RGBA)


def _decode_png_fast(data: bytes, inflate=None) -> np.ndarray | None:
    """Decode a plain PNG (see above) to (H, W, C) uint8/uint16; None to leave it to cv2.

    ``inflate`` is a zlib-compatible module (default: ISA-L's); the tests pass ``zlib``.
    """
    z = inflate or _FAST_INFLATE
    if z is None:
        return None
    mv = memoryview(data)
    n = len(data)
    if n < 8 + 25 + 12 or data[12:16] != b"IHDR" or data[8:12] != b"\x00\x00\x00\x0d":
        return None
    if z.crc32(mv[12:29]) != struct.unpack(">I", data[29:33])[0]:
        return None
    w, h, depth, ctype, comp, filt, interlace = struct.unpack(">IIBBBBB", data[16:29])
    if (depth not in (8, 16) or ctype not in _PNG_BANDS or comp or filt or interlace
            or w == 0 or h == 0):
        return None
    bands = _PNG_BANDS[ctype]
    bpp = bands * depth // 8
    stride = w * bpp
    parts = []
    pos, seen_idat, idat_done = 33, False, False
    while True:
        if pos + 12 > n:
            return None
        length, ctag = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 8 + length
        if length > 0x7FFFFFFF or end + 4 > n:
            return None
        if ctag == b"IDAT":
            if idat_done:
                return None  # IDAT chunks must be consecutive
            seen_idat = True
            body = mv[pos + 4:end]  # type + data, what the CRC covers
            if z.crc32(body) != struct.unpack(">I", data[end:end + 4])[0]:
                return None
            parts.append(body[4:])
        else:
            if seen_idat:
                idat_done = True
            if ctag == b"IEND":
                if length != 0 or end + 4 != n:
                    return None
                break
            # critical chunks (PLTE, ...) and those that change the pixels cv2 returns
            if not (ctag[0] & 0x20) or ctag in (b"tRNS", b"acTL", b"fcTL", b"fdAT"):
                return None
        pos = end + 4
    if not parts:
        return None
    dtype = np.uint8 if depth == 8 else np.uint16
    pixels = scratch_array("png.pixels", (h, w, bands), dtype)  # see pipeline.scratch
    # 16-bit samples are big-endian in the file: the kernel stores each byte pair swapped,
    # which gives native little-endian uint16 (as cv2 does) without a second pass
    swap = int(depth == 16 and np.little_endian)
    if not _inflate_unfilter(z, parts, h, stride, bpp, swap, pixels.reshape(-1).view(np.uint8)):
        return None  # a bad stream or filter type: cv2 reports it
    return pixels


#: Streaming inflate: IDAT data is joined and inflated about this many bytes at a time, and
#: the rows are unfiltered as soon as they are out, while in cache. One call on the whole
#: stream allocated the 50 MB of a 4096^2 RGB tile's filtered rows afresh (page faults, ~15
#: ms) and read them back from memory; now only these small buffers are reused.
_INFLATE_IN = 1 << 18
_INFLATE_OUT = 1 << 19


def _inflate_unfilter(z, parts, h: int, stride: int, bpp: int, swap: int, out: np.ndarray
                      ) -> bool:
    """Inflate the IDAT ``parts`` (one zlib stream) and unfilter its ``h`` rows into ``out``.

    False unless the stream is one complete zlib stream of exactly ``h * (stride + 1)``
    bytes with nothing after it and every filter type valid. Never inflates past that size
    plus one byte (a bomb stops there), nor more than ``_INFLATE_OUT`` bytes at a time.
    """
    row = stride + 1
    expected = h * row
    dec = z.decompressobj()
    stage = np.empty(_INFLATE_OUT + row, np.uint8)  # a partial row carried + one output chunk
    tmp = np.empty(3 * stride, np.uint8)  # the Sub filter's prefix sums
    carry = 0  # bytes of an incomplete row at the front of stage
    y = 0  # rows done
    produced = 0
    i = 0  # next part
    tail = b""
    full = False  # the last call filled its output: more may be pending without more input
    while not dec.eof:
        if not tail:
            if i == len(parts):
                if not full:
                    break
            else:
                j, size = i, 0  # join parts up to ~_INFLATE_IN bytes (one cache-sized copy)
                while j < len(parts) and (size == 0 or size + len(parts[j]) <= _INFLATE_IN):
                    size += len(parts[j])
                    j += 1
                tail = parts[i] if j == i + 1 else b"".join(parts[i:j])
                i = j
        want = min(_INFLATE_OUT, expected + 1 - produced)  # >= 1: 0 would mean "no limit"
        fed = len(tail)
        chunk = dec.decompress(tail, want)
        tail = dec.unconsumed_tail
        n = len(chunk)
        if n == 0 and fed and len(tail) == fed:
            return False  # no progress at all: never loop on a hostile stream
        full = n == want
        produced += n
        if produced > expected:
            return False
        if n:
            stage[carry:carry + n] = np.frombuffer(chunk, np.uint8)
            k = (carry + n) // row
            if k and not _png_unfilter_rows(stage, y, k, stride, bpp, swap, out, tmp):
                return False
            y += k
            left = carry + n - k * row
            stage[:left] = stage[k * row:carry + n]
            carry = left
    rest = any(len(p) for p in parts[i:])
    return bool(dec.eof and produced == expected and not dec.unused_data and not tail
                and not rest and y == h)


@numba.njit(cache=True, nogil=True)
def _sub_prefix(raw, s, stride, bpp, tmp, out, d):
    """The Sub filter of the row ``raw[s:s + stride]`` into ``out[d:d + stride]`` (bytes in file
    order): the prefix sums ``x[i] += x[i - k]`` for k = bpp, 2 bpp, 4 bpp, ... (mod 256), the
    steps between the two halves of ``tmp``, the last one into ``out``. Unsigned indices: no
    negative-index checks, which would keep LLVM from vectorising the steps."""
    n = np.uint64(stride)
    k = np.uint64(bpp)
    # the first step reads the raw row; later ones ping-pong in tmp
    src_arr = raw
    src = np.uint64(s)
    dst = np.uint64(0)
    while True:
        last = k + k >= n
        if last:
            for i in range(k):
                out[np.uint64(d) + i] = src_arr[src + i]
            for i in range(k, n):
                out[np.uint64(d) + i] = src_arr[src + i] + src_arr[src + i - k]
            return
        for i in range(k):
            tmp[dst + i] = src_arr[src + i]
        for i in range(k, n):
            tmp[dst + i] = src_arr[src + i] + src_arr[src + i - k]
        src_arr = tmp
        src = dst
        dst = n - dst
        k += k


@numba.njit(cache=True, nogil=True)
def _png_unfilter_rows(raw, y0, h, stride, bpp, sw, out, tmp):
    """Undo the PNG row filters (None, Sub, Up, Average, Paeth) of rows ``y0 .. y0 + h`` in
    ``raw`` into ``out``.

    ``raw`` starts with ``h`` rows of a filter byte and ``stride`` bytes; ``out`` holds the
    whole image (``stride`` bytes a row), rows before ``y0`` already done (the filters read the
    row above). Byte ``i`` of a row is stored at ``i ^ sw`` (``sw = 1`` swaps 16-bit samples to
    little-endian; ``bpp`` is even then, so the left neighbour ``i - bpp`` of a stored byte is
    stored at ``(i ^ sw) - bpp``). ``tmp``: scratch of at least ``3 * stride`` bytes. Returns
    False on a filter type above 4. Average and Paeth are serial within a row (each byte needs
    its left neighbour's result), hence compiled.
    """
    if (len(raw) < h * (stride + 1) or len(out) < (y0 + h) * stride or y0 < 0 or bpp < 1
            or bpp > stride or len(tmp) < 3 * stride):
        return False
    for r in range(h):
        y = y0 + r
        s = r * (stride + 1)
        f = raw[s]
        s += 1
        d = y * stride
        u = d - stride
        first = y == 0
        if f == 0 or (f == 2 and first):
            for i in range(stride):
                out[d + (i ^ sw)] = raw[s + i]
        elif f == 1 or (f == 4 and first):  # Sub (Paeth of (left, 0, 0) is left)
            # Each byte is the sum (mod 256) of the raw bytes 0, bpp, 2 bpp, ... to its left:
            # a prefix sum with stride bpp, taken in log2(stride / bpp) doubling steps
            # (x[i] += x[i - k] for k = bpp, 2 bpp, 4 bpp, ...), each step a plain loop that
            # LLVM vectorises, where the serial running sum it replaces did about a byte per
            # cycle: the rows of a 4096^2 RGB tile (cv2.imencode writes every row as Sub)
            # 36 -> 21 ms. The same bytes: addition mod 256 is associative.
            if sw == 0:
                _sub_prefix(raw, s, stride, bpp, tmp, out, d)
            else:
                # (the steps use tmp's first two thirds, the result goes to its last)
                _sub_prefix(raw, s, stride, bpp, tmp, tmp, 2 * stride)
                for i in range(stride):
                    out[d + (i ^ sw)] = tmp[2 * stride + i]
        elif f == 2 and sw == 0:  # Up, 8-bit: unsigned indices, so that LLVM vectorises it
            for i in range(np.uint64(stride)):
                out[np.uint64(d) + i] = raw[np.uint64(s) + i] + out[np.uint64(u) + i]
        elif f == 2:
            for i in range(stride):
                j = i ^ sw
                out[d + j] = raw[s + i] + out[u + j]
        elif f == 3:
            for i in range(stride):
                j = i ^ sw
                left = np.int64(out[d + j - bpp]) if i >= bpp else np.int64(0)
                up = np.int64(0) if first else np.int64(out[u + j])
                out[d + j] = (np.int64(raw[s + i]) + ((left + up) >> 1)) & 255
        elif f == 4:
            for i in range(bpp):
                j = i ^ sw
                out[d + j] = raw[s + i] + out[u + j]  # Paeth of (0, up, 0) is up
            for i in range(bpp, stride):
                j = i ^ sw
                a = np.int64(out[d + j - bpp])
                b = np.int64(out[u + j])
                c = np.int64(out[u + j - bpp])
                p = a + b - c
                pa = abs(p - a)
                pb = abs(p - b)
                pc = abs(p - c)
                pr = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                out[d + j] = (np.int64(raw[s + i]) + pr) & 255
        else:
            return False
    return True


def _gdal_nodata(tf) -> float | None:
    """The GDAL_NODATA tag (42113, an ASCII number) of the first page, or None (absent, not a
    finite number: a hostile or odd tag is ignored, never an error)."""
    tag = tf.pages.first.tags.get(42113)
    if tag is None:
        return None
    try:
        v = float(str(tag.value).strip().strip("\x00"))
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


#: Pages looked at for an internal mask (GDAL writes it right after the image's page).
_MASK_PAGES = 8


def _internal_mask(tf, w: int, h: int) -> np.ndarray | None:
    """The first mask page (NewSubfileType bit 2) of the image's size, True where data; None
    when there is none or it cannot be read (a broken mask is no reason to refuse the tile)."""
    for i in range(1, _MASK_PAGES + 1):
        try:
            pg = tf.pages[i]
        except Exception:  # no such page (IndexError), or one that does not parse
            return None
        try:
            if not (int(pg.subfiletype) & 4) or (int(pg.imagewidth), int(pg.imagelength)) != (w, h):
                continue
            m = np.asarray(pg.asarray())
        except Exception:
            return None
        if m.ndim == 3:
            m = m[..., 0]
        return (m != 0) if m.shape == (h, w) else None
    return None


def _decode_tiff(data: bytes, w: int, h: int
                 ) -> tuple[np.ndarray, tuple | None, float | None, np.ndarray | None]:
    with _tiff_pages(data) as tf:
        page = tf.pages.first
        geo = _geotransform(tf)
        nodata = _gdal_nodata(tf)
        mask = _internal_mask(tf, w, h)
        dtype = np.dtype(page.dtype) if page.dtype is not None else None
        if dtype is None or dtype not in (np.uint8, np.uint16):
            raise ImageDecodeError(
                f"unsupported TIFF sample type {dtype}; Sideview reads 8- or 16-bit unsigned integers"
            )
        spp = int(page.samplesperpixel)
        if spp not in (1, 3, 4):
            raise ImageDecodeError(
                f"the TIFF has {spp} bands; Sideview reads 1, 3 or 4 (NIR, R, G, B)"
            )
        try:
            arr = page.asarray()
        except Exception as exc:
            raise ImageDecodeError(f"truncated or corrupt TIFF data: {exc}") from None
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[0] == spp and arr.shape[1:] == (h, w) and spp > 1:
        arr = np.moveaxis(arr, 0, -1)  # planar configuration (C, H, W) -> (H, W, C)
    if arr.ndim == 2 and spp == 1:
        arr = arr[:, :, None]
    if arr.ndim != 3:
        raise ImageDecodeError(f"unsupported TIFF layout {arr.shape}")
    return arr, geo, nodata, mask


def band_names(tile: Tile, params: ImageParams = ImageParams()) -> tuple[str, ...]:
    """The name of each band, from ``params.bands`` or the default for the band count."""
    if params.bands is None:
        return _DEFAULT_BANDS[tile.bands]
    names = tuple(b.strip().lower() for b in params.bands.split(","))
    if len(names) != tile.bands:
        raise ParameterError(
            f"params.bands names {len(names)} bands but the image has {tile.bands}"
        )
    return names


def _stretch(x: np.ndarray, lo_pct: float, hi_pct: float) -> np.ndarray:
    lo, hi = _stretch_limits(x.reshape(-1), lo_pct, hi_pct)
    out = (x - np.float32(lo)) * np.float32(255.0 / (hi - lo))
    return np.clip(out, 0.0, 255.0, out=out)


def _stretch_limits(sample: np.ndarray, lo_pct: float, hi_pct: float) -> tuple[float, float]:
    """The stretch's (lo, hi) from a flat float32 intensity (or an already strided subsample).

    Percentiles on every ``size // 1e6``-th value: exact enough for a stretch and O(1) in the
    tile size. The subsample is the one the first implementation drew from the whole
    intensity image, so the fused kernel below reproduces its limits bit for bit.
    """
    step = max(1, sample.size // 1_000_000)
    lo, hi = np.percentile(sample[::step], [lo_pct, hi_pct])
    if hi <= lo:
        hi = lo + 1.0
    return float(lo), float(hi)


def _band(tile: Tile, names: tuple[str, ...], name: str) -> np.ndarray:
    if name not in names:
        raise ParameterError(f"the image has no band {name!r} (bands: {', '.join(names)})")
    return tile.pixels[:, :, names.index(name)]


def _intensity_bands(tile: Tile, params: ImageParams) -> tuple[int, int, int] | int:
    """Band indices the intensity reads: (r, g, b) for the luminance, or one index."""
    names = band_names(tile, params)
    if params.intensity == "luminance":
        if "r" in names and "g" in names and "b" in names:
            return names.index("r"), names.index("g"), names.index("b")
        return names.index("gray" if "gray" in names else names[0])
    if params.intensity not in names:
        _band(tile, names, params.intensity)  # raises the clear ParameterError
    return names.index(params.intensity)


@numba.njit(cache=True, nogil=True)
def _intensity_kernel(pix, ir, ig, ib, lum, mode, lo, scale, out, split):
    """Band selection, luminance and scaling in one pass over the interleaved pixels.

    The float32 operations of :func:`intensity_image_reference` in the same order
    (``(wr*r + wg*g) + wb*b``, then ``(x - lo) * scale`` clipped to 0..255, or ``x / 257``),
    without fast-math, so the result is bit-identical (numpy multiplies a float32 band by
    the Python float weight in float32, NEP 50, hence the float32 weights here).
    ``mode``: 0 none, 1 stretch, 2 /257.
    """
    h, w = out.shape
    wr, wg, wb = np.float32(0.299), np.float32(0.587), np.float32(0.114)
    # The branches are hoisted out of the pixel loops, the bands are first de-interleaved into
    # float rows, and the scaling is done on the row while it is in L1: each loop then
    # vectorises (2x faster on 16-bit 4-band tiles than one loop doing it all per pixel; on
    # 8-bit RGB the direct loop is faster: ``split`` chooses).
    tmp = np.empty((3, w), np.float32)
    r, g, b = tmp[0], tmp[1], tmp[2]
    for y in range(h):
        row = out[y]
        src = pix[y]
        if lum and not split:
            for x in range(w):
                row[x] = (wr * np.float32(src[x, ir]) + wg * np.float32(src[x, ig])
                          + wb * np.float32(src[x, ib]))
        elif lum:
            for x in range(w):
                r[x] = np.float32(src[x, ir])
            for x in range(w):
                g[x] = np.float32(src[x, ig])
            for x in range(w):
                b[x] = np.float32(src[x, ib])
            for x in range(w):
                row[x] = (wr * r[x] + wg * g[x]) + wb * b[x]
        else:
            for x in range(w):
                row[x] = np.float32(src[x, ib])
        _scale_row(row, mode, lo, scale)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _scale_row(row, mode, lo, scale):  # pragma: no cover - compiled
    """The scaling of :func:`_intensity_kernel` on one row, in place (mode 1 stretch, 2 /257)."""
    z, top, d257 = np.float32(0.0), np.float32(255.0), np.float32(257.0)
    if mode == 1:
        for x in range(len(row)):
            v = (row[x] - lo) * scale
            row[x] = min(max(v, z), top)  # np.clip: minimum(maximum(x, lo), hi)
    elif mode == 2:
        for x in range(len(row)):
            row[x] = row[x] / d257


@numba.njit(cache=True, nogil=True)
def _luma_rgb_kernel(flat, mode, lo, scale, out):
    """:func:`_intensity_kernel` for the commonest tile, interleaved R, G, B in that order
    (``flat``: the C-contiguous pixels as one (H * W * 3,) array): the same float32 operations,
    bit-identical. With the band offsets constant, LLVM vectorises the stride-3 reads (a dense
    8-bit 4096^2 tile: ~11 ms instead of ~25 ms, where run-time band indices keep the loop
    scalar). ``mode``: 0 none, 1 stretch, 2 /257.
    """
    h, w = out.shape
    wr, wg, wb = np.float32(0.299), np.float32(0.587), np.float32(0.114)
    for y in range(h):
        row = out[y]
        src = flat[3 * w * y:3 * w * (y + 1)]
        for x in range(w):
            row[x] = (wr * np.float32(src[3 * x]) + wg * np.float32(src[3 * x + 1])
                      + wb * np.float32(src[3 * x + 2]))
        _scale_row(row, mode, lo, scale)
    return out


@numba.njit(cache=True, nogil=True)
def _luma_nirgb_row(src, row):
    """The luminance of one row of interleaved NIR, R, G, B (``src``: 4 values a pixel)."""
    wr, wg, wb = np.float32(0.299), np.float32(0.587), np.float32(0.114)
    for x in range(len(row)):
        row[x] = (wr * np.float32(src[4 * x + 1]) + wg * np.float32(src[4 * x + 2])
                  + wb * np.float32(src[4 * x + 3]))


@numba.njit(cache=True, nogil=True)
def _luma_nirgb_kernel(flat, mode, lo, scale, out):
    """:func:`_luma_rgb_kernel` for the ADS40 delivery, interleaved NIR, R, G, B (``flat``:
    (H * W * 4,)): bit-identical to :func:`_intensity_kernel`; the constant stride-4 reads
    vectorise (16-bit 4096^2 tile: ~44 ms instead of ~75 ms for the split loops)."""
    h, w = out.shape
    for y in range(h):
        row = out[y]
        _luma_nirgb_row(flat[4 * w * y:4 * w * (y + 1)], row)
        _scale_row(row, mode, lo, scale)
    return out


@numba.njit(cache=True, nogil=True)
def _luma_nirgb_sampled_kernel(flat, step, out, sub):
    """The unscaled luminance of interleaved NIR, R, G, B into ``out`` (as
    :func:`_luma_nirgb_kernel` with mode 0), and ``sub[k]`` = the value of flat pixel
    ``k * step``: the stretch's subsample, taken while its row is in cache instead of by a
    strided gather through the whole tile beforehand."""
    h, w = out.shape
    for y in range(h):
        row = out[y]
        _luma_nirgb_row(flat[4 * w * y:4 * w * (y + 1)], row)
        f0 = y * w
        x = (step - f0 % step) % step  # the row's first flat index divisible by step
        while x < w:
            sub[(f0 + x) // step] = row[x]
            x += step
    return out


@numba.njit(cache=True, nogil=True)
def _stretch_rows(out, lo, scale):
    """:func:`_scale_row`'s stretch (mode 1) over every row, in place."""
    for y in range(out.shape[0]):
        _scale_row(out[y], 1, lo, scale)
    return out


@numba.njit(cache=True, nogil=True)
def _nodata_kernel(pix, value, alpha, out):
    """``out[y, x]`` = every band but ``alpha`` (-1: none) of pixel (x, y) equals ``value``."""
    h, w, c = pix.shape
    for y in range(h):
        for x in range(w):
            v = True
            for k in range(c):
                if k != alpha and pix[y, x, k] != value:
                    v = False
                    break
            out[y, x] = v
    return out


def _nodata_value(tile: Tile, params: ImageParams) -> int | None:
    """The no-data value as a sample value of the tile's type, or None (none declared, or one
    no sample can hold, e.g. -9999 or 0.5 in a uint16 tile)."""
    v = params.nodata if params.nodata is not None else tile.nodata
    if v is None or not float(v).is_integer():
        return None
    top = 255 if tile.pixels.dtype == np.uint8 else 65535
    return int(v) if 0 <= v <= top else None


def valid_mask(tile: Tile, params: ImageParams = ImageParams()) -> np.ndarray | None:
    """(H, W) bool: the pixels that hold data; None when every pixel does.

    A pixel holds no data where every band (but an 'alpha' one) equals the no-data value
    (``params.nodata``, else the TIFF's GDAL_NODATA tag), as in a strip's collar or a mosaic's
    gaps, where a band named 'alpha' (``params.bands``) is 0, or where the TIFF's internal
    mask (``Tile.mask``, with ``params.nodata_mask``) is 0. One value for all bands: a pixel
    with one dark band is data.
    """
    names = band_names(tile, params)
    alpha = names.index("alpha") if "alpha" in names else -1
    value = _nodata_value(tile, params)
    bad = None
    if value is not None and tile.bands > (1 if alpha >= 0 else 0):
        bad = _nodata_kernel(tile.pixels, value, alpha, np.empty(tile.pixels.shape[:2], bool))
    if alpha >= 0:
        a0 = tile.pixels[:, :, alpha] == 0
        bad = a0 if bad is None else (bad | a0)
    if tile.mask is not None and params.nodata_mask:
        m0 = ~np.asarray(tile.mask, bool)
        bad = m0 if bad is None else (bad | m0)
    if bad is None or not bad.any():
        return None
    return ~bad


def valid_mask_reference(tile: Tile, params: ImageParams = ImageParams()) -> np.ndarray | None:
    """Plain-numpy reference of :func:`valid_mask`."""
    names = band_names(tile, params)
    keep = [k for k, n in enumerate(names) if n != "alpha"]
    value = _nodata_value(tile, params)
    bad = np.zeros(tile.pixels.shape[:2], bool)
    if value is not None and keep:
        bad |= (tile.pixels[:, :, keep] == value).all(axis=2)
    if "alpha" in names:
        bad |= tile.pixels[:, :, names.index("alpha")] == 0
    if tile.mask is not None and params.nodata_mask:
        bad |= ~np.asarray(tile.mask, bool)
    return ~bad if bad.any() else None


def _check_valid(valid, tile: Tile) -> np.ndarray | None:
    if valid is None:
        return None
    valid = np.asarray(valid, bool)
    if valid.shape != (tile.height, tile.width):
        raise ParameterError(f"valid must be ({tile.height}, {tile.width}), got {valid.shape}")
    if not (~valid).any():
        return None  # every pixel holds data: the unmasked (fast) path
    if not valid.any():
        raise InputError("the image holds no data: every pixel is no-data")
    return valid


def _data_sample(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The data's values of ``x`` on the unmasked stretch's lattice (every ``n // 1e6``-th flat
    pixel): a subsample as regular as that one, without copying the whole data out."""
    step = max(1, x.size // 1_000_000)
    k = np.arange(0, x.size, step)
    return x.reshape(-1)[k[valid.reshape(-1)[k]]]


def _fill_nodata(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """No-data pixels of the (scaled) intensity ``x`` set to the median of the data's sample,
    in place: a constant, so the only gradient there is the step at the boundary, which the
    edges drop (:func:`pipeline.edges.mask_edges`)."""
    np.copyto(x, np.float32(np.median(_data_sample(x, valid))), where=~valid)
    return x


def intensity_image(tile: Tile, params: ImageParams = ImageParams(),
                    valid: np.ndarray | None = None) -> np.ndarray:
    """The float32 intensity on a 0..255 grey-level scale that the edge detector sees.

    Luminance uses the Rec. 601 weights (as ``cv2.cvtColor`` does); a 1-band image is its own
    luminance. 16-bit data is stretched between robust percentiles, never quantised.

    One compiled pass over the interleaved pixels (no per-band float copies); the result is
    bit-identical to :func:`intensity_image_reference`.

    ``valid`` (:func:`valid_mask`): the stretch's percentiles are those of the pixels holding
    data, and the others get the data's median intensity.
    """
    valid = _check_valid(valid, tile)
    if valid is not None:
        return _intensity_masked(tile, params, valid)
    sel = _intensity_bands(tile, params)
    pix = tile.pixels
    lum = isinstance(sel, tuple)
    ir, ig, ib = sel if lum else (0, 0, sel)
    is16 = pix.dtype == np.uint16
    lo, scale, mode = 0.0, 1.0, 0
    stretch = params.stretch == "percentile" or (params.stretch == "auto" and is16)
    if (stretch and lum and (ir, ig, ib) == (1, 2, 3) and pix.ndim == 3 and pix.shape[2] == 4
            and pix.flags.c_contiguous):
        # The ADS40 delivery (16-bit NIR, R, G, B): the luminance and the stretch's subsample
        # in one pass, the limits, then the stretch in a second pass over the float rows. The
        # strided gather of the subsample through the 128 MB of a 4096^2 tile cost more than
        # that second pass (intensity 72 -> ~55 ms); the same float32 operations, identical.
        h, w, _ = pix.shape
        step = max(1, (h * w) // 1_000_000)
        out = scratch_array("intensity", (h, w), np.float32)  # see pipeline.scratch
        sub = np.empty(-(-(h * w) // step), np.float32)
        _luma_nirgb_sampled_kernel(pix.reshape(-1), step, out, sub)
        lo, hi = np.percentile(sub, [params.stretch_low_pct, params.stretch_high_pct])
        if hi <= lo:
            hi = lo + 1.0
        return _stretch_rows(out, np.float32(lo), np.float32(255.0 / (float(hi) - float(lo))))
    if stretch:
        # the limits from the subsample of the flat intensity that the reference draws,
        # computed on those pixels only
        h, w, c = pix.shape
        step = max(1, (h * w) // 1_000_000)
        if pix.flags.c_contiguous:
            # gathered into a contiguous array: the kernel below then runs with the tile's own
            # compiled signature (one less to compile or warm up) for a few ms more
            sub = np.ascontiguousarray(pix.reshape(-1, c)[::step])
        else:  # e.g. a flipped view: gather the pixels rather than copy the tile
            k = np.arange(0, h * w, step)
            sub = pix[k // w, k % w]
        # the reference's flat intensity[::step], value for value (the same kernel, unscaled)
        x = _intensity_kernel(sub[None], ir, ig, ib, lum, 0, np.float32(0), np.float32(1),
                              np.empty((1, len(sub)), np.float32), False)[0]  # one long row
        lo, hi = np.percentile(x, [params.stretch_low_pct, params.stretch_high_pct])
        if hi <= lo:
            hi = lo + 1.0
        lo, scale, mode = float(lo), 255.0 / (float(hi) - float(lo)), 1
    elif is16:
        mode = 2
    return _intensity_pass(pix, sel, mode, lo, scale)


def _intensity_pass(pix: np.ndarray, sel, mode: int, lo: float, scale: float) -> np.ndarray:
    """The intensity of ``pix`` (bands ``sel`` as :func:`_intensity_bands` gives them) scaled
    by ``mode`` (0 none, 1 stretch, 2 /257), in one compiled pass: the constant-stride kernel
    where the band layout has one, else the general one (all bit-identical)."""
    lum = isinstance(sel, tuple)
    ir, ig, ib = sel if lum else (0, 0, sel)
    is16 = pix.dtype == np.uint16
    out = scratch_array("intensity", pix.shape[:2], np.float32)  # see pipeline.scratch
    args = (mode, np.float32(lo), np.float32(scale), out)
    if lum and pix.flags.c_contiguous:
        if not is16 and (ir, ig, ib) == (0, 1, 2) and pix.shape[2] == 3:
            # 8-bit RGB (16-bit RGB: the split loops below are faster)
            return _luma_rgb_kernel(pix.reshape(-1), *args)
        if (ir, ig, ib) == (1, 2, 3) and pix.shape[2] == 4:
            return _luma_nirgb_kernel(pix.reshape(-1), *args)
    return _intensity_kernel(pix, ir, ig, ib, lum, mode, np.float32(lo), np.float32(scale), out,
                             is16)


def _intensity_masked(tile: Tile, params: ImageParams, valid: np.ndarray) -> np.ndarray:
    """:func:`intensity_image` of a tile with no-data pixels: the unscaled intensity in one
    compiled pass, the stretch's limits from the data's pixels on the usual lattice
    (:func:`_data_sample`), the scaling, then the fill (same float32 operations as the
    reference)."""
    is16 = tile.pixels.dtype == np.uint16
    out = _intensity_pass(tile.pixels, _intensity_bands(tile, params), 0, 0.0, 1.0)
    if params.stretch == "percentile" or (params.stretch == "auto" and is16):
        lo, hi = np.percentile(_data_sample(out, valid),
                               [params.stretch_low_pct, params.stretch_high_pct])
        if hi <= lo:
            hi = lo + 1.0
        _stretch_rows(out, np.float32(lo), np.float32(255.0 / (float(hi) - float(lo))))
    elif is16:
        out /= np.float32(257.0)
    return _fill_nodata(out, valid)


def intensity_image_reference(tile: Tile, params: ImageParams = ImageParams(),
                              valid: np.ndarray | None = None) -> np.ndarray:
    """Plain-numpy reference of :func:`intensity_image` (three band copies and arithmetic)."""
    names = band_names(tile, params)
    if params.intensity == "luminance":
        if "r" in names and "g" in names and "b" in names:
            r, g, b = (_band(tile, names, n).astype(np.float32) for n in ("r", "g", "b"))
            x = 0.299 * r + 0.587 * g + 0.114 * b
        else:
            x = _band(tile, names, "gray" if "gray" in names else names[0]).astype(np.float32)
    else:
        x = _band(tile, names, params.intensity).astype(np.float32)
    is16 = tile.pixels.dtype == np.uint16
    valid = _check_valid(valid, tile)
    if params.stretch == "percentile" or (params.stretch == "auto" and is16):
        if valid is None:
            x = _stretch(x, params.stretch_low_pct, params.stretch_high_pct)
        else:
            lo, hi = np.percentile(_data_sample(x, valid),
                                   [params.stretch_low_pct, params.stretch_high_pct])
            hi = hi if hi > lo else lo + 1.0
            x = (x - np.float32(lo)) * np.float32(255.0 / (float(hi) - float(lo)))
            x = np.clip(x, 0.0, 255.0, out=x)
    elif is16:
        x = x / np.float32(257.0)
    x = np.ascontiguousarray(x, dtype=np.float32)
    return x if valid is None else _fill_nodata(x, valid)


def rgb_image(tile: Tile, params: ImageParams = ImageParams()) -> np.ndarray:
    """An (H, W, 3) uint8 RGB view for texturing and display (grey replicated when 1 band).

    16-bit bands are stretched per band between the same percentiles as the intensity.
    """
    names = band_names(tile, params)
    if all(n in names for n in ("r", "g", "b")):
        chans = [_band(tile, names, n) for n in ("r", "g", "b")]
    else:
        g = _band(tile, names, "gray" if "gray" in names else names[0])
        chans = [g, g, g]
    if tile.pixels.dtype == np.uint8:
        return np.ascontiguousarray(np.stack(chans, axis=-1))
    out = [_stretch(c.astype(np.float32), params.stretch_low_pct, params.stretch_high_pct) for c in chans]
    return np.ascontiguousarray(np.rint(np.stack(out, axis=-1)).astype(np.uint8))
