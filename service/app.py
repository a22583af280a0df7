"""The Sideview HTTP service: a thin FastAPI layer over the pure ``pipeline`` package.

Handlers only parse, call and serialise. CPU-heavy work runs on worker threads behind a capacity
limiter (the pipeline's kernels release the GIL), so the event loop keeps answering health checks
while a tile is processed; each computation has a time budget after which the client gets a 503.
"""
from __future__ import annotations

import logging
import platform
import sys
import time
from contextlib import asynccontextmanager
from typing import Any

import anyio
import cv2
import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import Response

import pipeline
from pipeline.scratch import set_scratch_limits
from . import errors, jobs, metrics, viewer, warmup, work
from .inputs import read_inputs
from .middleware import BodyLimitMiddleware, JsonLogFormatter, RequestIdMiddleware
from .schemas import FeaturesResponse, MatchResponse, multipart_body, problem_responses
from .settings import get_settings

log = logging.getLogger("sideview")

GEOJSON = "application/geo+json"


def _configure_logging(level: str) -> None:
    root = logging.getLogger("sideview")
    if not any(isinstance(h.formatter, JsonLogFormatter) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonLogFormatter())
        root.addHandler(handler)
        root.propagate = False
    root.setLevel(level.upper())
    # ezdxf logs a warning per repair it makes; a hostile DXF would flood the logs.
    logging.getLogger("ezdxf").setLevel(logging.ERROR)


_limiter: anyio.CapacityLimiter | None = None


def _get_limiter() -> anyio.CapacityLimiter:
    global _limiter
    if _limiter is None:
        _limiter = anyio.CapacityLimiter(get_settings().cpu_threads)
    return _limiter


class Deadline:
    """A progress callback that stops the pipeline at its next checkpoint once the budget is spent.

    A Python thread cannot be killed, so the time budget is enforced twice: the client gets its 503
    at once (the awaiting coroutine is cancelled), and the worker thread gives up at the pipeline's
    next progress report instead of computing on for nobody.
    """

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.expires = time.monotonic() + seconds

    def __call__(self, stage: str, fraction: float) -> None:
        if time.monotonic() > self.expires:
            raise errors.ServiceUnavailable(
                f"the computation exceeded its time budget of {self.seconds:g} s (at stage {stage!r}); "
                "use the jobs API (POST /jobs/...) for large inputs"
            )


async def run_cpu(func, *args, **kwargs) -> Any:
    """Run CPU-heavy pipeline work off the event loop, within the request time budget."""
    budget = get_settings().request_timeout_s
    try:
        with anyio.fail_after(budget):
            return await anyio.to_thread.run_sync(
                lambda: func(*args, **kwargs), limiter=_get_limiter(), abandon_on_cancel=True
            )
    except TimeoutError:
        raise errors.ServiceUnavailable(
            f"the computation exceeded its time budget of {budget:g} s; use the jobs API "
            "(POST /jobs/...) for large inputs"
        ) from None


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings = get_settings()
    _configure_logging(settings.log_level)
    cv2.setNumThreads(1)  # parallelism comes from concurrent requests, one thread each
    set_scratch_limits(max_bytes=settings.scratch_max_mib << 20)
    log.info("sideview starting", extra={"settings": settings.model_dump(exclude={"redis_url"})})
    await jobs.startup()  # the job backend: in-process executor, or the Redis queue
    if settings.warmup:
        warmup.start_background()
    try:
        yield
    finally:
        await jobs.shutdown()


app = FastAPI(
    title="Sideview",
    version=pipeline.__version__,
    summary="Puts aerial imagery onto 3D city models: features, image-to-model matching, textured glTF.",
    description=(
        "Implements *An Automatic Method for Matching 2D ADS40 Images onto a 3D Surface Model*: "
        "line and parallelogram extraction (II.A-C), matching by Hausdorff distance (II.D) and "
        "side-view mapping with z-buffer occlusion (II.E). Every error is RFC 9457 problem+json."
    ),
    lifespan=lifespan,
)
errors.install(app)
app.add_middleware(BodyLimitMiddleware, max_bytes=lambda: get_settings().max_upload_bytes)
app.add_middleware(RequestIdMiddleware, on_response=metrics.observe_request)
app.include_router(viewer.router)
app.include_router(jobs.router)


@app.get("/healthz", tags=["operations"], summary="Liveness and library versions")
async def healthz() -> dict[str, Any]:
    import ezdxf
    import numba
    import trimesh

    return {
        "status": "ok",
        "version": pipeline.__version__,
        "python": platform.python_version(),
        "libraries": {
            "numpy": np.__version__,
            "opencv": cv2.__version__,
            "numba": numba.__version__,
            "ezdxf": ezdxf.__version__,
            "trimesh": trimesh.__version__,
        },
    }


@app.get("/readyz", tags=["operations"], summary="Readiness: dependencies reachable",
         responses=problem_responses(503))
async def readyz() -> dict[str, Any]:
    return {"status": "ready", "checks": {**await jobs.readiness()}}  # 503 when Redis is unreachable


@app.get("/metrics", tags=["operations"], summary="Prometheus metrics",
         response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics_endpoint() -> Response:
    body, ctype = metrics.render()
    return Response(body, media_type=ctype)


@app.post(
    "/features",
    tags=["pipeline"],
    summary="Lines, corners and parallelograms of a tile (paper II.A-C)",
    response_model=FeaturesResponse,
    responses={
        200: {"content": {GEOJSON: {"schema": {"type": "object",
                                               "description": "RFC 7946 FeatureCollection"}}}},
        **problem_responses(400, 413, 415, 422, 503),
    },
    openapi_extra=multipart_body(model=False, camera=False, param_classes=work.PARAM_CLASSES["features"]),
)
async def features(request: Request):
    return await _sync(request, "features")


@app.post(
    "/match",
    tags=["pipeline"],
    summary="The offset (u0, v0) matching the tile to the model (paper II.D)",
    response_model=MatchResponse,
    responses=problem_responses(400, 413, 415, 422, 503),
    openapi_extra=multipart_body(model=True, camera=True, param_classes=work.PARAM_CLASSES["match"]),
)
async def match(request: Request):
    return await _sync(request, "match")


@app.post(
    "/texture",
    tags=["pipeline"],
    summary="The model as a binary glTF with the tile projected onto roofs and facades (paper II.E)",
    response_class=Response,
    responses={
        200: {"description": "Binary glTF 2.0", "content": {work.GLB: {"schema": {"type": "string", "format": "binary"}}}},
        **problem_responses(400, 413, 415, 422, 503),
    },
    openapi_extra=multipart_body(model=True, camera=True, param_classes=work.PARAM_CLASSES["texture"]),
)
async def texture(request: Request):
    return await _sync(request, "texture")


async def _sync(request: Request, kind: str) -> Response:
    """Parse the multipart body, prepare and execute off the event loop, return the body."""
    inputs = await read_inputs(request, need_model=kind != "features", need_camera=kind != "features")
    accept = request.headers.get("accept", "")

    deadline = Deadline(get_settings().request_timeout_s)

    def job() -> tuple[bytes, str]:
        prep = work.prepare(kind, inputs.image, inputs.model, inputs.camera, inputs.params, accept=accept)
        deadline("decode", 0.0)
        return work.execute(prep, progress=deadline)

    body, media_type = await run_cpu(job)
    return Response(body, media_type=media_type)
