"""The whole /features pipeline on 4096 x 4096 aerial-like tiles, single thread.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_features                # all tiles, best of 3
    .venv/bin/python -m bench.bench_features --repeat 5 --no-simulated

Tiles: the synthetic aerial-like tile of ``bench/bench_lines.py`` (roofs, shadows, roads,
noise) and a simulated ADS40-like 4096 x 4096 city tile (``pipeline/simulate.py``, seed 4096,
3,000 px east of the nadir, 200 buildings; cached as PNG under ``.cache/bench_features``), the
latter also as ADS40 deliveries come: a 16-bit 4-band (NIR, R, G, B) TIFF, uncompressed
(its RGB bands are the 8-bit ones x 16 + 8, i.e. 12-bit data; NIR is a copy of G), and that
TIFF with ~1/3 of it a no-data collar declared by the GDAL_NODATA tag (the no-data mask, the
stretch of the data only and the dropped edges: fewer pixels hold scene, so the other stages
take less).
For each: decode, the intensity, edges, tracking + Hough + fusing, perceptual organisation,
and the JSON body -- everything ``POST /features`` does but the HTTP transport -- with the
stage split, and OpenCV's LSD timed on the same grey image for reference (LSD gives lines
only, no corners or parallelograms). Then the decode alone of the 16-bit tile under the usual
TIFF compressions (deflate with and without the horizontal predictor, LZW: tifffile decodes
LZW only with the optional ``imagecodecs`` package).
"""
from __future__ import annotations

import argparse
import importlib.util
import io
import json
import os
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bench.bench_lines import aerial_tile, make_lsd  # noqa: E402
from pipeline.features import extract_features, features_to_bytes  # noqa: E402
from pipeline.imageio import intensity_image, load_image  # noqa: E402

CACHE = Path(__file__).resolve().parents[1] / ".cache" / "bench_features"


def _png(img: np.ndarray) -> bytes:
    if img.ndim == 3:
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


def tiles(simulated: bool) -> dict[str, bytes]:
    out = {"synthetic 4096^2": _png(np.clip(aerial_tile(4096, 0), 0, 255).astype(np.uint8))}
    if simulated:
        CACHE.mkdir(parents=True, exist_ok=True)
        path = CACHE / "simulated_4096_seed4096.png"
        if not path.exists():
            from pipeline.simulate import simulate_scene

            sc = simulate_scene(4096, size=(4096, 4096), offset=(3000.0, 0.0), n_buildings=200)
            path.write_bytes(_png(sc.image_rgb))
        out["simulated 4096^2 (200 bldg)"] = path.read_bytes()
        nirgb = ads40_bands(load_image(out["simulated 4096^2 (200 bldg)"]).pixels)
        out["simulated 16-bit NIRGB TIFF"] = _tiff(nirgb)
        # A strip's collar: the west third beyond a slanted line is no-data (0, GDAL_NODATA),
        # what the mask, the masked stretch and the dropped edges cost on the dense tile.
        yy, xx = np.mgrid[:4096, :4096]
        collared = nirgb.copy()
        collared[xx + 0.3 * yy < 1365 + 0.15 * 4096] = 0
        out["16-bit TIFF, no-data collar"] = _tiff(collared,
                                                  extratags=[(42113, "s", 0, "0", True)])
    return out


