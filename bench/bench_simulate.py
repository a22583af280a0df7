"""Benchmark of the z-buffer rasteriser and the scene simulator.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_simulate              # default: 3 repeats
    .venv/bin/python -m bench.bench_simulate --repeat 5

Rows:

1. ``render_zbuffer`` of a procedural city (the simulator's own layout) into a 1024^2 tile with
   20 buildings and a 4096^2 tile with 200 buildings, 4,000 px from the nadir (targets: well
   under 1 s for 4096^2 / 200 buildings).
2. ``simulate_scene`` for a 1024^2 tile with 20 buildings at offset 3000 px (target: at most
   2 s), with its stage breakdown (model, shadow map, render = z-buffer + albedo + shading,
   sensor = PSF + noise + quantisation, truth = outlines and quads), and a 512^2 tile.

Times are the minimum of ``--repeat`` runs after one warm-up run (numba kernels compile on the
first call, or load from the on-disk cache), single process; the machine may be shared, so the
minimum is the fairest number; the CPU time (``time.process_time``, all threads of the process)
is printed next to it, and the load average with the table.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pipeline import simulate as S
from pipeline.zbuffer import render_zbuffer


def _city(size, n, seed=0, offset=(4000.0, 0.0)):
    cp = S.CityParams()
    rng = np.random.default_rng(seed)
    cam = S.strip_camera(size, offset, ground_xy=(0.0, 0.0))
    grid = S.street_grid(cp, rng)
    region = np.concatenate([S._tile_ground_footprint(cam, size, 0.0),
                             S._tile_ground_footprint(cam, size, cp.max_height_m)])
    return S.procedural_city(rng, grid, region, n, cp, np.zeros(3)), cam


def _best(fn, repeat):
    """Minimum wall and CPU seconds of ``repeat`` runs after a warm-up, and the last result."""
    fn()  # warm-up (numba compile / cache load)
    best, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return (best, cpu), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)

    rows = []
    for (w, h), n in (((1024, 1024), 20), ((4096, 4096), 200)):
        model, cam = _city((w, h), n)
        t, zb = _best(lambda: render_zbuffer(model, cam, (h, w)), a.repeat)
        rows.append((f"render_zbuffer {w}x{h}, {n} buildings", t,
                     f"{model.triangle_count} triangles, {100 * (zb.face_id >= 0).mean():.0f}% "
                     "covered"))

    for size, n in (((1024, 1024), 20), ((512, 512), 10)):
        t, sc = _best(lambda: S.simulate_scene(1, size, (3000.0, 0.0), n), a.repeat)
        st = ", ".join(f"{k} {v:.0f}" for k, v in sc.timings_ms.items() if k != "total")
        rows.append((f"simulate_scene {size[0]}x{size[1]}, {n} buildings", t,
                     f"ms: {st}; {len(sc.quads)} true quads"))
    t, sc = _best(lambda: S.simulate_scene(1, (1024, 1024), (3000.0, 0.0), 20, supersample=2),
                  1)
    rows.append(("simulate_scene 1024x1024, 20 b., supersample=2", t, ""))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"bench_simulate (min of {a.repeat} runs; load average {load:.2f} on "
          f"{os.cpu_count()} cores)")
    print(f"{'case':<50} {'wall s':>7} {'cpu s':>7}  notes")
    print("-" * 118)
    for name, (t, c), note in rows:
        print(f"{name:<50} {t:7.3f} {c:7.3f}  {note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
