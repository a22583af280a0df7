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
    belief: float = Field(
        ge=0, le=1, description="The paper's belief (min of its corners', U-shapes' and "
                                "parallelism beliefs, capped by the edge evidence); with a "
                                "vertical vanishing point and the ranker on (shapes param "
                                "'ranker'), the learned probability that it is a true roof or "
                                "wall outline")
    complemented: bool = Field(description="The fourth side was added by complementation of a U-shape")
    absorbed: bool = Field(False, description="The added side was replaced by a real nearby line (neighbour-absorb rule)")
    source: Literal["closed", "complemented", "facade"] = Field(
        "closed", description="closed: four extracted sides; complemented: a U-shape closed by a 4th side "
                              "(or a corner closed by two); "
                              "facade: a wall hung from a roof edge towards the vertical vanishing point")
    lines: list[int] = Field(description="Supporting line ids; side k (vertex k -> k+1) lies on lines[k]. "
                                         "3 ids when complemented and not absorbed: the 4th side (vertex 3 -> 0) is synthetic; "
                                         "2 ids when completed from one corner: sides 2 and 3 are synthetic. "
                                         "A facade has 1 id, its top (side 0), or none when its top is the synthetic side "
                                         "of a roof (its other sides are synthesised and verified by edge support)")


class FeaturesResponse(BaseModel):
    image: ImageInfo
    lines: list[Line]
    corners: list[Corner]
    parallelograms: list[Parallelogram]
    vertical_vanishing_point: Point | None = Field(
        None, description="Where the building verticals converge (the nadir point), when estimated")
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


PARAMS_DOC = "JSON object of algorithm parameters (flat); every key has a default; an unknown key is a 422"


CAMERA_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "The camera of CONVENTIONS.md section 2",
    "required": ["focal_px", "center"],
    "additionalProperties": False,
    "properties": {
        "focal_px": {"type": "number", "exclusiveMinimum": 0, "description": "alpha in pixels (ADS40: 9657)"},
        "center": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                   "description": "projection centre [Cx, Cy, Cz] in model metres, Cz above the model"},
        "u0": {"type": "number", "description": "offset guess (/match) or known offset (/texture); with v0"},
        "v0": {"type": "number", "description": "see u0"},
        "search_radius_px": {"type": "number", "minimum": 0, "maximum": 24000,
                             "description": "search radius around the guess (default 64)"},
    },
}


def params_schema(param_classes: tuple[type, ...]) -> dict[str, Any]:
    """The JSON schema of the flat ``params`` object, from the pipeline's parameter dataclasses."""
    from pipeline.params import describe_params

    props: dict[str, Any] = {}
    for name, d in describe_params(param_classes).items():
        default = d["default"]
        if isinstance(default, bool):
            typ: Any = "boolean"
        elif isinstance(default, int):
            typ = "integer"
        elif isinstance(default, float):
            typ = "number"
        elif isinstance(default, str):
            typ = "string"
        elif d.get("kind") is float:
            typ = ["number", "null"]
        else:
            typ = ["string", "null"]
        prop: dict[str, Any] = {"type": typ, "default": default, "description": f"{d['doc']} [{d['stage']}]"}
        for key, js in (("ge", "minimum"), ("gt", "exclusiveMinimum"), ("le", "maximum"), ("lt", "exclusiveMaximum")):
            if key in d:
                prop[js] = d[key]
        if "choices" in d:
            prop["enum"] = list(d["choices"])
        props[name] = prop
    return {"type": "object", "additionalProperties": False, "description": PARAMS_DOC, "properties": props}


def multipart_body(*, model: bool, camera: bool, param_classes: tuple[type, ...] = ()) -> dict[str, Any]:
    """The ``requestBody`` of an endpoint taking the common multipart parts.

    ``camera`` and ``params`` are JSON parts (``application/json``); their schemas are exact:
    ``params`` lists every parameter the endpoint accepts with its default, range and doc,
    generated from the pipeline's parameter dataclasses.
    """
    props: dict[str, Any] = {
        "image": {"type": "string", "format": "binary", "description": "PNG, JPEG or TIFF; 8/16-bit; 1, 3 or 4 bands"},
    }
    required = ["image"]
    encoding: dict[str, Any] = {
        "image": {"contentType": "image/png, image/jpeg, image/tiff, application/octet-stream"},
    }
    if model:
        props["model"] = {"type": "string", "format": "binary", "description": "DXF city model (ASCII or binary)"}
        required.append("model")
        encoding["model"] = {"contentType": "application/dxf, image/vnd.dxf, application/octet-stream"}
    if camera:
        props["camera"] = CAMERA_SCHEMA
        required.append("camera")
        encoding["camera"] = {"contentType": "application/json"}
    props["params"] = params_schema(param_classes) if param_classes else {"type": "object", "description": PARAMS_DOC}
    encoding["params"] = {"contentType": "application/json"}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "properties": props, "required": required},
                    "encoding": encoding,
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
