"""DXF exchange: write a :class:`~pipeline.model.CityModel` in several styles, read untrusted DXF.

Geometry (triangulation, merging, orientation) lives in :mod:`pipeline.model_build`; this module
only turns DXF entities into triangles and back.

Writing (:func:`export_dxf`) styles:

- ``"3dface"``    -- one 3DFACE per triangle, or one quad 3DFACE for a face that is a single
  quadrilateral; triangulation diagonals are flagged as invisible edges. Layer = building name.
- ``"polyface"``  -- one POLYLINE polyface mesh per building (triangles and quads).
- ``"mesh"``      -- one MESH entity per building; faces without holes are written as one n-gon.
- ``"blocks"``    -- each building one BLOCK of 3DFACEs (on layers ROOF / WALL / GROUND like the
  shared real models) inserted by an INSERT at the building's minimum corner, optionally rotated
  and scaled (block content is counter-transformed so the world geometry is unchanged).
- ``"extrusion"`` -- one closed LWPOLYLINE footprint per roof face with elevation = ground and
  thickness = height; prismatic buildings only (ValueError otherwise).

Every file gets ``$INSUNITS = 6`` (metres). Building names become layer / block names with the
characters DXF forbids there replaced by ``_`` (and ``#2``, ``#3`` for case-insensitive repeats).

Reading (:func:`load_dxf`) treats the file as hostile: ezdxf's standard loader for a well-formed
ASCII file (faster) and its recover mode whenever the standard loader refuses the file (recover
mode does not read binary DXF, which goes through ezdxf's binary tag loader and the same audit),
every failure a :class:`~pipeline.errors.ModelError`, a triangle budget checked before INSERT /
MINSERT expansion, recursion and depth guards, NaN / absurd coordinates dropped and counted.
Entities are converted to triangles with numpy here rather than through ezdxf's
``virtual_entities()`` explosion: each BLOCK is flattened once (its nested INSERTs included) and
each INSERT is then one matrix product, so a block used a thousand times costs one conversion.
"""
from __future__ import annotations

import io
import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import ezdxf
import numpy as np
from ezdxf import recover
from ezdxf.document import Drawing
from ezdxf.lldxf.tagger import binary_tags_loader
from ezdxf.math import OCS, Vec3
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .errors import LimitExceededError, ModelError, ParameterError, SideviewError
from .model import CityModel, Face, boundary_loops
from .model_build import (
    GeometryParams,
    _weld,
    cross3,
    unique_rows,
    model_from_triangles,
    triangulate_polygon,
)
from .params import param

__all__ = ["export_dxf", "load_dxf", "DxfLoadParams", "EXPORT_STYLES", "INSUNITS_TO_METRES"]

EXPORT_STYLES = ("3dface", "polyface", "mesh", "blocks", "extrusion")

#: ACI colours per kind (only a visual aid in CAD viewers; the reader ignores them)
_KIND_COLOR = {"roof": 1, "wall": 7, "ground": 8}
_KIND_LAYER = {"roof": "ROOF", "wall": "WALL", "ground": "GROUND"}
_BAD_NAME_CHARS = re.compile(r'[<>/\\":;?*|=`\x00-\x1f]')


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _table_names(names: Sequence[str]) -> list[str]:
    """Valid, unique DXF table names (layers, blocks) for the building names."""
    out, seen = [], {}
    for nm in names:
        base = _BAD_NAME_CHARS.sub("_", str(nm)).strip() or "BUILDING"
        if base.startswith("*"):  # '*' starts anonymous blocks
            base = "_" + base[1:]
        key = base.upper()  # table names are case-insensitive
        if key in seen:
            seen[key] += 1
            base = f"{base}#{seen[key]}"
        else:
            seen[key] = 1
        out.append(base)
    return out


def _single_ring(face: Face) -> np.ndarray | None:
    """The face's outline as one ring wound like its normal, or None (holes, odd boundary)."""
    loops = boundary_loops(face.boundary)
    if len(loops) != 1:
        return None
    ring = loops[0]
    if len(ring) != len(np.unique(face.triangles)):
        return None  # interior vertices: keep the triangulation
    p = face.vertices[ring]
    area = 0.5 * cross3(p - p[0], np.roll(p, -1, axis=0) - p[0]).sum(axis=0)
    if area @ face.normal < 0:
        ring = ring[::-1]
    return ring


def _face_polys(face: Face, max_vertices: int) -> list[tuple[np.ndarray, int]]:
    """Polygons (vertex index arrays) to write for one face and their invisible-edge flags.

    A single-ring face with at most ``max_vertices`` vertices is written whole; otherwise its
    triangles, with the edges that are not on the face boundary flagged invisible (3DFACE flag
    bits: 1, 2, 4, 8 = edge 1..4).
    """
    ring = _single_ring(face)
    if ring is not None and len(ring) <= max_vertices:
        return [(ring, 0)]
    bset = {(int(a), int(b)) for a, b in face.boundary} | {
        (int(b), int(a)) for a, b in face.boundary
    }
    out = []
    for t in face.triangles:
        a, b, c = (int(x) for x in t)
        flags = 0
        if (a, b) not in bset:
            flags |= 1
        if (b, c) not in bset:
            flags |= 2
        if (c, a) not in bset:
            flags |= 8  # written as a, b, c, c: edge 3 is (c, c), edge 4 is (c, a)
        out.append((np.array([a, b, c]), flags))
    return out


