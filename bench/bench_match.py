"""Benchmark of image-to-model matching (pipeline.matching) on simulated ADS40-like scenes.

Every scene goes through what the service does: the simulator renders a tile of a procedural city
or of a real LoD2 model (``../shared/data/models``, skipped when absent), the tile is encoded as PNG
(8-bit RGB) or as a 16-bit 4-band TIFF and decoded again, the model is exported in one of the DXF
styles and loaded again, then :func:`pipeline.matching.match_image` runs with a guess off by up to
40 px (search radius 64) and, on some scenes, without a guess (whole tile). Every fourth
procedural scene is a denser city (``--dense-buildings``, ~1,500 triangles: the size the /match
target is stated for); the triangle count of every model is printed.

Printed: one row per scene (error px, wall and CPU ms, exact?, confidence), the accuracy and speed
summary against the targets, and the competitor: scipy's ``directed_hausdorff`` (the plain directed
maximum, not the partial distance) called per offset, timed on a sample of offsets and extrapolated
to the whole window, against the branch and bound's search time (``search_bnb`` on the very inputs
of the match, :func:`pipeline.matching.match_problem`; its distance transform is reported apart).
The exhaustive check scores every offset of the window with the same objective and compares its
optimum with the branch and bound's; the full search is also timed without the witnesses of the
runner-up phase (``search_bnb(witnesses=False)``, the same answer) for the before / after. Without a guess, the match also runs with the other setting
of the cursory step (``match_use_parallelograms``, off by default) to show what the line and
shape extraction buys.
Wall and CPU (``time.process_time``) times are both printed, and the load average.

Usage::

    .venv/bin/python bench/bench_match.py            # ~25 scenes
    .venv/bin/python bench/bench_match.py --quick    # 8 scenes
    .venv/bin/python bench/bench_match.py --scenes 60 --no-guess-every 2
    .venv/bin/python bench/bench_match.py --planes 1     # the plain (orientation-free) objective
    .venv/bin/python bench/bench_match.py --exhaustive-every 4   # competitor on every 4th scene

Seeds start at 5000 (the tests use none of the simulator's seeds).
"""
from __future__ import annotations

import argparse
import io
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import matching as M  # noqa: E402
from pipeline.dxf import EXPORT_STYLES, export_dxf, load_dxf  # noqa: E402
from pipeline.edges import EdgeParams, detect_edges  # noqa: E402
from pipeline.imageio import intensity_image, load_image  # noqa: E402
from pipeline.simulate import simulate_scene  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "models"
REAL_MODELS = ["rotterdam_subset_lod2.dxf", "3dbag_multi_lod22.dxf",
               "3dbag_multi_lod22_polyface.dxf", "3dbag_footprints_lwpoly_thickness.dxf",
               "denhaag_lod2_mesh.dxf"]


def encode(scene, fmt: str) -> bytes:
    if fmt == "png":
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(scene.image_rgb[..., ::-1]))
        assert ok
        return buf.tobytes()
    import tifffile

    bio = io.BytesIO()
    tifffile.imwrite(bio, scene.image_4band, photometric="minisblack", planarconfig="contig")
    return bio.getvalue()


