"""POST /match and POST /texture through a live uvicorn on simulated scenes with known answers."""
from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import tifffile
import trimesh

from pipeline.dxf import export_dxf
from pipeline.simulate import simulate_scene

from .conftest import png_bytes
from .test_http_features import assert_problem


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(101, size=(768, 768), offset=(3200.0, 400.0), n_buildings=12)


@pytest.fixture(scope="module")
def dxf(scene):
    return export_dxf(scene.model, "3dface")


def camera_json(scene, du=0.0, dv=0.0, **extra):
    cam = scene.camera
    body = {"focal_px": cam.focal_px, "center": list(cam.center), **extra}
    if du is not None:
        body.update(u0=cam.u0 + du, v0=cam.v0 + dv)
    return json.dumps(body)


def post(client, path, image, model, camera, params=None, headers=None):
    files = {"image": ("tile.png", image, "image/png"), "model": ("model.dxf", model, "application/dxf")}
    data = {"camera": camera}
    if params is not None:
        data["params"] = json.dumps(params)
    return client.post(path, files=files, data=data, headers=headers or {})


def test_match_recovers_true_offset(client, scene, dxf):
    r = post(client, "/match", png_bytes(scene.image_rgb), dxf, camera_json(scene, 23.0, -31.0))
    assert r.status_code == 200, r.text
    body = r.json()
    assert abs(body["u0"] - scene.camera.u0) < 1.0 and abs(body["v0"] - scene.camera.v0) < 1.0
    assert 0 <= body["confidence"] <= 1 and body["distance_px"] >= 0
    assert body["model"]["buildings"] == len(scene.model.buildings)
    assert body["model"]["edges_used"] > 0 and body["candidates"]
    assert body["candidates"][0]["u0"] == pytest.approx(body["u0"], abs=1.5)


def test_match_16bit_4band_tiff(client, scene, dxf):
    buf = io.BytesIO()
    tifffile.imwrite(buf, scene.image_4band, photometric="minisblack", planarconfig="contig")
    r = post(client, "/match", buf.getvalue(), dxf, camera_json(scene, -17.0, 12.0))
    assert r.status_code == 200, r.text
    body = r.json()
    assert abs(body["u0"] - scene.camera.u0) < 1.0 and abs(body["v0"] - scene.camera.v0) < 1.0


def _glb_json(glb: bytes) -> dict:
    magic, version, length = struct.unpack("<4sII", glb[:12])
    assert magic == b"glTF" and version == 2 and length == len(glb)
    clen, ctype = struct.unpack("<I4s", glb[12:20])
    assert ctype == b"JSON"
    return json.loads(glb[20:20 + clen])


def test_texture_with_known_offset(client, scene, dxf):
    r = post(client, "/texture", png_bytes(scene.image_rgb), dxf, camera_json(scene))
    assert r.status_code == 200, r.text[:300]
    assert r.headers["content-type"] == "model/gltf-binary"
    doc = _glb_json(r.content)
    origin = doc["scenes"][0]["extras"]["origin"]
    assert len(origin) == 3
    names = {m["name"] for m in doc["meshes"]}
    assert names == {b.name for b in scene.model.buildings}
    fractions = [f for m in doc["meshes"] for p in m["primitives"] for f in p["extras"]["visible_fraction"]]
    assert len(fractions) == len(scene.model.faces) and max(fractions) > 0.5
    # The geometry round-trips: +Y up, (X - ox, Z - oz, -(Y - oy)).
    mesh = trimesh.load(io.BytesIO(r.content), file_type="glb", force="scene")
    verts = np.concatenate([g.vertices for g in mesh.dump()])
    model_pts = np.column_stack([verts[:, 0] + origin[0], -verts[:, 2] + origin[1], verts[:, 1] + origin[2]])
    lo, hi = scene.model.bounds()
    np.testing.assert_allclose(model_pts.min(axis=0), lo, atol=0.01)
    np.testing.assert_allclose(model_pts.max(axis=0), hi, atol=0.01)


def test_texture_without_offset_matches_first(client, scene, dxf):
    cam = camera_json(scene, du=None, search_radius_px=None)
    cam = json.dumps({k: v for k, v in json.loads(cam).items() if v is not None})
    r = post(client, "/texture", png_bytes(scene.image_rgb), dxf, cam)
    assert r.status_code == 200, r.text[:300]
    assert r.content[:4] == b"glTF"


@pytest.mark.parametrize("camera, word", [
    ("not json", "json"),
    (json.dumps({"center": [0, 0, 2000]}), "focal_px"),
    (json.dumps({"focal_px": 0, "center": [0, 0, 2000]}), "focal_px"),
    (json.dumps({"focal_px": 9657, "center": [0, 0, 2000], "search_radius_px": 1e9}), "search_radius_px"),
])
def test_bad_camera_422(client, scene, dxf, camera, word):
    assert_problem(post(client, "/match", png_bytes(scene.image_rgb), dxf, camera), 422, word)


def test_camera_below_model_422(client, scene, dxf):
    cam = json.dumps({"focal_px": 9657, "center": [0, 0, 1.0], "u0": 0, "v0": 0})
    assert_problem(post(client, "/texture", png_bytes(scene.image_rgb), dxf, cam), 422, "above")


@pytest.mark.parametrize("model, status, word", [
    (b"", 400, ""),
    (b"this is not a dxf at all", 400, ""),
])
def test_bad_dxf_400(client, scene, model, status, word):
    assert_problem(post(client, "/match", png_bytes(scene.image_rgb), model, camera_json(scene)), status, word)


def test_missing_model_and_camera_parts(client, scene, dxf):
    img = png_bytes(scene.image_rgb)
    r = client.post("/match", files={"image": ("t.png", img)}, data={"camera": camera_json(scene)})
    assert_problem(r, 422, "model")
    r = client.post("/match", files={"image": ("t.png", img), "model": ("m.dxf", dxf)})
    assert_problem(r, 422, "camera")


def test_unknown_match_param_422(client, scene, dxf):
    r = post(client, "/match", png_bytes(scene.image_rgb), dxf, camera_json(scene), params={"bogus": 1})
    assert_problem(r, 422, "bogus")


def test_match_and_texture_with_a_no_data_collar(client, scene, dxf):
    """The scene's 16-bit tile with its west third a GDAL_NODATA collar: /match still finds
    the offset; /texture gives the faces over the collar less seen share (they are outside)
    than with the tag ignored (params.nodata = a value no pixel has), so no texture is
    coloured from the collar."""
    arr = scene.image_4band.copy()
    h, w = arr.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    arr[xx < w / 3 + 0.1 * yy] = 0
    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="minisblack", planarconfig="contig",
                     extratags=[(42113, "s", 0, "0", True)])
    tif = buf.getvalue()
    r = post(client, "/match", tif, dxf, camera_json(scene, 14.0, -9.0))
    assert r.status_code == 200, r.text
    body = r.json()
    assert abs(body["u0"] - scene.camera.u0) < 1.0 and abs(body["v0"] - scene.camera.v0) < 1.0
    seen = {}
    for name, params in (("tag", None), ("ignored", {"nodata": 1})):
        r = post(client, "/texture", tif, dxf, camera_json(scene), params=params)
        assert r.status_code == 200, r.text[:300]
        doc = _glb_json(r.content)
        seen[name] = np.array([f for m in doc["meshes"] for p in m["primitives"]
                               for f in p["extras"]["visible_fraction"]])
    assert (seen["tag"] <= seen["ignored"] + 1e-9).all()
    assert (seen["tag"] < seen["ignored"] - 0.2).sum() >= 5
