"""RFC 9457 problem+json for every error, and the one table mapping exceptions to statuses."""
from __future__ import annotations

import logging
import re
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from pipeline.errors import (
    CameraError,
    ImageDecodeError,
    InputError,
    LimitExceededError,
    ModelError,
    ParameterError,
    SideviewError,
    UnsupportedMediaError,
)

log = logging.getLogger("sideview")

PROBLEM_JSON = "application/problem+json"


class ServiceUnavailable(SideviewError):
    """The request could not be computed in its time budget, or the service is overloaded."""

    title = "Service unavailable"


class NotFound(SideviewError):
    title = "Not found"


class Conflict(SideviewError):
    title = "Conflict"


#: Exception class -> (HTTP status, problem type slug). The most specific class wins.
ERROR_TABLE: dict[type[BaseException], tuple[int, str]] = {
    ImageDecodeError: (400, "undecodable-image"),
    ModelError: (400, "unusable-model"),
    InputError: (400, "invalid-input"),
    LimitExceededError: (413, "too-large"),
    UnsupportedMediaError: (415, "unsupported-media-type"),
    CameraError: (422, "invalid-camera"),
    ParameterError: (422, "invalid-params"),
    NotFound: (404, "not-found"),
    Conflict: (409, "conflict"),
    ServiceUnavailable: (503, "unavailable"),
}


def status_for(exc: BaseException) -> tuple[int, str]:
    for cls in type(exc).__mro__:
        if cls in ERROR_TABLE:
            return ERROR_TABLE[cls]
    return 500, "internal"


def problem(status: int, slug: str, detail: str, title: str | None = None, **extra: Any) -> JSONResponse:
    body = {
        "type": f"/problems/{slug}",
        "title": title or HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        **extra,
    }
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON)


def problem_for(exc: BaseException) -> JSONResponse:
    status, slug = status_for(exc)
    if status >= 500 and not isinstance(exc, ServiceUnavailable):
        log.exception("internal error", exc_info=exc)
        return problem(500, "internal", "internal error; the request id identifies it in the logs")
    return problem(status, slug, str(exc), getattr(exc, "title", None))


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the OpenAPI document lists for the path template matching ``path``."""
    table = getattr(app.state, "_allow_table", None)
    if table is None:
        table = []
        for template, ops in app.openapi().get("paths", {}).items():
            rx = re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$")
            table.append((template, rx, sorted(m.upper() for m in ops if m in _HTTP_METHODS)))
        app.state._allow_table = table
    # OpenAPI: a concrete path is matched before its templated counterparts.
    for template, _, methods in table:
        if template == path:
            return methods
    out: set[str] = set()
    for _, rx, methods in table:
        if rx.match(path):
            out.update(methods)
    return sorted(out)


_HTTP_METHODS = {"get", "put", "post", "delete", "options", "head", "patch", "trace"}


def install(app: FastAPI) -> None:
    """Register the handlers so that FastAPI's own errors are problem+json too."""

    @app.exception_handler(SideviewError)
    async def _sideview(request: Request, exc: SideviewError):
        return problem_for(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        detail = "; ".join(
            f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg')}" for e in errs
        ) or "invalid request"
        return problem(422, "invalid-request", detail, errors=[
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg"))} for e in errs
        ])

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        slug = {404: "not-found", 405: "method-not-allowed", 413: "too-large"}.get(exc.status_code, "http")
        resp = problem(exc.status_code, slug, str(exc.detail))
        for k, v in (exc.headers or {}).items():
            resp.headers[k] = v
        if exc.status_code == 405:
            # Starlette lists only the first matching route's methods; a path served by several
            # routes (GET and DELETE /jobs/{id}) must list them all (RFC 9110 Allow).
            methods = _allowed_methods(request.app, request.url.path)
            if methods:
                resp.headers["Allow"] = ", ".join(methods)
        return resp

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        return problem_for(exc)
