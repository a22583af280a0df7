"""Scene simulator: ADS40-like image tiles of a city model, with exact ground truth.

Renders what an ADS40-class sensor sees of a city model under exactly the simplified camera of
CONVENTIONS.md section 2 (``u = u0 + f (X - Cx) / (Cz - Z)``, ``v = v0 + f (Cy - Y) / (Cz - Z)``),
so the matching, feature and texturing stages can be measured against known numbers.

Strip model. Focal length ``f = 9657 px`` (62.77 mm / 6.5 um) and a ground sample of 0.2 m put the
camera ``f * gsd = 1931.4 m`` above the ground. A tile of ``W x H`` pixels is a piece of a
12,000-pixel-wide strip; ``offset = (ox, oy)`` is how far (px) the tile's centre lies from the
nadir, so the true ``(u0, v0) = ((W - 1) / 2 - ox, (H - 1) / 2 - oy)``. At the nadir no vertical
wall shows; 4,000-6,000 px out, the facades facing the nadir show strongly (a 50 m tower leans
about 100 px at 4,000 px out).

Departure from the sensor: the real ADS40 is a pushbroom, perspective across the track and
parallel along it. Sideview (and the paper) match with the simplified frame camera, so the
simulator renders with exactly that camera in both directions; ``oy`` therefore also tilts the
view along the track.

What is rendered (all deterministic for a seed):

- A city model: either a procedural city (rectangular and L-shaped towers of 10-150 m in the lots
  of a street grid) or any :class:`~pipeline.model.CityModel` (e.g. a real LoD2 model), centred
  under the tile.
- Visibility by the z-buffer of :mod:`pipeline.zbuffer`; every pixel's surface point is the exact
  intersection of its ray with the face's plane (so textures do not inherit float32 depth error).
- Albedo: a deterministic function of (face id, face-local coordinates in metres) -- facades with a
  window grid and a per-building colour, roofs with their own texture and fixtures, and (face id
  ``-1``) the ground: asphalt streets with lane markings and crossings, sidewalks, lots of grass,
  paving or parking with stall lines, cars and trees. Cars, markings and fixtures are there to
  produce false lines and false parallelograms, as real clutter does.
- Shading: ambient + lambertian sun, with cast shadows from a shadow map (an orthographic z-buffer
  from the sun's direction). Departure from reality: cars and trees are painted on the ground
  plane (no parallax; they cast analytic shadows on the ground only), so they never occlude model
  faces and the face-id ground truth stays exact.
- Sensor: an optional supersampled render (box-filtered), a Gaussian PSF, then shot and read
  noise; quantised to 8-bit RGB and to 16-bit NIR, R, G, B (NIR high on vegetation).

Ground truth: the camera (``camera.json`` holds exactly the CONVENTIONS ``camera`` object), the
face-id buffer and depth, the per-pixel shading factor and material, every face's projected
outline with its visible pixel fraction, the projected quads of faces with enough visible area (for
parallelogram recall), and ``Scene.albedo(face_id, xyz)`` -- the true texture of every face, so
that texture mapping can be checked point by point (noise-free, PSF-free pixel value =
``albedo * shading``).

Command line::

    python -m pipeline.simulate --seed 1 --offset 3000,0 --size 1024x1024 --format png \
        --style 3dface --out DIR
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np

from .camera import SimpleCamera
from .errors import ModelError, ParameterError
from .model import CityModel, boundary_loops
from .params import effective_params, param, parse_params
from .zbuffer import ZBuffer, coverage_counts, rasterize_triangles, render_zbuffer

__all__ = [
    "CityParams",
    "SensorParams",
    "LightParams",
    "ClutterParams",
    "TruthParams",
    "FaceOutline",
    "TrueQuad",
    "Scene",
    "SceneTruth",
    "MATERIALS",
    "ADS40_FOCAL_PX",
    "StreetGrid",
    "street_grid",
    "procedural_city",
    "strip_camera",
    "simulate_scene",
    "write_scene",
    "read_truth",
    "main",
]

#: ADS40 focal length in pixels: 62.77 mm / 6.5 um.
ADS40_FOCAL_PX = 9657.0

#: Material codes of ``Scene.material`` (index = code).
MATERIALS = (
    "road", "marking", "sidewalk", "grass", "paving", "parking", "tree", "car",
    "facade", "window", "roof", "roof_fixture", "roof_tiles", "building_base",
)
_M = {name: i for i, name in enumerate(MATERIALS)}


# ============================================================================================
# Parameters
# ============================================================================================

@dataclass(frozen=True)
class CityParams:
    """Layout of the procedural city (street grid, lots, building sizes)."""

    block_m: float = param(64.0, "side of a city block between two streets (m)", gt=10)
    street_m: float = param(16.0, "street width kerb to kerb (m)", gt=4)
    sidewalk_m: float = param(3.0, "sidewalk width along every block edge (m)", ge=0)
    lots_per_side: int = param(2, "building lots along each side of a block", ge=1, le=8)
    setback_m: float = param(1.5, "minimum distance of a building from its lot's edge (m)", ge=0)
    min_height_m: float = param(10.0, "lowest building height (m)", gt=0)
    max_height_m: float = param(150.0, "highest building height (m)", gt=0)
    height_skew: float = param(
        2.2, "height = min + (max - min) * u**skew, u uniform: > 1 makes low buildings common",
        gt=0,
    )
    l_shape_fraction: float = param(0.4, "fraction of L-shaped footprints", ge=0, le=1)
    random_grid_angle: bool = param(
        True, "rotate the street grid by a random angle in [-45, 45) deg drawn from the seed"
    )
    grid_angle_deg: float = param(
        0.0, "street grid rotation (deg, counter-clockwise) when random_grid_angle is false",
        ge=-90, le=90,
    )

    def validate(self):
        if self.min_height_m > self.max_height_m:
            raise ParameterError("params.min_height_m must be <= params.max_height_m")
        if self.block_m <= 2 * self.sidewalk_m + 2 * self.setback_m + 2.0:
            raise ParameterError("params.block_m leaves no room for buildings")


@dataclass(frozen=True)
class SensorParams:
    """Camera geometry and image formation."""

    focal_px: float = param(ADS40_FOCAL_PX, "focal length alpha (px); ADS40: 62.77 mm / 6.5 um",
                            gt=0)
    gsd_m: float = param(0.2, "ground sample distance at the ground level (m/px)", gt=0)
    origin_x_m: float = param(
        1000.0, "model X of the ground point under the tile's centre (procedural city; a given "
        "model is centred there instead) (m)")
    origin_y_m: float = param(2000.0, "model Y of the ground point under the tile's centre (m)")
    supersample: int = param(
        1, "render at this many samples per pixel and axis and box-filter (anti-aliasing)",
        ge=1, le=4,
    )
    psf_sigma_px: float = param(0.6, "Gaussian point-spread function sigma (px); 0 = none", ge=0)
    read_noise_dn: float = param(1.2, "sensor read noise sigma (8-bit DN)", ge=0)
    shot_noise_gain: float = param(
        0.03, "shot noise variance per unit signal (8-bit DN): var = read^2 + gain * signal", ge=0
    )
    tiff_scale: float = param(
        16.0, "16-bit value per 8-bit DN in the 4-band TIFF (16 = 12-bit ADS40 radiometry)",
        gt=0, le=257,
    )


@dataclass(frozen=True)
class LightParams:
    """Sun, sky and shadows."""

    sun_azimuth_deg: float = param(210.0, "sun azimuth, clockwise from north (deg)",
                                   ge=-360, le=360)
    sun_elevation_deg: float = param(50.0, "sun elevation above the horizon (deg)", gt=1, le=90)
    ambient: float = param(0.35, "sky light: shading factor in full shadow", ge=0, le=1)
    sun_strength: float = param(0.85, "direct sun: shading added at normal incidence", ge=0, le=2)
    shadows: bool = param(True, "cast shadows (shadow map from the sun)")
    shadow_res_m: float = param(0.15, "shadow-map texel size (m); coarsened to fit shadow_max_px",
                                gt=0)
    shadow_max_px: int = param(4096, "largest shadow-map side (px)", ge=64, le=16384)
    shadow_bias_m: float = param(
        0.05, "depth bias against self-shadowing, plus 1.5 texels (m)", ge=0
    )


@dataclass(frozen=True)
class ClutterParams:
    """Facade, roof and ground detail: the true textures and the clutter."""

    curtain_wall_fraction: float = param(0.2, "fraction of glass curtain-wall buildings",
                                         ge=0, le=1)
    roof_fixture_probability: float = param(
        0.25, "probability of a rooftop box (HVAC, stair house) in each 7 m roof cell", ge=0, le=1
    )
    tree_spacing_m: float = param(9.0, "spacing of the tree lattice (m)", gt=7)
    tree_probability: float = param(
        0.5, "probability of a tree at a lattice slot on a sidewalk or grass", ge=0, le=1
    )
    tree_height_m: float = param(6.0, "crown height for tree shadows (m)", gt=0)
    car_probability: float = param(
        0.45, "probability of a car in a parking slot (driving lanes: a third of it)", ge=0, le=1
    )
    lane_markings: bool = param(True, "paint lane lines and pedestrian crossings")


@dataclass(frozen=True)
class TruthParams:
    """Which faces count as true parallelograms."""

    min_quad_px: int = param(150, "a true quad needs at least this many visible pixels", ge=0)
    min_quad_fraction: float = param(
        0.6, "... and at least this fraction of its whole projected area visible", ge=0, le=1
    )


_PARAM_CLASSES = (CityParams, SensorParams, LightParams, ClutterParams, TruthParams)


# ============================================================================================
# Deterministic hashing and value noise (the albedo is a pure function of its inputs)
# ============================================================================================

_U64 = np.uint64
_MUL1, _MUL2, _GOLD = _U64(0xBF58476D1CE4E5B9), _U64(0x94D049BB133111EB), _U64(0x9E3779B97F4A7C15)
_SALT = _U64(0x632BE59BD9B4E019)
_TO01 = 1.0 / (1 << 53)


def _mix_np(z):
    # splitmix64 finaliser; uint64 arithmetic wraps on purpose
    z = z ^ (z >> _U64(30))
    z = z * _MUL1
    z = z ^ (z >> _U64(27))
    z = z * _MUL2
    return z ^ (z >> _U64(31))


def _hash01_reference(key: int, *ints) -> np.ndarray:
    """Plain-numpy twin of :func:`_hash01` (for tests)."""
    with np.errstate(over="ignore"):
        h = np.asarray(_U64(key % (1 << 64)))
        for k in ints:
            k = np.asarray(k).astype(np.int64).astype(_U64)
            h = _mix_np(h ^ (k * _GOLD + _SALT))
        return (h >> _U64(11)).astype(np.float64) * _TO01


@numba.njit(cache=True, nogil=True)
def _mix_nb(z):
    z = z ^ (z >> np.uint64(30))
    z = z * np.uint64(0xBF58476D1CE4E5B9)
    z = z ^ (z >> np.uint64(27))
    z = z * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, nogil=True)
def _step_nb(h, k):
    return _mix_nb(h ^ (np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)
                        + np.uint64(0x632BE59BD9B4E019)))


@numba.njit(cache=True, nogil=True)
def _hash_kernel(key, cols):
    m, n = cols.shape
    out = np.empty(n)
    for i in range(n):
        h = key
        for j in range(m):
            h = _step_nb(h, cols[j, i])
        out[i] = np.float64(h >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return out


@numba.njit(cache=True, nogil=True)
def _vn(x, y, inv_cell, key):
    """Smooth value noise in [0, 1) at one point, lattice spacing ``1 / inv_cell``."""
    gx, gy = x * inv_cell, y * inv_cell
    fx0, fy0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - fx0, gy - fy0
    ix, iy = np.int64(fx0), np.int64(fy0)
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    h00 = _u01(_step_nb(_step_nb(key, ix), iy))
    h10 = _u01(_step_nb(_step_nb(key, ix + 1), iy))
    h01 = _u01(_step_nb(_step_nb(key, ix), iy + 1))
    h11 = _u01(_step_nb(_step_nb(key, ix + 1), iy + 1))
    top = h00 + sx * (h10 - h00)
    bot = h01 + sx * (h11 - h01)
    return top + sy * (bot - top)


@numba.njit(cache=True, nogil=True)
def _u01(h):
    return np.float64(h >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, nogil=True)
def _vnoise_kernel(x, y, inv_cell, key):
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = _vn(x[i], y[i], inv_cell, key)
    return out


def _hash01(key: int, *ints) -> np.ndarray:
    """Uniform [0, 1) numbers from a key and integer coordinates (arrays broadcast).

    A splitmix64 hash chain (numba kernel; :func:`_hash01_reference` is the numpy twin), so the
    albedo is a pure function of face id and face-local coordinates.
    """
    arrs = np.broadcast_arrays(*[np.asarray(k) for k in ints])
    shape = arrs[0].shape
    cols = np.empty((len(arrs), arrs[0].size), np.int64)
    for j, a in enumerate(arrs):
        cols[j] = a.ravel()  # float -> int64 truncation, like astype
    return _hash_kernel(_U64(key % (1 << 64)), cols).reshape(shape)


def _vnoise_reference(x, y, cell: float, key: int) -> np.ndarray:
    """Plain-numpy twin of :func:`_vnoise` (for tests)."""
    inv = 1.0 / cell
    gx, gy = np.asarray(x, float) * inv, np.asarray(y, float) * inv
    fx0, fy0 = np.floor(gx), np.floor(gy)
    fx, fy = gx - fx0, gy - fy0
    ix, iy = fx0.astype(np.int64), fy0.astype(np.int64)
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    h00 = _hash01_reference(key, ix, iy)
    h10 = _hash01_reference(key, ix + 1, iy)
    h01 = _hash01_reference(key, ix, iy + 1)
    h11 = _hash01_reference(key, ix + 1, iy + 1)
    top = h00 + sx * (h10 - h00)
    bot = h01 + sx * (h11 - h01)
    return top + sy * (bot - top)


def _vnoise(x, y, cell: float, key: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on a square lattice of ``cell`` metres (numba kernel)."""
    x = np.ascontiguousarray(x, np.float64)
    y = np.ascontiguousarray(y, np.float64)
    shape = np.broadcast_shapes(x.shape, y.shape)
    x, y = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
    return _vnoise_kernel(x, y, 1.0 / cell, _U64(key % (1 << 64))).reshape(shape)