def _prism_footprints(
    faces: list[Face], tol: float, name: str
) -> list[tuple[np.ndarray, float, float]]:
    """Footprint rings, ground z and height of a prismatic building, or ValueError."""
    verts = np.concatenate([f.vertices for f in faces])
    z0, z1 = float(verts[:, 2].min()), float(verts[:, 2].max())
    if z1 - z0 <= tol:
        raise ValueError(f"building {name!r} is flat (no height): not extrudable")
    on_level = (np.abs(verts[:, 2] - z0) <= tol) | (np.abs(verts[:, 2] - z1) <= tol)
    if not on_level.all():
        raise ValueError(
            f"building {name!r} is not prismatic: it has vertices between its ground "
            f"({z0:.3f}) and top ({z1:.3f}) levels (a sloped roof or a step); use another style"
        )
    out = []
    for f in faces:
        nz = abs(float(f.normal[2]))
        if nz < 1 - 1e-6 and nz > 1e-6:
            raise ValueError(f"building {name!r} is not prismatic: face {f.id} is sloped")
        if nz >= 1 - 1e-6 and abs(f.vertices[:, 2].mean() - z1) <= tol:
            loops = boundary_loops(f.boundary)
            if len(loops) != 1:
                raise ValueError(
                    f"building {name!r}: roof face {f.id} has {len(loops)} boundary loops "
                    "(a courtyard?); an extruded footprint cannot hold holes"
                )
            ring = f.vertices[loops[0], :2]
            signed = 0.5 * np.sum(ring[:, 0] * np.roll(ring[:, 1], -1)
                                  - np.roll(ring[:, 0], -1) * ring[:, 1])
            if signed < 0:
                ring = ring[::-1]
            out.append((ring, z0, z1 - z0))
    if not out:
        raise ValueError(f"building {name!r} has no flat roof at its top level: not extrudable")
    return out


def export_dxf(
    model: CityModel,
    style: str = "3dface",
    *,
    version: str = "R2010",
    binary: bool = False,
    block_rotation_deg: float = 0.0,
    block_scale: float = 1.0,
    prism_tol_m: float = 1e-3,
) -> bytes:
    """Write a city model as DXF.

    Parameters
    ----------
    model : CityModel
    style : {"3dface", "polyface", "mesh", "blocks", "extrusion"}
        How the geometry is encoded (module docstring).
    version : str
        DXF version, ``"R12"``, ``"R2000"``, ..., ``"R2018"``. ``"mesh"`` needs R2000 or later;
        for R12 ``"extrusion"`` writes 2-D POLYLINEs with thickness instead of LWPOLYLINEs.
    binary : bool
        Write binary DXF instead of ASCII.
    block_rotation_deg, block_scale : float
        For ``"blocks"``: the INSERTs' rotation about Z and uniform scale (to exercise the
        reader's transforms); the world geometry does not change.
    prism_tol_m : float
        For ``"extrusion"``: how far a vertex may be from the ground / top level (m).

    Returns
    -------
    bytes
        The DXF file.

    Raises
    ------
    ValueError
        On an unknown style or version, ``"mesh"`` with R12, or ``"extrusion"`` of a building that
        is not prismatic (flat roof at one level, vertical walls, no courtyard).
    """
    if style not in EXPORT_STYLES:
        raise ValueError(f"unknown DXF style {style!r}; use one of {list(EXPORT_STYLES)}")
    if not (block_scale > 0 and math.isfinite(block_scale)):
        raise ValueError(f"block_scale must be finite and > 0, got {block_scale}")
    try:
        doc = ezdxf.new(version, setup=False)
    except Exception as exc:  # ezdxf raises its own error type for unknown versions
        raise ValueError(f"unsupported DXF version {version!r}: {exc}") from None
    r12 = doc.dxfversion == "AC1009"
    if style == "mesh" and r12:
        raise ValueError("MESH entities need DXF R2000 or later")
    doc.header["$INSUNITS"] = 6  # metres
    doc.header["$MEASUREMENT"] = 1  # metric
    msp = doc.modelspace()
    names = _table_names([b.name for b in model.buildings])
    if style == "blocks":
        for kind, layer in _KIND_LAYER.items():
            if layer not in doc.layers:
                doc.layers.add(layer, color=_KIND_COLOR[kind])
    for nm in names:
        if nm not in doc.layers:
            doc.layers.add(nm)

    for b, name in zip(model.buildings, names):
        faces = [model.faces[i] for i in b.face_ids]
        if not faces:
            continue
        attrs = {"layer": name}
        if style == "3dface":
            for f in faces:
                for poly, flags in _face_polys(f, 4):
                    a = dict(attrs, color=_KIND_COLOR.get(f.kind, 7))
                    if flags:
                        a["invisible_edges"] = flags
                    msp.add_3dface(f.vertices[poly].tolist(), dxfattribs=a)
        elif style == "polyface":
            polys = [f.vertices[poly].tolist() for f in faces for poly, _ in _face_polys(f, 4)]
            pf = msp.add_polyface(dxfattribs=attrs)
            pf.append_faces(polys, dxfattribs={"layer": name})
        elif style == "mesh":
            verts, mfaces = [], []
            for f in faces:
                ring = _single_ring(f)
                base = len(verts)
                verts.extend(f.vertices.tolist())
                if ring is not None:
                    mfaces.append([base + int(i) for i in ring])
                else:
                    mfaces.extend([[base + int(i) for i in t] for t in f.triangles])
            mesh = msp.add_mesh(dxfattribs=attrs)
            with mesh.edit_data() as data:
                data.vertices = verts
                data.faces = mfaces
            # MESH has no vertex merging of its own; keep it compact like a CAD program would
            mesh_dedup(mesh)
        elif style == "blocks":
            allv = np.concatenate([f.vertices for f in faces])
            origin = allv.min(axis=0)
            t = math.radians(block_rotation_deg)
            c, s = math.cos(t), math.sin(t)
            # block coordinates: world = origin + scale * Rz(t) @ p  ->  p = Rz(-t) (w - o) / s
            inv = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) / block_scale
            blk = doc.blocks.new(name=name, base_point=(0, 0, 0))
            for f in faces:
                local = (f.vertices - origin) @ inv.T
                for poly, flags in _face_polys(f, 4):
                    a = {"layer": _KIND_LAYER.get(f.kind, "0"), "color": 256}
                    if flags:
                        a["invisible_edges"] = flags
                    blk.add_3dface(local[poly].tolist(), dxfattribs=a)
            msp.add_blockref(
                name,
                origin.tolist(),
                dxfattribs={
                    "layer": name,
                    "rotation": float(block_rotation_deg),
                    "xscale": float(block_scale),
                    "yscale": float(block_scale),
                    "zscale": float(block_scale),
                },
            )
        elif style == "extrusion":
            for ring, z0, h in _prism_footprints(faces, prism_tol_m, b.name):
                if r12:
                    msp.add_polyline2d(
                        ring.tolist(), close=True,
                        dxfattribs=dict(attrs, elevation=(0.0, 0.0, z0), thickness=h),
                    )
                else:
                    msp.add_lwpolyline(
                        ring.tolist(), format="xy", close=True,
                        dxfattribs=dict(attrs, elevation=z0, thickness=h),
                    )

    return document_bytes(doc, binary=binary)


