"""Benchmark of side-view mapping and glTF export on simulated ADS40-like scenes.

Measures, per scene (simulated with seeds the tests never use):

- speed: ``map_textures`` as the service calls it (z-buffer rendered inside), ``export_glb``,
  best of ``--repeat`` runs;
- geometry: the largest distance between a glb vertex (after origin and axes) and its model
  vertex;
- correctness, from the glb itself: points sampled uniformly on the glb's textured wall
  triangles; a point is *visible* when the ground-truth face-id buffer of the simulator gives its
  face at the pixel nearest its projection and at the 8 pixels around it (points within a pixel of
  a face's outline are not judged), *hidden* when those 9 pixels all belong to another building.
  The texture colour (bilinear through the glb's UVs in its atlas) is compared with the image
  (bilinear at the point's projection): visible points should match within 20 levels (max over
  R, G, B); a hidden point "carries the occluder's colour" when it matches the image there
  (which shows the occluder) within 20 levels while that colour is not itself within 20 levels of
  the neutral fill;
- validity: the Khronos glTF-Validator (tools/gltf-validator) on every glb.

Simulated scenes are cached under ``.cache/bench_texture/`` (the 4096 x 4096 one takes minutes to
render); ``--no-cache`` renders afresh.

Usage::

    .venv/bin/python bench/bench_texture.py [--scenes 1k,2k,4k] [--repeat 3] [--json]
"""
from __future__ import annotations

import argparse
import json
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.camera import SimpleCamera  # noqa: E402
from pipeline.gltf import export_glb, gltf_to_model, read_accessor, read_glb, read_image  # noqa: E402
from pipeline.texture import TextureParams, map_textures  # noqa: E402

CACHE = ROOT / ".cache" / "bench_texture"
VALIDATOR = ROOT / "tools" / "gltf-validator"

#: name -> (seed, (W, H), offset from nadir (px), buildings). Seeds 9001+ are bench-only.
SCENES = {
    "1k": (9001, (1024, 1024), (4000.0, 0.0), 15),
    "2k": (9002, (2048, 2048), (-3500.0, 1500.0), 60),
    "4k": (9003, (4096, 4096), (4500.0, -800.0), 200),
}
TARGET_S = {"1k": 0.5, "4k": 5.0}
#: Real LoD2 models from ../shared/data/models rendered by the simulator (skipped when absent):
#: name -> (file, seed, (W, H), offset).
REAL = {
    "rotterdam": ("rotterdam_subset_lod2.dxf", 9011, (1024, 1024), (4000.0, 1000.0)),
}
SHARED_MODELS = ROOT.parent / "shared" / "data" / "models"


def load_scene(name: str, use_cache: bool = True) -> dict:
    """The scene's image, 16-bit image, camera, model and ground-truth z-buffer (cached)."""
    path = CACHE / f"{name}.v2.pkl"  # v2: CityModel gained its array cache (old pickles lack it)
    if use_cache and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    from pipeline.simulate import simulate_scene

    t0 = time.perf_counter()
    if name in REAL:
        from pipeline.dxf import load_dxf

        file, seed, size, offset = REAL[name]
        model = load_dxf((SHARED_MODELS / file).read_bytes())
        sc = simulate_scene(seed, size=size, offset=offset, model=model)
    else:
        seed, size, offset, nb = SCENES[name]
        sc = simulate_scene(seed, size=size, offset=offset, n_buildings=nb)
    c = sc.camera
    data = {
        "image_rgb": sc.image_rgb,
        "image_4band": sc.image_4band,
        "camera": (c.focal_px, tuple(c.center), c.u0, c.v0),
        "model": sc.model,
        "gt_face_id": sc.zbuffer.face_id,
        "simulate_s": time.perf_counter() - t0,
    }
    CACHE.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        pickle.dump(data, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return data


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    H, W = img.shape[:2]
    x = np.clip(x, 0, W - 1)
    y = np.clip(y, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = img
    return ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x0 + 1]
            + (1 - fx) * fy * im[y0 + 1, x0] + fx * fy * im[y0 + 1, x0 + 1])


