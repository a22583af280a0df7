"""DXF reading (untrusted input) and writing, and the geometry builders of model_build."""
from __future__ import annotations

import math
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pipeline.dxf import EXPORT_STYLES, DxfLoadParams, _quads_to_tris, export_dxf, load_dxf
from pipeline.errors import LimitExceededError, ModelError
from pipeline.model_build import (
    box_building,
    gable_building,
    model_from_buildings,
    model_from_triangles,
    prism_building,
    triangulate_polygon,
)

from . import dxf_fixtures as fx

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "models"


def shared(name: str) -> bytes:
    path = MODELS / name
    if not path.exists():
        pytest.skip(f"shared data {name} not present")
    return path.read_bytes()


def kind_areas(model) -> dict[str, float]:
    out: Counter = Counter()
    for f in model.faces:
        out[f.kind] += f.area
    return dict(out)


def total_area(model) -> float:
    return sum(f.area for f in model.faces)


def check_model_invariants(model):
    """Structural invariants every loaded model must satisfy."""
    for i, f in enumerate(model.faces):
        assert f.id == i
        assert f.triangles.dtype == np.int32 and f.boundary.dtype == np.int32
        assert f.triangles.max() < len(f.vertices) and f.boundary.max() < len(f.vertices)
        assert abs(np.linalg.norm(f.normal) - 1) < 1e-9
        assert f.kind in ("roof", "wall", "ground")
        # planar: every vertex on the face's plane
        d = (f.vertices - f.vertices.mean(axis=0)) @ f.normal
        assert np.abs(d).max() < 0.05
        # triangles wind like the normal
        tv = f.vertices[f.triangles]
        n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
        assert (n @ f.normal > 0).all()
    ids = sorted(i for b in model.buildings for i in b.face_ids)
    assert ids == list(range(len(model.faces)))


# ---------------------------------------------------------------------------------------------
# model_build
# ---------------------------------------------------------------------------------------------


def test_box_building_faces_areas_normals():
    m = model_from_buildings([box_building((1, 2, 3), (10, 20, 30), "A")])
    check_model_invariants(m)
    assert len(m.faces) == 6 and m.triangle_count == 12
    kinds = Counter(f.kind for f in m.faces)
    assert kinds == {"wall": 4, "roof": 1, "ground": 1}
    roof = next(f for f in m.faces if f.kind == "roof")
    ground = next(f for f in m.faces if f.kind == "ground")
    np.testing.assert_allclose(roof.normal, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(ground.normal, [0, 0, -1], atol=1e-12)
    assert roof.area == pytest.approx(200) and ground.area == pytest.approx(200)
    walls = sorted(f.area for f in m.faces if f.kind == "wall")
    np.testing.assert_allclose(walls, [300, 300, 600, 600])
    c = np.array([6, 12, 18.0])
    for f in m.faces:  # every normal points away from the box centre
        assert (f.vertices.mean(axis=0) - c) @ f.normal > 0
    np.testing.assert_allclose(m.bounds(), [[1, 2, 3], [11, 22, 33]])


def test_builders_orient_outward_whatever_the_input_winding():
    rng = np.random.default_rng(1)
    name, polys = gable_building((0, 0, 0), (10, 20, 6), 4, "G", yaw_deg=25)
    flipped = [p[::-1] if rng.random() < 0.5 else p for p in polys]
    m = model_from_buildings([(name, flipped)])
    check_model_invariants(m)
    assert Counter(f.kind for f in m.faces) == {"wall": 4, "roof": 2, "ground": 1}
    c = np.concatenate([f.vertices for f in m.faces]).mean(axis=0)
    for f in m.faces:
        assert (f.vertices.mean(axis=0) - c) @ f.normal > 0
    # the roof planes: rise 4 over a half width of 5
    roofs = [f for f in m.faces if f.kind == "roof"]
    for r in roofs:
        assert r.normal[2] == pytest.approx(5 / math.hypot(4, 5))
        assert r.area == pytest.approx(20 * math.hypot(4, 5))


def test_open_u_shaped_building_walls_face_out():
    """No ground polygon (an open shell) and random windings: the courtyard walls of a U face
    its centroid, so per-face heuristics would turn them inward; the shell vote does not."""
    u = [(0, 0), (10, 0), (10, 10), (7, 10), (7, 3), (3, 3), (3, 10), (0, 10)]  # CCW
    name, polys = prism_building(u, 0.0, 6.0, "U")
    polys = [polys[0]] + polys[2:]  # drop the ground
    rng = np.random.default_rng(4)
    polys = [q[::-1] if rng.random() < 0.5 else q for q in polys]
    m = model_from_buildings([(name, polys)])
    check_model_invariants(m)
    walls = [f for f in m.faces if f.kind == "wall"]
    assert len(walls) == 8
    fp = np.array(u, float)
    for f in walls:
        c = f.vertices.mean(axis=0)[:2]
        # the footprint edge this wall stands on, and its outward normal (CCW: (dy, -dx))
        i = int(np.argmin([np.linalg.norm((fp[k] + fp[(k + 1) % 8]) / 2 - c) for k in range(8)]))
        d = fp[(i + 1) % 8] - fp[i]
        out = np.array([d[1], -d[0]]) / np.linalg.norm(d)
        assert f.normal[:2] @ out > 0.99
    assert next(f for f in m.faces if f.kind == "roof").normal[2] > 0.99


def test_prism_concave_footprint_and_polygon_with_hole():
    m = model_from_buildings([prism_building(fx.L_FOOT, 2.0, 7.0, "L")])
    check_model_invariants(m)
    roof = next(f for f in m.faces if f.kind == "roof")
    assert roof.area == pytest.approx(64)
    assert len(roof.boundary) == 6
    # a square with a square hole: area 100 - 16, boundary 8 edges
    outer = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    hole = np.array([[3, 3, 0], [3, 7, 0], [7, 7, 0], [7, 3, 0]], float)
    v, t, e, n = triangulate_polygon([outer, hole])
    tv = v[t]
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum()
    assert area == pytest.approx(84) and len(e) == 8
    np.testing.assert_allclose(n, [0, 0, 1])


def test_builders_reject_bad_input():
    with pytest.raises(ModelError):
        model_from_buildings([("x", [np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], float)])])
    with pytest.raises(ModelError):
        prism_building([[0, 0], [1, 0]], 0, 1)
    with pytest.raises(ModelError):
        prism_building([[0, 0], [1, 0], [0, 1]], 0, -1)


