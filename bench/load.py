"""Load test: 32 concurrent clients for 60 s on /features and /match with 1024 x 1024 tiles.

    .venv/bin/python -m bench.load                    # 60 s per run, uvicorn with 1 and 2 workers
    .venv/bin/python -m bench.load --seconds 20 --workers 1,2,4 --clients 32

Starts a real uvicorn per worker count on a free loopback port, drives it with ``--clients``
concurrent httpx clients alternating /features and /match requests (a simulated scene, the
model as DXF, a guess 20 px off), samples the whole server process tree's resident memory once a
second, and prints per run: requests, errors, throughput, p50/p99 latency, peak RSS and the RSS
growth between the first and the last quarter of the run (bounded memory means ~0 growth).
Traffic goes to 127.0.0.1 only and every loop is bounded in time.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree_rss(pid: int) -> int:
    """Resident bytes of a process and all its descendants (from /proc)."""
    total, todo = 0, [pid]
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                children.setdefault(ppid, []).append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    while todo:
        p = todo.pop()
        todo.extend(children.get(p, []))
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            pass
    return total


def _inputs():
    sys.path.insert(0, str(ROOT))
    import cv2

    from pipeline.dxf import export_dxf
    from pipeline.simulate import simulate_scene

    sc = simulate_scene(4242, size=(1024, 1024), offset=(3000.0, 0.0), n_buildings=15)
    ok, png = cv2.imencode(".png", sc.image_rgb[:, :, ::-1])
    cam = sc.camera
    camera = json.dumps({"focal_px": cam.focal_px, "center": list(cam.center),
                         "u0": cam.u0 + 20.0, "v0": cam.v0 - 15.0})
    return png.tobytes(), export_dxf(sc.model, "3dface"), camera


async def _drive(url: str, clients: int, seconds: float, png: bytes, dxf: bytes, camera: str):
    lat: dict[str, list[float]] = {"/features": [], "/match": []}
    errors: dict[str, int] = {}
    deadline = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)

    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as c:
        async def one(i: int):
            k = i
            while time.monotonic() < deadline:
                path = "/features" if k % 2 == 0 else "/match"
                k += 1
                files = {"image": ("tile.png", png, "image/png")}
                data = {}
                if path == "/match":
                    files["model"] = ("model.dxf", dxf, "application/dxf")
                    data["camera"] = camera
                t0 = time.perf_counter()
                try:
                    r = await c.post(path, files=files, data=data)
                    code = r.status_code
                except httpx.HTTPError as exc:
                    code = type(exc).__name__
                dt = time.perf_counter() - t0
                if code == 200:
                    lat[path].append(dt)
                else:
                    errors[f"{path} {code}"] = errors.get(f"{path} {code}", 0) + 1

        await asyncio.gather(*(one(i) for i in range(clients)))
    return lat, errors


@contextlib.contextmanager
def live_server(workers: int):
    """A real uvicorn with ``workers`` processes on a free loopback port, answering /healthz.

    Yields ``(url, process)``; the server is terminated (killed after 20 s) on exit.
    """
    port = _free_port()
    env = {**os.environ, "SIDEVIEW_LOG_LEVEL": "WARNING"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port", str(port),
         "--workers", str(workers), "--log-level", "warning", "--no-access-log"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        yield url, proc
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def run(workers: int, clients: int, seconds: float, inputs) -> dict:
    with live_server(workers) as (url, proc):
        png, dxf, camera = inputs
        # Warm up every worker (numba caches, first imports) outside the measurement.
        with httpx.Client(base_url=url, timeout=120) as c:
            for _ in range(2 * workers):
                c.post("/features", files={"image": ("t.png", png)})
                c.post("/match", files={"image": ("t.png", png), "model": ("m.dxf", dxf)}, data={"camera": camera})
        rss: list[tuple[float, int]] = []
        stop = False

        async def sampler():
            while not stop:
                rss.append((time.monotonic(), _tree_rss(proc.pid)))
                await asyncio.sleep(1.0)

        async def main():
            nonlocal stop
            task = asyncio.create_task(sampler())
            res = await _drive(url, clients, seconds, png, dxf, camera)
            stop = True
            await task
            return res

        t0 = time.perf_counter()
        lat, errors = asyncio.run(main())
        wall = time.perf_counter() - t0
    q = max(1, len(rss) // 4)
    first = np.mean([r for _, r in rss[:q]]) if rss else 0
    last = np.mean([r for _, r in rss[-q:]]) if rss else 0
    quarters = [round(float(np.mean([r for _, r in rss[i * q:(i + 1) * q]])) / 2**20) for i in range(4)] if len(rss) >= 4 else []
    out = {"workers": workers, "clients": clients, "seconds": round(wall, 1), "errors": errors,
           "rss_quarters_mb": quarters,
           "peak_rss_mb": round(max((r for _, r in rss), default=0) / 2**20, 1),
           "rss_growth_mb": round((last - first) / 2**20, 1)}
    n = 0
    for path, xs in lat.items():
        xs = np.array(xs)
        n += len(xs)
        out[path] = {"n": int(len(xs)),
                     "p50_ms": round(float(np.percentile(xs, 50)) * 1e3, 1) if len(xs) else None,
                     "p99_ms": round(float(np.percentile(xs, 99)) * 1e3, 1) if len(xs) else None}
    out["throughput_rps"] = round(n / wall, 2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--workers", default="1,2", help="comma-separated uvicorn worker counts")
    args = ap.parse_args(argv)
    inputs = _inputs()
    rows = [run(int(w), args.clients, args.seconds, inputs) for w in args.workers.split(",")]
    print(f"\nLoad: {args.clients} clients, {args.seconds:g} s per run, 1024x1024 tiles, "
          f"/features and /match alternating, {os.cpu_count()} cores")
    hdr = f"{'workers':>7} {'req/s':>7} {'errors':>6} {'feat p50':>9} {'feat p99':>9} {'match p50':>9} {'match p99':>9} {'peak MB':>8} {'growth MB':>9}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        f, m = r["/features"], r["/match"]
        print(f"{r['workers']:>7} {r['throughput_rps']:>7.2f} {sum(r['errors'].values()):>6} "
              f"{f['p50_ms'] or 0:>9.0f} {f['p99_ms'] or 0:>9.0f} {m['p50_ms'] or 0:>9.0f} {m['p99_ms'] or 0:>9.0f} "
              f"{r['peak_rss_mb']:>8.0f} {r['rss_growth_mb']:>9.1f}")
    for r in rows:
        print(f"RSS by quarter of the run, {r['workers']} worker(s): {r['rss_quarters_mb']} MB")
    for r in rows:
        if r["errors"]:
            print(f"errors with {r['workers']} workers: {r['errors']}")
    return 1 if any(r["errors"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