def document_bytes(doc, *, binary: bool = False) -> bytes:
    """Serialise an ezdxf document as ASCII DXF (in its header's encoding) or binary DXF."""
    if binary:
        out = io.BytesIO()
        doc.write(out, fmt="bin")
        return out.getvalue()
    s = io.StringIO()
    doc.write(s)
    return doc.encode(s.getvalue())


def mesh_dedup(mesh) -> None:
    """Merge a MESH entity's duplicate vertices (exact after rounding to 1e-6 m)."""
    v = np.asarray(mesh.vertices, float)
    if len(v) == 0:
        return
    q = np.round(v, 6)
    uq, inv = np.unique(q, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    faces = [[int(inv[i]) for i in f] for f in mesh.faces]
    with mesh.edit_data() as data:
        data.vertices = uq.tolist()
        data.faces = faces


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

#: $INSUNITS code -> metres per drawing unit. 0 (unitless) is taken as metres (CONVENTIONS.md).
INSUNITS_TO_METRES = {
    0: 1.0, 1: 0.0254, 2: 0.3048, 3: 1609.344, 4: 1e-3, 5: 1e-2, 6: 1.0, 7: 1e3,
    8: 2.54e-8, 9: 2.54e-5, 10: 0.9144, 11: 1e-10, 12: 1e-9, 13: 1e-6, 14: 0.1, 15: 10.0,
    16: 100.0, 17: 1e9, 18: 149_597_870_700.0, 19: 9.4607e15, 20: 3.0857e16,
    21: 1200.0 / 3937.0, 22: 0.0254000508, 23: 0.9144018288, 24: 1609.347219,
}

#: Entity types that are bodies in a proprietary (ACIS / ShapeManager) format: not meshable here.
ACIS_TYPES = ("3DSOLID", "BODY", "REGION", "SURFACE", "EXTRUDEDSURFACE", "LOFTEDSURFACE",
              "REVOLVEDSURFACE", "SWEPTSURFACE", "PLANESURFACE")

SUPPORTED = (
    "3DFACE, POLYLINE polyface and polygon meshes, MESH, LWPOLYLINE / 2-D POLYLINE / CIRCLE / "
    "SOLID / TRACE with thickness, and INSERTs (MINSERTs) of BLOCKs holding these"
)

_BINARY_SIGNATURE = b"AutoCAD Binary DXF\r\n\x1a\x00"

#: Hard cap of ``max_insert_depth``: the INSERT expansion recurses once per level, and Python's
#: stack must stay far from its limit (~1000 frames).
MAX_INSERT_DEPTH = 200


@dataclass(frozen=True)
class DxfLoadParams:
    """How DXF entities become triangles, and which layers carry no building identity."""

    circle_segments: int = param(
        32, "sides of the polygon that stands for an extruded CIRCLE", ge=3, le=1024
    )
    arc_max_step_deg: float = param(
        10.0, "largest angle one segment of a flattened polyline arc (bulge) may span (deg)",
        ge=0.5, le=90,
    )
    max_abs_coord_m: float = param(
        1e7, "triangles with a coordinate beyond this (after units; NaN, inf) are dropped (m)",
        gt=0, le=1e9,
    )
    generic_layers: str = param(
        "0,WALL,WALLS,ROOF,ROOFS,GROUND,FLOOR,CLOSURE,OTHER,DEFPOINTS",
        "comma-separated layer names (case-insensitive) that classify faces rather than name a "
        "building; their top-level entities are pooled and split into connected buildings",
    )
    split_generic_layers: bool = param(
        True, "split the pooled generic-layer geometry into connected components (buildings)"
    )


class _Limits:
    """Mutable reading state: the face budget, counters and the block cache."""

    def __init__(self, doc, p: DxfLoadParams, max_faces: int, max_depth: int, weld: float):
        self.doc = doc
        self.p = p
        self.weld = weld  # GeometryParams.weld_tol_m in drawing units (before $INSUNITS)
        self.max_faces = max_faces
        self.max_depth = max_depth
        self.total = 0  # triangles produced so far (after INSERT expansion)
        self.skipped: Counter = Counter()
        self.block_entities: Counter = Counter()
        self.block_cache: dict[str, np.ndarray] = {}
        self.bad_faces = 0  # faces with invalid vertex indices

    def charge(self, n: int) -> None:
        self.total += int(n)
        if self.total > self.max_faces:
            raise LimitExceededError(
                f"the DXF expands to more than max_faces = {self.max_faces} triangles "
                "(after INSERT expansion); simplify the model or raise the limit"
            )


def _ocs_matrix(extrusion) -> np.ndarray:
    """Rows ux, uy, uz of the arbitrary-axis OCS of ``extrusion``: ``wcs = ocs @ M``."""
    ocs = OCS(extrusion)
    return np.array([ocs.ux, ocs.uy, ocs.uz], float)


def _quads_to_tris(q: np.ndarray) -> np.ndarray:
    """Split ``(N, 4, 3)`` quads into ``(2N, 3, 3)`` triangles along the diagonal that keeps both
    halves on the quad's side (right for concave quads), and ``(N, 3, 3)`` triangle-quads
    (a repeated vertex, e.g. 3DFACE's repeated 4th vertex) into one triangle.

    Returns triangles; a quad that is really a triangle yields it once, not a degenerate pair.
    """
    if len(q) == 0:
        return np.zeros((0, 3, 3))
    eq = (q == q[:, [1, 2, 3, 0]]).all(axis=2)  # eq[:, i]: vertex i == vertex i+1
    is_tri = eq.any(axis=1)
    drop = (np.argmax(eq, axis=1) + 1) % 4  # the repeating vertex
    a, b, c, d = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    with np.errstate(invalid="ignore", over="ignore"):  # NaN / inf quads are dropped later
        n = cross3(c - a, d - b)  # quad normal (diagonals' cross product)
        ok_ac = (np.einsum("ij,ij->i", cross3(b - a, c - a), n) > 0) & (
            np.einsum("ij,ij->i", cross3(c - a, d - a), n) > 0
        )
    first = np.where(ok_ac[:, None], _SPLIT_AC[0], _SPLIT_BD[0])
    first = np.where(is_tri[:, None], _TRI_KEEP[drop], first)
    rows = np.arange(len(q))[:, None]
    quad = ~is_tri
    second = np.where(ok_ac[quad, None], _SPLIT_AC[1], _SPLIT_BD[1])
    return np.concatenate([q[rows, first], q[rows[quad], second]])


#: vertex triples: a quad split along a-c or b-d, and a triangle-quad without its repeat
_SPLIT_AC = np.array([[0, 1, 2], [0, 2, 3]])
_SPLIT_BD = np.array([[0, 1, 3], [1, 2, 3]])
_TRI_KEEP = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


def _faces_to_tris(verts: np.ndarray, faces: Sequence[Sequence[int]], lim: _Limits) -> np.ndarray:
    """Index faces of any size over ``verts`` -> triangles (3/4-gons vectorised, n-gons ear-cut)."""
    if len(faces) == 0 or len(verts) == 0:
        return np.zeros((0, 3, 3))
    nv = len(verts)
    by_len: dict[int, list] = {}
    for f in faces:
        by_len.setdefault(len(f), []).append(f)
    out = []
    for k, group in by_len.items():
        if k < 3:
            lim.bad_faces += len(group)
            continue
        idx = np.asarray(group, np.int64)
        good = ((idx >= 0) & (idx < nv)).all(axis=1)
        lim.bad_faces += int((~good).sum())
        idx = idx[good]
        if len(idx) == 0:
            continue
        if k == 3:
            out.append(verts[idx])
        elif k == 4:
            out.append(_quads_to_tris(verts[idx]))
        else:
            for ring in idx:  # one ear cut per n-gon (n >= 5): rare, per face not per triangle
                try:
                    v, t, _, _ = triangulate_polygon(verts[ring])
                except ModelError:
                    lim.skipped["degenerate n-gon"] += 1
                    continue
                out.append(v[t])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def _bulge_flatten(
    xy: np.ndarray, bulge: np.ndarray, closed: bool, max_step: float, max_points: int
) -> np.ndarray:
    """Replace bulged polyline segments (arcs) by chords of at most ``max_step`` radians.

    Raises LimitExceededError before generating more than ``max_points`` points.
    """
    k = len(xy)
    with np.errstate(invalid="ignore"):
        theta = 4.0 * np.arctan(np.where(np.isfinite(bulge), bulge, 0.0))
    if k + np.ceil(np.abs(theta) / max_step).sum() > max_points:
        raise LimitExceededError(
            f"a polyline's arcs flatten to more than {max_points} points (max_faces)"
        )
    pts = []
    nseg = k if closed else k - 1
    for i in range(k):
        pts.append(xy[i])
        b = bulge[i]
        if i >= nseg or b == 0 or not np.isfinite(b):
            continue
        p0, p1 = xy[i], xy[(i + 1) % k]
        d = p1 - p0
        L = float(np.hypot(*d))
        theta = 4.0 * math.atan(b)
        if L == 0 or abs(theta) < 1e-9:
            continue
        n = np.array([-d[1], d[0]]) / L
        c = (p0 + p1) / 2 + n * (L / 2) / math.tan(theta / 2)
        r = float(np.hypot(*(p0 - c)))
        a0 = math.atan2(p0[1] - c[1], p0[0] - c[0])
        m = max(1, math.ceil(abs(theta) / max_step))
        t = a0 + theta * np.arange(1, m) / m
        pts.extend(np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)], axis=1))
    return np.asarray(pts, float)