def test_quads_to_tris_handles_concave_and_triangle_quads():
    # concave "dart" quad: b is the reflex vertex; splitting along a-c would leave the quad
    a, b, c, d = [0, 0, 0], [2, 1, 0], [4, 0, 0], [2, 4, 0]
    tris = _quads_to_tris(np.array([[a, b, c, d]], float))
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert len(tris) == 2 and (n[:, 2] > 0).all()
    assert 0.5 * np.linalg.norm(n, axis=1).sum() == pytest.approx(6.0)  # 8 - 2
    # repeated 4th vertex (3DFACE triangle) -> one triangle
    tris = _quads_to_tris(np.array([[a, c, d, d]], float))
    assert len(tris) == 1


def test_sliver_bridges_a_roof_but_not_the_crease_to_the_wall():
    # a V-shaped flat roof whose two halves meet only through a sliver along the front edge
    # (as an ear-cutter leaves for nearly collinear ring vertices), above a front wall
    z = 3.0
    a, c, y, x = (0, 0, z), (10, 0, z), (10, 5, z), (0, 5, z)
    b = (5, 1e-6, z)  # 1 micron inside the front edge a-c
    roof = [(c, y, b), (b, x, a), (a, c, b)]  # the last one is the sliver
    wall = [((0, 0, 0), (10, 0, 0), c), ((0, 0, 0), c, a)]
    tris = np.array(roof + wall, float)
    m = model_from_triangles(tris, np.zeros(len(tris), int), ["v"])
    assert m.stats["dropped_degenerate"] == 0
    assert sorted(len(f.triangles) for f in m.faces) == [2, 3]
    roof_face = next(f for f in m.faces if len(f.triangles) == 3)
    assert roof_face.kind == "roof" and np.allclose(roof_face.vertices[:, 2], z)
    # without a wall, a sliver with no face to join is dropped
    lone = model_from_triangles(np.array([(a, c, b)], float), np.zeros(1, int), ["s"])
    assert lone.stats["dropped_degenerate"] == 1 and len(lone.faces) == 0


def test_group_reductions_match_ufunc_at():
    from pipeline.model_build import _gext, _gsum

    rng = np.random.default_rng(2)
    idx = rng.integers(0, 50, 1000)
    idx[idx == 7] = 8  # group 7 stays empty
    v = rng.normal(size=(1000, 3))
    ref = np.zeros((60, 3))
    np.add.at(ref, idx, v)
    np.testing.assert_allclose(_gsum(idx, v, 60), ref)
    np.testing.assert_allclose(_gsum(idx, v[:, 0], 60), ref[:, 0])
    for uf, fill in ((np.minimum, np.inf), (np.maximum, -np.inf)):
        r = np.full((60, 3), fill)
        uf.at(r, idx, v)
        np.testing.assert_array_equal(_gext(idx, v, 60, uf), r)


def test_bfs_parity_kernel_matches_python_reference():
    from pipeline.model_build import _bfs_parity, _bfs_parity_py, _face_graph

    rng = np.random.default_rng(5)
    F = 300
    f1 = rng.integers(0, F, 400)
    f2 = rng.integers(0, F, 400)
    keep = f1 != f2
    f1, f2 = f1[keep], f2[keep]
    same = rng.random(len(f1)) < 0.5
    g = _face_graph(F, f1, f2, same)
    s1, p1 = _bfs_parity(*g)
    s2, p2 = _bfs_parity_py(*g)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(p1, p2)
    # a consistent relation: every tree edge agrees with the parities found
    for a, b, s in zip(f1, f2, same):
        assert s1[a] == s1[b]


