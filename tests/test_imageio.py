"""Tile decoding: formats, band layouts, 16-bit dynamic range, limits before decoding."""
from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
import tifffile

from pipeline.errors import ImageDecodeError, LimitExceededError, ParameterError, UnsupportedMediaError
from pipeline.imageio import ImageParams, intensity_image, load_image, read_header, rgb_image

from .conftest import png_bytes, shared_path


def tiff_bytes(arr: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, **kw)
    return buf.getvalue()


def fake_png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


@pytest.fixture
def rgb():
    rng = np.random.default_rng(1)
    return rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)


def test_png_rgb_order_and_shape(rgb):
    tile = load_image(png_bytes(rgb))
    assert (tile.width, tile.height, tile.bands, tile.dtype, tile.format) == (60, 40, 3, "uint8", "png")
    np.testing.assert_array_equal(tile.pixels, rgb)  # RGB, not OpenCV's BGR


def test_jpeg_decodes(rgb):
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    tile = load_image(buf.tobytes())
    assert tile.format == "jpeg" and tile.pixels.shape == (40, 60, 3)
    assert read_header(buf.tobytes()) == ("jpeg", 60, 40)


def test_tiff_4band_16bit_both_planar_layouts():
    rng = np.random.default_rng(2)
    arr = rng.integers(0, 4096, (30, 50, 4), dtype=np.uint16)
    for data in (tiff_bytes(arr, photometric="minisblack", planarconfig="contig"),
                 tiff_bytes(np.moveaxis(arr, -1, 0), photometric="minisblack", planarconfig="separate")):
        tile = load_image(data)
        assert tile.pixels.shape == (30, 50, 4) and tile.dtype == "uint16"
        np.testing.assert_array_equal(tile.pixels, arr)


def test_default_bands_are_ads40_order():
    arr = np.zeros((8, 8, 4), np.uint8)
    arr[..., 0] = 250  # NIR bright, RGB dark
    tile = load_image(tiff_bytes(arr, photometric="minisblack", planarconfig="contig"))
    assert float(intensity_image(tile).max()) == 0.0  # luminance ignores NIR
    nir = intensity_image(tile, ImageParams(intensity="nir"))
    assert np.all(nir == 250)
    # params.bands reorders: now band 0 is "r"
    p = ImageParams(bands="r,g,b,nir")
    assert np.allclose(intensity_image(tile, p), 0.299 * 250)


def test_16bit_dynamic_range_is_kept():
    # A 40-level ramp in a 16-bit container: /256 would collapse it to one grey level.
    ramp = np.tile(np.linspace(1000, 1040, 200).astype(np.uint16), (10, 1))
    tile = load_image(tiff_bytes(ramp))
    x = intensity_image(tile)
    assert x.dtype == np.float32
    assert len(np.unique(np.round(x, 3))) >= 40
    assert x.min() >= 0 and x.max() <= 255 and x.max() - x.min() > 200


def test_rgb_image_stretches_16bit():
    arr = np.zeros((4, 4, 4), np.uint16)
    arr[..., 1] = np.arange(16).reshape(4, 4) * 100 + 2000
    rgb = rgb_image(load_image(tiff_bytes(arr, photometric="minisblack", planarconfig="contig")))
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 4, 3)
    assert rgb[..., 0].max() >= 250 and rgb[..., 0].min() <= 5


def test_real_16bit_satellite_chip():
    path = shared_path("data", "images", "spacenet_atlanta_uint16.tif")
    tile = load_image(path.read_bytes())
    assert (tile.width, tile.height, tile.bands, tile.dtype) == (900, 900, 1, "uint16")
    assert tile.geotransform is not None  # a GeoTIFF
    x = intensity_image(tile)
    assert 200 < x.max() <= 255 and x.min() >= 0


@pytest.mark.parametrize("data, exc", [
    (b"", ImageDecodeError),
    (b"hello, this is not an image", UnsupportedMediaError),
    (b"GIF89a\x01\x00\x01\x00", UnsupportedMediaError),
    (b"\x89PNG\r\n\x1a\n", ImageDecodeError),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", ImageDecodeError),
    (b"II*\x00\x08\x00\x00\x00", ImageDecodeError),
])
def test_bad_bytes(data, exc):
    with pytest.raises(exc):
        load_image(data)