def _extrusion_tris(records: list[tuple[np.ndarray, bool, np.ndarray]], weld: float) -> np.ndarray:
    """Walls and caps of extruded rings; walls shared by two rings are interior and cancelled.

    ``records`` are ``(ring (k, 3) WCS, closed, h (3,))``: the ring swept by the vector ``h``
    (thickness x extrusion direction). A footprint split into several touching polygons (the
    shared 3D BAG footprints are triangulated) would otherwise get walls inside the building:
    an edge used by rings of the same sweep in both directions is not a wall.
    """
    if not records:
        return np.zeros((0, 3, 3))
    A, B, H, caps = [], [], [], []
    small: dict[int, tuple[list, list]] = {3: ([], []), 4: ([], [])}  # batched caps
    for ring, closed, h in records:
        k = len(ring)
        nxt = np.r_[np.arange(1, k), 0] if closed else np.arange(1, k)
        A.append(ring[: len(nxt)])
        B.append(ring[nxt])
        H.append(np.broadcast_to(h, (len(nxt), 3)))
        if closed and k in small:
            small[k][0].append(ring)
            small[k][1].append(h)
        elif closed and k > 4:
            try:
                v, t, _, _ = triangulate_polygon(ring)
            except ModelError:
                continue
            caps.append(v[t])
            caps.append((v + h)[t][:, ::-1])
    for k, (rings, hs) in small.items():
        if not rings:
            continue
        r = np.asarray(rings, float)
        hh = np.asarray(hs, float)[:, None, :]
        if k == 3:
            caps.extend([r, (r + hh)[:, ::-1]])
        else:
            caps.extend([_quads_to_tris(r), _quads_to_tris(r + hh)[:, ::-1]])
    A, B, H = np.concatenate(A), np.concatenate(B), np.concatenate(H)
    with np.errstate(invalid="ignore", over="ignore"):  # NaN / huge rings are dropped later
        qa = np.floor(A / weld + 0.5).astype(np.int64)
        qb = np.floor(B / weld + 0.5).astype(np.int64)
        qh = np.floor(H / weld + 0.5).astype(np.int64)
    # undirected key: (min(a, b), max(a, b), h) with a lexicographic comparison of a and b
    diff = qa != qb
    first_diff = np.argmax(diff, axis=1)
    rows = np.arange(len(qa))
    a_first = qa[rows, first_diff] < qb[rows, first_diff]
    lo = np.where(a_first[:, None], qa, qb)
    hi = np.where(a_first[:, None], qb, qa)
    key = np.concatenate([lo, hi, qh], axis=1)
    inv = unique_rows(key)[0]
    nk = int(inv.max()) + 1
    nf = np.bincount(inv, weights=a_first.astype(float), minlength=nk)
    nb = np.bincount(inv, weights=(~a_first).astype(float), minlength=nk)
    interior = (nf[inv] > 0) & (nb[inv] > 0)
    A, B, H = A[~interior], B[~interior], H[~interior]
    walls = np.concatenate([np.stack([A, B, B + H], 1), np.stack([A, B + H, A + H], 1)])
    return np.concatenate([walls] + caps) if caps else walls


