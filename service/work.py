"""The work behind each endpoint, shared by the synchronous routes, the job queue and the CLI.

Each kind has two steps:

- ``prepare(kind, image, model, camera, params)`` decodes and validates everything a client sent
  (so a job is refused with the same 4xx as the synchronous endpoint, before its 202);
- ``execute(prepared, progress)`` runs the pipeline and returns ``(body bytes, media type)``.

Both are plain functions of bytes and JSON values: a worker process can re-run them from the raw
inputs stored in Redis.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import ParameterError
from pipeline.features import extract_features, features_to_geojson, features_to_json, parse_feature_params
from pipeline.imageio import Tile, load_image

from .settings import Settings, get_settings

Progress = Callable[[str, float], None]
KINDS = ("features", "match", "texture")
GEOJSON = "application/geo+json"
JSON = "application/json"
GLB = "model/gltf-binary"


@dataclass
class Prepared:
    kind: str
    tile: Tile
    params: list[Any]
    accept: str = JSON
    extra: dict[str, Any] = field(default_factory=dict)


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
    if kind == "features":
        inst = parse_feature_params(params)  # cheap checks before the expensive decode
        tile = load_image(image, max_pixels=settings.max_pixels)
        return Prepared(kind, tile, inst, GEOJSON if GEOJSON in (accept or "") else JSON)
    raise ParameterError(f"{kind} is not available yet")


def execute(prep: Prepared, progress: Progress | None = None) -> tuple[bytes, str]:
    """Run the pipeline on prepared inputs; returns the response body and its media type."""
    progress = progress or _no_progress
    if prep.kind == "features":
        result = extract_features(prep.tile, prep.params, progress=progress)
        if prep.accept == GEOJSON:
            return _dump(features_to_geojson(result, prep.tile)), GEOJSON
        return _dump(features_to_json(result, prep.tile)), JSON
    raise ParameterError(f"{prep.kind} is not available yet")


def _dump(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def run(kind: str, image: bytes | None, model: bytes | None, camera: Any, params: dict | None,
        *, accept: str = JSON, progress: Progress | None = None) -> tuple[bytes, str]:
    """``prepare`` then ``execute``: what a worker runs for a job."""
    return execute(prepare(kind, image, model, camera, params, accept=accept), progress)
