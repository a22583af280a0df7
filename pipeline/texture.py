"""Side-view mapping: the image projected onto every planar face of the model (paper II.E).

The paper's picture is "each camera a slide projector": with the camera known (a
:class:`~pipeline.camera.SimpleCamera` including its offset ``u0, v0``), every point of a face
has one place in the image, and the face's texture is the image resampled there. Shadowed parts
("some parts of the model will shadow others with respect to the camera") are found with an
image-space z-buffer of the whole model in the tile, as the paper suggests.

Per face
--------
1. A 2D frame on the face's plane in metres: for walls ``s`` horizontal and ``t`` up (so textures
   are upright and the axes are the directions in which a nadir view's resolution differs most);
   for roofs and other faces the axes of the minimum-area rectangle (least atlas waste).
2. The projective mapping (homography) from that frame to image pixels, composed from the
   camera matrix and the plane.
3. A texture resolution chosen from what the image really offers: pixels per metre along ``s``
   and along ``t`` measured from the projection (the Jacobian of the homography, maximum over the
   face's vertices), times ``texture_oversample``, capped by ``texture_max_px_per_m`` and
   ``texture_max_side_px``. A facade seen 40 px wide gets a texture about 40 texels wide.
   Departure from the suggested isotropic ``sqrt(projected area / true area)``: a facade in a
   near-nadir view is resolved several times better along its length than along its height, so
   one isotropic rate either blows up the height or throws away the length; the face's
   ``pixels_per_metre`` reported in the glTF is still that isotropic average.
4. Texels rectified with :func:`cv2.warpPerspective` (bilinear, dst-to-src homography, so even a
   singular homography of a face seen edge-on is fine).
5. Texel visibility. Each texel's 3D point is projected; the z-buffer's face id and depth at the
   nearest pixel (``floor(x + 0.5)``) are read, in one numba pass over the face's texels that also
   writes the fill (:func:`texel_states_reference` is the plain version the tests compare
   against). A texel is *seen* when that
   pixel belongs to the face itself, or nothing there lies in front of the texel by more than a
   tolerance (``texture_depth_tolerance_m`` plus ``texture_depth_slope_px`` times the face's own
   depth change per image pixel, at most ``texture_depth_tolerance_max_m``): the second case
   catches texels whose nearest pixel centre went to the neighbouring face along a shared edge.
   Depth is ``Cz - Z``, strictly monotonic along every ray of this camera, so a small depth
   difference at the same pixel means the same 3D point, not a coincidence. A face that wins
   fewer z-buffer pixels than ``texture_min_owned_fraction`` of its projected area inside the
   tile is not seen anywhere: this is what rejects back-facing walls (whose projection lies under
   their own roof and would otherwise pass the tolerance along the roof edge, and which may win a
   pixel or two by a depth tie on the shared edge) without needing reliably oriented normals;
   such faces are classified on a coarse texel grid only, as their fractions are all that is
   reported. Unseen texels are *occluded by another building*, *occluded by the same building* or
   *outside the tile*; they get the neutral
   ``texture_fill_grey`` and are never filled from the image (so never with the occluder's
   colour). Texels outside the face polygon beyond a one-texel ring get the fill too.
6. Faces smaller than ``texture_min_area_px`` in the image (edge-on or sub-pixel) and faces with
   nothing seen get no texture (``visible_fraction`` 0); the glTF keeps them untextured.

Colour
------
Texture colour is 8-bit sRGB. 8-bit input is taken to be display-encoded already and used as is.
16-bit input (e.g. the 12-bit ADS40 bands) is taken as linear in radiance: each of the three bands
is stretched linearly between its ``texture_stretch_low_pct`` and ``texture_stretch_high_pct``
percentiles (inverted-CDF, from the histogram of the band, or of a regular subsample of about
1 M pixels on larger tiles) to 0..1, then encoded with the sRGB transfer
function (IEC 61966-2-1) unless ``texture_srgb_transfer`` is false. :func:`texture_colour` is
that conversion, for tests and clients that compare with the image.

Atlases
-------
Textures get a gutter of ``texture_gutter_px`` texels replicated from their edges and are packed
by a first-fit decreasing-height shelf packer into atlases of at most ``texture_atlas_size``
square (several when needed), each atlas cropped to what it uses.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from .camera import SimpleCamera
from .errors import CameraError, ImageDecodeError, InputError, ModelError, ParameterError
from .model import CityModel, Face
from .params import param

__all__ = [
    "TextureParams",
    "TEXTURE_PARAM_CLASSES",
    "FaceTexture",
    "TexturedModel",
    "map_textures",
    "texture_colour",
    "face_frame",
    "FaceFrame",
    "plane_homography",
    "band_lut_u16",
    "texel_states",
    "texel_states_reference",
    "pack_shelves",
    "pack_shelves_reference",
    "SEEN",
    "OCCLUDED_OTHER",
    "OCCLUDED_SELF",
    "OUTSIDE",
]

Progress = Callable[[str, float], None]

#: Texel states returned by :func:`texel_states` (uint8 codes).
SEEN, OCCLUDED_OTHER, OCCLUDED_SELF, OUTSIDE = 1, 2, 3, 4
#: z-buffer face id of a pixel that holds no data (``map_textures(valid=...)``): a texel
#: that projects there is OUTSIDE, as if beyond the tile (never filled from the image).
NO_DATA_ID = -3
_NOT_FACE = 0

# Face-id value the z-buffer warp returns outside the tile (the z-buffer itself uses -1 for
# background, so "outside" must be distinct from it).
_OUTSIDE_ID = -2


@dataclass(frozen=True)
class TextureParams:
    """Parameters of side-view mapping (paper II.E) and of the glTF textures."""

    texture_max_px_per_m: float = param(
        20.0, "Upper bound of texture resolution along each face axis (texels per metre)", gt=0
    )
    texture_oversample: float = param(
        1.0,
        "Texels per image pixel the face really offers (1 keeps the image's resolution; "
        "more only interpolates)",
        ge=0.25, le=4.0,
    )
    texture_max_side_px: int = param(
        2048, "Largest side of one face's texture (texels), before the gutter", ge=1, le=16384
    )
    texture_atlas_size: int = param(
        4096, "Largest side of a texture atlas (texels); more atlases are made when needed",
        ge=16, le=16384,
    )
    texture_gutter_px: int = param(
        2,
        "Texels replicated from each texture's edge around it in the atlas, so bilinear "
        "filtering and low mip levels do not bleed between faces",
        ge=0, le=32,
    )
    texture_fill_grey: int = param(
        128, "Neutral sRGB grey of texels the image does not see (and of untextured faces)",
        ge=0, le=255,
    )
    texture_depth_tolerance_m: float = param(
        0.25,
        "A texel counts as seen when nothing in the z-buffer at its pixel is nearer the camera "
        "than this (metres), plus the slope term",
        ge=0,
    )
    texture_depth_slope_px: float = param(
        0.75,
        "Slope term of the depth tolerance: this many image pixels times the face's own depth "
        "change per pixel (a pixel centre up to 0.71 px away may belong to the next face)",
        ge=0, le=4.0,
    )
    texture_depth_tolerance_max_m: float = param(
        3.0, "Upper bound of the whole depth tolerance (metres)", ge=0
    )
    texture_min_owned_fraction: float = param(
        0.05,
        "A face counts as seen only if the z-buffer pixels it wins are at least this share of "
        "its projected area inside the tile (rejects back faces that win a pixel or two by a "
        "depth tie along a shared edge)",
        ge=0, le=1,
    )
    texture_min_area_px: float = param(
        1.0,
        "Faces whose projection covers less than this many pixels (edge-on, sub-pixel) get "
        "no texture and visible_fraction 0",
        ge=0,
    )
    texture_stretch_low_pct: float = param(
        0.5, "16-bit input: lower percentile of the per-band linear stretch (%)", ge=0, lt=50
    )
    texture_stretch_high_pct: float = param(
        99.5, "16-bit input: upper percentile of the per-band linear stretch (%)", gt=50, le=100
    )
    texture_srgb_transfer: bool = param(
        True,
        "16-bit input: encode the stretched (linear) values with the sRGB transfer function; "
        "false maps them linearly to 0..255",
    )
    texture_image_format: str = param(
        "png", "Encoding of the atlases embedded in the glb", choices=("png", "jpeg")
    )
    texture_jpeg_quality: int = param(90, "JPEG quality when texture_image_format is jpeg",
                                      ge=1, le=100)
    texture_unlit: bool = param(
        True,
        "Mark textured materials KHR_materials_unlit: the texture is a photograph, already lit",
    )

    def validate(self) -> None:
        """Cross-field rules (raise :class:`~pipeline.errors.ParameterError`)."""
        if self.texture_max_side_px + 2 * self.texture_gutter_px > self.texture_atlas_size:
            raise ParameterError(
                f"params.texture_max_side_px ({self.texture_max_side_px}) plus twice "
                f"texture_gutter_px ({self.texture_gutter_px}) must fit in texture_atlas_size "
                f"({self.texture_atlas_size})"
            )


TEXTURE_PARAM_CLASSES = (TextureParams,)


@dataclass(frozen=True)
class FaceTexture:
    """How one face was textured.

    Attributes
    ----------
    face_id, building : int
        The face and its building (indices into the model).
    visible_fraction : float
        Share of the face's texels the image sees (0..1).
    occluded_other_fraction, occluded_self_fraction, outside_fraction : float
        Shares hidden by another building, by the face's own building, and outside the tile.
    pixels_per_metre : float
        ``sqrt(projected area / true area)``: the image's average linear resolution on the face.
    px_per_m : (float, float)
        Measured pixels per metre along the face's ``s`` and ``t`` axes (max over vertices).
    size : (int, int) or None
        Texture width and height in texels (without gutter); None when untextured.
    atlas : int
        Index of the atlas holding the texture, -1 when untextured.
    rect : (int, int, int, int) or None
        ``(x, y, w, h)`` of the texture inside its atlas, without the gutter.
    uv : (k, 2) float64 or None
        glTF texture coordinates (0..1, origin top-left) of each face vertex.
    """

    face_id: int
    building: int
    visible_fraction: float
    occluded_other_fraction: float
    occluded_self_fraction: float
    outside_fraction: float
    pixels_per_metre: float
    px_per_m: tuple[float, float]
    size: tuple[int, int] | None = None
    atlas: int = -1
    rect: tuple[int, int, int, int] | None = None
    uv: np.ndarray | None = None

    @property
    def textured(self) -> bool:
        return self.atlas >= 0


@dataclass
class TexturedModel:
    """A city model with its faces' textures packed into atlases.

    Attributes
    ----------
    model : CityModel
    camera : SimpleCamera
    faces : list of FaceTexture
        One per model face, in face-id order.
    atlases : list of (h, w, 3) uint8
        sRGB atlases.
    params : TextureParams
    image_shape : (int, int)
        Height and width of the tile.
    stats : dict
        Counts and packing efficiency.
    timings_ms : dict
    """

    model: CityModel
    camera: SimpleCamera
    faces: list[FaceTexture]
    atlases: list[np.ndarray]
    params: TextureParams
    image_shape: tuple[int, int]
    stats: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Colour
# --------------------------------------------------------------------------------------------

def _srgb_encode(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) of linear values in 0..1."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def _default_bands(n: int) -> tuple[int, int, int]:
    if n == 1:
        return (0, 0, 0)
    if n == 3:
        return (0, 1, 2)
    if n == 4:
        return (1, 2, 3)  # the ADS40 order NIR, R, G, B
    raise ImageDecodeError(f"an image of {n} bands has no default R, G, B; give rgb_bands")


#: The stretch percentiles are taken on a regular grid subsample of at most about this many
#: pixels (exact for smaller tiles): ample for a 0.5 % percentile, 16x faster on a 4096^2 tile.
_STRETCH_SAMPLES = 1 << 20


def band_lut_u16(band: np.ndarray, params: TextureParams = TextureParams(),
                 valid: np.ndarray | None = None) -> np.ndarray:
    """The 65,536-entry uint8 lookup table that turns one 16-bit band into sRGB texture colour.

    Percentiles are inverted-CDF ones (the smallest value with at least that share of pixels
    at or below it) of the band, or of a regular subsample of it on large tiles; with
    ``valid`` ((H, W) bool), of the pixels holding data only.
    """
    step = max(1, math.ceil(math.sqrt(band.size / _STRETCH_SAMPLES)))
    sub = band[::step, ::step]
    if valid is not None:
        sub = sub[np.asarray(valid, bool)[::step, ::step]]
        if sub.size == 0:  # (no data on the subsample grid: the whole band, not an error)
            sub = band[::step, ::step]
    counts = np.bincount(np.ascontiguousarray(sub).reshape(-1), minlength=65536)
    cdf = np.cumsum(counts)
    n = cdf[-1]
    lo = int(np.searchsorted(cdf, params.texture_stretch_low_pct / 100.0 * n, side="left"))
    hi = int(np.searchsorted(cdf, params.texture_stretch_high_pct / 100.0 * n, side="left"))
    if hi <= lo:  # a constant band: keep it dark rather than divide by zero
        hi = lo + 1
    x = np.clip((np.arange(65536, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    if params.texture_srgb_transfer:
        x = _srgb_encode(x)
    return np.rint(x * 255.0).astype(np.uint8)


def texture_colour(
    image: np.ndarray,
    rgb_bands: tuple[int, int, int] | None = None,
    params: TextureParams = TextureParams(),
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """The (H, W, 3) uint8 sRGB colour that textures are made of (see the module docstring).

    Parameters
    ----------
    image : (H, W) or (H, W, C) uint8 or uint16
        The tile as decoded.
    rgb_bands : (int, int, int), optional
        Band indices of R, G, B. Default: grey replicated for 1 band, ``(0, 1, 2)`` for 3,
        ``(1, 2, 3)`` for 4 (NIR, R, G, B).
    valid : (H, W) bool, optional
        Pixels holding data: a 16-bit band's stretch is taken on those only (a no-data collar
        of zeros would otherwise be the low percentile and darken every texture).
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ImageDecodeError(f"expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16):
        raise ImageDecodeError(f"expected uint8 or uint16 pixels, got {img.dtype}")
    bands = _default_bands(img.shape[2]) if rgb_bands is None else tuple(int(b) for b in rgb_bands)
    if len(bands) != 3 or not all(0 <= b < img.shape[2] for b in bands):
        raise ParameterError(
            f"rgb_bands must be three band indices in 0..{img.shape[2] - 1}, got {rgb_bands!r}"
        )
    if img.dtype == np.uint8 and bands == (0, 1, 2) and img.shape[2] == 3:
        return np.ascontiguousarray(img)  # already sRGB in band order: no copy (read only)
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img[:, :, list(bands)])
    luts: dict[int, np.ndarray] = {}
    for b in bands:
        if b not in luts:
            luts[b] = band_lut_u16(img[:, :, b], params, valid)
    out = np.empty(img.shape[:2] + (3,), np.uint8)
    _apply_luts(img, np.array(bands, np.int64), np.stack([luts[b] for b in bands]), out)
    return out


