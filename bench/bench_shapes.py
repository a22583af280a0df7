"""Benchmark of parallelogram extraction (paper II.C): recall and precision against true outlines.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_shapes                    # 4 simulated tiles, default params
    .venv/bin/python -m bench.bench_shapes --seeds 1 2 3 4 5 6 7 8 --heldout $(seq 101 116) \
        --offset 3000,0 4500,1500                             # train and held-out, the issue's set
    .venv/bin/python -m bench.bench_shapes --sweep facade_start_px=10,14 evidence_band_px=1,2
    .venv/bin/python -m bench.bench_shapes --mode evidence-truevp   # the true nadir as the VP
    .venv/bin/python -m bench.bench_shapes --timing 0         # skip the 20,000-segment timing

1. Scenes come from :func:`pipeline.simulate.simulate_scene` (procedural city, ADS40 camera,
   shadows, clutter, sensor noise; 1024 x 1024 px by default, ``--offset`` px from the nadir so
   facades show). Its ``quads`` are the truth: roofs and walls whose outline is a quadrilateral
   with at least 150 visible px and 60 % of the projected face visible (``TruthParams``).
   Rendered scenes are cached in ``artifacts/bench_shapes/`` (git-ignored). ``--seeds`` are the
   scenes to tune on; ``--heldout`` scenes are reported beside them and must not be tuned on.
2. Lines: :func:`pipeline.edges.detect_edges` then :func:`pipeline.lines.detect_lines` on the
   service's intensity image (Rec. 601 luma), default parameters. Shapes:
   :func:`pipeline.shapes.organise` in the modes of ``--mode``: ``paper`` (lines only, the
   paper's grouping), ``evidence`` (with the edge map: edge support, estimated vanishing point,
   facades, roof / facade semantics), ``evidence-truevp`` (the true nadir given as the vanishing
   point: the estimate's cost). ``--sweep`` runs the evidence mode.
3. Matching: one-to-one, greedy by IoU, a detection matches a truth quad at IoU >= ``--iou``
   (0.5), both clipped to the tile (a face the tile shows in part counts with its visible part).
   Recall = matched truth / truth (also per kind: roof, wall); precision = matched detections /
   detections (clutter the truth does not list -- roof fixtures, parked cars, shadows, lane
   markings, but also L-shaped roofs and faces less than 60 % visible -- counts against
   precision, as it would in matching), split into closed, complemented and facade
   parallelograms.
4. Timing: ``organise`` on 20,000 random segments (10-120 px) in a 4096^2 tile, single thread,
   minimum of ``--repeat`` runs, wall and CPU time (numba kernels warmed up first). No image:
   the paper's grouping (the evidence stage's cost is in the ``organise ... ms`` of each line).
"""
from __future__ import annotations

import argparse
import itertools
import os
import time
from dataclasses import replace
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.imageio import Tile, intensity_image  # noqa: E402
from pipeline.edges import detect_edges  # noqa: E402
from pipeline.lines import detect_lines  # noqa: E402
from pipeline.shapes import SOURCE_FACADE, ShapeParams, organise  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "artifacts" / "bench_shapes"


def _clockwise(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    a = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    return v if a >= 0 else v[::-1]


def load_scene(seed: int, size: int, offset: tuple[float, float]):
    """(intensity (H, W) float32, truth quads (T, 4, 2), truth kinds (T,)) of a simulated tile."""
    CACHE.mkdir(parents=True, exist_ok=True)
    f = CACHE / f"scene_{seed}_{size}_{offset[0]:g}_{offset[1]:g}.npz"
    if f.exists():
        z = np.load(f)
        return z["gray"], z["quads"], z["kinds"]
    from pipeline.simulate import simulate_scene

    s = simulate_scene(seed, size=(size, size), offset=offset)
    gray = intensity_image(Tile(s.image_rgb, "png"))
    quads = np.array([_clockwise(q.vertices) for q in s.quads]).reshape(-1, 4, 2)
    kinds = np.array([q.kind for q in s.quads])
    np.savez_compressed(f, gray=gray, quads=quads, kinds=kinds)
    return gray, quads, kinds


def _tile_clip(quads: np.ndarray, shape) -> list[np.ndarray]:
    """Each quad clipped to the tile rectangle (a convex polygon, possibly empty)."""
    h, w = shape
    rect = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]],
                    np.float32)
    out = []
    for q in quads:
        area, poly = cv2.intersectConvexConvex(np.asarray(q, np.float32), rect)
        out.append(poly.reshape(-1, 2) if area > 0 and poly is not None else np.zeros((0, 2)))
    return out


