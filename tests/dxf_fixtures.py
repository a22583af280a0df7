"""Crafted DXF files with known geometry, built in memory with ezdxf, for the DXF reader's tests.

Every builder returns the DXF as ``bytes`` (ASCII unless ``binary=True``).
"""
from __future__ import annotations


import ezdxf
import numpy as np

from pipeline.dxf import document_bytes

BOX = (10.0, 20.0, 30.0)


def to_bytes(doc, binary: bool = False) -> bytes:
    """Serialise an ezdxf document."""
    return document_bytes(doc, binary=binary)


def new_doc(version: str = "R2010", insunits: int | None = 6):
    doc = ezdxf.new(version, setup=False)
    if insunits is not None:
        doc.header["$INSUNITS"] = insunits
    return doc


def box_triangles(size=BOX, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The 12 triangles (2 per side) of an axis-aligned box, wound outward, ``(12, 3, 3)``."""
    dx, dy, dz = size
    o = np.asarray(origin, float)
    c = o + np.array(
        [[0, 0, 0], [dx, 0, 0], [dx, dy, 0], [0, dy, 0],
         [0, 0, dz], [dx, 0, dz], [dx, dy, dz], [0, dy, dz]], float
    )
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    tris = []
    for a, b, cc, d in quads:
        tris.append(c[[a, b, cc]])
        tris.append(c[[a, cc, d]])
    return np.asarray(tris)


def box_3dfaces(
    size=BOX, origin=(0.0, 0.0, 0.0), *, seed: int = 0, shuffle_winding: bool = True,
    layer: str = "BOX", insunits: int | None = 6, binary: bool = False, version: str = "R2010",
) -> bytes:
    """A box as 12 triangular 3DFACEs (repeated 4th vertex), windings randomly flipped, and the
    triangulation diagonals flagged invisible like a CAD program writes them."""
    rng = np.random.default_rng(seed)
    doc = new_doc(version, insunits)
    msp = doc.modelspace()
    for t in box_triangles(size, origin):
        if shuffle_winding and rng.random() < 0.5:
            t = t[::-1]
        # the diagonal is the edge between vertices 0 and 2 of each half: edge 3 of a, b, c, c
        msp.add_3dface(t.tolist(), dxfattribs={"layer": layer, "invisible_edges": 8})
    return to_bytes(doc, binary)


def box_quads(size=BOX, *, layer="BOX") -> bytes:
    """A box as 6 quad 3DFACEs."""
    doc = new_doc()
    msp = doc.modelspace()
    t = box_triangles(size)
    for i in range(6):
        a, b, c = t[2 * i]
        d = t[2 * i + 1][2]
        msp.add_3dface([a, b, c, d], dxfattribs={"layer": layer})
    return to_bytes(doc)


def lwpolyline_extruded(
    points, elevation: float, thickness: float, *, extrusion=(0, 0, 1), layer="LW",
    bulges=None, version="R2010",
) -> bytes:
    """A closed LWPOLYLINE with elevation and thickness (an extruded footprint)."""
    doc = new_doc(version)
    pts = [(x, y, 0, 0, b) for (x, y), b in zip(points, bulges or [0] * len(points))]
    doc.modelspace().add_lwpolyline(
        pts, format="xyseb", close=True,
        dxfattribs={"layer": layer, "elevation": elevation, "thickness": thickness,
                    "extrusion": extrusion},
    )
    return to_bytes(doc)


def polyline2d_extruded(points, elevation: float, thickness: float, *, layer="PL") -> bytes:
    """A closed 2-D POLYLINE (R12 style) with elevation and thickness."""
    doc = new_doc("R12", None)
    doc.modelspace().add_polyline2d(
        points, close=True,
        dxfattribs={"layer": layer, "elevation": (0, 0, elevation), "thickness": thickness},
    )
    return to_bytes(doc)


def circle_extruded(center=(5.0, 5.0, 2.0), radius=3.0, thickness=4.0, *, layer="C") -> bytes:
    doc = new_doc()
    doc.modelspace().add_circle(center, radius, dxfattribs={"layer": layer, "thickness": thickness})
    return to_bytes(doc)


def solid_extruded(thickness=5.0, *, layer="S", kind="SOLID") -> bytes:
    """A SOLID (or TRACE) 4 x 3 rectangle at elevation 1 with thickness: a box 4 x 3 x 5.

    SOLID's vertex order is 0, 1, 3, 2 around the outline (the third and fourth are swapped).
    """
    doc = new_doc()
    pts = [(0, 0, 1), (4, 0, 1), (0, 3, 1), (4, 3, 1)]
    add = doc.modelspace().add_solid if kind == "SOLID" else doc.modelspace().add_trace
    add(pts, dxfattribs={"layer": layer, "thickness": thickness})
    return to_bytes(doc)


def polyface_box(size=BOX, *, layer="PF", version="R2010") -> bytes:
    """A box as one POLYLINE polyface mesh of 6 quads."""
    doc = new_doc(version, 6 if version != "R12" else None)
    pf = doc.modelspace().add_polyface(dxfattribs={"layer": layer})
    t = box_triangles(size)
    faces = []
    for i in range(6):
        a, b, c = t[2 * i]
        d = t[2 * i + 1][2]
        faces.append([tuple(a), tuple(b), tuple(c), tuple(d)])
    pf.append_faces(faces, dxfattribs={"layer": layer})
    return to_bytes(doc)


def polygon_mesh(m=4, n=5, *, layer="PM", closed_n=False, radius=5.0, height=12.0) -> bytes:
    """A POLYLINE polygon mesh (M x N vertex grid).

    With ``closed_n``: a cylinder wall of ``n`` sides (radius, height) as an N-closed mesh with M
    rows; otherwise a flat 8 x 6 rectangle at z = 3 tilted by nothing (a planar grid).
    """
    doc = new_doc()
    mesh = doc.modelspace().add_polymesh((m, n), dxfattribs={"layer": layer, "n_close": closed_n})
    for i in range(m):
        for j in range(n):
            if closed_n:
                a = 2 * np.pi * j / n
                p = (radius * np.cos(a), radius * np.sin(a), height * i / (m - 1))
            else:
                p = (8.0 * i / (m - 1), 6.0 * j / (n - 1), 3.0)
            mesh.set_mesh_vertex((i, j), p)
    return to_bytes(doc)


L_FOOT = [(0, 0), (10, 0), (10, 4), (4, 4), (4, 10), (0, 10)]  # concave L, area 64


def mesh_l_prism(height=7.0, *, layer="M") -> bytes:
    """An L-shaped prism as one MESH entity: two concave hexagon n-gons (roof, ground) + 6 walls."""
    doc = new_doc()
    k = len(L_FOOT)
    verts = [(x, y, 0.0) for x, y in L_FOOT] + [(x, y, height) for x, y in L_FOOT]
    faces = [list(range(k))[::-1], list(range(k, 2 * k))]
    for i in range(k):
        j = (i + 1) % k
        faces.append([i, j, k + j, k + i])
    mesh = doc.modelspace().add_mesh(dxfattribs={"layer": layer})
    with mesh.edit_data() as data:
        data.vertices = verts
        data.faces = faces
    return to_bytes(doc)


def nested_inserts(*, ocs=False) -> tuple[bytes, np.ndarray]:
    """A unit-ish box block INNER (2 x 1 x 1 at the origin) inserted into OUTER with scale 2 and
    rotation 90 deg at (5, 0, 0); OUTER inserted twice in model space: once plainly at (100, 0, 0)
    and once at (0, 100, 0) (with ``ocs``: with extrusion (0, 0, -1), which mirrors x and z).

    Returns the DXF and the expected bounds of the two buildings, ``(2, 2, 3)``.
    """
    doc = new_doc()
    inner = doc.blocks.new("INNER")
    for t in box_triangles((2.0, 1.0, 1.0)):
        inner.add_3dface(t.tolist())
    outer = doc.blocks.new("OUTER")
    outer.add_blockref("INNER", (5, 0, 0), dxfattribs={"xscale": 2, "yscale": 2, "zscale": 2,
                                                      "rotation": 90})
    msp = doc.modelspace()
    msp.add_blockref("OUTER", (100, 0, 0))
    attrs = {"extrusion": (0, 0, -1)} if ocs else {}
    msp.add_blockref("OUTER", (0, 100, 0), dxfattribs=attrs)
    # INNER scaled 2 -> 4 x 2 x 2, rotated 90 deg -> x in [-2, 0], y in [0, 4], z in [0, 2];
    # moved to (5, 0, 0) -> x in [3, 5]
    b1 = np.array([[103, 0, 0], [105, 4, 2]], float)
    if ocs:
        # OCS of (0, 0, -1): x -> -X, y -> +Y, z -> -Z; the insert point (0, 100, 0) is in OCS
        b2 = np.array([[-5, 100, -2], [-3, 104, 0]], float)
    else:
        b2 = np.array([[3, 100, 0], [5, 104, 2]], float)
    return to_bytes(doc), np.stack([b1, b2])


def minsert_grid(rows=2, cols=3, spacing=(30.0, 20.0)) -> bytes:
    """A box block inserted as a MINSERT grid (rows x cols, row / column spacing)."""
    doc = new_doc()
    blk = doc.blocks.new("B")
    for t in box_triangles((5.0, 5.0, 5.0)):
        blk.add_3dface(t.tolist())
    doc.modelspace().add_blockref("B", (0, 0, 0), dxfattribs={
        "row_count": rows, "column_count": cols, "row_spacing": spacing[0],
        "column_spacing": spacing[1]})
    return to_bytes(doc)


def recursive_blocks(self_insert=False) -> bytes:
    """Block A inserts B, B inserts A (or A inserts itself)."""
    doc = new_doc()
    a = doc.blocks.new("A")
    a.add_3dface([(0, 0, 0), (1, 0, 0), (1, 1, 1)])
    if self_insert:
        a.add_blockref("A", (1, 0, 0))
    else:
        b = doc.blocks.new("B")
        a.add_blockref("B", (0, 0, 0))
        b.add_blockref("A", (1, 0, 0))
    doc.modelspace().add_blockref("A", (0, 0, 0))
    return to_bytes(doc)


def deep_blocks(depth: int, fanout: int = 1) -> bytes:
    """A chain of ``depth`` blocks, each inserting the next ``fanout`` times, the last a box."""
    doc = new_doc()
    last = doc.blocks.new(f"L{depth}")
    for t in box_triangles((1.0, 1.0, 1.0)):
        last.add_3dface(t.tolist())
    for d in range(depth - 1, -1, -1):
        blk = doc.blocks.new(f"L{d}")
        for k in range(fanout):
            blk.add_blockref(f"L{d + 1}", (2.0 * k, 0, 0))
    doc.modelspace().add_blockref("L0", (0, 0, 0))
    return to_bytes(doc)


def lines_and_text() -> bytes:
    doc = new_doc()
    msp = doc.modelspace()
    msp.add_line((0, 0), (10, 0))
    msp.add_line((10, 0), (10, 10))
    msp.add_text("hello")
    msp.add_lwpolyline([(0, 0), (5, 0), (5, 5)], close=True)  # no thickness: a 2-D outline
    return to_bytes(doc)


def bad_coordinates() -> bytes:
    """One good box plus 3DFACEs with NaN, inf and 1e9 m coordinates (on the same layer)."""
    doc = new_doc()
    msp = doc.modelspace()
    for t in box_triangles():
        msp.add_3dface(t.tolist(), dxfattribs={"layer": "BOX"})
    msp.add_3dface([(0, 0, 0), (float("nan"), 0, 0), (1, 1, 0)], dxfattribs={"layer": "BOX"})
    msp.add_3dface([(0, 0, 0), (float("inf"), 0, 0), (1, 1, 0)], dxfattribs={"layer": "BOX"})
    msp.add_3dface([(0, 0, 0), (1e9, 0, 0), (1, 1, 0)], dxfattribs={"layer": "BOX"})
    return to_bytes(doc)


def only_bad_coordinates() -> bytes:
    doc = new_doc()
    doc.modelspace().add_3dface([(0, 0, 0), (float("nan"), 0, 0), (1, 1, 0)])
    return to_bytes(doc)


def only_3dsolid_block() -> bytes:
    """A block holding only a 3DSOLID (a stub SAT body), inserted: nothing meshable.

    ezdxf does not write a 3DSOLID without ACIS data, hence the minimal SAT text.
    """
    doc = new_doc("R2000")
    blk = doc.blocks.new("S")
    solid = blk.add_3dsolid()
    solid.sat = ["700 0 1 0", "@33 Open Design Alliance ACIS Builder @12 ACIS 218.00 @24 "
                 "Mon Jan 01 00:00:00 2024", "End-of-ACIS-data"]
    doc.modelspace().add_blockref("S", (0, 0, 0))
    return to_bytes(doc)


def scaled_insert(xscale=-1.0, yscale=2.0, zscale=0.5, rotation=0.0) -> bytes:
    """A 10 x 20 x 30 box block inserted at (100, 200, 10) with (non-uniform, negative) scale."""
    doc = new_doc()
    blk = doc.blocks.new("BOX")
    for t in box_triangles():
        blk.add_3dface(t.tolist())
    doc.modelspace().add_blockref("BOX", (100, 200, 10), dxfattribs={
        "xscale": xscale, "yscale": yscale, "zscale": zscale, "rotation": rotation})
    return to_bytes(doc)


def degenerate_and_duplicate_faces() -> bytes:
    """A box (12 triangles) plus a collinear 3DFACE, a point-like 3DFACE and two duplicates of a
    box triangle (one reversed)."""
    doc = new_doc()
    msp = doc.modelspace()
    tris = box_triangles()
    for t in tris:
        msp.add_3dface(t.tolist(), dxfattribs={"layer": "BOX"})
    msp.add_3dface([(0, 0, 0), (5, 0, 0), (10, 0, 0)], dxfattribs={"layer": "BOX"})
    msp.add_3dface([(1, 1, 1), (1, 1, 1), (1, 1, 1)], dxfattribs={"layer": "BOX"})
    msp.add_3dface(tris[0].tolist(), dxfattribs={"layer": "BOX"})
    msp.add_3dface(tris[0][::-1].tolist(), dxfattribs={"layer": "BOX"})
    return to_bytes(doc)


def mesh_with_bad_indices() -> bytes:
    """A MESH of a unit square (2 triangles) plus faces indexing missing vertices."""
    doc = new_doc()
    mesh = doc.modelspace().add_mesh(dxfattribs={"layer": "M"})
    with mesh.edit_data() as data:
        data.vertices = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
        data.faces = [[0, 1, 2], [0, 2, 3], [0, 1, 99], [2, 3, 7, 8]]
    return to_bytes(doc)


def two_layers_and_repeated_block() -> bytes:
    """Two named layers of 3DFACE boxes and one block inserted three times."""
    doc = new_doc()
    msp = doc.modelspace()
    for t in box_triangles((5, 5, 5), (0, 0, 0)):
        msp.add_3dface(t.tolist(), dxfattribs={"layer": "HOUSE_1"})
    for t in box_triangles((5, 5, 5), (20, 0, 0)):
        msp.add_3dface(t.tolist(), dxfattribs={"layer": "HOUSE_2"})
    blk = doc.blocks.new("B12")
    for t in box_triangles((3, 3, 3)):
        blk.add_3dface(t.tolist())
    for k in range(3):
        msp.add_blockref("B12", (0, 50 + 10 * k, 0))
    return to_bytes(doc)
