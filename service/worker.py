"""The job worker: ``python -m service.worker`` runs the jobs that API replicas put on Redis.

    SIDEVIEW_REDIS_URL=redis://localhost:6379/0 python -m service.worker           # forever
    SIDEVIEW_REDIS_URL=... python -m service.worker --burst                        # until the queue is empty
    SIDEVIEW_REDIS_URL=... python -m service.worker --check                        # exit 0 when Redis answers

The queue is RQ's (one Redis list plus its registries). A job carries only its id; everything else
lives in Redis next to it, so that any worker on any machine can run it and any API replica can
answer for it:

- ``sideview:job:{id}:inputs`` (hash: kind, image, model, camera, params, accept) -- the raw bytes
  the client posted, re-validated and run here by ``work.run``; deleted once the job has ended;
- ``sideview:job:{id}:result`` (hash: body, media_type) -- exactly the synchronous endpoint's body;
- ``sideview:job:{id}:cancel`` -- set by ``DELETE /jobs/{id}``, checked at every progress report;
- the RQ job hash, whose ``meta`` holds kind, progress, stage, the problem of a failure, timestamps.

Every key has a TTL (``job_ttl_s``), so Redis does not fill up with old jobs.

Nothing accepted is lost. RQ runs each job in a forked "work horse" while the worker process beats
a heartbeat for it. If the horse dies (OOM killer, a crash in a native kernel), the worker sees it
and retries the job; if the whole worker dies (SIGKILL, a lost machine), the heartbeat stops and
the next maintenance pass of any worker -- or of an API replica asked about the job -- retries it
(RQ's ``StartedJobRegistry.cleanup``); a horse whose worker died exits at its next progress
report rather than race the retry. After ``job_retries`` retries the job fails with a reason.
A job that fails because of its input (a 4xx of the synchronous endpoint) or a bug is not retried:
the same input would fail the same way.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from datetime import datetime, timezone
from http import HTTPStatus
from typing import Any

import redis
from rq import Queue, Worker
from rq.job import Job, get_current_job
from rq.timeouts import JobTimeoutException

# ``work`` (the pipeline, numba, OpenCV) and ``errors`` (FastAPI) are imported where used, so that
# ``--check`` -- the container health check, run every 30 s -- starts in a fraction of a second.
from .settings import Settings, get_settings

log = logging.getLogger("sideview.worker")

#: The one RQ queue every API replica enqueues to and every worker listens on.
QUEUE = "sideview"
#: The function RQ runs for a job, by name, so that enqueuing needs no import of the worker side.
PERFORM = "service.worker.perform"
KEY_PREFIX = "sideview:job:"

#: TEST-ONLY hook, off unless this environment variable is set: seconds to sleep at every progress
#: report, so that tests can kill a worker or cancel a job while it is visibly running.
TEST_SLEEP_ENV = "SIDEVIEW_TEST_PROGRESS_SLEEP_S"

#: Progress is written to Redis at most this often (a stage change is always written).
PROGRESS_WRITE_INTERVAL_S = 0.5


def inputs_key(job_id: str) -> str:
    return f"{KEY_PREFIX}{job_id}:inputs"


def result_key(job_id: str) -> str:
    return f"{KEY_PREFIX}{job_id}:result"


def cancel_key(job_id: str) -> str:
    return f"{KEY_PREFIX}{job_id}:cancel"


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def iso(dt: datetime | None) -> str | None:
    """ISO 8601 in UTC with a ``Z``, millisecond precision (RQ's datetimes may be naive UTC)."""
    if dt is None:
        return None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.astimezone(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class JobCancelled(Exception):
    """Raised from a progress callback when the job was cancelled (``DELETE /jobs/{id}``)."""


def problem_of(exc: BaseException) -> dict[str, Any]:
    """The RFC 9457 problem a failed job reports: the same table as the synchronous endpoints."""
    from .errors import status_for

    status, slug = status_for(exc)
    if status >= 500 and slug == "internal":
        # Like the synchronous endpoints: no internals to the client, the traceback to the log.
        log.error("job failed with an internal error", exc_info=exc)
        return {"type": "/problems/internal", "title": HTTPStatus(500).phrase, "status": 500,
                "detail": f"internal error ({type(exc).__name__}); the job id identifies it in the worker logs"}
    return {"type": f"/problems/{slug}", "title": getattr(exc, "title", None) or HTTPStatus(status).phrase,
            "status": status, "detail": str(exc)}


def worker_lost_problem(reason: str) -> dict[str, Any]:
    """The problem of a job whose worker died more often than it may be retried."""
    return {"type": "/problems/worker-lost", "title": "Worker lost", "status": 503,
            "detail": f"the worker running this job died and the job was not retried again: {reason}"}


def slowdown_for_tests() -> None:
    """TEST-ONLY: sleep when ``SIDEVIEW_TEST_PROGRESS_SLEEP_S`` is set (never in production)."""
    delay = os.environ.get(TEST_SLEEP_ENV)
    if delay:
        time.sleep(float(delay))


def connect(url: str, *, timeout_s: float = 60.0, retries: int | None = None) -> redis.Redis:
    """A Redis client for RQ (bytes, not decoded). ``retries=0`` for quick health checks."""
    kwargs: dict[str, Any] = {}
    if retries is not None:
        from redis.backoff import NoBackoff
        from redis.retry import Retry as RedisRetry

        kwargs["retry"] = RedisRetry(NoBackoff(), retries)
    return redis.Redis.from_url(
        url, socket_connect_timeout=min(timeout_s, 5.0), socket_timeout=timeout_s,
        health_check_interval=30, **kwargs,
    )


def store_inputs(pipe: Any, job_id: str, kind: str, image: bytes | None, model: bytes | None,
                 camera: Any, params: dict | None, accept: str, ttl_s: int) -> None:
    """Queue the commands that store a job's raw inputs (on a pipeline, with the enqueue)."""
    fields: dict[str, bytes | str] = {
        "kind": kind,
        "camera": json.dumps(camera),
        "params": json.dumps(params or {}),
        "accept": accept or "",
    }
    if image is not None:
        fields["image"] = image
    if model is not None:
        fields["model"] = model
    pipe.hset(inputs_key(job_id), mapping=fields)
    pipe.expire(inputs_key(job_id), ttl_s)


def load_inputs(conn: redis.Redis, job_id: str) -> dict[str, Any] | None:
    raw = conn.hgetall(inputs_key(job_id))
    if not raw:
        return None
    text = {k.decode(): v for k, v in raw.items()}
    return {
        "kind": text["kind"].decode(),
        "image": text.get("image"),
        "model": text.get("model"),
        "camera": json.loads(text["camera"]),
        "params": json.loads(text["params"]),
        "accept": text["accept"].decode(),
    }


#: In a work horse: the pid of the worker process that forked it (set by SideviewWorker).
_horse_parent: int | None = None


def _exit_if_orphaned() -> None:
    """A horse whose worker died stops at its next progress report, leaving the job as it is.

    The job then looks abandoned (no heartbeat) and is retried elsewhere; computing on would only
    race the retry. ``os._exit`` so that no RQ handler marks the job finished or failed.
    """
    if _horse_parent is not None and os.getppid() != _horse_parent:
        log.warning("worker %d is gone; abandoning the job to its retry", _horse_parent)
        os._exit(70)


def set_huge_pages(enabled: bool) -> bool:
    """Whether numpy asks for transparent huge pages (``madvise``) for its large arrays, in this
    process from now on; False if this numpy has no such switch.

    Why a job turns them off by default: each job runs in a freshly forked horse, so all its
    large arrays are fresh memory, and where the VM hands free memory back to its host (free
    page reporting, which Linux does in 2 MB blocks) every fresh huge page is backed by the host
    on first touch. Measured on such a VM (`python -m bench.bench_jobs`): a /features job on the
    dense 4096^2 tile spent ~1.2 s of system time faulting in huge pages, ~0.2 s with 4 KB pages
    (2.4 -> 1.3 s a job). A long-lived API process keeps its pages in the scratch pool and keeps
    huge pages (its warm requests are ~10 % faster with them).
    """
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # pragma: no cover - numpy < 2
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return False
    _set_madvise_hugepage(bool(enabled))
    return True


class _ProgressWriter:
    """The progress callback of a job in a work horse: job meta in Redis, and the cancel flag."""

    def __init__(self, job: Job):
        self.job = job
        self.last_write = 0.0
        self.last_stage: str | None = None

    def __call__(self, stage: str, fraction: float) -> None:
        slowdown_for_tests()
        _exit_if_orphaned()
        if self.job.connection.exists(cancel_key(self.job.id)):
            raise JobCancelled(f"cancelled at stage {stage!r}")
        now = time.monotonic()
        if stage == self.last_stage and now - self.last_write < PROGRESS_WRITE_INTERVAL_S:
            return
        self.write(stage, fraction)

    def write(self, stage: str | None, fraction: float) -> None:
        self.job.meta.update(stage=stage, progress=float(min(max(fraction, 0.0), 1.0)), updated=iso(utcnow()))
        self.job.save_meta()
        self.last_write, self.last_stage = time.monotonic(), stage


def _fail_without_retry(job: Job, problem: dict[str, Any] | None, *, cancelled: bool = False) -> None:
    """Record why the job failed and make sure RQ does not retry it (retries are for dead workers).

    ``get_current_job()`` is the very object RQ's failure handling looks at, so setting
    ``retries_left`` here is what stops the retry.
    """
    job.retries_left = 0
    job.meta.update(error=problem, cancelled=cancelled, updated=iso(utcnow()))
    job.save_meta()
    job.connection.delete(inputs_key(job.id))


def perform(job_id: str) -> str:
    """The RQ job function: run one job from its stored inputs; returns the result's media type.

    The result itself is stored under ``result_key(job_id)`` (bytes, with the TTL), not as RQ's
    pickled return value, so that an API replica reads it without unpickling anything.
    """
    from . import work

    job = get_current_job()
    if job is None or job.id != job_id:
        raise RuntimeError("perform() runs only inside an RQ work horse")
    conn = job.connection
    settings = get_settings()
    progress = _ProgressWriter(job)
    retries = int(job.meta.get("retries") or 0)
    left = job.retries_left if job.retries_left is not None else retries
    # Recorded now: _fail_without_retry zeroes retries_left, which would then miscount.
    job.meta.update(error=None, attempt=max(1, retries - left + 1))
    progress.write("starting", 0.0)  # a retried job starts over
    inputs = load_inputs(conn, job_id)
    if inputs is None:
        problem = {"type": "/problems/inputs-expired", "title": "Inputs expired", "status": 410,
                   "detail": f"the job's inputs were no longer in Redis (kept {settings.job_ttl_s} s)"}
        _fail_without_retry(job, problem)
        raise RuntimeError(problem["detail"])
    try:
        if conn.exists(cancel_key(job_id)):
            raise JobCancelled("cancelled before it started")
        body, media_type = work.run(
            inputs["kind"], inputs["image"], inputs["model"], inputs["camera"], inputs["params"],
            accept=inputs["accept"], progress=progress,
        )
    except JobCancelled:
        _fail_without_retry(job, None, cancelled=True)
        raise
    except JobTimeoutException:  # RQ's alarm after job_timeout_s: the same input would time out again
        _fail_without_retry(job, {"type": "/problems/unavailable", "title": "Job timed out", "status": 503,
                                  "detail": f"the job exceeded job_timeout_s = {settings.job_timeout_s} s"})
        raise
    except Exception as exc:
        _fail_without_retry(job, problem_of(exc))
        raise
    with conn.pipeline() as pipe:
        pipe.hset(result_key(job_id), mapping={"body": body, "media_type": media_type})
        pipe.expire(result_key(job_id), settings.job_ttl_s)
        pipe.delete(inputs_key(job_id), cancel_key(job_id))
        pipe.execute()
    progress.write("done", 1.0)
    return media_type


def on_stopped(job: Job, connection: redis.Redis, *args: Any, **kwargs: Any) -> None:
    """RQ callback after ``send_stop_job_command`` killed the horse: free the inputs now."""
    connection.delete(inputs_key(job.id))


class SideviewWorker(Worker):
    """RQ's forking worker with a configurable heartbeat grace.

    RQ declares a job abandoned ``job_monitoring_interval + 60`` s after its last heartbeat; the
    60 is fixed in RQ. Here it is ``worker_grace_s``, so that deployments (and tests) choose how
    soon a job of a dead worker is retried.
    """

    grace_s: int = 60
    #: How long the command-channel thread blocks in one read (RQ uses 60 s).
    pubsub_poll_s: float = 1.0

    def subscribe(self):
        # Why: RQ reads its command channel (stop-job, shutdown) on a thread with 60 s blocking
        # reads, and redis-py >= 8 joins that thread, without a timeout, when the worker exits:
        # a lost race there made a stopping worker hang for up to a minute. Same subscription,
        # with reads of pubsub_poll_s; a command still arrives at once.
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(
            sleep_time=self.pubsub_poll_s, daemon=True, exception_handler=self._pubsub_exception_handler
        )

    def main_work_horse(self, job: Job, queue: Queue):
        global _horse_parent
        _horse_parent = os.getppid()
        set_huge_pages(get_settings().job_huge_pages)
        super().main_work_horse(job, queue)

    def get_heartbeat_ttl(self, job: Job, working_time: float = 0.0) -> int:
        interval = self.job_monitoring_interval
        if job.timeout and job.timeout > 0:
            interval = min(job.timeout - working_time, interval)
        return max(1, int(interval)) + self.grace_s


def build_worker(conn: redis.Redis, settings: Settings, name: str | None = None) -> SideviewWorker:
    queue = Queue(QUEUE, connection=conn)
    # RQ runs maintenance only between blocking dequeues of (worker_ttl - 15) s: bound those by the
    # maintenance interval so an idle worker still looks for abandoned jobs that often.
    worker_ttl = max(settings.worker_maintenance_s + 15, 3 * settings.worker_heartbeat_s, 16)
    worker = SideviewWorker(
        [queue], connection=conn, name=name,
        maintenance_interval=settings.worker_maintenance_s,
        job_monitoring_interval=settings.worker_heartbeat_s,
        worker_ttl=worker_ttl,
        default_result_ttl=settings.job_ttl_s,
    )
    worker.grace_s = settings.worker_grace_s
    return worker


def check(url: str) -> tuple[bool, str]:
    """Is Redis reachable (for the compose healthcheck)?"""
    try:
        conn = connect(url, timeout_s=2.0, retries=0)
        conn.ping()
        n = Worker.count(connection=conn)
    except redis.exceptions.RedisError as exc:
        return False, f"redis at {url} is unreachable: {exc}"
    return True, f"redis at {url} answers; {n} worker(s) registered"


def warm_up() -> None:
    """Compile/load the numba kernels once in the worker process, before any horse is forked.

    Each job runs in a fresh fork; without this every fork would load the JIT cache again.
    """
    import cv2
    import numpy as np

    from . import work

    img = np.full((64, 64), 40, np.uint8)
    img[16:48, 12:52] = 200
    ok, buf = cv2.imencode(".png", img)
    t0 = time.perf_counter()
    try:
        work.run("features", buf.tobytes(), None, None, {})
    except Exception:  # a warm-up failure must not keep the worker from serving
        log.warning("warm-up failed; jobs will compile on first use", exc_info=True)
        return
    log.info("warm-up done in %.2f s", time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m service.worker",
        description="Run Sideview jobs from the Redis queue at SIDEVIEW_REDIS_URL.",
    )
    ap.add_argument("--check", action="store_true", help="exit 0 when Redis is reachable, 1 otherwise")
    ap.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    ap.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs")
    ap.add_argument("--name", default=None, help="worker name (default: random)")
    ap.add_argument("--no-warmup", action="store_true", help="skip the JIT warm-up at start")
    args = ap.parse_args(argv)
    settings = get_settings()
    if not settings.redis_url:
        print("SIDEVIEW_REDIS_URL is not set: the worker needs Redis (without it the API runs jobs "
              "in-process)", file=sys.stderr)
        return 2
    if args.check:
        ok, msg = check(settings.redis_url)
        print(msg, file=sys.stderr)
        return 0 if ok else 1
    logging.basicConfig(level=settings.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from . import work  # noqa: F401  -- imported once here, inherited by every forked horse
    from pipeline.scratch import set_scratch_limits

    # (each job runs in a fresh fork: its scratch pool starts empty, as its memory does)
    set_scratch_limits(max_bytes=settings.scratch_max_mib << 20)

    if not args.no_warmup:
        warm_up()
    conn = connect(settings.redis_url, timeout_s=60.0)
    worker = build_worker(conn, settings, name=args.name)
    worker.work(burst=args.burst, max_jobs=args.max_jobs, logging_level=settings.log_level.upper())
    return 0


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy: RQ imports ``service.worker`` by name
    # for ``perform``, and the horse's state (_horse_parent) must live in that one module.
    from service.worker import main as _main

    sys.exit(_main())
