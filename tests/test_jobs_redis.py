"""The jobs API on the Redis backend: a real redis-server (AOF on), a real uvicorn, real worker
processes (``python -m service.worker``) -- including one killed with SIGKILL mid-job and a Redis
restart with a job still queued."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from service import jobs
from service.inputs import Inputs
from service.settings import Settings
from service.worker import TEST_SLEEP_ENV, inputs_key, result_key

from .conftest import ARTIFACTS, ROOT, LiveServer, png_bytes, rectangles_image
from .redis_server import RedisServer, require_redis_server

FINAL = {"succeeded", "failed", "cancelled"}
# Short heartbeats so that a dead worker's job is declared abandoned within ~3 s, not RQ's 90 s.
FAST_FAILOVER = {"SIDEVIEW_WORKER_HEARTBEAT_S": "1", "SIDEVIEW_WORKER_GRACE_S": "2",
                 "SIDEVIEW_WORKER_MAINTENANCE_S": "1"}


@pytest.fixture(scope="module")
def redis_srv():
    require_redis_server()
    with RedisServer() as rs:
        yield rs


@pytest.fixture(scope="module")
def first_worker(redis_srv):
    """A worker for the first test, booting while the API server boots (module scope: before it)."""
    w = WorkerProcess(redis_srv.url, "w1")
    yield w
    w.stop()


@pytest.fixture(scope="module")
def api(redis_srv):
    s = LiveServer(env={"SIDEVIEW_REDIS_URL": redis_srv.url, **FAST_FAILOVER})
    yield s
    s.stop()


@pytest.fixture()
def client(api):
    with api.client(timeout=30) as c:
        yield c


class WorkerProcess:
    """``python -m service.worker`` in its own process group (so SIGKILL takes its work horse too)."""

    def __init__(self, redis_url: str, name: str, *args: str, slow_s: float | None = None):
        self.name = name
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "SIDEVIEW_REDIS_URL": redis_url, **FAST_FAILOVER}
        env.pop(TEST_SLEEP_ENV, None)
        if slow_s:
            env[TEST_SLEEP_ENV] = str(slow_s)  # the test-only hook: sleep at each progress report
        ARTIFACTS.mkdir(exist_ok=True)
        self.log = open(ARTIFACTS / f"worker-{name}.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.worker", "--name", name, *args],
            cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )

    def children(self) -> list[int]:
        """Pids whose parent is this worker (its work horse, in its own process group)."""
        out = []
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                if ppid == self.proc.pid:
                    out.append(int(d))
        return out

    def kill(self) -> list[int]:
        """SIGKILL the worker process alone (mid-job); returns the pids of the horses it leaves."""
        horses = self.children()
        self.proc.kill()
        self.proc.wait(10)
        self.log.close()
        return horses

    def stop(self) -> None:
        if self.log.closed:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # RQ's warm shutdown
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        self.log.close()


@pytest.fixture()
def workers(redis_srv):
    started: list[WorkerProcess] = []

    def start(name: str, *args: str, slow_s: float | None = None) -> WorkerProcess:
        w = WorkerProcess(redis_srv.url, name, *args, slow_s=slow_s)
        started.append(w)
        return w

    yield start
    for w in started:
        if w.proc.poll() is None:
            w.stop()


def alive(pid: int) -> bool:
    """Running (a zombie waiting for init to reap it does not count)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def tile(seed: int) -> bytes:
    return png_bytes(rectangles_image(seed=seed))


def submit(client, image: bytes, params: dict | None = None) -> str:
    data = {"params": json.dumps(params)} if params is not None else {}
    r = client.post("/jobs/features", files={"image": ("tile.png", image, "image/png")}, data=data)
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "queued"
    return r.json()["id"]