def _entity_geometry(e, lim: _Limits, quads: list, tris: list, extr: list, inserts: list) -> None:
    """Sort one entity's geometry into the container's accumulators (block coordinates)."""
    t = e.dxftype()
    dxf = e.dxf
    p = lim.p
    if t == "3DFACE":
        quads.append([dxf.vtx0, dxf.vtx1, dxf.vtx2, dxf.get("vtx3", dxf.vtx2)])
    elif t in ("SOLID", "TRACE"):
        th = float(dxf.get("thickness", 0.0))
        if th == 0:
            lim.skipped[f"{t} (no thickness)"] += 1
            return
        ring = np.asarray(e.wcs_vertices(), float)
        extr.append((ring, True, _ocs_matrix(dxf.get("extrusion", (0, 0, 1)))[2] * th))
    elif t == "LWPOLYLINE":
        th = float(dxf.get("thickness", 0.0))
        if th == 0:
            lim.skipped["LWPOLYLINE (no thickness)"] += 1
            return
        pts = np.asarray(e.get_points("xyb"), float).reshape(-1, 3)
        closed = bool(e.closed)
        xy = pts[:, :2]
        if np.any(pts[:, 2] != 0):
            xy = _bulge_flatten(xy, pts[:, 2], closed, math.radians(p.arc_max_step_deg),
                                lim.max_faces)
        _add_ocs_ring(xy, float(dxf.get("elevation", 0.0)), closed, th,
                      dxf.get("extrusion", (0, 0, 1)), extr, lim, t)
    elif t == "CIRCLE":
        th = float(dxf.get("thickness", 0.0))
        if th == 0:
            lim.skipped["CIRCLE (no thickness)"] += 1
            return
        c = np.asarray(dxf.center, float)
        r = float(dxf.radius)
        a = np.arange(p.circle_segments) * (2 * math.pi / p.circle_segments)
        xy = np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], axis=1)
        _add_ocs_ring(xy, float(c[2]), True, th, dxf.get("extrusion", (0, 0, 1)), extr, lim, t)
    elif t == "POLYLINE":
        _polyline(e, lim, tris, extr)
    elif t == "MESH":
        v = np.asarray(list(e.vertices), float).reshape(-1, 3)
        faces = [list(f) for f in e.faces]
        tris.append(_faces_to_tris(v, faces, lim))
    elif t == "INSERT":
        inserts.append(e)
    else:
        lim.skipped[t] += 1


def _add_ocs_ring(xy, elevation, closed, thickness, extrusion, extr, lim, t) -> None:
    if len(xy) < 2:
        lim.skipped[f"{t} (too few vertices)"] += 1
        return
    M = _ocs_matrix(extrusion)
    ocs = np.column_stack([xy, np.full(len(xy), elevation)])
    ring = ocs @ M
    if closed and len(ring) > 2 and np.array_equal(ring[0], ring[-1]):
        ring = ring[:-1]
    extr.append((ring, closed and len(ring) >= 3, M[2] * thickness))