def timed(f):
    t0, c0 = time.perf_counter(), time.process_time()
    r = f()
    return r, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def scenes(n: int, seed0: int, size: int, dense_every: int = 4):
    """(seed, offset, fmt, style, model or None, dense) for n scenes."""
    rng = np.random.default_rng(seed0)
    real = [p for p in REAL_MODELS if (SHARED / p).exists()]
    out = []
    for i in range(n):
        seed = seed0 + i
        r = rng.uniform(800, 4500)
        a = rng.uniform(-0.6, 0.6) + (np.pi if rng.random() < 0.5 else 0.0)  # mostly across-track
        offset = (r * math.cos(a), r * math.sin(a))
        fmt = ("png", "tiff")[i % 2]
        style = EXPORT_STYLES[i % len(EXPORT_STYLES)]
        src = None
        if real and i % 3 == 2:
            src = real[(i // 3) % len(real)]
            style = "as-is"
        dense = src is None and dense_every > 0 and i % dense_every == dense_every - 1
        out.append((seed, offset, fmt, style, src, dense))
    return out


def competitor(samples_xy, edge_mask, center, n_offsets=12, seed=0):
    """Seconds per offset of scipy's directed_hausdorff (plain max) on the same point sets."""
    from scipy.spatial.distance import directed_hausdorff

    s = np.unique(np.asarray(samples_xy, np.int64), axis=0).astype(np.float64)
    ys, xs = np.nonzero(edge_mask)
    img = np.column_stack([xs, ys]).astype(np.float64)
    rng = np.random.default_rng(seed)
    offs = np.asarray(center, float)[None] + rng.uniform(-64, 64, (n_offsets, 2))
    t0 = time.perf_counter()
    for o in np.rint(offs):
        directed_hausdorff(s + o, img, seed=0)
    return (time.perf_counter() - t0) / n_offsets, len(s), len(img)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=25)
    ap.add_argument("--quick", action="store_true", help="8 scenes")
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--no-guess-every", type=int, default=3,
                    help="also match without a guess on every n-th scene (0 = never)")
    ap.add_argument("--exhaustive-every", type=int, default=1,
                    help="check the optimum against the exhaustive search and time the "
                    "competitor on every n-th scene")
    ap.add_argument("--buildings", type=int, default=60, help="procedural city size")
    ap.add_argument("--dense-buildings", type=int, default=100,
                    help="procedural city size of the dense scenes (~1,500 triangles)")
    ap.add_argument("--dense-every", type=int, default=4,
                    help="every n-th scene, when procedural, is a dense one (0 = none)")
    ap.add_argument("--rank", type=float, default=None, help="match_rank_fraction to use")
    ap.add_argument("--planes", type=int, default=None, help="match_orientation_planes to use")
    args = ap.parse_args(argv)
    n = 8 if args.quick else args.scenes
    kw = {}
    if args.rank is not None:
        kw["match_rank_fraction"] = args.rank
    if args.planes is not None:
        kw["match_orientation_planes"] = args.planes
    params = M.MatchParams(**kw)
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; params: "
          f"rank {params.match_rank_fraction}, planes {params.match_orientation_planes}, "
          f"tolerance {params.match_orientation_tolerance_deg} deg")
    rows, ng_rows, comp = [], [], []
    print(f"{'scene':>6} {'model':>28} {'fmt':>4} {'tris':>5} {'err px':>7} {'wall ms':>8} "
          f"{'cpu ms':>7} {'search':>7} {'exact':>5} {'conf':>5} {'evals':>6} | "
          f"{'no-guess err':>12} {'wall ms':>8} {'cpu ms':>7} {'search':>7} {'cursory':>7} "
          f"{'exact':>5} | {'other cursory wall':>18} {'cpu':>6} {'same':>5}")
    warm = False
    for i, (seed, offset, fmt, style, src, dense) in enumerate(
            scenes(n, args.seed, args.size, args.dense_every)):
        model_in = None
        if src is not None:
            model_in = load_dxf((SHARED / src).read_bytes())
        sc = simulate_scene(seed, size=(args.size, args.size), offset=offset,
                            n_buildings=args.dense_buildings if dense else args.buildings,
                            model=model_in)
        data = encode(sc, fmt)
        if src is None:
            model = load_dxf(export_dxf(sc.model, style))
            label = f"{'dense' if dense else 'city'}/{style}"
        else:
            model = sc.model
            label = src.replace(".dxf", "")[:28]
        gray = intensity_image(load_image(data))
        cam = sc.camera
        rng = np.random.default_rng(seed)
        d = rng.uniform(0, 40) * np.array([math.cos(t := rng.uniform(0, 2 * np.pi)), math.sin(t)])
        guess = cam.with_offset(cam.u0 + d[0], cam.v0 + d[1])
        if not warm:  # compile the numba kernels outside the measurement
            M.match_image(gray, model, guess, has_guess=True, search_radius_px=64, params=params)
            warm = True
        tm: dict = {}
        r, wall, cpu = timed(lambda: M.match_image(gray, model, guess, has_guess=True,
                                                   search_radius_px=64, params=params, timings=tm))
        err = math.hypot(r.u0 - cam.u0, r.v0 - cam.v0)
        # two more runs: the best of three shows the cost without the other engineers' load
        again = [timed(lambda: M.match_image(gray, model, guess, has_guess=True,
                                             search_radius_px=64, params=params))
                 for _ in range(2)]
        wall3 = min([wall] + [a[1] for a in again])
        cpu3 = min([cpu] + [a[2] for a in again])
        rows.append(dict(err=err, wall=wall, cpu=cpu, wall3=wall3, cpu3=cpu3, search=tm["search"],
                         exact=r.exact,
                         conf=r.confidence, tris=model.triangle_count, evals=r.offsets_evaluated,
                         label=label, seed=seed, tm=dict(tm)))
        tail = ""
        if args.no_guess_every and i % args.no_guess_every == 0:
            tn: dict = {}
            rn, wn, cn = timed(lambda: M.match_image(gray, model, cam.with_offset(0.0, 0.0),
                                                     has_guess=False, search_radius_px=None,
                                                     params=params, timings=tn))
            en = math.hypot(rn.u0 - cam.u0, rn.v0 - cam.v0)
            cur = tn.get("lines", 0.0) + tn.get("shapes", 0.0) + tn.get("cursory", 0.0)
            pn = M.MatchParams(**{**kw, "match_use_parallelograms":
                                  not params.match_use_parallelograms})
            ro, wo, co = timed(lambda: M.match_image(gray, model, cam.with_offset(0.0, 0.0),
                                                     has_guess=False, search_radius_px=None,
                                                     params=pn))
            same = (ro.u0, ro.v0) == (rn.u0, rn.v0)
            ng_rows.append(dict(err=en, wall=wn, cpu=cn, exact=rn.exact, search=tn["search"],
                                evals=rn.offsets_evaluated, cursory=cur, wall_nc=wo, cpu_nc=co,
                                same=same, exact_nc=ro.exact))
            tail = (f"{en:12.3f} {wn:8.0f} {cn:7.0f} {tn['search']:7.0f} {cur:7.0f} "
                    f"{str(rn.exact):>5} | {wo:18.0f} {co:6.0f} {str(same):>5}")
        print(f"{seed:6d} {label:>28} {fmt:>4} {model.triangle_count:5d} {err:7.3f} {wall:8.0f} "
              f"{cpu:7.0f} {tm['search']:7.1f} {str(r.exact):>5} {r.confidence:5.2f} "
              f"{r.offsets_evaluated:6d} | {tail}", flush=True)
        if args.exhaustive_every and i % args.exhaustive_every == 0:
            # the edge map match_image searches (the matcher's own thresholds)
            em = detect_edges(gray, EdgeParams(edge_low=params.match_edge_low,
                                               edge_high=params.match_edge_high))
            comp.append(dict(exhaustive_check(em, model, guess, params, seed), seed=seed,
                             tris=model.triangle_count))
    summary(rows, ng_rows, comp, params)
    return 0


