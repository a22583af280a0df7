"""Hostile inputs through a live server: each a clear 4xx problem+json within 2 s, the server healthy after.

The list is issue 7's: broken and oversized images, odd band layouts, hostile DXF files, broken
camera JSON, bad params, broken multipart. Unit tests of each module cover the same classes in
more detail; here the point is the whole path: HTTP status, problem body, time, server health.
"""
from __future__ import annotations

import io
import json
import struct
import time

import numpy as np
import pytest
import tifffile

from . import dxf_fixtures as fx
from .conftest import png_bytes, rectangles_image
from .test_imageio import fake_png_header

TILE = png_bytes(rectangles_image(size=(128, 128), rects=(((30, 30), (90, 90)),)))
CAMERA = json.dumps({"focal_px": 9657.0, "center": [5.0, 10.0, 1931.0], "u0": 64.0, "v0": 64.0})


def tiff_bytes(arr: np.ndarray, **kw) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, **kw)
    return buf.getvalue()


def tiff_bomb(w: int, h: int) -> bytes:
    """A 150-byte baseline TIFF that declares w x h 8-bit grey pixels in one (missing) strip."""
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 200), (277, 3, 1, 1), (278, 4, 1, h), (279, 4, 1, w * h)]
    ifd = struct.pack("<H", len(entries))
    for tag, typ, count, value in entries:
        ifd += struct.pack("<HHI", tag, typ, count) + (struct.pack("<HH", value, 0) if typ == 3 else struct.pack("<I", value))
    ifd += struct.pack("<I", 0)
    return b"II*\x00" + struct.pack("<I", 8) + ifd


def check(r, status: int, *words: str, seconds: float):
    assert seconds < 2.0, f"took {seconds:.2f} s"
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["detail"]
    for w in words:
        assert w.lower() in body["detail"].lower(), body["detail"]


def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    r = fn(*a, **kw)
    return r, time.perf_counter() - t0


def post(client, path, image=TILE, model=None, camera=None, params=None):
    files = {"image": ("tile", image, "application/octet-stream")}
    if model is not None:
        files["model"] = ("model.dxf", model, "application/octet-stream")
    data = {}
    if camera is not None:
        data["camera"] = camera
    if params is not None:
        data["params"] = params if isinstance(params, str) else json.dumps(params)
    return timed(client.post, path, files=files, data=data)


@pytest.fixture(autouse=True)
def healthy_after(request):
    yield
    for name in ("client", "small_server"):
        if name in request.fixturenames:
            srv = request.getfixturevalue("server" if name == "client" else name)
            with srv.client(timeout=5) as c:
                assert c.get("/healthz").status_code == 200


