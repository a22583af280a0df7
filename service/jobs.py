"""Asynchronous jobs: ``POST /jobs/{kind}``, ``GET /jobs/{id}``, ``GET /jobs/{id}/result``, ``DELETE /jobs/{id}``.

Two backends behind one small interface (``JobBackend``):

- ``RedisBackend`` (``SIDEVIEW_REDIS_URL`` set): inputs go to Redis, the job to an RQ queue, and
  separate worker processes (``python -m service.worker``, on any machine that reaches Redis) run
  it; every API replica answers for every job. See ``service/worker.py`` for the key layout and
  what happens when a worker dies.
- ``InProcessBackend`` (the embedded default of ``make serve``): a bounded thread pool in this
  process and an in-memory store whose finished jobs are evicted after ``job_ttl_s``. Its jobs live
  as long as the process and are visible only to it: run it with one server process.

Inputs are validated (``work.prepare``) before the 202, so a bad input gets exactly the 4xx of the
synchronous endpoint. A job's result is exactly the synchronous endpoint's body and media type.
"""
from __future__ import annotations

import logging
import re
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import anyio
import redis
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from . import metrics, work
from .errors import NotFound, ServiceUnavailable, problem
from .inputs import Inputs, read_inputs
from .schemas import Problem, multipart_body, problem_responses
from .settings import Settings, get_settings
from .worker import (
    PERFORM,
    QUEUE,
    JobCancelled,
    cancel_key,
    connect,
    inputs_key,
    iso,
    problem_of,
    result_key,
    slowdown_for_tests,
    store_inputs,
    utcnow,
    worker_lost_problem,
)

log = logging.getLogger("sideview.jobs")

STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
FINAL = frozenset({"succeeded", "failed", "cancelled"})
_ID = re.compile(r"^[0-9a-f]{32}$")
#: How often the Redis backend refreshes the job counts that /metrics shows (a scrape must not
#: wait on Redis in the event loop).
METRICS_REFRESH_S = 5.0


# ----------------------------------------------------------------------------------------------
# Response models (OpenAPI); handlers return plain dicts of the same shape.


class JobAccepted(BaseModel):
    id: str = Field(examples=["3f2c0a9e6b0d4a5e9a1f2b3c4d5e6f70"])
    kind: Literal["features", "match", "texture"]
    status: Literal["queued"]


class JobStatus(BaseModel):
    id: str
    kind: Literal["features", "match", "texture"]
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"] = Field(
        description="queued: waiting for a worker (also after a retry); running: a worker is on it; "
        "succeeded: GET /jobs/{id}/result has the body; failed: `error` says why; cancelled: by DELETE"
    )
    progress: float = Field(ge=0, le=1)
    stage: str | None = Field(description="The pipeline stage last reported, e.g. edges, shapes, done")
    error: Problem | None = Field(description="Why the job failed (RFC 9457), null otherwise")
    created: str = Field(description="ISO 8601 UTC", examples=["2025-01-01T12:00:00.000Z"])
    updated: str = Field(description="ISO 8601 UTC")
    attempt: int = Field(1, ge=1, description="1, or more when the job was re-run after its worker died")


def _view(job_id: str, kind: str, status: str, *, progress: float = 0.0, stage: str | None = None,
          error: dict | None = None, created: str, updated: str, attempt: int = 1) -> dict[str, Any]:
    return {"id": job_id, "kind": kind, "status": status, "progress": round(float(progress), 4),
            "stage": stage, "error": error, "created": created, "updated": updated, "attempt": attempt}


# ----------------------------------------------------------------------------------------------
# Backends


class JobBackend(Protocol):
    """What the routes need from a job store and executor. Every method blocks (call off the loop)."""

    name: str

    def check_capacity(self) -> None:
        """Raise ``ServiceUnavailable`` when the queue is full."""

    def submit(self, kind: str, inputs: Inputs, accept: str, prepared: work.Prepared) -> dict[str, Any]:
        """Accept a validated job; returns its status (``queued``)."""

    def status(self, job_id: str) -> dict[str, Any]:
        """The job's status; ``NotFound`` for an unknown (or expired) id."""

    def result(self, job_id: str) -> tuple[bytes, str] | dict[str, Any]:
        """``(body, media type)`` of a succeeded job, else its status."""

    def cancel(self, job_id: str) -> tuple[dict[str, Any], bool]:
        """Cancel a queued or running job: (status now, whether a cancellation was requested)."""

    def counts(self) -> tuple[dict[str, int], int]:
        """Jobs by status and the queue depth, for /metrics."""

    def ready(self) -> dict[str, Any]:
        """Readiness details; raises when a dependency is unreachable."""

    def close(self) -> None: ...