def ads40_bands(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint16 NIR, R, G, B of 12-bit range from an 8-bit RGB tile."""
    v = rgb.astype(np.uint16) * np.uint16(16) + np.uint16(8)
    return np.ascontiguousarray(np.concatenate([v[:, :, 1:2], v], axis=2))


def _tiff(arr: np.ndarray, **kw) -> bytes:
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="minisblack", planarconfig="contig", **kw)
    return buf.getvalue()


def tiff_decode_rows(arr: np.ndarray, repeat: int) -> list[str]:
    """Decode-only times of the 16-bit tile under the common TIFF compressions."""
    rows = []
    for name, kw in (("uncompressed", {}), ("deflate", {"compression": "zlib"}),
                     ("deflate + predictor 2", {"compression": "zlib", "predictor": 2}),
                     ("LZW + predictor 2", {"compression": "lzw", "predictor": 2})):
        try:
            data = _tiff(arr, **kw)
        except Exception as exc:  # LZW needs imagecodecs to write as well
            rows.append(f"  {name:<24} not measured: {str(exc)[:70]}")
            continue
        t = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            load_image(data)
            t.append((time.perf_counter() - t0) * 1e3)
        rows.append(f"  {name:<24} {min(t):>7.0f} ms  ({len(data) / 2**20:.0f} MiB)")
    return rows


def run_once(data: bytes, params: dict | None = None) -> tuple[dict[str, float], dict[str, int]]:
    """One /features run: the stage times (ms) and the numbers of lines and parallelograms."""
    t0 = time.perf_counter()
    tile = load_image(data)
    t_dec = (time.perf_counter() - t0) * 1e3
    res = extract_features(tile, params)
    t1 = time.perf_counter()
    features_to_bytes(res, tile)  # what the service sends
    t_json = (time.perf_counter() - t1) * 1e3
    tm = dict(res.timings_ms)
    tm["decode"] = t_dec
    tm["json"] = t_json
    tm["all"] = (time.perf_counter() - t0) * 1e3
    return tm, {"lines": len(res.lines), "parallelograms": len(res.shapes.parallelograms.belief)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-simulated", action="store_true")
    ap.add_argument("--params", type=json.loads, default=None, metavar="JSON",
                    help="the request's params object, e.g. '{\"ranker\": false}'")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    lsd = make_lsd()
    print(f"/features single-thread, best of {args.repeat} (load average {os.getloadavg()[0]:.1f})")
    hdr = (f"{'tile':<28} {'decode':>7} {'inten':>6} {'edges':>7} {'lines':>7} {'shapes':>7} {'json':>6} "
           f"{'total':>7} {'w/o dec':>8} {'lines#':>7} {'paras':>6} | {'LSD ms':>7} {'LSD #':>6}")
    print(hdr)
    print("-" * len(hdr))
    for name, data in tiles(not args.no_simulated).items():
        run_once(data, args.params)  # warm-up: kernels loaded from the numba cache
        best, body, runs = None, None, []
        for _ in range(args.repeat):
            tm, body = run_once(data, args.params)
            runs.append(tm)
            if best is None or tm["all"] < best["all"]:
                best = tm
        # each stage's own best over the repeats: steadier than the best run's split on a
        # shared machine (their sum is what the stages cost without interference)
        mins = {k: min(r[k] for r in runs) for k in best}
        mins["all"] = sum(mins[k] for k in ("decode", "intensity", "edges", "lines", "shapes", "json"))
        if data[:4] == b"\x89PNG":
            gray = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        else:  # the 16-bit tile: LSD takes 8 bits, so the stretched intensity, rounded
            gray = np.rint(intensity_image(load_image(data))).astype(np.uint8)
        t_lsd = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            segs = lsd(gray)
            t_lsd.append((time.perf_counter() - t0) * 1e3)
        print(f"{name:<28} {best['decode']:>7.0f} {best['intensity']:>6.0f} {best['edges']:>7.0f} {best['lines']:>7.0f} "
              f"{best['shapes']:>7.0f} {best['json']:>6.0f} {best['all']:>7.0f} "
              f"{best['all'] - best['decode']:>8.0f} {body['lines']:>7} {body['parallelograms']:>6} | "
              f"{min(t_lsd):>7.0f} {len(segs):>6}")
        print(f"{'  stage minima':<28} {mins['decode']:>7.0f} {mins['intensity']:>6.0f} {mins['edges']:>7.0f} "
              f"{mins['lines']:>7.0f} {mins['shapes']:>7.0f} {mins['json']:>6.0f} {mins['all']:>7.0f} "
              f"{mins['all'] - mins['decode']:>8.0f}")
    print("(ms; 'total' = decode + intensity + edges + lines + shapes + JSON; target: total <= 1000 ms;\n"
          " a tile's first row is its best run, 'stage minima' each stage's best run and their sum)")
    if not args.no_simulated:
        print("decode only, the 16-bit NIR,R,G,B tile as TIFF (tifffile"
              f"{' + imagecodecs' if importlib.util.find_spec('imagecodecs') else ', no imagecodecs'}):")
        sim = load_image((CACHE / "simulated_4096_seed4096.png").read_bytes()).pixels
        print("\n".join(tiff_decode_rows(ads40_bands(sim), args.repeat)))
    import pipeline.imageio as imageio

    fast = getattr(imageio, "_FAST_INFLATE", None) is not None
    print(f"PNG decode: {'ISA-L inflate + compiled unfiltering' if fast else 'cv2.imdecode (zlib)'}"
          f"{'' if importlib.util.find_spec('isal') else ' (isal not installed)'}")


if __name__ == "__main__":
    main()