IMAGES = {
    "empty": (b"", 400, "empty"),
    "truncated-png": (TILE[: len(TILE) // 2], 400, "png"),
    "truncated-tiff": (tiff_bytes(np.zeros((64, 64), np.uint8))[:40], 400, "tiff"),
    "png-bomb-50k": (fake_png_header(50_000, 50_000), 413, "50000 x 50000"),
    "tiff-bomb-50k": (tiff_bomb(50_000, 50_000), 413, "50000 x 50000"),
    "2-bands": (tiff_bytes(np.zeros((16, 16, 2), np.uint8), photometric="minisblack", planarconfig="contig"), 400, "2 bands"),
    "5-bands": (tiff_bytes(np.zeros((16, 16, 5), np.uint8), photometric="minisblack", planarconfig="contig"), 400, "5 bands"),
    "16-bands": (tiff_bytes(np.zeros((16, 16, 16), np.uint16), photometric="minisblack", planarconfig="contig"), 400, "16 bands"),
    "float-tiff": (tiff_bytes(np.zeros((16, 16), np.float32)), 400, "float"),
    "1x1": (png_bytes(np.zeros((1, 1), np.uint8)), 400, ""),
    "not-an-image": (b"%PDF-1.7 not an image", 415, ""),
}


@pytest.mark.parametrize("name", list(IMAGES))
def test_bad_images(client, name):
    data, status, word = IMAGES[name]
    r, s = post(client, "/features", data)
    check(r, status, word, seconds=s)


def _odd_nodata_tiffs() -> dict[str, bytes]:
    """TIFFs whose no-data declarations are broken: a corrupt or truncated mask page, a
    5,000-digit or overflowing GDAL_NODATA, a mask page of the wrong size."""
    pix = np.random.default_rng(0).integers(100, 4000, (64, 64, 4), dtype=np.uint16)
    buf = io.BytesIO()
    with tifffile.TiffWriter(buf) as tw:
        tw.write(pix, photometric="minisblack", planarconfig="contig",
                 extratags=[(42113, "s", 0, "0", True)])
        tw.write(np.ones((64, 64), bool), subfiletype=4, compression="zlib")
    good = buf.getvalue()
    corrupt = bytearray(good)
    for i in range(len(corrupt) - 60, len(corrupt) - 30):
        corrupt[i] ^= 0xFF
    wrong = io.BytesIO()
    with tifffile.TiffWriter(wrong) as tw:
        tw.write(pix, photometric="minisblack", planarconfig="contig")
        tw.write(np.zeros((9, 9), bool), subfiletype=4)
    tag = lambda v: tiff_bytes(pix, photometric="minisblack", planarconfig="contig",  # noqa: E731
                               extratags=[(42113, "s", 0, v, True)])
    return {"mask-truncated": good[:-20], "mask-corrupt": bytes(corrupt),
            "mask-wrong-size": wrong.getvalue(), "nodata-5000-digits": tag("9" * 5000),
            "nodata-overflow": tag("1e400"), "nodata-text": tag("n/a")}


@pytest.mark.parametrize("name", list(_odd_nodata_tiffs()))
def test_odd_no_data_declarations_are_ignored(client, name):
    """A broken no-data declaration is no reason to refuse a decodable tile: 200 with its
    lines, within 2 s (a mask that cannot be read, or of another size, and a tag that is no
    finite number are ignored)."""
    r, s = post(client, "/features", _odd_nodata_tiffs()[name])
    assert s < 2.0 and r.status_code == 200, r.text[:300]
    assert r.json()["lines"]


def test_tile_over_pixel_limit(small_server):
    with small_server.client() as c:
        r, s = post(c, "/features", png_bytes(np.zeros((501, 501), np.uint8)))
        check(r, 413, "pixels", seconds=s)


def _million_ish_faces() -> bytes:
    # 2,500 triangles: over the small server's SIDEVIEW_MAX_FACES=2000 (the limit is configurable;
    # a real million-face file is the same code path, only slower to build in a test).
    doc = fx.new_doc()
    msp = doc.modelspace()
    for i in range(2500):
        x = float(i % 50)
        y = float(i // 50)
        msp.add_3dface([(x, y, 0), (x + 1, y, 0), (x, y + 1, 1)])
    return fx.to_bytes(doc)


DXFS = {
    "garbage": (lambda: b"\x00\x01garbage\xff" * 50, 400, ""),
    "empty": (lambda: b"", 400, ""),
    "only-2d": (fx.lines_and_text, 400, "3d"),
    "only-3dsolid": (fx.only_3dsolid_block, 400, "3dsolid"),
    "only-nan": (fx.only_bad_coordinates, 400, ""),
    "recursive-blocks": (lambda: fx.recursive_blocks(self_insert=False), 400, ""),
    "self-insert": (lambda: fx.recursive_blocks(self_insert=True), 400, ""),
}


@pytest.mark.parametrize("name", list(DXFS))
def test_bad_dxf(client, name):
    make, status, word = DXFS[name]
    r, s = post(client, "/texture", model=make(), camera=CAMERA)
    check(r, status, word, seconds=s)


def test_1e300_coordinates(client):
    doc = fx.new_doc()
    doc.modelspace().add_3dface([(0, 0, 0), (1e300, 0, 0), (1, 1, 1e300)])
    r, s = post(client, "/texture", model=fx.to_bytes(doc), camera=CAMERA)
    check(r, 400, seconds=s)


def test_binary_dxf_is_accepted(client):
    r, s = post(client, "/texture", model=fx.box_3dfaces(binary=True), camera=CAMERA)
    assert r.status_code == 200, r.text[:300]
    assert r.content[:4] == b"glTF"


def test_face_limit(small_server):
    with small_server.client() as c:
        r, s = post(c, "/texture", model=_million_ish_faces(), camera=CAMERA)
        check(r, 413, seconds=s)


@pytest.fixture(scope="module")
def box_dxf():
    return fx.box_3dfaces()


CAMERAS = {
    "not-json": ("{focal_px: 1", "json"),
    "nan-literal": ('{"focal_px": NaN, "center": [0, 0, 2000]}', "json"),
    "array": ("[1, 2, 3]", "object"),
    "missing-focal": (json.dumps({"center": [0, 0, 2000]}), "focal_px"),
    "missing-center": (json.dumps({"focal_px": 9657}), "center"),
    "focal-zero": (json.dumps({"focal_px": 0, "center": [0, 0, 2000]}), "focal_px"),
    "focal-negative": (json.dumps({"focal_px": -1, "center": [0, 0, 2000]}), "focal_px"),
    "below-model": (json.dumps({"focal_px": 9657, "center": [0, 0, 10], "u0": 0, "v0": 0}), "above"),
    "radius-1e9": (json.dumps({"focal_px": 9657, "center": [0, 0, 2000], "search_radius_px": 1e9}), "search_radius_px"),
    "huge-number": ('{"focal_px": 1e400, "center": [0, 0, 2000]}', "focal_px"),
}


@pytest.mark.parametrize("name", list(CAMERAS))
def test_bad_camera(client, box_dxf, name):
    cam, word = CAMERAS[name]
    r, s = post(client, "/match", model=box_dxf, camera=cam)
    check(r, 422, word, seconds=s)


PARAMS = {
    "unknown-key": ({"no_such_thing": 1}, "unknown"),
    "out-of-range": ({"stretch_high_pct": 500}, "stretch_high_pct"),
    "wrong-type": ({"intensity": 5}, "intensity"),
    "not-object": ("[1]", "object"),
    "not-json": ("{", "json"),
}


@pytest.mark.parametrize("name", list(PARAMS))
@pytest.mark.parametrize("path", ["/features", "/match"])
def test_bad_params(client, box_dxf, name, path):
    params, word = PARAMS[name]
    r, s = post(client, path, model=box_dxf, camera=CAMERA, params=params)
    check(r, 422, word, seconds=s)


def test_broken_multipart(client):
    r, s = timed(client.post, "/texture", files={"image": ("t.png", TILE)})
    check(r, 422, "model", seconds=s)
    r, s = timed(client.post, "/features", content=b"--b\r\nnot a part", headers={"content-type": "multipart/form-data; boundary=b"})
    assert r.status_code in (400, 422) and s < 2
    r, s = timed(client.post, "/features", content=b"{}", headers={"content-type": "application/json"})
    check(r, 415, "multipart", seconds=s)
    r, s = timed(client.post, "/features", content=b"x", headers={"content-type": "text/plain"})
    check(r, 415, seconds=s)
    r, s = timed(client.post, "/features", content=b"", headers={"content-type": "multipart/form-data"})
    assert 400 <= r.status_code < 500 and s < 2