def _polyline(e, lim: _Limits, tris: list, extr: list) -> None:
    """POLYLINE: polyface mesh, polygon (M x N) mesh, or a 2-D polyline with thickness."""
    dxf = e.dxf
    if e.is_poly_face_mesh:
        locs, faces = [], []
        for v in e.vertices:
            flags = v.dxf.flags
            if flags & 128 and not flags & 64:  # face record: 1-based indices, < 0 = invisible
                idx = [abs(int(v.dxf.get(f"vtx{i}", 0))) for i in range(4)]
                idx = [i - 1 for i in idx if i != 0]
                # a repeated last index is the triangle convention
                while len(idx) > 3 and idx[-1] == idx[-2]:
                    idx.pop()
                faces.append(idx)
            else:
                locs.append(v.dxf.location)
        verts = np.asarray(locs, float).reshape(-1, 3)
        tris.append(_faces_to_tris(verts, faces, lim))
    elif e.is_polygon_mesh:
        m, n = int(dxf.get("m_count", 0)), int(dxf.get("n_count", 0))
        locs = [v.dxf.location for v in e.vertices]
        if m < 2 or n < 2 or len(locs) != m * n:
            lim.skipped["POLYLINE mesh (vertex count != M x N)"] += 1
            return
        g = np.asarray(locs, float).reshape(m, n, 3)
        if e.is_m_closed:
            g = np.concatenate([g, g[:1]], axis=0)
        if e.is_n_closed:
            g = np.concatenate([g, g[:, :1]], axis=1)
        q = np.stack([g[:-1, :-1], g[:-1, 1:], g[1:, 1:], g[1:, :-1]], axis=2).reshape(-1, 4, 3)
        tris.append(_quads_to_tris(q))
    elif e.is_2d_polyline:
        th = float(dxf.get("thickness", 0.0))
        if th == 0:
            lim.skipped["POLYLINE 2D (no thickness)"] += 1
            return
        vs = [v for v in e.vertices if not v.dxf.flags & 16]  # 16 = spline frame point
        if len(vs) < 2:
            lim.skipped["POLYLINE 2D (too few vertices)"] += 1
            return
        xyb = np.array([(v.dxf.location[0], v.dxf.location[1], v.dxf.get("bulge", 0.0))
                        for v in vs], float)
        closed = bool(e.is_closed)
        xy = xyb[:, :2]
        if np.any(xyb[:, 2] != 0):
            xy = _bulge_flatten(xy, xyb[:, 2], closed, math.radians(lim.p.arc_max_step_deg),
                                lim.max_faces)
        elev = float(Vec3(dxf.get("elevation", (0, 0, 0))).z)
        _add_ocs_ring(xy, elev, closed, th, dxf.get("extrusion", (0, 0, 1)), extr, lim,
                      "POLYLINE 2D")
    else:
        lim.skipped["POLYLINE 3D (lines only)"] += 1


def _insert_transform(e) -> tuple[np.ndarray, np.ndarray]:
    """An INSERT's 4x4 row-vector matrix (``[p, 1] @ M``) and its MINSERT grid offsets.

    Returns ``(M, offsets)`` with ``offsets`` ``(cells, 3)`` WCS translations of the grid cells
    (``[[0, 0, 0]]`` for a plain INSERT); cells with equal offsets (zero spacing) appear once.
    """
    M = np.array(list(e.matrix44()), float).reshape(4, 4)
    rows = max(1, int(e.dxf.get("row_count", 1)))
    cols = max(1, int(e.dxf.get("column_count", 1)))
    if rows * cols == 1:
        return M, np.zeros((1, 3))
    rs, cs = float(e.dxf.get("row_spacing", 0.0)), float(e.dxf.get("column_spacing", 0.0))
    rot = math.radians(float(e.dxf.get("rotation", 0.0)))
    ocs = _ocs_matrix(e.dxf.get("extrusion", (0, 0, 1)))
    # the grid lies in the insert's OCS, rotated with it, not scaled (as ezdxf's multi_insert)
    x = (np.arange(cols) * cs)[None, :].repeat(rows, 0).reshape(-1)
    y = (np.arange(rows) * rs)[:, None].repeat(cols, 1).reshape(-1)
    xy = np.unique(np.stack([x, y], axis=1), axis=0)
    c, s_ = math.cos(rot), math.sin(rot)
    off = np.stack([xy[:, 0] * c - xy[:, 1] * s_, xy[:, 0] * s_ + xy[:, 1] * c,
                    np.zeros(len(xy))], axis=1) @ ocs
    return M, off


def _container_tris(entities, lim: _Limits, depth: int, chain: tuple[str, ...]) -> np.ndarray:
    """All triangles of a sequence of entities (a block or a layer), INSERTs expanded."""
    quads, tris, extr, inserts = [], [], [], []
    for e in entities:
        try:
            _entity_geometry(e, lim, quads, tris, extr, inserts)
        except (ModelError, LimitExceededError):
            raise
        except Exception:  # a malformed entity (missing attributes, bad values): skip it
            lim.skipped[f"{e.dxftype()} (malformed)"] += 1
    parts = []
    if quads:
        parts.append(_quads_to_tris(np.asarray(quads, float).reshape(-1, 4, 3)))
    parts.extend(t for t in tris if len(t))
    if extr:
        parts.append(_extrusion_tris(extr, lim.weld))
    own = sum(len(x) for x in parts)
    lim.charge(own)
    for ins in inserts:
        parts.extend(_insert_tris(ins, lim, depth, chain))
    return np.concatenate(parts).reshape(-1, 3, 3) if parts else np.zeros((0, 3, 3))


def _insert_tris(ins, lim: _Limits, depth: int, chain: tuple[str, ...]) -> list[np.ndarray]:
    name = ins.dxf.get("name", "")
    if name in chain:
        raise ModelError(
            f"block {name!r} inserts itself ({' -> '.join(chain + (name,))}): recursive blocks "
            "are invalid"
        )
    if depth + 1 > lim.max_depth:
        raise ModelError(
            f"INSERTs are nested deeper than max_insert_depth = {lim.max_depth} "
            f"({' -> '.join(chain + (name,))})"
        )
    block = lim.doc.blocks.get(name)
    if block is None:
        lim.skipped["INSERT (missing block)"] += 1
        return []
    if block.block.is_xref:
        lim.skipped["INSERT (external reference)"] += 1
        return []
    local = lim.block_cache.get(name)
    if local is None:
        before = lim.total
        ents = list(block)
        lim.block_entities.update(x.dxftype() for x in ents)
        local = _container_tris(ents, lim, depth + 1, chain + (name,))
        lim.total = before  # charged per use below, not per definition
        lim.block_cache[name] = local
    if len(local) == 0:
        return []
    try:
        cells = (max(1, int(ins.dxf.get("row_count", 1)))
                 * max(1, int(ins.dxf.get("column_count", 1))))
    except (TypeError, ValueError):
        cells = 1
    lim.charge(len(local) * cells)  # before building a (possibly huge) MINSERT grid
    try:
        M, off = _insert_transform(ins)
    except Exception:
        lim.skipped["INSERT (malformed)"] += 1
        return []
    moved = local.reshape(-1, 3) @ M[:3, :3] + M[3, :3]
    return [(moved[None, :, :] + off[:, None, :]).reshape(-1, 3, 3)]