def test_truncated_png_and_tiff(rgb):
    data = png_bytes(rgb)
    with pytest.raises(ImageDecodeError):
        load_image(data[: len(data) // 2])
    t = tiff_bytes(rgb)
    with pytest.raises(ImageDecodeError):
        load_image(t[: len(t) // 3])


def test_pixel_limit_refused_before_decoding():
    bomb = fake_png_header(50_000, 50_000)  # header only: decoding would need 2.5 GB
    with pytest.raises(LimitExceededError, match="50000 x 50000"):
        load_image(bomb, max_pixels=100_000_000)
    big = tiff_bytes(np.zeros((100, 100), np.uint8))
    with pytest.raises(LimitExceededError):
        load_image(big, max_pixels=5_000)


@pytest.mark.parametrize("bands", [2, 5, 16])
def test_unsupported_band_counts(bands):
    arr = np.zeros((8, 8, bands), np.uint8)
    with pytest.raises(ImageDecodeError, match="bands"):
        load_image(tiff_bytes(arr, photometric="minisblack", planarconfig="contig"))


def test_float_tiff_refused():
    with pytest.raises(ImageDecodeError, match="float"):
        load_image(tiff_bytes(np.zeros((8, 8), np.float32)))


def test_band_param_errors():
    tile = load_image(tiff_bytes(np.zeros((8, 8, 3), np.uint8), photometric="rgb"))
    with pytest.raises(ParameterError):
        intensity_image(tile, ImageParams(intensity="nir"))
    with pytest.raises(ParameterError):
        intensity_image(tile, ImageParams(bands="r,g"))


@pytest.mark.parametrize("dtype, top", [(np.uint8, 256), (np.uint16, 65536), (np.uint16, 4096)])
@pytest.mark.parametrize("bands", [1, 3, 4])
def test_compiled_intensity_is_bit_identical_to_the_reference(dtype, top, bands):
    from pipeline.imageio import Tile, intensity_image_reference

    rng = np.random.default_rng(7)
    pix = rng.integers(0, top, (1100, 1000, bands)).astype(dtype)
    one = "gray" if bands == 1 else "g"
    for p in (ImageParams(), ImageParams(stretch="percentile"), ImageParams(stretch="none"),
              ImageParams(intensity=one, stretch_low_pct=2.0, stretch_high_pct=97.0)):
        for t in (Tile(pix, "png"), Tile(pix[::-1, ::2], "png")):  # contiguous and a strided view
            got, ref = intensity_image(t, p), intensity_image_reference(t, p)
            assert got.dtype == np.float32 and got.flags.c_contiguous
            np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("shape", [(1103, 1999), (1000, 3000), (701, 4289)])
def test_stretch_subsample_of_the_nirgb_pass_is_the_reference(shape):
    # The ADS40 layout (16-bit NIR, R, G, B) takes the stretch's subsample (every
    # (h * w // 1e6)-th flat pixel: steps 2, 3 and 3 here, odd widths shift it row by row)
    # during the luminance pass; the limits and every pixel are the reference's.
    from pipeline.imageio import Tile, intensity_image_reference

    pix = np.random.default_rng(8).integers(0, 4096, (*shape, 4)).astype(np.uint16)
    pix[:50] = 4095  # a bright band: the upper limit depends on which pixels are sampled
    for p in (ImageParams(), ImageParams(stretch_low_pct=0.5, stretch_high_pct=99.9)):
        np.testing.assert_array_equal(intensity_image(Tile(pix, "tiff"), p),
                                      intensity_image_reference(Tile(pix, "tiff"), p))


def test_png_colour_channels_swapped_without_a_view():
    rng = np.random.default_rng(3)
    for bands in (3, 4):
        for dtype, top in ((np.uint8, 256), (np.uint16, 65536)):
            arr = rng.integers(0, top, (20, 30, bands)).astype(dtype)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(arr, cv2.COLOR_RGB2BGR if bands == 3
                                                        else cv2.COLOR_RGBA2BGRA))
            tile = load_image(buf.tobytes())
            assert tile.pixels.flags.c_contiguous and tile.pixels.dtype == dtype
            np.testing.assert_array_equal(tile.pixels, arr)


def _png_chunk(tag: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def encode_png(arr: np.ndarray, filters, idat_size: int = 97, extra: bytes = b"") -> bytes:
    """A PNG with the given filter type per row (cycled), split into small IDAT chunks."""
    h, w, c = arr.shape
    depth = 8 * arr.dtype.itemsize
    ctype = {1: 0, 3: 2, 4: 6}[c]
    rows = arr.astype(">u2" if depth == 16 else np.uint8).reshape(h, -1).view(np.uint8)
    rows = rows.reshape(h, -1).astype(np.int64)
    bpp = c * depth // 8
    raw = bytearray()
    prev = np.zeros(rows.shape[1], np.int64)
    for y in range(h):
        x = rows[y]
        left = np.concatenate([np.zeros(bpp, np.int64), x[:-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), prev[:-bpp]])
        f = filters[y % len(filters)]
        preds = [0 * x, left, prev, (left + prev) // 2, _paeth(left, prev, upleft)]
        pred = preds[f] if f < 5 else 0 * x  # f >= 5: an invalid type, for the error tests
        raw += bytes([f]) + ((x - pred) % 256).astype(np.uint8).tobytes()
        prev = x
    comp = zlib.compress(bytes(raw), 6)
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    out = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + extra
    for i in range(0, len(comp), idat_size):
        out += _png_chunk(b"IDAT", comp[i:i + idat_size])
    return out + _png_chunk(b"IEND", b"")


@pytest.mark.parametrize("bands", [1, 3, 4])
@pytest.mark.parametrize("dtype, top", [(np.uint8, 256), (np.uint16, 65536)])
def test_fast_png_path_gives_cv2_pixels_for_every_filter(bands, dtype, top):
    from pipeline.imageio import _decode_cv, _decode_png_fast

    rng = np.random.default_rng(11)
    arr = rng.integers(0, top, (23, 17, bands)).astype(dtype)
    arr[5:9] = arr[4]  # flat runs too, where Up/Average/Paeth predict exactly
    for filters in ([0], [1], [2], [3], [4], [4, 3, 2, 1, 0, 1, 4]):
        data = encode_png(arr, filters)
        ref = _decode_cv(data, "png")
        ref = ref[:, :, None] if ref.ndim == 2 else ref
        np.testing.assert_array_equal(ref, arr)  # the encoder above is a valid PNG writer
        got = _decode_png_fast(data, zlib)
        assert got is not None and got.dtype == dtype and got.flags.c_contiguous
        np.testing.assert_array_equal(got, arr)
        np.testing.assert_array_equal(load_image(data).pixels, arr)  # whichever path runs


@pytest.mark.parametrize("bands, dtype, top", [(1, np.uint8, 256), (3, np.uint8, 256),
                                               (4, np.uint8, 256), (3, np.uint16, 65536)])
def test_fast_png_sub_and_up_rows_of_a_wide_image(bands, dtype, top):
    # Sub rows are prefix sums taken in doubling steps (12 of them on a 4096-px RGB row): a
    # wide odd width gives many steps and a last one of any size; Up has its own 8-bit loop.
    from pipeline.imageio import _decode_png_fast

    rng = np.random.default_rng(14)
    for width in (1031, 1, 2):  # and rows of one pixel or two (one step, or none)
        arr = rng.integers(0, top, (6, width, bands)).astype(dtype)
        arr[:, 300:700] = arr[:, 300:301]  # a flat run: Sub predicts it exactly
        for filters in ([1], [4, 1, 2, 1, 2, 0]):
            got = _decode_png_fast(encode_png(arr, filters, idat_size=4096), zlib)
            assert got is not None
            np.testing.assert_array_equal(got, arr)


def test_fast_png_path_leaves_anything_unusual_to_cv2():
    from pipeline.imageio import _decode_png_fast

    rng = np.random.default_rng(12)
    arr = rng.integers(0, 256, (12, 10, 3)).astype(np.uint8)
    good = encode_png(arr, [1, 4])
    assert _decode_png_fast(good, zlib) is not None
    assert _decode_png_fast(encode_png(arr, [1], extra=_png_chunk(b"tEXt", b"k\x00v")), zlib) is not None
    bad_crc = bytearray(good)
    bad_crc[-20] ^= 1  # inside the last IDAT's data
    unusual = [
        bytes(bad_crc),
        good + b"trailing",
        good[:-12],  # no IEND
        good[:len(good) // 2],
        encode_png(arr, [5]),  # bad filter type
        encode_png(arr, [1], extra=_png_chunk(b"tRNS", b"\x00\x01\x00\x02\x00\x03")),
        encode_png(arr, [1], extra=_png_chunk(b"PLTE", b"\x00" * 6)),
        # a stream that inflates to more than the image: stopped at the expected size
        good[:33] + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 10 ** 6)) + _png_chunk(b"IEND", b""),
        good[:33] + _png_chunk(b"IEND", b""),  # no IDAT at all
    ]
    for data in unusual:
        assert _decode_png_fast(data, zlib) is None
    with pytest.raises(ImageDecodeError):
        load_image(bytes(bad_crc))
    with pytest.raises(ImageDecodeError):
        load_image(encode_png(arr, [5]))


@pytest.mark.parametrize("sizes", [(7, 5), (97, 40), (1000, 333), (1 << 18, 1 << 19)])
def test_fast_png_path_streams_in_chunks_of_any_size(monkeypatch, sizes):
    # The stream is inflated a few bytes at a time and the rows unfiltered as they come out:
    # chunk edges anywhere in a row (or several rows in one chunk) give the same pixels, and
    # every malformed stream is still refused.
    import pipeline.imageio as imageio

    monkeypatch.setattr(imageio, "_INFLATE_IN", sizes[0])
    monkeypatch.setattr(imageio, "_INFLATE_OUT", sizes[1])
    rng = np.random.default_rng(13)
    for dtype, top, bands in ((np.uint8, 256, 3), (np.uint16, 65536, 4), (np.uint8, 256, 1)):
        arr = rng.integers(0, top, (31, 19, bands)).astype(dtype)
        arr[10:14] = arr[9]
        data = encode_png(arr, [4, 3, 2, 1, 0, 1, 4], idat_size=53)
        got = imageio._decode_png_fast(data, zlib)
        assert got is not None
        np.testing.assert_array_equal(got, arr)
    good = encode_png(arr, [1, 4], idat_size=53)
    bomb = good[:33] + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 10 ** 6)) + _png_chunk(b"IEND", b"")
    short = good[:33] + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 100)) + _png_chunk(b"IEND", b"")
    comp = zlib.compress(b"".join(b"\x00" + bytes(19) for _ in range(31)))
    extra = good[:33] + _png_chunk(b"IDAT", comp) + _png_chunk(b"IDAT", b"xyz") + _png_chunk(b"IEND", b"")
    assert imageio._decode_png_fast(good[:33] + _png_chunk(b"IDAT", comp) + _png_chunk(b"IEND", b""),
                                    zlib) is not None
    for data in (bomb, short, extra, encode_png(arr, [1, 1, 5])):
        assert imageio._decode_png_fast(data, zlib) is None