@dataclass
class _Job:
    id: str
    kind: str
    created: str
    updated: str
    status: str = "queued"
    progress: float = 0.0
    stage: str | None = None
    error: dict | None = None
    body: bytes | None = None
    media_type: str | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    future: Any = None
    finished_at: float | None = None  # monotonic seconds, for TTL eviction

    def view(self) -> dict[str, Any]:
        return _view(self.id, self.kind, self.status, progress=self.progress, stage=self.stage,
                     error=self.error, created=self.created, updated=self.updated)


class InProcessBackend:
    """Jobs on a bounded thread pool of this process, in memory, finished ones kept ``ttl_s``.

    Cancellation: a queued job is dropped from the pool; a running one stops at the pipeline's
    next progress report (a Python thread cannot be killed). ``timeout_s`` is enforced the same way.
    """

    name = "in-process"

    def __init__(self, threads: int, ttl_s: float, queue_limit: int, timeout_s: float,
                 clock: Callable[[], float] = time.monotonic):
        self.threads, self.ttl_s, self.queue_limit, self.timeout_s = threads, ttl_s, queue_limit, timeout_s
        self._clock = clock
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="sideview-job")
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()

    def _evict(self) -> None:
        """Drop finished jobs older than the TTL (called under the lock on every access)."""
        now = self._clock()
        old = [k for k, j in self._jobs.items() if j.finished_at is not None and now - j.finished_at > self.ttl_s]
        for k in old:
            del self._jobs[k]

    def _get(self, job_id: str) -> _Job:
        self._evict()
        job = self._jobs.get(job_id)
        if job is None:
            raise NotFound(f"no job {job_id!r} (unknown, or finished more than {self.ttl_s:g} s ago)")
        return job

    def check_capacity(self) -> None:
        with self._lock:
            self._evict()
            queued = sum(j.status == "queued" for j in self._jobs.values())
        if queued >= self.queue_limit:
            raise ServiceUnavailable(f"{queued} jobs are waiting already (job_queue_limit); retry later")

    def submit(self, kind: str, inputs: Inputs, accept: str, prepared: work.Prepared) -> dict[str, Any]:
        self.check_capacity()
        now = iso(utcnow())
        job = _Job(uuid.uuid4().hex, kind, now, now)
        with self._lock:
            self._jobs[job.id] = job
            # The decoded Prepared is kept by the closure only until the job ends.
            job.future = self._pool.submit(self._run, job, prepared)
            return job.view()

    def _set_locked(self, job: _Job, **changes: Any) -> None:
        if job.status in FINAL:  # a final status is never overwritten
            return
        for k, v in changes.items():
            setattr(job, k, v)
        job.updated = iso(utcnow())
        if job.status in FINAL:
            job.finished_at = self._clock()

    def _set(self, job: _Job, **changes: Any) -> None:
        with self._lock:
            self._set_locked(job, **changes)

    def _run(self, job: _Job, prepared: work.Prepared) -> None:
        with self._lock:  # queued -> running atomically with respect to cancel()
            if job.status != "queued":
                return
            self._set_locked(job, status="running", stage="starting")
        deadline = time.monotonic() + self.timeout_s

        def progress(stage: str, fraction: float) -> None:
            slowdown_for_tests()
            if job.cancel.is_set():
                raise JobCancelled(f"cancelled at stage {stage!r}")
            if time.monotonic() > deadline:
                raise ServiceUnavailable(f"the job exceeded job_timeout_s = {self.timeout_s:g} s at stage {stage!r}")
            self._set(job, stage=stage, progress=min(max(float(fraction), 0.0), 1.0))

        try:
            body, media_type = work.execute(prepared, progress)
        except JobCancelled:
            self._set(job, status="cancelled")
        except Exception as exc:
            self._set(job, status="failed", error=problem_of(exc))
        else:
            self._set(job, status="succeeded", progress=1.0, stage="done", body=body, media_type=media_type)

    def status(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            return self._get(job_id).view()

    def result(self, job_id: str) -> tuple[bytes, str] | dict[str, Any]:
        with self._lock:
            job = self._get(job_id)
            if job.status == "succeeded":
                return job.body, job.media_type
            return job.view()

    def cancel(self, job_id: str) -> tuple[dict[str, Any], bool]:
        with self._lock:
            job = self._get(job_id)
            if job.status in FINAL:
                return job.view(), False
            job.cancel.set()  # a running job stops at its next progress report
            if job.status == "queued":
                # Under the lock _run cannot start it meanwhile; if its thread is already waiting
                # for the lock it will see the final status and return.
                job.future.cancel()
                self._set_locked(job, status="cancelled")
            return job.view(), True

    def counts(self) -> tuple[dict[str, int], int]:
        with self._lock:
            self._evict()
            n = {s: 0 for s in STATUSES}
            for j in self._jobs.values():
                n[j.status] += 1
        return n, n["queued"]

    def ready(self) -> dict[str, Any]:
        return {"backend": self.name, "threads": self.threads}

    def close(self) -> None:
        with self._lock:
            for j in self._jobs.values():
                j.cancel.set()
        self._pool.shutdown(wait=False, cancel_futures=True)


class RedisBackend:
    """Jobs on RQ: inputs and results in Redis with the TTL, status from the RQ job and its meta."""

    name = "redis"

    def __init__(self, url: str, settings: Settings):
        from rq import Queue

        self.url, self.settings = url, settings
        self.conn = connect(url, timeout_s=60.0)
        self._ping = connect(url, timeout_s=2.0, retries=0)
        self.queue = Queue(QUEUE, connection=self.conn)
        self._counts: tuple[dict[str, int], int] | None = None
        self._stop = threading.Event()
        self._refresher: threading.Thread | None = None

    def _unreachable(self, exc: Exception) -> ServiceUnavailable:
        return ServiceUnavailable(f"the job store (Redis) is unreachable: {exc}")

    def check_capacity(self) -> None:
        try:
            queued = self.queue.count
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None
        if queued >= self.settings.job_queue_limit:
            raise ServiceUnavailable(f"{queued} jobs are waiting already (job_queue_limit); retry later")

    def submit(self, kind: str, inputs: Inputs, accept: str, prepared: work.Prepared) -> dict[str, Any]:
        from rq import Callback, Retry

        self.check_capacity()
        s = self.settings
        job_id = uuid.uuid4().hex
        now = iso(utcnow())
        # Inputs outlive the result TTL by the longest time all attempts may run.
        inputs_ttl = s.job_ttl_s + s.job_timeout_s * (s.job_retries + 1)
        try:
            with self.conn.pipeline() as pipe:
                pipe.multi()  # inputs and queue entry in one transaction: both or neither
                store_inputs(pipe, job_id, kind, inputs.image, inputs.model, inputs.camera, inputs.params,
                             accept, inputs_ttl)
                # The queue entry itself has no TTL: an accepted job waits for a worker however long
                # it takes (its inputs expire after inputs_ttl, and it then fails with that reason).
                self.queue.enqueue(
                    PERFORM, job_id, job_id=job_id, pipeline=pipe,
                    job_timeout=s.job_timeout_s, result_ttl=s.job_ttl_s, failure_ttl=s.job_ttl_s,
                    retry=Retry(max=s.job_retries, enqueue_at_front=True) if s.job_retries else None,
                    on_stopped=Callback("service.worker.on_stopped"),
                    meta={"kind": kind, "progress": 0.0, "stage": None, "error": None, "updated": now,
                          "retries": s.job_retries},
                    description=f"sideview {kind} job {job_id}",
                )
                pipe.execute()
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None
        return _view(job_id, kind, "queued", created=now, updated=now)

    def _fetch(self, job_id: str):
        from rq.exceptions import NoSuchJobError
        from rq.job import Job

        if not _ID.match(job_id):
            raise NotFound(f"no job {job_id!r}")
        try:
            return Job.fetch(job_id, connection=self.conn)
        except NoSuchJobError:
            raise NotFound(f"no job {job_id!r} (unknown, or finished more than {self.settings.job_ttl_s} s ago)") from None

    def _view_of(self, job) -> dict[str, Any]:
        from rq.job import JobStatus as RQ

        st = job.get_status(refresh=False)
        meta = job.meta or {}
        error = None
        progress, stage = float(meta.get("progress") or 0.0), meta.get("stage")
        if st == RQ.STARTED:
            status = "running"
        elif st == RQ.FINISHED:
            status, progress, stage = "succeeded", 1.0, "done"
        elif st in (RQ.STOPPED, RQ.CANCELED) or (st == RQ.FAILED and meta.get("cancelled")):
            status = "cancelled"
        elif st == RQ.FAILED:
            status = "failed"
            error = meta.get("error") or worker_lost_problem(_last_line(job.exc_info) or "no reason recorded")
        else:  # queued, scheduled (a retry with a delay), deferred: waiting for a worker
            status, progress, stage = "queued", 0.0, None
        stamps = [t for t in (job.created_at, job.enqueued_at, job.started_at, job.ended_at) if t]
        updated = max([iso(t) for t in stamps] + [meta.get("updated") or ""])
        if status != "queued" and meta.get("attempt"):
            attempt = int(meta["attempt"])  # what the horse recorded when it started
        else:  # waiting (perhaps for a retry): the attempt that comes next
            retries = int(meta.get("retries") or 0)
            left = job.retries_left if job.retries_left is not None else retries
            attempt = max(1, retries - left + 1)
        if status == "running" and meta.get("stage") == "starting":
            progress = 0.0
        return _view(job.id, meta.get("kind", "features"), status, progress=progress, stage=stage, error=error,
                     created=iso(job.created_at), updated=updated, attempt=attempt)

    def status(self, job_id: str) -> dict[str, Any]:
        from rq.job import JobStatus as RQ
        from rq.registry import StartedJobRegistry

        try:
            job = self._fetch(job_id)
            if job.get_status(refresh=False) == RQ.STARTED:
                # A maintenance pass on demand: if this job's worker stopped beating its heartbeat,
                # retry (or fail) the job now rather than at the next worker's maintenance.
                StartedJobRegistry(queue=self.queue).cleanup()
                job = self._fetch(job_id)
            return self._view_of(job)
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None

    def result(self, job_id: str) -> tuple[bytes, str] | dict[str, Any]:
        view = self.status(job_id)
        if view["status"] != "succeeded":
            return view
        try:
            raw = self.conn.hgetall(result_key(job_id))
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None
        if not raw:
            raise NotFound(f"the result of job {job_id} has expired")
        return raw[b"body"], raw[b"media_type"].decode()

    def cancel(self, job_id: str) -> tuple[dict[str, Any], bool]:
        from rq.command import send_stop_job_command
        from rq.exceptions import InvalidJobOperation
        from rq.job import JobStatus as RQ

        view = self.status(job_id)
        if view["status"] in FINAL:
            return view, False
        try:
            # The flag first: whatever state the job moves to meanwhile, its horse checks the flag
            # before it starts and at every progress report.
            self.conn.set(cancel_key(job_id), 1, ex=self.settings.job_ttl_s)
            job = self._fetch(job_id)
            st = job.get_status()
            if st == RQ.STARTED:
                try:
                    send_stop_job_command(self.conn, job_id)  # kills the horse at once
                except InvalidJobOperation:
                    pass  # between dequeue and start: the flag stops it
            elif st not in (RQ.FINISHED, RQ.FAILED, RQ.STOPPED, RQ.CANCELED):
                try:
                    job.cancel()
                    # RQ keeps a cancelled job forever; here it expires like every other job.
                    self.conn.expire(job.key, self.settings.job_ttl_s)
                    self.conn.delete(inputs_key(job_id))
                except InvalidJobOperation:
                    pass
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None
        return self.status(job_id), True

    def _count_now(self) -> tuple[dict[str, int], int]:
        from rq.registry import CanceledJobRegistry, FailedJobRegistry, FinishedJobRegistry, StartedJobRegistry

        q = self.queue
        # RQ never cleans its CanceledJobRegistry (scored by the time of cancelling): drop the
        # entries whose job hash has expired, so that the count stays the jobs one can still see.
        self.conn.zremrangebyscore(CanceledJobRegistry(queue=q).key, 0, time.time() - self.settings.job_ttl_s)
        queued = q.count
        # Stopped and flag-cancelled jobs sit in RQ's FailedJobRegistry: counted as failed here.
        n = {
            "queued": queued,
            "running": StartedJobRegistry(queue=q).count,
            "succeeded": FinishedJobRegistry(queue=q).count,
            "failed": FailedJobRegistry(queue=q).count,
            "cancelled": CanceledJobRegistry(queue=q).count,
        }
        return n, queued

    def counts(self) -> tuple[dict[str, int], int]:
        if self._counts is None:
            raise ServiceUnavailable("job counts not yet read from Redis")
        return self._counts

    def start_refresher(self, period_s: float = METRICS_REFRESH_S) -> None:
        def loop() -> None:
            while not self._stop.is_set():
                try:
                    self._counts = self._count_now()
                except Exception:  # Redis down: keep the last counts, /readyz tells
                    pass
                self._stop.wait(period_s)

        self._refresher = threading.Thread(target=loop, name="sideview-job-counts", daemon=True)
        self._refresher.start()

    def ready(self) -> dict[str, Any]:
        from rq import Worker

        try:
            self._ping.ping()
            workers = Worker.count(connection=self._ping)
        except redis.exceptions.RedisError as exc:
            raise self._unreachable(exc) from None
        return {"backend": self.name, "redis": "ok", "workers": workers}

    def close(self) -> None:
        self._stop.set()
        for c in (self.conn, self._ping):
            try:
                c.close()
            except Exception:
                pass


def _last_line(text: str | None) -> str:
    lines = [ln for ln in (text or "").strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else ""


# ----------------------------------------------------------------------------------------------
# Lifecycle (called from the app's lifespan) and readiness

_backend: JobBackend | None = None
_backend_lock = threading.Lock()


def make_backend(settings: Settings) -> JobBackend:
    if settings.redis_url:
        return RedisBackend(settings.redis_url, settings)
    return InProcessBackend(settings.job_threads, settings.job_ttl_s, settings.job_queue_limit,
                            settings.job_timeout_s)


def get_backend() -> JobBackend:
    """The process's backend, created on first use (also without the lifespan, e.g. in tools)."""
    global _backend
    with _backend_lock:
        if _backend is None:
            _backend = make_backend(get_settings())
        return _backend


def _collect() -> None:
    """metrics.collectors entry: job counts by status and the queue depth."""
    if _backend is None:
        return
    n, depth = _backend.counts()
    for s in STATUSES:
        metrics.JOBS.labels(s).set(n[s])
    metrics.QUEUE_DEPTH.set(depth)


async def startup() -> None:
    backend = get_backend()
    if isinstance(backend, RedisBackend):
        backend.start_refresher()
    if _collect not in metrics.collectors:
        metrics.collectors.append(_collect)
    log.info("jobs backend: %s", backend.name)


async def shutdown() -> None:
    global _backend
    if _collect in metrics.collectors:
        metrics.collectors.remove(_collect)
    with _backend_lock:
        backend, _backend = _backend, None
    if backend is not None:
        backend.close()


async def readiness() -> dict[str, Any]:
    """The jobs part of ``/readyz``; raises ``ServiceUnavailable`` (503) when Redis is unreachable."""
    return {"jobs": await anyio.to_thread.run_sync(get_backend().ready)}


# ----------------------------------------------------------------------------------------------
# Routes

router = APIRouter(prefix="/jobs", tags=["jobs"])

_RESULT_CONTENT = {
    work.JSON: {"schema": {"type": "object", "description": "The synchronous endpoint's JSON body"}},
    work.GEOJSON: {"schema": {"type": "object", "description": "RFC 7946 FeatureCollection (features)"}},
    work.GLB: {"schema": {"type": "string", "format": "binary", "description": "Binary glTF 2.0 (texture)"}},
}


def _status_response(view: dict[str, Any], status_code: int = 200) -> JSONResponse:
    return JSONResponse(view, status_code=status_code)


def _add_submit_route(kind: str) -> None:
    needs_model = kind != "features"  # the synchronous endpoints' rule (service/app.py)

    async def submit(request: Request) -> Response:
        from .app import run_cpu  # lazily: app imports this module

        backend = get_backend()
        await anyio.to_thread.run_sync(backend.check_capacity)  # 503 before reading a large body
        inputs = await read_inputs(request, need_model=needs_model, need_camera=needs_model)
        accept = request.headers.get("accept", "")
        prepared = await run_cpu(work.prepare, kind, inputs.image, inputs.model, inputs.camera,
                                 inputs.params, accept=accept)
        view = await anyio.to_thread.run_sync(backend.submit, kind, inputs, accept, prepared)
        body = {k: view[k] for k in ("id", "kind", "status")}
        return JSONResponse(body, status_code=202, headers={"Location": f"/jobs/{view['id']}"})

    submit.__name__ = f"submit_{kind}_job"
    router.add_api_route(
        f"/{kind}", submit, methods=["POST"], status_code=202,
        summary=f"Submit a {kind} job (the asynchronous POST /{kind})",
        description=f"Same multipart body as `POST /{kind}`, validated before the answer. "
        "Answers 202 with `Location: /jobs/{id}`; poll that, then fetch `/jobs/{id}/result`.",
        response_model=JobAccepted,
        responses={
            202: {"description": "Accepted", "headers": {
                "Location": {"description": "/jobs/{id}", "schema": {"type": "string"}}}},
            **problem_responses(400, 413, 415, 422, 503),
        },
        openapi_extra=multipart_body(model=needs_model, camera=needs_model,
                                     param_classes=work.PARAM_CLASSES.get(kind, ())),
    )


for _kind in work.KINDS:
    _add_submit_route(_kind)


@router.get("/{job_id}", summary="Status of a job", response_model=JobStatus,
            responses=problem_responses(404, 503))
async def job_status(job_id: str):
    return _status_response(await anyio.to_thread.run_sync(get_backend().status, job_id))


_409_RESULT = {409: {**problem_responses(409)[409],
                     "description": "Not finished yet, or failed (the job's problem is in `error`), or cancelled"}}


@router.get("/{job_id}/result", summary="Result of a succeeded job: exactly the synchronous body",
            response_class=Response,
            responses={200: {"description": "The synchronous endpoint's body", "content": _RESULT_CONTENT},
                       **problem_responses(404, 503), **_409_RESULT})
async def job_result(job_id: str) -> Response:
    out = await anyio.to_thread.run_sync(get_backend().result, job_id)
    if isinstance(out, tuple):
        body, media_type = out
        return Response(body, media_type=media_type)
    view = out
    if view["status"] == "failed":
        err = view["error"] or {}
        return problem(409, "job-failed", f"job {job_id} failed: {err.get('detail', 'no reason recorded')}",
                       title="Job failed", job=view)
    if view["status"] == "cancelled":
        return problem(409, "job-cancelled", f"job {job_id} was cancelled", title="Job cancelled", job=view)
    return problem(409, "job-not-finished",
                   f"job {job_id} is {view['status']} ({view['progress']:.0%}); poll GET /jobs/{job_id}",
                   title="Job not finished", job=view)


_409_CANCEL = {409: {**problem_responses(409)[409], "description": "The job has already succeeded or failed"}}


@router.delete(
    "/{job_id}", summary="Cancel a queued or running job", response_model=JobStatus,
    responses={
        200: {"description": "Cancelled (or it already was)"},
        202: {"description": "A running job was asked to stop; poll GET /jobs/{id} until `cancelled`",
              "model": JobStatus},
        **problem_responses(404, 503), **_409_CANCEL,
    },
)
async def cancel_job(job_id: str) -> Response:
    view, requested = await anyio.to_thread.run_sync(get_backend().cancel, job_id)
    if view["status"] == "cancelled":
        return _status_response(view, 200)
    if not requested:
        return problem(409, "job-finished", f"job {job_id} has already {view['status']}; nothing to cancel",
                       title="Job already finished", job=view)
    return _status_response(view, 202)


__all__ = [
    "JobAccepted", "JobStatus", "JobBackend", "InProcessBackend", "RedisBackend", "router",
    "get_backend", "make_backend", "startup", "shutdown", "readiness",
]