def _read_doc(data: bytes):
    """Parse DXF bytes (ASCII via ezdxf's recover mode, or binary) -> (doc, n_fixes)."""
    if data[:22] == _BINARY_SIGNATURE:
        # ezdxf's recover mode reads only ASCII; binary DXF goes through the binary tag loader
        # and the same audit afterwards
        doc = Drawing.load(binary_tags_loader(data, errors="surrogateescape"))
        auditor = doc.audit()
    else:
        doc = _read_strict(data)
        if doc is not None:
            auditor = doc.audit()
        else:
            doc, auditor = recover.read(io.BytesIO(data))
    return doc, len(auditor.fixes), len(auditor.errors)


def _read_strict(data: bytes):
    """ezdxf's standard loader on a well-formed ASCII DXF, or None to go to recover mode.

    The standard loader is ~1.8x faster than recover mode (a 300 kB model: 44 vs 79 ms of CPU;
    GIL-bound Python, so it is the cold-model part of a /match request). It raises on any
    structural fault, and then recover mode, built for damaged and hostile files, reads the
    file from scratch; both are followed by the same audit. Same text decoding as recover:
    the header's code page (UTF-8 from R2007), undecodable bytes kept as surrogates.
    """
    from ezdxf.filemanagement import dxf_stream_info

    try:
        head = io.StringIO(data[:65536].decode("cp1252", errors="replace"))
        encoding = dxf_stream_info(head).encoding
        return ezdxf.read(io.StringIO(data.decode(encoding, errors="surrogateescape")))
    except RecursionError:
        raise
    except Exception:  # any refusal: recover mode decides
        return None


def load_dxf(
    data: bytes,
    *,
    max_faces: int = 200_000,
    max_insert_depth: int = 16,
    params: DxfLoadParams | None = None,
    geometry: GeometryParams | None = None,
) -> CityModel:
    """Read an untrusted DXF into a :class:`CityModel` of buildings with planar faces.

    Parameters
    ----------
    data : bytes
        The DXF file, ASCII (any version R12..R2018, repaired by ezdxf's recover mode) or binary.
    max_faces : int
        Most triangles the file may expand to (after INSERT / MINSERT expansion, before merging).
    max_insert_depth : int
        Deepest INSERT nesting accepted.
    params : DxfLoadParams, optional
        Entity conversion settings.
    geometry : GeometryParams, optional
        Welding, degeneracy, merging and classification tolerances.

    Returns
    -------
    CityModel
        One building per top-level INSERT (named after its block, ``"name#2"`` for a repeat),
        else one per layer; the top-level entities on generic layers (``0``, ``WALL``, ``ROOF``,
        ``GROUND``, ... see :class:`DxfLoadParams`) are pooled and split into connected
        buildings named ``"LAYER#k"``. ``stats`` says what was found and done.

    Raises
    ------
    ModelError
        Empty, garbage or truncated data; recursive or too deeply nested blocks; no meshable 3-D
        geometry (the message lists the entity types found and what is supported); every face
        with NaN / infinite / absurd coordinates.
    LimitExceededError
        More than ``max_faces`` triangles.

    Notes
    -----
    Faces with a non-finite coordinate or one beyond ``max_abs_coord_m`` are dropped and counted
    in ``stats["dropped_bad_coords"]`` (a file where all are bad is a ModelError). Block units
    (BLOCK_RECORD ``units``) are ignored: INSERT scales are applied as written. 3DFACE invisible
    edge flags only say which edges a CAD program draws; the geometry is the same, and the
    merging of coplanar triangles recovers the polygon they were cut from. Malformed entities
    (missing or invalid attributes) are skipped and counted as ``"TYPE (malformed)"``.

    ``stats`` keys: ``dxf_version``, ``entities`` (model space types), ``block_entities`` (types
    inside the blocks used), ``insunits``, ``scale_to_m``, ``recover_fixes`` / ``recover_errors``
    (ezdxf's repairs), ``skipped`` (type -> count of entities with no 3-D geometry),
    ``bad_index_faces``, ``dropped_bad_coords``, ``triangles_in`` (after expansion, before
    cleaning), ``dropped_degenerate``, ``dropped_duplicate``, ``triangles``, ``faces`` (after
    merging), ``buildings``.
    """
    p = params or DxfLoadParams()
    g = geometry or GeometryParams()
    if max_faces < 1 or not 0 <= max_insert_depth <= MAX_INSERT_DEPTH:
        raise ParameterError(
            f"max_faces must be >= 1 and 0 <= max_insert_depth <= {MAX_INSERT_DEPTH}"
        )
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    if not isinstance(data, bytes):
        raise ModelError(f"the DXF must be bytes, got {type(data).__name__}")
    if len(data.strip()) == 0:
        raise ModelError("the DXF file is empty")
    try:
        doc, n_fixes, n_errors = _read_doc(data)
    except RecursionError:
        raise ModelError("the DXF file is nested too deeply to parse") from None
    except Exception as exc:  # ezdxf raises many types on garbage; all mean "not a DXF we read"
        reason = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"not a readable DXF file ({reason})") from None

    try:
        return _model_from_doc(doc, n_fixes, n_errors, p, g, max_faces, max_insert_depth)
    except SideviewError:
        raise
    except RecursionError:
        raise ModelError("the DXF's blocks are nested too deeply") from None
    except Exception as exc:  # a structure ezdxf accepted but that makes no sense as a model
        reason = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ModelError(
            f"the DXF could not be interpreted ({type(exc).__name__}: {reason})"
        ) from None