@pytest.mark.parametrize("compression", ["lzw", "deflate", "zstd", "packbits"])
def test_compressed_16bit_4band_tiff_decodes_exactly(compression):
    # GIS exports are mostly LZW- or deflate-compressed TIFF; tifffile decodes them through
    # imagecodecs (a declared dependency), without it an LZW tile would be refused.
    import io as _io

    import tifffile

    rng = np.random.default_rng(31)
    arr = rng.integers(0, 4096, (40, 56, 4)).astype(np.uint16)
    buf = _io.BytesIO()
    tifffile.imwrite(buf, arr, compression=compression, photometric="minisblack",
                     planarconfig="contig")
    tile = load_image(buf.getvalue())
    assert tile.pixels.dtype == np.uint16 and tile.pixels.shape == (40, 56, 4)
    np.testing.assert_array_equal(tile.pixels, arr)


# --------------------------------------------------------------------------------------------
# No data: GDAL_NODATA, params.nodata, an alpha band
# --------------------------------------------------------------------------------------------

def _collared(rng, shape=(64, 80), bands=4, dtype=np.uint16, top=4000):
    """Random bands with a no-data collar of zeros in every band left of a slanted line, and a
    few pixels with ONE band at zero (data: a dark band is no gap)."""
    h, w = shape
    pix = rng.integers(100, top, size=(h, w, bands), dtype=dtype)
    yy, xx = np.mgrid[:h, :w]
    collar = xx + 0.3 * yy < 20
    pix[collar] = 0
    if bands > 1:
        pix[40, 60, 0] = 0
        pix[10, 70, bands - 1] = 0
    return pix, collar