def iou_matrix(det: np.ndarray, truth: np.ndarray, shape=None) -> np.ndarray:
    """IoU of every detection with every truth quad, both clipped to the tile when ``shape``.

    The truth includes faces that the tile shows only in part; clipping both to the tile
    compares what the image can show.
    """
    D, T = len(det), len(truth)
    M = np.zeros((D, T))
    if D == 0 or T == 0:
        return M
    if shape is None:
        shape = (1 << 20, 1 << 20)
    dc = _tile_clip(det, shape)
    tc = _tile_clip(truth, shape)
    da = np.array([cv2.contourArea(p.astype(np.float32)) if len(p) >= 3 else 0.0 for p in dc])
    ta = np.array([cv2.contourArea(p.astype(np.float32)) if len(p) >= 3 else 0.0 for p in tc])
    lo_d = np.array([p.min(0) if len(p) else (np.inf, np.inf) for p in dc])
    hi_d = np.array([p.max(0) if len(p) else (-np.inf, -np.inf) for p in dc])
    lo_t = np.array([p.min(0) if len(p) else (np.inf, np.inf) for p in tc])
    hi_t = np.array([p.max(0) if len(p) else (-np.inf, -np.inf) for p in tc])
    near = ((lo_d[:, None] <= hi_t[None]) & (lo_t[None] <= hi_d[:, None])).all(axis=2)
    for d, t in zip(*np.nonzero(near)):
        inter, _ = cv2.intersectConvexConvex(dc[d].astype(np.float32), tc[t].astype(np.float32))
        M[d, t] = inter / max(da[d] + ta[t] - inter, 1e-9)
    return M


def match(det: np.ndarray, truth: np.ndarray, thr: float, shape=None):
    """Greedy one-to-one matching by IoU; returns (detection matched?, truth matched?)."""
    M = iou_matrix(det, truth, shape)
    dm = np.zeros(len(det), bool)
    tm = np.zeros(len(truth), bool)
    if M.size:
        order = np.argsort(-M, axis=None)
        for k in order:
            d, t = divmod(int(k), len(truth))
            if M[d, t] < thr:
                break
            if not dm[d] and not tm[t]:
                dm[d] = tm[t] = True
    return dm, tm


def evaluate(scenes, params: ShapeParams, thr: float, evidence: bool = True,
             vp: str = "estimate") -> dict:
    tot = {"det": 0, "det_ok": 0, "truth": 0, "truth_ok": 0, "roof": [0, 0], "wall": [0, 0],
           "complemented": 0, "complemented_ok": 0, "facade": 0, "facade_ok": 0, "ms": 0.0}
    for gray, lines, quads, kinds, em, nadir in scenes:
        t0 = time.perf_counter()
        sh = organise(lines, params, image_shape=gray.shape, edges=em if evidence else None,
                      vanishing_point=nadir if vp == "truth" else None)
        tot["ms"] += (time.perf_counter() - t0) * 1e3
        P = sh.parallelograms
        dm, tm = match(P.vertices, quads, thr, gray.shape)
        fac = P.source == SOURCE_FACADE
        tot["det"] += len(P)
        tot["det_ok"] += int(dm.sum())
        tot["truth"] += len(quads)
        tot["truth_ok"] += int(tm.sum())
        tot["complemented"] += int((P.complemented & ~fac).sum())
        tot["complemented_ok"] += int((dm & P.complemented & ~fac).sum())
        tot["facade"] += int(fac.sum())
        tot["facade_ok"] += int((dm & fac).sum())
        for k in ("roof", "wall"):
            m = kinds == k
            tot[k][0] += int(m.sum())
            tot[k][1] += int((tm & m).sum())
    return tot


def fmt(tot: dict) -> str:
    rec = tot["truth_ok"] / max(tot["truth"], 1)
    prec = tot["det_ok"] / max(tot["det"], 1)
    r_roof = tot["roof"][1] / max(tot["roof"][0], 1)
    r_wall = tot["wall"][1] / max(tot["wall"][0], 1)
    n_closed = tot["det"] - tot["complemented"] - tot["facade"]
    ok_closed = tot["det_ok"] - tot["complemented_ok"] - tot["facade_ok"]
    return (f"recall {rec:.3f} ({tot['truth_ok']}/{tot['truth']}; roof {r_roof:.3f} of "
            f"{tot['roof'][0]}, wall {r_wall:.3f} of {tot['wall'][0]})  precision {prec:.3f} "
            f"({tot['det_ok']}/{tot['det']}; closed {ok_closed}/{n_closed}, complemented "
            f"{tot['complemented_ok']}/{tot['complemented']}, facade {tot['facade_ok']}/"
            f"{tot['facade']})  organise {tot['ms']:.0f} ms")


