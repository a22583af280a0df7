"""Benchmark of the Sideview line extractor against OpenCV's LSD, single thread.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_lines                 # YorkUrban table + 4096^2 tiles
    .venv/bin/python -m bench.bench_lines --tile 0 --no-simulated   # YorkUrban only
    .venv/bin/python -m bench.bench_lines --repeat 5 --tile-repeat 3
    .venv/bin/python -m bench.bench_lines --tile 0 --no-simulated --scratch-min-kib 4096  # old pool floor

1. On ``../shared/data/yorkurban-dev`` (skipped with a message when absent) both detectors run
   through ``../shared/tools/line_eval.py``'s ``evaluate`` (pixel P/R/F at 2 px, pooled over the
   dataset; per-image wall time = minimum of ``--repeat`` calls on the grey uint8 image,
   Sideview's float conversion included), then are timed again image by image, interleaved, in
   CPU time of the calling thread ("cpu" columns: robust on a loaded machine).
2. A synthetic aerial-like tile (``--tile`` px square, seeded): rotated rectangular roofs with
   shadows, roads, low-frequency ground texture and sensor noise; and the simulated ADS40-like
   4096^2 city tile of ``bench/bench_features.py`` (dense: ~33k lines; its intensity as
   ``/features`` computes it). Both detectors timed on each (minimum of ``--tile-repeat`` runs,
   wall and CPU time of the calling thread), with Sideview's edges/lines split in CPU time
   (``detect_edges``, then ``detect_lines`` given that edge map). The load average is printed:
   on a shared machine wall time mostly measures the wait for a core.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.edges import detect_edges  # noqa: E402
from pipeline.lines import detect_lines  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
YORK = SHARED / "data" / "yorkurban-dev"
EVAL = SHARED / "tools" / "line_eval.py"


def sideview_detect(gray: np.ndarray) -> np.ndarray:
    """line_eval detector: grey uint8 image -> (N, 4) x1, y1, x2, y2."""
    return detect_lines(gray.astype(np.float32)).as_array()


def make_lsd():
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)

    def lsd_detect(gray: np.ndarray) -> np.ndarray:
        out = lsd.detect(gray)[0]
        return np.zeros((0, 4)) if out is None else out.reshape(-1, 4).astype(np.float64)

    return lsd_detect


def aerial_tile(size: int = 4096, seed: int = 0) -> np.ndarray:
    """A synthetic aerial-like grey tile (float32, 0..255): roofs, shadows, roads, texture, noise.

    Roofs are rotated rectangles (two or three dominant street orientations, as in a city
    block), each with a darker shadow rectangle offset to one side; roads are long bright strips.
    """
    rng = np.random.default_rng(seed)
    # low-frequency ground texture: upsampled noise
    small = rng.normal(0, 1, (size // 64 + 2, size // 64 + 2)).astype(np.float32)
    ground = 110 + 18 * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    img = ground.astype(np.float32)
    streets = rng.uniform(0, 180, 3)
    for _ in range(size // 160):  # roads
        ang = np.deg2rad(rng.choice(streets) + rng.normal(0, 1))
        c = rng.uniform(0, size, 2)
        d = np.array([np.cos(ang), np.sin(ang)]) * size
        p, q = (c - d).astype(int), (c + d).astype(int)
        cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), float(rng.uniform(150, 190)),
                 int(rng.integers(8, 20)), cv2.LINE_AA)
    n_build = int((size / 4096) ** 2 * 1500)
    shadow = np.array([rng.uniform(4, 12), rng.uniform(4, 12)])
    for _ in range(n_build):
        c = rng.uniform(0, size, 2)
        wh = rng.uniform(20, 140, 2)
        ang = rng.choice(streets) + rng.normal(0, 2)
        box = cv2.boxPoints(((float(c[0] + shadow[0]), float(c[1] + shadow[1])),
                             (float(wh[0]), float(wh[1])), float(ang)))
        cv2.fillPoly(img, [np.round(box).astype(np.int32)], float(rng.uniform(30, 60)), cv2.LINE_AA)
        box = cv2.boxPoints(((float(c[0]), float(c[1])), (float(wh[0]), float(wh[1])), float(ang)))
        roof = float(rng.uniform(70, 240))
        cv2.fillPoly(img, [np.round(box).astype(np.int32)], roof, cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    img += rng.normal(0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255)


def _best_ms(fn, repeat: int, clock=time.perf_counter) -> float:
    best = np.inf
    for _ in range(max(1, repeat)):
        t0 = clock()
        fn()
        best = min(best, clock() - t0)
    return best * 1e3


def bench_york(repeat: int) -> None:
    if not YORK.is_dir() or not EVAL.is_file():
        print(f"[skip] YorkUrban: {YORK} or {EVAL} not found")
        return
    sys.path.insert(0, str(EVAL.parent))
    import line_eval  # noqa: E402  (shared tool, not part of the project)

    items = line_eval.load_dataset(str(YORK))
    dets = (("sideview", sideview_detect), ("opencv_lsd", make_lsd()))
    rows = [line_eval.evaluate(fn, items, name=name, tols=(2.0,), repeat=repeat)
            for name, fn in dets]
    # CPU time of the calling thread, both detectors interleaved image by image: on a shared,
    # loaded machine wall time mostly measures the wait for a core.
    cpu = {name: [_best_ms(lambda: fn(g), repeat, time.thread_time) for _, g, _ in items]
           for name, fn in dets}
    print(f"YorkUrban dev: {len(items)} images 640x480, cv2 {cv2.__version__}, "
          f"threads={cv2.getNumThreads()}, repeat={repeat} (best of), pixel P/R/F at 2 px pooled")
    print(f"{'detector':<12}{'P@2':>7}{'R@2':>7}{'F@2':>7}{'ms med':>9}{'ms mean':>9}"
          f"{'cpu med':>9}{'cpu mean':>9}{'seg/img':>9}")
    for r in rows:
        m = r["metrics"][2.0]
        c = cpu[r["name"]]
        print(f"{r['name']:<12}{m['P']:>7.3f}{m['R']:>7.3f}{m['F']:>7.3f}"
              f"{r['ms_median']:>9.2f}{r['ms_mean']:>9.2f}{np.median(c):>9.2f}{np.mean(c):>9.2f}"
              f"{r['seg_mean']:>9.1f}")


def simulated_tile() -> np.ndarray:
    """The simulated 4096^2 city tile of bench_features (its PNG cache), as /features sees it."""
    from bench.bench_features import tiles  # noqa: E402  (imports this module: not at the top)
    from pipeline.imageio import intensity_image, load_image  # noqa: E402

    data = tiles(simulated=True)["simulated 4096^2 (200 bldg)"]
    return intensity_image(load_image(data))


def bench_tile(name: str, img: np.ndarray, repeat: int) -> None:
    gray = np.clip(np.round(img), 0, 255).astype(np.uint8)
    lsd = make_lsd()
    detect_lines(img[:256, :256])  # warm-up (numba cache load)
    rows = []
    for det, fn in (("sideview", lambda: detect_lines(img)), ("opencv_lsd", lambda: lsd(gray))):
        wall = _best_ms(fn, repeat)
        cpu = _best_ms(fn, repeat, time.thread_time)
        rows.append((det, wall, cpu, len(fn())))
    holder: dict = {}
    cpu_edges = _best_ms(lambda: holder.update(em=detect_edges(img)), repeat, time.thread_time)
    cpu_lines = _best_ms(lambda: detect_lines(img, edge_map=holder["em"]), repeat,
                         time.thread_time)
    print(f"{name}, best of {repeat} (load average {os.getloadavg()[0]:.1f}):")
    print(f"{'detector':<12}{'ms':>9}{'cpu ms':>9}{'segments':>10}")
    for det, wall, cpu, n in rows:
        print(f"{det:<12}{wall:>9.1f}{cpu:>9.1f}{n:>10d}")
    print(f"(sideview cpu: edges {cpu_edges:.1f} ms + lines {cpu_lines:.1f} ms "
          f"= {cpu_edges + cpu_lines:.1f} ms)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats per YorkUrban image")
    ap.add_argument("--tile", type=int, default=4096, help="synthetic tile size (0: skip)")
    ap.add_argument("--tile-repeat", type=int, default=3, help="timing repeats on the tiles")
    ap.add_argument("--no-simulated", action="store_true",
                    help="skip the simulated ADS40-like 4096^2 tile")
    ap.add_argument("--scratch-min-kib", type=int, default=None,
                    help="smallest array the scratch pool serves (KiB; default: the pipeline's, "
                         "64; 4096 was the floor before 2026-12-14: an A/B of that change)")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    if a.scratch_min_kib is not None:
        from pipeline.scratch import set_scratch_limits

        set_scratch_limits(min_bytes=a.scratch_min_kib << 10)
    bench_york(a.repeat)
    if a.tile:
        bench_tile(f"aerial-like tile {a.tile}x{a.tile} (seed 0)", aerial_tile(a.tile),
                   a.tile_repeat)
    if not a.no_simulated:
        bench_tile("simulated ADS40-like tile 4096x4096 (bench_features)", simulated_tile(),
                   a.tile_repeat)


if __name__ == "__main__":
    main()