def nodata_tiff(pix, nodata) -> bytes:
    return tiff_bytes(pix, photometric="minisblack", planarconfig="contig",
                      extratags=[(42113, "s", 0, str(nodata), True)])


def test_gdal_nodata_tag_is_read_and_odd_tags_ignored():
    pix = np.zeros((8, 8), np.uint16)
    assert load_image(nodata_tiff(pix, 0)).nodata == 0.0
    assert load_image(nodata_tiff(pix, "65535 ")).nodata == 65535.0
    assert load_image(nodata_tiff(pix, "-9999.5")).nodata == -9999.5
    for odd in ("none", "nan", "inf", ""):
        assert load_image(nodata_tiff(pix, odd)).nodata is None
    assert load_image(tiff_bytes(pix)).nodata is None
    assert load_image(png_bytes(pix.astype(np.uint8))).nodata is None


def test_valid_mask_is_every_band_at_the_value_or_alpha_zero():
    from pipeline.imageio import Tile, valid_mask, valid_mask_reference

    rng = np.random.default_rng(7)
    pix, collar = _collared(rng)
    t = load_image(nodata_tiff(pix, 0))
    v = valid_mask(t)
    np.testing.assert_array_equal(v, ~collar)  # the two one-band zeros are data
    np.testing.assert_array_equal(valid_mask_reference(t), v)
    assert valid_mask(load_image(tiff_bytes(pix))) is None  # no value declared: all data
    # params.nodata overrides the tag; a value no uint16 sample can hold marks nothing
    assert valid_mask(t, ImageParams(nodata=1.0)) is None
    assert valid_mask(t, ImageParams(nodata=-9999.0)) is None
    assert valid_mask(t, ImageParams(nodata=0.5)) is None
    # an alpha band: 0 is no data, whatever the other bands hold; it takes no part in the value
    a = pix.copy()
    a[:, :, 3] = 255
    a[collar, 3] = 0
    a[collar, :3] = rng.integers(1, 50, size=(int(collar.sum()), 3))
    ta = Tile(a, "tiff")
    pa = ImageParams(bands="r,g,b,alpha")
    np.testing.assert_array_equal(valid_mask(ta, pa), ~collar)
    np.testing.assert_array_equal(valid_mask_reference(ta, pa), ~collar)
    a[5, 50, :3] = 7  # every colour band at the no-data value, alpha 255: no data
    np.testing.assert_array_equal(valid_mask(ta, ImageParams(bands="r,g,b,alpha", nodata=7))[5, 50],
                                  False)
    with pytest.raises(ParameterError):
        parse_params_nodata({"nodata": "zero"})


