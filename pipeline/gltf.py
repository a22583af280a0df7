"""Binary glTF 2.0 (.glb) of a textured city model, exactly as CONVENTIONS.md "POST /texture".

- Axes: glTF is +Y up; a model point ``(X, Y, Z)`` is written as ``(X - ox, Z - oz, -(Y - oy))``
  (a proper rotation, so windings and normals keep their sense), with the origin
  ``(ox, oy, oz)`` in ``scenes[0].extras.origin``. Subtracting the origin in float64 before the
  float32 cast keeps millimetres at national-grid coordinates (float32 has ~3 cm steps at 500 km).
- One node and mesh per building, named after the building (its block or layer). A mesh has one
  primitive per atlas its faces use, and one with an untextured neutral material for the faces
  the image does not see (they are kept, never dropped).
- ``extras`` of each primitive: ``face_ids``, ``visible_fraction``, ``pixels_per_metre``, lists
  in the same order.
- Faces share no vertices (UVs are per face); each vertex carries the face's unit normal.
  Triangles are wound counter-clockwise about the face normal (glTF's front face); materials are
  double-sided since a DXF's normals are only as outward as its loader could tell.
- Atlases are embedded in the BIN chunk as PNG or JPEG (``texture_image_format``).

The writer is plain ``json`` + ``struct``: bufferViews 4-byte aligned, POSITION accessors with
exact min/max, indices uint16 when they fit (65535 excluded: primitive restart) else uint32.
:func:`read_glb` and :func:`read_accessor` read such files back (tests, benchmarks).
"""
from __future__ import annotations

import json
import struct
from typing import Any

import cv2
import numpy as np

from .texture import TexturedModel

__all__ = [
    "export_glb",
    "read_glb",
    "read_accessor",
    "read_image",
    "default_origin",
    "model_to_gltf",
    "gltf_to_model",
    "GLB_MIME",
]

GLB_MIME = "model/gltf-binary"

_MAGIC = 0x46546C67  # b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _U16, _U32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP = 9729, 9987, 33071
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_DTYPE = {_FLOAT: np.float32, _U16: np.uint16, _U32: np.uint32, 5121: np.uint8}

# PNG encoding for speed: the SUB filter with zlib's RLE strategy encodes a 2.3-Mpixel photo
# atlas in ~65 ms against ~270 ms for OpenCV's default (adaptive filters, level 1), at about the
# same size (2.9 MB vs 3.0 MB). The service is latency-bound, not bandwidth-bound.
_PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
              cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def default_origin(model) -> tuple[float, float, float]:
    """Whole metres near the model: the centre of its footprint bounds and its lowest Z."""
    lo, hi = model.bounds()
    return (float(np.round((lo[0] + hi[0]) / 2)), float(np.round((lo[1] + hi[1]) / 2)),
            float(np.round(lo[2])))


def model_to_gltf(points: np.ndarray, origin) -> np.ndarray:
    """Model ``(X, Y, Z)`` to glTF ``(X - ox, Z - oz, -(Y - oy))`` (float64)."""
    p = np.asarray(points, float).reshape(-1, 3)
    ox, oy, oz = origin
    return np.column_stack([p[:, 0] - ox, p[:, 2] - oz, -(p[:, 1] - oy)])


def gltf_to_model(points: np.ndarray, origin) -> np.ndarray:
    """Inverse of :func:`model_to_gltf`."""
    p = np.asarray(points, float).reshape(-1, 3)
    ox, oy, oz = origin
    return np.column_stack([p[:, 0] + ox, -p[:, 2] + oy, p[:, 1] + oz])


def _srgb_to_linear(c: float) -> float:
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