# ============================================================================================
# Geometry helpers
# ============================================================================================

def _rot(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def _outer_ring(face) -> tuple[np.ndarray, int]:
    """The face's outer boundary ring ``(k, 3)`` (largest loop) and its number of loops."""
    loops = boundary_loops(face.boundary)
    if not loops:
        return face.vertices[np.unique(face.triangles)], 0
    areas = []
    for lp in loops:
        p = face.vertices[lp]
        areas.append(np.linalg.norm(np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)))
    return face.vertices[loops[int(np.argmax(areas))]], len(loops)


def _simplify_ring(ring: np.ndarray, sin_tol: float = 0.02) -> np.ndarray:
    """Drop duplicate and (nearly) collinear vertices of a 3-D ring."""
    ring = np.asarray(ring, float)
    while len(ring) > 3:
        a, b = ring - np.roll(ring, 1, axis=0), np.roll(ring, -1, axis=0) - ring
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        s = np.linalg.norm(np.cross(a, b), axis=1) / np.maximum(la * lb, 1e-300)
        bad = (la < 1e-6) | ((s < sin_tol) & (np.einsum("ij,ij->i", a, b) > 0))
        if not bad.any():
            break
        ring = np.delete(ring, np.flatnonzero(bad)[0], axis=0)  # one at a time: stays a ring
    return ring


# ============================================================================================
# Camera of the strip
# ============================================================================================

def strip_camera(size, offset, *, focal_px: float = ADS40_FOCAL_PX, gsd_m: float = 0.2,
                 ground_xy=(0.0, 0.0), ground_z: float = 0.0) -> SimpleCamera:
    """The true camera of a tile cut from a strip.

    Parameters
    ----------
    size : (W, H)
        Tile width and height (px).
    offset : (ox, oy)
        The tile centre's offset from the nadir (px): the nadir falls at
        ``(u0, v0) = ((W - 1) / 2 - ox, (H - 1) / 2 - oy)`` in the tile frame.
    focal_px, gsd_m : float
        Focal length (px) and ground sample at ``ground_z`` (m); ``Cz = ground_z + f * gsd``.
    ground_xy : (X, Y)
        The ground point (at ``ground_z``) seen at the tile's centre.

    Returns
    -------
    SimpleCamera
    """
    w, h = size
    ox, oy = offset
    height = focal_px * gsd_m
    cx = ground_xy[0] - ox * gsd_m  # the tile centre sees (Cx + ox * gsd, Cy - oy * gsd)
    cy = ground_xy[1] + oy * gsd_m
    return SimpleCamera(
        focal_px=float(focal_px),
        center=(float(cx), float(cy), float(ground_z + height)),
        u0=float((w - 1) / 2.0 - ox),
        v0=float((h - 1) / 2.0 - oy),
    )


def _tile_ground_footprint(camera: SimpleCamera, size, z: float) -> np.ndarray:
    w, h = size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return camera.unproject(corners, z)[:, :2]


# ============================================================================================
# Procedural city
# ============================================================================================

@dataclass(frozen=True)
class StreetGrid:
    """The street grid: grid coordinates ``q = R(-angle) (xy_local) + phase``.

    Blocks of ``block`` metres between streets of ``street`` metres (period ``block + street``;
    in grid coordinates the streets occupy ``[0, street)`` of every period), a sidewalk ring and
    ``lots x lots`` building lots per block. The local frame is the model frame minus the tile's
    ground centre.
    """

    angle: float
    phase: tuple[float, float]
    block: float
    street: float
    sidewalk: float
    lots: int

    @property
    def period(self) -> float:
        return self.block + self.street

    def to_grid(self, xy: np.ndarray) -> np.ndarray:
        return _rot(xy, -self.angle) + np.asarray(self.phase)

    def to_local(self, q: np.ndarray) -> np.ndarray:
        return _rot(q - np.asarray(self.phase), self.angle)


def street_grid(p: CityParams, rng: np.random.Generator) -> StreetGrid:
    """The street grid of a procedural city: rotation (random unless fixed) and phase."""
    angle = rng.uniform(-45.0, 45.0) if p.random_grid_angle else p.grid_angle_deg
    period = p.block_m + p.street_m
    phase = rng.uniform(0.0, period, 2)
    return StreetGrid(math.radians(angle), (float(phase[0]), float(phase[1])), p.block_m,
                      p.street_m, p.sidewalk_m, p.lots_per_side)


