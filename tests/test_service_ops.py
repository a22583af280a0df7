"""Operations: the event loop stays free during heavy work, the time budget, metrics, request ids."""
from __future__ import annotations

import threading
import time

import numpy as np

from .conftest import LiveServer, png_bytes


def _busy_tile(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.normal(128, 40, (n, n)).clip(0, 255).astype(np.uint8)
    return png_bytes(img)


def test_health_answers_during_long_request(server):
    tile = _busy_tile(3072)
    result = {}

    def heavy():
        with server.client(timeout=300) as c:
            t0 = time.perf_counter()
            result["r"] = c.post("/features", files={"image": ("t.png", tile)})
            result["s"] = time.perf_counter() - t0

    th = threading.Thread(target=heavy)
    th.start()
    latencies = []
    with server.client(timeout=5) as c:
        time.sleep(0.3)
        while th.is_alive() and len(latencies) < 200:
            t0 = time.perf_counter()
            assert c.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - t0)
            time.sleep(0.05)
    th.join()
    assert result["r"].status_code == 200
    assert latencies, "the heavy request finished before any health check"
    assert max(latencies) < 0.5, f"health check took {max(latencies):.3f} s during a {result['s']:.1f} s request"


def test_time_budget_gives_503():
    srv = LiveServer(env={"SIDEVIEW_REQUEST_TIMEOUT_S": "0.05"})
    try:
        with srv.client() as c:
            t0 = time.perf_counter()
            r = c.post("/features", files={"image": ("t.png", _busy_tile(2048, 1))})
            took = time.perf_counter() - t0
            assert r.status_code == 503, r.text[:300]
            assert r.headers["content-type"].startswith("application/problem+json")
            assert "budget" in r.json()["detail"]
            assert took < 5
            assert c.get("/healthz").status_code == 200
    finally:
        srv.stop()


def test_metrics_and_request_ids(client):
    client.post("/features", files={"image": ("t.png", _busy_tile(64))})
    ids = {client.get("/healthz").headers["x-request-id"] for _ in range(3)}
    assert len(ids) == 3
    text = client.get("/metrics").text
    assert 'sideview_requests_total{endpoint="/features",method="POST",status="200"}' in text
    assert "sideview_request_duration_seconds_bucket" in text
    assert "sideview_jobs" in text and "sideview_queue_depth" in text


def test_model_cache_reuses_parsed_models():
    from pipeline.dxf import DxfLoadParams
    from pipeline.model_build import GeometryParams
    from service import work

    from .dxf_fixtures import box_3dfaces

    data = box_3dfaces()
    a = work.load_model(data, 1000, DxfLoadParams(), GeometryParams())
    b = work.load_model(bytes(data), 1000, DxfLoadParams(), GeometryParams())
    c = work.load_model(data, 1000, DxfLoadParams(circle_segments=16), GeometryParams())
    d = work.load_model(box_3dfaces(size=(5.0, 5.0, 5.0)), 1000, DxfLoadParams(), GeometryParams())
    assert a is b and a is not c and a is not d
    assert len(a.faces) == 6 and d.bounds()[1, 2] == 5.0