def wait_status(client, job_id: str, statuses=FINAL, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    seen = []
    while True:
        st = client.get(f"/jobs/{job_id}").json()
        if not seen or seen[-1] != (st["status"], st["attempt"]):
            seen.append((st["status"], st["attempt"]))
        if st["status"] in statuses:
            st["history"] = seen
            return st
        assert time.monotonic() < deadline, f"job stuck: {st}, history {seen}"
        time.sleep(0.1)


def wait_workers(client, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while client.get("/readyz").json()["checks"]["jobs"]["workers"] < n:
        assert time.monotonic() < deadline, f"fewer than {n} workers registered"
        time.sleep(0.1)


def without_timings(body: dict) -> dict:
    return {k: v for k, v in body.items() if k != "timings_ms"}


def test_worker_runs_the_job_and_the_result_is_the_synchronous_body(first_worker, client, redis_srv):
    img = tile(0)
    jid = submit(client, img, {"min_length": 12})
    st = wait_status(client, jid)
    assert st["status"] == "succeeded" and st["attempt"] == 1 and st["progress"] == 1.0, st
    res = client.get(f"/jobs/{jid}/result")
    assert res.status_code == 200 and res.headers["content-type"] == "application/json"
    sync = client.post("/features", files={"image": ("t.png", img, "image/png")},
                       data={"params": json.dumps({"min_length": 12})})
    assert len(sync.json()["lines"]) >= 4
    assert without_timings(res.json()) == without_timings(sync.json())
    # The raw inputs are gone once the job ended; the result has the TTL.
    r = redis_srv.client()
    assert not r.exists(inputs_key(jid))
    assert 0 < r.ttl(result_key(jid)) <= Settings().job_ttl_s
    ready = client.get("/readyz").json()["checks"]["jobs"]
    assert ready["backend"] == "redis" and ready["redis"] == "ok" and ready["workers"] >= 1
    check = subprocess.run([sys.executable, "-m", "service.worker", "--check"], cwd=ROOT, capture_output=True,
                           env={**os.environ, "SIDEVIEW_REDIS_URL": redis_srv.url}, timeout=30)
    assert check.returncode == 0, check.stderr
    # An input that fails in the worker (here: one that skipped the API's validation) fails at
    # once with the synchronous endpoint's problem, and is not retried.
    backend = jobs.RedisBackend(redis_srv.url, Settings(redis_url=redis_srv.url))
    try:
        bad = backend.submit("features", Inputs(b"GIF89a not a tile", None, None, {}), "", None)["id"]
    finally:
        backend.close()
    st = wait_status(client, bad)
    assert st["status"] == "failed" and st["attempt"] == 1, st
    assert st["error"]["status"] == 415 and st["error"]["type"] == "/problems/unsupported-media-type", st
    assert not r.exists(inputs_key(bad))
    t0 = time.monotonic()
    first_worker.stop()  # the next tests choose their own workers
    assert first_worker.proc.returncode == 0 and time.monotonic() - t0 < 10  # a prompt warm shutdown


def test_cancel_and_workers_killed_mid_job(client, workers, redis_srv):
    slow = [workers(f"slow{i}", "--no-warmup", slow_s=1.5) for i in (1, 2)]
    wait_workers(client, 2)  # both listening, so that a and b start together and c must wait
    # --- cancelling: running jobs (their horses are stopped) and a queued one -----------------------
    a, b = submit(client, tile(1)), submit(client, tile(2))
    wait_status(client, a, {"running"}, timeout_s=40)
    wait_status(client, b, {"running"}, timeout_s=40)
    c = submit(client, tile(3))  # both workers are busy: c waits
    assert client.get(f"/jobs/{c}").json()["status"] == "queued"
    r = client.delete(f"/jobs/{c}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert not redis_srv.client().exists(inputs_key(c))
    assert 0 < redis_srv.client().ttl(f"rq:job:{c}") <= Settings().job_ttl_s  # it expires like the others
    for jid in (a, b):
        r = client.delete(f"/jobs/{jid}")
        assert r.status_code in (200, 202) and r.json()["status"] in ("running", "cancelled")
    for jid in (a, b, c):
        assert wait_status(client, jid, timeout_s=10)["status"] == "cancelled"
        assert client.get(f"/jobs/{jid}/result").json()["type"] == "/problems/job-cancelled"
    # --- SIGKILL both workers mid-job -----------------------------------------------------------
    # j1 as the API enqueues it (2 retries); j2 as a replica configured with no retries would.
    j1 = submit(client, tile(4))
    backend = jobs.RedisBackend(redis_srv.url, Settings(redis_url=redis_srv.url, job_retries=0))
    try:
        j2 = backend.submit("features", Inputs(tile(5), None, None, {}), "", None)["id"]
    finally:
        backend.close()
    for jid in (j1, j2):
        assert wait_status(client, jid, {"running"})["attempt"] == 1
    time.sleep(0.5)
    horses = [h for w in slow for h in w.kill()]
    assert len(horses) == 2, horses
    assert client.get(f"/jobs/{j1}").json()["status"] == "running"  # Redis cannot know yet
    workers("rescuer")
    # The orphaned horses notice at their next progress report and leave the jobs to the retry.
    deadline = time.monotonic() + 10
    while any(alive(h) for h in horses) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(h) for h in horses), "an orphaned horse kept computing"
    # After the heartbeat grace, j1 is retried on the rescuer; j2, out of retries, fails with a reason.
    st = wait_status(client, j1, timeout_s=40)
    assert st["status"] == "succeeded" and st["attempt"] == 2, st
    res = client.get(f"/jobs/{j1}/result")
    assert res.status_code == 200 and res.json()["image"]["width"] == 256
    st = wait_status(client, j2, timeout_s=10)
    assert st["status"] == "failed", st
    assert st["error"]["type"] == "/problems/worker-lost" and "Abandoned" in st["error"]["detail"], st
    body = client.get(f"/jobs/{j2}/result").json()
    assert body["status"] == 409 and body["type"] == "/problems/job-failed"
    for w in slow:  # neither killed worker finished its job after all
        log = (ARTIFACTS / f"worker-{w.name}.log").read_text().splitlines()
        assert not [ln for ln in log if (j1 in ln or j2 in ln) and "Successfully completed" in ln]


def test_a_queued_job_survives_a_redis_restart(client, workers, redis_srv):
    img = tile(5)
    jid = submit(client, img)  # no worker is running: it stays queued
    assert client.get(f"/jobs/{jid}").json()["status"] == "queued"
    redis_srv.stop()
    # Meanwhile the API says what is wrong, as 503 problems, and the worker health check fails.
    r = client.get("/readyz")
    assert r.status_code == 503 and r.headers["content-type"].startswith("application/problem+json")
    assert client.get(f"/jobs/{jid}").status_code == 503
    r = client.post("/jobs/features", files={"image": ("t.png", img, "image/png")})
    assert r.status_code == 503, r.text
    check = subprocess.run([sys.executable, "-m", "service.worker", "--check"], cwd=ROOT, capture_output=True,
                           env={**os.environ, "SIDEVIEW_REDIS_URL": redis_srv.url}, timeout=30)
    assert check.returncode == 1
    redis_srv.start()  # reloads the AOF
    assert client.get("/readyz").status_code == 200
    assert client.get(f"/jobs/{jid}").json()["status"] == "queued"
    w = workers("after-restart", "--burst")
    st = wait_status(client, jid, timeout_s=30)
    assert st["status"] == "succeeded", st
    assert w.proc.wait(30) == 0  # --burst: it leaves once the queue is empty
    assert client.get(f"/jobs/{jid}/result").json()["image"]["width"] == 256


def test_metrics_count_jobs_from_redis(client):
    deadline = time.monotonic() + 3 * jobs.METRICS_REFRESH_S
    while True:
        text = client.get("/metrics").text
        lines = {ln.split(" ")[0]: float(ln.split(" ")[1]) for ln in text.splitlines()
                 if ln.startswith("sideview_jobs{") or ln.startswith("sideview_queue_depth")}
        if lines.get('sideview_jobs{status="succeeded"}', 0) >= 3:
            break
        assert time.monotonic() < deadline, lines
        time.sleep(0.5)
    assert lines["sideview_queue_depth"] == 0
    assert lines['sideview_jobs{status="cancelled"}'] >= 1


def test_a_work_horse_turns_numpy_huge_pages_off_unless_configured(monkeypatch):
    # Each job runs in a fresh fork: all its large arrays are fresh memory, which on VMs with
    # free page reporting costs a host fault per 2 MB huge page (see worker.set_huge_pages).
    from rq import Worker as RQWorker

    from service import worker as wk

    try:
        from numpy._core.multiarray import _get_madvise_hugepage
    except ImportError:  # pragma: no cover - numpy < 2
        from numpy.core.multiarray import _get_madvise_hugepage
    before = _get_madvise_hugepage()
    ran = []
    monkeypatch.setattr(RQWorker, "main_work_horse", lambda self, job, queue: ran.append(_get_madvise_hugepage()))
    w = wk.SideviewWorker.__new__(wk.SideviewWorker)  # the hook only: no Redis needed
    try:
        monkeypatch.delenv("SIDEVIEW_JOB_HUGE_PAGES", raising=False)
        wk.get_settings.cache_clear()
        w.main_work_horse(None, None)
        monkeypatch.setenv("SIDEVIEW_JOB_HUGE_PAGES", "true")
        wk.get_settings.cache_clear()
        w.main_work_horse(None, None)
        assert ran == [False, True]
        assert wk.set_huge_pages(False) and not _get_madvise_hugepage()
        # and numpy then maps a large array without huge pages (where the kernel has THP)
        thp = "/sys/kernel/mm/transparent_hugepage/enabled"
        if os.path.exists(thp) and "[madvise]" in open(thp).read():  # ("always": THP regardless)
            code = ("import numpy as np; from service.worker import set_huge_pages; set_huge_pages(False); "
                    "a = np.ones(64 << 20, np.uint8); "
                    "print([l.split()[1] for l in open('/proc/self/smaps_rollup') if l.startswith('AnonHuge')][0])")
            out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert out.returncode == 0 and out.stdout.strip() == "0", out
    finally:
        wk.set_huge_pages(before)
        wk.get_settings.cache_clear()
        wk._horse_parent = None