def procedural_city(
    rng: np.random.Generator,
    grid: StreetGrid,
    region: np.ndarray,
    n_buildings: int,
    params: CityParams,
    origin: np.ndarray,
) -> CityModel:
    """Towers in the lots of a street grid.

    Parameters
    ----------
    rng : Generator
    grid : StreetGrid
        The street grid (see :func:`street_grid`; local frame = model frame minus ``origin``).
    region : (k, 2) float
        Local ground points whose bounding box the buildings' lots should lie in.
    n_buildings : int
        How many buildings to place (lots are drawn without replacement; if the region holds fewer
        lots it is grown).
    params : CityParams
    origin : (3,) float
        Model coordinates of the local frame's origin (the tile's ground centre).

    Returns
    -------
    CityModel
        Prismatic buildings (flat roof, walls, ground polygon), rectangular or L-shaped.
    """
    from .model_build import model_from_buildings, prism_building

    period, lot = grid.period, (grid.block - 2 * grid.sidewalk) / grid.lots
    lo, hi = region.min(axis=0), region.max(axis=0)
    grow = 0.0
    for _ in range(64):
        box = np.array([[lo[0] - grow, lo[1] - grow], [hi[0] + grow, lo[1] - grow],
                        [hi[0] + grow, hi[1] + grow], [lo[0] - grow, hi[1] + grow]])
        q = grid.to_grid(box)
        ix = np.arange(math.floor(q[:, 0].min() / period) - 1,
                       math.floor(q[:, 0].max() / period) + 1)
        iy = np.arange(math.floor(q[:, 1].min() / period) - 1,
                       math.floor(q[:, 1].max() / period) + 1)
        li = np.arange(grid.lots)
        IX, IY, LI, LJ = (a.ravel() for a in np.meshgrid(ix, iy, li, li, indexing="ij"))
        # lot minimum corner in grid coordinates
        qx = IX * period + grid.street + grid.sidewalk + LI * lot
        qy = IY * period + grid.street + grid.sidewalk + LJ * lot
        centre = grid.to_local(np.column_stack([qx + lot / 2, qy + lot / 2]))
        inside = ((centre >= box[0]) & (centre <= box[2])).all(axis=1)
        if inside.sum() >= n_buildings or n_buildings == 0:
            break
        grow += lot
    cand = np.flatnonzero(inside)
    chosen = np.sort(rng.choice(cand, size=min(n_buildings, len(cand)), replace=False))
    specs = []
    usable = lot - 2 * params.setback_m
    for k, c in enumerate(chosen):
        w = usable * rng.uniform(0.55, 1.0)
        d = usable * rng.uniform(0.55, 1.0)
        x0 = qx[c] + params.setback_m + rng.uniform(0, usable - w)
        y0 = qy[c] + params.setback_m + rng.uniform(0, usable - d)
        rect = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + d], [x0, y0 + d]])
        fp = rect
        if rng.uniform() < params.l_shape_fraction:
            # cut a corner rectangle away: an L with both legs at least 40 % of the side
            cw, cd = w * rng.uniform(0.35, 0.6), d * rng.uniform(0.35, 0.6)
            corner = int(rng.integers(4))
            sx, sy = (1 if corner in (1, 2) else -1), (1 if corner in (2, 3) else -1)
            px, py = rect[corner]
            ax, ay = px - sx * cw, py - sy * cd
            pts = [tuple(p) for p in rect]
            # the corner's predecessor shares its x for even corners and its y for odd ones
            pts[corner:corner + 1] = [(px, ay), (ax, ay), (ax, py)] if corner % 2 == 0 else \
                [(ax, py), (ax, ay), (px, ay)]
            fp = np.array(pts)
        u = rng.uniform()
        span = params.max_height_m - params.min_height_m
        height = params.min_height_m + span * u ** params.height_skew
        world = grid.to_local(fp) + origin[:2]
        specs.append(prism_building(world, float(origin[2]), float(height), f"B{k:03d}"))
    model = model_from_buildings(specs)
    model.stats.update({"source": "simulate.procedural_city", "lots_available": int(len(cand))})
    return model


# ============================================================================================
# Appearance: true albedo (R, G, B, NIR) of every face and of the ground
# ============================================================================================

_FACADE_PALETTE = np.array([
    [205, 195, 172], [172, 170, 166], [150, 82, 64], [226, 224, 216], [124, 104, 88],
    [98, 106, 116], [188, 160, 120], [140, 150, 140],
], float)
_ROOF_PALETTE = np.array([  # R, G, B, NIR
    [150, 148, 142, 140], [84, 84, 88, 70], [202, 202, 196, 190], [66, 100, 52, 205],
    [120, 112, 100, 110], [176, 170, 156, 160],
], float)
_TILE_PALETTE = np.array([[152, 72, 52, 120], [96, 64, 54, 90], [86, 88, 94, 80]], float)
_CAR_PALETTE = np.array([
    [230, 230, 232], [30, 30, 34], [150, 152, 156], [160, 30, 30], [40, 60, 130], [200, 190, 170],
    [90, 94, 98], [60, 100, 70],
], float)

# Layout of the ground parameter vector handed to the numba kernels.
(_G_P, _G_W, _G_BLOCK, _G_SIDE, _G_LOTS, _G_COS, _G_SIN, _G_PHX, _G_PHY, _G_TREE_S, _G_TREE_P,
 _G_TREE_H, _G_CAR_P, _G_MARK, _G_FIXTURE) = range(15)
_ROAD, _MARKING, _SIDEWALK, _GRASS, _PAVING, _PARKING, _TREE, _CAR = range(8)
_FACADE, _WINDOW, _ROOF, _ROOF_FIXTURE = 8, 9, 10, 11
_CAR_SLOT_M = 6.5  # car slot length along a street lane (m)
_PARK_PERIOD_M = 16.0  # parking lot: 5 m stalls, 6 m aisle, 5 m stalls
_STALL_W_M = 2.5


@numba.njit(cache=True, nogil=True)
def _kf(key, off):
    return key + np.uint64(off)


@numba.njit(cache=True, nogil=True)
def _h2(key, a, b):
    return _u01(_step_nb(_step_nb(key, np.int64(a)), np.int64(b)))


@numba.njit(cache=True, nogil=True)
def _h3(key, a, b, c):
    return _u01(_step_nb(_step_nb(_step_nb(key, np.int64(a)), np.int64(b)), np.int64(c)))


@numba.njit(cache=True, nogil=True)
def _h4(key, a, b, c, d):
    h = _step_nb(_step_nb(key, np.int64(a)), np.int64(b))
    return _u01(_step_nb(_step_nb(h, np.int64(c)), np.int64(d)))


@numba.njit(cache=True, nogil=True)
def _fbm_nb(x, y, cell, key, octaves):
    out, amp, tot, inv = 0.0, 1.0, 0.0, 1.0 / cell
    for o in range(octaves):
        out += amp * _vn(x, y, inv, key + np.uint64(7919 * o))
        tot += amp
        amp *= 0.5
        inv *= 2.0
    return out / tot


@numba.njit(cache=True, nogil=True)
def _lot_at(ix, iy, gx, gy, gp, key):
    """Lot of a block point: (kind, li, lj, lot side)."""
    lots = gp[_G_LOTS]
    lot = (gp[_G_BLOCK] - 2 * gp[_G_SIDE]) / lots
    li = min(max(np.floor((gx - gp[_G_W] - gp[_G_SIDE]) / lot), 0.0), lots - 1)
    lj = min(max(np.floor((gy - gp[_G_W] - gp[_G_SIDE]) / lot), 0.0), lots - 1)
    h = _h4(_kf(key, 61), ix, iy, li, lj)
    kind = _GRASS if h < 0.4 else (_PAVING if h < 0.75 else _PARKING)
    return kind, li, lj, lot


@numba.njit(cache=True, nogil=True)
def _class_at(qx, qy, gp, key):
    """Ground class (road, sidewalk or the lot's kind) at a grid point."""
    P, W = gp[_G_P], gp[_G_W]
    ix, iy = np.floor(qx / P), np.floor(qy / P)
    gx, gy = qx - ix * P, qy - iy * P
    if gx < W or gy < W:
        return _ROAD
    if min(min(gx - W, P - gx), min(gy - W, P - gy)) < gp[_G_SIDE]:
        return _SIDEWALK
    return _lot_at(ix, iy, gx, gy, gp, key)[0]


@numba.njit(cache=True, nogil=True)
def _tree_at(qx, qy, gp, key):
    """Tree crown at a grid point: (inside, dx, dy, rho, kx, ky), offsets in crown radii."""
    S = gp[_G_TREE_S]
    kx, ky = np.floor(qx / S), np.floor(qy / S)
    rmax = min(3.2, S / 2 - 0.5)
    r = 1.8 + (rmax - 1.8) * _h2(_kf(key, 71), kx, ky)
    jit = S / 2 - rmax
    cx = (kx + 0.5) * S + jit * (2 * _h2(_kf(key, 73), kx, ky) - 1)
    cy = (ky + 0.5) * S + jit * (2 * _h2(_kf(key, 79), kx, ky) - 1)
    dx, dy = (qx - cx) / r, (qy - cy) / r
    if dx * dx + dy * dy > 1.3 or _h2(_kf(key, 83), kx, ky) >= gp[_G_TREE_P]:
        return False, dx, dy, 2.0, kx, ky
    cls = _class_at(cx, cy, gp, key)
    if cls != _SIDEWALK and cls != _GRASS:
        return False, dx, dy, 2.0, kx, ky
    # a lumpy crown outline: the radius wobbles with the angle
    wob = 1.0 + 0.12 * np.sin(5 * np.arctan2(dy, dx) + 6.28 * _h2(_kf(key, 89), kx, ky))
    rho = np.sqrt(dx * dx + dy * dy) / wob
    return rho < 1.0, dx, dy, rho, kx, ky


@numba.njit(cache=True, nogil=True)
def _car_window(rel, eta, half_w):
    return (((rel > 0.1) and (rel < 0.27)) or ((rel < -0.24) and (rel > -0.36))) and \
        abs(eta) < half_w