def exhaustive_check(em, model, guess, params, seed):
    """Same optimum as exhaustive scoring? And the competitor's extrapolated time."""
    (df, s, win, k), t_df, c_df = timed(lambda: M.match_problem(
        em.mask, model, guess, has_guess=True, search_radius_px=64.0, params=params,
        gradients=(em.gx, em.gy)))
    offs = win.offsets()
    (h2, tt), t_exh, _ = timed(lambda: M.score_offsets(df, s, offs, k))
    best = np.lexsort((offs[:, 0], offs[:, 1], tt, h2))[0]
    seeds = np.array([[round(guess.u0), round(guess.v0)]])
    kw = dict(seeds=seeds, margin=params.match_confidence_margin_px,
              basin_radius=params.match_basin_radius_px,
              max_candidates=max(2, params.match_candidates))
    M.search_bnb(df, s, win, k, **kw)  # (its first call may load compiled kernels)
    runs = [timed(lambda: M.search_bnb(df, s, win, k, **kw)) for _ in range(3)]
    (cands, evals, exact), t_bnb, c_bnb = min(runs, key=lambda r: r[1])
    same = bool(exact and cands[0, 0] == offs[best, 0] and cands[0, 1] == offs[best, 1])
    # The optimum alone (what scoring every offset with scipy gives), without the proof of the
    # runner-up basin that the confidence needs.
    kw1 = dict(kw, max_candidates=1)
    runs1 = [timed(lambda: M.search_bnb(df, s, win, k, **kw1)) for _ in range(3)]
    (c1, _, ex1), t_opt, _ = min(runs1, key=lambda r: r[1])
    same = same and bool(ex1 and c1[0, 0] == offs[best, 0] and c1[0, 1] == offs[best, 1])
    # The full search without the witnesses' lower runner-up threshold (the previous search):
    # the same answer, for the before / after of its time.
    kw0 = dict(kw, witnesses=False)
    runs0 = [timed(lambda: M.search_bnb(df, s, win, k, **kw0)) for _ in range(3)]
    (c0, _, ex0), t_nowit, _ = min(runs0, key=lambda r: r[1])
    same = same and bool(ex0 and np.array_equal(c0, cands))
    per, ns, ni = competitor(s[:, :2], em.mask, (guess.u0, guess.v0), seed=seed)
    return dict(same=same, n_off=len(offs), t_exh=t_exh, t_bnb=t_bnb, c_bnb=c_bnb, t_df=t_df, t_opt=t_opt, t_nowit=t_nowit,
                t_scipy_offset=per * 1e3, t_scipy_all=per * len(offs) * 1e3, n_samples=ns,
                n_img=ni, evals=evals)


