"""glTF export (pipeline/gltf.py): structure, axes and origin, geometry, textures read back."""
from __future__ import annotations

import io

import numpy as np
import pytest

from pipeline.camera import SimpleCamera
from pipeline.gltf import (
    default_origin,
    export_glb,
    gltf_to_model,
    model_to_gltf,
    read_accessor,
    read_glb,
    read_image,
)
from pipeline.model import Building, CityModel, Face
from pipeline.texture import TextureParams, map_textures
from tests.test_texture import CAM, SHAPE, bilinear, ray_cast, scene


def textured_scene(occluder=True, params=TextureParams()):
    model, rc, img = scene(occluder=occluder)
    return map_textures(img, model, CAM, params, zbuffer=rc), rc, img


def primitives(gltf):
    for m, mesh in enumerate(gltf.get("meshes", [])):
        for prim in mesh["primitives"]:
            yield m, prim


def test_structure_and_extras():
    tm, _, _ = textured_scene()
    glb = export_glb(tm)
    gltf, bin_data = read_glb(glb)
    assert gltf["asset"]["version"] == "2.0"
    assert len(glb) % 4 == 0
    assert gltf["buffers"][0]["byteLength"] == len(bin_data)
    names = [n["name"] for n in gltf["nodes"]]
    assert names == [b.name for b in tm.model.buildings] == ["B", "A"]
    assert all(v["byteOffset"] % 4 == 0 for v in gltf["bufferViews"])
    seen_faces = []
    for _, prim in primitives(gltf):
        ex = prim["extras"]
        assert len(ex["face_ids"]) == len(ex["visible_fraction"]) == len(ex["pixels_per_metre"])
        for fid, vf, ppm in zip(ex["face_ids"], ex["visible_fraction"], ex["pixels_per_metre"]):
            assert vf == pytest.approx(tm.faces[fid].visible_fraction, abs=1e-6)
            assert ppm == pytest.approx(tm.faces[fid].pixels_per_metre, abs=1e-6)
        mat = gltf["materials"][prim["material"]]
        textured = "baseColorTexture" in mat["pbrMetallicRoughness"]
        assert textured == ("TEXCOORD_0" in prim["attributes"])
        for fid in ex["face_ids"]:
            assert tm.faces[fid].textured == textured
        seen_faces += ex["face_ids"]
        # POSITION min/max are exact.
        acc = gltf["accessors"][prim["attributes"]["POSITION"]]
        pos = read_accessor(gltf, bin_data, prim["attributes"]["POSITION"])
        assert acc["min"] == [float(x) for x in pos.min(0)]
        assert acc["max"] == [float(x) for x in pos.max(0)]
    # Every face is written once, unseen ones (back walls, grounds) included.
    assert sorted(seen_faces) == list(range(len(tm.model.faces)))
    assert any(not f.textured for f in tm.faces)
    assert gltf["images"][0]["mimeType"] == "image/png"
    assert gltf["samplers"][0]["wrapS"] == 33071


def test_axes_and_origin_exact():
    tm, _, _ = textured_scene()
    origin = (100.0, -10.0, 0.0)
    gltf, bin_data = read_glb(export_glb(tm, origin=origin))
    assert gltf["scenes"][0]["extras"]["origin"] == list(origin)
    # Box B spans x 100..120, y -10..10, z 0..30: in glTF x 0..20, y 0..30, z -20..0.
    node = gltf["nodes"][0]
    allpos = np.concatenate([read_accessor(gltf, bin_data, p["attributes"]["POSITION"])
                             for p in gltf["meshes"][node["mesh"]]["primitives"]])
    assert allpos.min(0).tolist() == [0.0, 0.0, -20.0]
    assert allpos.max(0).tolist() == [20.0, 30.0, 0.0]
    # A model point (X, Y, Z) -> (X - ox, Z - oz, -(Y - oy)), and back.
    p = np.array([[101.5, 7.25, 12.0]])
    assert model_to_gltf(p, origin).tolist() == [[1.5, 12.0, -17.25]]
    assert gltf_to_model(model_to_gltf(p, origin), origin).tolist() == p.tolist()
    # The default origin is whole metres at the footprint centre and the lowest Z.
    assert default_origin(tm.model) == (100.0, -1.0, 0.0)


def test_surfaces_coincide_with_model_and_normals_are_consistent():
    tm, _, _ = textured_scene()
    # Large coordinates (a national grid): float32 alone would be off by centimetres.
    model = tm.model
    shift = np.array([85_000.0, 447_000.0, 3.0])
    faces = [Face(f.id, f.building, f.vertices + shift, f.triangles, f.boundary, f.normal, f.kind)
             for f in model.faces]
    big = CityModel(model.buildings, faces)
    tm.model = big
    gltf, bin_data = read_glb(export_glb(tm))
    origin = gltf["scenes"][0]["extras"]["origin"]
    for _, prim in primitives(gltf):
        pos = read_accessor(gltf, bin_data, prim["attributes"]["POSITION"])
        nrm = read_accessor(gltf, bin_data, prim["attributes"]["NORMAL"])
        ind = read_accessor(gltf, bin_data, prim["indices"]).reshape(-1, 3)
        xyz = gltf_to_model(pos, origin)
        start = 0
        for fid in prim["extras"]["face_ids"]:
            v = big.faces[fid].vertices
            assert np.abs(xyz[start:start + len(v)] - v).max() < 1e-3  # well under 1 cm
            start += len(v)
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
        t = pos[ind].astype(float)
        cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        assert (np.einsum("ij,ij->i", cross, nrm[ind[:, 0]]) > 0).all()  # CCW about the normal