@numba.njit(cache=True, nogil=True)
def _car_at(qx, qy, gp, key, palette):
    """Car at a grid point: (inside, colour index, on a window)."""
    P, W = gp[_G_P], gp[_G_W]
    ix, iy = np.floor(qx / P), np.floor(qy / P)
    gx, gy = qx - ix * P, qy - iy * P
    sx, sy = gx < W, gy < W
    pc = gp[_G_CAR_P]
    npal = palette.shape[0]
    if sx != sy:  # a street segment (not a crossing): four lanes, slots along them
        along = 1 if sx else 0
        a, bq = (gx, gy) if sx else (gy, gx)
        cell, cell2 = (ix, iy) if sx else (iy, ix)
        lane_w = W / 4
        lane = np.floor(a / lane_w)
        ks = np.floor(bq / _CAR_SLOT_M)
        h = _step_nb(_step_nb(_step_nb(key, np.int64(lane)), np.int64(ks)), np.int64(cell))
        h = _step_nb(_step_nb(h, np.int64(cell2)), np.int64(along))
        h1 = _u01(_step_nb(h, 101))
        h2 = _u01(_step_nb(h, 103))
        h3 = _u01(_step_nb(h, 107))
        prob = pc if (lane == 0 or lane == 3) else pc / 3  # parking lanes are fuller
        if h1 >= prob or bq <= W + 5.0 or bq >= P - 5.0:
            return False, 0, False
        length = 4.0 + 0.9 * h2
        xi = bq - (ks + 0.5) * _CAR_SLOT_M - 0.6 * (2 * h3 - 1)
        eta = a - (lane + 0.5) * lane_w - 0.25 * (2 * h2 - 1)
        if abs(xi) >= length / 2 or abs(eta) >= 0.9:
            return False, 0, False
        sgn = (1.0 if h3 < 0.5 else -1.0) * (1.0 if lane < 2 else -1.0)
        return True, int(h1 * 997) % npal, _car_window(sgn * xi / length, eta, 0.75)
    if sx or sy:
        return False, 0, False
    kind, li, lj, lot = _lot_at(ix, iy, gx, gy, gp, key)
    if kind != _PARKING:
        return False, 0, False
    lx = gx - W - gp[_G_SIDE] - li * lot
    ly = gy - W - gp[_G_SIDE] - lj * lot
    sxi, syi = np.floor(lx / _STALL_W_M), np.floor(ly / _PARK_PERIOD_M)
    yy = ly - syi * _PARK_PERIOD_M
    rowi = 0 if yy < 5.0 else (1 if yy >= 11.0 else -1)
    if rowi < 0 or lx <= 0.5 or lx >= lot - 0.5 or ly >= lot - 0.5:
        return False, 0, False
    h = _step_nb(_step_nb(_step_nb(key, np.int64(sxi)), np.int64(syi)), np.int64(rowi))
    h = _step_nb(_step_nb(_step_nb(h, np.int64(ix)), np.int64(iy)), np.int64(li))
    h = _step_nb(h, np.int64(lj))
    h1 = _u01(_step_nb(h, 109))
    h2 = _u01(_step_nb(h, 113))
    if h1 >= pc * 1.3:
        return False, 0, False
    xi = yy - (2.5 if rowi == 0 else 13.5)
    eta = lx - (sxi + 0.5) * _STALL_W_M
    length = 4.0 + 0.8 * h2
    if abs(xi) >= length / 2 or abs(eta) >= 0.88:
        return False, 0, False
    rel = (-1.0 if rowi == 0 else 1.0) * xi / length
    return True, int(h1 * 991) % npal, _car_window(rel, eta, 0.72)


@numba.njit(cache=True, nogil=True)
def _ground_kernel(p, idx, gp, key, palette, out, mat, extra):
    """Ground albedo (R, G, B, NIR), material and tree pseudo-normal at local ground points
    ``p[idx]``, written to row ``idx`` of the outputs."""
    c, s = gp[_G_COS], gp[_G_SIN]
    P, W, side = gp[_G_P], gp[_G_W], gp[_G_SIDE]
    marks = gp[_G_MARK] > 0
    for j in range(idx.shape[0]):
        i = idx[j]
        qx = c * p[i, 0] + s * p[i, 1] + gp[_G_PHX]
        qy = -s * p[i, 0] + c * p[i, 1] + gp[_G_PHY]
        cls = _class_at(qx, qy, gp, key)
        if cls == _ROAD:  # asphalt: dark, grainy, patched
            v = 72 + 26 * _fbm_nb(qx, qy, 3.0, _kf(key, 131), 3) + \
                10 * (_h2(_kf(key, 137), np.floor(qx / 0.2), np.floor(qy / 0.2)) - 0.5)
            r, g, b, n = v, v, v + 3, v * 0.8
        elif cls == _SIDEWALK:  # concrete slabs with joints
            j = (qx % 1.5) < 0.05 or (qy % 1.5) < 0.05
            v = (165 + 14 * _vn(qx, qy, 0.5, _kf(key, 139))) * (0.8 if j else 1.0)
            r, g, b, n = v, v * 0.98, v * 0.92, v * 0.85
        elif cls == _GRASS:
            gn = _fbm_nb(qx, qy, 2.5, _kf(key, 149), 2)
            r, g, b, n = 58 + 30 * gn, 96 + 34 * gn, 44 + 18 * gn, 190 + 40 * gn
        else:  # paving, or the darker asphalt of a parking lot
            v = 128 + 18 * _fbm_nb(qx, qy, 4.0, _kf(key, 151), 2)
            if cls == _PARKING:
                v *= 0.72
            r, g, b, n = v, v * 0.99, v * 0.95, v * 0.9
        m = cls
        if marks:
            ix, iy = np.floor(qx / P), np.floor(qy / P)
            gx, gy = qx - ix * P, qy - iy * P
            sx, sy = gx < W, gy < W
            paint = False
            if sx != sy:
                a, bq = (gx, gy) if sx else (gy, gx)
                cross = (W + 0.8 < bq < W + 3.8) or (P - 3.8 < bq < P - 0.8)
                mid = W + 4.6 < bq < P - 4.6
                dash = abs(a - W / 2) < 0.08 and (bq % 6.0) < 3.0
                lines = abs(a - W / 4) < 0.07 or abs(a - 3 * W / 4) < 0.07
                zebra = cross and (a % 1.0) < 0.5 and 0.5 < a < W - 0.5
                stop = (abs(bq - (W + 4.4)) < 0.2 or abs(bq - (P - 4.4)) < 0.2) and \
                    0.5 < a < W - 0.5
                paint = ((dash or lines) and mid) or zebra or stop
            elif cls == _PARKING:
                kind, li, lj, lot = _lot_at(ix, iy, gx, gy, gp, key)
                lx = gx - W - side - li * lot
                ly = gy - W - side - lj * lot
                yy = ly % _PARK_PERIOD_M
                paint = (yy < 5.0 or yy >= 11.0) and (lx % _STALL_W_M) < 0.12 and ly < lot - 0.5
            if paint:
                v = 205 + 20 * _vn(qx, qy, 1.25, _kf(key, 157))
                r, g, b, n = v, v, v * 0.97, v * 0.9
                m = _MARKING
        is_car, ci, win = _car_at(qx, qy, gp, key, palette)
        if is_car:
            if win:
                r, g, b = 28.0, 32.0, 38.0
            else:
                f = 0.95 + 0.1 * _vn(qx, qy, 2.0, _kf(key, 163))
                r, g, b = palette[ci, 0] * f, palette[ci, 1] * f, palette[ci, 2] * f
            n = (r + g + b) / 3 * 0.9
            m = _CAR
        tree, dx, dy, rho, kx, ky = _tree_at(qx, qy, gp, key)
        if tree:
            tn = _fbm_nb(qx, qy, 0.9, _kf(key, 167), 2) * (1.0 - 0.35 * rho * rho)
            tint = _h2(_kf(key, 173), kx, ky)
            r, g, b, n = 34 + 40 * tn + 10 * tint, 70 + 56 * tn + 8 * tint, 30 + 24 * tn, \
                175 + 70 * tn
            m = _TREE
            # pseudo-normal of a spherical crown, grid frame -> local frame
            ex, ey = 0.85 * dx, 0.85 * dy
            extra[i, 0] = c * ex - s * ey
            extra[i, 1] = s * ex + c * ey
            extra[i, 2] = np.sqrt(min(max(1.0 - ex * ex - ey * ey, 0.05), 1.0))
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = r, g, b, n
        mat[i] = m


@numba.njit(cache=True, nogil=True)
def _clutter_lit_kernel(x, y, hx, hy, gp, key, palette, out):
    """1 where a ground point sees the sun past cars and trees, 0 in their shadow."""
    c, s = gp[_G_COS], gp[_G_SIN]
    th = gp[_G_TREE_H]
    for i in range(x.shape[0]):
        lit = 1.0
        # march toward the sun: the shadow of something h metres up lies h * (hx, hy) away
        for hgt in (0.6, 1.3, 0.7 * th, th):
            px, py = x[i] + hgt * hx, y[i] + hgt * hy
            qx = c * px + s * py + gp[_G_PHX]
            qy = -s * px + c * py + gp[_G_PHY]
            if hgt < 2.0:
                if _car_at(qx, qy, gp, key, palette)[0]:
                    lit = 0.0
                    break
            elif _tree_at(qx, qy, gp, key)[0]:
                lit = 0.0
                break
        out[i] = lit


@numba.njit(cache=True, nogil=True)
def _wall_kernel(ff, s, t, f_building, f_len, f_top, b_facade, b_curtain, b_floor, b_bay,
                 b_winw, b_winh, key, out, mat):
    """Facades: per-building colour, slab lines, a window grid per floor (t = height above the
    building's base, so floors line up round the building)."""
    for i in range(ff.shape[0]):
        f = ff[i]
        b = f_building[f]
        si, ti = s[i], t[i]
        tex = 0.93 + 0.14 * _vn(si, ti, 1.0 / 1.7, _kf(key, 11))
        r, g, bl = b_facade[b, 0] * tex, b_facade[b, 1] * tex, b_facade[b, 2] * tex
        fh, bay, length = b_floor[b], b_bay[b], f_len[f]
        nbays = max(np.floor(length / bay), 1.0)
        margin = (length - nbays * bay) / 2
        sb = (si - margin) / bay
        ci = np.floor(sb)
        fs = sb - ci
        tb = ti / fh
        ri = np.floor(tb)
        ft = tb - ri
        ground_floor = ri < 1
        in_col = 0 <= ci < nbays and abs(fs - 0.5) < b_winw[b] / 2
        if ground_floor:
            in_row = 0.12 < ft < 0.82  # shop fronts
        else:
            in_row = abs(ft - 0.55) < b_winh[b] / 2
        below_top = ti < f_top[f] - (0.3 if b_curtain[b] else 0.9)  # parapet
        if ft < 0.05 and not ground_floor and below_top:  # floor slab line
            r, g, bl = r * 0.82, g * 0.82, bl * 0.82
        n = (r + g + bl) / 3 * 0.85 + (30.0 if b_facade[b, 0] > b_facade[b, 2] + 40 else 0.0)
        m = _FACADE
        if in_col and in_row and below_top and ti > 0.1:
            hw = _h3(_kf(key, 23), f, ri, ci)
            if hw > 0.82:  # reflects the sky
                r, g, bl = 112 + 20 * hw, 130 + 20 * hw, 152 + 20 * hw
            else:
                r, g, bl = 36 + 30 * hw, 46 + 34 * hw, 60 + 40 * hw
            n = 24 + 20 * hw
            m = _WINDOW
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = r, g, bl, n
        mat[i] = m