def parse_params_nodata(d):
    from pipeline.params import parse_params

    return parse_params([ImageParams], d)


@pytest.mark.parametrize("bands,dtype,top", [(4, np.uint16, 4000), (3, np.uint8, 255),
                                             (1, np.uint16, 60000)])
def test_intensity_stretch_ignores_no_data(bands, dtype, top):
    """The stretch's percentiles are those of the pixels holding data (numpy on them gives the
    same intensity there); no-data pixels get the data's median; compiled == reference."""
    from pipeline.errors import InputError
    from pipeline.imageio import Tile, intensity_image_reference, valid_mask

    rng = np.random.default_rng(3)
    pix, collar = _collared(rng, bands=bands, dtype=dtype, top=top)
    t = Tile(pix, "tiff", nodata=0.0)
    v = valid_mask(t)
    np.testing.assert_array_equal(v, ~collar)
    p = ImageParams(stretch="percentile")
    x = intensity_image(t, p, v)
    np.testing.assert_array_equal(x, intensity_image_reference(t, p, v))
    f = pix.astype(np.float32)
    raw = f[..., 0] if bands == 1 else (np.float32(0.299) * f[..., -3] + np.float32(0.587) * f[..., -2]
                                         + np.float32(0.114) * f[..., -1])
    lo, hi = np.percentile(raw[v], [p.stretch_low_pct, p.stretch_high_pct])
    want = np.clip((raw - lo) * (255.0 / (hi - lo)), 0, 255)
    np.testing.assert_allclose(x[v], want[v], atol=1e-3)
    assert np.all(x[~v] == np.float32(np.median(x[v])))
    # the data's low percentile is black; without the mask the collar's zeros are, and no
    # data pixel reaches black
    unmasked = intensity_image(t, p)
    assert (x[v] == 0).any() and (unmasked[v] > 0).all()
    np.testing.assert_array_equal(intensity_image(t, valid=np.ones_like(v)), intensity_image(t))
    with pytest.raises(InputError, match="no data"):
        intensity_image(t, valid=np.zeros_like(v))


