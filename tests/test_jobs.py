"""The jobs API on the in-process backend (no Redis), through a live uvicorn, and the backend's
own rules (TTL eviction, failures as problems, the time limit) on a fake clock."""
from __future__ import annotations

import json
import time

import pytest

from pipeline.errors import ParameterError
from service import jobs, work
from service.worker import TEST_SLEEP_ENV

from .conftest import LiveServer, png_bytes, rectangles_image

FINAL = {"succeeded", "failed", "cancelled"}


def tile(seed: int = 0) -> bytes:
    return png_bytes(rectangles_image(seed=seed))


def submit(client, image: bytes, params: dict | None = None, headers=None, kind="features"):
    data = {"params": json.dumps(params)} if params is not None else {}
    return client.post(f"/jobs/{kind}", files={"image": ("tile.png", image, "image/png")}, data=data,
                       headers=headers or {})


def wait_status(client, job_id: str, statuses=FINAL, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        r = client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        st = r.json()
        if st["status"] in statuses:
            return st
        assert time.monotonic() < deadline, f"job stuck at {st}"
        time.sleep(0.05)


def without_timings(body: dict) -> dict:
    body = dict(body)
    body.pop("timings_ms", None)
    if "properties" in body:
        body["properties"] = {k: v for k, v in body["properties"].items() if k != "timings_ms"}
    return body


def assert_problem(r, status: int, slug: str | None = None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["detail"]
    if slug:
        assert body["type"] == f"/problems/{slug}", body
    return body


def test_job_result_is_the_synchronous_body(client):
    img = tile()
    r = submit(client, img, {"min_length": 12})
    assert r.status_code == 202, r.text
    acc = r.json()
    assert acc["kind"] == "features" and acc["status"] == "queued" and len(acc["id"]) == 32
    assert r.headers["location"] == f"/jobs/{acc['id']}"
    st = wait_status(client, acc["id"])
    assert st["status"] == "succeeded", st
    assert st["progress"] == 1.0 and st["error"] is None and st["stage"] == "done"
    assert st["created"].endswith("Z") and st["updated"] >= st["created"]
    res = client.get(f"/jobs/{acc['id']}/result")
    assert res.status_code == 200 and res.headers["content-type"] == "application/json"
    sync = client.post("/features", files={"image": ("t.png", img, "image/png")},
                       data={"params": json.dumps({"min_length": 12})})
    assert sync.status_code == 200
    got, want = res.json(), sync.json()
    assert len(want["lines"]) >= 4 and len(want["parallelograms"]) >= 1  # a real result, not empty
    assert without_timings(got) == without_timings(want)


def test_geojson_job_keeps_the_media_type(client):
    r = submit(client, tile(1), headers={"Accept": "application/geo+json"})
    assert r.status_code == 202
    assert wait_status(client, r.json()["id"])["status"] == "succeeded"
    res = client.get(f"/jobs/{r.json()['id']}/result")
    assert res.headers["content-type"] == "application/geo+json"
    assert res.json()["type"] == "FeatureCollection"


def test_bad_inputs_get_the_synchronous_4xx_before_any_202(client):
    # Undecodable image: 400, the same problem type as POST /features.
    bad = submit(client, b"\x89PNG\r\n\x1a\n" + b"\0" * 50)
    sync = client.post("/features", files={"image": ("t.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 50, "image/png")})
    assert_problem(bad, 400)
    assert bad.json()["type"] == sync.json()["type"]
    # An unknown parameter: 422.
    assert_problem(submit(client, tile(), {"no_such_param": 1}), 422, "invalid-params")
    # Not multipart: 415.
    assert_problem(client.post("/jobs/features", content=b"{}", headers={"content-type": "application/json"}), 415)
    # No image part: 422.
    assert_problem(client.post("/jobs/features", files={"params": (None, "{}")}), 422)
    # Nothing was queued by any of them.
    metrics = client.get("/metrics").text
    assert 'sideview_queue_depth 0.0' in metrics


def test_unknown_ids_are_404(client):
    for path in ("/jobs/0123456789abcdef0123456789abcdef", "/jobs/nonsense", "/jobs/0123456789abcdef0123456789abcdef/result"):
        assert_problem(client.get(path), 404, "not-found")
    assert_problem(client.delete("/jobs/0123456789abcdef0123456789abcdef"), 404, "not-found")
    # An unknown kind is no submit route at all.
    assert client.post("/jobs/nonsense", files={"image": ("t.png", tile(), "image/png")}).status_code == 405


def test_finished_job_cannot_be_cancelled(client):
    r = submit(client, tile(2))
    jid = r.json()["id"]
    assert wait_status(client, jid)["status"] == "succeeded"
    body = assert_problem(client.delete(f"/jobs/{jid}"), 409, "job-finished")
    assert body["job"]["status"] == "succeeded"


def test_readyz_and_metrics_report_the_in_process_backend(client):
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json()["checks"]["jobs"]["backend"] == "in-process"
    text = client.get("/metrics").text
    for s in ("queued", "running", "succeeded", "failed", "cancelled"):
        assert f'sideview_jobs{{status="{s}"}}' in text


def test_openapi_documents_every_job_status(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for kind in work.KINDS:
        post = paths[f"/jobs/{kind}"]["post"]
        assert {"202", "400", "413", "415", "422", "503"} <= set(post["responses"])
        assert "Location" in post["responses"]["202"]["headers"]
        assert "multipart/form-data" in post["requestBody"]["content"]
        required = post["requestBody"]["content"]["multipart/form-data"]["schema"]["required"]
        assert ("model" in required) == (kind != "features")
        assert post["requestBody"] == paths[f"/{kind}"]["post"]["requestBody"]  # the same body as the sync form
    get = paths["/jobs/{job_id}"]["get"]
    assert {"200", "404"} <= set(get["responses"])
    schema = spec["components"]["schemas"]["JobStatus"]
    assert set(schema["properties"]["status"]["enum"]) == {"queued", "running", "succeeded", "failed", "cancelled"}
    res = paths["/jobs/{job_id}/result"]["get"]["responses"]
    assert {"200", "404", "409"} <= set(res)
    assert {"application/json", "application/geo+json", "model/gltf-binary"} <= set(res["200"]["content"])
    assert {"200", "202", "404", "409"} <= set(paths["/jobs/{job_id}"]["delete"]["responses"])


@pytest.fixture(scope="module")
def slow_server():
    """One job thread, 0.7 s asleep at every progress report (the test-only hook): jobs visibly run."""
    s = LiveServer(env={TEST_SLEEP_ENV: "0.7", "SIDEVIEW_JOB_THREADS": "1", "SIDEVIEW_JOB_QUEUE_LIMIT": "2"})
    yield s
    s.stop()


def test_cancel_queued_and_running_jobs_and_queue_limit(slow_server):
    with slow_server.client() as c:
        a = submit(c, tile(3)).json()["id"]
        wait_status(c, a, {"running"})
        b = submit(c, tile(4)).json()["id"]
        d = submit(c, tile(5)).json()["id"]
        # Two waiting already: the third is refused with 503, nothing is silently dropped.
        assert_problem(submit(c, tile(6)), 503, "unavailable")
        # While a job runs, its result is a 409 that says so.
        body = assert_problem(c.get(f"/jobs/{a}/result"), 409, "job-not-finished")
        assert body["job"]["status"] == "running"
        # A queued job is cancelled at once.
        r = c.delete(f"/jobs/{b}")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert_problem(c.get(f"/jobs/{b}/result"), 409, "job-cancelled")
        # A running one is asked to stop (202) and stops at its next progress report.
        r = c.delete(f"/jobs/{a}")
        assert r.status_code == 202 and r.json()["status"] == "running"
        assert wait_status(c, a, timeout_s=10)["status"] == "cancelled"
        r = c.delete(f"/jobs/{a}")  # idempotent
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        # The pool moves on to the next job, which runs to the end.
        assert wait_status(c, d, timeout_s=20)["status"] == "succeeded"
        text = c.get("/metrics").text
        assert 'sideview_jobs{status="cancelled"} 2.0' in text
        assert 'sideview_jobs{status="succeeded"} 1.0' in text


# --- the backend itself, without a server -------------------------------------------------------


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _wait_backend(backend, job_id, timeout_s=30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while (st := backend.status(job_id))["status"] not in FINAL:
        assert time.monotonic() < deadline, st
        time.sleep(0.02)
    return st


def _prepared():
    return work.prepare("features", tile(7), None, None, {})


def test_finished_jobs_are_evicted_after_the_ttl():
    clock = FakeClock()
    b = jobs.InProcessBackend(threads=1, ttl_s=60, queue_limit=10, timeout_s=600, clock=clock)
    try:
        jid = b.submit("features", None, "", _prepared())["id"]
        assert _wait_backend(b, jid)["status"] == "succeeded"
        body, media = b.result(jid)
        assert media == "application/json" and json.loads(body)["image"]["width"] == 256
        clock.t += 59
        assert b.status(jid)["status"] == "succeeded"
        clock.t += 2
        with pytest.raises(jobs.NotFound):
            b.status(jid)
        assert b.counts() == ({"queued": 0, "running": 0, "succeeded": 0, "failed": 0, "cancelled": 0}, 0)
    finally:
        b.close()


@pytest.mark.parametrize("exc, status, slug", [
    (ParameterError("params.x is out of range"), 422, "invalid-params"),
    (RuntimeError("secret internals"), 500, "internal"),
])
def test_a_failing_job_reports_its_problem(monkeypatch, exc, status, slug):
    def boom(prep, progress=None):
        progress("edges", 0.1)
        raise exc

    monkeypatch.setattr(work, "execute", boom)
    b = jobs.InProcessBackend(threads=1, ttl_s=60, queue_limit=10, timeout_s=600)
    try:
        jid = b.submit("features", None, "", _prepared())["id"]
        st = _wait_backend(b, jid)
        assert st["status"] == "failed" and st["stage"] == "edges"
        assert st["error"]["status"] == status and st["error"]["type"] == f"/problems/{slug}"
        assert "secret" not in st["error"]["detail"]  # a 500 never shows internals
        assert b.result(jid)["status"] == "failed"
    finally:
        b.close()


def test_the_job_time_limit_stops_a_job_at_a_progress_report():
    b = jobs.InProcessBackend(threads=1, ttl_s=60, queue_limit=10, timeout_s=1e-6)
    try:
        jid = b.submit("features", None, "", _prepared())["id"]
        st = _wait_backend(b, jid)
        assert st["status"] == "failed" and st["error"]["status"] == 503
        assert "job_timeout_s" in st["error"]["detail"]
    finally:
        b.close()