@numba.njit(cache=True, nogil=True)
def _roof_kernel(ff, s, t, px, py, f_building, ring_off, ring_xy, b_roof, fixture_p, key,
                 out, mat):
    """Flat roofs: gravel/membrane/green per building, a lighter parapet along the outline, and
    rooftop boxes on a 7 m lattice of face-local coordinates."""
    cell = 7.0
    for i in range(ff.shape[0]):
        f = ff[i]
        b = f_building[f]
        si, ti = s[i], t[i]
        tex = 0.86 + 0.2 * _fbm_nb(si, ti, 1.6, _kf(key, 31), 2) + \
            0.08 * (_h2(_kf(key, 37), np.floor(si / 0.3), np.floor(ti / 0.3)) - 0.5)
        r, g, bl, n = b_roof[b, 0] * tex, b_roof[b, 1] * tex, b_roof[b, 2] * tex, b_roof[b, 3] * tex
        m = _ROOF
        # distance to the outline (parapet band)
        d2 = np.inf
        k0, k1 = ring_off[f], ring_off[f + 1]
        for k in range(k0, k1):
            kn = k + 1 if k + 1 < k1 else k0
            ax, ay = ring_xy[k, 0], ring_xy[k, 1]
            ex, ey = ring_xy[kn, 0] - ax, ring_xy[kn, 1] - ay
            ll = ex * ex + ey * ey
            u = 0.0 if ll <= 0 else min(max(((px[i] - ax) * ex + (py[i] - ay) * ey) / ll, 0.0), 1.0)
            dx, dy = px[i] - ax - u * ex, py[i] - ay - u * ey
            d2 = min(d2, dx * dx + dy * dy)
        if d2 < 0.25:
            r, g, bl = (min(r * 1.18 + 12, 250.0), min(g * 1.18 + 12, 250.0),
                        min(bl * 1.18 + 12, 250.0))
        cs, ct = np.floor(si / cell), np.floor(ti / cell)
        h1 = _h3(_kf(key, 41), f, cs, ct)
        if h1 < fixture_p:
            h2 = _h3(_kf(key, 43), f, cs, ct)
            h3 = _h3(_kf(key, 47), f, cs, ct)
            if abs(si - cs * cell - cell / 2) < (1.5 + 2.0 * h2) / 2 and \
                    abs(ti - ct * cell - cell / 2) < (1.5 + 2.0 * h3) / 2:
                v = 0.9 + 0.15 * h2
                r, g, bl, n = 205 * v, 204 * v, 198 * v, 185 * v
                m = _ROOF_FIXTURE
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = r, g, bl, n
        mat[i] = m


@numba.njit(cache=True, nogil=True)
def _pcf_kernel(x, y, d, fid, map_depth, map_id, bias, out):
    """Fraction of direct sun from a shadow map, 2 x 2 percentage-closer filtering.

    A sample counts as lit when the map shows the point's own face there (a plane cannot shadow
    itself: no acne) or when the point is not deeper than the map plus the bias.
    """
    h, w = map_depth.shape
    for i in range(x.shape[0]):
        x0, y0 = np.floor(x[i]), np.floor(y[i])
        fx, fy = x[i] - x0, y[i] - y0
        xi0, yi0 = np.int64(x0), np.int64(y0)
        acc = 0.0
        for dy in range(2):
            for dx in range(2):
                wt = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
                xi, yi = xi0 + dx, yi0 + dy
                if xi < 0 or xi >= w or yi < 0 or yi >= h:
                    acc += wt
                elif map_id[yi, xi] == fid[i] or d[i] <= map_depth[yi, xi] + bias:
                    acc += wt
        out[i] = acc