def random_segments(n: int, size: int, seed: int = 0):
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    c = rng.uniform(0, size, (n, 2))
    a = rng.uniform(0, np.pi, n)
    ln = rng.uniform(10, 120, n)
    d = np.column_stack([np.cos(a), np.sin(a)]) * ln[:, None] / 2
    return SimpleNamespace(p1=c - d, p2=c + d)


def _load(seeds, size, offsets):
    scenes = []
    for offset in offsets:
        nadir = ((size - 1) / 2.0 - offset[0], (size - 1) / 2.0 - offset[1])
        for s in seeds:
            gray, quads, kinds = load_scene(s, size, offset)
            em = detect_edges(gray)
            lines = detect_lines(gray, edge_map=em)
            scenes.append((gray, lines, quads, kinds, em, nadir))
    return scenes


def _value(base, name: str, text: str):
    kind = type(getattr(base, name))
    if kind is bool:
        return text.lower() in ("1", "true", "yes")
    return kind(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4],
                    help="scenes to tune on (train)")
    ap.add_argument("--heldout", type=int, nargs="*", default=[],
                    help="held-out scenes, reported beside the train ones (never tuned on)")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--offset", nargs="+", default=["3000,0"],
                    help="tile centre offset(s) from the nadir, px (every seed at every offset)")
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--mode", nargs="+", default=["paper", "evidence"],
                    choices=["paper", "evidence", "evidence-truevp"],
                    help="paper: organise(lines) alone; evidence: with the edge map (vanishing "
                         "point estimated); evidence-truevp: with the true nadir as vanishing "
                         "point (diagnostic)")
    ap.add_argument("--sweep", nargs="+", metavar="NAME=V1,V2",
                    help="evaluate every combination of these ShapeParams values (evidence "
                         "mode, train and held-out)")
    ap.add_argument("--timing", type=int, default=20000, help="random segments to time (0: skip)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    offsets = [tuple(float(v) for v in o.split(",")) for o in args.offset]

    sets = [("train", _load(args.seeds, args.size, offsets))]
    if args.heldout:
        sets.append(("held-out", _load(args.heldout, args.size, offsets)))
    print(f"code: {_git_state()}")
    for name, scenes in sets:
        print(f"{name}: {len(scenes)} scenes {args.size}^2 (seeds "
              f"{args.seeds if name == 'train' else args.heldout} at offsets {offsets}): "
              f"{sum(len(sc[1]) for sc in scenes)} lines, "
              f"{sum(len(sc[2]) for sc in scenes)} true quads")
    base = ShapeParams()
    organise(sets[0][1][0][1], base, edges=sets[0][1][0][4])  # warm the numba kernels
    modes = {"paper": (False, "estimate"), "evidence": (True, "estimate"),
             "evidence-truevp": (True, "truth")}
    for mode in args.mode:
        for name, scenes in sets:
            print(f"{mode:>15} {name:>8}:", fmt(evaluate(scenes, base, args.iou, *modes[mode])))
    if args.sweep:
        grid = [(k, [_value(base, k, v) for v in vals.split(",")])
                for k, vals in (a.split("=") for a in args.sweep)]
        for combo in itertools.product(*(vals for _, vals in grid)):
            p = replace(base, **{k: v for (k, _), v in zip(grid, combo)})
            label = " ".join(f"{k}={v}" for (k, _), v in zip(grid, combo))
            for name, scenes in sets:
                print(f"{label} {name}:", fmt(evaluate(scenes, p, args.iou)))
    if args.timing:
        segs = random_segments(args.timing, 4096)
        organise(segs, base)
        runs = [_timed(segs, base) for _ in range(args.repeat)]
        wall = min(r[0] for r in runs)
        cpu = min(r[1] for r in runs)
        print(f"organise on {args.timing} random segments (4096^2): wall {wall:.1f} ms, "
              f"CPU {cpu:.1f} ms (min of {args.repeat}; CPU time is robust to a loaded machine)")
    return 0


def _git_state() -> str:
    """HEAD and the modified pipeline files: the numbers depend on the line extractor's state."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "pipeline"], cwd=ROOT,
                               text=True, capture_output=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    mod = [ln[3:] for ln in dirty if ln.strip()]
    return f"{head or 'unknown'}" + (f" + uncommitted {', '.join(mod)}" if mod else "")


def _timed(segs, p) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    organise(segs, p, image_shape=(4096, 4096))
    return (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


if __name__ == "__main__":
    raise SystemExit(main())