def _entity_layer(e) -> str:
    try:
        return str(e.dxf.get("layer", "0"))
    except Exception:  # unknown entity types have no common attributes
        return "0"


def _model_from_doc(doc, n_fixes, n_errors, p, g, max_faces, max_insert_depth) -> CityModel:
    """The part of :func:`load_dxf` after parsing."""
    try:
        units = int(doc.header.get("$INSUNITS", 0) or 0)
    except (TypeError, ValueError):
        units = -1
    scale = INSUNITS_TO_METRES.get(units)
    unit_note = None
    if scale is None:
        scale, unit_note = 1.0, f"unknown $INSUNITS {units}, taken as metres"

    msp = doc.modelspace()
    lim = _Limits(doc, p, max_faces, max_insert_depth, g.weld_tol_m / scale)
    entities = list(msp)
    counts = Counter(e.dxftype() for e in entities)
    if len(entities) == 0 and n_errors:
        raise ModelError("not a readable DXF file (no entities could be recovered)")

    # buildings: one per top-level INSERT, else per layer (generic layers pooled)
    generic = {s.strip().upper() for s in p.generic_layers.split(",") if s.strip()}
    groups: list[tuple[str, list]] = []  # (name, entities)
    by_layer: dict[str, list] = {}
    block_uses: Counter = Counter()
    for e in entities:
        if e.dxftype() == "INSERT":
            try:
                nm = str(e.dxf.get("name", "INSERT"))
            except Exception:
                nm = "INSERT"
            block_uses[nm] += 1
            groups.append((nm if block_uses[nm] == 1 else f"{nm}#{block_uses[nm]}", [e]))
        else:
            by_layer.setdefault(_entity_layer(e), []).append(e)
    pooled: list = []
    pooled_layers: list[str] = []
    for layer, ents in by_layer.items():
        if p.split_generic_layers and layer.upper() in generic:
            pooled.extend(ents)
            pooled_layers.append(layer)
        else:
            groups.append((layer, ents))

    names: list[str] = []
    tri_parts: list[np.ndarray] = []
    tri_b: list[np.ndarray] = []
    n_raw = n_bad = 0

    def good(t: np.ndarray) -> np.ndarray:
        """Scale to metres and drop triangles with NaN / inf / absurd coordinates (counted)."""
        nonlocal n_raw, n_bad
        t = t * scale
        with np.errstate(invalid="ignore"):
            ok = (np.abs(t) <= p.max_abs_coord_m).all(axis=(1, 2))  # False for NaN too
        n_raw += len(t)
        n_bad += int((~ok).sum())
        return t[ok]

    for name, ents in groups:
        t = good(_container_tris(ents, lim, 0, ()))  # recursion bounded by MAX_INSERT_DEPTH
        if len(t):
            tri_parts.append(t)
            tri_b.append(np.full(len(t), len(names), np.int64))
            names.append(name)
    if pooled:
        t = good(_container_tris(pooled, lim, 0, ()))
        if len(t):
            comp = _triangle_components(t, g.weld_tol_m)
            label = pooled_layers[0] if len(pooled_layers) == 1 else "+".join(pooled_layers)
            base = len(names)
            names.extend(f"{label}#{k + 1}" for k in range(int(comp.max()) + 1))
            tri_parts.append(t)
            tri_b.append(comp + base)

    stats: dict = {
        "dxf_version": doc.dxfversion,
        "entities": dict(counts),
        "block_entities": dict(lim.block_entities),
        "insunits": units,
        "scale_to_m": scale,
        "recover_fixes": n_fixes,
        "recover_errors": n_errors,
        "skipped": dict(lim.skipped),
        "bad_index_faces": lim.bad_faces,
        "dropped_bad_coords": n_bad,
    }
    if unit_note:
        stats["units_note"] = unit_note
    if n_raw and n_bad == n_raw:
        raise ModelError(
            f"every one of the {n_raw} faces has NaN, infinite or absurd coordinates "
            f"(|x| > {p.max_abs_coord_m:g} m after units)"
        )
    if not tri_parts:
        all_types = counts + lim.block_entities
        found = ", ".join(f"{k} x{v}" for k, v in sorted(all_types.items())) or "no entities"
        acis = [k for k in all_types if k in ACIS_TYPES]
        why = (f"; {'/'.join(acis)} are ACIS solids, not meshable without an ACIS kernel"
               if acis else "")
        raise ModelError(
            f"the DXF holds no 3D geometry Sideview can use: found {found}{why}. "
            f"Supported: {SUPPORTED}"
        )
    model = model_from_triangles(
        np.concatenate(tri_parts), np.concatenate(tri_b), names, params=g, stats=stats
    )
    if not model.faces:
        raise ModelError(f"the DXF's {n_raw} faces are all degenerate (zero area or collinear)")
    return model


def _triangle_components(tris: np.ndarray, weld: float) -> np.ndarray:
    """Connected components of triangles sharing a (welded) vertex, numbered by first use."""
    T = len(tris)
    ids = _weld(tris.reshape(-1, 3), weld).reshape(-1, 3)
    V = int(ids.max()) + 1
    rows = np.repeat(np.arange(T), 3)
    g = coo_matrix((np.ones(3 * T, np.int8), (rows, T + ids.reshape(-1))), shape=(T + V, T + V))
    _, lab = connected_components(g, directed=False)
    lab = lab[:T]
    _, first, inv = np.unique(lab, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))  # renumber components in order of first triangle
    return order[inv.reshape(-1)]
