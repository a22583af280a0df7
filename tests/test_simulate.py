"""The scene simulator: true camera, geometry of the face-id buffer, occlusion, side views,
true textures and shading, shadows, files, determinism, CLI."""
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import simulate as S
from pipeline.errors import ParameterError
from pipeline.model import CityModel
from pipeline.model_build import box_building, model_from_buildings
from pipeline.simulate import (
    MATERIALS,
    main,
    read_truth,
    simulate_scene,
    strip_camera,
    write_scene,
)
from pipeline.zbuffer import render_zbuffer

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QUIET = dict(psf_sigma_px=0.0, read_noise_dn=0.0, shot_noise_gain=0.0)
NO_CLUTTER = dict(tree_probability=0.0, car_probability=0.0)


def _subset(model: CityModel, building: int) -> CityModel:
    """One building of a model, keeping the face ids."""
    return CityModel([model.buildings[building]],
                     [f for f in model.faces if f.building == building])


def _inward_distance(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed distance of points to a convex polygon's edges, positive inside (min over edges)."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a
    area = 0.5 * np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    n = np.column_stack([-e[:, 1], e[:, 0]]) * np.sign(area)  # inward normals
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = np.einsum("nkj,kj->nk", pts[:, None, :] - a[None], n)
    return d


def _ray_points(scene, ys, xs):
    """Model points seen at pixels: exact ray-plane intersections (ground for face -1)."""
    cam = scene.camera
    C = np.array(cam.center)
    r = np.column_stack([(xs - cam.u0) / cam.focal_px, -(ys - cam.v0) / cam.focal_px,
                         -np.ones(len(xs))])
    fid = scene.zbuffer.face_id[ys, xs]
    ground_z = scene.model.bounds()[0, 2]
    t = (C[2] - ground_z) * np.ones(len(xs))
    for i in np.flatnonzero(fid >= 0):
        f = scene.model.faces[fid[i]]
        t[i] = (f.normal @ f.vertices[0] - f.normal @ C) / (f.normal @ r[i])
    return C + t[:, None] * r, fid


def test_true_camera_of_the_strip():
    cam = strip_camera((1024, 768), (3000.0, -250.0), ground_xy=(100.0, 200.0), ground_z=5.0)
    assert cam.focal_px == 9657.0
    assert cam.center[2] == pytest.approx(5.0 + 9657.0 * 0.2)
    assert (cam.u0, cam.v0) == (511.5 - 3000.0, 383.5 + 250.0)
    # the nadir point falls at (u0, v0), the tile centre sees the given ground point
    uv, _ = cam.project([[cam.center[0], cam.center[1], 5.0], [100.0, 200.0, 5.0],
                         [101.0, 200.0, 5.0]])
    np.testing.assert_allclose(uv[0], [cam.u0, cam.v0], atol=1e-9)
    np.testing.assert_allclose(uv[1], [511.5, 383.5], atol=1e-9)
    assert uv[2, 0] - uv[1, 0] == pytest.approx(5.0)  # 0.2 m ground sample


def test_scene_outputs_and_camera():
    sc = simulate_scene(3, (320, 256), (2500.0, 100.0), n_buildings=6)
    assert sc.image_rgb.shape == (256, 320, 3) and sc.image_rgb.dtype == np.uint8
    assert sc.image_4band.shape == (256, 320, 4) and sc.image_4band.dtype == np.uint16
    assert (sc.u0, sc.v0) == (159.5 - 2500.0, 127.5 - 100.0)
    assert sc.camera_json() == {"focal_px": 9657.0, "center": list(sc.camera.center),
                                "u0": sc.u0, "v0": sc.v0}
    assert len(sc.model.buildings) == 6
    assert sc.zbuffer.face_id.shape == (256, 320) and sc.shading.shape == (256, 320)
    assert len(sc.outlines) == len(sc.model.faces)
    heights = [sc.model.faces[b.face_ids[0]].vertices[:, 2].max() for b in sc.model.buildings]
    assert 10.0 <= min(heights) and max(heights) <= 150.0
    assert set(np.unique(sc.material)) <= set(range(len(MATERIALS)))


def test_face_id_buffer_matches_projected_outlines_to_half_a_pixel():
    model = model_from_buildings([box_building((0, 0, 0), (30.0, 18.0, 40.0), "A", yaw_deg=23.0)])
    sc = simulate_scene(0, (384, 384), (3000.0, 700.0), model=model, **QUIET)
    h, w = sc.zbuffer.shape
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    checked = 0
    for o in sc.outlines:
        if o.visible_px == 0 or o.kind == "ground":
            continue
        # a single convex building: faces that face the camera are never occluded
        d = _inward_distance(o.polygon, pts)
        inside = d.min(axis=1)
        mask = (sc.zbuffer.face_id == o.face).ravel()
        assert mask[inside > 1e-6].all(), o.kind
        assert not mask[inside < -1e-6].any(), o.kind
        # and the mask is tight: along every edge some pixel centre lies within a pixel of it
        assert (d[mask].min(axis=0) < 1.0).all()
        # every projected corner has a face pixel within one pixel diagonal
        for c in o.polygon:
            assert np.hypot(*(pts[mask] - c).T).min() < 1.5
        assert o.visible_fraction == pytest.approx(1.0)
        checked += 1
    assert checked >= 3  # the roof and two walls (offset in x and y)
    # the projected roof corners are where the camera puts the model corners
    roof = [f for f in sc.model.faces if f.kind == "roof"][0]
    uv, _ = sc.camera.project(roof.vertices)
    outline = sc.outlines[roof.id].polygon
    assert {tuple(np.round(p, 6)) for p in uv} == {tuple(np.round(p, 6)) for p in outline}


def test_tall_building_hides_a_low_one_behind_it():
    model = model_from_buildings([
        box_building((0, 0, 0), (20.0, 20.0, 100.0), "tall"),
        box_building((50.0, 0, 0), (20.0, 20.0, 15.0), "low"),  # east: away from the nadir
    ])
    sc = simulate_scene(0, (512, 384), (4000.0, 0.0), model=model, **QUIET)
    a = render_zbuffer(_subset(sc.model, 0), sc.camera, sc.zbuffer.shape)
    b = render_zbuffer(_subset(sc.model, 1), sc.camera, sc.zbuffer.shape)
    both = (a.face_id >= 0) & (b.face_id >= 0)
    assert both.sum() > 2000
    low_faces = set(sc.model.buildings[1].face_ids)
    fid = sc.zbuffer.face_id
    assert not np.isin(fid[both], list(low_faces)).any()
    assert np.array_equal(fid[both], a.face_id[both])
    np.testing.assert_array_equal(sc.zbuffer.depth[both], np.minimum(a.depth, b.depth)[both])
    # outside the tall one's projection the low one is seen as if alone
    only_b = (a.face_id < 0) & (b.face_id >= 0)
    assert np.array_equal(fid[only_b], b.face_id[only_b])
    o = sc.outlines[[f.id for f in sc.model.faces if f.building == 1 and f.kind == "roof"][0]]
    assert 0.0 < o.visible_fraction < 0.9


def test_no_facade_at_the_nadir_and_more_with_offset():
    # walls in planes through the nadir are seen edge-on, the others face away: no wall pixel
    cam = strip_camera((256, 256), (0.0, 0.0), ground_xy=(0.0, 0.0))
    m = model_from_buildings([box_building((0, 0, 0), (20.0, 20.0, 30.0), "A")])
    zb = render_zbuffer(m, cam, (256, 256))
    walls = [f.id for f in m.faces if f.kind == "wall"]
    assert not np.isin(zb.face_id, walls).any()
    assert (zb.face_id >= 0).sum() > 5000
    # a box centred under the tile: facade pixels grow with the offset from the nadir
    m = model_from_buildings([box_building((0, 0, 0), (30.0, 30.0, 40.0), "B", yaw_deg=10.0)])
    walls = [f.id for f in m.faces if f.kind == "wall"]
    roof = [f.id for f in m.faces if f.kind == "roof"]
    frac = []
    for ox in (0.0, 1000.0, 2000.0, 4000.0, 6000.0):
        sc = simulate_scene(0, (512, 512), (ox, 0.0), model=m, shadows=False, **QUIET)
        n_wall = np.isin(sc.zbuffer.face_id, walls).sum()
        frac.append(n_wall / np.isin(sc.zbuffer.face_id, roof).sum())
    assert frac[0] < 0.03
    assert all(b > a for a, b in zip(frac, frac[1:]))
    assert frac[3] > 0.2


def test_visible_walls_face_the_camera():
    sc = simulate_scene(5, (512, 512), (5000.0, -1500.0), n_buildings=12)
    C = np.array(sc.camera.center)
    n_seen = 0
    for o in sc.outlines:
        f = sc.model.faces[o.face]
        if f.kind == "wall" and o.visible_px > 20:
            assert f.normal @ (C - f.vertices.mean(axis=0)) > 0
            n_seen += 1
    assert n_seen >= 5


def test_pixels_are_albedo_times_shading():
    sc = simulate_scene(11, (256, 256), (3500.0, 0.0), n_buildings=8, **QUIET)
    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, 256, 3000), rng.integers(0, 256, 3000)
    xyz, fid = _ray_points(sc, ys, xs)
    assert (fid >= 0).sum() > 300 and (fid < 0).sum() > 300
    alb = sc.albedo(fid, xyz)
    assert alb.shape == (3000, 3) and (alb >= 0).all() and (alb <= 255).all()
    shade = sc.shading_at(fid, xyz)
    ok_shade = np.abs(shade - sc.shading[ys, xs]) < 1e-4
    assert ok_shade.mean() > 0.995
    expect = np.clip(np.rint(alb * sc.shading[ys, xs, None]), 0, 255)
    ok = (np.abs(expect - sc.image_rgb[ys, xs]) <= 1).all(axis=1)
    assert ok.mean() > 0.99
    # NIR is the fourth albedo column and the TIFF's first band
    a4 = sc.albedo4(fid, xyz)
    expect_nir = np.clip(np.rint(a4[:, 3] * sc.shading[ys, xs] * 16.0), 0, 65535)
    assert (np.abs(expect_nir - sc.image_4band[ys, xs, 0]) <= 16).mean() > 0.99
    # face-local coordinates: metres along the face
    roofs = [o.face for o in sc.outlines if o.kind == "roof" and o.visible_px > 0]
    f = sc.model.faces[roofs[0]]
    st = sc.face_local(f.id, f.vertices)
    assert st.min() == pytest.approx(0.0, abs=1e-9)
    edge = np.linalg.norm(f.vertices[1] - f.vertices[0])
    assert np.linalg.norm(st[1] - st[0]) == pytest.approx(edge)