@numba.njit(cache=True, nogil=True)
def _apply_luts(img, bands, luts, out):
    # One pass over the tile for the three bands (numpy fancy indexing: one pass and one
    # temporary per band, ~4x slower on a 4096^2 4-band tile).
    H, W = img.shape[0], img.shape[1]
    for y in range(H):
        for x in range(W):
            for c in range(3):
                out[y, x, c] = luts[c, img[y, x, bands[c]]]


# --------------------------------------------------------------------------------------------
# Face geometry (batched over all faces: per-face numpy calls cost more than their arithmetic)
# --------------------------------------------------------------------------------------------

#: A face is treated as a wall (s horizontal, t up) when its normal's |z| is below this.
_WALL_NZ = 0.5


@dataclass(frozen=True)
class FaceFrame:
    """A 2D metric frame on a face's plane: ``P(s, t) = origin + s * e1 + t * e2``.

    ``st`` holds the face vertices in the frame; ``lo`` and ``hi`` their bounding box.
    """

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    st: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True)
class _Geometry:
    """Per-face frames and projection measures of a list of faces (arrays indexed by position)."""

    valid: np.ndarray  # (F,) bool: a plane and a non-empty extent
    origin: np.ndarray  # (F, 3)
    e1: np.ndarray  # (F, 3)
    e2: np.ndarray  # (F, 3)
    start: np.ndarray  # (F,) first vertex of each face in st
    st: np.ndarray  # (V, 2) vertices in their face's frame
    lo: np.ndarray  # (F, 2)
    hi: np.ndarray  # (F, 2)
    area: np.ndarray  # (F,) m^2
    area_px: np.ndarray  # (F,) projected area in px^2 (0 when a vertex is not below the camera)
    H: np.ndarray  # (F, 3, 3) plane (s, t, 1) -> image (u w, v w, w)
    ppm: np.ndarray  # (F, 2) max over vertices of px per metre along s and t
    grad: np.ndarray  # (F,) image-space depth change (m per px) at the face's mean point
    uv_lo: np.ndarray  # (F, 2) bounding box of the projected vertices
    uv_hi: np.ndarray  # (F, 2)

    def frame(self, k: int) -> FaceFrame:
        n = self.st_count(k)
        st = self.st[self.start[k] : self.start[k] + n]
        return FaceFrame(self.origin[k], self.e1[k], self.e2[k], st, self.lo[k], self.hi[k])

    def st_count(self, k: int) -> int:
        end = self.start[k + 1] if k + 1 < len(self.start) else len(self.st)
        return int(end - self.start[k])


