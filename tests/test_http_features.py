"""POST /features through a live uvicorn, and the problem+json of every class of bad input."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest
import tifffile

from .conftest import png_bytes, rectangles_image
from .test_imageio import fake_png_header


def post_features(client, image: bytes, params: dict | None = None, headers=None, filename="tile.png"):
    data = {"params": json.dumps(params)} if params is not None else {}
    return client.post("/features", files={"image": (filename, image, "application/octet-stream")},
                       data=data, headers=headers or {})


def assert_problem(r, status: int, *words: str):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"].startswith("/problems/")
    for w in words:
        assert w.lower() in body["detail"].lower(), body["detail"]
    assert r.headers.get("x-request-id")
    return body


def test_healthz_and_request_id(client):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    assert "opencv" in r.json()["libraries"]
    r = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"


def test_features_rectangle(client):
    img = rectangles_image(size=(240, 320), rects=(((80, 60), (240, 180)),), seed=3)
    r = post_features(client, png_bytes(img))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image"] == {"width": 320, "height": 240, "bands": 1, "dtype": "uint8"}
    assert set(body["timings_ms"]) >= {"edges", "lines", "shapes", "total"}
    # The four sides of the rectangle are found as lines within 1.5 px of the true outline.
    sides = [((80, 60), (240, 60)), ((240, 60), (240, 180)), ((240, 180), (80, 180)), ((80, 180), (80, 60))]
    for (a, b) in sides:
        a, b = np.array(a, float) - 0.5, np.array(b, float) - 0.5  # pixel-edge rectangle -> centre frame
        found = False
        for ln in body["lines"]:
            p1, p2 = np.array(ln["p1"]), np.array(ln["p2"])
            d = b - a
            n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            if abs((p1 - a) @ n) < 1.5 and abs((p2 - a) @ n) < 1.5 and ln["length"] > 0.8 * np.linalg.norm(d):
                found = True
        assert found, f"side {a}->{b} not found"
    assert len(body["parallelograms"]) >= 1
    best = max(body["parallelograms"], key=lambda p: p["belief"])
    v = np.array(best["vertices"])
    assert v[:, 0].min() == pytest.approx(79.5, abs=2) and v[:, 0].max() == pytest.approx(239.5, abs=2)
    assert v[:, 1].min() == pytest.approx(59.5, abs=2) and v[:, 1].max() == pytest.approx(179.5, abs=2)
    assert 0 < best["belief"] <= 1


def test_features_16bit_4band_tiff_and_geojson(client):
    g = rectangles_image(size=(200, 200), rects=(((50, 40), (150, 160)),), dtype=np.uint16, seed=5)
    arr = np.stack([g // 2, g, g, g], axis=-1)  # NIR, R, G, B
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="minisblack", planarconfig="contig")
    r = post_features(client, buf.getvalue(), headers={"Accept": "application/geo+json"}, filename="t.tif")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("application/geo+json")
    fc = r.json()
    assert fc["type"] == "FeatureCollection"
    kinds = {f["properties"]["kind"] for f in fc["features"]}
    assert {"line", "parallelogram"} <= kinds
    for f in fc["features"]:
        if f["geometry"]["type"] == "Polygon":
            ring = f["geometry"]["coordinates"][0]
            assert ring[0] == ring[-1] and len(ring) == 5
            area2 = sum(ring[i][0] * ring[i + 1][1] - ring[i + 1][0] * ring[i][1] for i in range(4))
            assert area2 > 0  # RFC 7946 right-hand rule


def test_effective_params_echoed_and_override(client):
    img = png_bytes(rectangles_image())
    r = post_features(client, img, params={"intensity": "gray"})
    assert r.status_code == 200, r.text
    assert r.json()["params"]["intensity"] == "gray"
    assert "bands" in r.json()["params"]


@pytest.mark.parametrize("params, word", [
    ({"no_such_param": 1}, "unknown"),
    ({"stretch_low_pct": -1}, "stretch_low_pct"),
    ({"intensity": "nir"}, "nir"),
])
def test_bad_params_422(client, params, word):
    assert_problem(post_features(client, png_bytes(rectangles_image()), params=params), 422, word)


def test_params_not_json_or_not_object(client):
    img = png_bytes(rectangles_image())
    r = client.post("/features", files={"image": ("t.png", img)}, data={"params": "{nope"})
    assert_problem(r, 422, "json")
    r = client.post("/features", files={"image": ("t.png", img)}, data={"params": "[1, 2]"})
    assert_problem(r, 422, "object")


@pytest.mark.parametrize("data, status, word", [
    (b"", 400, "empty"),
    (b"definitely not an image", 415, "png"),
    (png_bytes(np.zeros((50, 50), np.uint8))[:60], 400, "png"),
    (fake_png_header(50_000, 50_000), 413, "50000 x 50000"),
])
def test_bad_images(client, data, status, word):
    assert_problem(post_features(client, data), status, word)


def test_missing_image_part_and_wrong_content_type(client):
    r = client.post("/features", files={"params": (None, "{}")})  # multipart without the image
    assert_problem(r, 422, "image")
    r = client.post("/features", data={"params": "{}"})  # urlencoded form
    assert_problem(r, 415, "multipart")
    r = client.post("/features", content=b"{}", headers={"content-type": "application/json"})
    assert_problem(r, 415, "multipart")
    r = client.post("/features", files={"image": ("t.png", png_bytes(rectangles_image()))},
                    data={"extra": "1"})
    assert_problem(r, 422, "extra")


def test_unknown_route_and_method_are_problems(client):
    assert_problem(client.get("/nope"), 404)
    r = client.get("/features")
    assert r.status_code == 405 and r.headers["content-type"].startswith("application/problem+json")


def test_limits(small_server):
    with small_server.client() as c:
        big = np.random.default_rng(0).integers(0, 256, (480, 480), dtype=np.uint8)  # ~230 kB
        body = assert_problem(post_features(c, png_bytes(big)), 413)
        assert "limit" in body["detail"]
        # 600 x 600 = 360,000 px is over the 250,000 px limit but the PNG is small.
        r = post_features(c, png_bytes(np.zeros((600, 600), np.uint8)))
        assert_problem(r, 413, "pixels")
        # Chunked upload without Content-Length is cut off while streaming.
        def gen():
            yield (b'--xyz\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n'
                   b"Content-Type: application/octet-stream\r\n\r\n")
            for _ in range(50):
                yield b"x" * 10_000
        r = c.post("/features", content=gen(),
                   headers={"content-type": "multipart/form-data; boundary=xyz"})
        assert_problem(r, 413)
        assert c.get("/healthz").status_code == 200


def test_1x1_tile_is_a_clear_400(client):
    r = post_features(client, png_bytes(np.zeros((1, 1), np.uint8)))
    assert_problem(r, 400, "3 x 3")
    assert client.get("/healthz").status_code == 200


def test_ranker_is_a_parameter_of_the_request(client):
    # The README's example tile (a simulated ADS40 tile 3,000 px off the nadir: facades show,
    # the vertical vanishing point is found, so the learned ranking applies).
    from pathlib import Path

    img = (Path(__file__).resolve().parents[1] / "examples" / "tile.png").read_bytes()
    on = post_features(client, img)
    assert on.status_code == 200, on.text
    body = on.json()
    from pipeline.shapes import ShapeParams

    floor = ShapeParams().ranker_min  # the default, echoed
    assert body["params"]["ranker"] is True and body["params"]["ranker_min"] == floor
    assert body["vertical_vanishing_point"] is not None
    ranked = body["parallelograms"]
    assert len(ranked) > 10 and all(floor < p["belief"] <= 1 for p in ranked)
    off = post_features(client, img, params={"ranker": False})
    assert off.status_code == 200, off.text
    assert off.json()["params"]["ranker"] is False
    rules = off.json()["parallelograms"]
    assert len(rules) > 10
    assert sorted(p["belief"] for p in rules) != sorted(p["belief"] for p in ranked)
    strict = post_features(client, img, params={"ranker_min": 0.6}).json()["parallelograms"]
    assert 0 < len(strict) < len(ranked)
    assert_problem(post_features(client, img, params={"ranker_min": 1.5}), 422, "ranker_min")


def test_a_known_nadir_is_the_vanishing_point(client):
    # A client that knows the camera gives the nadir (u0, v0) instead of letting /features
    # estimate it from the lines (examples/camera.json holds the example tile's true one).
    from pathlib import Path

    ex = Path(__file__).resolve().parents[1] / "examples"
    img = (ex / "tile.png").read_bytes()
    cam = json.loads((ex / "camera.json").read_text())
    given = {"vanishing_point_x": cam["u0"], "vanishing_point_y": cam["v0"]}
    r = post_features(client, img, params=given)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["vertical_vanishing_point"] == [cam["u0"], cam["v0"]]
    assert body["params"]["vanishing_point_x"] == cam["u0"]
    est = post_features(client, img).json()
    assert est["params"]["vanishing_point_x"] is None
    assert est["vertical_vanishing_point"] != body["vertical_vanishing_point"]  # estimated
    assert np.hypot(*np.subtract(est["vertical_vanishing_point"], [cam["u0"], cam["v0"]])) < 100
    # a tile where no vanishing point is found gets the given one
    rect = png_bytes(rectangles_image())
    assert post_features(client, rect).json()["vertical_vanishing_point"] is None
    got = post_features(client, rect, params={"vanishing_point_x": -3000, "vanishing_point_y": 50})
    assert got.status_code == 200 and got.json()["vertical_vanishing_point"] == [-3000.0, 50.0]
    assert_problem(post_features(client, rect, params={"vanishing_point_x": -3000}), 422,
                   "vanishing_point_y")
    assert_problem(post_features(client, rect, params={"vanishing_point_x": "far",
                                                       "vanishing_point_y": 1}), 422,
                   "vanishing_point_x")


def test_geojson_carries_the_json_body_feature_for_feature():
    """The GeoJSON variant is built from the same columns as the JSON body: every line, corner
    and parallelogram with the same numbers, mapped through the tile's geotransform."""
    import orjson

    from pipeline.features import extract_features, features_to_bytes, features_to_json
    from pipeline.imageio import Tile

    img = rectangles_image(size=(240, 260), rects=(((40, 30), (150, 120)), ((160, 140), (230, 220))))
    for gt in (None, (500000.0, 0.2, 4200000.0, -0.2)):
        tile = Tile(np.asarray(img).reshape(img.shape[0], img.shape[1], -1), "png", geotransform=gt)
        res = extract_features(tile)
        body = features_to_json(res, tile)
        fc = orjson.loads(features_to_bytes(res, tile, geojson=True))
        assert fc["properties"]["georeferenced"] is (gt is not None)

        def xy(p):
            return list(p) if gt is None else [gt[0] + p[0] * gt[1], gt[2] + p[1] * gt[3]]

        feats = {f["id"]: f for f in fc["features"]}
        assert len(feats) == len(body["lines"]) + len(body["corners"]) + len(body["parallelograms"])
        assert body["lines"] and body["corners"] and body["parallelograms"]
        for ln in body["lines"]:
            f = feats[f"line-{ln['id']}"]
            assert f["geometry"]["coordinates"] == [xy(ln["p1"]), xy(ln["p2"])]
            assert f["properties"] == {"kind": "line", "id": ln["id"], "length": ln["length"],
                                       "support": ln["support"], "contrast": ln["contrast"],
                                       "belief": None}
        for c in body["corners"]:
            f = feats[f"corner-{c['id']}"]
            assert f["geometry"] == {"type": "Point", "coordinates": xy(c["vertex"])}
            assert f["properties"] == {"kind": "corner", "id": c["id"], "belief": c["belief"],
                                       "lines": c["lines"]}
        for p in body["parallelograms"]:
            ring = feats[f"parallelogram-{p['id']}"]["geometry"]["coordinates"][0]
            want = [xy(v) for v in p["vertices"]]
            assert ring[-1] == ring[0] and sorted(map(tuple, ring[:4])) == sorted(map(tuple, want))


