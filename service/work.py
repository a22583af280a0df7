"""The work behind each endpoint, shared by the synchronous routes, the job queue and the CLI.

Each kind has two steps:

- ``prepare(kind, image, model, camera, params)`` decodes and validates everything a client sent
  (so a job is refused with the same 4xx as the synchronous endpoint, before its 202);
- ``execute(prepared, progress)`` runs the pipeline and returns ``(body bytes, media type)``.

Both are plain functions of bytes and JSON values: a worker process can re-run them from the raw
inputs stored in Redis.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import hashlib
import threading
import time
from collections import OrderedDict

import orjson

from pipeline.camera import SimpleCamera, parse_camera
from pipeline.dxf import DxfLoadParams, load_dxf
from pipeline.errors import CameraError, InputError, ParameterError
from pipeline.features import (
    FEATURE_PARAM_CLASSES,
    extract_features,
    features_to_bytes,
)
from pipeline.imageio import (ImageParams, Tile, band_names, intensity_image, load_image,
                              valid_mask)
from pipeline.matching import MATCH_PARAM_CLASSES, MatchResult, match_image
from pipeline.model import CityModel
from pipeline.model_build import GeometryParams
from pipeline.params import effective_params, parse_params
from pipeline.texture import TEXTURE_PARAM_CLASSES, map_textures
from pipeline.gltf import export_glb

from .settings import Settings, get_settings

Progress = Callable[[str, float], None]
KINDS = ("features", "match", "texture")
GEOJSON = "application/geo+json"
JSON = "application/json"
GLB = "model/gltf-binary"


#: The parameter stages each endpoint accepts in its flat ``params`` object. /match runs the
#: extractor for its cursory step and /texture may match first, so each includes the previous.
MODEL_PARAM_CLASSES = (DxfLoadParams, GeometryParams)
PARAM_CLASSES: dict[str, tuple[type, ...]] = {
    "features": FEATURE_PARAM_CLASSES,
    "match": FEATURE_PARAM_CLASSES + MATCH_PARAM_CLASSES + MODEL_PARAM_CLASSES,
    "texture": FEATURE_PARAM_CLASSES + MATCH_PARAM_CLASSES + MODEL_PARAM_CLASSES + TEXTURE_PARAM_CLASSES,
}


@dataclass
class Prepared:
    kind: str
    tile: Tile
    params: dict[type, Any]
    accept: str = JSON
    model: CityModel | None = None
    camera: SimpleCamera | None = None
    has_offset: bool = False
    search_radius_px: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: pipeline.imageio.valid_mask of the tile (None: every pixel holds data), computed once
    valid: Any = None

    def stage(self, cls: type) -> Any:
        return self.params[cls]


def _no_progress(stage: str, fraction: float) -> None:
    pass


def prepare(
    kind: str,
    image: bytes | None,
    model: bytes | None = None,
    camera: Any = None,
    params: dict[str, Any] | None = None,
    *,
    accept: str = JSON,
    settings: Settings | None = None,
) -> Prepared:
    """Decode and validate the inputs of one request (raises the pipeline's 4xx errors)."""
    settings = settings or get_settings()
    if kind not in KINDS:
        raise ParameterError(f"unknown kind {kind!r}; kinds are {list(KINDS)}")
    t0 = time.perf_counter()
    classes = PARAM_CLASSES[kind]
    # Cheap checks first: a bad key or camera costs nothing, not a decode.
    inst = dict(zip(classes, parse_params(classes, params)))
    cam = has_offset = radius = None
    if kind != "features":
        cam, has_offset, radius = parse_camera(camera)
    tile = load_image(image, max_pixels=settings.max_pixels)
    band_names(tile, inst[ImageParams])  # params.bands must fit the image
    v = valid_mask(tile, inst[ImageParams])  # (None, at no cost, unless no-data is declared)
    if v is not None and not v.any():
        raise InputError("the image holds no data: every pixel is no-data (params.nodata, the "
                         "TIFF's GDAL_NODATA tag or internal mask, or an alpha band of 0)")
    prep = Prepared(kind, tile, inst, GEOJSON if GEOJSON in (accept or "") else JSON, valid=v)
    prep.timings_ms["decode"] = (time.perf_counter() - t0) * 1e3
    if kind != "features":
        if model is None:
            raise ParameterError("the multipart part 'model' (a DXF file) is required")
        t1 = time.perf_counter()
        city = load_model(model, settings.max_faces, inst[DxfLoadParams], inst[GeometryParams])
        prep.timings_ms["model"] = (time.perf_counter() - t1) * 1e3
        top = float(city.bounds()[1, 2])
        if cam.center[2] <= top:
            raise CameraError(
                f"camera.center Cz = {cam.center[2]:g} m is not above the model, whose highest point "
                f"is at Z = {top:g} m (the camera looks down from above every model point)"
            )
        prep.model, prep.camera, prep.has_offset, prep.search_radius_px = city, cam, has_offset, radius
    return prep


_MODEL_CACHE: OrderedDict[tuple, CityModel] = OrderedDict()
_MODEL_CACHE_LOCK = threading.Lock()
MODEL_CACHE_SIZE = 16


def load_model(data: bytes, max_faces: int, dxf_params: DxfLoadParams,
               geometry: GeometryParams) -> CityModel:
    """:func:`pipeline.dxf.load_dxf` behind a small LRU cache keyed by the file's SHA-256.

    A GIS backend posts the same city block with every tile of a strip; parsing a DXF is pure
    Python (ezdxf) and holds the GIL, so re-parsing it per request costs ~100 ms of a core and
    serialises concurrent requests. Loaded models are never mutated downstream.
    """
    key = (hashlib.sha256(data).digest(), max_faces, dxf_params, geometry)
    with _MODEL_CACHE_LOCK:
        hit = _MODEL_CACHE.get(key)
        if hit is not None:
            _MODEL_CACHE.move_to_end(key)
            return hit
    city = load_dxf(data, max_faces=max_faces, params=dxf_params, geometry=geometry)
    with _MODEL_CACHE_LOCK:
        _MODEL_CACHE[key] = city
        while len(_MODEL_CACHE) > MODEL_CACHE_SIZE:
            _MODEL_CACHE.popitem(last=False)
    return city


def execute(prep: Prepared, progress: Progress | None = None) -> tuple[bytes, str]:
    """Run the pipeline on prepared inputs; returns the response body and its media type."""
    progress = progress or _no_progress
    if prep.kind == "features":
        params = [prep.params[c] for c in FEATURE_PARAM_CLASSES]
        result = extract_features(prep.tile, params, progress=progress, valid=prep.valid)
        result.timings_ms["decode"] = prep.timings_ms["decode"]
        geojson = prep.accept == GEOJSON
        return features_to_bytes(result, prep.tile, geojson=geojson), GEOJSON if geojson else JSON
    if prep.kind == "match":
        timings = dict(prep.timings_ms)
        res = _match(prep, timings, progress)
        return _dump(match_to_json(res, prep, timings)), JSON
    # texture
    timings = dict(prep.timings_ms)
    camera = prep.camera
    if not prep.has_offset:
        res = _match(prep, timings, lambda s, f: progress(s, 0.5 * f))
        camera = camera.with_offset(res.u0, res.v0)
    tp = prep.params[TEXTURE_PARAM_CLASSES[0]]
    names = band_names(prep.tile, prep.params[ImageParams])
    rgb = tuple(names.index(n) for n in ("r", "g", "b")) if all(n in names for n in "rgb") else None
    textured = map_textures(prep.tile.pixels, prep.model, camera, tp, rgb_bands=rgb,
                            timings=timings, progress=lambda s, f: progress(s, 0.5 + 0.5 * f),
                            valid=prep.valid)
    progress("glb", 0.95)
    return export_glb(textured), GLB


def _match(prep: Prepared, timings: dict, progress: Progress) -> MatchResult:
    from pipeline.edges import EdgeParams

    ip = prep.params[ImageParams]
    gray = intensity_image(prep.tile, ip, prep.valid)
    feature_params = [p for c, p in prep.params.items()
                      if c in FEATURE_PARAM_CLASSES and c not in (ImageParams, EdgeParams)]
    return match_image(
        gray, prep.model, prep.camera, has_guess=prep.has_offset,
        search_radius_px=prep.search_radius_px, params=prep.params[MATCH_PARAM_CLASSES[0]],
        edge_params=prep.params[EdgeParams], timings=timings, progress=progress,
        feature_params=feature_params, valid=prep.valid, nodata_margin_px=ip.nodata_margin_px,
    )


def match_to_json(res: MatchResult, prep: Prepared, timings: dict[str, float]) -> dict[str, Any]:
    """The JSON body of ``POST /match`` (CONVENTIONS.md)."""
    return {
        "u0": res.u0,
        "v0": res.v0,
        "distance_px": res.distance_px,
        "confidence": res.confidence,
        "candidates": [{"u0": u, "v0": v, "distance_px": d} for u, v, d in res.candidates],
        "model": {"buildings": res.buildings, "faces": res.faces, "edges_used": res.edges_used},
        "exact": res.exact,
        "offsets_evaluated": res.offsets_evaluated,
        "guess": ({"u0": prep.camera.u0, "v0": prep.camera.v0} if prep.has_offset else None),
        "params": effective_params(prep.params.values()),
        "timings_ms": {k: round(float(v), 3) for k, v in timings.items()},
    }


def _dump(obj: Any) -> bytes:
    # orjson: ~10x faster than json for the tens of thousands of lines of a large tile; it
    # writes a non-finite float as null, so a NaN can never turn a result into a 500.
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def run(kind: str, image: bytes | None, model: bytes | None, camera: Any, params: dict | None,
        *, accept: str = JSON, progress: Progress | None = None) -> tuple[bytes, str]:
    """``prepare`` then ``execute``: what a worker runs for a job."""
    return execute(prepare(kind, image, model, camera, params, accept=accept), progress)