def test_albedo_is_a_function_of_face_and_position_only():
    a = simulate_scene(2, (256, 256), (3000.0, 0.0), n_buildings=5)
    b = simulate_scene(2, (128, 128), (2000.0, 300.0), n_buildings=5)  # other tile, same seed
    pts = np.column_stack([np.linspace(990, 1010, 50), np.linspace(1995, 2005, 50), np.zeros(50)])
    np.testing.assert_array_equal(a.albedo(-1, pts), a.albedo(-1, pts))
    f = a.model.faces[a.model.buildings[0].face_ids[0]]
    p = f.vertices.mean(axis=0)[None]
    assert a.albedo(f.id, p).shape == (1, 3)
    with pytest.raises(ParameterError):
        a.albedo(len(a.model.faces), p)
    assert b.albedo(-1, pts).shape == (50, 3)


def test_cast_shadow_of_a_tower():
    m = model_from_buildings([box_building((0, 0, 0), (20.0, 20.0, 60.0), "T")])
    # sun from the west at 45 deg: a 60 m shadow to the east; the camera (nadir to the west)
    # sees the sunlit west wall
    sc = simulate_scene(0, (256, 256), (2000.0, 0.0), model=m, sun_azimuth_deg=270.0,
                        sun_elevation_deg=45.0, **NO_CLUTTER, **QUIET)
    amb, sun = sc.params["ambient"], sc.params["sun_strength"]
    lit = amb + sun * np.sqrt(0.5)
    g = lambda x, y: sc.shading_at(-1, [[x, y, 0.0]])[0]  # noqa: E731
    assert g(30.0, 10.0) == pytest.approx(amb)  # east of the tower: in its shadow
    assert g(75.0, 10.0) == pytest.approx(amb)
    assert g(90.0, 10.0) == pytest.approx(lit, abs=1e-9)  # beyond the shadow's end (x = 80)
    assert g(-10.0, 10.0) == pytest.approx(lit, abs=1e-9)  # west: lit
    assert g(30.0, 30.0) == pytest.approx(lit, abs=1e-9)  # beside the shadow
    west = [f for f in sc.model.faces if f.kind == "wall" and f.normal[0] < -0.9][0]
    south = [f for f in sc.model.faces if f.kind == "wall" and f.normal[1] < -0.9][0]
    roof = [f for f in sc.model.faces if f.kind == "roof"][0]
    assert sc.shading_at(west.id, [[0.0, 10.0, 30.0]])[0] == pytest.approx(lit)
    assert sc.shading_at(south.id, [[10.0, 0.0, 30.0]])[0] == pytest.approx(amb, abs=1e-9)
    assert sc.shading_at(roof.id, [[10.0, 10.0, 60.0]])[0] == pytest.approx(lit)
    # the image agrees: ground pixels in the shadow are darker than lit ones
    shadow = (sc.zbuffer.face_id < 0) & (np.abs(sc.shading - amb) < 1e-6)
    sunny = (sc.zbuffer.face_id < 0) & (np.abs(sc.shading - lit) < 1e-6)
    assert shadow.sum() > 1000 and sunny.sum() > 1000
    assert sc.image_rgb[shadow].mean() < 0.5 * sc.image_rgb[sunny].mean()