class _Appearance:
    """Per-building styles, per-face local frames, and the albedo function they define."""

    def __init__(self, model: CityModel, origin: np.ndarray, grid: StreetGrid, key: int,
                 rng: np.random.Generator, clutter: ClutterParams):
        self.origin = np.asarray(origin, float)
        self.grid, self.clutter = grid, clutter
        self.key = _U64(int(key) % (1 << 64))
        nf, nb = len(model.faces), len(model.buildings)
        # --- per building style (drawn from the seed) ---
        self.b_facade = _FACADE_PALETTE[rng.integers(len(_FACADE_PALETTE), size=nb)] + \
            rng.uniform(-12, 12, (nb, 3))
        self.b_curtain = rng.uniform(size=nb) < clutter.curtain_wall_fraction
        self.b_floor = rng.uniform(3.0, 4.2, nb)
        self.b_bay = rng.uniform(2.4, 3.8, nb)
        self.b_winw = np.where(self.b_curtain, 0.9, rng.uniform(0.4, 0.72, nb))
        self.b_winh = np.where(self.b_curtain, 0.84, rng.uniform(0.45, 0.68, nb))
        self.b_roof = _ROOF_PALETTE[rng.integers(len(_ROOF_PALETTE), size=nb)] + \
            np.column_stack([rng.uniform(-10, 10, (nb, 1)).repeat(3, 1), np.zeros(nb)])
        self.b_tiles = _TILE_PALETTE[rng.integers(len(_TILE_PALETTE), size=nb)]
        zb = np.zeros(nb)
        for b in model.buildings:
            if b.face_ids:
                zb[b.id] = min(model.faces[i].vertices[:, 2].min() for i in b.face_ids) - origin[2]
        self.b_base = zb
        # --- per face frame: s along e_u, t along e_v (metres, face-local) ---
        self.f_building = np.array([f.building for f in model.faces], np.int64).reshape(nf)
        self.f_kind = np.array([{"roof": 0, "wall": 1, "ground": 2}.get(f.kind, 0)
                                for f in model.faces], np.int64).reshape(nf)
        self.f_normal = np.zeros((nf, 3))
        self.f_eu, self.f_ev = np.zeros((nf, 3)), np.zeros((nf, 3))
        self.f_s0, self.f_t0 = np.zeros(nf), np.zeros(nf)
        self.f_len, self.f_top = np.zeros(nf), np.zeros(nf)
        self.f_flat = np.zeros(nf, bool)
        rings = []
        z = np.array([0.0, 0.0, 1.0])
        for f in model.faces:
            n = np.asarray(f.normal, float)
            n = n / max(np.linalg.norm(n), 1e-300)
            v = f.vertices - self.origin
            ring = _outer_ring(f)[0] - self.origin
            if abs(n[2]) > 0.97:  # horizontal: align the texture with the longest outline edge
                e = np.roll(ring, -1, axis=0) - ring
                e[:, 2] = 0
                eu = e[np.argmax(np.linalg.norm(e, axis=1))]
                eu = eu / max(np.linalg.norm(eu), 1e-300)
                ev = np.cross(z, eu)
                self.f_flat[f.id] = True
            else:  # walls and sloped roofs: s horizontal, t up the face
                eu = np.cross(z, n)
                eu /= max(np.linalg.norm(eu), 1e-300)
                ev = np.cross(n, eu)
                if ev[2] < 0:
                    ev = -ev
            s, t = v @ eu, v @ ev
            self.f_normal[f.id], self.f_eu[f.id], self.f_ev[f.id] = n, eu, ev
            self.f_s0[f.id], self.f_t0[f.id] = s.min(), t.min()
            self.f_len[f.id] = s.max() - s.min()
            self.f_top[f.id] = v[:, 2].max() - self.b_base[f.building]
            rings.append(ring[:, :2])
        self.ring_off = np.concatenate([[0], np.cumsum([len(r) for r in rings])]).astype(np.int64)
        self.ring_xy = np.ascontiguousarray(np.concatenate(rings) if rings else np.zeros((0, 2)))
        # plane constants n . p = c (local frame) for ray casting
        self.f_c = np.array([self.f_normal[f.id] @ (f.vertices[0] - self.origin)
                             for f in model.faces]).reshape(nf)
        g = grid
        self.gp = np.array([
            g.period, g.street, g.block, g.sidewalk, g.lots, math.cos(g.angle), math.sin(g.angle),
            g.phase[0], g.phase[1], clutter.tree_spacing_m, clutter.tree_probability,
            clutter.tree_height_m, clutter.car_probability, float(clutter.lane_markings),
            clutter.roof_fixture_probability,
        ], float)

    # ---------------------------------------------------------------- face-local coordinates
    def local_coords(self, fid: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Face-local (s, t) in metres of local-frame points ``p`` on faces ``fid`` (>= 0)."""
        s = np.einsum("ij,ij->i", p, self.f_eu[fid]) - self.f_s0[fid]
        t = np.einsum("ij,ij->i", p, self.f_ev[fid]) - self.f_t0[fid]
        return np.column_stack([s, t])

    # ---------------------------------------------------------------- albedo
    def albedo4(self, fid: np.ndarray, p: np.ndarray):
        """R, G, B, NIR albedo (0..255), material code and tree pseudo-normal (0 = none) of
        local-frame points ``p`` on faces ``fid`` (-1 = the ground)."""
        n = len(p)
        out = np.zeros((n, 4))
        mat = np.zeros(n, np.uint8)
        extra = np.zeros((n, 3))
        g = np.flatnonzero(fid < 0)
        if len(g):
            _ground_kernel(np.ascontiguousarray(p, np.float64), g, self.gp, self.key,
                           _CAR_PALETTE, out, mat, extra)
        idx = np.flatnonzero(fid >= 0)
        if len(idx):
            ff = fid[idx]
            kind, flat = self.f_kind[ff], self.f_flat[ff]
            st = self.local_coords(ff, p[idx])
            for sel, fn in ((kind == 1, self._wall), ((kind == 0) & flat, self._roof),
                            ((kind == 0) & ~flat, self._tiles), (kind == 2, self._base)):
                if sel.any():
                    o, m = fn(ff[sel], st[sel], p[idx[sel]])
                    out[idx[sel]], mat[idx[sel]] = o, m
        return out, mat, extra

    def _wall(self, ff, st, p):
        o, m = np.empty((len(ff), 4)), np.empty(len(ff), np.uint8)
        t = p[:, 2] - self.b_base[self.f_building[ff]]
        _wall_kernel(ff, np.ascontiguousarray(st[:, 0]), t, self.f_building, self.f_len,
                     self.f_top, self.b_facade, self.b_curtain, self.b_floor, self.b_bay,
                     self.b_winw, self.b_winh, self.key, o, m)
        return o, m

    def _roof(self, ff, st, p):
        o, m = np.empty((len(ff), 4)), np.empty(len(ff), np.uint8)
        _roof_kernel(ff, np.ascontiguousarray(st[:, 0]), np.ascontiguousarray(st[:, 1]),
                     np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]),
                     self.f_building, self.ring_off, self.ring_xy, self.b_roof,
                     self.clutter.roof_fixture_probability, self.key, o, m)
        return o, m

    def _tiles(self, ff, st, p):
        b = self.f_building[ff]
        s, t = st[:, 0], st[:, 1]
        row = np.mod(t, 0.34) < 0.06
        tex = (0.9 + 0.15 * _vnoise(s, t, 2.5, int(self.key) + 53)) * np.where(row, 0.78, 1.0)
        return self.b_tiles[b] * tex[:, None], np.full(len(ff), _M["roof_tiles"], np.uint8)

    def _base(self, ff, st, p):
        return np.tile([120.0, 118.0, 112.0, 110.0], (len(ff), 1)), \
            np.full(len(ff), _M["building_base"], np.uint8)

    def clutter_lit(self, xy, sun):
        """1 where local ground points see the sun past cars and trees, 0 in their shadow."""
        out = np.empty(len(xy))
        hx, hy = sun[0] / max(sun[2], 1e-6), sun[1] / max(sun[2], 1e-6)
        _clutter_lit_kernel(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                            hx, hy, self.gp, self.key, _CAR_PALETTE, out)
        return out


# ============================================================================================
# Shadow map
# ============================================================================================

@dataclass(frozen=True)
class _ShadowMap:
    """Orthographic z-buffer from the sun: light-space (a, b) on e1, e2, depth = -p . sun."""

    sun: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    a0: float
    b0: float
    res: float
    bias: float
    zbuf: ZBuffer

    def coords(self, p):
        x = (p @ self.e1 - self.a0) / self.res
        y = (p @ self.e2 - self.b0) / self.res
        return x, y, -(p @ self.sun)

    def lit(self, p: np.ndarray, fid: np.ndarray) -> np.ndarray:
        """Fraction 0..1 of direct sun at local points on faces ``fid`` (-1 = ground); 2x2 PCF."""
        x, y, d = self.coords(p)
        out = np.empty(len(p))
        _pcf_kernel(np.ascontiguousarray(x), np.ascontiguousarray(y), np.ascontiguousarray(d),
                    np.ascontiguousarray(fid, np.int64), self.zbuf.depth, self.zbuf.face_id,
                    float(self.bias), out)
        return out


def _sun_vector(lp: LightParams) -> np.ndarray:
    az, el = math.radians(lp.sun_azimuth_deg), math.radians(lp.sun_elevation_deg)
    return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


def _shadow_map(model: CityModel, origin, sun, extent_pts, lp: LightParams) -> _ShadowMap:
    e1 = np.cross([0.0, 0.0, 1.0], sun)
    if np.linalg.norm(e1) < 1e-9:  # sun at the zenith
        e1 = np.array([1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(sun, e1)
    a, b = extent_pts @ e1, extent_pts @ e2
    res = lp.shadow_res_m
    span = max(a.max() - a.min(), b.max() - b.min())
    res = max(res, span / (lp.shadow_max_px - 3))
    a0, b0 = a.min() - res, b.min() - res
    w = int(math.ceil((a.max() - a0) / res)) + 2
    h = int(math.ceil((b.max() - b0) / res)) + 2
    tris, ids = model.triangles()
    p = tris.reshape(-1, 3) - origin
    uv = np.column_stack([(p @ e1 - a0) / res, (p @ e2 - b0) / res]).reshape(-1, 3, 2)
    dep = -(p @ sun).reshape(-1, 3)
    zb = rasterize_triangles(uv, dep, ids, (h, w), perspective=False)
    return _ShadowMap(sun, e1, e2, a0, b0, res, lp.shadow_bias_m + 1.5 * res, zb)


# ============================================================================================
# Scene
# ============================================================================================

@dataclass(frozen=True)
class FaceOutline:
    """A face as the image shows it.

    Attributes
    ----------
    face, building : int
        Face id and building id in the scene's model.
    kind : str
        ``"roof"``, ``"wall"`` or ``"ground"``.
    polygon : (k, 2) float64
        The face's outer boundary projected into the tile (may extend beyond the tile).
    visible_px : int
        Pixels where the face is the nearest surface (from the face-id buffer).
    in_tile_px : int
        Pixels of the tile the face would cover if nothing occluded it.
    projected_area_px : float
        Area of the whole projected face (px^2), inside the tile or not.
    visible_fraction : float
        ``visible_px / in_tile_px`` (0 when the face is outside the tile): how much of what falls
        in the tile is seen (the texture stage's ``visible_fraction``).
    """

    face: int
    building: int
    kind: str
    polygon: np.ndarray
    visible_px: int
    in_tile_px: int
    projected_area_px: float
    visible_fraction: float

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["polygon"] = self.polygon.tolist()
        return d


@dataclass(frozen=True)
class TrueQuad:
    """A face whose outline is a quadrilateral and that the image shows well enough to count in
    parallelogram recall (``visible_px >= min_quad_px`` and
    ``visible_px / projected_area_px >= min_quad_fraction``)."""

    face: int
    kind: str
    vertices: np.ndarray  # (4, 2) projected corners, in ring order
    visible_px: int
    visible_share: float  # visible_px / projected_area_px

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["vertices"] = self.vertices.tolist()
        return d


@dataclass
class Scene:
    """A simulated tile with its ground truth (see the module docstring).

    Attributes
    ----------
    seed : int
    size : (W, H)
    offset : (ox, oy)
        The tile centre's offset from the nadir (px).
    image_rgb : (H, W, 3) uint8
    image_4band : (H, W, 4) uint16
        NIR, R, G, B.
    camera : SimpleCamera
        The true camera (``u0, v0`` = where the nadir falls in the tile frame).
    model : CityModel
        The model, in the frame the camera refers to (a given model is used unchanged).
    zbuffer : ZBuffer
        Face ids (of ``model``) and depths at the tile's pixel centres.
    shading : (H, W) float32
        The shading factor that multiplied the albedo at each pixel centre (before PSF/noise;
        with ``supersample > 1`` the image averages sub-pixel samples, the truth buffers are
        taken at the pixel centres).
    material : (H, W) uint8
        Material code (:data:`MATERIALS`) at each pixel centre.
    outlines : list of FaceOutline
        One per face of the model.
    quads : list of TrueQuad
    albedo : callable
        ``albedo(face_id, xyz (N, 3)) -> (N, 3)`` float RGB 0..255, the true texture of a face
        (``face_id = -1``: the ground) at model points.
    albedo4 : callable
        The same with a fourth column, NIR.
    shading_at : callable
        ``shading_at(face_id, xyz) -> (N,)``: the shading factor used at model points (sun,
        sky, cast shadows by the model, and on the ground the clutter's shadows). A face is lit
        on the side that faces the camera (the side the image shows), whatever the winding of
        the source model; for a face the camera sees from behind that is its inner side.
    face_local : callable
        ``face_local(face_id, xyz) -> (N, 2)``: the face-local (s, t) metres the albedo uses.
    sun : (3,) float
        Unit vector towards the sun.
    params : dict
        Every effective parameter.
    timings_ms : dict
    """

    seed: int
    size: tuple[int, int]
    offset: tuple[float, float]
    image_rgb: np.ndarray
    image_4band: np.ndarray
    camera: SimpleCamera
    model: CityModel
    zbuffer: ZBuffer
    shading: np.ndarray
    material: np.ndarray
    outlines: list[FaceOutline]
    quads: list[TrueQuad]
    albedo: Callable[[Any, np.ndarray], np.ndarray]
    albedo4: Callable[[Any, np.ndarray], np.ndarray]
    shading_at: Callable[[Any, np.ndarray], np.ndarray]
    face_local: Callable[[Any, np.ndarray], np.ndarray]
    sun: np.ndarray
    params: dict
    timings_ms: dict = field(default_factory=dict)

    @property
    def u0(self) -> float:
        return self.camera.u0

    @property
    def v0(self) -> float:
        return self.camera.v0

    def camera_json(self) -> dict:
        """Exactly the CONVENTIONS ``camera`` object: focal_px, center, u0, v0."""
        c = self.camera
        return {"focal_px": c.focal_px, "center": list(c.center), "u0": c.u0, "v0": c.v0}


@numba.njit(cache=True, nogil=True)
def _surface_kernel(face_id, depth, u0, v0, f, c, normals, fc, ground_t, p, r):
    """Local surface point and ray direction of every pixel centre.

    The point is the exact intersection of the pixel's ray with its face's plane (the float32
    z-buffer depth is only the fallback for grazing rays), or with the ground plane.
    """
    h, w = face_id.shape
    for y in range(h):
        ry = -(y - v0) / f
        for x in range(w):
            i = y * w + x
            rx = (x - u0) / f
            t = ground_t
            k = face_id[y, x]
            if k >= 0:
                zd = np.float64(depth[y, x])
                t = zd
                den = normals[k, 0] * rx + normals[k, 1] * ry - normals[k, 2]
                if abs(den) >= 1e-9:
                    tp = (fc[k] - (normals[k, 0] * c[0] + normals[k, 1] * c[1]
                                   + normals[k, 2] * c[2])) / den
                    if np.isfinite(tp) and abs(tp - zd) <= 1e-3 * zd + 0.05:
                        t = tp
            r[i, 0], r[i, 1], r[i, 2] = rx, ry, -1.0
            p[i, 0], p[i, 1], p[i, 2] = c[0] + t * rx, c[1] + t * ry, c[2] - t


@numba.njit(cache=True, nogil=True)
def _lambert_kernel(fid, normals, extra, view, sun, out):
    """max(0, n . sun) with n the normal of the side facing the camera (or a tree's
    pseudo-normal, or up on the ground)."""
    for i in range(fid.shape[0]):
        k = fid[i]
        if extra[i, 0] != 0.0 or extra[i, 1] != 0.0 or extra[i, 2] != 0.0:
            nx, ny, nz = extra[i, 0], extra[i, 1], extra[i, 2]
        elif k < 0:
            nx, ny, nz = 0.0, 0.0, 1.0
        else:
            nx, ny, nz = normals[k, 0], normals[k, 1], normals[k, 2]
            if nx * view[i, 0] + ny * view[i, 1] + nz * view[i, 2] > 0:  # seen from behind
                nx, ny, nz = -nx, -ny, -nz
        out[i] = max(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])


class _Renderer:
    """Shared per-pixel machinery for the image pass and the truth pass."""

    def __init__(self, model, app: _Appearance, smap: _ShadowMap | None, sun, lp: LightParams,
                 origin):
        self.model, self.app, self.smap, self.sun, self.lp = model, app, smap, sun, lp
        self.origin = origin

    def surface_points(self, camera: SimpleCamera, zb: ZBuffer, ground_z_local: float):
        """Local-frame surface point and ray direction of every pixel centre."""
        h, w = zb.shape
        c = np.asarray(camera.center, float) - self.origin
        p, r = np.empty((h * w, 3)), np.empty((h * w, 3))
        _surface_kernel(zb.face_id, zb.depth, float(camera.u0), float(camera.v0),
                        float(camera.focal_px), c, self.app.f_normal, self.app.f_c,
                        float(c[2] - ground_z_local), p, r)
        return p, zb.face_id.ravel(), r

    def shade(self, p, fid, view_dir, extra):
        """Shading factor at local points (view_dir: ray direction camera -> point):
        ambient + sun * max(0, n . sun) * lit, lit from the shadow map and the clutter."""
        fid = np.ascontiguousarray(fid, np.int64)
        lam = np.empty(len(p))
        _lambert_kernel(fid, self.app.f_normal, np.ascontiguousarray(extra, np.float64),
                        np.ascontiguousarray(view_dir, np.float64), self.sun, lam)
        if self.smap is not None:
            lit = self.smap.lit(p, fid)
            g = np.flatnonzero(fid < 0)
            if len(g):
                lit[g] *= self.app.clutter_lit(p[g, :2], self.sun)
            lam *= lit
        return self.lp.ambient + self.lp.sun_strength * lam

    def render(self, camera, shape, ground_z_local, band_px: int = 1 << 20):
        """Z-buffer, albedo (H, W, 4) float32, shading (H, W) float32 and material (H, W).

        Per-pixel work runs in bands of rows of about ``band_px`` pixels, so that the float64
        temporaries of a large tile stay small.
        """
        zb = render_zbuffer(self.model, camera, shape)
        h, w = shape
        alb = np.empty((h, w, 4), np.float32)
        sh = np.empty((h, w), np.float32)
        mat = np.empty((h, w), np.uint8)
        rows = max(1, band_px // w)
        for y0 in range(0, h, rows):
            y1 = min(h, y0 + rows)
            band = ZBuffer(zb.face_id[y0:y1], zb.depth[y0:y1])
            cam = camera.with_offset(camera.u0, camera.v0 - y0)  # the band's own pixel frame
            p, fid, r = self.surface_points(cam, band, ground_z_local)
            a, m, extra = self.app.albedo4(fid, p)
            alb[y0:y1] = a.reshape(y1 - y0, w, 4)
            sh[y0:y1] = self.shade(p, fid, r, extra).reshape(y1 - y0, w)
            mat[y0:y1] = m.reshape(y1 - y0, w)
        return zb, alb, sh, mat


def _centre_model_origin(model: CityModel) -> tuple[np.ndarray, float]:
    """Where to centre a given model: the median of its buildings' centroids (robust to a stray
    building far from the rest, which a bounding-box centre is not) and its lowest point."""
    cents = [np.concatenate([model.faces[i].vertices for i in b.face_ids]).mean(axis=0)
             for b in model.buildings if b.face_ids]
    xy = np.median(np.array(cents)[:, :2], axis=0) if cents else model.bounds().mean(axis=0)[:2]
    return xy, float(model.bounds()[0, 2])


def _outlines(model, camera, zb, shape, tp: TruthParams):
    nf = len(model.faces)
    tris, ids = model.triangles()
    uv, d = camera.project(tris.reshape(-1, 3))
    uv = uv.reshape(-1, 3, 2)
    in_tile = coverage_counts(uv, ids, shape, nf, depth=d.reshape(-1, 3)) if nf else np.zeros(0)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = np.bincount(ids, weights=0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]),
                       minlength=nf) if nf else np.zeros(0)
    vis = zb.visible_counts(nf)
    outlines, quads = [], []
    for f in model.faces:
        ring, nloops = _outer_ring(f)
        poly = camera.project(ring)[0]
        it = int(in_tile[f.id])
        vf = float(vis[f.id] / it) if it else 0.0
        outlines.append(FaceOutline(f.id, f.building, f.kind, poly, int(vis[f.id]), it,
                                    float(area[f.id]), min(vf, 1.0)))
        if nloops == 1 and area[f.id] > 0:
            simple = _simplify_ring(ring)
            share = float(vis[f.id] / area[f.id])
            if len(simple) == 4 and vis[f.id] >= tp.min_quad_px and share >= tp.min_quad_fraction:
                quads.append(TrueQuad(f.id, f.kind, camera.project(simple)[0], int(vis[f.id]),
                                      min(share, 1.0)))
    return outlines, quads


def _parse_size(size) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ParameterError(f"size must be (W, H), got {size!r}") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise ParameterError(f"size must be within 1..16384 px per side, got {(w, h)}")
    return w, h


def simulate_scene(
    seed: int,
    size=(1024, 1024),
    offset=(3000.0, 0.0),
    n_buildings: int = 20,
    model: CityModel | None = None,
    **appearance,
) -> Scene:
    """Render an ADS40-like tile of a city model with its ground truth.

    Parameters
    ----------
    seed : int
        Everything (city layout, styles, clutter, noise) is a deterministic function of it.
    size : (W, H)
        Tile width and height (px).
    offset : (ox, oy)
        The tile centre's offset from the nadir (px); the true ``(u0, v0)`` is
        ``((W - 1) / 2 - ox, (H - 1) / 2 - oy)``.
    n_buildings : int
        Buildings of the procedural city (ignored when ``model`` is given).
    model : CityModel, optional
        A city model to render instead; it is centred under the tile (the median of its
        buildings' centroids is seen at the tile's centre; its lowest point is the ground
        level). The street grid is still painted on the ground.
    **appearance
        Any field of :class:`CityParams`, :class:`SensorParams`, :class:`LightParams`,
        :class:`ClutterParams`, :class:`TruthParams`.

    Returns
    -------
    Scene

    Raises
    ------
    ParameterError
        On an unknown or out-of-range parameter.
    ModelError
        When ``model`` has no faces.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name, t0):
        timings[name] = round((time.perf_counter() - t0) * 1000, 2)
        return time.perf_counter()

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParameterError(f"seed must be a non-negative integer, got {seed!r}")
    w, h = _parse_size(size)
    try:
        ox, oy = (float(o) for o in offset)
    except (TypeError, ValueError):
        raise ParameterError(f"offset must be (ox, oy), got {offset!r}") from None
    if not (math.isfinite(ox) and math.isfinite(oy)):
        raise ParameterError("offset must be finite")
    if isinstance(n_buildings, bool) or not isinstance(n_buildings, (int, np.integer)) or \
            not 0 <= n_buildings <= 100_000:
        raise ParameterError(f"n_buildings must be an integer in 0..100000, got {n_buildings!r}")
    cp, sp, lp, clp, tp = parse_params(_PARAM_CLASSES, appearance)

    ss = np.random.SeedSequence(int(seed))
    rng_layout, rng_style, rng_noise = (np.random.default_rng(s) for s in ss.spawn(3))
    key = int(ss.generate_state(1, np.uint64)[0])

    t0 = time.perf_counter()
    if model is None:
        origin = np.array([sp.origin_x_m, sp.origin_y_m, 0.0])
    else:
        if not model.faces:
            raise ModelError("the model has no faces to render")
        xy, z0 = _centre_model_origin(model)
        origin = np.array([xy[0], xy[1], z0])
    camera = strip_camera((w, h), (ox, oy), focal_px=sp.focal_px, gsd_m=sp.gsd_m,
                          ground_xy=origin[:2], ground_z=origin[2])
    grid = street_grid(cp, rng_layout)
    if model is None:
        top_z = origin[2] + min(cp.max_height_m, 0.9 * sp.focal_px * sp.gsd_m)
        region = np.concatenate([_tile_ground_footprint(camera, (w, h), origin[2]),
                                 _tile_ground_footprint(camera, (w, h), top_z)]) - origin[:2]
        model = procedural_city(rng_layout, grid, region, int(n_buildings), cp, origin)
    t0 = lap("model", t0)

    app = _Appearance(model, origin, grid, key, rng_style, clp)
    sun = _sun_vector(lp)
    smap = None
    if lp.shadows and model.faces:
        b = model.bounds() - origin
        corners = np.array([[x, y, z] for x in b[:, 0] for y in b[:, 1] for z in b[:, 2]])
        ground = np.column_stack([_tile_ground_footprint(camera, (w, h), origin[2]) - origin[:2],
                                  np.zeros(4)])
        smap = _shadow_map(model, origin, sun, np.concatenate([corners, ground]), lp)
    t0 = lap("shadow_map", t0)
    rend = _Renderer(model, app, smap, sun, lp, origin)

    k = sp.supersample
    zb, alb, sh, mat = rend.render(camera, (h, w), 0.0)
    if k == 1:
        alb *= sh[..., None]  # radiance, in place
        rad = alb
    else:
        # k x k samples per pixel: the same camera with focal k f, pixel centres re-gridded
        cam_k = SimpleCamera(camera.focal_px * k, camera.center,
                             (camera.u0 + 0.5) * k - 0.5, (camera.v0 + 0.5) * k - 0.5)
        _, alb_k, sh_k, _ = rend.render(cam_k, (h * k, w * k), 0.0)
        alb_k *= sh_k[..., None]
        rad = alb_k.reshape(h, k, w, k, 4).mean(axis=(1, 3), dtype=np.float32)
        del alb_k, sh_k
    t0 = lap("render", t0)

    # sensor: in-place float32 work, so a 4096^2 tile needs a few of its (H, W, 4) buffers only
    img = np.ascontiguousarray(rad, np.float32)
    del rad, alb
    if sp.psf_sigma_px > 0:
        import cv2

        cv2.GaussianBlur(img, (0, 0), sp.psf_sigma_px, dst=img, borderType=cv2.BORDER_REFLECT)
    if sp.read_noise_dn > 0 or sp.shot_noise_gain > 0:
        sd = np.clip(img, 0, None)
        sd *= sp.shot_noise_gain
        sd += sp.read_noise_dn ** 2
        np.sqrt(sd, out=sd)  # sigma of shot + read noise
        sd *= rng_noise.standard_normal(img.shape, dtype=np.float32)
        img += sd
        del sd
    rgb = np.clip(np.rint(img[..., :3]), 0, 255).astype(np.uint8)
    four = np.empty((h, w, 4), np.uint16)
    for band, src in enumerate((3, 0, 1, 2)):  # NIR, R, G, B
        four[..., band] = np.clip(np.rint(img[..., src] * sp.tiff_scale), 0, 65535)
    t0 = lap("sensor", t0)

    outlines, quads = _outlines(model, camera, zb, (h, w), tp)
    t0 = lap("truth", t0)

    def _prep(face_id, xyz):
        p = np.asarray(xyz, float).reshape(-1, 3) - origin
        fid = np.broadcast_to(np.asarray(face_id, np.int64), (len(p),)).copy()
        if len(fid) and (fid.max() >= len(model.faces) or fid.min() < -1):
            raise ParameterError(f"face ids must be in -1..{len(model.faces) - 1}")
        return fid, p

    def albedo4(face_id, xyz):
        fid, p = _prep(face_id, xyz)
        return app.albedo4(fid, p)[0]

    def albedo(face_id, xyz):
        return albedo4(face_id, xyz)[:, :3]

    def shading_at(face_id, xyz):
        fid, p = _prep(face_id, xyz)
        c = np.asarray(camera.center) - origin
        _, _, extra = app.albedo4(fid, p)
        return rend.shade(p, fid, p - c, extra)

    def face_local(face_id, xyz):
        fid, p = _prep(face_id, xyz)
        if len(fid) and fid.min() < 0:
            raise ParameterError("face_local needs face ids >= 0")
        return app.local_coords(fid, p)

    params = effective_params([cp, sp, lp, clp, tp])
    params["grid_angle_deg"] = math.degrees(grid.angle)
    timings["total"] = round((time.perf_counter() - t_start) * 1000, 2)
    return Scene(
        seed=int(seed), size=(w, h), offset=(ox, oy), image_rgb=rgb, image_4band=four,
        camera=camera, model=model, zbuffer=zb, shading=sh.astype(np.float32), material=mat,
        outlines=outlines, quads=quads, albedo=albedo, albedo4=albedo4, shading_at=shading_at,
        face_local=face_local, sun=sun, params=params, timings_ms=timings,
    )


# ============================================================================================
# Files
# ============================================================================================

@dataclass
class SceneTruth:
    """Ground truth as read back from disk by :func:`read_truth`."""

    camera: SimpleCamera
    face_id: np.ndarray
    depth: np.ndarray
    shading: np.ndarray
    material: np.ndarray
    outlines: list[FaceOutline]
    quads: list[TrueQuad]
    meta: dict

    @property
    def zbuffer(self) -> ZBuffer:
        return ZBuffer(self.face_id, self.depth)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_scene(scene: Scene, out_dir, format: str = "png", style: str = "3dface") -> dict:
    """Write a scene's tile, model and ground truth.

    Parameters
    ----------
    scene : Scene
    out_dir : path
        Created if missing.
    format : {"png", "tiff", "both"}
        ``tile.png`` (8-bit RGB) and/or ``tile.tif`` (16-bit NIR, R, G, B, contiguous).
    style : str
        DXF style for ``model.dxf`` (see :func:`pipeline.dxf.export_dxf`).

    Returns
    -------
    dict
        Name -> path of every file written: ``png``/``tiff``, ``dxf``, ``camera``
        (``camera.json``), ``truth_json``, ``truth_npz``.

    Notes
    -----
    Face ids in the truth files refer to ``scene.model.faces``; ``truth.json`` also lists every
    face's building name, kind and vertices, so a consumer that reloads ``model.dxf`` (whose face
    order may differ) can pair faces by geometry.
    """
    from .dxf import export_dxf

    if format not in ("png", "tiff", "both"):
        raise ParameterError(f"format must be 'png', 'tiff' or 'both', got {format!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, str] = {}
    if format in ("png", "both"):
        import cv2

        p = out / "tile.png"
        if not cv2.imwrite(str(p), np.ascontiguousarray(scene.image_rgb[..., ::-1])):
            raise OSError(f"could not write {p}")
        paths["png"] = str(p)
    if format in ("tiff", "both"):
        import tifffile

        p = out / "tile.tif"
        # zlib with horizontal differencing: lossless, ~10 % smaller on noisy 16-bit data
        tifffile.imwrite(p, scene.image_4band, photometric="minisblack", planarconfig="contig",
                         compression="zlib", predictor=True, metadata={"bands": "NIR,R,G,B"})
        paths["tiff"] = str(p)
    p = out / "model.dxf"
    p.write_bytes(export_dxf(scene.model, style))
    paths["dxf"] = str(p)
    p = out / "camera.json"
    p.write_text(json.dumps(scene.camera_json(), indent=2) + "\n")
    paths["camera"] = str(p)
    model = scene.model
    meta = {
        "seed": scene.seed, "size": list(scene.size), "offset": list(scene.offset),
        "u0": scene.u0, "v0": scene.v0, "camera": scene.camera_json(),
        "sun": scene.sun.tolist(), "params": scene.params, "dxf_style": style,
        "materials": list(MATERIALS),
        "buildings": [{"id": b.id, "name": b.name, "faces": list(b.face_ids)}
                      for b in model.buildings],
        "faces": [{"id": f.id, "building": f.building, "kind": f.kind,
                   "normal": f.normal.tolist(), "vertices": f.vertices.tolist()}
                  for f in model.faces],
    }
    truth = dict(meta)
    truth["outlines"] = [o.to_json() for o in scene.outlines]
    truth["quads"] = [q.to_json() for q in scene.quads]
    p = out / "truth.json"
    p.write_text(json.dumps(truth, default=_json_default) + "\n")
    paths["truth_json"] = str(p)
    p = out / "truth.npz"
    np.savez_compressed(p, face_id=scene.zbuffer.face_id, depth=scene.zbuffer.depth,
                        shading=scene.shading, material=scene.material)
    paths["truth_npz"] = str(p)
    return paths


def read_truth(out_dir) -> SceneTruth:
    """Read back ``camera.json``, ``truth.json`` and ``truth.npz`` of :func:`write_scene`."""
    out = Path(out_dir)
    cam = json.loads((out / "camera.json").read_text())
    truth = json.loads((out / "truth.json").read_text())
    with np.load(out / "truth.npz") as z:
        arrays = {k: z[k] for k in ("face_id", "depth", "shading", "material")}
    camera = SimpleCamera(float(cam["focal_px"]), tuple(float(c) for c in cam["center"]),
                          float(cam["u0"]), float(cam["v0"]))
    outlines = [FaceOutline(o["face"], o["building"], o["kind"], np.asarray(o["polygon"], float),
                            o["visible_px"], o["in_tile_px"], o["projected_area_px"],
                            o["visible_fraction"]) for o in truth.pop("outlines")]
    quads = [TrueQuad(q["face"], q["kind"], np.asarray(q["vertices"], float), q["visible_px"],
                      q["visible_share"]) for q in truth.pop("quads")]
    return SceneTruth(camera, arrays["face_id"], arrays["depth"], arrays["shading"],
                      arrays["material"], outlines, quads, truth)


# ============================================================================================
# Command line
# ============================================================================================

def _pair(text: str, sep: str, kind=float):
    parts = text.lower().split(sep)
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected two numbers separated by {sep!r}, got {text!r}")
    try:
        return kind(parts[0]), kind(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"not numbers: {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.simulate``: write a simulated tile, its model and its ground truth."""
    ap = argparse.ArgumentParser(prog="python -m pipeline.simulate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--offset", type=lambda s: _pair(s, ","), default=(3000.0, 0.0),
                    help="tile centre offset from the nadir, px: OX,OY (default 3000,0)")
    ap.add_argument("--size", type=lambda s: _pair(s, "x", int), default=(1024, 1024),
                    help="tile size WxH (default 1024x1024)")
    ap.add_argument("--buildings", type=int, default=20, help="procedural buildings (default 20)")
    ap.add_argument("--model", type=Path, help="render this DXF instead of a procedural city")
    ap.add_argument("--format", choices=("png", "tiff", "both"), default="png")
    ap.add_argument("--style", default="3dface", help="DXF style of model.dxf (default 3dface)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any appearance parameter, VALUE as JSON (repeatable)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    extra: dict[str, Any] = {}
    for kv in a.set:
        k, sep, v = kv.partition("=")
        if not sep:
            ap.error(f"--set needs KEY=VALUE, got {kv!r}")
        try:
            extra[k] = json.loads(v)
        except json.JSONDecodeError:
            extra[k] = v
    try:
        model = None
        if a.model is not None:
            from .dxf import load_dxf

            model = load_dxf(a.model.read_bytes())
        scene = simulate_scene(a.seed, a.size, a.offset, a.buildings, model, **extra)
        paths = write_scene(scene, a.out, a.format, a.style)
    except (ValueError, OSError) as exc:  # bad parameters, unusable DXF, unwritable output
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = {"u0": scene.u0, "v0": scene.v0, "faces": len(scene.model.faces),
               "quads": len(scene.quads), "timings_ms": scene.timings_ms, "files": paths}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
