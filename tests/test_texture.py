"""Side-view mapping (pipeline/texture.py): known geometry in, known colours out.

Scenes are rendered here by an independent per-pixel ray caster (not pipeline.zbuffer), so the
texture mapping is checked against a second implementation of the same camera.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.camera import SimpleCamera
from pipeline.errors import CameraError, ModelError, ParameterError
from pipeline.model import Building, CityModel, Face
from pipeline.model_build import box_building, model_from_buildings
from pipeline.params import parse_params
from pipeline.texture import (
    OCCLUDED_OTHER,
    OUTSIDE,
    SEEN,
    TEXTURE_PARAM_CLASSES,
    TextureParams,
    face_frame,
    map_textures,
    pack_shelves,
    pack_shelves_reference,
    plane_homography,
    texel_states,
    texel_states_reference,
    texture_colour,
)


# --------------------------------------------------------------------------------------------
# An independent renderer: per-pixel ray casting against every face's plane
# --------------------------------------------------------------------------------------------

@dataclass
class RayCast:
    face_id: np.ndarray  # (H, W) int32, -1 background
    depth: np.ndarray  # (H, W) float32, inf background
    xyz: np.ndarray  # (H, W, 3) hit point


def ray_cast(model: CityModel, cam: SimpleCamera, shape) -> RayCast:
    """What ``cam`` sees at every pixel centre: nearest face hit by the pixel's ray."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    cx, cy, cz = cam.center
    f = cam.focal_px
    # Ray points P(Z) = A + Z * B (the simple camera unprojected at height Z).
    A = np.stack([cx + (u - cam.u0) * cz / f, cy - (v - cam.v0) * cz / f, np.zeros_like(u)], -1)
    B = np.stack([-(u - cam.u0) / f, (v - cam.v0) / f, np.ones_like(u)], -1)
    best = np.full(shape, np.inf)
    fid = np.full(shape, -1, np.int32)
    xyz = np.zeros(shape + (3,))
    for face in model.faces:
        n = face.normal
        c = n @ face.vertices[0]
        nb = B @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = (c - A @ n) / nb
        Z = np.where(np.isfinite(Z), Z, -1e9)  # rays parallel to the plane miss it
        P = A + Z[..., None] * B
        inside = np.zeros(shape, bool)
        for tri in face.vertices[face.triangles]:
            # Barycentric test in the plane (3D, via areas against the normal).
            e0, e1, e2 = tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]
            s0 = np.cross(e0, P - tri[0]) @ n
            s1 = np.cross(e1, P - tri[1]) @ n
            s2 = np.cross(e2, P - tri[2]) @ n
            sgn = np.sign(np.cross(e0, tri[2] - tri[0]) @ n)
            inside |= (s0 * sgn >= 0) & (s1 * sgn >= 0) & (s2 * sgn >= 0)
        d = cz - Z
        hit = inside & np.isfinite(d) & (d > 0) & (d < best)
        best[hit] = d[hit]
        fid[hit] = face.id
        xyz[hit] = P[hit]
    return RayCast(fid, best.astype(np.float32), xyz)


def albedo(face_id: np.ndarray, xyz: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Smooth per-face pattern: a base colour modulated by slow waves in model coordinates."""
    base = palette[np.maximum(face_id, 0)].astype(float)
    wave = 30 * np.sin(xyz[..., 0] * 0.7 + xyz[..., 2] * 0.9) * np.cos(xyz[..., 1] * 0.6)
    img = np.clip(base + wave[..., None], 0, 255)
    img[face_id < 0] = (40, 40, 40)
    return np.rint(img).astype(np.uint8)


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample at pixel-centre coordinates (clamped at the border)."""
    H, W = img.shape[:2]
    x = np.clip(x, 0, W - 1)
    y = np.clip(y, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(int), W - 2)
    y0 = np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = img.astype(float)
    return ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x0 + 1]
            + (1 - fx) * fy * im[y0 + 1, x0] + fx * fy * im[y0 + 1, x0 + 1])