def test_merging_matches_union_find_reference():
    """The vectorised merge equals a plain per-triangle reference (union-find over shared edges
    between coplanar triangles) on a random set of boxes."""
    rng = np.random.default_rng(7)
    tris, bld = [], []
    for b in range(6):
        o = rng.uniform(0, 100, 3)
        s = rng.uniform(2, 20, 3)
        t = fx.box_triangles(s, o)
        flip = rng.random(len(t)) < 0.5
        t[flip] = t[flip][:, ::-1]
        tris.append(t)
        bld.append(np.full(len(t), b))
    tris, bld = np.concatenate(tris), np.concatenate(bld)
    m = model_from_triangles(tris, bld, [f"b{i}" for i in range(6)])
    assert len(m.faces) == 36 and m.triangle_count == 72
    # reference: plain union-find
    parent = list(range(len(tris)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def unit(t):
        n = np.cross(t[1] - t[0], t[2] - t[0])
        return n / np.linalg.norm(n)

    for i in range(len(tris)):
        for j in range(i + 1, len(tris)):
            if bld[i] != bld[j]:
                continue
            shared = sum(any(np.allclose(p, q) for q in tris[j]) for p in tris[i])
            if shared == 2 and abs(unit(tris[i]) @ unit(tris[j])) > 0.9998:
                parent[find(i)] = find(j)
    assert len({find(i) for i in range(len(tris))}) == len(m.faces)


# ---------------------------------------------------------------------------------------------
# crafted DXFs, one per entity type
# ---------------------------------------------------------------------------------------------


def test_box_of_3dfaces_merges_to_six_faces():
    m = load_dxf(fx.box_3dfaces())
    check_model_invariants(m)
    assert len(m.buildings) == 1 and m.buildings[0].name == "BOX"
    assert m.stats["triangles_in"] == 12 and m.stats["faces"] == 6
    assert len(m.faces) == 6
    assert Counter(f.kind for f in m.faces) == {"wall": 4, "roof": 1, "ground": 1}
    np.testing.assert_allclose(sorted(f.area for f in m.faces), [200, 200, 300, 300, 600, 600])
    for f in m.faces:
        assert len(f.boundary) == 4  # the diagonal is not a boundary edge
        assert (f.vertices.mean(axis=0) - [5, 10, 15]) @ f.normal > 0
    assert m.stats["entities"] == {"3DFACE": 12}


def test_quad_3dfaces_and_binary_and_r12():
    for data in (fx.box_quads(), fx.box_3dfaces(binary=True), fx.box_3dfaces(version="R12")):
        m = load_dxf(data)
        check_model_invariants(m)
        assert len(m.faces) == 6
        assert total_area(m) == pytest.approx(2 * (200 + 300 + 600))


def test_insunits_mm_scales_to_metres():
    m = load_dxf(fx.box_3dfaces((10_000, 20_000, 30_000), insunits=4))
    assert m.stats["insunits"] == 4 and m.stats["scale_to_m"] == 0.001
    np.testing.assert_allclose(m.bounds(), [[0, 0, 0], [10, 20, 30]])
    m = load_dxf(fx.box_3dfaces((10, 20, 30), insunits=2))  # feet
    np.testing.assert_allclose(m.bounds()[1], np.array([10, 20, 30]) * 0.3048)
    m = load_dxf(fx.box_3dfaces((10, 20, 30), insunits=None))  # no units: metres
    np.testing.assert_allclose(m.bounds()[1], [10, 20, 30])


def test_extruded_lwpolyline_concave_footprint():
    m = load_dxf(fx.lwpolyline_extruded(fx.L_FOOT, elevation=2.0, thickness=7.0))
    check_model_invariants(m)
    np.testing.assert_allclose(m.bounds(), [[0, 0, 2], [10, 10, 9]])
    k = Counter(f.kind for f in m.faces)
    assert k == {"wall": 6, "roof": 1, "ground": 1}
    areas = kind_areas(m)
    assert areas["roof"] == pytest.approx(64) and areas["ground"] == pytest.approx(64)
    assert areas["wall"] == pytest.approx(40 * 7)  # perimeter 40
    roof = next(f for f in m.faces if f.kind == "roof")
    assert roof.vertices[:, 2] == pytest.approx(9.0)


def test_extruded_lwpolyline_negative_thickness_and_ocs():
    # negative thickness extrudes down; extrusion (0, 0, -1) mirrors x and flips the direction
    m = load_dxf(fx.lwpolyline_extruded([(0, 0), (4, 0), (4, 3), (0, 3)], 5.0, -2.0))
    np.testing.assert_allclose(m.bounds(), [[0, 0, 3], [4, 3, 5]])
    m = load_dxf(fx.lwpolyline_extruded([(0, 0), (4, 0), (4, 3), (0, 3)], 5.0, 2.0,
                                        extrusion=(0, 0, -1)))
    # OCS x -> -X, elevation 5 -> Z = -5, thickness along -Z
    np.testing.assert_allclose(m.bounds(), [[-4, 0, -7], [0, 3, -5]])
    assert kind_areas(m)["roof"] == pytest.approx(12)


def test_lwpolyline_bulge_is_flattened():
    # a 4 x 2 stadium: two straight sides and two semicircles of radius 1 (bulge 1)
    pts = [(0, 0), (4, 0), (4, 2), (0, 2)]
    m = load_dxf(fx.lwpolyline_extruded(pts, 0.0, 1.0, bulges=[0, 1, 0, 1]))
    roof = kind_areas(m)["roof"]
    assert roof == pytest.approx(8 + math.pi, rel=0.01)


def test_polyline2d_r12_with_thickness():
    m = load_dxf(fx.polyline2d_extruded([(0, 0), (6, 0), (6, 6), (0, 6)], 1.0, 3.0))
    np.testing.assert_allclose(m.bounds(), [[0, 0, 1], [6, 6, 4]])
    assert kind_areas(m)["wall"] == pytest.approx(24 * 3)


def test_circle_with_thickness():
    m = load_dxf(fx.circle_extruded((5, 5, 2), 3.0, 4.0))
    check_model_invariants(m)
    n = DxfLoadParams().circle_segments
    k = Counter(f.kind for f in m.faces)
    assert k == {"wall": n, "roof": 1, "ground": 1}
    poly_area = 0.5 * n * 9 * math.sin(2 * math.pi / n)
    assert kind_areas(m)["roof"] == pytest.approx(poly_area)
    np.testing.assert_allclose(m.bounds()[:, 2], [2, 6])
    np.testing.assert_allclose(m.bounds()[1, :2], [8, 5 + 3 * math.sin(2 * math.pi * 8 / n)],
                               atol=1e-9)


@pytest.mark.parametrize("kind", ["SOLID", "TRACE"])
def test_solid_and_trace_with_thickness(kind):
    m = load_dxf(fx.solid_extruded(5.0, kind=kind))
    check_model_invariants(m)
    np.testing.assert_allclose(m.bounds(), [[0, 0, 1], [4, 3, 6]])
    areas = kind_areas(m)
    assert areas["roof"] == pytest.approx(12)  # a rectangle, not a bow tie (vertex order 0,1,3,2)
    assert areas["wall"] == pytest.approx(14 * 5)


def test_polyface_mesh():
    for version in ("R2010", "R12"):
        m = load_dxf(fx.polyface_box(version=version))
        check_model_invariants(m)
        assert len(m.faces) == 6
        np.testing.assert_allclose(sorted(f.area for f in m.faces), [200, 200, 300, 300, 600, 600])


def test_polygon_mesh_plane_and_closed_cylinder():
    m = load_dxf(fx.polygon_mesh(4, 5))
    assert len(m.faces) == 1 and m.faces[0].area == pytest.approx(48)
    assert m.stats["triangles_in"] == 2 * 3 * 4
    m = load_dxf(fx.polygon_mesh(3, 8, closed_n=True, radius=5.0, height=12.0))
    assert len(m.faces) == 8 and all(f.kind == "wall" for f in m.faces)
    side = 2 * 5.0 * math.sin(math.pi / 8)
    assert total_area(m) == pytest.approx(8 * side * 12)


def test_fine_curved_surface_is_not_merged_into_one_face():
    # a 720-sided cylinder: neighbours differ by 0.5 deg (< the 1 deg tolerance), so pairwise
    # merging alone would chain the whole wall into one "planar" face; the drift guard re-splits
    m = load_dxf(fx.polygon_mesh(2, 720, closed_n=True, radius=50.0, height=10.0))
    check_model_invariants(m)  # includes: every face planar within 5 cm
    assert 180 <= len(m.faces) <= 720
    assert total_area(m) == pytest.approx(720 * 2 * 50 * math.sin(math.pi / 720) * 10)


def test_mesh_entity_with_concave_ngons():
    m = load_dxf(fx.mesh_l_prism(7.0))
    check_model_invariants(m)
    areas = kind_areas(m)
    assert areas["roof"] == pytest.approx(64) and areas["ground"] == pytest.approx(64)
    assert areas["wall"] == pytest.approx(40 * 7)
    assert len(m.faces) == 8


@pytest.mark.parametrize("ocs", [False, True])
def test_nested_inserts_scale_rotation_ocs(ocs):
    data, expect = fx.nested_inserts(ocs=ocs)
    m = load_dxf(data)
    check_model_invariants(m)
    assert [b.name for b in m.buildings] == ["OUTER", "OUTER#2"]
    for b, e in zip(m.buildings, expect):
        v = np.concatenate([m.faces[i].vertices for i in b.face_ids])
        np.testing.assert_allclose([v.min(axis=0), v.max(axis=0)], e, atol=1e-9)
        faces = [m.faces[i] for i in b.face_ids]
        assert len(faces) == 6
        assert sum(f.area for f in faces) == pytest.approx(2 * (8 + 8 + 4))
        # mirrored by the OCS or not, normals still point out of the box
        c = v.mean(axis=0)
        for f in faces:
            assert (f.vertices.mean(axis=0) - c) @ f.normal > 0


def test_nested_inserts_match_ezdxf_explode():
    """Independent check of the transform chain: ezdxf's own virtual_entities() explosion."""
    import io

    import ezdxf

    data, _ = fx.nested_inserts(ocs=True)
    doc = ezdxf.read(io.StringIO(data.decode()))
    pts = []

    def explode(entity):
        for e in entity.virtual_entities():
            if e.dxftype() == "INSERT":
                explode(e)
            else:
                pts.extend(e.wcs_vertices())

    for ins in doc.modelspace().query("INSERT"):
        explode(ins)
    pts = np.array(pts)
    m = load_dxf(data)
    np.testing.assert_allclose(m.bounds(), [pts.min(axis=0), pts.max(axis=0)], atol=1e-9)


@pytest.mark.parametrize("scale, rotation", [((-1.0, 2.0, 0.5), 0.0), ((2.0, -1.0, -1.0), 30.0)])
def test_insert_non_uniform_and_negative_scale(scale, rotation):
    m = load_dxf(fx.scaled_insert(*scale, rotation=rotation))
    check_model_invariants(m)
    # expected corners: the 8 box corners through scale, rotation about Z, translation
    c = np.array([[x, y, z] for x in (0, 10) for y in (0, 20) for z in (0, 30)], float)
    c = c * np.array(scale)
    t = math.radians(rotation)
    R = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    c = c @ R.T + [100, 200, 10]
    np.testing.assert_allclose(m.bounds(), [c.min(axis=0), c.max(axis=0)], atol=1e-9)
    sx, sy, sz = np.abs(scale)
    assert total_area(m) == pytest.approx(2 * (10 * 20 * sx * sy + 10 * 30 * sx * sz
                                               + 20 * 30 * sy * sz))
    centre = c.mean(axis=0)
    for f in m.faces:  # a mirroring transform reverses windings; normals still point out
        assert (f.vertices.mean(axis=0) - centre) @ f.normal > 0


def test_degenerate_and_duplicate_triangles_are_dropped_and_counted():
    m = load_dxf(fx.degenerate_and_duplicate_faces())
    assert m.stats["dropped_degenerate"] == 2
    assert m.stats["dropped_duplicate"] == 2
    assert len(m.faces) == 6 and m.triangle_count == 12
    assert all(len(f.boundary) == 4 for f in m.faces)


def test_mesh_faces_with_bad_indices_are_skipped():
    m = load_dxf(fx.mesh_with_bad_indices())
    assert m.stats["bad_index_faces"] == 2
    assert len(m.faces) == 1 and m.faces[0].area == pytest.approx(1.0)


def test_building_naming_layers_and_repeated_blocks():
    m = load_dxf(fx.two_layers_and_repeated_block())
    assert [b.name for b in m.buildings] == ["B12", "B12#2", "B12#3", "HOUSE_1", "HOUSE_2"]
    assert all(len(b.face_ids) == 6 for b in m.buildings)


def test_generic_layer_split_into_connected_buildings():
    # two separate boxes on layer "0" -> two buildings "0#1", "0#2"; unsplit -> one
    doc = fx.new_doc()
    for o in ((0, 0, 0), (50, 0, 0)):
        for t in fx.box_triangles((5, 5, 5), o):
            doc.modelspace().add_3dface(t.tolist())
    data = fx.to_bytes(doc)
    assert [b.name for b in load_dxf(data).buildings] == ["0#1", "0#2"]
    one = load_dxf(data, params=DxfLoadParams(split_generic_layers=False))
    assert [b.name for b in one.buildings] == ["0"]


def test_limits_are_validated():
    from pipeline.errors import ParameterError

    with pytest.raises(ParameterError):
        load_dxf(fx.box_3dfaces(), max_faces=0)
    with pytest.raises(ParameterError):
        load_dxf(fx.box_3dfaces(), max_insert_depth=10_000)


def test_minsert_grid():
    m = load_dxf(fx.minsert_grid(2, 3, (30.0, 20.0)))
    assert len(m.buildings) == 1
    assert len(m.faces) == 6 * 6
    np.testing.assert_allclose(m.bounds(), [[0, 0, 0], [45, 35, 5]])


# ---------------------------------------------------------------------------------------------
# untrusted input
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("self_insert", [False, True])
def test_recursive_blocks_fail_fast(self_insert):
    t = time.perf_counter()
    with pytest.raises(ModelError, match="inserts itself"):
        load_dxf(fx.recursive_blocks(self_insert))
    assert time.perf_counter() - t < 2.0


def test_insert_depth_and_fanout_guards():
    assert len(load_dxf(fx.deep_blocks(5)).faces) == 6
    with pytest.raises(ModelError, match="max_insert_depth"):
        load_dxf(fx.deep_blocks(5), max_insert_depth=3)
    # 2^14 copies of a 12-triangle box = 196,608 triangles: refused by the budget before building
    t = time.perf_counter()
    with pytest.raises(LimitExceededError):
        load_dxf(fx.deep_blocks(14, fanout=2), max_faces=100_000)
    assert time.perf_counter() - t < 5.0


def test_max_faces():
    with pytest.raises(LimitExceededError, match="max_faces"):
        load_dxf(fx.box_3dfaces(), max_faces=11)
    assert len(load_dxf(fx.box_3dfaces(), max_faces=12).faces) == 6
    t = time.perf_counter()
    with pytest.raises(LimitExceededError):
        load_dxf(fx.minsert_grid(100_000, 100_000, (10.0, 10.0)))
    assert time.perf_counter() - t < 2.0


def test_nan_inf_absurd_coordinates_are_dropped_and_counted():
    m = load_dxf(fx.bad_coordinates())
    assert m.stats["dropped_bad_coords"] == 3
    assert len(m.faces) == 6
    np.testing.assert_allclose(m.bounds(), [[0, 0, 0], [10, 20, 30]])
    with pytest.raises(ModelError, match="NaN"):
        load_dxf(fx.only_bad_coordinates())


@pytest.mark.parametrize(
    "data",
    [b"", b"   \n", b"hello world", bytes(range(256)) * 40,
     np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes(),
     b"AutoCAD Binary DXF\r\n\x1a\x00" + b"\x00\x01garbage" * 50,
     b"0\nSECTION\n2\nENTITIES\n0\n3DFACE\n8\n0\n10\nabc\n"],
)
def test_garbage_is_a_model_error(data):
    with pytest.raises(ModelError):
        load_dxf(data)


@pytest.mark.parametrize("cut", [0.1, 0.5, 0.9])
def test_truncated_is_model_error_or_partial(cut):
    data = fx.box_3dfaces()
    part = data[: int(len(data) * cut)]
    try:
        m = load_dxf(part)
    except ModelError:
        return
    # recover mode may salvage the entities before the cut; then they must be sane
    check_model_invariants(m)
    assert len(m.faces) <= 6


def test_truncated_binary_is_model_error():
    data = fx.box_3dfaces(binary=True)
    with pytest.raises(ModelError):
        load_dxf(data[: len(data) // 2])


def test_mutated_files_never_crash_or_hang():
    """Seeded mutations of valid files (values, deleted / duplicated / swapped lines, byte flips,
    binary corruption): each loads or raises ModelError / LimitExceededError, quickly."""
    rng = np.random.default_rng(11)
    bases = [fx.box_3dfaces(), fx.polyface_box(), fx.mesh_l_prism(),
             fx.nested_inserts(ocs=True)[0], fx.lwpolyline_extruded(fx.L_FOOT, 1, 2),
             fx.minsert_grid(), fx.box_3dfaces(binary=True)]
    values = [b"nan", b"1e308", b"-1", b"99999999", b"abc", b""]
    worst = 0.0
    for it in range(70):
        b = bases[it % len(bases)]
        op = int(rng.integers(0, 4))
        if b.startswith(b"AutoCAD Binary") or op == 3:
            arr = bytearray(b)
            for _ in range(int(rng.integers(1, 20))):
                arr[int(rng.integers(0, len(arr)))] = int(rng.integers(0, 256))
            data = bytes(arr)
        else:
            lines = b.split(b"\n")
            for _ in range(int(rng.integers(1, 10))):
                i = int(rng.integers(0, len(lines)))
                if op == 0:
                    lines[i] = values[int(rng.integers(0, len(values)))]
                elif op == 1:
                    del lines[i]
                else:
                    j = int(rng.integers(0, len(lines)))
                    lines[i], lines[j] = lines[j], lines[i]
            data = b"\n".join(lines)
        t = time.perf_counter()
        try:
            load_dxf(data)
        except (ModelError, LimitExceededError):
            pass
        worst = max(worst, time.perf_counter() - t)
    assert worst < 3.0


def test_only_2d_geometry_is_a_model_error_listing_what_was_found():
    with pytest.raises(ModelError, match="LINE x2") as exc:
        load_dxf(fx.lines_and_text())
    assert "Supported" in str(exc.value) and "TEXT" in str(exc.value)


def test_block_of_acis_only_is_a_model_error():
    with pytest.raises(ModelError, match="3DSOLID"):
        load_dxf(fx.only_3dsolid_block())


# ---------------------------------------------------------------------------------------------
# writing and round trips
# ---------------------------------------------------------------------------------------------


def _scene(prismatic_only=False):
    blds = [
        box_building((0, 0, 0), (10, 20, 30), "A"),
        box_building((40, 5, 2), (8, 6, 12), "B/yaw", yaw_deg=30),
        prism_building(fx.L_FOOT, 1.0, 5.0, "L"),
    ]
    if not prismatic_only:
        blds.append(gable_building((60, 0, 0), (10, 20, 6), 4, "G", yaw_deg=-20))
    return model_from_buildings(blds)


def _signature(model):
    """Per building (in order): bounds, sorted (kind, area) of faces."""
    out = []
    for b in model.buildings:
        fs = [model.faces[i] for i in b.face_ids]
        v = np.concatenate([f.vertices for f in fs])
        out.append((v.min(axis=0), v.max(axis=0),
                    sorted((f.kind, round(f.area, 6)) for f in fs)))
    return out


@pytest.mark.parametrize("style", EXPORT_STYLES)
@pytest.mark.parametrize("binary", [False, True])
def test_round_trip_every_style(style, binary):
    src = _scene(prismatic_only=(style == "extrusion"))
    kw = {"block_rotation_deg": 37.0, "block_scale": 2.0} if style == "blocks" else {}
    data = export_dxf(src, style, binary=binary, **kw)
    back = load_dxf(data)
    check_model_invariants(back)
    assert back.stats["insunits"] == 6
    assert len(back.buildings) == len(src.buildings)
    assert [b.name for b in back.buildings] == ["A", "B_yaw", "L", "G"][: len(src.buildings)]
    for (amin, amax, af), (bmin, bmax, bf) in zip(_signature(src), _signature(back)):
        np.testing.assert_allclose(amin, bmin, atol=1e-6)
        np.testing.assert_allclose(amax, bmax, atol=1e-6)
        assert [k for k, _ in af] == [k for k, _ in bf]
        np.testing.assert_allclose([a for _, a in af], [a for _, a in bf], rtol=1e-6)


def test_round_trip_r12():
    src = _scene()
    for style in ("3dface", "polyface", "blocks"):
        back = load_dxf(export_dxf(src, style, version="R12"))
        assert len(back.faces) == len(src.faces)
        assert total_area(back) == pytest.approx(total_area(src))
    back = load_dxf(export_dxf(_scene(True), "extrusion", version="R12"))
    assert total_area(back) == pytest.approx(total_area(_scene(True)))
    with pytest.raises(ValueError, match="R2000"):
        export_dxf(src, "mesh", version="R12")


def test_export_rejects_bad_styles_and_non_prismatic():
    src = _scene()
    with pytest.raises(ValueError, match="unknown DXF style"):
        export_dxf(src, "stl")
    with pytest.raises(ValueError, match="not prismatic"):
        export_dxf(src, "extrusion")  # the gable building
    courtyard = model_from_buildings([("C", [
        [np.array([[0, 0, 5], [10, 0, 5], [10, 10, 5], [0, 10, 5]], float),
         np.array([[3, 3, 5], [3, 7, 5], [7, 7, 5], [7, 3, 5]], float)],
    ])])
    with pytest.raises(ValueError):
        export_dxf(courtyard, "extrusion")


def test_export_uses_invisible_edges_for_diagonals():
    import io

    import ezdxf

    src = model_from_buildings([prism_building(fx.L_FOOT, 0.0, 3.0, "L")])
    doc = ezdxf.read(io.StringIO(export_dxf(src, "3dface").decode()))
    faces = list(doc.modelspace().query("3DFACE"))
    # 6 wall quads written whole; the two hexagons as 4 triangles each with invisible diagonals
    assert len(faces) == 6 + 8
    assert sum(f.dxf.invisible_edges != 0 for f in faces) == 8
    assert doc.header["$INSUNITS"] == 6


# ---------------------------------------------------------------------------------------------
# the shared real models
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, buildings",
    [("rotterdam_subset_lod2.dxf", 16), ("3dbag_multi_lod22.dxf", 10),
     ("3dbag_multi_lod22_polyface.dxf", 10), ("3dbag_footprints_lwpoly_thickness.dxf", 10),
     ("denhaag_lod2_mesh.dxf", 4)],
)
def test_real_models_building_counts(name, buildings):
    m = load_dxf(shared(name))
    check_model_invariants(m)
    assert len(m.buildings) == buildings
    assert m.stats["insunits"] == 6 and m.stats["dropped_degenerate"] == 0
    assert m.stats["faces"] < m.stats["triangles_in"]  # coplanar triangles were merged
    k = Counter(f.kind for f in m.faces)
    assert k["wall"] > 0 and k["roof"] > 0 and k["ground"] > 0


def test_real_models_kinds_agree_with_source_layers():
    """Geometry decides the kind; on the shared models it agrees with their WALL/ROOF/GROUND
    layers (areas per layer computed independently from the raw entities)."""
    import ezdxf

    for name in ("rotterdam_subset_lod2.dxf", "3dbag_multi_lod22.dxf"):
        data = shared(name)
        doc = ezdxf.read(__import__("io").StringIO(data.decode("utf-8", "replace")))
        layer_area: Counter = Counter()
        for blk in doc.blocks:
            for e in blk:
                if e.dxftype() == "3DFACE":
                    v = np.array(e.wcs_vertices())
                    for i in range(1, len(v) - 1):
                        layer_area[e.dxf.layer.lower()] += 0.5 * np.linalg.norm(
                            np.cross(v[i] - v[0], v[i + 1] - v[0]))
        got = kind_areas(load_dxf(data))
        for kind in ("wall", "roof", "ground"):
            assert got[kind] == pytest.approx(layer_area[kind], rel=1e-3), (name, kind)


def test_3dbag_three_styles_agree():
    a = load_dxf(shared("3dbag_multi_lod22.dxf"))
    b = load_dxf(shared("3dbag_multi_lod22_polyface.dxf"))
    c = load_dxf(shared("3dbag_footprints_lwpoly_thickness.dxf"))
    np.testing.assert_allclose(a.bounds(), b.bounds(), atol=0.01)
    np.testing.assert_allclose(a.bounds(), c.bounds(), atol=0.01)
    ka, kb, kc = kind_areas(a), kind_areas(b), kind_areas(c)
    for k in ("wall", "roof", "ground"):
        assert kb[k] == pytest.approx(ka[k], rel=0.01)
    # the footprint style is a 2.5D approximation (thickness = height to the highest point):
    # same footprint, flat roofs, taller walls; so only the ground and the roof's projection agree
    assert kc["ground"] == pytest.approx(ka["ground"], rel=0.01)
    assert kc["roof"] == pytest.approx(ka["ground"], rel=0.01)
    assert kc["wall"] > ka["wall"]
    # per building, the footprints' bounds match the LoD2.2 buildings' bounds
    bounds = lambda m: sorted(  # noqa: E731
        tuple(np.round(np.concatenate([m.faces[i].vertices for i in bb.face_ids]).min(0), 2))
        for bb in m.buildings)
    assert bounds(a) == bounds(c)


def test_3dsolids_is_a_model_error_mentioning_3dsolid():
    with pytest.raises(ModelError, match="3DSOLID"):
        load_dxf(shared("3dsolids.dxf"))


@pytest.mark.parametrize("name", ["3dface.dxf", "POLI-ALL210_12.DXF"])
def test_ezdxf_fixtures_load(name):
    m = load_dxf(shared(name))
    check_model_invariants(m)
    assert len(m.faces) > 0


def test_real_models_round_trip_through_every_style():
    src = load_dxf(shared("rotterdam_subset_lod2.dxf"))
    for style in ("3dface", "polyface", "mesh", "blocks"):
        back = load_dxf(export_dxf(src, style))
        assert len(back.buildings) == len(src.buildings)
        assert len(back.faces) == len(src.faces)
        np.testing.assert_allclose(back.bounds(), src.bounds(), atol=1e-6)
        for k, v in kind_areas(src).items():
            assert kind_areas(back)[k] == pytest.approx(v, rel=1e-6)


def test_real_footprints_round_trip_through_extrusion():
    src = load_dxf(shared("3dbag_footprints_lwpoly_thickness.dxf"))
    back = load_dxf(export_dxf(src, "extrusion"))
    assert len(back.buildings) == len(src.buildings) and len(back.faces) == len(src.faces)
    np.testing.assert_allclose(back.bounds(), src.bounds(), atol=1e-6)
    for k, v in kind_areas(src).items():
        assert kind_areas(back)[k] == pytest.approx(v, rel=1e-5)


def test_loading_speed():
    """Merging a 1,500-triangle model: target < 50 ms; asserted loosely (shared 2-core CI)."""
    rng = np.random.default_rng(0)
    tris, bld = [], []
    for b in range(125):  # 125 boxes x 12 = 1,500 triangles
        tris.append(fx.box_triangles(rng.uniform(3, 20, 3), rng.uniform(0, 500, 3)))
        bld.append(np.full(12, b))
    tris, bld = np.concatenate(tris), np.concatenate(bld)
    names = [f"b{i}" for i in range(125)]
    model_from_triangles(tris, bld, names)
    t = time.perf_counter()
    m = model_from_triangles(tris, bld, names)
    dt = time.perf_counter() - t
    assert len(m.faces) == 750
    assert dt < 0.25, f"{dt * 1e3:.0f} ms"


def _outcome(data):
    try:
        m = load_dxf(data)
    except ModelError as exc:
        return ("error", str(exc))
    # the audit's fix count and a missing header's defaults may differ, not the geometry
    keep = ("dxf_version", "entities", "block_entities", "scale_to_m", "skipped", "triangles", "faces")
    return (len(m.buildings), [b.name for b in m.buildings],
            [np.round(f.vertices, 9).tolist() for f in m.faces], {k: m.stats[k] for k in keep})


def _variants(text: str) -> list[bytes]:
    # well-formed and slightly damaged spellings of one file
    return [v.encode() for v in (
        text,
        text[:text.rfind("EOF")],  # no EOF: the standard loader refuses, recover mode reads it
        text.replace("\n3DFACE\n", "\r\n3DFACE\r\n", 5),  # mixed line endings
        "0\nSECTION\n2\nENTITIES\n" + text[text.find("ENTITIES") + 9:],  # no header
    )]


def test_standard_loader_and_recover_mode_give_the_same_model(monkeypatch):
    # load_dxf reads well-formed files with ezdxf's (faster) standard loader and falls back to
    # recover mode when it refuses; either way the model (or the error) must be the same.
    import pipeline.dxf as D

    files = []
    for style in EXPORT_STYLES:
        files += _variants(export_dxf(_scene(prismatic_only=(style == "extrusion")), style).decode())
    files += [p.read_bytes() for p in sorted(MODELS.glob("*.dxf"))] if MODELS.is_dir() else []
    used_strict = 0
    for data in files:
        used_strict += D._read_strict(data) is not None
        fast = _outcome(data)
        monkeypatch.setattr(D, "_read_strict", lambda data: None)
        slow = _outcome(data)
        monkeypatch.undo()
        if slow[0] == "error" and fast[0] != "error":
            # recover mode takes a headerless file for R12 and then refuses its MESH subclasses;
            # the standard loader reads it: never worse
            assert "MESH" in slow[1]
            continue
        if slow[0] == "error":  # both refuse (the reasons may be worded differently)
            assert fast[0] == "error"
            continue
        assert fast == slow
    assert used_strict >= len(EXPORT_STYLES)


def test_damaged_file_goes_to_recover_mode():
    import pipeline.dxf as D

    good = export_dxf(_scene(), "3dface").decode()
    damaged = good[:good.rfind("EOF")].encode()
    assert D._read_strict(damaged) is None
    assert len(load_dxf(damaged).faces) == len(load_dxf(good.encode()).faces)