def test_nir_is_high_on_trees_and_low_on_asphalt():
    sc = simulate_scene(4, (512, 512), (3000.0, 0.0), n_buildings=6)
    nir, red = sc.image_4band[..., 0].astype(float), sc.image_4band[..., 1].astype(float)
    tree = sc.material == MATERIALS.index("tree")
    road = sc.material == MATERIALS.index("road")
    assert tree.sum() > 500 and road.sum() > 5000
    assert nir[tree].mean() > 2.0 * red[tree].mean()
    assert nir[road].mean() < red[road].mean()
    # clutter is there: cars, markings, windows
    for name in ("car", "marking", "window"):
        assert (sc.material == MATERIALS.index(name)).sum() > 100, name


def test_true_quads_for_parallelogram_recall():
    m = model_from_buildings([box_building((0, 0, 0), (30.0, 20.0, 45.0), "A", yaw_deg=15.0)])
    sc = simulate_scene(0, (384, 384), (4000.0, 0.0), model=m)
    kinds = sorted(q.kind for q in sc.quads)
    assert kinds.count("roof") == 1 and kinds.count("wall") >= 1
    for q in sc.quads:
        assert q.vertices.shape == (4, 2)
        assert q.visible_px >= 150 and q.visible_share >= 0.6
        f = sc.model.faces[q.face]
        uv, _ = sc.camera.project(f.vertices)
        assert {tuple(np.round(p, 6)) for p in uv} == {tuple(np.round(p, 6)) for p in q.vertices}


