"""Benchmark of parallelogram extraction (paper II.C): recall and precision against true outlines.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_shapes                    # 4 simulated tiles, default params
    .venv/bin/python -m bench.bench_shapes --seeds $(seq 1 12) \
        --heldout $(seq 101 116) $(seq 201 216) $(seq 301 316) \
        --offset 3000,0 4500,1500                             # train and held-out, the issue's set
    .venv/bin/python -m bench.bench_shapes --sweep facade_start_px=10,14 evidence_band_px=1,2
    .venv/bin/python -m bench.bench_shapes --mode evidence-truevp   # the true nadir as the VP
    .venv/bin/python -m bench.bench_shapes --mode paper rules evidence  # with / without ranking
    .venv/bin/python -m bench.bench_shapes --timing 0         # skip the 20,000-segment timing
    .venv/bin/python -m bench.bench_shapes --why --set unattached_belief=0.55  # why quads are missed
    .venv/bin/python -m bench.bench_shapes --model ../shared/data/models/rotterdam_subset_lod2.dxf \
        --seeds 1 2 3 4 --timing 0                            # a real city model, simulated imagery

1. Scenes come from :func:`pipeline.simulate.simulate_scene` (procedural city, ADS40 camera,
   shadows, clutter, sensor noise; 1024 x 1024 px by default, ``--offset`` px from the nadir so
   facades show). Its ``quads`` are the truth: roofs and walls whose outline is a quadrilateral
   with at least 150 visible px and 60 % of the projected face visible (``TruthParams``).
   With ``--model`` the simulator renders the given DXF city model(s) instead of its procedural
   city (every seed at every offset, per model; a generalisation check: the real LoD2 models
   of ``../shared/data/models`` are low-rise, with pitched roofs of many small faces).
   Rendered scenes are cached in ``artifacts/bench_shapes/`` (git-ignored). ``--seeds`` are the
   scenes to tune on; ``--heldout`` scenes are reported beside them and must not be tuned on
   (the README's figures: tuned on seeds 1-12, held out 101-116, 201-216 and 301-316; the
   first 16 alone are harder than the others: 0.573 recall where the other 32 gave 0.663
   with the same code).
2. Lines: :func:`pipeline.edges.detect_edges` then :func:`pipeline.lines.detect_lines` on the
   service's intensity image (Rec. 601 luma), default parameters. Shapes:
   :func:`pipeline.shapes.organise` in the modes of ``--mode``: ``paper`` (lines only, the
   paper's grouping), ``evidence`` (with the edge map: edge support, estimated vanishing point,
   facades, roof / facade semantics and the learned ranking), ``rules`` (evidence without the
   ranking: the hand-set beliefs decide), ``evidence-truevp`` (the true nadir given as the
   vanishing point: the estimate's cost). ``--sweep`` runs the evidence mode. The ranker
   (``bench/train_ranker.py``) was trained on seeds 1-28 and 41-80 and chosen on 29-40: with
   it the seeds 1-12 are training tiles, so their figures are optimistic; the held-out ones
   (101-116, 201-216, 301-316) are not among its seeds.
3. Matching: one-to-one, greedy by IoU, a detection matches a truth quad at IoU >= ``--iou``
   (0.5), both clipped to the tile (a face the tile shows in part counts with its visible part).
   Recall = matched truth / truth, over all truth quads; also per kind (roof, wall) and, for
   walls, per thickness bucket (< 10, 10-20, >= 20 px; thickness = visible area / longest side).
   Two precisions are reported side by side:

   * **strict**: matched detections / all detections. Clutter the truth does not list -- roof
     fixtures, parked cars, shadows, lane markings, but also L-shaped roofs and faces less than
     60 % visible -- counts against precision, as it would in matching.
   * **don't-care** (the "difficult" / "iscrowd" protocol of PASCAL VOC and COCO): a detection
     that matches no truth quad is IGNORED (neither TP nor FP) when it lies on a real face that
     the truth omits: a roof or wall outline of ``scene.outlines`` that is not a truth quad
     (non-quadrilateral outline such as an L-shaped roof, or < 60 % / < 150 px visible) and
     either IoU >= 0.5 with that face's visible outline (its polygon clipped to the tile), or
     >= 70 % of the detection's area (in the tile) inside that face's polygon. Precision =
     TP / (TP + FP) over the non-ignored detections; the share of ignored detections is printed.
     Detections on truth faces that miss IoU 0.5 stay false positives (bad localisation).
     Two choices of this bench beyond that wording: ``ground`` outlines (building footprints,
     hidden under their building) and faces with no visible pixel (back-facing walls, whose
     projection lies over the roof) are never don't-care faces, else a badly placed roof would
     be excused by the footprint or the back wall under it. Non-convex outlines are compared
     by rasterising both polygons (1/8 px vertex precision, OpenCV fillPoly) in their common
     bounding box clipped to the tile.

   Detections are split into closed, complemented and facade parallelograms (TP / all).
4. ``--why`` (evidence mode, per kind): each missed truth quad falls in one class: (a) a
   detection at IoU 0.3-thr (which side of the truth is off, + outwards, and by how much:
   walls' top / bottom / vertical sides, roofs' near / far sides as seen from the nadir); else
   by its sides with lines on them (within 3 px and 10 degrees, covering 30 % of the side): (b)
   >= 3, (c) 2, (d) fewer; and for (b-d) whether a candidate at IoU >= thr was made at all
   (among every parallelogram before the conflict rules, read by wrapping
   ``pipeline.shapes._within_pair_budget`` in the bench) and what killed it. Thin walls satisfy
   "lines on >= 3 sides" with one line (their sides lie within 3 px of each other). Walls are
   also grouped (:func:`wall_groups`: seen edge-on, under an L-shaped roof, under a found or
   missed quad roof, other), and the oracle's reach is printed (:func:`tally_reach`): the true
   quads that some candidate made matches at IoU >= thr, i.e. what a perfect choice among the
   candidates (ranking and conflicts) could find -- the bound the candidates set.
   ``--set NAME=V`` overrides the base parameters.
5. Timing: ``organise`` on 20,000 random segments (10-120 px) in a 4096^2 tile, single thread,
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


#: Cache format version (bump when the stored fields change): v2 adds the face outlines, v3
#: their buildings.
CACHE_VERSION = 3


def load_scene(seed: int, size: int, offset: tuple[float, float],
               model: Path | None = None) -> dict:
    """A simulated tile: ``gray`` (H, W) float32 intensity, the truth ``quads`` (T, 4, 2),
    ``kinds`` (T,), ``quad_px`` (T,) visible px, ``quad_face`` (T,) face ids, and the face
    outlines: ``out_poly`` (list of (k, 2)), ``out_kind``, ``out_face``, ``out_building``,
    ``out_px`` (visible px) and ``out_truth`` (the face is a truth quad). ``model``: a DXF rendered in place of the
    procedural city (the seed then draws the appearance only)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    tag = ""
    if model is not None:
        import hashlib

        tag = "_" + hashlib.sha256(Path(model).read_bytes()).hexdigest()[:12]
    f = CACHE / f"scene_v{CACHE_VERSION}_{seed}_{size}_{offset[0]:g}_{offset[1]:g}{tag}.npz"
    if not f.exists():
        from pipeline.simulate import simulate_scene

        city = None
        if model is not None:
            from pipeline.dxf import load_dxf

            city = load_dxf(Path(model).read_bytes())
        s = simulate_scene(seed, size=(size, size), offset=offset, model=city)
        gray = intensity_image(Tile(s.image_rgb, "png"))
        quads = np.array([_clockwise(q.vertices) for q in s.quads]).reshape(-1, 4, 2)
        qface = np.array([q.face for q in s.quads], np.int64)
        polys = [np.asarray(o.polygon, float).reshape(-1, 2) for o in s.outlines]
        np.savez_compressed(
            f, gray=gray, quads=quads, kinds=np.array([q.kind for q in s.quads], dtype="U8"),
            quad_px=np.array([q.visible_px for q in s.quads], np.int64), quad_face=qface,
            out_kind=np.array([o.kind for o in s.outlines], dtype="U8"),
            out_face=np.array([o.face for o in s.outlines], np.int64),
            out_building=np.array([o.building for o in s.outlines], np.int64),
            out_px=np.array([o.visible_px for o in s.outlines], np.int64),
            out_truth=np.isin([o.face for o in s.outlines], qface),
            out_len=np.array([len(p) for p in polys], np.int64),
            out_xy=np.concatenate(polys) if polys else np.zeros((0, 2)))
    z = dict(np.load(f))
    cut = np.cumsum(z.pop("out_len"))[:-1]
    z["out_poly"] = np.split(z.pop("out_xy"), cut) if len(z["out_kind"]) else []
    return z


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


