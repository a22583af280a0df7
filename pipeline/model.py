"""City model data structures: buildings made of planar faces.

Exchange code (reading and writing DXF) lives in :mod:`pipeline.dxf`; this module only holds the
geometry, in the model frame of CONVENTIONS.md (metres, X east, Y north, Z up).

A :class:`Face` is one planar polygon (a roof plane, a facade, a ground polygon) after coplanar
adjacent triangles were merged, so matching and texturing see real outlines and not the
triangulation's diagonals. It keeps its triangulation for rasterising and its boundary edges
(edges used by exactly one of its triangles: the outer ring and any holes) for matching.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Face", "Building", "CityModel", "FACE_KINDS", "boundary_loops"]

FACE_KINDS = ("roof", "wall", "ground")


@dataclass(frozen=True)
class Face:
    """One planar face of a building.

    Attributes
    ----------
    id : int
        Index of the face in :attr:`CityModel.faces`.
    building : int
        Index of its building in :attr:`CityModel.buildings`.
    vertices : (k, 3) float64
        The face's vertices in model coordinates (metres).
    triangles : (m, 3) int32
        Triangulation, indices into ``vertices``.
    boundary : (e, 2) int32
        Boundary edges (outer ring and holes), indices into ``vertices``.
    normal : (3,) float64
        Unit normal of the plane (sign follows the source winding; pointed outward when the
        loader can tell).
    kind : str
        ``"roof"``, ``"wall"`` or ``"ground"``.
    """

    id: int
    building: int
    vertices: np.ndarray
    triangles: np.ndarray
    boundary: np.ndarray
    normal: np.ndarray
    kind: str = "roof"

    @property
    def area(self) -> float:
        """Area in square metres."""
        v = self.vertices[self.triangles]
        return float(0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum())


@dataclass(frozen=True)
class Building:
    """A building: a named group of faces (a top-level INSERT, or a layer)."""

    id: int
    name: str
    face_ids: tuple[int, ...]


@dataclass
class CityModel:
    """A city model: buildings and their planar faces.

    Attributes
    ----------
    buildings : list of Building
    faces : list of Face
    stats : dict
        What loading found and did (entity counts, dropped degenerate faces, units, ...).
    """

    buildings: list[Building]
    faces: list[Face]
    stats: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # The concatenated arrays are computed once per model (models are built once and not
    # mutated; every consumer -- z-buffer, matching, texturing -- asks for them) and returned as
    # read-only views so that a caller cannot corrupt the cache.

    def _cached(self, key: str, build):
        cache = self._cache
        if key not in cache:
            arrays = build()
            for a in arrays if isinstance(arrays, tuple) else (arrays,):
                a.flags.writeable = False
            cache[key] = arrays
        return cache[key]

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """All triangles as ``(T, 3, 3)`` model coordinates and their face ids ``(T,)`` (read-only)."""

        def build():
            if not self.faces:
                return np.zeros((0, 3, 3)), np.zeros(0, np.int32)
            tris = [f.vertices[f.triangles] for f in self.faces]
            ids = [np.full(len(f.triangles), f.id, np.int32) for f in self.faces]
            return np.concatenate(tris), np.concatenate(ids)

        return self._cached("triangles", build)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """All face boundary edges as ``(E, 2, 3)`` model coordinates and their face ids (read-only)."""

        def build():
            if not self.faces:
                return np.zeros((0, 2, 3)), np.zeros(0, np.int32)
            segs = [f.vertices[f.boundary] for f in self.faces]
            ids = [np.full(len(f.boundary), f.id, np.int32) for f in self.faces]
            return np.concatenate(segs), np.concatenate(ids)

        return self._cached("edges", build)

    def bounds(self) -> np.ndarray:
        """``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` of all vertices (read-only)."""

        def build():
            if not self.faces:
                return np.zeros((2, 3))
            v = np.concatenate([f.vertices for f in self.faces])
            return np.stack([v.min(axis=0), v.max(axis=0)])

        return self._cached("bounds", build)

    @property
    def triangle_count(self) -> int:
        return int(sum(len(f.triangles) for f in self.faces))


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