class _Builder:
    """Accumulates the BIN chunk, bufferViews and accessors."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        v: dict[str, Any] = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.chunks.append(data)
        self.size += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, kind: str, *, target: int, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        comp = {np.float32: _FLOAT, np.uint16: _U16, np.uint32: _U32}[arr.dtype.type]
        acc: dict[str, Any] = {
            "bufferView": self.view(arr.tobytes(), target),
            "componentType": comp,
            "count": int(arr.shape[0]),
            "type": kind,
        }
        if minmax:
            a = arr.reshape(len(arr), -1)
            acc["min"] = [float(x) for x in a.min(axis=0)]
            acc["max"] = [float(x) for x in a.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        out = b"".join(self.chunks)
        return out + b"\0" * ((-len(out)) % 4)


def _encode_image(atlas: np.ndarray, fmt: str, quality: int) -> tuple[bytes, str]:
    bgr = cv2.cvtColor(np.ascontiguousarray(atlas), cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        mime = "image/jpeg"
    else:
        ok, buf = cv2.imencode(".png", bgr, _PNG_FLAGS)
        mime = "image/png"
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 RGB image
        raise RuntimeError(f"could not encode a {atlas.shape} atlas as {fmt}")
    return buf.tobytes(), mime


def _face_geometry(face, origin):
    """Positions (k, 3) float32 in glTF axes, unit normal (3,), triangles wound about it."""
    n = np.asarray(face.normal, float)
    v = np.asarray(face.vertices, float)
    tri = np.asarray(face.triangles, np.int64).reshape(-1, 3)
    t = v[tri]
    a, c = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    # np.cross costs ~50 us of dispatch per call; written out it is ~5 us (one call per face).
    cross = np.column_stack([a[:, 1] * c[:, 2] - a[:, 2] * c[:, 1],
                             a[:, 2] * c[:, 0] - a[:, 0] * c[:, 2],
                             a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]])
    norm = np.linalg.norm(n)
    if not np.isfinite(norm) or norm < 1e-9:
        n = cross.sum(axis=0)
        norm = np.linalg.norm(n)
        n = n / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
    else:
        n = n / norm
    flip = cross @ n < 0
    tri = np.where(flip[:, None], tri[:, [0, 2, 1]], tri)
    # Triangles repeating an index are degenerate to the validator; drop them.
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    ng = model_to_gltf(n[None], (0.0, 0.0, 0.0))[0]
    ng /= np.linalg.norm(ng)
    return model_to_gltf(v, origin).astype(np.float32), ng, tri


def export_glb(textured: TexturedModel, *, origin: tuple[float, float, float] | None = None) -> bytes:
    """Write a textured model as a binary glTF 2.0 (.glb).

    Parameters
    ----------
    textured : TexturedModel
        From :func:`pipeline.texture.map_textures`.
    origin : (ox, oy, oz), optional
        Model point written at the glTF origin (default :func:`default_origin`).

    Returns
    -------
    bytes
        The .glb file.
    """
    model = textured.model
    p = textured.params
    origin = tuple(float(x) for x in (default_origin(model) if origin is None else origin))
    b = _Builder()
    gltf: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "Sideview side-view mapping (paper II.E)"},
        "scene": 0,
    }

    # Materials: one per atlas, one untextured, created on first use.
    materials: list[dict] = []
    mat_of: dict[int, int] = {}
    grey = _srgb_to_linear(p.texture_fill_grey / 255.0)

    def material(atlas: int) -> int:
        if atlas in mat_of:
            return mat_of[atlas]
        if atlas < 0:
            m = {"name": "unseen", "doubleSided": True,
                 "pbrMetallicRoughness": {"baseColorFactor": [grey, grey, grey, 1.0],
                                          "metallicFactor": 0.0, "roughnessFactor": 1.0}}
        else:
            m = {"name": f"atlas{atlas}", "doubleSided": True,
                 "pbrMetallicRoughness": {"baseColorTexture": {"index": atlas},
                                          "metallicFactor": 0.0, "roughnessFactor": 1.0}}
            if p.texture_unlit:
                m["extensions"] = {"KHR_materials_unlit": {}}
        materials.append(m)
        mat_of[atlas] = len(materials) - 1
        return mat_of[atlas]

    nodes, meshes = [], []
    for bld in model.buildings:
        groups: dict[int, list[int]] = {}
        for fid in bld.face_ids:
            face = model.faces[fid]
            if len(face.triangles) == 0:
                continue
            groups.setdefault(textured.faces[fid].atlas, []).append(fid)
        prims = []
        for atlas in sorted(groups, key=lambda a: (a < 0, a)):
            pos, nrm, uvs, idx, fids = [], [], [], [], []
            base = 0
            for fid in groups[atlas]:
                ft = textured.faces[fid]
                v, n, tri = _face_geometry(model.faces[fid], origin)
                if len(tri) == 0:
                    continue
                pos.append(v)
                nrm.append(np.broadcast_to(n.astype(np.float32), v.shape))
                if atlas >= 0:
                    uvs.append(np.asarray(ft.uv, np.float32))
                idx.append(tri + base)
                base += len(v)
                fids.append(fid)
            if not fids:
                continue
            P = np.concatenate(pos)
            ind = np.concatenate(idx).reshape(-1)
            itype = np.uint16 if base < 65535 else np.uint32
            attrs = {
                "POSITION": b.accessor(P, "VEC3", target=_ARRAY_BUFFER, minmax=True),
                "NORMAL": b.accessor(np.concatenate(nrm), "VEC3", target=_ARRAY_BUFFER),
            }
            if atlas >= 0:
                attrs["TEXCOORD_0"] = b.accessor(np.concatenate(uvs), "VEC2", target=_ARRAY_BUFFER)
            fts = [textured.faces[f] for f in fids]
            prims.append({
                "attributes": attrs,
                "indices": b.accessor(ind.astype(itype), "SCALAR", target=_ELEMENT_ARRAY_BUFFER),
                "material": material(atlas),
                "mode": 4,
                "extras": {
                    "face_ids": [int(f) for f in fids],
                    "visible_fraction": [round(float(f.visible_fraction), 6) for f in fts],
                    "pixels_per_metre": [round(float(f.pixels_per_metre), 6) for f in fts],
                },
            })
        node: dict[str, Any] = {"name": bld.name, "extras": {"building_id": int(bld.id)}}
        if prims:
            meshes.append({"name": bld.name, "primitives": prims})
            node["mesh"] = len(meshes) - 1
        nodes.append(node)

    gltf["scenes"] = [{
        "name": "sideview",
        "nodes": list(range(len(nodes))),
        "extras": {
            "origin": list(origin),
            "axes": "glTF (x, y, z) = (X - ox, Z - oz, -(Y - oy)) of model (X east, Y north, Z up)",
            "image_shape": [int(textured.image_shape[0]), int(textured.image_shape[1])],
        },
    }]
    gltf["nodes"] = nodes
    if meshes:
        gltf["meshes"] = meshes
    if materials:
        gltf["materials"] = materials
    used_atlases = sorted(a for a in mat_of if a >= 0)
    if used_atlases:
        # Texture index == atlas index: every atlas holds at least one face, so all are used.
        images = []
        for atlas in textured.atlases:
            data, mime = _encode_image(atlas, p.texture_image_format, p.texture_jpeg_quality)
            images.append({"bufferView": b.view(data), "mimeType": mime})
        gltf["images"] = images
        gltf["samplers"] = [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                             "wrapS": _CLAMP, "wrapT": _CLAMP}]
        gltf["textures"] = [{"sampler": 0, "source": i} for i in range(len(images))]
        if p.texture_unlit:
            gltf["extensionsUsed"] = ["KHR_materials_unlit"]
    bin_data = b.data()
    if bin_data:
        gltf["buffers"] = [{"byteLength": len(bin_data)}]
        gltf["bufferViews"] = b.views
        gltf["accessors"] = b.accessors
    js = json.dumps(gltf, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + (8 + len(bin_data) if bin_data else 0)
    out = [struct.pack("<III", _MAGIC, 2, total), struct.pack("<II", len(js), _CHUNK_JSON), js]
    if bin_data:
        out += [struct.pack("<II", len(bin_data), _CHUNK_BIN), bin_data]
    return b"".join(out)


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """Split a .glb into its JSON (parsed) and its BIN chunk.

    Raises
    ------
    ValueError
        If the bytes are not a version-2 GLB.
    """
    if len(data) < 20:
        raise ValueError("not a GLB: too short")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _MAGIC or version != 2 or length != len(data):
        raise ValueError("not a glTF 2.0 GLB (bad header)")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != _CHUNK_JSON:
        raise ValueError("GLB's first chunk is not JSON")
    gltf = json.loads(data[20 : 20 + jlen])
    off = 20 + jlen
    bin_data = b""
    if off + 8 <= len(data):
        blen, btype = struct.unpack_from("<II", data, off)
        if btype == _CHUNK_BIN:
            bin_data = data[off + 8 : off + 8 + blen]
    return gltf, bin_data


def read_accessor(gltf: dict, bin_data: bytes, index: int) -> np.ndarray:
    """The array of accessor ``index`` (tightly packed views only, as written here)."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    n = _NCOMP[acc["type"]]
    dt = _DTYPE[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    arr = np.frombuffer(bin_data, dt, count=acc["count"] * n, offset=start)
    return arr.reshape(acc["count"], n) if n > 1 else arr


def read_image(gltf: dict, bin_data: bytes, index: int) -> np.ndarray:
    """Decode image ``index`` of a GLB to (h, w, 3) uint8 RGB."""
    view = gltf["bufferViews"][gltf["images"][index]["bufferView"]]
    start = view.get("byteOffset", 0)
    buf = np.frombuffer(bin_data, np.uint8, count=view["byteLength"], offset=start)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