def _texture_at(gltf, bin_data, prim, bary, tri_index):
    pos = read_accessor(gltf, bin_data, prim["attributes"]["POSITION"]).astype(float)
    uv = read_accessor(gltf, bin_data, prim["attributes"]["TEXCOORD_0"]).astype(float)
    ind = read_accessor(gltf, bin_data, prim["indices"]).reshape(-1, 3)
    tri = ind[tri_index]
    p = np.einsum("nk,nkd->nd", bary, pos[tri])
    q = np.einsum("nk,nkd->nd", bary, uv[tri])
    mat = gltf["materials"][prim["material"]]
    tex = gltf["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    atlas = read_image(gltf, bin_data, tex["source"])
    ah, aw = atlas.shape[:2]
    return p, bilinear(atlas, q[:, 0] * aw - 0.5, q[:, 1] * ah - 0.5)


@pytest.mark.parametrize("fmt,tol", [("png", 20), ("jpeg", 28)])
def test_glb_texture_equals_image_at_face_points(fmt, tol):
    tm, rc, img = textured_scene(params=TextureParams(texture_image_format=fmt))
    gltf, bin_data = read_glb(export_glb(tm))
    origin = gltf["scenes"][0]["extras"]["origin"]
    rng = np.random.default_rng(11)
    checked = 0
    for _, prim in primitives(gltf):
        if "TEXCOORD_0" not in prim["attributes"]:
            continue
        ind = read_accessor(gltf, bin_data, prim["indices"]).reshape(-1, 3)
        n = 3000
        k = rng.integers(0, len(ind), n)
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        bary = np.column_stack([1 - s, s * (1 - r2), s * r2])
        p, got = _texture_at(gltf, bin_data, prim, bary, k)
        xyz = gltf_to_model(p, origin)
        uv, _ = CAM.project(xyz)
        xi, yi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        H, W = SHAPE
        inb = (xi >= 2) & (xi < W - 2) & (yi >= 2) & (yi < H - 2)
        xi, yi = np.clip(xi, 2, W - 3), np.clip(yi, 2, H - 3)
        # Ground truth: the point's face owns the 5 x 5 pixels around its projection.
        fid_of_tri = np.repeat(prim["extras"]["face_ids"],
                               [len(tm.model.faces[f].vertices) for f in prim["extras"]["face_ids"]])
        vert_face = fid_of_tri[ind[k, 0]]
        ok = inb.copy()
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                ok &= rc.face_id[yi + dy, xi + dx] == vert_face
        if ok.sum() < 50:
            continue
        want = bilinear(img, uv[ok, 0], uv[ok, 1])
        err = np.abs(got[ok] - want).max(axis=1)
        assert np.mean(err <= tol) >= 0.95, np.percentile(err, [50, 90, 99])
        checked += ok.sum()
    assert checked > 1000


def test_unseen_faces_kept_untextured():
    # A model the camera cannot see at all (the tile is far away): every face untextured.
    model, rc, img = scene(occluder=False)
    cam = CAM.with_offset(10_000.0, 10_000.0)
    tm = map_textures(img, model, cam, zbuffer=ray_cast(model, cam, SHAPE))
    gltf, bin_data = read_glb(export_glb(tm))
    assert "images" not in gltf and "textures" not in gltf
    (prim,) = gltf["meshes"][0]["primitives"]
    assert prim["extras"]["face_ids"] == list(range(len(model.faces)))
    assert prim["extras"]["visible_fraction"] == [0.0] * len(model.faces)
    assert "TEXCOORD_0" not in prim["attributes"]
    assert gltf["materials"][prim["material"]]["name"] == "unseen"


def test_trimesh_reads_it():
    trimesh = pytest.importorskip("trimesh")
    tm, _, _ = textured_scene()
    glb = export_glb(tm)
    sc = trimesh.load(io.BytesIO(glb), file_type="glb")
    n_vertices = sum(len(g.vertices) for g in sc.geometry.values())
    assert n_vertices == sum(len(f.vertices) for f in tm.model.faces)
    n_prims = sum(1 for _ in primitives(read_glb(glb)[0]))
    assert n_prims == 4  # 2 buildings x (textured, unseen)
    assert len(sc.graph.nodes_geometry) == n_prims


def test_big_indices_use_uint32():
    # One planar face of 70,000 vertices (a fine circle, fan-triangulated), seen nowhere.
    n = 70_000
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.column_stack([10 * np.cos(ang), 10 * np.sin(ang), np.full(n, 5.0)])
    tri = np.column_stack([np.zeros(n - 2), np.arange(1, n - 1), np.arange(2, n)]).astype(np.int32)
    bnd = np.column_stack([np.arange(n), np.roll(np.arange(n), -1)]).astype(np.int32)
    model = CityModel([Building(0, "disc", (0,))], [Face(0, 0, v, tri, bnd, np.array([0, 0, 1.0]))])
    cam = SimpleCamera(1000.0, (0, 0, 300.0), u0=1e5, v0=1e5)
    img = np.zeros((8, 8, 3), np.uint8)

    class ZB:
        face_id = np.full((8, 8), -1, np.int32)
        depth = np.full((8, 8), np.inf, np.float32)

    tm = map_textures(img, model, cam, zbuffer=ZB())
    assert tm.faces[0].outside_fraction == 1.0
    gltf, bin_data = read_glb(export_glb(tm))
    (prim,) = gltf["meshes"][0]["primitives"]
    assert gltf["accessors"][prim["indices"]]["componentType"] == 5125
    ind = read_accessor(gltf, bin_data, prim["indices"])
    assert ind.max() == n - 1 and len(ind) == 3 * (n - 2)