def summary(rows, ng_rows, comp, params):
    def pct(xs, q):
        return float(np.percentile(xs, q)) if len(xs) else float("nan")

    err = np.array([r["err"] for r in rows])
    wall = np.array([r["wall"] for r in rows])
    cpu = np.array([r["cpu"] for r in rows])
    print("\n== with a guess (off by <= 40 px, radius 64) ==")
    print(f"scenes {len(rows)}; within 1 px: {np.mean(err <= 1.0) * 100:.1f} % (target >= 95 %); "
          f"median error {np.median(err):.3f} px, 90th pct {pct(err, 90):.3f} px")
    print(f"whole match_image (edges included), first run: wall median {np.median(wall):.0f} ms, "
          f"max {wall.max():.0f} ms; CPU median {np.median(cpu):.0f} ms, max {cpu.max():.0f} ms "
          f"(target <= 250 ms)")
    w3 = np.array([r["wall3"] for r in rows])
    c3 = np.array([r["cpu3"] for r in rows])
    print(f"whole match_image, best of 3 runs: wall median {np.median(w3):.0f} ms, max "
          f"{w3.max():.0f} ms; CPU median {np.median(c3):.0f} ms, max {c3.max():.0f} ms")
    print(f"all exact: {all(r['exact'] for r in rows)}; confidence median "
          f"{np.median([r['conf'] for r in rows]):.2f}; triangles "
          f"{min(r['tris'] for r in rows)}..{max(r['tris'] for r in rows)}")
    big = [r for r in rows if r["tris"] >= 1400]
    if big:
        print(f"models of >= 1,400 triangles: {len(big)} scenes, first run wall max "
              f"{max(r['wall'] for r in big):.0f} ms, CPU max {max(r['cpu'] for r in big):.0f} ms;"
              f" best of 3 wall max {max(r['wall3'] for r in big):.0f} ms")
    worst = max(rows, key=lambda r: r["cpu"])
    stages = ("edges", "model_edges", "distance", "cursory", "search", "refine")
    print(f"slowest (CPU) scene {worst['seed']} ({worst['label']}, {worst['tris']} triangles): "
          + ", ".join(f"{k} {worst['tm'].get(k, 0.0):.0f}" for k in stages) + " ms")
    if ng_rows:
        e = np.array([r["err"] for r in ng_rows])
        w = np.array([r["wall"] for r in ng_rows])
        c = np.array([r["cpu"] for r in ng_rows])
        wo = np.array([r["wall_nc"] for r in ng_rows])
        co = np.array([r["cpu_nc"] for r in ng_rows])
        print("\n== without a guess (whole tile) ==")
        print(f"scenes {len(ng_rows)}; within 1 px: {np.mean(e <= 1.0) * 100:.1f} %; wall median "
              f"{np.median(w):.0f} ms, max {w.max():.0f} ms; CPU median {np.median(c):.0f} ms, "
              f"max {c.max():.0f} ms (target <= 2000 ms); all exact: "
              f"{all(r['exact'] for r in ng_rows)}")
        other = "off" if params.match_use_parallelograms else "on"
        print(f"cursory step (lines + shapes + seeds): median "
              f"{np.median([r['cursory'] for r in ng_rows]):.0f} ms; with it {other}: wall median "
              f"{np.median(wo):.0f} ms, max {wo.max():.0f} ms, CPU max {co.max():.0f} ms, same "
              f"answer {sum(r['same'] for r in ng_rows)}/{len(ng_rows)}, all exact "
              f"{all(r['exact_nc'] for r in ng_rows)}")
    if comp:
        print("\n== search vs competitor (scipy.spatial.distance.directed_hausdorff per offset; "
              "note: it is the plain max, not the partial distance) ==")
        print(f"{'scene':>6} {'tris':>5} {'offsets':>8} {'samples':>8} {'img px':>7} {'scipy/off ms':>12} "
              f"{'scipy all s':>11} {'exh ms':>8} {'DT ms':>6} {'B&B ms':>7} {'B&B cpu':>7} "
              f"{'evals':>6} {'x scipy':>9} {'x incl DT':>9} {'x exh':>6} {'same opt':>8} {'opt ms':>7} {'x opt':>7} {'no-wit ms':>9} {'x no-wit':>8}")
        for c in comp:
            print(f"{c['seed']:6d} {c['tris']:5d} {c['n_off']:8d} {c['n_samples']:8d} {c['n_img']:7d} {c['t_scipy_offset']:12.2f} "
                  f"{c['t_scipy_all'] / 1e3:11.1f} {c['t_exh']:8.1f} {c['t_df']:6.1f} "
                  f"{c['t_bnb']:7.1f} {c['c_bnb']:7.1f} {c['evals']:6d} "
                  f"{c['t_scipy_all'] / c['t_bnb']:9.0f} "
                  f"{c['t_scipy_all'] / (c['t_bnb'] + c['t_df']):9.0f} "
                  f"{c['t_exh'] / c['t_bnb']:6.1f} {str(c['same']):>8} {c['t_opt']:7.1f} "
                  f"{c['t_scipy_all'] / c['t_opt']:7.0f} {c['t_nowit']:9.1f} "
                  f"{c['t_scipy_all'] / c['t_nowit']:8.0f}")
        ratio = np.array([c["t_scipy_all"] / c["t_bnb"] for c in comp])
        ratio_df = np.array([c["t_scipy_all"] / (c["t_bnb"] + c["t_df"]) for c in comp])
        ratio_cpu = np.array([c["t_scipy_all"] / c["c_bnb"] for c in comp])
        low = [f"{c['seed']} ({r:.0f}x)" for c, r in zip(comp, ratio) if r < 1e4]
        print(f"speed-up over scipy (search, wall, best of 3): median {np.median(ratio):.0f}x, min "
              f"{ratio.min():.0f}x (target >= 10,000x); with the distance transform and the "
              f"sample preparation counted: median {np.median(ratio_df):.0f}x, min "
              f"{ratio_df.min():.0f}x; same optimum as exhaustive: "
              f"{sum(c['same'] for c in comp)}/{len(comp)}")
        print(f"  against the B&B's CPU time instead: median {np.median(ratio_cpu):.0f}x, min "
              f"{ratio_cpu.min():.0f}x; scenes below 10,000x (wall): {len(low)} of {len(comp)}"
              + (": " + ", ".join(low) if low else ""))
        ropt = np.array([c["t_scipy_all"] / c["t_opt"] for c in comp])
        print(f"  the optimum alone (no runner-up proof for the confidence; what scoring every "
              f"offset gives): median {np.median(ropt):.0f}x, min {ropt.min():.0f}x")
        r0 = np.array([c["t_scipy_all"] / c["t_nowit"] for c in comp])
        print(f"  the full search without the witnesses (search_bnb(witnesses=False), same "
              f"answer): median {np.median(r0):.0f}x, min {r0.min():.0f}x; scenes below 10,000x: "
              f"{int((r0 < 1e4).sum())} of {len(comp)}")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    raise SystemExit(main())