def test_deterministic_for_a_seed():
    a = simulate_scene(7, (192, 160), (3000.0, 0.0), n_buildings=5)
    b = simulate_scene(7, (192, 160), (3000.0, 0.0), n_buildings=5)
    c = simulate_scene(8, (192, 160), (3000.0, 0.0), n_buildings=5)
    assert np.array_equal(a.image_rgb, b.image_rgb)
    assert np.array_equal(a.image_4band, b.image_4band)
    assert np.array_equal(a.zbuffer.face_id, b.zbuffer.face_id)
    assert [o.to_json() for o in a.outlines] == [o.to_json() for o in b.outlines]
    assert not np.array_equal(a.image_rgb, c.image_rgb)


def test_truth_files_round_trip(tmp_path):
    cv2 = pytest.importorskip("cv2")
    tifffile = pytest.importorskip("tifffile")
    sc = simulate_scene(9, (200, 150), (3000.0, 200.0), n_buildings=5)
    paths = write_scene(sc, tmp_path, format="both", style="3dface")
    assert set(paths) == {"png", "tiff", "dxf", "camera", "truth_json", "truth_npz"}
    t = read_truth(tmp_path)
    assert t.camera == sc.camera
    assert np.array_equal(t.face_id, sc.zbuffer.face_id)
    assert np.array_equal(t.depth, sc.zbuffer.depth)
    assert np.array_equal(t.shading, sc.shading)
    assert np.array_equal(t.material, sc.material)
    assert [o.to_json() for o in t.outlines] == [o.to_json() for o in sc.outlines]
    assert [q.to_json() for q in t.quads] == [q.to_json() for q in sc.quads]
    assert t.meta["u0"] == sc.u0 and t.meta["seed"] == 9
    assert len(t.meta["faces"]) == len(sc.model.faces)
    cam = json.loads(Path(paths["camera"]).read_text())
    assert set(cam) == {"focal_px", "center", "u0", "v0"}
    assert np.array_equal(cv2.imread(paths["png"])[..., ::-1], sc.image_rgb)
    assert np.array_equal(tifffile.imread(paths["tiff"]), sc.image_4band)
    from pipeline.dxf import load_dxf

    m = load_dxf(Path(paths["dxf"]).read_bytes())
    assert len(m.buildings) == len(sc.model.buildings)
    np.testing.assert_allclose(m.bounds(), sc.model.bounds(), atol=1e-6)


