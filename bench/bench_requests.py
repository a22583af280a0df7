"""Whole HTTP requests, one at a time, against a real uvicorn: what a GIS backend waits for.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_requests              # 10 requests per row
    .venv/bin/python -m bench.bench_requests --repeat 20 --buildings 60

The pipeline benchmarks (``bench_match``, ``bench_features``, ``bench_texture``) time the library
calls; this one times what the client sees: multipart upload over loopback, decoding the tile,
parsing the DXF, the pipeline, serialising the answer. One uvicorn worker, one client,
sequential requests (no queueing), after a warm-up request per endpoint.

Rows:

* ``/match`` on a 1024^2 simulated tile with a procedural city of ``--buildings`` buildings
  (~1,500 triangles at 90; the issue's "~1,500-triangle model"), guess off by (20, -15) px,
  search radius 64 -- once with the DXF model cache warm (the same DXF posted again: the
  service keys parsed models by SHA-256) and once cold (every request's DXF differs by a
  comment, so it is parsed each time);
* ``/match`` without a guess (whole tile);
* ``/features`` and ``/texture`` (with u0, v0 given) on the same tile.

Printed per row: median, 90th percentile and maximum wall time (ms) and the body size, plus the
answer's error against the simulator's true (u0, v0) for ``/match``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from bench.load import live_server

ROOT = Path(__file__).resolve().parents[1]


def _inputs(buildings: int, seed: int):
    sys.path.insert(0, str(ROOT))
    import cv2

    from pipeline.dxf import export_dxf
    from pipeline.simulate import simulate_scene

    sc = simulate_scene(seed, size=(1024, 1024), offset=(3000.0, 500.0), n_buildings=buildings)
    ok, png = cv2.imencode(".png", sc.image_rgb[:, :, ::-1])
    assert ok
    cam = sc.camera
    tris = int(sc.model.triangles()[0].shape[0])
    return png.tobytes(), export_dxf(sc.model, "3dface"), cam, tris


def _camera_json(cam, du: float | None, dv: float | None) -> str:
    c = {"focal_px": cam.focal_px, "center": [float(x) for x in cam.center]}
    if du is not None:
        c.update(u0=cam.u0 + du, v0=cam.v0 + dv)
    return json.dumps(c)


def _with_comment(dxf: bytes, i: int) -> bytes:
    # A DXF comment (group code 999) at the top changes the SHA-256, not the geometry.
    return f"999\nsideview bench request {i}\n".encode() + dxf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--buildings", type=int, default=90)
    ap.add_argument("--seed", type=int, default=7777)
    a = ap.parse_args(argv)

    png, dxf, cam, tris = _inputs(a.buildings, a.seed)
    rows = []
    with live_server(1) as (url, _):
        guess = _camera_json(cam, 20.0, -15.0)
        exact = _camera_json(cam, 0.0, 0.0)
        noguess = _camera_json(cam, None, None)
        cases = [
            ("/match warm model cache", "/match", lambda i: dxf, guess),
            ("/match cold (DXF parsed)", "/match", lambda i: _with_comment(dxf, i), guess),
            ("/match no guess", "/match", lambda i: dxf, noguess),
            ("/features", "/features", None, None),
            ("/texture (u0, v0 given)", "/texture", lambda i: dxf, exact),
        ]
        with httpx.Client(base_url=url, timeout=300) as c:
            for name, path, model, camera in cases:
                def post(i):
                    files = {"image": ("tile.png", png, "image/png")}
                    data = {}
                    if model is not None:
                        files["model"] = ("model.dxf", model(i), "application/dxf")
                        data["camera"] = camera
                    t0 = time.perf_counter()
                    r = c.post(path, files=files, data=data)
                    return r, (time.perf_counter() - t0) * 1e3

                r, _ = post(-1)  # warm-up (numba caches, imports, the model cache for "warm")
                r.raise_for_status()
                times, errs, size = [], [], len(r.content)
                for i in range(a.repeat):
                    r, ms = post(i)
                    r.raise_for_status()
                    times.append(ms)
                    if path == "/match":
                        b = r.json()
                        errs.append(float(np.hypot(b["u0"] - cam.u0, b["v0"] - cam.v0)))
                t = np.array(times)
                rows.append((name, np.median(t), np.percentile(t, 90), t.max(), size,
                             max(errs) if errs else None))

    print(f"1024^2 simulated tile (PNG {len(png) / 1e6:.1f} MB), procedural city of {a.buildings} "
          f"buildings, {tris} triangles, DXF {len(dxf) / 1e6:.2f} MB; one uvicorn worker, "
          f"{a.repeat} sequential requests per row; load average {os.getloadavg()[0]:.2f}")
    print(f"{'request':28s} {'p50 ms':>8s} {'p90 ms':>8s} {'max ms':>8s} {'body':>10s} {'max err px':>11s}")
    for name, p50, p90, mx, size, err in rows:
        e = f"{err:11.3f}" if err is not None else f"{'':11s}"
        print(f"{name:28s} {p50:8.0f} {p90:8.0f} {mx:8.0f} {size:10d} {e}")
    print("target (issue 4): a whole /match request on a 1024^2 tile and a ~1,500-triangle model <= 250 ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
