"""Benchmark of no-data handling: simulated tiles with a strip's collar, declared or ignored.

Aerial tiles cut from a strip or a mosaic carry a collar of no-data pixels (zeros here). For
each scene (``pipeline.simulate.simulate_scene``, 1024^2, offset 3000,0 px, seeds from 7000)
a collar beyond a slanted line covering ``--fraction`` of the tile is cut into the 16-bit
NIR, R, G, B image, and the tile is encoded as a TIFF twice: with the collar declared by the
GDAL_NODATA tag (Sideview masks it) and without (the competitor: the same pipeline as a tool
that ignores the tag would run it), and once without a collar (the reference: what the same
data gives when the tile has no collar). Measured on all three, in the same run:

* ``/features`` (:func:`pipeline.features.extract_features`): lines within 3 px of the
  collar's boundary (false: the boundary is no building edge) and parallelograms with a vertex
  within 3 px of the collar or inside it; recall at IoU 0.5 of the truth quads lying wholly on
  data, strict precision of the parallelograms lying wholly on data.
* ``/match`` (:func:`pipeline.matching.match_image`, guess 20 px off, radius 64): error to the
  true offset (px), the distance at the optimum and the confidence.
* ``/texture`` (:func:`pipeline.texture.map_textures` at the true offset): the share of the
  model's textured texels that are pure black: the collar's colour (the data's darkest 0.5 %
  clip to black as well, hence a floor with the collar declared).

Usage::

    .venv/bin/python -m bench.bench_nodata              # 8 scenes, 35 % collar
    .venv/bin/python -m bench.bench_nodata --scenes 4 --fraction 0.5
"""
from __future__ import annotations

import argparse
import io
import time

import numpy as np
import tifffile

from bench.bench_shapes import _clockwise, iou_matrix, match
from pipeline.features import extract_features
from pipeline.imageio import ImageParams, intensity_image, load_image, valid_mask
from pipeline.matching import match_image
from pipeline.simulate import simulate_scene
from pipeline.texture import map_textures


def collar_mask(shape, fraction: float) -> tuple[np.ndarray, np.ndarray, float]:
    """No-data where ``x + 0.3 y < c``, ``c`` chosen for ``fraction`` of the tile; returns the
    mask, the line's unit normal and offset (distance of a point = (n . p - c') )."""
    h, w = shape
    yy, xx = np.mgrid[:h, :w]
    s = xx + 0.3 * yy
    c = float(np.quantile(s, fraction))
    n = np.array([1.0, 0.3]) / np.hypot(1.0, 0.3)
    return s < c, n, c / np.hypot(1.0, 0.3)


def tiff(arr: np.ndarray, nodata: bool) -> bytes:
    buf = io.BytesIO()
    tags = [(42113, "s", 0, "0", True)] if nodata else []
    tifffile.imwrite(buf, arr, photometric="minisblack", planarconfig="contig", extratags=tags)
    return buf.getvalue()