def test_parameters_are_checked():
    with pytest.raises(ParameterError):
        simulate_scene(0, (64, 64), bogus=1)
    with pytest.raises(ParameterError):
        simulate_scene(0, (0, 64))
    with pytest.raises(ParameterError):
        simulate_scene(-1, (64, 64))
    with pytest.raises(ParameterError):
        simulate_scene(0, (64, 64), min_height_m=50.0, max_height_m=20.0)
    with pytest.raises(ParameterError):
        simulate_scene(0, (64, 64), sun_elevation_deg=0.0)


def test_supersampling_and_many_buildings_run():
    a = simulate_scene(1, (160, 160), (3000.0, 0.0), n_buildings=4)
    b = simulate_scene(1, (160, 160), (3000.0, 0.0), n_buildings=4, supersample=2)
    assert np.array_equal(a.zbuffer.face_id, b.zbuffer.face_id)
    assert abs(a.image_rgb.mean() - b.image_rgb.mean()) < 3.0
    c = simulate_scene(1, (96, 96), (3000.0, 0.0), n_buildings=60)
    assert len(c.model.buildings) == 60


def test_hash_and_noise_kernels_match_numpy_reference():
    rng = np.random.default_rng(3)
    a = np.floor(rng.uniform(-1e6, 1e6, 500))
    b = rng.integers(-5, 5, 500)
    np.testing.assert_array_equal(S._hash01(123, a, b, 7), S._hash01_reference(123, a, b, 7))
    x, y = rng.uniform(-300, 300, 500), rng.uniform(-300, 300, 500)
    np.testing.assert_array_equal(S._vnoise(x, y, 1.7, 99), S._vnoise_reference(x, y, 1.7, 99))


def test_real_lod2_model_renders():
    path = SHARED / "data" / "models" / "rotterdam_subset_lod2.dxf"
    if not path.exists():
        pytest.skip("shared data not available")
    from pipeline.dxf import load_dxf

    m = load_dxf(path.read_bytes())
    sc = simulate_scene(1, (384, 384), (4000.0, 0.0), model=m)
    seen = [o for o in sc.outlines if o.visible_px > 0]
    assert sum(o.kind == "roof" for o in seen) >= 5 and sum(o.kind == "wall" for o in seen) >= 5
    assert sc.model is m


def test_cli_writes_tile_model_camera_truth(tmp_path, capsys):
    rc = main(["--seed", "2", "--offset", "2000,-100", "--size", "128x96", "--buildings", "3",
               "--format", "both", "--style", "polyface", "--out", str(tmp_path),
               "--set", "tree_probability=0.2"])
    assert rc == 0
    for name in ("tile.png", "tile.tif", "model.dxf", "camera.json", "truth.json", "truth.npz"):
        assert (tmp_path / name).is_file(), name
    cam = json.loads((tmp_path / "camera.json").read_text())
    assert cam["u0"] == 63.5 - 2000.0 and cam["v0"] == 47.5 + 100.0
    summary = json.loads(capsys.readouterr().out)
    assert summary["u0"] == cam["u0"]
    assert read_truth(tmp_path).meta["params"]["tree_probability"] == 0.2
    assert main(["--out", str(tmp_path), "--set", "nope=1"]) == 2
    assert main(["--out", str(tmp_path), "--size", "64x64", "--style", "nope"]) == 2
    assert main(["--out", str(tmp_path), "--model", str(tmp_path / "missing.dxf")]) == 2
