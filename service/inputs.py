"""Parsing the multipart body shared by every endpoint: ``image``, ``model``, ``camera``, ``params``.

This layer only parses and checks presence and JSON syntax; decoding and validation of the
content is the pipeline's (its errors map to statuses in ``service/errors.py``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile

from pipeline.errors import CameraError, ParameterError, UnsupportedMediaError

MAX_TEXT_PART = 1024 * 1024  # camera/params JSON: 1 MiB is far beyond any real use


@dataclass
class Inputs:
    image: bytes | None
    model: bytes | None
    camera: Any
    params: dict[str, Any]


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def _loads(text: str, what: str, err: type[Exception]) -> Any:
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise err(f"{what} is not valid JSON: {exc}") from None


async def read_inputs(
    request: Request, *, need_model: bool, need_camera: bool, need_image: bool = True
) -> Inputs:
    """Read and check the multipart body of a request.

    Raises
    ------
    UnsupportedMediaError
        When the body is not ``multipart/form-data``.
    ParameterError
        When a required part is missing, or ``params`` is not a JSON object.
    CameraError
        When ``camera`` is missing or not JSON.
    """
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise UnsupportedMediaError(
            f"the body must be multipart/form-data with parts image, model, camera, params; "
            f"got {ctype or 'no content type'!r}"
        )
    try:
        form = await request.form(max_files=4, max_fields=16, max_part_size=MAX_TEXT_PART)
    except UnsupportedMediaError:
        raise
    except Exception as exc:  # malformed multipart, too many parts, a part over max_part_size
        # A LimitExceededError from the body-limit middleware must keep its 413.
        from pipeline.errors import LimitExceededError

        if isinstance(exc, LimitExceededError):
            raise
        cause = exc.__cause__ or exc.__context__
        if isinstance(cause, LimitExceededError):
            raise cause from None
        raise ParameterError(f"the multipart body could not be parsed: {getattr(exc, 'detail', exc)}") from None
    allowed = {"image", "model", "camera", "params"}
    unknown = sorted(set(form.keys()) - allowed)
    if unknown:
        raise ParameterError(f"unknown multipart part(s) {unknown}; parts are {sorted(allowed)}")

    async def file_part(name: str, required: bool) -> bytes | None:
        part = form.get(name)
        if part is None:
            if required:
                raise ParameterError(f"the multipart part {name!r} (a file) is required")
            return None
        if isinstance(part, UploadFile):
            return await part.read()
        return part.encode("utf-8")  # a file sent as a plain field: accept its bytes

    def text_part(name: str) -> str | None:
        part = form.get(name)
        if part is None:
            return None
        if isinstance(part, UploadFile):
            raw = part.file.read(MAX_TEXT_PART + 1)
            if len(raw) > MAX_TEXT_PART:
                raise ParameterError(f"the {name} part is over {MAX_TEXT_PART} bytes")
            try:
                return raw.decode("utf-8")
            except UnicodeDecodeError:
                raise ParameterError(f"the {name} part is not UTF-8 text") from None
        return part

    image = await file_part("image", need_image)
    model = await file_part("model", need_model)
    cam_text = text_part("camera")
    camera = None
    if cam_text is None:
        if need_camera:
            raise CameraError("the multipart part 'camera' (JSON) is required")
    else:
        camera = _loads(cam_text, "camera", CameraError)
    params_text = text_part("params")
    params: dict[str, Any] = {}
    if params_text is not None and params_text.strip():
        params = _loads(params_text, "params", ParameterError)
        if not isinstance(params, dict):
            raise ParameterError("params must be a JSON object")
    for k, v in params.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise ParameterError(f"params.{k} must be finite")
    return Inputs(image, model, camera, params)