def evaluate(glb: bytes, model, camera, image_rgb, gt_face_id, fill: int, rng,
             points_per_m2: float = 2.0, max_points: int = 400_000) -> dict:
    """Geometry error and colour agreement of a glb (see the module docstring)."""
    gltf, bin_data = read_glb(glb)
    origin = gltf["scenes"][0]["extras"]["origin"]
    building_of = np.array([f.building for f in model.faces])
    kinds = np.array([f.kind for f in model.faces])
    atlases = {}
    geo_err = 0.0
    vis_err, hid_carry, hid_n, hid_distinct = [], 0, 0, 0
    H, W = gt_face_id.shape
    for mesh in gltf.get("meshes", []):
        for prim in mesh["primitives"]:
            fids = prim["extras"]["face_ids"]
            pos = read_accessor(gltf, bin_data, prim["attributes"]["POSITION"]).astype(float)
            xyz = gltf_to_model(pos, origin)
            counts = [len(model.faces[f].vertices) for f in fids]
            vface = np.repeat(fids, counts)
            ref = np.concatenate([model.faces[f].vertices for f in fids])
            geo_err = max(geo_err, float(np.abs(xyz - ref).max()))
            if "TEXCOORD_0" not in prim["attributes"]:
                continue
            uv = read_accessor(gltf, bin_data, prim["attributes"]["TEXCOORD_0"]).astype(float)
            ind = read_accessor(gltf, bin_data, prim["indices"]).reshape(-1, 3).astype(np.int64)
            tface = vface[ind[:, 0]]
            walls = kinds[tface] == "wall"
            if not walls.any():
                continue
            ind, tface = ind[walls], tface[walls]
            t = xyz[ind]
            area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
            n = int(min(max_points, max(1, area.sum() * points_per_m2)))
            k = rng.choice(len(ind), n, p=area / area.sum())
            r1, r2 = rng.random(n), rng.random(n)
            s = np.sqrt(r1)
            bary = np.column_stack([1 - s, s * (1 - r2), s * r2])
            p = np.einsum("nk,nkd->nd", bary, xyz[ind[k]])
            q = np.einsum("nk,nkd->nd", bary, uv[ind[k]])
            face = tface[k]
            mat = gltf["materials"][prim["material"]]
            src = gltf["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]["source"]
            if src not in atlases:
                atlases[src] = read_image(gltf, bin_data, src).astype(np.float32)
            atlas = atlases[src]
            ah, aw = atlas.shape[:2]
            tex = bilinear(atlas, q[:, 0] * aw - 0.5, q[:, 1] * ah - 0.5)
            pix, _ = camera.project(p)
            xi, yi = np.rint(pix[:, 0]).astype(np.int64), np.rint(pix[:, 1]).astype(np.int64)
            inb = (xi >= 1) & (xi < W - 1) & (yi >= 1) & (yi < H - 1)
            xi, yi = np.clip(xi, 1, W - 2), np.clip(yi, 1, H - 2)
            same = inb.copy()
            other = inb.copy()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    g = gt_face_id[yi + dy, xi + dx]
                    same &= g == face
                    other &= (g >= 0) & (building_of[np.maximum(g, 0)] != building_of[face])
            img = bilinear(image_rgb.astype(np.float32), pix[:, 0], pix[:, 1])
            diff = np.abs(tex - img).max(axis=1)
            vis_err.append(diff[same])
            distinct = np.abs(img - fill).max(axis=1) > 20
            hid_n += int(other.sum())
            hid_distinct += int((other & distinct).sum())
            hid_carry += int((other & distinct & (diff <= 20)).sum())
    vis = np.concatenate(vis_err) if vis_err else np.zeros(0)
    return {
        "geometry_max_err_m": geo_err,
        "visible_points": int(vis.size),
        "visible_within_20": float(np.mean(vis <= 20)) if vis.size else float("nan"),
        "visible_err_p50_p90": [float(x) for x in np.percentile(vis, [50, 90])] if vis.size else [],
        "hidden_points": hid_n,
        "hidden_distinct_points": hid_distinct,
        "hidden_carry_occluder": hid_carry / hid_distinct if hid_distinct else 0.0,
    }


def validate(paths: list[Path]) -> dict:
    """Run the Khronos validator on glb files; None when Node or the package is missing."""
    node = shutil.which("node")
    if node is None or not (VALIDATOR / "node_modules" / "gltf-validator").exists():
        return {"skipped": "node or tools/gltf-validator/node_modules missing "
                           "(npm ci --prefix tools/gltf-validator)"}
    out = subprocess.run([node, str(VALIDATOR / "validate.mjs"), "--json", *map(str, paths)],
                         capture_output=True, text=True, timeout=600)
    rep = json.loads(out.stdout)
    return {Path(r["file"]).name: {k: r[k] for k in ("errors", "warnings", "infos", "hints")}
            for r in rep["results"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="1k,2k,4k,rotterdam",
                    help=f"comma-separated, from {', '.join([*SCENES, *REAL])}")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = ap.parse_args(argv)
    params = TextureParams()
    results = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_texture_"))
    glbs = []
    for name in args.scenes.split(","):
        if name in REAL and not (SHARED_MODELS / REAL[name][0]).exists():
            print(f"skipping {name}: {SHARED_MODELS / REAL[name][0]} not found", file=sys.stderr)
            continue
        sc = load_scene(name, not args.no_cache)
        f, c, u0, v0 = sc["camera"]
        cam = SimpleCamera(f, c, u0, v0)
        model = sc["model"]
        best_map, best_exp, timings = np.inf, np.inf, {}
        for _ in range(args.repeat):
            tm_ms: dict = {}
            t0 = time.perf_counter()
            tm = map_textures(sc["image_rgb"], model, cam, params, timings=tm_ms)
            t1 = time.perf_counter()
            glb = export_glb(tm)
            t2 = time.perf_counter()
            if t1 - t0 < best_map:
                best_map, timings = t1 - t0, tm_ms
            best_exp = min(best_exp, t2 - t1)
        t0 = time.perf_counter()
        tm16 = map_textures(sc["image_4band"], model, cam, params)
        t16 = time.perf_counter() - t0
        path = tmp / f"{name}.glb"
        path.write_bytes(glb)
        path16 = tmp / f"{name}_16bit.glb"
        path16.write_bytes(export_glb(tm16))
        glbs += [path, path16]
        ev = evaluate(glb, model, cam, sc["image_rgb"], sc["gt_face_id"],
                      params.texture_fill_grey, np.random.default_rng(0))
        H, W = sc["image_rgb"].shape[:2]
        results[name] = {
            "size": [W, H],
            "buildings": len(model.buildings),
            "faces": len(model.faces),
            "textured_faces": tm.stats["textured_faces"],
            "atlases": tm.stats["atlas_shapes"],
            "packing_efficiency": round(tm.stats["packing_efficiency"], 3),
            "map_s": round(best_map, 3),
            "export_s": round(best_exp, 3),
            "map_16bit_s": round(t16, 3),
            "stages_ms": {k: round(v, 1) for k, v in timings.items()},
            "glb_mb": round(len(glb) / 1e6, 2),
            **ev,
        }
    val = validate(glbs)
    shutil.rmtree(tmp, ignore_errors=True)
    checks = {}
    for name, r in results.items():
        checks[f"{name} geometry <= 1 cm"] = r["geometry_max_err_m"] <= 0.01
        checks[f"{name} visible within 20 >= 90%"] = r["visible_within_20"] >= 0.9
        checks[f"{name} hidden carry occluder <= 5%"] = r["hidden_carry_occluder"] <= 0.05
        if name in TARGET_S:
            checks[f"{name} map_textures <= {TARGET_S[name]} s"] = r["map_s"] <= TARGET_S[name]
    if "skipped" not in val:
        checks["validator: zero errors"] = all(v["errors"] == 0 for v in val.values())
    if args.json:
        print(json.dumps({"results": results, "validator": val, "checks": checks}, indent=1))
    else:
        for name, r in results.items():
            print(f"== {name}: {r['size'][0]}x{r['size'][1]}, {r['buildings']} buildings, "
                  f"{r['faces']} faces ({r['textured_faces']} textured)")
            for k, v in r.items():
                if k not in ("size", "buildings", "faces", "textured_faces"):
                    print(f"   {k}: {v}")
        print("== validator:", json.dumps(val))
        for k, ok in checks.items():
            print(f"{'PASS' if ok else 'FAIL'}  {k}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