def _raster(poly: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Mask (h, w) of pixel centres inside ``poly`` in the window at (x0, y0)."""
    m = np.zeros((h, w), np.uint8)
    pts = np.round((np.asarray(poly, float) - (x0, y0)) * 8).astype(np.int32)
    cv2.fillPoly(m, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=3)
    return m.view(bool)


def dont_care(det: np.ndarray, unmatched: np.ndarray, sc: dict, shape, thr: float = 0.5,
              inside_min: float = 0.7) -> np.ndarray:
    """True for unmatched detections lying on a real face the truth omits (module docstring,
    3.): a roof / wall outline with visible pixels that is not a truth quad, with IoU >= thr
    against the detection (both clipped to the tile) or holding >= inside_min of its area."""
    h, w = shape
    out = np.zeros(len(det), bool)
    cand = [k for k in range(len(sc["out_kind"])) if not sc["out_truth"][k]
            and sc["out_kind"][k] in ("roof", "wall") and sc["out_px"][k] > 0]
    if not cand or not unmatched.any():
        return out
    polys = [sc["out_poly"][k] for k in cand]
    lo = np.array([p.min(0) for p in polys])
    hi = np.array([p.max(0) for p in polys])
    for d in np.flatnonzero(unmatched):
        q = det[d]
        ql, qh = q.min(0), q.max(0)
        for k in np.flatnonzero((lo[:, 0] <= qh[0]) & (ql[0] <= hi[:, 0])
                                & (lo[:, 1] <= qh[1]) & (ql[1] <= hi[:, 1])):
            x0 = int(max(np.floor(min(ql[0], lo[k, 0])), 0))
            y0 = int(max(np.floor(min(ql[1], lo[k, 1])), 0))
            x1 = int(min(np.ceil(max(qh[0], hi[k, 0])) + 1, w))
            y1 = int(min(np.ceil(max(qh[1], hi[k, 1])) + 1, h))
            if x1 <= x0 or y1 <= y0:
                continue
            md = _raster(q, x0, y0, x1 - x0, y1 - y0)
            mf = _raster(polys[k], x0, y0, x1 - x0, y1 - y0)
            a_d = int(md.sum())
            if a_d == 0:
                continue
            inter = int((md & mf).sum())
            union = a_d + int(mf.sum()) - inter
            if inter >= inside_min * a_d or (union and inter >= thr * union):
                out[d] = True
                break
    return out


#: Wall thickness buckets (px): thickness = visible area / longest side of the truth quad.
THICK_EDGES = (10.0, 20.0)
THICK_NAMES = ("<10", "10-20", ">=20")


def _thickness(quads: np.ndarray, px: np.ndarray) -> np.ndarray:
    side = np.hypot(*(np.roll(quads, -1, axis=1) - quads).transpose(2, 0, 1)).max(axis=1)
    return px / np.maximum(side, 1e-9)


def evaluate(scenes, params: ShapeParams, thr: float, evidence: bool = True,
             vp: str = "estimate") -> dict:
    tot = {"det": 0, "det_ok": 0, "ignored": 0, "truth": 0, "truth_ok": 0, "roof": [0, 0],
           "wall": [0, 0], "thick": [[0, 0] for _ in THICK_NAMES], "complemented": 0,
           "complemented_ok": 0, "facade": 0, "facade_ok": 0, "ms": 0.0}
    for sc in scenes:
        gray, lines, quads, kinds = sc["gray"], sc["lines"], sc["quads"], sc["kinds"]
        t0 = time.perf_counter()
        sh = organise(lines, params, image_shape=gray.shape,
                      edges=sc["edges"] if evidence else None,
                      vanishing_point=sc["nadir"] if vp == "truth" else None)
        tot["ms"] += (time.perf_counter() - t0) * 1e3
        P = sh.parallelograms
        dm, tm = match(P.vertices, quads, thr, gray.shape)
        ign = dont_care(P.vertices, ~dm, sc, gray.shape, thr)
        fac = P.source == SOURCE_FACADE
        tot["det"] += len(P)
        tot["det_ok"] += int(dm.sum())
        tot["ignored"] += int(ign.sum())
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
        bucket = np.searchsorted(THICK_EDGES, _thickness(quads, sc["quad_px"]), "right")
        for b in range(len(THICK_NAMES)):
            m = (kinds == "wall") & (bucket == b)
            tot["thick"][b][0] += int(m.sum())
            tot["thick"][b][1] += int((tm & m).sum())
    return tot


#: ``--why`` diagnosis: a line lies on a truth side when within this distance (px) of it,
#: within ``WHY_ANGLE_DEG`` of its direction; the side has lines when they cover ``WHY_COVER``
#: of its length. A detection at IoU ``WHY_IOU_LO``-thr with a missed quad is a localisation miss.
WHY_DIST_PX = 3.0
WHY_ANGLE_DEG = 10.0
WHY_COVER = 0.3
WHY_IOU_LO = 0.3
WHY_CLASSES = ("a IoU 0.3-0.5", "b lines >=3 sides", "c lines 2 sides", "d lines <2 sides")


def _sides_with_lines(quad: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """(4,) bool: does each side of ``quad`` have lines covering WHY_COVER of its length?"""
    lo, hi = quad.min(0) - 2 * WHY_DIST_PX, quad.max(0) + 2 * WHY_DIST_PX
    near = ((np.minimum(p1, p2) <= hi) & (np.maximum(p1, p2) >= lo)).all(axis=1)
    a, b = p1[near], p2[near]
    out = np.zeros(4, bool)
    if not len(a):
        return out
    ld = b - a
    ll = np.hypot(*ld.T)
    cos_min = np.cos(np.radians(WHY_ANGLE_DEG))
    for k in range(4):
        s0, s1 = quad[k], quad[(k + 1) % 4]
        L = float(np.hypot(*(s1 - s0)))
        if L < 1e-9:
            continue
        t = (s1 - s0) / L
        n = np.array([-t[1], t[0]])
        par = np.abs(ld @ t) >= cos_min * np.maximum(ll, 1e-9)
        ta, tb = (a - s0) @ t, (b - s0) @ t
        da, db = (a - s0) @ n, (b - s0) @ n
        lo_t, hi_t = np.minimum(ta, tb), np.maximum(ta, tb)
        c0, c1 = np.clip(lo_t, 0, L), np.clip(hi_t, 0, L)
        # distance at the overlap's ends (the line is straight: linear in t)
        span = np.maximum(hi_t - lo_t, 1e-9)
        f0, f1 = (c0 - lo_t) / span, (c1 - lo_t) / span
        d_lo = np.where(ta <= tb, da, db)
        d_hi = np.where(ta <= tb, db, da)
        e0 = d_lo + (d_hi - d_lo) * f0
        e1 = d_lo + (d_hi - d_lo) * f1
        ok = par & (c1 > c0) & (np.maximum(np.abs(e0), np.abs(e1)) <= WHY_DIST_PX)
        if not ok.any():
            continue
        iv = np.column_stack([c0[ok], c1[ok]])
        iv = iv[np.argsort(iv[:, 0])]
        cover, end = 0.0, 0.0
        for x0, x1 in iv:  # union of a few intervals on one side
            x0 = max(x0, end)
            if x1 > x0:
                cover += x1 - x0
                end = x1
        out[k] = cover >= WHY_COVER * L
    return out


def _side_labels(quad: np.ndarray, kind: str, nadir) -> list[str]:
    """Wall sides: ``vertical`` (on a ray to the nadir), ``top`` (the horizontal side farther
    from the nadir: the roof edge), ``bottom``; roof sides: ``near`` / ``far`` (nadir-facing or
    not) -- what the localisation is off on."""
    c = quad.mean(0)
    lab = []
    for k in range(4):
        s0, s1 = quad[k], quad[(k + 1) % 4]
        m = 0.5 * (s0 + s1)
        t = (s1 - s0) / max(np.hypot(*(s1 - s0)), 1e-9)
        r = m - np.asarray(nadir)
        r = r / max(np.hypot(*r), 1e-9)
        out_n = np.array([-t[1], t[0]])
        if out_n @ (m - c) < 0:
            out_n = -out_n
        if kind == "wall" and abs(t @ r) > np.cos(np.radians(15)):
            lab.append("vertical")
        elif kind == "wall":
            lab.append("top" if out_n @ r > 0 else "bottom")
        else:
            lab.append("far" if out_n @ r > 0 else "near")
    return lab


def _side_offsets(truth: np.ndarray, det: np.ndarray) -> np.ndarray:
    """(4,) signed offset (px, + outwards) of the detection's side nearest each truth side
    (among those within 20 degrees of its direction; nan when none)."""
    c = truth.mean(0)
    dt = [(det[(j + 1) % 4] - det[j]) for j in range(4)]
    out = np.full(4, np.nan)
    for k in range(4):
        s0, s1 = truth[k], truth[(k + 1) % 4]
        m = 0.5 * (s0 + s1)
        t = (s1 - s0) / max(np.hypot(*(s1 - s0)), 1e-9)
        n = np.array([-t[1], t[0]])
        if n @ (m - c) < 0:
            n = -n
        best = np.inf
        for j in range(4):
            u = dt[j] / max(np.hypot(*dt[j]), 1e-9)
            if abs(u @ t) < np.cos(np.radians(20)):
                continue
            # the detection side's line, at the truth side's midpoint, measured along n
            un = np.array([-u[1], u[0]])
            denom = un @ n
            if abs(denom) < 1e-9:
                continue
            off = ((det[j] - m) @ un) / denom
            if abs(off) < abs(best):
                best = off
        out[k] = best if np.isfinite(best) else np.nan
    return out


def why(scenes, params: ShapeParams, thr: float) -> str:
    """Why true quads are missed (``--why``): per kind, each missed quad in one class of
    WHY_CLASSES (a: a detection at IoU WHY_IOU_LO-thr, with which side is off and by how much;
    else by the number of its sides with lines on them), evidence mode, estimated VP."""
    cls = {k: np.zeros(len(WHY_CLASSES), int) for k in ("roof", "wall")}
    tot = {k: 0 for k in cls}
    offs = {k: {} for k in cls}
    worst = {k: {} for k in cls}
    missing = {k: {} for k in cls}
    thin = np.zeros(len(WHY_CLASSES), int)
    # where the (b-d) ones are lost: no candidate at IoU >= thr among all parallelograms made,
    # one made but killed (by the reason read off the most believed such candidate), or one
    # alive until the conflict rules; per class b, c, d
    fate = {k: {} for k in cls}
    import pipeline.shapes as shp

    seen = {}
    orig = shp._within_pair_budget

    def spy(V, bel, alive):  # the candidates before the conflict rules (bench-only wrapper)
        seen["V"], seen["alive"], seen["bel"] = V.copy(), alive.copy(), bel.copy()
        return orig(V, bel, alive)

    shp._within_pair_budget = spy
    try:
        out = _why_scenes(scenes, params, thr, cls, tot, offs, worst, missing, thin, fate, seen)
    finally:
        shp._within_pair_budget = orig
    return out


def _fate(made: np.ndarray, alive: np.ndarray, bel: np.ndarray, params: ShapeParams) -> str:
    """What became of the candidates ``made`` (indices) at IoU >= thr with a missed quad: none
    made; one alive until the conflict rules (lost there); else, by the most believed one, killed
    by a semantic cap (belief at mixed_belief or at an unattached cap), by its edge support
    (belief below evidence_belief_min otherwise) or by the later rules (size, facade contour);
    with the ranker on, killed by it (probability at most ranker_min) or as invalid geometry
    (non-convex, outside the tile). A tile without a vanishing point is read as ranked too.)"""
    if len(made) == 0:
        return "none made"
    if alive[made].any():
        return "lost in conflicts"
    b = float(bel[made].max())
    if params.ranker:  # the beliefs there are the ranker's (when it ran: a vanishing point)
        return "killed: ranker" if b <= params.ranker_min else "killed: geometry"
    caps = (params.mixed_belief, params.unattached_belief, params.unattached_facade_belief)
    if any(abs(b - c) < 1e-3 for c in caps):
        return "killed: semantic cap"
    if b <= params.evidence_belief_min:
        return "killed: edge support"
    return "killed: size / contour"


def wall_groups(sc: dict) -> np.ndarray:
    """Per truth quad of a scene, the ``--why`` group of a wall (``""`` for a roof): ``edge-on``
    (no side labelled top: its top and bottom lie within 15 degrees of the ray to the nadir,
    a wall seen nearly edge-on), else by its building's roof: ``under L roof`` (a roof outline
    of more than 4 vertices), ``under found quad roof`` / ``under missed quad roof`` (filled in
    by the caller from the match) as ``under quad roof``, or ``under other roof`` (a quad roof
    that is not a truth quad, or none)."""
    face_b = dict(zip(sc["out_face"].tolist(), sc["out_building"].tolist()))
    roof_n: dict[int, int] = {}
    for b, k, poly in zip(sc["out_building"].tolist(), sc["out_kind"], sc["out_poly"]):
        if k == "roof":
            roof_n[b] = max(roof_n.get(b, 0), len(poly))
    out = []
    for q, kind in enumerate(sc["kinds"]):
        if kind != "wall":
            out.append("")
        elif "top" not in _side_labels(sc["quads"][q], "wall", sc["nadir"]):
            out.append("edge-on")
        else:
            n = roof_n.get(face_b.get(int(sc["quad_face"][q]), -1), 0)
            out.append("under L roof" if n > 4 else "under quad roof" if n == 4
                       else "under other roof")
    return np.array(out, dtype="U20")


def tally_reach(out: dict, groups: np.ndarray, found: np.ndarray, reached: np.ndarray) -> dict:
    """Add one scene's truth quads to ``out``: per group name, ``[all, found, reached]``, where
    reached means some candidate (any parallelogram made, before the conflict rules) matches
    the quad at IoU >= thr -- what a perfect choice among the candidates could find (the
    oracle's reach); found is the output's match. ``"all"`` sums every group."""
    for g in [*np.unique(groups).tolist(), "all"]:
        m = np.ones(len(groups), bool) if g == "all" else groups == g
        c = out.setdefault(str(g), [0, 0, 0])
        c[0] += int(m.sum())
        c[1] += int((found & m).sum())
        c[2] += int((reached & m).sum())
    return out


def _why_scenes(scenes, params, thr, cls, tot, offs, worst, missing, thin, fate, seen) -> str:
    reach: dict[str, list[int]] = {}
    for sc in scenes:
        gray, lines, quads, kinds = sc["gray"], sc["lines"], sc["quads"], sc["kinds"]
        sh = organise(lines, params, image_shape=gray.shape, edges=sc["edges"])
        Mc = iou_matrix(seen["V"], quads, gray.shape)
        alive_c = seen["alive"]
        P = sh.parallelograms
        M = iou_matrix(P.vertices, quads, gray.shape)
        dm, tm = match(P.vertices, quads, thr, gray.shape)
        thick = _thickness(quads, sc["quad_px"])
        grp = wall_groups(sc).astype("U32")  # (the found / missed names are longer)
        roof_found = {int(sc["quad_face"][q]): bool(tm[q]) for q in np.flatnonzero(kinds == "roof")}
        face_b = dict(zip(sc["out_face"].tolist(), sc["out_building"].tolist()))
        b_found = {face_b[f]: ok for f, ok in roof_found.items() if f in face_b}
        for q in np.flatnonzero(kinds == "wall"):
            g = str(grp[q])
            if g == "under quad roof":
                found = b_found.get(face_b.get(int(sc["quad_face"][q]), -1))
                g = ("under found quad roof" if found else "under missed quad roof"
                     if found is not None else "under other roof")
            grp[q] = g
        tally_reach(reach, np.where(kinds == "wall", grp, "roof"), tm,
                    (Mc >= thr).any(axis=0) if Mc.size else np.zeros(len(quads), bool))
        for q in np.flatnonzero(~tm):
            kind = str(kinds[q])
            if kind not in cls:
                continue
            tot[kind] += 1
            lab = _side_labels(quads[q], kind, sc["nadir"])
            best = M[:, q].max() if len(P) else 0.0
            if best >= WHY_IOU_LO:
                c = 0
                o = _side_offsets(quads[q], P.vertices[int(M[:, q].argmax())])
                for k in range(4):
                    offs[kind].setdefault(lab[k], []).append(o[k])
                if np.isfinite(o).any():
                    k = int(np.nanargmax(np.abs(o)))
                    key = f"{lab[k]} {'out' if o[k] > 0 else 'in'}"
                    worst[kind].setdefault(key, []).append(abs(o[k]))
            else:
                has = _sides_with_lines(quads[q], lines.p1, lines.p2)
                n = int(has.sum())
                c = 1 if n >= 3 else 2 if n == 2 else 3
                made = np.flatnonzero(Mc[:, q] >= thr)
                key = f"{'bcd'[c - 1]} {_fate(made, alive_c, seen['bel'], params)}"
                fate[kind][key] = fate[kind].get(key, 0) + 1
                for k in np.flatnonzero(~has):
                    missing[kind][lab[k]] = missing[kind].get(lab[k], 0) + 1
            cls[kind][c] += 1
            if kind == "wall" and thick[q] < THICK_EDGES[0]:
                thin[c] += 1
    rows = []
    for kind in cls:
        rows.append(f"  {kind}: {tot[kind]} missed: " + ", ".join(
            f"{n} {v} ({v / max(tot[kind], 1):.0%})" for n, v in zip(WHY_CLASSES, cls[kind])))
        rows.append("    (a) worst side (count, median |offset| px): " + ", ".join(
            f"{k} {len(v)} {np.median(v):.1f}" for k, v in sorted(worst[kind].items(),
                                                                   key=lambda x: -len(x[1]))))
        rows.append("    (a) signed offset per side (median, 10-90 %): " + ", ".join(
            f"{k} {np.nanmedian(v):+.1f} [{np.nanpercentile(v, 10):+.1f}, "
            f"{np.nanpercentile(v, 90):+.1f}]" for k, v in sorted(offs[kind].items())
            if np.isfinite(v).any()))
        rows.append("    (b-d) sides without lines: " + ", ".join(
            f"{k} {v}" for k, v in sorted(missing[kind].items())))
        rows.append("    (b-d) a candidate at IoU >= thr? " + ", ".join(
            f"{k} {v}" for k, v in sorted(fate[kind].items())))
    rows.append("  walls < 10 px missed: " + ", ".join(
        f"{n} {v}" for n, v in zip(WHY_CLASSES, thin)))
    walls = {g: c for g, c in reach.items() if g not in ("all", "roof")}
    rows.append("  walls by kind (found / all, recall): " + ", ".join(
        f"{g} {c[1]}/{c[0]} ({c[1] / max(c[0], 1):.2f})" for g, c in sorted(walls.items())))
    a = reach.get("all", [0, 0, 0])
    rows.append(f"  oracle reach (a candidate at IoU >= {thr:g} among all made): {a[2]}/{a[0]} "
                f"({a[2] / max(a[0], 1):.3f}), found {a[1]} ({a[1] / max(a[2], 1):.1%} of the "
                "reach); per group (found / reached / all): " + ", ".join(
                    f"{g} {c[1]}/{c[2]}/{c[0]}" for g, c in sorted(reach.items()) if g != "all"))
    return "\n".join(rows)


def fmt(tot: dict) -> str:
    rec = tot["truth_ok"] / max(tot["truth"], 1)
    prec = tot["det_ok"] / max(tot["det"], 1)
    prec_dc = tot["det_ok"] / max(tot["det"] - tot["ignored"], 1)
    r_roof = tot["roof"][1] / max(tot["roof"][0], 1)
    r_wall = tot["wall"][1] / max(tot["wall"][0], 1)
    thick = ", ".join(f"{n} {ok / max(t, 1):.2f} of {t}"
                      for n, (t, ok) in zip(THICK_NAMES, tot["thick"]))
    n_closed = tot["det"] - tot["complemented"] - tot["facade"]
    ok_closed = tot["det_ok"] - tot["complemented_ok"] - tot["facade_ok"]
    return (f"recall {rec:.3f} ({tot['truth_ok']}/{tot['truth']}; roof {r_roof:.3f} of "
            f"{tot['roof'][0]}, wall {r_wall:.3f} of {tot['wall'][0]}; wall px {thick})  "
            f"precision strict {prec:.3f} ({tot['det_ok']}/{tot['det']}) don't-care "
            f"{prec_dc:.3f} ({tot['det_ok']}/{tot['det'] - tot['ignored']}, ignored "
            f"{tot['ignored'] / max(tot['det'], 1):.1%})  [closed {ok_closed}/{n_closed}, "
            f"complemented {tot['complemented_ok']}/{tot['complemented']}, facade "
            f"{tot['facade_ok']}/{tot['facade']}]  organise {tot['ms']:.0f} ms")


def random_segments(n: int, size: int, seed: int = 0):
    from types import SimpleNamespace

    rng = np.random.default_rng(seed)
    c = rng.uniform(0, size, (n, 2))
    a = rng.uniform(0, np.pi, n)
    ln = rng.uniform(10, 120, n)
    d = np.column_stack([np.cos(a), np.sin(a)]) * ln[:, None] / 2
    return SimpleNamespace(p1=c - d, p2=c + d)


def _load(seeds, size, offsets, models=(None,)):
    scenes = []
    for model in models:
        for offset in offsets:
            scenes += _load_one(seeds, size, offset, model)
    return scenes


def _load_one(seeds, size, offset, model):
    nadir = ((size - 1) / 2.0 - offset[0], (size - 1) / 2.0 - offset[1])
    scenes = []
    for s in seeds:
        sc = load_scene(s, size, offset, model)
        sc["edges"] = detect_edges(sc["gray"])
        sc["lines"] = detect_lines(sc["gray"], edge_map=sc["edges"])
        sc["nadir"] = nadir
        scenes.append(sc)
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
    ap.add_argument("--model", nargs="+", type=Path, default=None,
                    help="DXF city model(s) rendered by the simulator in place of its procedural "
                         "city (every seed at every offset per model: the seed draws the "
                         "appearance and the ground), e.g. the real LoD2 models of "
                         "../shared/data/models")
    ap.add_argument("--mode", nargs="+", default=["paper", "evidence"],
                    choices=["paper", "rules", "evidence", "evidence-truevp"],
                    help="paper: organise(lines) alone; evidence: with the edge map (vanishing "
                         "point estimated) and the learned ranking; rules: evidence without "
                         "the ranking (ranker=false); evidence-truevp: with the true nadir as "
                         "vanishing point (diagnostic)")
    ap.add_argument("--sweep", nargs="+", metavar="NAME=V1,V2",
                    help="evaluate every combination of these ShapeParams values (evidence "
                         "mode, train and held-out)")
    ap.add_argument("--timing", type=int, default=20000, help="random segments to time (0: skip)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--set", nargs="+", metavar="NAME=V", default=[],
                    help="ShapeParams overrides of the base parameters (every mode, --why, "
                         "--sweep)")
    ap.add_argument("--why", action="store_true",
                    help="why missed truth quads are missed (evidence mode, per kind): a "
                         "detection at IoU 0.3-thr, else lines on >= 3 / 2 / fewer sides")
    args = ap.parse_args(argv)
    offsets = [tuple(float(v) for v in o.split(",")) for o in args.offset]

    models = args.model or [None]
    sets = [("train", _load(args.seeds, args.size, offsets, models))]
    if args.heldout:
        sets.append(("held-out", _load(args.heldout, args.size, offsets, models)))
    print(f"code: {_git_state()}")
    for name, scenes in sets:
        print(f"{name}: {len(scenes)} scenes {args.size}^2 (seeds "
              f"{args.seeds if name == 'train' else args.heldout} at offsets {offsets}"
              f"{'' if args.model is None else ', models ' + ' '.join(m.name for m in models)}): "
              f"{sum(len(sc['lines']) for sc in scenes)} lines, "
              f"{sum(len(sc['quads']) for sc in scenes)} true quads")
    base = ShapeParams()
    base = replace(base, **{k: _value(base, k, v) for k, v in (a.split("=") for a in args.set)})
    organise(sets[0][1][0]['lines'], base, edges=sets[0][1][0]['edges'])  # warm the numba kernels
    modes = {"paper": (False, "estimate"), "evidence": (True, "estimate"),
             "evidence-truevp": (True, "truth")}
    for mode in args.mode:
        prm = replace(base, ranker=False) if mode == "rules" else base
        for name, scenes in sets:
            print(f"{mode:>15} {name:>8}:",
                  fmt(evaluate(scenes, prm, args.iou, *modes.get(mode, modes["evidence"]))))
    if args.why:
        for name, scenes in sets:
            print(f"why {name}:")
            print(why(scenes, base, args.iou))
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