def _collared_tile(dtype=np.uint16):
    """Two rectangles (one cut by the collar), and a no-data collar of zeros left of a slanted
    line: (pixels (H, W, 4) NIR, R, G, B, collar mask, the boundary's x at each row)."""
    g = rectangles_image(size=(240, 320), rects=(((150, 60), (280, 180)), ((20, 70), (110, 170))),
                         dtype=dtype, seed=9)
    arr = np.stack([g // 2, g, g, g], axis=-1)
    yy, xx = np.mgrid[:240, :320]
    collar = xx < 60 + 0.25 * yy
    arr[collar] = 0
    return arr, collar, lambda y: 60 + 0.25 * y


def _lines_near_boundary(body, xb, tol=3.0):
    n = 0
    for ln in body["lines"]:
        for p in (ln["p1"], ln["p2"], (np.add(ln["p1"], ln["p2"]) / 2).tolist()):
            if abs(p[0] - xb(p[1])) / np.hypot(1, 0.25) < tol:
                n += 1
                break
    return n


def test_features_no_data_collar_from_geotiff_tag(client):
    """A GeoTIFF whose collar is declared by GDAL_NODATA: no line along the collar's boundary
    and none inside it, the rectangle in the data found; the same pixels without the tag give
    lines along the boundary."""
    arr, collar, xb = _collared_tile()
    tagged = io.BytesIO()
    tifffile.imwrite(tagged, arr, photometric="minisblack", planarconfig="contig",
                     extratags=[(42113, "s", 0, "0", True)])
    plain = io.BytesIO()
    tifffile.imwrite(plain, arr, photometric="minisblack", planarconfig="contig")
    r = post_features(client, tagged.getvalue(), filename="t.tif")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["params"]["nodata"] is None and body["params"]["nodata_margin_px"] == 3
    assert _lines_near_boundary(body, xb) == 0
    for ln in body["lines"]:
        for p in (ln["p1"], ln["p2"]):
            x, y = int(round(p[0])), int(round(p[1]))
            assert not collar[min(max(y, 0), 239), min(max(x, 0), 319)]
    v = np.array(max(body["parallelograms"], key=lambda p: p["belief"])["vertices"])
    assert v[:, 0].min() == pytest.approx(149.5, abs=2) and v[:, 0].max() == pytest.approx(279.5, abs=2)
    r0 = post_features(client, plain.getvalue(), filename="t.tif")
    assert r0.status_code == 200 and _lines_near_boundary(r0.json(), xb) >= 1


def test_features_no_data_by_params_and_alpha(client):
    """params.nodata marks the collar of a PNG (no tag there); an RGBA PNG's alpha band named
    in params.bands does the same; a non-number is a 422; an image that is all no-data a 400."""
    arr, collar, xb = _collared_tile(np.uint8)
    rgb = arr[:, :, 1:]
    r = post_features(client, png_bytes(rgb), {"nodata": 0})
    assert r.status_code == 200, r.text
    assert r.json()["params"]["nodata"] == 0 and _lines_near_boundary(r.json(), xb) == 0
    r0 = post_features(client, png_bytes(rgb))
    assert _lines_near_boundary(r0.json(), xb) >= 1
    rgba = np.concatenate([rgb, np.where(collar, 0, 255).astype(np.uint8)[..., None]], axis=2)
    rgba[collar, :3] = 77  # whatever the colour, alpha 0 is no data
    ra = post_features(client, png_bytes(rgba), {"bands": "r,g,b,alpha"})
    assert ra.status_code == 200, ra.text
    assert _lines_near_boundary(ra.json(), xb) == 0
    assert_problem(post_features(client, png_bytes(rgb), {"nodata": "zero"}), 422, "nodata")
    assert_problem(post_features(client, png_bytes(np.zeros((64, 64), np.uint8)), {"nodata": 0}),
                   400, "no data")


def test_all_no_data_job_is_refused_before_the_202(client):
    r = client.post("/jobs/features", files={"image": ("t.png", png_bytes(np.zeros((32, 32), np.uint8)))},
                    data={"params": json.dumps({"nodata": 0})})
    assert_problem(r, 400, "no data")