def _camera_matrix(camera: SimpleCamera) -> np.ndarray:
    """A with ``[u w, v w, w] = A (P - C)`` for the simple camera (``w = Cz - Z``)."""
    f = camera.focal_px
    return np.array([[f, 0.0, -camera.u0], [0.0, -f, -camera.v0], [0.0, 0.0, -1.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def _geometry(faces: list[Face], camera: SimpleCamera) -> _Geometry:
    """Frames (see the module docstring), homographies and resolution of every face, batched."""
    F = len(faces)
    counts = np.array([len(f.vertices) for f in faces], np.int64)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    verts = np.concatenate([np.asarray(f.vertices, float).reshape(-1, 3) for f in faces])
    vface = np.repeat(np.arange(F), counts)
    tri_counts = np.array([len(f.triangles) for f in faces], np.int64)
    tris = np.concatenate([np.asarray(f.triangles, np.int64).reshape(-1, 3) + s
                           for f, s in zip(faces, start)])
    tface = np.repeat(np.arange(F), tri_counts)
    t = verts[tris]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    # Plane normal from the triangles (the face's own normal when they are degenerate).
    nsum = np.zeros((F, 3))
    np.add.at(nsum, tface, cross)
    area = np.bincount(tface, np.linalg.norm(cross, axis=1), minlength=F) * 0.5
    given = np.array([np.asarray(f.normal, float).reshape(3) for f in faces])
    weak = ~(np.linalg.norm(nsum, axis=1) > 1e-12)
    nsum[weak] = given[weak]
    n = _unit(nsum)
    valid = np.isfinite(n).all(axis=1) & (counts >= 3) & (area > 0)
    n[~valid] = (0.0, 0.0, 1.0)

    origin = np.zeros((F, 3))
    np.add.at(origin, vface, verts)
    origin /= np.maximum(counts, 1)[:, None]
    # Walls: s horizontal along the wall, t up the wall.
    wall = np.abs(n[:, 2]) < _WALL_NZ
    e1 = _unit(np.column_stack([-n[:, 1], n[:, 0], np.zeros(F)]))
    # Others: an in-plane basis, then the minimum-area rectangle's axes (below).
    ax = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    e1 = np.where(wall[:, None], e1, _unit(np.cross(n, ax)))
    e2 = np.cross(n, e1)
    e2 = np.where((wall & (e2[:, 2] < 0))[:, None], -e2, e2)
    rel = verts - origin[vface]
    st = np.column_stack([np.einsum("ij,ij->i", rel, e1[vface]), np.einsum("ij,ij->i", rel, e2[vface])])
    for k in np.flatnonzero(~wall & valid):  # one small C call per roof
        seg = st[start[k] : start[k] + counts[k]].astype(np.float32)
        ang = math.radians(cv2.minAreaRect(seg)[2])
        c, s = math.cos(ang), math.sin(ang)
        e1[k], e2[k] = c * e1[k] + s * e2[k], -s * e1[k] + c * e2[k]
    st = np.column_stack([np.einsum("ij,ij->i", rel, e1[vface]), np.einsum("ij,ij->i", rel, e2[vface])])
    idx = np.minimum(start, max(len(st) - 1, 0))
    lo = np.minimum.reduceat(st, idx, axis=0) if len(st) else np.zeros((F, 2))
    hi = np.maximum.reduceat(st, idx, axis=0) if len(st) else np.zeros((F, 2))
    valid &= (hi - lo).min(axis=1) > 0

    # Homography per face: A [e1, e2, O - C].
    C = np.asarray(camera.center, float)
    A = _camera_matrix(camera)
    H = np.einsum("ij,fjk->fik", A, np.stack([e1, e2, origin - C], axis=2))

    # Projected area (shoelace of every triangle's projection).
    uvd = np.einsum("vij,vj->vi", H[vface], np.column_stack([st, np.ones(len(st))]))
    w = uvd[:, 2]
    ok_v = w > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvd[:, :2] / w[:, None]
    pt = uv[tris]
    c2 = (pt[:, 1, 0] - pt[:, 0, 0]) * (pt[:, 2, 1] - pt[:, 0, 1]) - \
         (pt[:, 1, 1] - pt[:, 0, 1]) * (pt[:, 2, 0] - pt[:, 0, 0])
    area_px = np.bincount(tface, 0.5 * np.abs(np.nan_to_num(c2)), minlength=F)
    all_ok = np.bincount(vface, ~ok_v, minlength=F) == 0
    area_px[~all_ok] = 0.0
    uv_lo = np.minimum.reduceat(np.where(ok_v[:, None], uv, np.inf), idx, axis=0) if len(st) else np.zeros((F, 2))
    uv_hi = np.maximum.reduceat(np.where(ok_v[:, None], uv, -np.inf), idx, axis=0) if len(st) else np.zeros((F, 2))

    # Pixels per metre along s and t at every vertex: columns of the homography's Jacobian,
    # d(u/w)/ds = (H00 - u H20) / w, etc. Max over the face's vertices.
    Hv = H[vface]
    with np.errstate(divide="ignore", invalid="ignore"):
        ju = (Hv[:, 0, :2] - uv[:, :1] * Hv[:, 2, :2]) / w[:, None]
        jv = (Hv[:, 1, :2] - uv[:, 1:] * Hv[:, 2, :2]) / w[:, None]
    ppm_v = np.where(ok_v[:, None], np.sqrt(ju**2 + jv**2), 0.0)
    ppm = np.maximum.reduceat(ppm_v, idx, axis=0) if len(st) else np.zeros((F, 2))

    # Depth gradient in the image, J^-T grad_st(w), with J at the face's mean vertex.
    m = np.zeros((F, 2))
    np.add.at(m, vface, st)
    m /= np.maximum(counts, 1)[:, None]
    rm = np.einsum("fij,fj->fi", H, np.column_stack([m, np.ones(F)]))
    with np.errstate(divide="ignore", invalid="ignore"):
        um = rm[:, :2] / rm[:, 2:]
        J = (H[:, :2, :2] - um[:, :, None] * H[:, 2:3, :2]) / rm[:, 2, None, None]
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        gx = (J[:, 1, 1] * H[:, 2, 0] - J[:, 1, 0] * H[:, 2, 1]) / det
        gy = (-J[:, 0, 1] * H[:, 2, 0] + J[:, 0, 0] * H[:, 2, 1]) / det
    grad = np.hypot(gx, gy)
    grad[~np.isfinite(grad) | (np.abs(det) < 1e-12)] = np.inf
    return _Geometry(valid, origin, e1, e2, start, st, lo, hi, area, area_px, H, ppm, grad,
                     uv_lo, uv_hi)


def face_frame(face: Face) -> FaceFrame | None:
    """The face's plane frame (see the module docstring), or None for a degenerate face."""
    g = _geometry([face], SimpleCamera(1.0, (0.0, 0.0, 1e9)))
    return g.frame(0) if g.valid[0] else None


def plane_homography(frame: FaceFrame, camera: SimpleCamera) -> np.ndarray:
    """3 x 3 homography from plane coordinates ``(s, t, 1)`` (metres) to image ``(u w, v w, w)``.

    Its third row gives the depth ``w = Cz - Z`` of the plane point.
    """
    C = np.asarray(camera.center, float)
    return _camera_matrix(camera) @ np.column_stack([frame.e1, frame.e2, frame.origin - C])


# --------------------------------------------------------------------------------------------
# Texel visibility
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _texel_kernel(warp, w, h, face_id, building_of, zb_id, zb_depth, tol, owns, ring, fill,
                  tex, states, mask, counts):
    """States of the texels of one face and, in the same pass, the fill of the unseen ones.

    Per texel: project its centre (row 3 of ``warp`` is its depth), take the z-buffer's face id
    and depth at the nearest pixel (``floor(x + 0.5)``), classify. ``tex`` (h, w, 3) is
    overwritten with ``fill`` wherever the texel is not seen or lies outside ``ring``.
    ``counts[0, s]`` counts the texels of state ``s`` inside ``mask``, ``counts[1, s]`` all.
    """
    H, W = zb_id.shape
    own_b = building_of[face_id]
    counts[:, :] = 0
    for j in range(h):
        fj = float(j)
        for i in range(w):
            fi = float(i)
            uh = warp[0, 0] * fi + warp[0, 1] * fj + warp[0, 2]
            vh = warp[1, 0] * fi + warp[1, 1] * fj + warp[1, 2]
            d = warp[2, 0] * fi + warp[2, 1] * fj + warp[2, 2]
            state = 3  # OCCLUDED_SELF
            inside = False
            zid = -2
            zd = np.inf
            if d > 0.0:
                x = np.floor(uh / d + 0.5)
                y = np.floor(vh / d + 0.5)
                if x >= 0.0 and x < W and y >= 0.0 and y < H:
                    zid = zb_id[int(y), int(x)]
                    zd = zb_depth[int(y), int(x)]
                    inside = zid != -3  # NO_DATA_ID: the tile holds no data there
            if not inside:
                state = 4  # OUTSIDE
            elif owns and (zid == face_id or zd >= d - tol):
                state = 1  # SEEN
            elif zid >= 0 and building_of[zid] != own_b:
                state = 2  # OCCLUDED_OTHER
            states[j, i] = state
            counts[1, state] += 1
            if mask[j, i] != 0:
                counts[0, state] += 1
            if state != 1 or ring[j, i] == 0:
                tex[j, i, 0] = fill
                tex[j, i, 1] = fill
                tex[j, i, 2] = fill


def texel_states(
    warp: np.ndarray,
    size: tuple[int, int],
    face_id: int,
    building_of: np.ndarray,
    zb_face_id: np.ndarray,
    zb_depth: np.ndarray,
    tolerance: float,
    owns_pixels: bool,
) -> np.ndarray:
    """Per-texel state (SEEN, OCCLUDED_OTHER, OCCLUDED_SELF, OUTSIDE) of one face's texture.

    Parameters
    ----------
    warp : (3, 3)
        Texel ``(i, j, 1)`` (centre at integers) to image ``(u w, v w, w)``; row 3 is the depth.
    size : (w, h)
        Texture size in texels.
    face_id : int
    building_of : (F,) int
        Building of each face id.
    zb_face_id : (H, W) int32, zb_depth : (H, W) float32
        The z-buffer (-1 / inf for background; ``NO_DATA_ID`` where the tile holds no data:
        OUTSIDE there).
    tolerance : float
        Depth tolerance in metres for this face.
    owns_pixels : bool
        Whether the face wins enough z-buffer pixels; if not, nothing of it is seen.
    """
    states, _ = _states_counts(warp, size, face_id, building_of, zb_face_id, zb_depth,
                               tolerance, owns_pixels, None)
    return states


def _states_counts(warp, size, face_id, building_of, zb_face_id, zb_depth, tolerance,
                   owns_pixels, mask):
    """:func:`texel_states` and the (2, 5) state counts inside ``mask`` and overall."""
    w, h = size
    states = np.empty((h, w), np.uint8)
    scratch = np.empty((h, w, 3), np.uint8)
    ring = np.ones((h, w), np.uint8)
    counts = np.zeros((2, 5), np.int64)
    _texel_kernel(np.ascontiguousarray(warp, np.float64), w, h, int(face_id),
                  np.ascontiguousarray(building_of, np.int64), zb_face_id, zb_depth,
                  float(tolerance), bool(owns_pixels), ring, np.uint8(0), scratch, states,
                  ring if mask is None else mask, counts)
    return states, counts


def texel_states_reference(
    warp, size, face_id, building_of, zb_face_id, zb_depth, tolerance, owns_pixels
) -> np.ndarray:
    """Plain numpy/Python version of :func:`texel_states` (same arithmetic), for tests."""
    w, h = size
    jj, ii = np.mgrid[0:h, 0:w].astype(float)
    uh = warp[0, 0] * ii + warp[0, 1] * jj + warp[0, 2]
    vh = warp[1, 0] * ii + warp[1, 1] * jj + warp[1, 2]
    d = warp[2, 0] * ii + warp[2, 1] * jj + warp[2, 2]
    H, W = zb_face_id.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = np.floor(uh / d + 0.5), np.floor(vh / d + 0.5)
    states = np.full((h, w), OCCLUDED_SELF, np.uint8)
    for j in range(h):
        for i in range(w):
            if not (d[j, i] > 0 and 0 <= x[j, i] < W and 0 <= y[j, i] < H):
                states[j, i] = OUTSIDE
                continue
            zid = zb_face_id[int(y[j, i]), int(x[j, i])]
            zd = zb_depth[int(y[j, i]), int(x[j, i])]
            if zid == NO_DATA_ID:
                states[j, i] = OUTSIDE
                continue
            if owns_pixels and (zid == face_id or zd >= d[j, i] - tolerance):
                states[j, i] = SEEN
            elif zid >= 0 and building_of[zid] != building_of[face_id]:
                states[j, i] = OCCLUDED_OTHER
    return states


# --------------------------------------------------------------------------------------------
# Atlas packing
# --------------------------------------------------------------------------------------------

def _atlas_width(sizes: np.ndarray, max_size: int) -> int:
    # Aim for a roughly square atlas: a 4096-wide shelf for a few small textures would be a
    # long thin strip; 12 % slack for shelf waste.
    area = float(np.prod(sizes, axis=1).sum())
    want = int(math.ceil(math.sqrt(area * 1.12)))
    return int(min(max_size, max(int(sizes[:, 0].max()), want)))


def pack_shelves(sizes: np.ndarray, max_size: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Pack rectangles into as few atlases as needed with a first-fit decreasing-height shelf packer.

    Parameters
    ----------
    sizes : (N, 2) int
        Width and height of each rectangle (gutter included).
    max_size : int
        Largest atlas side.

    Returns
    -------
    atlas : (N,) int
        Atlas index of each rectangle.
    xy : (N, 2) int
        Top-left corner of each rectangle in its atlas.
    shapes : list of (width, height)
        Size of each atlas, cropped to the space it uses.

    Raises
    ------
    ValueError
        If a rectangle is larger than ``max_size``.
    """
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    n = len(sizes)
    atlas = np.full(n, -1, np.int64)
    xy = np.zeros((n, 2), np.int64)
    if n == 0:
        return atlas, xy, []
    if (sizes <= 0).any() or (sizes > max_size).any():
        raise ValueError(f"rectangles must be 1..{max_size} on each side")
    width = _atlas_width(sizes, max_size)
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))  # height descending, then width
    # Shelves of all atlases: y, height, used width, atlas (growing arrays).
    shelf_y = np.zeros(n, np.int64)
    shelf_h = np.zeros(n, np.int64)
    shelf_used = np.zeros(n, np.int64)
    shelf_atlas = np.zeros(n, np.int64)
    n_shelves = 0
    atlas_top = [0]  # next free y per atlas
    for k in order:  # sequential by nature; one step per rectangle
        w, h = sizes[k]
        fits = np.flatnonzero(shelf_used[:n_shelves] + w <= width)
        if len(fits):
            s = fits[0]  # heights are non-increasing, so every open shelf is tall enough
        else:
            a = len(atlas_top) - 1
            if atlas_top[a] + h > max_size:
                atlas_top.append(0)
                a += 1
            s = n_shelves
            n_shelves += 1
            shelf_y[s], shelf_h[s], shelf_used[s], shelf_atlas[s] = atlas_top[a], h, 0, a
            atlas_top[a] += h
        atlas[k] = shelf_atlas[s]
        xy[k] = (shelf_used[s], shelf_y[s])
        shelf_used[s] += w
    shapes = []
    for a in range(len(atlas_top)):
        m = atlas == a
        shapes.append((int((xy[m, 0] + sizes[m, 0]).max()), int((xy[m, 1] + sizes[m, 1]).max())))
    return atlas, xy, shapes


def pack_shelves_reference(sizes: np.ndarray, max_size: int):
    """Plain-Python version of :func:`pack_shelves` (lists only), which tests compare against."""
    sizes = [tuple(int(x) for x in s) for s in np.asarray(sizes).reshape(-1, 2)]
    if not sizes:
        return np.zeros(0, np.int64), np.zeros((0, 2), np.int64), []
    width = _atlas_width(np.asarray(sizes), max_size)
    order = sorted(range(len(sizes)), key=lambda k: (-sizes[k][1], -sizes[k][0], k))
    shelves: list[list[int]] = []  # [y, h, used, atlas]
    tops = [0]
    out_a, out_xy = [0] * len(sizes), [(0, 0)] * len(sizes)
    for k in order:
        w, h = sizes[k]
        for sh in shelves:
            if sh[2] + w <= width:
                break
        else:
            if tops[-1] + h > max_size:
                tops.append(0)
            sh = [tops[-1], h, 0, len(tops) - 1]
            tops[-1] += h
            shelves.append(sh)
        out_a[k], out_xy[k] = sh[3], (sh[2], sh[0])
        sh[2] += w
    shapes = []
    for a in range(len(tops)):
        ks = [k for k in range(len(sizes)) if out_a[k] == a]
        shapes.append((max(out_xy[k][0] + sizes[k][0] for k in ks),
                       max(out_xy[k][1] + sizes[k][1] for k in ks)))
    return np.array(out_a), np.array(out_xy), shapes


# --------------------------------------------------------------------------------------------
# The mapping
# --------------------------------------------------------------------------------------------

#: Largest side of the coarse texel grid on which faces that are not seen are classified (their
#: fractions are all that is reported, so their full-resolution texture is never made).
_COARSE_SIDE = 32


def _zbuffer_arrays(zbuffer, shape) -> tuple[np.ndarray, np.ndarray]:
    fid = np.ascontiguousarray(zbuffer.face_id, np.int32)
    depth = np.ascontiguousarray(zbuffer.depth, np.float32)
    if fid.shape != tuple(shape) or depth.shape != tuple(shape):
        raise InputError(
            f"z-buffer of shape {fid.shape} does not match the {shape[0]} x {shape[1]} tile"
        )
    return fid, depth


def _texel_warp(g: _Geometry, k: int, tw: int, th: int) -> np.ndarray:
    """Texel ``(i, j)`` centre -> image, for a ``tw x th`` texture of face ``k``.

    Rows run down the texture, i.e. ``t`` decreasing (walls come out upright).
    """
    ds, dt = (g.hi[k, 0] - g.lo[k, 0]) / tw, (g.hi[k, 1] - g.lo[k, 1]) / th
    T = np.array([[ds, 0.0, g.lo[k, 0] + 0.5 * ds], [0.0, -dt, g.hi[k, 1] - 0.5 * dt],
                  [0.0, 0.0, 1.0]])
    return g.H[k] @ T


def _polygon_mask(g: _Geometry, k: int, face: Face, tw: int, th: int) -> np.ndarray:
    """uint8 mask of the texels the face polygon covers (texel centres at integers)."""
    ds, dt = (g.hi[k, 0] - g.lo[k, 0]) / tw, (g.hi[k, 1] - g.lo[k, 1]) / th
    fr = g.frame(k)
    px = np.column_stack([(fr.st[:, 0] - fr.lo[0]) / ds - 0.5, (fr.hi[1] - fr.st[:, 1]) / dt - 0.5])
    tris = np.rint(px[face.triangles] * 16).astype(np.int32)  # 4 fractional bits
    mask = np.zeros((th, tw), np.uint8)
    cv2.fillPoly(mask, list(tris), 1, lineType=cv2.LINE_8, shift=4)
    return mask


@numba.njit(cache=True, nogil=True)
def _count_ids(face_id, n):
    # Pixels won by each face: one pass, no temporaries (16 M pixels in ~15 ms).
    out = np.zeros(n, np.int64)
    for y in range(face_id.shape[0]):
        for x in range(face_id.shape[1]):
            f = face_id[y, x]
            if 0 <= f < n:
                out[f] += 1
    return out


def _fractions(counts: np.ndarray) -> dict:
    """Shares of each state from the kernel's counts (inside the polygon; all texels when the
    polygon covers no texel centre)."""
    c = counts[0] if counts[0].sum() > 0 else counts[1]
    n = float(max(c.sum(), 1))
    return {
        "visible_fraction": float(c[SEEN]) / n,
        "occluded_other_fraction": float(c[OCCLUDED_OTHER]) / n,
        "occluded_self_fraction": float(c[OCCLUDED_SELF]) / n,
        "outside_fraction": float(c[OUTSIDE]) / n,
    }


def map_textures(
    image: np.ndarray,
    model: CityModel,
    camera: SimpleCamera,
    params: TextureParams = TextureParams(),
    *,
    rgb_bands: tuple[int, int, int] | None = None,
    timings: dict | None = None,
    progress: Progress | None = None,
    zbuffer=None,
    valid: np.ndarray | None = None,
) -> TexturedModel:
    """Project the tile onto every face of the model and pack the textures into atlases.

    Parameters
    ----------
    image : (H, W) or (H, W, C) uint8 or uint16
        The tile as decoded.
    model : CityModel
    camera : SimpleCamera
        The known camera, ``u0, v0`` included (e.g. from matching).
    params : TextureParams
    rgb_bands : (int, int, int), optional
        Band indices of R, G, B (default by band count, see :func:`texture_colour`).
    timings : dict, optional
        Filled with stage durations in milliseconds: ``colour``, ``zbuffer``, ``geometry``,
        ``rectify``, ``pack`` and ``texture`` (the whole call).
    progress : callable, optional
        ``progress(stage, fraction)``.
    zbuffer : object with ``face_id`` (H, W) int32 and ``depth`` (H, W) float32, optional
        The model's z-buffer in this tile with this camera; rendered with
        :func:`pipeline.zbuffer.render_zbuffer` when not given.
    valid : (H, W) bool, optional
        Pixels holding data (:func:`pipeline.imageio.valid_mask`): a texel that projects onto
        a no-data pixel is treated as outside the tile (neutral fill, ``outside_fraction``),
        never coloured from the collar; the colour stretch ignores those pixels.

    Returns
    -------
    TexturedModel

    Raises
    ------
    ModelError
        When the model has no faces.
    CameraError
        When a model point is not below the camera.
    ImageDecodeError, ParameterError
        For an unusable image or band selection.
    """
    t_start = time.perf_counter()
    tm = {} if timings is None else timings
    report = progress or (lambda stage, fraction: None)
    p = params
    p.validate()
    if not model.faces:
        raise ModelError("the model has no faces to texture")
    if not np.all(camera.center[2] - model.bounds()[:, 2] > 0):
        raise CameraError("camera.center must be above every model point (Cz > max Z)")
    if any(f.id != k for k, f in enumerate(model.faces)):
        raise ModelError("model faces must be numbered 0..n-1 in order (Face.id == index)")

    t0 = time.perf_counter()
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != np.shape(image)[:2]:
            raise InputError(f"valid must have the image's shape {np.shape(image)[:2]}, "
                             f"got {valid.shape}")
    colour = texture_colour(image, rgb_bands, p, valid)
    H, W = colour.shape[:2]
    tm["colour"] = (time.perf_counter() - t0) * 1e3
    report("texture", 0.05)

    t0 = time.perf_counter()
    if zbuffer is None:
        from .zbuffer import render_zbuffer  # noqa: PLC0415 (another stage's module)

        zbuffer = render_zbuffer(model, camera, (H, W))
    zb_id, zb_depth = _zbuffer_arrays(zbuffer, (H, W))
    if valid is not None and not valid.all():
        # No data there: the faces own no pixel there and their texels are outside.
        zb_id = np.where(valid, zb_id, np.int32(NO_DATA_ID))
    n_faces = len(model.faces)
    owned = _count_ids(zb_id, n_faces)
    building_of = np.array([f.building for f in model.faces], np.int64)
    tm["zbuffer"] = (time.perf_counter() - t0) * 1e3
    report("texture", 0.15)

    t0 = time.perf_counter()
    g = _geometry(model.faces, camera)
    ext = g.hi - g.lo
    rate = np.minimum(g.ppm * p.texture_oversample, p.texture_max_px_per_m)
    with np.errstate(invalid="ignore"):
        size = np.clip(np.ceil(np.nan_to_num(ext * rate)), 1, p.texture_max_side_px).astype(np.int64)
    tol = np.minimum(p.texture_depth_tolerance_m + p.texture_depth_slope_px * g.grad,
                     p.texture_depth_tolerance_max_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        ppm_iso = np.sqrt(np.where(g.area > 0, g.area_px / g.area, 0.0))
    big_enough = g.valid & (g.area_px >= p.texture_min_area_px)
    # Faces whose projection misses the tile entirely are outside without looking at texels.
    off_tile = ((g.uv_hi < -0.5) | (g.uv_lo >= np.array([W, H]) - 0.5)).any(axis=1) & big_enough
    big_enough &= ~off_tile
    tm["geometry"] = (time.perf_counter() - t0) * 1e3

    t0 = time.perf_counter()
    fill = np.uint8(p.texture_fill_grey)
    textures: dict[int, np.ndarray] = {}
    fractions: dict[int, dict] = {}
    one = np.ones((1, 1), np.uint8)
    for k in np.flatnonzero(big_enough):  # a loop over faces; the texel work is one kernel call
        face = model.faces[k]
        tw, th = int(size[k, 0]), int(size[k, 1])
        seen_enough = owned[k] > 0
        if seen_enough:
            # Classify on a coarse grid first: it gives the share inside the tile for the
            # ownership rule, and is all a face that is not seen needs.
            cw, ch = min(tw, _COARSE_SIDE), min(th, _COARSE_SIDE)
            _, cc = _states_counts(_texel_warp(g, k, cw, ch), (cw, ch), k, building_of, zb_id,
                                   zb_depth, tol[k], True, None)
            in_tile = 1.0 - cc[1, OUTSIDE] / float(cw * ch)
            seen_enough = owned[k] >= p.texture_min_owned_fraction * g.area_px[k] * in_tile
        if not seen_enough:
            cw, ch = min(tw, _COARSE_SIDE), min(th, _COARSE_SIDE)
            _, cc = _states_counts(_texel_warp(g, k, cw, ch), (cw, ch), k, building_of, zb_id,
                                   zb_depth, tol[k], False, _polygon_mask(g, k, face, cw, ch))
            fractions[k] = _fractions(cc)
            continue
        warp = _texel_warp(g, k, tw, th)
        tex = cv2.warpPerspective(colour, warp, (tw, th),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        mask = _polygon_mask(g, k, face, tw, th)
        # Texels within one texel of the polygon keep their colour (bilinear lookups at the
        # outline read them); farther ones are never looked up and get the fill.
        ring = cv2.dilate(mask, np.ones((3, 3), np.uint8)) if tw * th > 1 else one
        states = np.empty((th, tw), np.uint8)
        counts = np.zeros((2, 5), np.int64)
        _texel_kernel(warp, tw, th, int(k), building_of, zb_id, zb_depth, float(tol[k]), True,
                      ring, fill, tex, states, mask, counts)
        fr = _fractions(counts)
        fractions[k] = fr
        if fr["visible_fraction"] > 0:
            textures[k] = tex
        if k % 256 == 255:
            report("texture", 0.15 + 0.7 * k / n_faces)
    tm["rectify"] = (time.perf_counter() - t0) * 1e3

    t0 = time.perf_counter()
    gut = p.texture_gutter_px
    idx = sorted(textures)
    sizes = np.array([[textures[k].shape[1] + 2 * gut, textures[k].shape[0] + 2 * gut]
                      for k in idx], np.int64).reshape(-1, 2)
    a_of, xy, shapes = pack_shelves(sizes, p.texture_atlas_size)
    atlases = [np.full((h, w, 3), fill, np.uint8) for (w, h) in shapes]
    slot = {k: n for n, k in enumerate(idx)}
    faces_out: list[FaceTexture] = []
    zero = {"visible_fraction": 0.0, "occluded_other_fraction": 0.0,
            "occluded_self_fraction": 0.0, "outside_fraction": 0.0}
    for k in np.flatnonzero(off_tile):
        fractions[k] = dict(zero, outside_fraction=1.0)
    for k, face in enumerate(model.faces):
        info = dict(face_id=face.id, building=face.building, **fractions.get(k, zero),
                    pixels_per_metre=float(ppm_iso[k]),
                    px_per_m=(float(g.ppm[k, 0]), float(g.ppm[k, 1])))
        if k not in slot:
            faces_out.append(FaceTexture(**info))
            continue
        n = slot[k]
        tex = textures[k]
        th, tw = tex.shape[:2]
        a, x, y = int(a_of[n]), int(xy[n, 0]), int(xy[n, 1])
        padded = cv2.copyMakeBorder(tex, gut, gut, gut, gut, cv2.BORDER_REPLICATE) if gut else tex
        atlases[a][y : y + th + 2 * gut, x : x + tw + 2 * gut] = padded
        ah, aw = atlases[a].shape[:2]
        fr = g.frame(k)
        # Vertex (s, t) -> texel-edge coordinates of the texture -> atlas -> 0..1.
        tx = (fr.st[:, 0] - fr.lo[0]) * (tw / ext[k, 0])
        ty = (fr.hi[1] - fr.st[:, 1]) * (th / ext[k, 1])
        uv = np.column_stack([(x + gut + tx) / aw, (y + gut + ty) / ah])
        faces_out.append(FaceTexture(**info, size=(tw, th), atlas=a,
                                     rect=(x + gut, y + gut, tw, th), uv=uv))
    tm["pack"] = (time.perf_counter() - t0) * 1e3
    used = float(np.prod(sizes, axis=1).sum()) if len(sizes) else 0.0
    total = float(sum(w * h for w, h in shapes))
    stats = {
        "faces": n_faces,
        "textured_faces": len(idx),
        "atlases": len(shapes),
        "atlas_shapes": [[w, h] for w, h in shapes],
        "texels": int(used),
        "packing_efficiency": used / total if total else 1.0,
    }
    # "texture", not "total": callers share one timings dict across stages.
    tm["texture"] = (time.perf_counter() - t_start) * 1e3
    report("texture", 1.0)
    return TexturedModel(model, camera, faces_out, atlases, params, (H, W), stats, dict(tm))