def run_scene(seed: int, fraction: float, mode: str) -> dict:
    """``mode``: 'declared' (collar and tag), 'ignored' (collar, no tag), 'none' (no collar:
    the reference for the data's part)."""
    sc = simulate_scene(seed, size=(1024, 1024), offset=(3000.0, 0.0))
    arr = sc.image_4band.copy()
    arr[arr == 0] = 1  # the data holds no exact zero: only the collar is no-data
    bad, n, c = collar_mask(arr.shape[:2], fraction)
    if mode != "none":
        arr[bad] = 0
    tile = load_image(tiff(arr, mode == "declared"))
    out: dict = {}
    # /features
    t0 = time.perf_counter()
    res = extract_features(tile)
    out["features_ms"] = (time.perf_counter() - t0) * 1e3
    p1, p2 = res.lines.p1, res.lines.p2
    dist = lambda p: p @ n - c  # signed distance to the boundary, > 0 on data
    out["lines_on_boundary"] = int(((np.abs(dist(p1)) < 3) & (np.abs(dist(p2)) < 3)).sum())
    V = res.shapes.parallelograms.vertices.reshape(-1, 4, 2)
    dv = dist(V.reshape(-1, 2)).reshape(-1, 4)
    out["paras_at_collar"] = int((dv.min(axis=1) < 3).sum())
    quads = np.array([_clockwise(q.vertices) for q in sc.quads]).reshape(-1, 4, 2)
    on_data = dist(quads.reshape(-1, 2)).reshape(-1, 4).min(axis=1) > 0
    D = V[dv.min(axis=1) > 0]
    dm, tm = match(D, quads[on_data], 0.5, arr.shape[:2])
    out.update(truth=int(on_data.sum()), found=int(tm.sum()), det=len(D), det_ok=int(dm.sum()))
    # /match
    v = valid_mask(tile)
    gray = intensity_image(tile, ImageParams(), v)
    cam = sc.camera
    guess = cam.with_offset(cam.u0 + 14.0, cam.v0 - 14.0)
    t0 = time.perf_counter()
    m = match_image(gray, sc.model, guess, has_guess=True, search_radius_px=64, valid=v)
    out["match_ms"] = (time.perf_counter() - t0) * 1e3
    out["match_err"] = float(np.hypot(m.u0 - cam.u0, m.v0 - cam.v0))
    out["match_dist"], out["match_conf"] = float(m.distance_px), float(m.confidence)
    # /texture
    tm_ = map_textures(tile.pixels, sc.model, cam, valid=v)
    black = total = 0
    for ft in tm_.faces:
        if ft.atlas < 0 or ft.rect is None:
            continue
        x, y, w, h = ft.rect
        tex = tm_.atlases[ft.atlas][y:y + h, x:x + w]
        total += tex.shape[0] * tex.shape[1]
        black += int((tex.max(axis=2) == 0).sum())
    out["black_texels"] = black / max(total, 1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--fraction", type=float, default=0.35, help="share of the tile in the collar")
    args = ap.parse_args(argv)
    modes = ("declared", "ignored", "none")
    rows = {m: [] for m in modes}
    print(f"{'seed':>5} {'collar':>8} | {'lines@edge':>10} {'paras@collar':>12} {'recall':>7} "
          f"{'precision':>9} | {'match err':>9} {'dist':>5} {'conf':>5} | {'black tex':>9} | "
          f"{'features ms':>11} {'match ms':>8}")
    for i in range(args.scenes):
        seed = 7000 + i
        for mode in modes:
            r = run_scene(seed, args.fraction, mode)
            rows[mode].append(r)
            print(f"{seed:>5} {mode:>8} | {r['lines_on_boundary']:>10} "
                  f"{r['paras_at_collar']:>12} {r['found'] / max(r['truth'], 1):>7.3f} "
                  f"{r['det_ok'] / max(r['det'], 1):>9.3f} | {r['match_err']:>9.2f} "
                  f"{r['match_dist']:>5.1f} {r['match_conf']:>5.2f} | {r['black_texels']:>9.4f} | "
                  f"{r['features_ms']:>11.0f} {r['match_ms']:>8.0f}")
    print()
    names = {"declared": "declared (Sideview)", "ignored": "ignored (competitor)",
             "none": "no collar (reference)"}
    for mode in modes:
        R = rows[mode]
        tot = lambda k: sum(r[k] for r in R)
        ok = sum(r["match_err"] < 1.0 for r in R)
        print(f"{names[mode]:>22}: lines on the "
              f"boundary {tot('lines_on_boundary')}, parallelograms at the collar "
              f"{tot('paras_at_collar')}, recall {tot('found') / max(tot('truth'), 1):.3f} "
              f"({tot('found')}/{tot('truth')}), precision {tot('det_ok') / max(tot('det'), 1):.3f}, "
              f"match within 1 px {ok}/{len(R)} (median confidence "
              f"{np.median([r['match_conf'] for r in R]):.2f}), black texels "
              f"{np.mean([r['black_texels'] for r in R]):.4f}")
    print(f"(collar {args.fraction:.0%} of each 1024^2 tile; recall and precision over the truth "
          "quads and detections wholly on data)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
