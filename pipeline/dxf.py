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

Every file gets ``$INSUNITS = 6`` (metres).
"""
from __future__ import annotations

import io
import math
import re
from collections.abc import Sequence

import ezdxf
import numpy as np

from .model import CityModel, Face

__all__ = ["export_dxf", "EXPORT_STYLES"]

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


def boundary_loops(boundary: np.ndarray) -> list[np.ndarray]:
    """Chain a face's directed boundary edges into closed vertex loops.

    Parameters
    ----------
    boundary : (e, 2) int
        Directed edges (start, end).

    Returns
    -------
    list of (k,) int arrays
        One per loop (outer ring and holes), in edge order. Edges that do not close a loop are
        dropped (a face whose boundary is not a set of cycles is then written as triangles).
    """
    nxt: dict[int, list[int]] = {}
    for a, b in boundary.tolist():
        nxt.setdefault(a, []).append(b)
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                loop = None  # open chain
                break
            b = outs.pop()
            if not outs:
                del nxt[cur]
            if b == start:
                break
            loop.append(b)
            cur = b
            if len(loop) > len(boundary):
                loop = None
                break
        if loop is not None and len(loop) >= 3:
            loops.append(np.asarray(loop, np.int64))
    return loops


def _single_ring(face: Face) -> np.ndarray | None:
    """The face's outline as one ring wound like its normal, or None (holes, odd boundary)."""
    loops = boundary_loops(face.boundary)
    if len(loops) != 1:
        return None
    ring = loops[0]
    if len(ring) != len(np.unique(face.triangles)):
        return None  # interior vertices: keep the triangulation
    p = face.vertices[ring]
    area = 0.5 * np.cross(p - p[0], np.roll(p, -1, axis=0) - p[0]).sum(axis=0)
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


def _prism_footprints(faces: list[Face], tol: float, name: str) -> list[tuple[np.ndarray, float, float]]:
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