def test_bench_nodata_collar_geometry():
    """bench_nodata's collar: the asked share of the tile, and the signed distance it reports
    is negative exactly on the collar (up to the pixel on the line)."""
    from bench.bench_nodata import collar_mask

    bad, n, c = collar_mask((120, 200), 0.35)
    assert bad.mean() == pytest.approx(0.35, abs=0.01)
    yy, xx = np.mgrid[:120, :200]
    d = np.stack([xx, yy], axis=-1) @ n - c
    assert (d[bad] < 0).all() and (d[~bad] >= -1e-9).all()


def _geotiff(tags) -> bytes:
    return tiff_bytes(np.zeros((6, 8), np.uint8), extratags=tags)


def test_geotiff_georeference_forms():
    """Tie point + pixel scale (the corner of pixel (0, 0), PixelIsArea: centres half a pixel
    in), the same under RasterPixelIsPoint (no shift), a ModelTransformation without rotation
    (the same numbers), a rotated one and a malformed tie point (pixel frame: None)."""
    scale = (33550, "d", 3, (0.2, 0.25, 0.0), True)
    tie = (33922, "d", 6, (0.0, 0.0, 0.0, 1000.0, 2000.0, 0.0), True)
    area = (1000.1, 0.2, 1999.875, -0.25)
    assert load_image(_geotiff([scale, tie])).geotransform == pytest.approx(area)
    # tie point at raster (2, 3): the same raster's origin
    tie23 = (33922, "d", 6, (2.0, 3.0, 0.0, 1000.4, 1999.25, 0.0), True)
    assert load_image(_geotiff([scale, tie23])).geotransform == pytest.approx(area)
    point = (34735, "H", 8, (1, 1, 0, 1, 1025, 0, 1, 2), True)  # GTRasterTypeGeoKey = PixelIsPoint
    assert load_image(_geotiff([scale, tie, point])).geotransform == pytest.approx(
        (1000.0, 0.2, 2000.0, -0.25))
    m = [0.2, 0.0, 0.0, 1000.0, 0.0, -0.25, 0.0, 2000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    assert load_image(_geotiff([(34264, "d", 16, m, True)])).geotransform == pytest.approx(area)
    rot = list(m)
    rot[1] = 0.01
    assert load_image(_geotiff([(34264, "d", 16, rot, True)])).geotransform is None
    bad = (33922, "d", 6, (0.0, 0.0, 0.0, float("nan"), 2000.0, 0.0), True)
    assert load_image(_geotiff([scale, bad])).geotransform is None
    assert load_image(_geotiff([])).geotransform is None


def test_real_chip_declares_gdal_nodata_without_using_it():
    from pipeline.imageio import valid_mask

    path = shared_path("data", "images", "spacenet_atlanta_uint16.tif")
    tile = load_image(path.read_bytes())
    assert tile.nodata == 0.0 and valid_mask(tile) is None  # no pixel is 0


def test_tiff_internal_mask_marks_no_data():
    """A GDAL-style internal mask (a 1-bit mask page of the image's size): its zeros are no
    data, combined with the GDAL_NODATA value; nodata_mask=false ignores it; a mask page of
    another size (an overview's) is not the image's."""
    from pipeline.imageio import valid_mask, valid_mask_reference

    rng = np.random.default_rng(4)
    pix = rng.integers(100, 4000, size=(20, 30, 4), dtype=np.uint16)
    m = np.ones((20, 30), bool)
    m[:, :7] = False
    pix[15:, 20:] = 0  # and a GDAL_NODATA gap
    buf = io.BytesIO()
    with tifffile.TiffWriter(buf) as tw:
        tw.write(pix, photometric="minisblack", planarconfig="contig",
                 extratags=[(42113, "s", 0, "0", True)])
        tw.write(np.ones((10, 15), bool), subfiletype=4)  # an overview-sized mask first
        tw.write(m, subfiletype=4)
    t = load_image(buf.getvalue())
    np.testing.assert_array_equal(t.mask, m)
    want = m.copy()
    want[15:, 20:] = False
    np.testing.assert_array_equal(valid_mask(t), want)
    np.testing.assert_array_equal(valid_mask_reference(t), want)
    only_value = np.ones_like(m)
    only_value[15:, 20:] = False
    np.testing.assert_array_equal(valid_mask(t, ImageParams(nodata_mask=False)), only_value)
    assert load_image(tiff_bytes(pix)).mask is None