def texture_lookup(tm, face_id: int, pts: np.ndarray) -> np.ndarray:
    """Colour of model points on a face, looked up through its UVs in its atlas (bilinear)."""
    ft = tm.faces[face_id]
    face = tm.model.faces[face_id]
    fr = face_frame(face)
    st = (pts - fr.origin) @ np.stack([fr.e1, fr.e2], 1)
    # UV is affine in the plane coordinates: fit it from the vertices.
    M, *_ = np.linalg.lstsq(np.column_stack([fr.st, np.ones(len(fr.st))]), ft.uv, rcond=None)
    uv = np.column_stack([st, np.ones(len(st))]) @ M
    atlas = tm.atlases[ft.atlas]
    ah, aw = atlas.shape[:2]
    return bilinear(atlas, uv[:, 0] * aw - 0.5, uv[:, 1] * ah - 0.5)


def sample_face(face: Face, n: int, rng) -> np.ndarray:
    """Uniform random points on a face."""
    tri = face.vertices[face.triangles]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = rng.choice(len(tri), n, p=a / a.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return np.einsum("nk,nkd->nd", w, tri[k])


# A tile with two boxes: B (x 100..120, y -10..10) with its west and south walls towards the
# camera, and a taller box A in front of part of B's west wall (x 80..90, y -12..-2), hiding
# the wall's lower part for y in about -3.5..8.2. The camera is at x = 0, y = -60: every west
# and south wall faces it, every east and north wall is hidden by its own building.
CAM = SimpleCamera(focal_px=1000.0, center=(0.0, -60.0, 300.0), u0=-220.0, v0=280.0)
SHAPE = (160, 256)


def scene(occluder=True):
    blds = [box_building((100.0, -10.0, 0.0), (20.0, 20.0, 30.0), "B")]
    if occluder:
        blds.append(box_building((80.0, -12.0, 0.0), (10.0, 10.0, 45.0), "A"))
    model = model_from_buildings(blds)
    rng = np.random.default_rng(3)
    palette = rng.integers(60, 200, size=(len(model.faces), 3))
    if occluder:  # the occluder is saturated red, far from any of B's colours and the grey
        for f in model.faces:
            if f.building == 1:
                palette[f.id] = (230, 20, 20)
        for f in model.faces:
            if f.building == 0:
                palette[f.id] = (40 + f.id * 15, 160, 90)
    rc = ray_cast(model, CAM, SHAPE)
    img = albedo(rc.face_id, rc.xyz, palette)
    return model, rc, img


def west_wall(model, building=0):
    for f in model.faces:
        if f.building == building and f.kind == "wall" and f.normal[0] < -0.9:
            return f
    raise AssertionError("no west wall")


def east_wall(model, building=0):
    for f in model.faces:
        if f.building == building and f.kind == "wall" and f.normal[0] > 0.9:
            return f
    raise AssertionError("no east wall")


def visible_points(face, rc, pts, margin=1.5, cam=CAM):
    """Points whose projection is well inside the face's visible region (ground truth)."""
    uv, _ = cam.project(pts)
    H, W = SHAPE
    xi, yi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    ok = (xi >= 2) & (xi < W - 2) & (yi >= 2) & (yi < H - 2)
    r = int(np.ceil(margin))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ok &= rc.face_id[np.clip(yi + dy, 0, H - 1), np.clip(xi + dx, 0, W - 1)] == face.id
    return ok, uv


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------

def test_params_parse_and_validate():
    (p,) = parse_params(TEXTURE_PARAM_CLASSES, {"texture_atlas_size": 1024,
                                                "texture_max_side_px": 512})
    assert p.texture_atlas_size == 1024
    with pytest.raises(ParameterError):
        parse_params(TEXTURE_PARAM_CLASSES, {"texture_max_side_px": 4096,
                                             "texture_atlas_size": 4096})
    with pytest.raises(ParameterError):
        parse_params(TEXTURE_PARAM_CLASSES, {"texture_fill_grey": 300})


def test_textures_equal_image_on_visible_faces():
    model, rc, img = scene(occluder=False)
    tm = map_textures(img, model, CAM, zbuffer=rc)
    rng = np.random.default_rng(0)
    checked = 0
    for face in model.faces:
        ft = tm.faces[face.id]
        pts = sample_face(face, 400, rng)
        ok, uv = visible_points(face, rc, pts)
        if ok.sum() < 20:
            continue
        assert ft.textured and ft.visible_fraction > 0.5
        got = texture_lookup(tm, face.id, pts[ok])
        want = bilinear(img, uv[ok, 0], uv[ok, 1])
        err = np.abs(got - want).max(axis=1)
        assert np.mean(err <= 20) >= 0.95, (face.kind, np.percentile(err, [50, 90, 99]))
        checked += 1
    assert checked == 3  # roof, west and south walls


def test_resolution_follows_the_image():
    model, rc, img = scene(occluder=False)
    tm = map_textures(img, model, CAM, zbuffer=rc)
    wall = west_wall(model)
    ft = tm.faces[wall.id]
    # West wall at x = 100, 20 m long (y), 30 m tall: along y 1000/(300 - z) px/m (3.33..3.70),
    # along z the relief displacement d u / d z = 1000 * 100 / (300 - z)^2 (1.11..1.37 px/m).
    ppm_s, ppm_t = ft.px_per_m
    assert ppm_s == pytest.approx(1000 / 270, rel=1e-6)
    # Relief displacement is radial from the nadir: its rate at the top far corner (y = 10) is
    # 1000 * |(100, -60 - 10)| / 270^2.
    assert ppm_t == pytest.approx(1000 * np.hypot(100, 70) / 270**2, rel=1e-6)
    w, h = ft.size
    assert w == int(np.ceil(20 * 1000 / 270)) and h == int(np.ceil(30 * ppm_t))
    # The isotropic average matches the projected area.
    uv, _ = CAM.project(wall.vertices)
    x, y = uv[:, 0], uv[:, 1]
    area_px = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert ft.pixels_per_metre == pytest.approx(np.sqrt(area_px / 600.0), rel=1e-9)
    # The cap bounds it.
    tm2 = map_textures(img, model, CAM, TextureParams(texture_max_px_per_m=1.0), zbuffer=rc)
    assert tm2.faces[wall.id].size == (20, 30)


def test_occluded_facade_gets_fill_not_occluder():
    model, rc, img = scene(occluder=True)
    tm = map_textures(img, model, CAM, zbuffer=rc)
    wall = west_wall(model, 0)
    ft = tm.faces[wall.id]
    assert ft.textured
    assert 0.2 < ft.visible_fraction < 0.9
    assert ft.occluded_other_fraction > 0.1
    rng = np.random.default_rng(1)
    pts = sample_face(wall, 3000, rng)
    uv, d = CAM.project(pts)
    xi, yi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    occ_face = rc.face_id[yi, xi]
    hidden = np.array([model.faces[f].building == 1 if f >= 0 else False for f in occ_face])
    assert hidden.sum() > 300
    got = texture_lookup(tm, wall.id, pts[hidden])
    red = np.array([230, 20, 20], float)
    near_red = np.abs(got - red).max(axis=1) <= 60
    assert near_red.mean() <= 0.02, near_red.mean()
    grey = np.abs(got - 128).max(axis=1) <= 3
    assert grey.mean() >= 0.85, grey.mean()
    # And the seen part still carries the image.
    ok, uvv = visible_points(wall, rc, pts)
    err = np.abs(texture_lookup(tm, wall.id, pts[ok]) - bilinear(img, uvv[ok, 0], uvv[ok, 1]))
    assert np.mean(err.max(axis=1) <= 20) >= 0.95


def test_back_facing_walls_are_self_occluded():
    model, rc, img = scene(occluder=False)
    tm = map_textures(img, model, CAM, zbuffer=rc)
    ft = tm.faces[east_wall(model).id]
    assert ft.visible_fraction == 0 and not ft.textured
    assert ft.occluded_self_fraction == pytest.approx(1.0)
    ground = [f for f in model.faces if f.kind == "ground"][0]
    assert tm.faces[ground.id].visible_fraction == 0


def test_outside_the_tile():
    model, rc, img = scene(occluder=False)
    roof = [f for f in model.faces if f.kind == "roof"][0]
    cam = CAM.with_offset(CAM.u0 - 187.0, CAM.v0)  # the roof's west ~half leaves the tile
    uv, _ = cam.project(roof.vertices)
    want = (-0.5 - uv[:, 0].min()) / np.ptp(uv[:, 0])
    assert 0.3 < want < 0.7
    tm = map_textures(img, model, cam, zbuffer=ray_cast(model, cam, SHAPE))
    ft = tm.faces[roof.id]
    assert ft.outside_fraction == pytest.approx(want, abs=0.03)
    assert ft.visible_fraction == pytest.approx(1 - want, abs=0.03)


def test_edge_on_and_subpixel_faces_do_not_crash():
    # A wall in the plane x = 0 contains the camera centre: seen exactly edge-on.
    # A 2 cm square roof is far below a pixel.
    verts_wall = np.array([[0.0, 10, 0], [0, 20, 0], [0, 20, 10], [0, 10, 10]])
    verts_tiny = np.array([[50.0, 0, 5], [50.02, 0, 5], [50.02, 0.02, 5], [50, 0.02, 5]])
    tri = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    bnd = np.array([[0, 1], [1, 2], [2, 3], [3, 0]], np.int32)
    faces = [Face(0, 0, verts_wall, tri, bnd, np.array([1.0, 0, 0]), "wall"),
             Face(1, 1, verts_tiny, tri, bnd, np.array([0.0, 0, 1]), "roof")]
    model = CityModel([Building(0, "wall", (0,)), Building(1, "tiny", (1,))], faces)
    cam = SimpleCamera(1000.0, (0.0, 0.0, 300.0), u0=64.0, v0=64.0)
    rc = ray_cast(model, cam, (128, 128))
    img = np.full((128, 128, 3), 90, np.uint8)
    tm = map_textures(img, model, cam, zbuffer=rc)
    for ft in tm.faces:
        assert ft.visible_fraction == 0 and not ft.textured
    assert tm.faces[0].pixels_per_metre == pytest.approx(0.0, abs=1e-6)
    assert tm.faces[1].pixels_per_metre == pytest.approx(1000 / 295, rel=1e-3)
    assert tm.atlases == []
    # With the area threshold off, the sub-pixel face gets a tiny texture (it owns no pixel,
    # so nothing is seen; still no crash), the degenerate projection of the wall too.
    tm0 = map_textures(img, model, cam, TextureParams(texture_min_area_px=0.0), zbuffer=rc)
    assert all(f.visible_fraction == 0 for f in tm0.faces)


def test_subpixel_face_owning_a_pixel_gets_a_one_texel_texture():
    verts = np.array([[0.0, 0, 5], [0.3, 0, 5], [0.3, 0.3, 5], [0, 0.3, 5]])
    tri = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    bnd = np.array([[0, 1], [1, 2], [2, 3], [3, 0]], np.int32)
    model = CityModel([Building(0, "t", (0,))], [Face(0, 0, verts, tri, bnd, np.array([0, 0, 1.0]))])
    cam = SimpleCamera(1000.0, (0.15, 0.15, 300.0), u0=8.0, v0=8.0)
    rc = ray_cast(model, cam, (16, 16))
    assert (rc.face_id == 0).sum() == 1
    img = np.full((16, 16, 3), 10, np.uint8)
    img[7:10, 7:10] = (200, 100, 50)  # band-limited enough for bilinear resampling
    tm = map_textures(img, model, cam, zbuffer=rc)
    ft = tm.faces[0]
    assert ft.textured and ft.size == (2, 2) and ft.visible_fraction == 1.0
    got = texture_lookup(tm, 0, np.array([[0.15, 0.15, 5.0]]))
    assert np.abs(got[0] - (200, 100, 50)).max() <= 25


def test_texel_states_match_reference():
    model, rc, img = scene(occluder=True)
    building_of = np.array([f.building for f in model.faces])
    wall = west_wall(model)
    fr = face_frame(wall)
    Hp = plane_homography(fr, CAM)
    ext = fr.hi - fr.lo
    for tw, th in ((37, 41), (13, 7)):
        ds, dt = ext[0] / tw, ext[1] / th
        T = np.array([[ds, 0, fr.lo[0] + 0.5 * ds], [0, -dt, fr.hi[1] - 0.5 * dt], [0, 0, 1]])
        warp = Hp @ T
        args = (warp, (tw, th), wall.id, building_of, rc.face_id, rc.depth, 0.3, True)
        a, b = texel_states(*args), texel_states_reference(*args)
        assert (a == b).all()
        assert (a == SEEN).any() and (a == OCCLUDED_OTHER).any()
    # Out of the tile entirely.
    cam = CAM.with_offset(5000.0, 5000.0)
    warp = plane_homography(fr, cam) @ T
    s = texel_states(warp, (13, 7), wall.id, building_of, rc.face_id, rc.depth, 0.3, True)
    assert (s == OUTSIDE).all()


def test_pack_no_overlap_bounded_and_several_atlases():
    rng = np.random.default_rng(7)
    sizes = np.column_stack([rng.integers(1, 120, 400), rng.integers(1, 90, 400)])
    sizes[:5] = [[250, 250], [256, 3], [1, 256], [256, 256], [128, 200]]
    a, xy, shapes = pack_shelves(sizes, 256)
    ra, rxy, rshapes = pack_shelves_reference(sizes, 256)
    assert (a == ra).all() and (xy == rxy).all() and shapes == rshapes
    assert len(shapes) >= 2
    total = 0
    for k in range(len(shapes)):
        w, h = shapes[k]
        assert w <= 256 and h <= 256
        occ = np.zeros((h, w), np.int32)
        for i in np.flatnonzero(a == k):
            x, y = xy[i]
            sw, sh = sizes[i]
            assert x >= 0 and y >= 0 and x + sw <= w and y + sh <= h
            occ[y:y + sh, x:x + sw] += 1
        assert occ.max() == 1  # no overlap
        total += w * h
    eff = np.prod(sizes, axis=1).sum() / total
    assert eff > 0.75, eff
    with pytest.raises(ValueError):
        pack_shelves([[300, 10]], 256)


def test_atlas_respects_max_size_in_mapping():
    model, rc, img = scene(occluder=True)
    p = TextureParams(texture_atlas_size=64, texture_max_side_px=56, texture_gutter_px=3,
                      texture_max_px_per_m=10.0, texture_oversample=2.0)
    tm = map_textures(img, model, CAM, p, zbuffer=rc)
    assert len(tm.atlases) >= 2
    assert all(a.shape[0] <= 64 and a.shape[1] <= 64 for a in tm.atlases)
    for ft in tm.faces:
        if ft.textured:
            x, y, w, h = ft.rect
            assert w <= 56 and h <= 56
            atlas = tm.atlases[ft.atlas]
            # The gutter replicates the texture's edge.
            assert (atlas[y - 3, x:x + w] == atlas[y, x:x + w]).all()
            assert (atlas[y:y + h, x + w + 2] == atlas[y:y + h, x + w - 1]).all()
            ah, aw = atlas.shape[:2]
            assert ft.uv[:, 0].min() >= (x - 1e-6) / aw and ft.uv[:, 0].max() <= (x + w + 1e-6) / aw


def test_16bit_4band_gives_expected_srgb():
    rng = np.random.default_rng(5)
    H, W = 64, 80
    img = np.zeros((H, W, 4), np.uint16)
    img[..., 0] = 60000  # NIR must not leak into the colour
    img[..., 1:] = rng.integers(1000, 4000, (H, W, 3))
    out = texture_colour(img)
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    for c in range(3):
        band = img[..., c + 1].astype(float)
        lo, hi = np.percentile(band, [0.5, 99.5], method="inverted_cdf")
        x = np.clip((band - lo) / (hi - lo), 0, 1)
        srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
        assert np.abs(out[..., c].astype(int) - np.rint(srgb * 255)).max() <= 1
    # A mid value: linear 0.5 is sRGB 188.
    lin = TextureParams(texture_srgb_transfer=False)
    ramp = np.tile(np.linspace(0, 65535, 1001).astype(np.uint16)[None, :, None], (4, 1, 3))
    assert texture_colour(ramp, params=TextureParams(texture_stretch_low_pct=0.0,
                                                     texture_stretch_high_pct=100.0))[0, 500, 0] == 188
    assert texture_colour(ramp, params=TextureParams(texture_srgb_transfer=False,
                                                     texture_stretch_low_pct=0.0,
                                                     texture_stretch_high_pct=100.0))[0, 500, 0] in (127, 128)
    assert lin.texture_srgb_transfer is False
    # 8-bit passes through; 1 band is replicated; bad band choice is a ParameterError.
    g = rng.integers(0, 255, (8, 9), dtype=np.uint8)
    assert (texture_colour(g) == g[..., None]).all()
    with pytest.raises(ParameterError):
        texture_colour(img, rgb_bands=(0, 1, 7))


def test_16bit_mapping_uses_the_srgb_colour():
    model, rc, img8 = scene(occluder=False)
    # A 16-bit 4-band version of the same scene; texture_colour() is the reference colour.
    img16 = np.zeros(img8.shape[:2] + (4,), np.uint16)
    img16[..., 1:] = img8.astype(np.uint16) * 200 + 300
    tm = map_textures(img16, model, CAM, zbuffer=rc)
    ref = texture_colour(img16)
    face = west_wall(model)
    pts = sample_face(face, 500, np.random.default_rng(2))
    ok, uv = visible_points(face, rc, pts)
    err = np.abs(texture_lookup(tm, face.id, pts[ok]) - bilinear(ref, uv[ok, 0], uv[ok, 1]))
    assert np.mean(err.max(axis=1) <= 20) >= 0.9


def test_input_errors():
    model, rc, img = scene(occluder=False)
    with pytest.raises(ModelError):
        map_textures(img, CityModel([], []), CAM, zbuffer=rc)
    with pytest.raises(CameraError):
        map_textures(img, model, SimpleCamera(1000.0, (0, 0, 10.0)), zbuffer=rc)
    with pytest.raises(ValueError):
        map_textures(img, model, CAM, zbuffer=ray_cast(model, CAM, (10, 10)))


def test_default_zbuffer_agrees_with_ray_cast():
    pytest.importorskip("pipeline.zbuffer")
    model, rc, img = scene(occluder=True)
    a = map_textures(img, model, CAM, zbuffer=rc)
    b = map_textures(img, model, CAM)  # pipeline.zbuffer.render_zbuffer
    for fa, fb in zip(a.faces, b.faces):
        assert fa.visible_fraction == pytest.approx(fb.visible_fraction, abs=0.05)
        assert fa.textured == fb.textured


def test_16bit_stretch_on_a_subsample_of_large_tiles():
    rng = np.random.default_rng(9)
    img = rng.normal(2000, 300, (1100, 1300, 3)).clip(0, 65535).astype(np.uint16)
    out = texture_colour(img, params=TextureParams(texture_srgb_transfer=False))
    for c in range(3):
        lo, hi = np.percentile(img[..., c], [0.5, 99.5], method="inverted_cdf")
        band = img[..., c].astype(float)
        want = np.rint(np.clip((band - float(lo)) / (float(hi) - float(lo)), 0, 1) * 255)
        assert np.abs(out[..., c] - want).max() <= 2  # the subsample's percentiles are close


def test_roof_with_a_courtyard_hole():
    outer = np.array([[100.0, -10, 0], [120, -10, 0], [120, 10, 0], [100, 10, 0]])
    hole = np.array([[106.0, -4, 0], [114, -4, 0], [114, 4, 0], [106, 4, 0]])
    roof = [outer + [0, 0, 30], hole + [0, 0, 30]]
    model = model_from_buildings([("court", [roof])])
    rc = ray_cast(model, CAM, SHAPE)
    img = albedo(rc.face_id, rc.xyz, np.array([[180, 90, 40]]))
    tm = map_textures(img, model, CAM, zbuffer=rc)
    ft = tm.faces[0]
    assert ft.textured and ft.visible_fraction > 0.97
    atlas = tm.atlases[ft.atlas]
    # The courtyard's middle (seen as ground) is not part of the face: fill grey, not ground.
    got = texture_lookup(tm, 0, np.array([[110.0, 0.0, 30.0]]))
    assert np.abs(got - 128).max() <= 1
    ring_pts = np.array([[103.0, 0.0, 30.0], [110.0, 7.0, 30.0]])
    uv, _ = CAM.project(ring_pts)
    want = bilinear(img, uv[:, 0], uv[:, 1])
    assert np.abs(texture_lookup(tm, 0, ring_pts) - want).max() <= 20
    assert atlas.dtype == np.uint8


def test_sloped_roofs_and_gables_match_the_image():
    from pipeline.model_build import gable_building

    model = model_from_buildings([gable_building((100.0, -10.0, 0.0), (16.0, 20.0, 12.0), 8.0,
                                                 "G", yaw_deg=20.0)])
    cam = SimpleCamera(1000.0, (0.0, -150.0, 300.0), u0=-250.0, v0=600.0)  # sees the south gable
    rc = ray_cast(model, cam, SHAPE)
    palette = np.random.default_rng(4).integers(60, 200, size=(len(model.faces), 3))
    img = albedo(rc.face_id, rc.xyz, palette)
    tm = map_textures(img, model, cam, zbuffer=rc)
    rng = np.random.default_rng(5)
    kinds = set()
    for face in model.faces:
        pts = sample_face(face, 400, rng)
        ok, uv = visible_points(face, rc, pts, cam=cam)
        if ok.sum() < 20:
            continue
        err = np.abs(texture_lookup(tm, face.id, pts[ok]) - bilinear(img, uv[ok, 0], uv[ok, 1]))
        assert np.mean(err.max(axis=1) <= 20) >= 0.95, face.kind
        kinds.add((face.kind, len(face.vertices)))
    assert ("roof", 4) in kinds and ("wall", 5) in kinds  # a roof plane and a gable end


def test_no_data_pixels_are_outside_the_tile():
    """A tile whose west part holds no data (a strip's collar): texels that project there are
    outside (as beyond the tile's border, test_outside_the_tile), get the fill, never the
    collar's colour; the rest of the face is textured as before; the z-buffer tie-breaks and
    ownership still work (the seen share is the data's)."""
    model, rc, img = scene(occluder=False)
    roof = [f for f in model.faces if f.kind == "roof"][0]
    uv, _ = CAM.project(roof.vertices)
    cut = float(uv[:, 0].min() + 0.4 * np.ptp(uv[:, 0]))  # 40 % of the roof over no data
    valid = np.ones(SHAPE, bool)
    valid[:, : int(np.floor(cut + 0.5))] = False
    collar = img.copy()
    collar[~valid] = (255, 0, 255)  # a colour no face has
    zb = ray_cast(model, CAM, SHAPE)
    ref = map_textures(img, model, CAM, zbuffer=zb)
    tm = map_textures(collar, model, CAM, zbuffer=zb, valid=valid)
    ft, f0 = tm.faces[roof.id], ref.faces[roof.id]
    assert ft.outside_fraction == pytest.approx(0.4, abs=0.03)
    assert ft.visible_fraction == pytest.approx(f0.visible_fraction - 0.4, abs=0.03)
    for a in tm.atlases:  # the collar's magenta is nowhere
        assert not ((a[..., 0] > 200) & (a[..., 1] < 60) & (a[..., 2] > 200)).any()
    # points of the roof over data keep the image's colour
    rng = np.random.default_rng(5)
    pts = sample_face(roof, 400, rng)
    ok, puv = visible_points(roof, rc, pts)
    ok &= puv[:, 0] > cut + 3
    got = texture_lookup(tm, roof.id, pts[ok])
    want = bilinear(img.astype(float), puv[ok, 0], puv[ok, 1])
    assert np.abs(got - want).mean() < 3.0
    # every face over no data only is not seen at all
    gone = map_textures(collar, model, CAM, zbuffer=zb, valid=np.zeros(SHAPE, bool))
    assert all(f.visible_fraction == 0 for f in gone.faces)


def test_16bit_stretch_of_the_data_only():
    from pipeline.texture import band_lut_u16

    rng = np.random.default_rng(2)
    band = rng.integers(2000, 3000, size=(64, 64)).astype(np.uint16)
    valid = np.ones(band.shape, bool)
    valid[:, :16] = False
    collared = band.copy()
    collared[~valid] = 0
    np.testing.assert_array_equal(band_lut_u16(collared, valid=valid),
                                  band_lut_u16(band[:, 16:]))
    # with the collar's zeros as its low percentile the data would come out brighter
    assert band_lut_u16(collared)[2000] > band_lut_u16(collared, valid=valid)[2000]


def test_valid_mask_of_another_shape_is_refused():
    from pipeline.errors import InputError

    model, rc, img = scene(occluder=False)
    with pytest.raises(InputError, match="shape"):
        map_textures(img, model, CAM, valid=np.ones((3, 3), bool))
