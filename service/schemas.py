"""Pydantic models of the responses and the multipart request bodies, for the OpenAPI document.

They describe CONVENTIONS.md; the route handlers build plain dicts in the same shape.
"""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Point = list[float]


class Problem(BaseModel):
    """RFC 9457 problem details."""

    model_config = ConfigDict(extra="allow")
    type: str = Field(examples=["/problems/undecodable-image"])
    title: str
    status: int
    detail: str


class ImageInfo(BaseModel):
    width: int
    height: int
    bands: int
    dtype: Literal["uint8", "uint16"]


class Line(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: int
    p1: Point = Field(min_length=2, max_length=2)
    p2: Point = Field(min_length=2, max_length=2)
    length: float
    support: int
    contrast: float


class Corner(BaseModel):
    id: int
    vertex: Point = Field(min_length=2, max_length=2)
    lines: list[int] = Field(min_length=2, max_length=2)
    belief: float = Field(ge=0, le=1)


class Parallelogram(BaseModel):
    id: int
    vertices: list[Point] = Field(min_length=4, max_length=4)
    belief: float = Field(ge=0, le=1)
    complemented: bool
    lines: list[int] = Field(description="Supporting line ids (3 when complemented: the 4th side is synthetic)")


class FeaturesResponse(BaseModel):
    image: ImageInfo
    lines: list[Line]
    corners: list[Corner]
    parallelograms: list[Parallelogram]
    params: dict[str, Any]
    timings_ms: dict[str, float]


class Candidate(BaseModel):
    u0: float
    v0: float
    distance_px: float


class ModelInfo(BaseModel):
    buildings: int
    faces: int
    edges_used: int


class MatchResponse(BaseModel):
    model_config = ConfigDict(extra="allow")
    u0: float
    v0: float
    distance_px: float
    confidence: float = Field(ge=0, le=1)
    candidates: list[Candidate]
    model: ModelInfo
    timings_ms: dict[str, float]


CAMERA_DOC = (
    "JSON object: {\"focal_px\": float > 0, \"center\": [Cx, Cy, Cz], \"u0\"?: float, \"v0\"?: float, "
    "\"search_radius_px\"?: float} (CONVENTIONS.md section 2)"
)
PARAMS_DOC = "JSON object of algorithm parameters (flat); every key has a default; an unknown key is a 422"


def multipart_body(*, model: bool, camera: bool) -> dict[str, Any]:
    """The ``requestBody`` of an endpoint taking the common multipart parts."""
    props: dict[str, Any] = {
        "image": {"type": "string", "format": "binary", "description": "PNG, JPEG or TIFF; 8/16-bit; 1, 3 or 4 bands"},
    }
    required = ["image"]
    if model:
        props["model"] = {"type": "string", "format": "binary", "description": "DXF city model (ASCII or binary)"}
        required.append("model")
    if camera:
        props["camera"] = {"type": "string", "description": CAMERA_DOC}
        required.append("camera")
    props["params"] = {"type": "string", "description": PARAMS_DOC}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "properties": props, "required": required},
                    "encoding": {"image": {"contentType": "image/png, image/jpeg, image/tiff, application/octet-stream"}},
                }
            },
        }
    }


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {
        400: "Undecodable image or DXF, or a DXF without 3D geometry",
        404: "Unknown resource",
        409: "Not finished yet",
        413: "Over the size, pixel or face limits",
        415: "Unsupported media type",
        422: "Invalid camera, params or multipart parts",
        503: "Over the time budget, or overloaded",
    }
    return {
        c: {"description": text[c], "content": {"application/problem+json": {"schema": Problem.model_json_schema()}}}
        for c in codes
    }
