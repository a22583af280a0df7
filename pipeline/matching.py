"""Image-to-model matching (paper section II.D): find the camera offset ``(u0, v0)``.

With the simplified camera of CONVENTIONS.md section 2 the only unknowns for a tile are ``u0, v0``,
and changing them only *translates* the projection of the model. Matching therefore slides the
projected model edges over the image edges and keeps the offset with the smallest Hausdorff
distance, as the paper does. What this module adds to the paper, and why:

1. **Model edges with hidden lines removed.** The face boundary edges the camera can see
   (silhouettes, roof outlines, visible facade corners, ground lines), sampled about once per
   pixel. Visibility is decided once, by a z-buffer of the planar faces rendered in the
   *projection frame* (the projection at ``u0 = v0 = 0``): since ``(u0, v0)`` only translates the
   image, the samples and their visibility are computed once and then shifted. An edge between two
   coplanar faces is not an image edge and is dropped.

2. **Cursory matching** ("partial matching between the extracted parallelogram and the 3D model"):
   image parallelograms matched to projected visible model quads (facades, roofs) of similar side
   lengths and directions vote for offsets (centroid differences) in a smoothed 2-D histogram; its
   peaks seed the fine search with an incumbent. Departure: the paper narrows the search to the
   cursory result; here the seeds only bound the fine search's first threshold and the search stays
   exact over the whole window (a wrong cursory match cannot make the answer wrong). Off by default
   (``match_use_parallelograms``): the search below sets as tight a threshold on its own, so the
   line and parallelogram extraction would only add its time.

3. **Fine matching** by the *directed partial* Hausdorff distance from model edges to image edges
   of about the same direction (the ``k``-th smallest distance instead of the maximum, and an
   orientation test the paper does not have; see the objective below). It is minimised *exactly*
   on the integer grid of offsets by best-first branch and bound over quad-tree cells of offsets:
   the bound of a cell is the ``k``-th smallest, over the samples, of a lower bound of the distance
   over the cell's box of positions (the box-min of the DT; this is Lipschitz pruning --
   "prune when score(c) - r exceeds the best" -- made as tight as it gets: the box-min of a
   1-Lipschitz DT is never below ``D(c) - r``). The first leaf popped is the global optimum, the
   following leaves outside the basins already found are the runner-up basins. What makes it fast:

   - *orientation planes*: on these edge-dense tiles (8-13 % of the pixels are edges) a box of
     a few pixels holds an edge of some direction almost anywhere, so box bounds prune little;
     an edge of the sample's own direction is far rarer, and the bounds prune several times more;
   - *thermometer codes* instead of a pyramid of exact DT values: one byte per pixel and box size
     holds, for all four planes, whether the box-min exceeds two thresholds (the pruning one and
     one grading the bound for the best-first order), so the bounds of four planes take the
     memory (and cache) of one; the codes are AND-pyramids (the AND of thermometer bits over a
     box is the code of the box's minimum), built in a frame with margins so that no lookup
     needs a bounds check; leaves are scored exactly (the DT planes);
   - *an assumed optimum*: the search first assumes ``h*^2 <= H`` (1 px^2), so it prunes at the
     margin above ``H`` from the very first cell, without an incumbent; when the smallest bound
     left exceeds ``H`` the assumption was wrong and the search goes on with a larger one. A
     cell pruned under an assumption is never lost: it goes back to the heap with the key
     ``(t2 + 1, 0)`` (all its offsets are above the threshold ``t2`` it was pruned at) and is
     re-bounded only if it ever comes on top, so a failed assumption costs only the cells the
     next one really needs (bench_match: 1 px^2 then beats 2 px^2, ~15 % less search time);
   - the samples are bucketed in column strips so a score visits only what can land on the
     padded tile (out-of-view samples are counted as capped without being touched); a score
     stops as soon as more than ``n - k`` samples are above the threshold, and a cell's bound as
     soon as ``k`` samples are in the lowest class (its bound is then 0 whatever the rest); the
     four children of a cell are scored in one pass (their codes share cache lines), the
     counting is branch-free, a code's 2-bit field goes to the two counter halves by one L1
     table lookup (the kernels are compute-bound: ~15-20 % of the search time).
   - *witnesses for the runner-ups*: after the optimum the search prunes at its confidence
     margin, until the leaves it has scored prove every basin still to be found is lower (``r``
     leaves outside the found basins, pairwise more than two basin radii apart: no basin to
     come scores above the ``r``-th); it then prunes there. On periodic layouts (runner-ups at
     ``h2 = 5`` or ``8`` against the threshold 9) that is ~15-20 % less search time; the
     answer is the same. What it cannot remove: box bounds of 8 px cells are weak on these
     dense tiles (on bench scene 5003, 144 of the 224 such cells have a box bound <= 5), so a
     runner-up proof at ``h2 = 5`` still bounds ~600 cells of 4 px, each a pass over most
     samples (a pruned cell needs ``n - k + 1`` of them above the threshold).

4. **Sub-pixel refinement** of the grid optimum by a quadratic fit of a smooth surrogate (the
   trimmed mean of bilinearly interpolated DT values), and a **confidence** from how much better
   the optimum is than the best offset outside its basin.

The objective, precisely. Let ``S`` be the visible model-edge samples rounded to integer pixels
(projection frame), each with the orientation plane ``p(s)`` of its projected edge's direction
(the nearest of ``P = match_orientation_planes`` directions ``0, 180/P, ...`` deg), deduplicated
per plane. Plane ``j`` of the image holds the edge pixels whose direction (from the image
gradient) is within ``90/P + match_orientation_tolerance_deg`` deg of plane ``j``'s direction, so
an image edge within the tolerance of a model edge's direction is always in that edge's plane.
``D_j(q)`` is the exact Euclidean distance from pixel centre ``q`` to the nearest edge pixel of
plane ``j`` (``q`` may be outside the tile: the DT is computed on the tile padded by the cap, so it
stays the true distance and 1-Lipschitz), capped at ``match_max_distance_px``. Then ``h(o) =
k``-th smallest of ``D_p(s)(s + o)`` over ``s`` in ``S`` with a fixed ``k = ceil(rank_fraction *
N_view)``, ``N_view`` the largest number of samples that fall inside the tile over the search
window. A fixed ``k`` over a fixed set keeps ``h`` a proper 1-Lipschitz function of the offset (so
the bounds are valid), and offsets where much of the model leaves the tile are penalised instead
of rewarded. Ties of ``h`` (frequent: squared distances are integers) are broken by the sum of the
``k`` smallest squared distances, then by ``(v0, u0)``; both the branch and bound and the
exhaustive reference use that same total order, so they return the very same offset. With
``P = 1`` this is the plain partial distance to any edge (the paper's Hausdorff distance, up to
the rank). Departure from the paper: the orientation test, because clutter along other directions
(cars, windows, markings, trees) would otherwise pass for a match and keep the search from
pruning; it is the distance to the nearest edge *of the same direction*, still a distance, so
the Hausdorff matching and its exactness are unchanged.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from .camera import DEFAULT_SEARCH_RADIUS_PX, MAX_SEARCH_RADIUS_PX, SimpleCamera
from .errors import CameraError, InputError, ParameterError
from .model import CityModel
from .params import param
from .zbuffer import coverage_counts, rasterize_triangles

__all__ = [
    "MatchParams",
    "MATCH_PARAM_CLASSES",
    "MatchResult",
    "ModelEdges",
    "NoMatchError",
    "SearchWindow",
    "DistanceField",
    "model_edge_samples",
    "distance_field",
    "capped_squared_edt",
    "edge_directions",
    "edge_directions_from_mask",
    "orientation_planes",
    "plane_of_direction",
    "search_window",
    "score_offsets",
    "score_offsets_reference",
    "search_bnb",
    "search_exhaustive",
    "cursory_offsets",
    "refine_subpixel",
    "match_problem",
    "match_edges",
    "match_image",
]


class NoMatchError(InputError):
    """The inputs cannot be matched (no model edges in view, no image edges)."""

    title = "Nothing to match"


@dataclass(frozen=True)
class MatchParams:
    """Parameters of image-to-model matching (paper II.D)."""

    match_edge_low: float = param(
        3.0, "the matcher's edge map: hysteresis low threshold (absolute mode, grey levels per "
             "px) in place of edge_low; the partial Hausdorff distance wants the strong, "
             "repeatable edges: with the feature extractor's (2, 4) the distance field fills "
             "with texture edges, the search's pruning weakens (the bench's search 1.9x slower, "
             "median confidence 0.93 -> 0.85, the same optima)", gt=0.0)
    match_edge_high: float = param(
        6.0, "the matcher's edge map: hysteresis high threshold in place of edge_high", gt=0.0)
    match_rank_fraction: float = param(
        0.7, "rank of the partial Hausdorff distance as a fraction of the model-edge samples in "
        "view (1 = the plain maximum); below 1 it tolerates occluded model edges and clutter",
        gt=0.0, le=1.0)
    match_max_distance_px: float = param(
        15.0, "distances from model to image edges are capped at this many px (bounds the "
        "influence of a missing edge; the capped DT stays 1-Lipschitz); up to 15.9 px the "
        "squared distances fit a byte, which halves the search's memory traffic",
        ge=2.0, le=100.0)
    match_sample_spacing_px: float = param(
        1.0, "spacing of the samples along each projected model edge, px", ge=0.25, le=16.0)
    match_orientation_planes: int = param(
        4, "edge-orientation planes of the distance transform: a model-edge sample is matched "
        "only to image edges of about its own direction (the nearest of this many directions "
        "0, 180/n, ... deg, widened by match_orientation_tolerance_deg), which keeps clutter of "
        "other directions from passing for a match; 1 = the plain distance to any edge (the "
        "paper's Hausdorff distance)", choices=(1, 2, 4, 8))
    match_orientation_tolerance_deg: float = param(
        11.25, "with several orientation planes, an image edge within this many degrees of a "
        "model edge's direction always counts for it (the planes overlap by twice this)",
        ge=0.0, le=45.0)
    match_candidates: int = param(
        3, "number of basins reported (the optimum first); the search for a runner-up stops at "
        "match_confidence_margin_px above the optimum", ge=1, le=16)
    match_use_parallelograms: bool = param(
        False, "cursory matching: let image parallelograms matched to projected model quads seed "
        "the fine search (it stays exact; the seeds only tighten its first threshold). Off by "
        "default: the exact search finds as tight a threshold on its own, so the line and shape "
        "extraction only adds its time (bench_match: same answer, ~60-140 ms more per tile)")
    match_cursory_min_radius_px: float = param(
        128.0, "match_image runs the (costly) line and parallelogram extraction for the cursory "
        "step only without a guess or when the search radius exceeds this, px", ge=0.0)
    match_cursory_bin_px: float = param(
        4.0, "bin size of the cursory offset-vote histogram, px", ge=1.0, le=64.0)
    match_cursory_side_tol: float = param(
        0.2, "cursory: largest relative difference of the side lengths of an image "
        "parallelogram and a model quad that still vote", gt=0.0, le=1.0)
    match_cursory_angle_tol_deg: float = param(
        8.0, "cursory: largest difference of side directions that still votes, degrees",
        gt=0.0, le=45.0)
    match_cursory_min_area_px: float = param(
        64.0, "cursory: model quads projecting smaller than this (px^2) do not vote", ge=0.0)
    match_cursory_min_visible: float = param(
        0.6, "cursory: model quads less visible than this fraction (z-buffer) do not vote",
        ge=0.0, le=1.0)
    match_cursory_peaks: int = param(
        5, "cursory: number of histogram peaks used as seeds", ge=1, le=64)
    match_basin_radius_px: float = param(
        8.0, "offsets within this distance of a reported candidate belong to its basin; the "
        "runner-up is the best offset outside it, px (smaller radii mostly find the slope of an "
        "elongated optimum's own basin)", gt=0.0, le=256.0)
    match_confidence_margin_px: float = param(
        2.0, "confidence = (runner-up - optimum) / this margin, clipped to 0..1, times the "
        "match quality 1 - optimum / match_max_distance_px, px", gt=0.0, le=50.0)
    match_visibility_tol_m: float = param(
        0.5, "an edge sample is hidden when the z-buffer is nearer than it by more than this "
        "(and shows none of the faces the edge bounds), metres", ge=0.0)
    match_coplanar_angle_deg: float = param(
        1.0, "an edge between two faces whose normals differ by less than this is not an image "
        "edge and is dropped, degrees", ge=0.0, le=45.0)
    match_min_samples: int = param(
        30, "fewer visible model-edge samples in view than this cannot be matched", ge=1)
    match_max_samples: int = param(
        400_000, "visible model-edge samples beyond this are thinned out evenly (bounds the "
        "work per offset)", ge=1000)
    match_max_evaluations: int = param(
        2_000_000, "work bound of the branch and bound (cell evaluations); when reached the best "
        "offset found so far is returned with exact = false", ge=1)
    match_max_work: float = param(
        1.2e10, "second work bound: cell evaluations times model-edge samples (an upper bound on the "
        "distance lookups; early exits make the real cost ~0.1-0.2 ns per unit, so this is a "
        "few seconds at most); when reached the search stops with exact = false (1.2e10 keeps "
        "the no-guess search of dense 1024^2 scenes exact)",
        ge=1e6)
    match_zbuffer_max_pixels: int = param(
        16_000_000, "largest hidden-line z-buffer; a larger projection frame is rendered at a "
        "proportionally lower resolution", ge=10_000)
    match_subpixel: bool = param(
        True, "refine the grid optimum to sub-pixel precision")

    def validate(self) -> None:
        """Cross-field rule: the low edge threshold may not exceed the high one."""
        if self.match_edge_low > self.match_edge_high:
            raise ParameterError(f"params.match_edge_low ({self.match_edge_low}) must be <= "
                                 f"params.match_edge_high ({self.match_edge_high})")


MATCH_PARAM_CLASSES = (MatchParams,)


@dataclass(frozen=True)
class MatchResult:
    """Result of :func:`match_edges`.

    Attributes
    ----------
    u0, v0 : float
        The offset (where the nadir point falls in the tile), sub-pixel.
    distance_px : float
        The partial Hausdorff distance there (bilinear DT of the sub-pixel samples).
    confidence : float
        0..1, how much better the optimum is than the best offset outside its basin.
    candidates : list of (u0, v0, distance_px)
        A few basins, best first (the first one is the optimum above).
    buildings, faces : int
        Buildings and faces of the model.
    edges_used : int
        Model edges with at least one visible sample that can come into view.
    exact : bool
        True when the search proved its optimum is the minimum over the whole window.
    offsets_evaluated : int
        Offsets and cells scored by the search (seeds included).
    """

    u0: float
    v0: float
    distance_px: float
    confidence: float
    candidates: list[tuple[float, float, float]]
    buildings: int
    faces: int
    edges_used: int
    exact: bool
    offsets_evaluated: int


# =============================================================================================
# 1. Model edges with hidden lines removed
# =============================================================================================

@dataclass(frozen=True)
class ModelEdges:
    """Visible model-edge samples in the projection frame (the projection at ``u0 = v0 = 0``).

    Attributes
    ----------
    uv : (S, 2) float64
        Sample positions; at offset ``(u0, v0)`` a sample is at ``uv + (u0, v0)`` in the tile.
    depth : (S,) float64
        Camera depth ``Cz - Z`` of each sample.
    edge : (S,) int64
        Index of the sample's edge in ``segments``.
    visible : (S,) bool
        Hidden-line removal result.
    segments : (E, 2, 3) float64
        The model edges kept (deduplicated, coplanar ones dropped), model coordinates.
    edge_faces : (E, 4) int64
        Up to four faces each edge bounds (-1 = none).
    n_dropped_coplanar : int
        Edges dropped because their faces are coplanar.
    zbuffer_scale : float
        Resolution of the hidden-line z-buffer relative to the image (1 = full).
    quads : (Q, 4, 2) float64
        Projected vertices of the visible quadrilateral faces (cursory matching).
    angle : (E,) float64
        Direction of each projected edge, radians in ``[0, pi)`` (image x = column, y = row).
    """

    uv: np.ndarray
    depth: np.ndarray
    edge: np.ndarray
    visible: np.ndarray
    segments: np.ndarray
    edge_faces: np.ndarray
    n_dropped_coplanar: int = 0
    zbuffer_scale: float = 1.0
    quads: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    angle: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _unique_edges(model: CityModel, coplanar_deg: float):
    """Deduplicated boundary edges with the (up to 4) faces each bounds; coplanar ones dropped."""
    segs, fid = model.edges()
    if len(segs) == 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 4), np.int64), 0
    # An edge shared by two faces appears once per face, possibly reversed: key it by its
    # endpoints quantised to 0.1 mm, smaller endpoint first.
    q = np.round(segs / 1e-4).astype(np.int64)
    a, b = q[:, 0], q[:, 1]
    first = (a[:, 0] < b[:, 0]) | ((a[:, 0] == b[:, 0]) & (
        (a[:, 1] < b[:, 1]) | ((a[:, 1] == b[:, 1]) & (a[:, 2] <= b[:, 2]))))
    key = np.where(first[:, None], np.concatenate([a, b], 1), np.concatenate([b, a], 1))
    _, uidx, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    ng = len(uidx)
    order = np.argsort(inv, kind="stable")
    grp = inv[order]
    start = np.searchsorted(grp, np.arange(ng))
    rank = np.arange(len(order)) - start[grp]
    faces = np.full((ng, 4), -1, np.int64)
    ok = rank < 4  # an edge bounding more than 4 faces is non-manifold junk; keep four
    faces[grp[ok], rank[ok]] = fid[order][ok]
    # Coplanar: any two of its faces with (anti)parallel normals. The sign of a normal follows
    # the source winding, so parallel in either direction counts.
    normals = np.array([f.normal for f in model.faces], float)
    cos_tol = math.cos(math.radians(coplanar_deg))
    drop = np.zeros(ng, bool)
    for i in range(4):
        for j in range(i + 1, 4):
            fi, fj = faces[:, i], faces[:, j]
            both = (fi >= 0) & (fj >= 0)
            if not both.any():
                continue
            d = np.abs(np.einsum("ij,ij->i", normals[fi[both]], normals[fj[both]]))
            drop[np.flatnonzero(both)[d >= cos_tol]] = True
    keep = ~drop
    return segs[uidx][keep], faces[keep], int(drop.sum())


def _quads(model: CityModel):
    """Faces with a single 4-vertex ring: their ids and ring-ordered vertices (Q, 4, 3)."""
    ids, rings = [], []
    for f in model.faces:  # a loop over faces (not pixels): tens to thousands
        if len(f.boundary) != 4 or len(f.vertices) != 4:
            continue
        succ = np.full(4, -1)
        succ[f.boundary[:, 0]] = f.boundary[:, 1]
        ring = [0]
        for _ in range(3):
            ring.append(int(succ[ring[-1]]))
        if -1 in ring or len(set(ring)) != 4:
            continue
        ids.append(f.id)
        rings.append(f.vertices[ring])
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, 4, 3))
    return np.asarray(ids, np.int64), np.stack(rings)


def model_edge_samples(
    model: CityModel,
    camera: SimpleCamera,
    params: MatchParams = MatchParams(),
    *,
    region: tuple[float, float, float, float] | None = None,
    with_quads: bool = True,
) -> ModelEdges:
    """Sample the model edges the camera sees, in the projection frame.

    Parameters
    ----------
    model : CityModel
    camera : SimpleCamera
        Only ``focal_px`` and ``center`` are used: samples are computed at ``u0 = v0 = 0``.
    params : MatchParams
    region : (xmin, ymin, xmax, ymax), optional
        Part of the projection frame that matters (what can come into view over the search
        window); edges outside it are not sampled and the z-buffer covers only it.
    with_quads : bool
        Also project the visible quadrilateral faces (for cursory matching).

    Returns
    -------
    ModelEdges

    Raises
    ------
    CameraError
        When a model point is not below the camera (``Cz - Z <= 0``).
    """
    cam0 = camera.with_offset(0.0, 0.0)
    segs, efaces, n_cop = _unique_edges(model, params.match_coplanar_angle_deg)
    empty = ModelEdges(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool),
                       segs, efaces, n_cop)
    if len(segs) == 0:
        return empty
    bounds = model.bounds()
    if not camera.center[2] - bounds[1, 2] > 0:
        raise CameraError(
            f"camera.center Cz = {camera.center[2]:g} must be above every model point "
            f"(the model reaches Z = {bounds[1, 2]:g})")
    ends, _ = cam0.project(segs.reshape(-1, 3))
    ends = ends.reshape(-1, 2, 2)
    if region is not None:
        x0, y0, x1, y1 = region
        lo, hi = ends.min(axis=1), ends.max(axis=1)
        inside = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
        segs, efaces, ends = segs[inside], efaces[inside], ends[inside]
        if len(segs) == 0:
            return ModelEdges(empty.uv, empty.depth, empty.edge, empty.visible, segs, efaces, n_cop)
    # Samples: n + 1 per edge at ~spacing px along its projection, endpoints included; points
    # are interpolated in 3-D and projected, so their depth is exact.
    length = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
    n = np.maximum(1, np.ceil(length / params.match_sample_spacing_px)).astype(np.int64)
    total = int((n + 1).sum())
    if total > 4 * params.match_max_samples:
        # Bound memory on absurd inputs: coarsen the spacing uniformly.
        n = np.maximum(1, np.ceil(n * (4 * params.match_max_samples / total))).astype(np.int64)
    counts = n + 1
    edge = np.repeat(np.arange(len(segs)), counts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    t = (np.arange(len(edge)) - start[edge]) / n[edge]
    pts = segs[edge, 0] + t[:, None] * (segs[edge, 1] - segs[edge, 0])
    uv, depth = cam0.project(pts)

    # Hidden-line removal: a z-buffer of all faces over the part of the frame the samples cover.
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    if region is not None:
        lo = np.maximum(lo, [region[0], region[1]])
        hi = np.minimum(hi, [region[2], region[3]])
    ox, oy = math.floor(lo[0]) - 2, math.floor(lo[1]) - 2
    w = int(math.ceil(hi[0]) - ox + 3)
    h = int(math.ceil(hi[1]) - oy + 3)
    scale = min(1.0, math.sqrt(params.match_zbuffer_max_pixels / max(1.0, float(w) * h)))
    zw, zh = max(1, int(math.ceil(w * scale))), max(1, int(math.ceil(h * scale)))
    tris, tid = model.triangles()
    tuv, tdep = cam0.project(tris.reshape(-1, 3))
    tuv = (tuv - [ox, oy]) * scale
    tuv, tdep = tuv.reshape(-1, 3, 2), tdep.reshape(-1, 3)
    zb = rasterize_triangles(tuv, tdep, tid, (zh, zw))
    p = (uv - [ox, oy]) * scale
    visible = _visible_kernel(zb.face_id, np.ascontiguousarray(zb.depth), np.ascontiguousarray(p),
                              depth, edge, efaces, float(params.match_visibility_tol_m))

    # Visible quads for the cursory step.
    qids, qverts = _quads(model) if with_quads else (np.zeros(0, np.int64), None)
    quads = np.zeros((0, 4, 2))
    if len(qids):
        nf = len(model.faces)
        seen = zb.visible_counts(nf)
        full = coverage_counts(tuv, tid, (zh, zw), nf, depth=tdep)
        qa, _ = cam0.project(qverts.reshape(-1, 3))
        qa = qa.reshape(-1, 4, 2)
        area = 0.5 * np.abs(np.sum(qa[:, :, 0] * np.roll(qa[:, :, 1], -1, axis=1)
                                   - np.roll(qa[:, :, 0], -1, axis=1) * qa[:, :, 1], axis=1))
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(full[qids] > 0, seen[qids] / np.maximum(full[qids], 1), 0.0)
        ok = (area >= params.match_cursory_min_area_px) & (frac >= params.match_cursory_min_visible)
        quads = qa[ok]
    dvec = ends[:, 1] - ends[:, 0]
    angle = np.mod(np.arctan2(dvec[:, 1], dvec[:, 0]), np.pi)
    return ModelEdges(uv, depth, edge, visible, segs, efaces, n_cop, scale, quads, angle)


@numba.njit(cache=True, nogil=True)
def _visible_kernel(face_id, zdepth, p, depth, edge, efaces, tol):
    """Compiled :func:`_visible` (the same test, one pass over the samples; the numpy version
    builds (S, 4) temporaries four times and costs ~10 ms on a 1,500-triangle model)."""
    zh, zw = face_id.shape
    n = p.shape[0]
    vis = np.zeros(n, np.bool_)
    for i in range(n):
        x0 = int(np.floor(p[i, 0]))
        y0 = int(np.floor(p[i, 1]))
        e = edge[i]
        ok = False
        for dx in range(2):
            for dy in range(2):
                x = x0 + dx
                y = y0 + dy
                if x < 0 or x >= zw or y < 0 or y >= zh:
                    ok = True
                    break
                f = face_id[y, x]
                if f < 0 or np.float64(zdepth[y, x]) >= depth[i] - tol:
                    ok = True
                    break
                for j in range(efaces.shape[1]):
                    if efaces[e, j] == f:
                        ok = True
                        break
                if ok:
                    break
            if ok:
                break
        vis[i] = ok
    return vis


def _visible(face_id, zdepth, p, depth, edge, efaces, tol):
    """Visibility of samples at positions ``p`` (z-buffer frame) with depths ``depth``.

    A sample is visible when any of the four pixels around it is background, shows one of the
    faces its edge bounds, or is not nearer than the sample by more than ``tol``. The "any of four"
    keeps silhouettes and creases (where the pixel centres fall on either side) and costs at most a
    pixel of hidden edge next to an occluder's outline.
    """
    zh, zw = face_id.shape
    x0 = np.floor(p[:, 0]).astype(np.int64)
    y0 = np.floor(p[:, 1]).astype(np.int64)
    vis = np.zeros(len(p), bool)
    bf = efaces[edge]  # (S, 4)
    for dx in (0, 1):
        for dy in (0, 1):
            x, y = x0 + dx, y0 + dy
            inb = (x >= 0) & (x < zw) & (y >= 0) & (y < zh)
            xi, yi = np.clip(x, 0, zw - 1), np.clip(y, 0, zh - 1)
            f = face_id[yi, xi]
            z = zdepth[yi, xi].astype(np.float64)
            ok = ~inb | (f < 0) | (z >= depth - tol) | (bf == f[:, None]).any(axis=1)
            vis |= ok
    return vis


# =============================================================================================
# Oriented distance transform and search window
# =============================================================================================

def edge_directions(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Direction of the edge (radians in ``[0, pi)``) at each pixel from the image gradient.

    The edge runs perpendicular to the gradient; its direction is taken modulo pi because a model
    edge does not know which of its sides is the brighter one.
    """
    return np.mod(np.arctan2(np.asarray(gy, np.float64), np.asarray(gx, np.float64)) + np.pi / 2,
                  np.pi)


def edge_directions_from_mask(edge_mask: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """Edge directions (radians in ``[0, pi)``) of a bare binary edge map (no gradients known).

    The dominant orientation of the smoothed structure tensor of the mask: on a one-pixel line
    the mask's own gradient vanishes on the line, the tensor gathers it from both sides.
    Returns the directions at the edge pixels, in ``np.nonzero(edge_mask)`` order.
    """
    mask = np.asarray(edge_mask, bool)
    m = mask.astype(np.float32)
    gx = cv2.Sobel(m, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(m, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma)
    ys, xs = np.nonzero(mask)
    grad = 0.5 * np.arctan2(2.0 * jxy[ys, xs], jxx[ys, xs] - jyy[ys, xs])
    return np.mod(grad.astype(np.float64) + np.pi / 2, np.pi)


def plane_of_direction(theta: np.ndarray, planes: int) -> np.ndarray:
    """Orientation plane of directions ``theta`` (radians): the nearest of ``planes`` centres.

    Plane ``j`` is centred on the direction ``j pi / planes`` (so horizontal and vertical edges
    fall on centres when ``planes`` is even).
    """
    if planes <= 1:
        return np.zeros(np.shape(theta), np.int64)
    return np.rint(np.mod(theta, np.pi) / (np.pi / planes)).astype(np.int64) % planes


def orientation_planes(
    edge_mask: np.ndarray, directions: np.ndarray | None, planes: int, tolerance_deg: float
) -> np.ndarray:
    """(P, H, W) bool: the edge pixels each orientation plane holds.

    Plane ``j`` holds the edge pixels whose direction is within ``pi / (2 P) + tolerance`` of its
    centre ``j pi / P`` (modulo pi), so the planes overlap by twice the tolerance: a model sample
    looks up the plane nearest to its own direction and always sees every image edge within
    ``tolerance`` of that direction. ``planes = 1`` is the plain (orientation-free) edge map.
    ``directions`` are radians, either (H, W) or one per edge pixel in ``np.nonzero`` order.
    """
    mask = np.asarray(edge_mask, bool)
    if planes <= 1:
        return mask[None]
    if directions is None:
        raise ParameterError("oriented planes need the edge directions")
    ys, xs = np.nonzero(mask)
    phi = np.asarray(directions, np.float64)
    phi = phi[ys, xs] if phi.ndim == 2 else phi
    if phi.shape != ys.shape:
        raise ParameterError("directions must be (H, W) or one per edge pixel")
    half = np.pi / (2 * planes) + math.radians(tolerance_deg)
    out = np.zeros((planes,) + mask.shape, bool)
    for j in range(planes):
        d = np.abs(np.mod(phi - j * np.pi / planes + np.pi / 2, np.pi) - np.pi / 2)
        sel = d <= half + 1e-12
        out[j, ys[sel], xs[sel]] = True
    return out


# The numba kernels below work on row views indexed by loop counters: with a computed (signed)
# index numba checks for negative indices on every access, which keeps LLVM from vectorising.

@numba.njit(cache=True, nogil=True)
def _edt_columns(edge, far, g):
    """g[y, x] = min(far, distance along the column to the nearest edge pixel)."""
    hp, wp = edge.shape
    e0 = edge[0]
    g0 = g[0]
    for x in range(wp):
        g0[x] = 0 if e0[x] else far
    for y in range(1, hp):
        prev = g[y - 1]
        cur = g[y]
        e = edge[y]
        for x in range(wp):
            v = prev[x] + 1
            v = v if v < far else far
            cur[x] = 0 if e[x] else v
    for y in range(hp - 2, -1, -1):
        nxt = g[y + 1]
        cur = g[y]
        for x in range(wp):
            v = nxt[x] + 1
            cur[x] = v if v < cur[x] else cur[x]


@numba.njit(cache=True, nogil=True)
def _edt_rows(g, R, cap2, out):
    """out[y, x] = min(cap2, min over |dx| <= R of dx^2 + g[y, x + dx]^2) (exact squared EDT).

    Brute force over the 2 R + 1 columns of the capped disc, vectorised along the row: for a cap
    of 15 px that is cheaper than a lower-envelope pass, whose branches do not vectorise.
    """
    hp, wp = g.shape
    # int16 lanes (twice as many per vector as int32): (R + 1)^2 + R^2 <= 20201 for R <= 100.
    g2 = np.empty(wp + 2 * R, np.int16)
    best = np.empty(wp, np.int16)
    big = np.int16((R + 1) * (R + 1))
    g2[:R] = big
    g2[wp + R:] = big
    mid = g2[R:R + wp]
    for y in range(hp):
        row = g[y]
        for x in range(wp):
            t = np.int16(row[x])
            mid[x] = t * t
        for x in range(wp):
            best[x] = mid[x]
        for dx in range(1, R + 1):
            dd = np.int16(dx * dx)
            a = g2[R + dx:R + dx + wp]
            b = g2[R - dx:R - dx + wp]
            for x in range(wp):
                m = a[x] if a[x] < b[x] else b[x]
                m = np.int16(m + dd)
                best[x] = m if m < best[x] else best[x]
        o = out[y]
        for x in range(wp):
            v = best[x]
            o[x] = v if v < cap2 else cap2


def capped_squared_edt(edge: np.ndarray, cap2: int, out: np.ndarray | None = None) -> np.ndarray:
    """Exact squared Euclidean distance to the nearest True pixel, capped at ``cap2`` (numba).

    Separable (Saito-Toriwaki): column distances capped at ``isqrt(cap2) + 1``, then the exact
    minimum over the columns of the capped disc. No True pixel: ``cap2`` everywhere.
    """
    edge = np.ascontiguousarray(edge, bool)
    R = math.isqrt(int(cap2))
    if R > 100:
        raise ParameterError(f"cap2 = {cap2} exceeds the supported 100 px cap")
    g = np.empty(edge.shape, np.int32)
    _edt_columns(edge, np.int32(R + 1), g)
    if out is None:
        out = np.empty(edge.shape, np.uint8 if cap2 <= 255 else np.uint16)
    _edt_rows(g, R, np.int16(cap2), out)
    return out


@numba.njit(cache=True, nogil=True)
def _plane_bits(phi, P, half):
    """Bit j set when the direction ``phi`` (radians, [0, pi)) is within ``half`` of plane j."""
    bits = 0
    for j in range(P):
        d = phi - j * (np.pi / P)  # in (-pi, pi): fold to (-pi/2, pi/2] (directions mod pi)
        if d > 0.5 * np.pi:
            d -= np.pi
        elif d <= -0.5 * np.pi:
            d += np.pi
        if abs(d) <= half:
            bits |= 1 << j
    return bits


@numba.njit(cache=True, nogil=True)
def _fill_planes(ys, xs, phi, half, pad, src):
    """src[j, y + pad, x + pad] = True for each edge pixel within ``half`` of plane j's centre."""
    P = src.shape[0]
    for i in range(ys.shape[0]):
        bits = _plane_bits(phi[i], P, half)
        for j in range(P):
            if bits & (1 << j):
                src[j, ys[i] + pad, xs[i] + pad] = True


@numba.njit(cache=True, nogil=True)
def _fill_planes_grad(mask, gx, gy, half, pad, src):
    """As :func:`_fill_planes`, the directions from the gradients (one pass over the mask)."""
    P = src.shape[0]
    hgt, wid = mask.shape
    for y in range(hgt):
        for x in range(wid):
            if mask[y, x]:
                phi = np.arctan2(np.float64(gy[y, x]), np.float64(gx[y, x])) + 0.5 * np.pi
                if phi >= np.pi:
                    phi -= np.pi
                if phi < 0.0:
                    phi += np.pi
                bits = _plane_bits(phi, P, half)
                for j in range(P):
                    if bits & (1 << j):
                        src[j, y + pad, x + pad] = True


@dataclass(frozen=True)
class DistanceField:
    """Capped squared distance transforms of the image edges, one per orientation plane.

    Attributes
    ----------
    d2 : (P, H + 2 pad, W + 2 pad) uint8 (cap2 <= 255) or uint16
        ``d2[p]`` = ``min(d^2, cap2)``, the exact squared Euclidean distance from each pixel centre
        to the nearest edge pixel of orientation plane ``p`` (:func:`orientation_planes`);
        ``P = 1`` is the plain edge map. Index ``[p, y + pad, x + pad]`` is tile pixel
        ``(x, y)``; outside the array the value is ``cap2``.
    pad : int
    cap : float
    cap2 : int
    tolerance_deg : float
        The planes' angular tolerance (0 with one plane).
    """

    d2: np.ndarray
    pad: int
    cap: float
    cap2: int
    tolerance_deg: float = 0.0

    @property
    def planes(self) -> int:
        return int(self.d2.shape[0])

    @property
    def tile_shape(self) -> tuple[int, int]:
        return self.d2.shape[1] - 2 * self.pad, self.d2.shape[2] - 2 * self.pad

    def sqrt_table(self) -> np.ndarray:
        """``t[v] = sqrt(v)`` for ``v < cap2`` and ``t[cap2] = cap`` (float32)."""
        t = np.sqrt(np.arange(self.cap2 + 1, dtype=np.float64))
        t[self.cap2] = self.cap
        return t.astype(np.float32)

    @property
    def d(self) -> np.ndarray:
        """``min(d, cap)`` (float32, same shape as ``d2``), for bilinear sub-pixel evaluation."""
        return self.sqrt_table()[self.d2]


def distance_field(
    edge_mask: np.ndarray,
    max_distance_px: float,
    *,
    directions: np.ndarray | None = None,
    planes: int = 1,
    tolerance_deg: float = 11.25,
    gradients: tuple[np.ndarray, np.ndarray] | None = None,
    valid: np.ndarray | None = None,
) -> DistanceField:
    """Exact capped Euclidean DT of an edge mask on the padded tile, per orientation plane.

    The tile is padded by ``ceil(cap) + 1`` px of non-edge so that the DT there is the true
    distance to the tile's edges (1-Lipschitz across the tile border); beyond the padding every
    point is farther than the cap from any edge, so the capped value is constant ``cap2``.

    Parameters
    ----------
    edge_mask : (H, W) bool
    max_distance_px : float
        The cap.
    directions : (H, W) float, optional
        Edge directions in radians (:func:`edge_directions`), or one per edge pixel in
        ``np.nonzero`` order. With ``planes > 1`` and no directions they come from
        ``gradients`` when given, else from the mask (:func:`edge_directions_from_mask`).
    planes : int
        Number of orientation planes (1 = the plain distance to any edge).
    tolerance_deg : float
        Angular tolerance of the planes (:func:`orientation_planes`).
    gradients : (gx, gy), optional
        Image gradients (e.g. of :class:`pipeline.edges.EdgeMap`).
    valid : (H, W) bool, optional
        Pixels holding data: the others are at the cap, as beyond the tile (no evidence there
        either way, and the rank k counts only samples on data).
    """
    edge_mask = np.asarray(edge_mask, bool)
    use_grad = planes > 1 and directions is None and gradients is not None
    if use_grad:
        gx, gy = (np.ascontiguousarray(g, np.float32) for g in gradients)
        if gx.shape != edge_mask.shape or gy.shape != edge_mask.shape:
            raise ParameterError(f"gradients must have the edge map's shape {edge_mask.shape}")
    elif planes > 1 and directions is None:
        directions = edge_directions_from_mask(edge_mask)
    cap = float(max_distance_px)
    pad = int(math.ceil(cap)) + 1
    cap2 = int(math.floor(cap * cap))
    planes = int(planes)
    hgt, wid = edge_mask.shape
    src = np.zeros((max(1, planes), hgt + 2 * pad, wid + 2 * pad), bool)
    half = np.pi / (2 * planes) + math.radians(tolerance_deg) + 1e-12
    if planes <= 1:
        src[0, pad:-pad, pad:-pad] = edge_mask
    elif use_grad:
        _fill_planes_grad(np.ascontiguousarray(edge_mask), gx, gy, half, pad, src)
    else:
        ys, xs = np.nonzero(edge_mask)
        phi = np.asarray(directions, np.float64)
        phi = phi[ys, xs] if phi.ndim == 2 else phi
        if phi.shape != ys.shape:
            raise ParameterError("directions must be (H, W) or one per edge pixel")
        _fill_planes(ys, xs, phi, half, pad, src)
    d2 = np.empty(src.shape, np.uint8 if cap2 <= 255 else np.uint16)
    for p in range(len(src)):
        capped_squared_edt(src[p], cap2, d2[p])
        if valid is not None:
            d2[p, pad:-pad, pad:-pad][~np.asarray(valid, bool)] = cap2
    return DistanceField(d2, pad, cap, cap2, float(tolerance_deg) if planes > 1 else 0.0)


@dataclass(frozen=True)
class SearchWindow:
    """The integer offsets searched: a rectangle, optionally intersected with a disc.

    Offsets ``(u, v)`` with ``umin <= u < umin + nu``, ``vmin <= v < vmin + nv`` and, when
    ``radius`` is not None, ``(u - gu)^2 + (v - gv)^2 <= radius^2``.
    """

    umin: int
    vmin: int
    nu: int
    nv: int
    gu: float = 0.0
    gv: float = 0.0
    radius: float | None = None

    def offsets(self) -> np.ndarray:
        """All offsets of the window, (N, 2) int64, in (v, u) raster order."""
        v, u = np.mgrid[self.vmin:self.vmin + self.nv, self.umin:self.umin + self.nu]
        o = np.column_stack([u.ravel(), v.ravel()]).astype(np.int64)
        if self.radius is not None:
            d2 = (o[:, 0] - self.gu) ** 2 + (o[:, 1] - self.gv) ** 2
            o = o[d2 <= self.radius ** 2]
        return o

    def contains(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u, v = np.asarray(u), np.asarray(v)
        ok = (u >= self.umin) & (u < self.umin + self.nu) & (v >= self.vmin) & (v < self.vmin + self.nv)
        if self.radius is not None:
            ok &= (u - self.gu) ** 2 + (v - self.gv) ** 2 <= self.radius ** 2
        return ok


def search_window(
    samples: np.ndarray,
    tile_shape: tuple[int, int],
    *,
    guess: tuple[float, float] | None,
    radius: float | None,
) -> SearchWindow:
    """The offsets to search: within ``radius`` of ``guess``, and where the model overlaps the tile.

    Parameters
    ----------
    samples : (S, 2) int
        Integer sample positions in the projection frame.
    tile_shape : (H, W)
    guess : (u0, v0) or None
        Without a guess every offset where the samples' bounding box overlaps the tile.
    radius : float or None
        Search radius around the guess (px).
    """
    hgt, wid = tile_shape
    lo, hi = samples.min(axis=0), samples.max(axis=0)
    # Offsets where the sample bounding box overlaps the tile.
    umin, umax = -int(hi[0]), wid - 1 - int(lo[0])
    vmin, vmax = -int(hi[1]), hgt - 1 - int(lo[1])
    if guess is None:
        return SearchWindow(umin, vmin, umax - umin + 1, vmax - vmin + 1)
    gu, gv = float(guess[0]), float(guess[1])
    r = float(radius)
    # The rounded guess is always searched, so a radius below 0.5 px still has one offset.
    r = max(r, math.hypot(gu - round(gu), gv - round(gv)))
    bu0, bu1 = math.ceil(gu - r), math.floor(gu + r)
    bv0, bv1 = math.ceil(gv - r), math.floor(gv + r)
    u0, u1 = max(umin, bu0), min(umax, bu1)
    v0, v1 = max(vmin, bv0), min(vmax, bv1)
    if u0 > u1 or v0 > v1:
        raise NoMatchError(
            "no model edge can come into the tile within the search radius of the guess "
            f"(u0, v0) = ({gu:g}, {gv:g}), radius {radius:g} px: check the camera and the model")
    return SearchWindow(u0, v0, u1 - u0 + 1, v1 - v0 + 1, gu, gv, r)


#: Samples used to estimate, per lattice offset, how many fall on pixels holding data.
_VALID_COUNT_SAMPLES = 1024


def _view_count(samples: np.ndarray, tile_shape, win: SearchWindow,
                valid: np.ndarray | None = None) -> int:
    """Largest number of samples inside the tile over (a lattice of) the window's offsets.

    With ``valid`` ((H, W) bool, pixels holding data) the count is of samples inside the tile
    on data, and the SMALLEST over the offsets that keep the model as far inside the tile as
    the best one does (at least 90 % of its count): a no-data collar crossing the model makes
    the count vary a lot within the window, and a rank k above the count at the true offset
    would put the partial distance at the cap there (a smaller k only makes the partial
    Hausdorff more robust).
    """
    hgt, wid = tile_shape
    if win.radius is not None and win.radius <= 256:
        # A small disc: count exactly at its centre and 8 points on its rim.
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        U = np.rint(np.concatenate([[win.gu], win.gu + win.radius * np.cos(a)])).astype(np.int64)
        V = np.rint(np.concatenate([[win.gv], win.gv + win.radius * np.sin(a)])).astype(np.int64)
        cnt = np.array([int(((samples[:, 0] + u >= 0) & (samples[:, 0] + u < wid)
                             & (samples[:, 1] + v >= 0) & (samples[:, 1] + v < hgt)).sum())
                        for u, v in zip(U, V)])
    else:
        lo = samples.min(axis=0)
        span = samples.max(axis=0) - lo + 1
        # bins of >= 4 px: a 1-px histogram of a large frame costs more than the search it sizes
        b = max(4, int(math.ceil(math.sqrt(float(span[0]) * span[1] / 1e6))))
        hx, hy = int(span[0] // b + 2), int(span[1] // b + 2)
        cell = (samples - lo) // b
        hist = np.bincount(cell[:, 1] * hx + cell[:, 0], minlength=hx * hy).reshape(hy, hx)
        sat = np.zeros((hy + 1, hx + 1), np.int64)
        sat[1:, 1:] = hist.cumsum(0).cumsum(1)
        su = max(1, win.nu // 64)
        sv = max(1, win.nv // 64)
        us = np.arange(win.umin, win.umin + win.nu, su)
        vs = np.arange(win.vmin, win.vmin + win.nv, sv)
        if win.radius is not None:
            us = np.append(us, round(win.gu))
            vs = np.append(vs, round(win.gv))
        U, V = np.meshgrid(us, vs)
        U, V = U.ravel(), V.ravel()
        # samples with 0 <= s + o <= W - 1  <=>  -o - lo <= s - lo <= W - 1 - o - lo (in bins)
        x0 = np.clip((-U - lo[0]) // b, 0, hx)
        x1 = np.clip((wid - 1 - U - lo[0]) // b + 1, 0, hx)
        y0 = np.clip((-V - lo[1]) // b, 0, hy)
        y1 = np.clip((hgt - 1 - V - lo[1]) // b + 1, 0, hy)
        cnt = sat[y1, x1] - sat[y0, x1] - sat[y1, x0] + sat[y0, x0]
    if len(cnt) == 0:
        return 0
    if valid is None:
        return int(cnt.max())
    keep = cnt >= 0.9 * cnt.max()
    U, V = U[keep], V[keep]
    # per kept offset, the share of a regular subsample of the samples that lands on data
    # (exact counts would be samples x offsets lookups)
    sub = samples[np.linspace(0, len(samples) - 1,
                              min(len(samples), _VALID_COUNT_SAMPLES)).astype(np.int64)]
    x = sub[None, :, 0] + U.reshape(-1, 1)
    y = sub[None, :, 1] + V.reshape(-1, 1)
    ok = (x >= 0) & (x < wid) & (y >= 0) & (y < hgt)
    ok[ok] = valid[y[ok], x[ok]]
    return int(ok.sum(axis=1).min() * len(samples) // len(sub))


# =============================================================================================
# 3. Scoring and the exact search
# =============================================================================================

def _as_samples(samples: np.ndarray, planes: int = 1) -> np.ndarray:
    """(S, 3) int64 ``[x, y, plane]`` from (S, 2) (plane 0) or (S, 3) samples."""
    s = np.asarray(samples)
    if s.ndim != 2 or s.shape[1] not in (2, 3):
        raise ParameterError(f"samples must be (S, 2) or (S, 3), got shape {s.shape}")
    s = s.astype(np.int64, copy=False)
    if s.shape[1] == 2:
        s = np.column_stack([s, np.zeros(len(s), np.int64)])
    if len(s) and (s[:, 2].min() < 0 or s[:, 2].max() >= planes):
        raise ParameterError(f"sample planes must be in 0..{planes - 1}")
    return np.ascontiguousarray(s)


@numba.njit(cache=True, nogil=True)
def _and_level(prev, h, outside, out):
    """out[y, x] = prev[y, x] & prev[y, x + h] & prev[y + h, x] & prev[y + h, x + h].

    On thermometer codes (bit set = value above a threshold) the AND over a box is the code of the
    box's minimum: with ``prev`` the codes of box-min side ``a >= h`` this is side ``a + h``.
    Outside the array the code is ``outside`` (the code of ``cap2``).
    """
    hp, wp = prev.shape
    lim = max(0, wp - h)
    for y in range(hp):
        yb = y + h if y + h < hp else y
        a0 = prev[y, :lim]
        a1 = prev[y, h:h + lim]
        b0 = prev[yb, :lim]
        b1 = prev[yb, h:h + lim]
        o = out[y, :lim]
        if y + h < hp:
            for x in range(lim):
                o[x] = a0[x] & a1[x] & b0[x] & b1[x]
        else:
            for x in range(lim):
                o[x] = a0[x] & a1[x] & outside
        for x in range(lim, wp):
            out[y, x] = prev[y, x] & prev[yb, x] & outside


@numba.njit(cache=True, nogil=True)
def _code_level0(d2, taus, out):
    """out[y, x] bit (p nb + j) = d2[p, y, x] > taus[j] (thermometer codes of all planes).

    ``taus`` has ``d2``'s dtype (the comparison then vectorises).
    """
    P = d2.shape[0]
    nb = taus.shape[0]
    hp, wp = d2.shape[1], d2.shape[2]
    zero = out.dtype.type(0)
    for y in range(hp):  # row by row: the rows of all planes stay in the L1 cache
        o = out[y]
        for x in range(wp):
            o[x] = zero
        for p in range(P):
            r = d2[p, y]
            for j in range(nb):
                t = taus[j]
                bit = out.dtype.type(1 << (p * nb + j))
                for x in range(wp):
                    o[x] = o[x] | (bit if r[x] > t else zero)


@numba.njit(cache=True, nogil=True)
def _code_frame0(d2, taus, fy, fx, outside, out):
    """Level-0 codes of the frame ``out`` whose (0, 0) is padded-tile pixel (fy, fx):
    :func:`_code_level0` where the frame overlaps the padded tile, ``outside`` elsewhere."""
    P = d2.shape[0]
    nb = taus.shape[0]
    hp, wp = d2.shape[1], d2.shape[2]
    fh, fw = out.shape
    zero = out.dtype.type(0)
    c0 = max(0, -fx)
    c1 = max(c0, min(fw, wp - fx))
    for r in range(fh):
        o = out[r]
        y = fy + r
        if y < 0 or y >= hp or c1 <= c0:
            for x in range(fw):
                o[x] = outside
            continue
        for x in range(c0):
            o[x] = outside
        for x in range(c1, fw):
            o[x] = outside
        oi = o[c0:c1]
        for x in range(c1 - c0):
            oi[x] = zero
        for p in range(P):
            row = d2[p, y, fx + c0:fx + c1]
            for j in range(nb):
                t = taus[j]
                bit = out.dtype.type(1 << (p * nb + j))
                for x in range(c1 - c0):
                    oi[x] = oi[x] | (bit if row[x] > t else zero)


def _sizes_with_steps(sizes) -> list[int]:
    """The box sides asked for, 1, and the powers of two below the largest (stepping stones)."""
    need = sorted({int(z) for z in np.atleast_1d(sizes)} | {1})
    steps = {1 << i for i in range(int(need[-1]).bit_length()) if 1 << i <= need[-1]}
    return sorted(set(need) | steps)


def _build_levels(base: np.ndarray, sizes, combine, out: np.ndarray | None = None) -> np.ndarray:
    """Stack of box reductions of ``base`` for the sides ``sizes`` (see :func:`_sizes_with_steps`).

    A side ``a + b`` (``b <= a``) combines four side-``a`` boxes shifted by ``{0, b}^2``: one pass
    per size, built from the largest smaller box with ``2 a >= n``.
    """
    allz = list(sizes)
    shape = (len(allz),) + base.shape
    E = out if out is not None and out.shape == shape and out.dtype == base.dtype else np.empty(
        shape, base.dtype)
    if not np.may_share_memory(base, E):  # (the codes are built in place)
        E[0] = base
    for j in range(1, len(allz)):
        n = allz[j]
        a = max(i for i in range(j) if 2 * allz[i] >= n)
        combine(E[a], n - allz[a], E[j])
    return E


def _pyramid(d2: np.ndarray, sizes, cap2: int) -> tuple[np.ndarray, np.ndarray]:
    """Box-min pyramid of one plane ``d2`` holding (at least) the box sides ``sizes``.

    ``E[j][y, x]`` = min of ``d2`` over ``[y, y + s_j) x [x, x + s_j)`` (outside the array:
    ``cap2``). Returns ``(E, sizes)`` with the sizes actually held, ascending. (Reference for the
    code pyramid, which the search uses.)
    """
    allz = _sizes_with_steps(sizes)
    c = d2.dtype.type(cap2)
    E = _build_levels(d2, allz, lambda prev, h, out: _box_min_level(prev, h, c, out))
    return E, np.asarray(allz, np.int64)


@numba.njit(cache=True, nogil=True)
def _box_min_level(prev, h, cap2, out):
    """out[y, x] = min(prev[y, x], prev[y, x + h], prev[y + h, x], prev[y + h, x + h])."""
    hp, wp = prev.shape
    lim = max(0, wp - h)
    for y in range(hp):
        yb = y + h if y + h < hp else y
        a0 = prev[y, :lim]
        a1 = prev[y, h:h + lim]
        b0 = prev[yb, :lim]
        b1 = prev[yb, h:h + lim]
        o = out[y, :lim]
        if y + h < hp:
            for x in range(lim):
                o[x] = min(min(a0[x], a1[x]), min(b0[x], b1[x]))
        else:
            for x in range(lim):
                o[x] = min(min(a0[x], a1[x]), cap2)
        for x in range(lim, wp):
            out[y, x] = min(min(prev[y, x], prev[yb, x]), cap2)


def _representable(cap2: int) -> np.ndarray:
    """Sorted squared distances that pixel pairs can have (sums of two squares) up to ``cap2``."""
    r = math.isqrt(cap2)
    a = np.arange(r + 1)
    v = np.unique((a[:, None] ** 2 + a[None, :] ** 2).ravel())
    return v[v <= cap2]


@dataclass(frozen=True)
class _Codes:
    """Thermometer-coded box-min pyramid of all orientation planes (one code per pixel).

    ``C[j][y, x]`` bit ``p nb + i`` is set when the box-min of side ``sizes[j]`` of plane ``p``
    at ``(x, y)`` exceeds ``taus[i]``. A sample of plane ``p`` reads one code; its class, the
    number of its plane's thresholds exceeded, is ``POP[(code >> (p nb)) & (2^nb - 1)]``, and
    lower-bounds its squared distance by ``LB[class]``. ``P nb`` bits fit the code (a byte, or 16
    bits); the last threshold is the pruning threshold the codes were built for. ``C`` has
    margins (:func:`_code_margins`): index ``[y + pad + my, x + pad + mx]`` is tile pixel
    ``(x, y)``.
    """

    C: np.ndarray
    sizes: np.ndarray
    taus: np.ndarray
    POP: np.ndarray
    LB: np.ndarray
    cls_out: int

    @property
    def nb(self) -> int:
        return len(self.taus)


def _code_bits(planes: int) -> tuple[int, type]:
    """(thresholds per plane, code dtype): two thresholds per plane, a byte up to 4 planes."""
    return 2, (np.uint8 if planes <= 4 else np.uint16)


def _code_margins(sizes) -> tuple[int, int]:
    """Margins (rows, columns) of the code frame around the padded tile.

    Wide enough that no lookup needs a bounds check: a box straddling the top or left border is
    at most ``max(sizes) - 1`` out, and a point of a strip that touches the tile at most
    ``STRIP_PX`` more to either side.
    """
    m = int(max(sizes))
    return m, m + STRIP_PX


def _codes(d2: np.ndarray, sizes, taus: np.ndarray, cap2: int, dtype=np.uint8,
           out: np.ndarray | None = None, frame: tuple[int, int, int, int] | None = None
           ) -> _Codes:
    """Code pyramid of the planes ``d2`` for the box sides ``sizes`` (see :class:`_Codes`).

    The codes live in ``frame = (y0, x0, rows, cols)`` of the padded tile's coordinates (default:
    the padded tile with margins, :func:`_code_margins`); outside the tile they hold the code of
    ``cap2``, so that the box reductions need no special border case either.
    """
    P = d2.shape[0]
    nb = len(taus)
    if P * nb > 8 * np.dtype(dtype).itemsize:
        raise ParameterError("planes x thresholds must fit the code")
    outside = 0
    for j, t in enumerate(taus):
        if cap2 > t:
            outside |= sum(1 << (p * nb + j) for p in range(P))
    o = np.dtype(dtype).type(outside)
    allz = _sizes_with_steps(sizes)
    hp, wp = d2.shape[1:]
    if frame is None:
        my, mx = _code_margins(allz)
        frame = (-my, -mx, hp + 2 * my, wp + 2 * mx)
    fy, fx, fh, fw = frame
    shape = (len(allz), fh, fw)
    C = out if out is not None and out.shape == shape and out.dtype == dtype else np.empty(
        shape, dtype)
    # level 0 straight into the stack (no base copy, no copy of the planes' window)
    _code_frame0(d2, np.asarray(taus).astype(d2.dtype), fy, fx, o, C[0])
    _build_levels(C[0], allz, lambda prev, h, dst: _and_level(prev, h, o, dst), C)
    POP = np.array([bin(c).count("1") for c in range(1 << nb)], np.int64)
    LB = np.concatenate([[0], np.asarray(taus, np.int64) + 1])
    cls_out = int((cap2 > np.asarray(taus)).sum())
    return _Codes(C, np.asarray(allz, np.int64), np.asarray(taus, np.int64), POP, LB, cls_out)


@numba.njit(cache=True, nogil=True)
def _kth(hist, t2, k):
    """(k-th smallest value, sum of the k smallest) from a histogram of values <= t2."""
    c = 0
    tot = 0
    for b in range(t2 + 1):
        cnt = hist[b]
        if c + cnt >= k:
            tot += (k - c) * b
            return b, tot
        c += cnt
        tot += cnt * b
    return -1, 0


#: Width of the column strips the point sets are bucketed in (px).
STRIP_PX = 64

def _spread_table() -> np.ndarray:
    """``T[(off << 8) | code]``: the 2-bit field at bit ``off`` of a byte code, its low bit
    counted in the low 32-bit half and its high bit in the high half (see :func:`_bound`)."""
    off = np.arange(16)[:, None]
    b = (np.arange(256)[None, :] >> off) & 3
    return ((b & 1) | ((b >> 1) << 32)).astype(np.int64).ravel()


_SPREAD = _spread_table()

#: The runner-up phase switches to the witnesses' pruning threshold only while at least this many
#: cells with a bound within the current threshold are left (see :func:`_witness_switch`).
WITNESS_MIN_CELLS = 64

#: The bound kernels test for their early exit every this many points.
EXIT_EVERY = 32

def _strip_order(x, y):
    """Order by (64-px column strip, row, column) and the strip pointers."""
    x0 = int(x.min()) if len(x) else 0
    y0 = int(y.min()) if len(y) else 0
    strip = (x - x0) // STRIP_PX
    wx = int(x.max()) - x0 + 1 if len(x) else 1
    hy = int(y.max()) - y0 + 1 if len(y) else 1
    ns = int(strip.max()) + 1 if len(x) else 1
    key = (y - y0) * wx + (x - x0)
    if ns < 1 << 16 and (len(key) < 2 or bool(np.all(key[1:] >= key[:-1]))):
        # Already in raster order (the samples of a match are): a stable sort by strip alone is
        # a radix sort of 16-bit keys, several times faster than sorting the full key.
        order = np.argsort(strip.astype(np.uint16), kind="stable")
    else:
        order = np.argsort(strip * (hy * wx) + key)  # one key: ~3x faster than lexsort
    st = strip[order]
    ns = int(st[-1]) + 1 if len(x) else 1
    return order, np.searchsorted(st, np.arange(ns + 1)), ns, x0


@dataclass(frozen=True)
class _PointSets:
    """Point sets (the samples; sample blocks of the coarse levels) bucketed for scoring.

    Set ``j``'s points are sorted by (64-px column strip, row, column); its strip ``t`` holds
    ``PX[SP[sp0[j] + t] : SP[sp0[j] + t + 1]]``. ``PW`` are the points' weights (samples per
    block), ``PWC`` their exclusive prefix sums, ``PP`` their orientation planes. A score then
    visits only the strips and the row ranges (binary search) that can land on the padded tile
    and counts the rest as capped up front, so its cost follows the samples in view, not the
    model's size, and the early exit starts with everything out of view already counted.
    """

    PX: np.ndarray
    PY: np.ndarray
    PP: np.ndarray
    PW: np.ndarray
    PWC: np.ndarray
    SP: np.ndarray
    sp0: np.ndarray
    nstrips: np.ndarray
    xmin: np.ndarray

    @staticmethod
    def build(sets) -> "_PointSets":
        """From ``[(x, y, plane, w), ...]``."""
        PX, PY, PP, PW, SP, sp0, nst, xmin = [], [], [], [], [], [], [], []
        base, spbase = 0, 0
        for x, y, p, w in sets:
            x, y, p, w = (np.asarray(a, np.int64) for a in (x, y, p, w))
            order, ptr, ns, x0 = _strip_order(x, y)
            PX.append(x[order])
            PY.append(y[order])
            PP.append(p[order])
            PW.append(w[order])
            SP.append(base + ptr)
            sp0.append(spbase)
            nst.append(ns)
            xmin.append(x0)
            base += len(x)
            spbase += ns + 1
        PW_ = np.concatenate(PW)
        return _PointSets(np.concatenate(PX).astype(np.int32), np.concatenate(PY).astype(np.int32),
                          np.concatenate(PP).astype(np.int32), PW_.astype(np.int32),
                          np.concatenate([[0], np.cumsum(PW_)]).astype(np.int64),
                          np.concatenate(SP).astype(np.int64), np.asarray(sp0, np.int64),
                          np.asarray(nst, np.int64), np.asarray(xmin, np.int64))

    def flat(self, width: int) -> np.ndarray:
        """Flat index of each point in a frame of ``width`` columns (int64)."""
        return self.PY.astype(np.int64) * width + self.PX


@numba.njit(cache=True, nogil=True)
def _ranges(PY, SP, sp0, nstrips, xmin, xa, xb, ya, yb, lo, hi):
    """Index ranges of the points with x in [xa, xb) (strip granularity) and y in [ya, yb)."""
    s0 = (xa - xmin) // STRIP_PX
    s1 = (xb - 1 - xmin) // STRIP_PX
    if s0 < 0:
        s0 = 0
    if s1 > nstrips - 1:
        s1 = nstrips - 1
    m = 0
    for st in range(s0, s1 + 1):
        a = SP[sp0 + st]
        b = SP[sp0 + st + 1]
        if a == b:
            continue
        i0 = a + np.searchsorted(PY[a:b], ya)
        i1 = a + np.searchsorted(PY[a:b], yb)
        if i1 > i0:
            lo[m] = i0
            hi[m] = i1
            m += 1
    return m


@numba.njit(cache=True, nogil=True)
def _exact_one(D, PX, PY, PP, SP, nstrips, xmin, n, cu, cv, pad, cap2, k, t2, hist, lo, hi):
    """Exact (h2, T) at offset (cu, cv) from the samples (set 0); (-1, 0) when h2 > t2.

    ``h2`` is the k-th smallest capped squared distance of the shifted samples (each looked up in
    its orientation plane), ``T`` the sum of the k smallest. The score stops as soon as more than
    ``n - k`` samples are known to exceed ``t2``.
    """
    hp = D.shape[1]
    wp = D.shape[2]
    ox = cu + pad
    oy = cv + pad
    m = _ranges(PY, SP, 0, nstrips, xmin, -ox, wp - ox, -oy, hp - oy, lo, hi)
    inview = 0
    for j in range(m):
        inview += hi[j] - lo[j]
    allow = n - k
    t1 = t2 + 1  # hist[t1] counts the values above t2 (``hist`` has at least t2 + 2 bins)
    for b in range(t1 + 1):
        hist[b] = 0
    if cap2 > t2:
        hist[t1] = n - inview
        if hist[t1] > allow:
            return -1, 0
    else:
        hist[cap2] += n - inview
    Df = D.ravel()
    plane = hp * wp
    for j in range(m):
        i = lo[j]
        end = hi[j]
        while i < end:
            stop = min(i + EXIT_EVERY, end)
            for ii in range(i, stop):
                x = PX[ii] + ox
                if 0 <= x < wp:  # (rows are in range: _ranges)
                    val = np.int64(Df[np.uint64(PP[ii] * plane + (PY[ii] + oy) * wp + x)])
                else:
                    val = cap2
                hist[min(val, t1)] += 1  # branch-free
            i = stop
            if hist[t1] > allow:
                return -1, 0
    return _kth(hist, t2, k)


@numba.njit(cache=True, nogil=True)
def _exact_list(D, PX, PY, PP, SP, nstrips, xmin, n, us, vs, pad, cap2, k):
    hist = np.zeros(cap2 + 2, np.int64)
    lo = np.empty(SP.shape[0], np.int64)
    hi = np.empty(SP.shape[0], np.int64)
    h2 = np.empty(us.shape[0], np.int64)
    tt = np.empty(us.shape[0], np.int64)
    for j in range(us.shape[0]):
        a, b = _exact_one(D, PX, PY, PP, SP, nstrips, xmin, n, us[j], vs[j], pad, cap2, k, cap2,
                          hist, lo, hi)
        h2[j] = a
        tt[j] = b
    return h2, tt


def score_offsets(df: DistanceField, samples: np.ndarray, offsets: np.ndarray, k: int):
    """Exact squared partial Hausdorff distance and tie-break sum at integer offsets (numba).

    Parameters
    ----------
    df : DistanceField
    samples : (S, 2) or (S, 3) int
        Integer sample positions (projection frame), optionally with each sample's orientation
        plane in the third column (plane 0 otherwise).
    offsets : (N, 2) int
        Offsets ``(u, v)``.
    k : int
        Rank, 1 <= k <= S.

    Returns
    -------
    h2 : (N,) int64
        k-th smallest ``min(d^2, cap2)`` of the shifted samples.
    T : (N,) int64
        Sum of the k smallest.
    """
    s = _as_samples(samples, df.planes)
    o = np.ascontiguousarray(offsets, np.int64).reshape(-1, 2)
    if not 1 <= k <= len(s):
        raise ParameterError(f"k must be in 1..{len(s)}, got {k}")
    ps = _PointSets.build([(s[:, 0], s[:, 1], s[:, 2], np.ones(len(s), np.int64))])
    return _exact_list(df.d2, ps.PX, ps.PY, ps.PP, ps.SP, int(ps.nstrips[0]), int(ps.xmin[0]),
                       len(s), o[:, 0].copy(), o[:, 1].copy(), df.pad, df.cap2, int(k))


def _gather(df: DistanceField, samples: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(N, S) capped squared distances at integer positions (numpy)."""
    _, hp, wp = df.d2.shape
    x = samples[None, :, 0] + offsets[:, None, 0] + df.pad
    y = samples[None, :, 1] + offsets[:, None, 1] + df.pad
    p = np.broadcast_to(samples[None, :, 2], x.shape)
    inb = (x >= 0) & (x < wp) & (y >= 0) & (y < hp)
    val = np.full(x.shape, df.cap2, np.int64)
    val[inb] = df.d2[p[inb], y[inb], x[inb]]
    return val


def score_offsets_reference(df: DistanceField, samples: np.ndarray, offsets: np.ndarray, k: int):
    """Plain numpy twin of :func:`score_offsets` (np.partition per offset), for tests."""
    samples = _as_samples(samples, df.planes)
    offsets = np.asarray(offsets, np.int64).reshape(-1, 2)
    h2 = np.empty(len(offsets), np.int64)
    tt = np.empty(len(offsets), np.int64)
    for i0 in range(0, len(offsets), 256):
        val = _gather(df, samples, offsets[i0:i0 + 256])
        part = np.partition(val, k - 1, axis=1)[:, :k]
        h2[i0:i0 + 256] = part.max(axis=1)
        tt[i0:i0 + 256] = part.sum(axis=1)
    return h2, tt


def _thr2(h2: int, margin: float, cap2: int) -> int:
    return min(cap2, int(math.floor((math.sqrt(h2) + margin) ** 2 + 1e-9)))


@numba.njit(cache=True, nogil=True)
def _thr2_nb(h2, margin, cap2):
    t = int(np.floor((np.sqrt(h2) + margin) ** 2 + 1e-9))
    return min(cap2, t)


@numba.njit(cache=True, nogil=True)
def _key_less(K, i, j):
    for c in range(5):
        if K[i, c] != K[j, c]:
            return K[i, c] < K[j, c]
    return False


@numba.njit(cache=True, nogil=True)
def _heap_push(K, size, h2, tt, v, u, negl, gen):
    """Push ``(h2, T, v, u, -level)`` (the key, compared in that order) with payload ``gen``."""
    i = size
    K[i, 0] = h2
    K[i, 1] = tt
    K[i, 2] = v
    K[i, 3] = u
    K[i, 4] = negl
    K[i, 5] = gen
    while i > 0:
        p = (i - 1) >> 1
        if _key_less(K, i, p):
            for c in range(6):
                K[i, c], K[p, c] = K[p, c], K[i, c]
            i = p
        else:
            break
    return size + 1


@numba.njit(cache=True, nogil=True)
def _heap_pop(K, size, out):
    for c in range(6):
        out[c] = K[0, c]
    size -= 1
    if size > 0:
        for c in range(6):
            K[0, c] = K[size, c]
        i = 0
        while True:
            a = 2 * i + 1
            if a >= size:
                break
            m = a
            if a + 1 < size and _key_less(K, a + 1, a):
                m = a + 1
            if _key_less(K, m, i):
                for c in range(6):
                    K[i, c], K[m, c] = K[m, c], K[i, c]
                i = m
            else:
                break
    return size


@numba.njit(cache=True, nogil=True)
def _bound(Cl, PIP, PW, PWC, PY, SP, sp0, nstrips, xmin, weighted, n, cu, cv, pad, my, mx, wc, hp,
           wp, side, k, LB, cbad, cls_out, lo, hi):
    """(h2, T) lower bound of the cell with corner (cu, cv) from one point set; (-1, 0) if pruned.

    Each point (weight ``w``) reads its code in ``Cl`` (the flat codes of box side ``side``) at
    ``point + (cu, cv)``; ``PIP = 16 * flat index + bit offset of its plane's field``. Its class
    (0: box-min <= taus[0], 1: <= taus[1], 2: above) lower-bounds, by ``LB[class]``, the squared
    distance of every sample the point stands for at every offset of the cell. The bound is the
    k-th smallest of those (``T``: the sum of the k smallest); the score stops as soon as more
    than ``n - k`` samples are in a class ``>= cbad`` (bound above the current threshold).

    The inner loop is where the search spends its time, so it is lean: the code frame's margins
    make every lookup of a visited strip valid (outside the tile the code is that of the cap:
    no bounds check), and the two thermometer bits are counted in the two 32-bit halves of one
    register (no histogram in memory, no branch on the data-dependent badness).
    """
    ox = cu + pad
    oy = cv + pad
    # A box at q = point + offset touches the array iff -side < q < size.
    m = _ranges(PY, SP, sp0, nstrips, xmin, 1 - side - ox, wp - ox, 1 - side - oy, hp - oy,
                lo, hi)
    inview = 0
    for j in range(m):
        inview += PWC[hi[j]] - PWC[lo[j]]
    nout = n - inview
    allow = n - k
    if cls_out >= cbad:
        allow -= nout
        if allow < 0:
            return -1, 0
    lane = np.int64(32 * (cbad - 1))  # the half counting "above the bad threshold"
    low = np.int64(0xFFFFFFFF)
    base = (oy + my) * wc + (ox + mx)
    acc = np.int64(0)
    # Early accept: once k samples are in class 0 the bound is (LB[0], k LB[0]) whatever the
    # rest (class 0 is never bad: LB[0] = 0 <= t2), so a cell in a good region stops at ~k.
    done = nout if cls_out == 0 else 0  # samples known to be in class 0 or above taus[0]
    byte_codes = Cl.itemsize == 1  # (then the spread comes from a table, see _bound4)
    for j in range(m):
        i = lo[j]
        end = hi[j]
        while i < end:
            # the exit test every EXIT_EVERY points: it costs as much as a lookup
            stop = min(i + EXIT_EVERY, end)
            for ii in range(i, stop):
                v = PIP[ii]
                # unsigned index: numba then skips its negative-index check
                code = np.int64(Cl[np.uint64((v >> 4) + base)])
                if byte_codes:
                    inc = _SPREAD[((v & 15) << 8) + code]
                else:
                    bits = (code >> (v & 15)) & 3
                    inc = (bits & 1) | ((bits >> 1) << 32)
                acc += PW[ii] * inc if weighted else inc
            done += (PWC[stop] - PWC[i]) if weighted else (stop - i)
            i = stop
            if ((acc >> lane) & low) > allow:
                return -1, 0
            if done - (acc & low) >= k:
                return LB[0], k * LB[0]
    # acc & low: box-min > taus[0] (in view); acc >> 32: > taus[1]
    return _class_bound(acc & low, acc >> 32, inview, nout, cls_out, k, LB, cbad)


@numba.njit(cache=True, nogil=True)
def _class_bound(above0, above1, inview, nout, cls_out, k, LB, cbad):
    """(k-th smallest class bound, sum of the k smallest) from the thermometer counts."""
    h0 = inview - above0
    h1 = above0 - above1
    h2 = above1
    if cls_out == 0:
        h0 += nout
    elif cls_out == 1:
        h1 += nout
    else:
        h2 += nout
    if h0 >= k:
        return LB[0], k * LB[0]
    if cbad >= 2 and h0 + h1 >= k:
        return LB[1], h0 * LB[0] + (k - h0) * LB[1]
    if cbad >= 3 and h0 + h1 + h2 >= k:
        return LB[2], h0 * LB[0] + h1 * LB[1] + (k - h0 - h1) * LB[2]
    return -1, 0


@numba.njit(cache=True, nogil=True)
def _bound4(Cl, PIP, PW, PWC, PY, SP, sp0, nstrips, xmin, weighted, n, cu, cv, h, pad, my, mx,
            wc, hp, wp, side, k, LB, cbad, cls_out, valid, out, lo, hi):
    """:func:`_bound` of the four cells with corners (cu, cv) + h (q % 2, q // 2), in one pass.

    The four codes of a point are close in memory (the same or neighbouring cache lines for
    small ``h``): one pass costs well under four. It ends when all four are pruned (each is
    counted exactly as on its own). ``out[q] = (h2, T)`` or ``(-1, 0)``.
    """
    ox = cu + pad
    oy = cv + pad
    # the union of the four cells' ranges; a point out of one cell's range but in the union
    # reads the cap's code from the frame's margin, as it should
    m = _ranges(PY, SP, sp0, nstrips, xmin, 1 - side - ox - h, wp - ox, 1 - side - oy - h,
                hp - oy, lo, hi)
    inview = 0
    for j in range(m):
        inview += PWC[hi[j]] - PWC[lo[j]]
    nout = n - inview
    allow = n - k
    if cls_out >= cbad:
        allow -= nout
    for q in range(4):
        out[q, 0] = -1
        out[q, 1] = 0
    if allow < 0:
        return
    lane = np.int64(32 * (cbad - 1))
    low = np.int64(0xFFFFFFFF)
    dead = np.int64(allow + 1) << lane  # preset for an invalid cell: counted bad from the start
    a0 = np.int64(0) if valid[0] else dead
    a1 = np.int64(0) if valid[1] else dead
    a2 = np.int64(0) if valid[2] else dead
    a3 = np.int64(0) if valid[3] else dead
    base = (oy + my) * wc + (ox + mx)
    d1 = np.uint64(h)
    d2 = np.uint64(h * wc)
    d3 = np.uint64(h * wc + h)
    # A cell is settled when pruned (bad count > allow) or accepted (k samples in class 0:
    # its bound is (LB[0], k LB[0]) whatever the rest); the pass ends when all four are.
    # An invalid cell's preset count makes it settled (pruned) from the start.
    done = nout if cls_out == 0 else 0
    byte_codes = Cl.itemsize == 1
    for j in range(m):
        i = lo[j]
        end = hi[j]
        while i < end:
            stop = min(i + EXIT_EVERY, end)
            if weighted:
                for ii in range(i, stop):
                    v = PIP[ii]
                    idx = np.uint64((v >> 4) + base)
                    sh = v & 15
                    w = np.int64(PW[ii])
                    if byte_codes:
                        tb = sh << 8
                        a0 += w * _SPREAD[tb + np.int64(Cl[idx])]
                        a1 += w * _SPREAD[tb + np.int64(Cl[idx + d1])]
                        a2 += w * _SPREAD[tb + np.int64(Cl[idx + d2])]
                        a3 += w * _SPREAD[tb + np.int64(Cl[idx + d3])]
                    else:
                        c0 = (np.int64(Cl[idx]) >> sh) & 3
                        c1 = (np.int64(Cl[idx + d1]) >> sh) & 3
                        c2 = (np.int64(Cl[idx + d2]) >> sh) & 3
                        c3 = (np.int64(Cl[idx + d3]) >> sh) & 3
                        a0 += w * ((c0 & 1) | ((c0 >> 1) << 32))
                        a1 += w * ((c1 & 1) | ((c1 >> 1) << 32))
                        a2 += w * ((c2 & 1) | ((c2 >> 1) << 32))
                        a3 += w * ((c3 & 1) | ((c3 >> 1) << 32))
            elif byte_codes:
                # the field's two bits already spread to the two counter halves: one L1 table
                # load per lookup instead of a shift, two masks and a shift
                for ii in range(i, stop):
                    v = PIP[ii]
                    idx = np.uint64((v >> 4) + base)
                    tb = (v & 15) << 8
                    a0 += _SPREAD[tb + np.int64(Cl[idx])]
                    a1 += _SPREAD[tb + np.int64(Cl[idx + d1])]
                    a2 += _SPREAD[tb + np.int64(Cl[idx + d2])]
                    a3 += _SPREAD[tb + np.int64(Cl[idx + d3])]
            else:
                for ii in range(i, stop):
                    v = PIP[ii]
                    idx = np.uint64((v >> 4) + base)
                    sh = v & 15
                    c0 = (np.int64(Cl[idx]) >> sh) & 3
                    c1 = (np.int64(Cl[idx + d1]) >> sh) & 3
                    c2 = (np.int64(Cl[idx + d2]) >> sh) & 3
                    c3 = (np.int64(Cl[idx + d3]) >> sh) & 3
                    a0 += (c0 & 1) | ((c0 >> 1) << 32)
                    a1 += (c1 & 1) | ((c1 >> 1) << 32)
                    a2 += (c2 & 1) | ((c2 >> 1) << 32)
                    a3 += (c3 & 1) | ((c3 >> 1) << 32)
            done += (PWC[stop] - PWC[i]) if weighted else (stop - i)
            i = stop
            if min(min((a0 >> lane) & low, (a1 >> lane) & low),
                   min((a2 >> lane) & low, (a3 >> lane) & low)) > allow:
                return
            if (_settled(a0, lane, low, allow, done, k) and _settled(a1, lane, low, allow, done, k)
                    and _settled(a2, lane, low, allow, done, k)
                    and _settled(a3, lane, low, allow, done, k)):
                for q in range(4):
                    a = a0 if q == 0 else (a1 if q == 1 else (a2 if q == 2 else a3))
                    if valid[q] and ((a >> lane) & low) <= allow:
                        out[q, 0] = LB[0]
                        out[q, 1] = k * LB[0]
                return
    for q in range(4):
        if not valid[q]:
            continue
        a = a0 if q == 0 else (a1 if q == 1 else (a2 if q == 2 else a3))
        if ((a >> lane) & low) > allow:
            continue
        r0, r1 = _class_bound(a & low, a >> 32, inview, nout, cls_out, k, LB, cbad)
        out[q, 0] = r0
        out[q, 1] = r1


@numba.njit(cache=True, nogil=True, inline="always")
def _settled(a, lane, low, allow, done, k):
    """Is a cell with counters ``a`` pruned (bad > allow) or accepted (k in class 0)?"""
    return ((a >> lane) & low) > allow or done - (a & low) >= k


@numba.njit(cache=True, nogil=True)
def _leaves4(C0, wc, D, PIP, PX, PY, PP, SP, nstrips, xmin, n, cu, cv, pad, my, mx, cap2, k,
             cbad, cls_out, t2, hist4, valid, out, lo, hi):
    """Exact (h2, T) of the 2 x 2 offsets (cu + q % 2, cv + q // 2) (the samples, set 0).

    A first pass over the level-0 codes ``C0`` (flat, one code per pixel for all planes:
    cache-friendly, no bounds checks) drops the offsets whose lower bound already exceeds
    ``t2``; a second pass reads the exact distances of the survivors. ``valid[q]`` False skips
    an offset; ``out[q] = (h2, T)`` or ``(-1, 0)`` when h2 > t2.
    """
    hp = D.shape[1]
    wp = D.shape[2]
    ox = cu + pad
    oy = cv + pad
    m = _ranges(PY, SP, 0, nstrips, xmin, -1 - ox, wp - ox, -1 - oy, hp - oy, lo, hi)
    inview = 0
    for j in range(m):
        inview += hi[j] - lo[j]
    nout = n - inview
    allow = n - k
    live = valid.copy()
    bad = np.zeros(4, np.int64)
    alive = 0
    dead = allow + n + 1  # a count that can never come back under allow
    for q in range(4):
        out[q, 0] = -1
        out[q, 1] = 0
        if live[q] and cls_out >= cbad:
            bad[q] = nout
            if nout > allow:
                live[q] = False
        if live[q]:
            alive += 1
        else:
            bad[q] = dead
    if alive == 0:
        return
    base = (oy + my) * wc + (ox + mx)
    jb = cbad - 1  # the thermometer bit of the bad threshold
    b0 = bad[0]
    b1 = bad[1]
    b2 = bad[2]
    b3 = bad[3]
    uwc = np.uint64(wc)
    # Pass 1 only filters: an offset with k samples known not bad survives it whatever the
    # rest, so the pass ends once every offset is pruned or sure to survive (the dead ones'
    # preset count makes them pruned). ``good - b`` is the count known not bad: ``good`` counts
    # the samples seen and those out of view, ``b`` the bad ones (out of view included when the
    # cap is bad).
    good = nout
    sure = False
    for j in range(m):
        if sure:
            break
        i = lo[j]
        end = hi[j]
        while i < end:
            stop = min(i + EXIT_EVERY, end)
            for ii in range(i, stop):
                v = PIP[ii]
                idx = np.uint64((v >> 4) + base)
                sh = (v & 15) + jb
                b0 += (np.int64(C0[idx]) >> sh) & 1
                b1 += (np.int64(C0[idx + 1]) >> sh) & 1
                b2 += (np.int64(C0[idx + uwc]) >> sh) & 1
                b3 += (np.int64(C0[idx + uwc + 1]) >> sh) & 1
            good += stop - i
            i = stop
            if min(min(b0, b1), min(b2, b3)) > allow:
                return
            if ((b0 > allow or good - b0 >= k) and (b1 > allow or good - b1 >= k)
                    and (b2 > allow or good - b2 >= k) and (b3 > allow or good - b3 >= k)):
                sure = True
                break
    bad[0] = b0
    bad[1] = b1
    bad[2] = b2
    bad[3] = b3
    nlive = 0
    for q in range(4):
        if live[q] and bad[q] > allow:
            live[q] = False
        if live[q]:
            nlive += 1
    if nlive == 0:
        return
    if nlive == 1:  # one survivor: a single-offset pass reads a quarter of the lines
        for q in range(4):
            if live[q]:
                a, b = _exact_one(D, PX, PY, PP, SP, nstrips, xmin, n, cu + (q & 1),
                                  cv + (q >> 1), pad, cap2, k, t2, hist4[q], lo, hi)
                out[q, 0] = a
                out[q, 1] = b
        return
    # pass 2: exact values of the survivors; hist4[q, t2 + 1] counts those above t2
    t1 = t2 + 1
    for q in range(4):
        for b in range(t1 + 1):
            hist4[q, b] = 0
        if not live[q]:
            hist4[q, t1] = dead
        elif cap2 > t2:
            hist4[q, t1] = nout
        else:
            hist4[q, cap2] = nout
    h0 = hist4[0]
    h1 = hist4[1]
    h2 = hist4[2]
    h3 = hist4[3]
    Df = D.ravel()
    plane = hp * wp
    for j in range(m):
        i = lo[j]
        end = hi[j]
        while i < end:
            stop = min(i + EXIT_EVERY, end)
            for ii in range(i, stop):
                x = PX[ii] + ox
                y = PY[ii] + oy
                if x >= 0 and y >= 0 and x + 1 < wp and y + 1 < hp:
                    f = np.uint64(PP[ii] * plane + y * wp + x)
                    v0 = np.int64(Df[f])
                    v1 = np.int64(Df[f + 1])
                    v2 = np.int64(Df[f + wp])
                    v3 = np.int64(Df[f + wp + 1])
                else:
                    p = PP[ii]
                    v0 = np.int64(D[p, y, x]) if 0 <= x < wp and 0 <= y < hp else cap2
                    v1 = np.int64(D[p, y, x + 1]) if 0 <= x + 1 < wp and 0 <= y < hp else cap2
                    v2 = np.int64(D[p, y + 1, x]) if 0 <= x < wp and 0 <= y + 1 < hp else cap2
                    v3 = (np.int64(D[p, y + 1, x + 1]) if 0 <= x + 1 < wp and 0 <= y + 1 < hp
                          else cap2)
                # branch-free: a value above t2 lands in the last bin
                h0[min(v0, t1)] += 1
                h1[min(v1, t1)] += 1
                h2[min(v2, t1)] += 1
                h3[min(v3, t1)] += 1
            i = stop
            if min(min(h0[t1], h1[t1]), min(h2[t1], h3[t1])) > allow:
                return
    for q in range(4):
        if live[q] and hist4[q, t1] <= allow:
            a, b = _kth(hist4[q], t2, k)
            out[q, 0] = a
            out[q, 1] = b


@numba.njit(cache=True, nogil=True)
def _cell_ok(cu, cv, half, u_end, v_end, use_disc, gu, gv, r2):
    """Does the cell (corner cu, cv; side half) hold an offset of the window?"""
    if cu >= u_end or cv >= v_end:
        return False
    if use_disc:
        cu1 = min(cu + half, u_end) - 1
        cv1 = min(cv + half, v_end) - 1
        dx = max(cu - gu, 0.0, gu - cu1)
        dy = max(cv - gv, 0.0, gv - cv1)
        if dx * dx + dy * dy > r2:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _cbad(LB, t2):
    """The first class whose lower bound exceeds t2 (LB is increasing)."""
    for c in range(LB.shape[0]):
        if LB[c] > t2:
            return c
    return LB.shape[0]


@numba.njit(cache=True, nogil=True)
def _level_bound(lev, C, wc, LK, SIDE, GSET, PIP, PY, PW, PWC, SP, sp0, nstrips, xmin, n, cu, cv,
                 pad, my, mx, hp, wp, k, LB, cbad, cls_out, lo, hi):
    """Bound of a cell of level ``lev`` (its point set ``GSET[lev]``, codes ``C[LK[lev]]``)."""
    g = GSET[lev]
    return _bound(C[LK[lev]].ravel(), PIP, PW, PWC, PY, SP, sp0[g], nstrips[g], xmin[g], g > 0,
                  n, cu, cv, pad, my, mx, wc, hp, wp, SIDE[lev], k, LB, cbad, cls_out, lo, hi)


@numba.njit(cache=True, nogil=True)
def _level_bound4(lev, C, wc, LK, SIDE, GSET, PIP, PY, PW, PWC, SP, sp0, nstrips, xmin, n, cu, cv,
                  h, pad, my, mx, hp, wp, k, LB, cbad, cls_out, valid, out, lo, hi):
    """:func:`_bound4` of four cells of level ``lev``."""
    g = GSET[lev]
    _bound4(C[LK[lev]].ravel(), PIP, PW, PWC, PY, SP, sp0[g], nstrips[g], xmin[g], g > 0, n, cu,
            cv, h, pad, my, mx, wc, hp, wp, SIDE[lev], k, LB, cbad, cls_out, valid, out, lo, hi)


@numba.njit(cache=True, nogil=True, inline="always")
def _in_basin(u, v, cands, nc, rho2):
    """Whether offset ``(u, v)`` lies within ``sqrt(rho2)`` of one of the ``nc`` candidates
    (the basins the runner-up search and its witnesses leave out)."""
    for c in range(nc):
        du = u - cands[c, 0]
        dv = v - cands[c, 1]
        if du * du + dv * dv <= rho2:
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _witness_add(W, nw, u, v, a, b, cands, nc, rho2):
    """Insert the scored leaf ``(u, v, a = h2, b = T)`` into the witness list ``W[:nw]``.

    ``W`` keeps the best few leaves (its length) outside the basins of the ``nc`` candidates
    found so far, sorted by ``(h2, T)``; a leaf inside a basin or worse than all of a full list
    is left out. Returns the new length.
    """
    if _in_basin(u, v, cands, nc, rho2):
        return nw
    m = W.shape[0]
    i = nw if nw < m else m - 1
    if nw >= m and (a > W[i, 2] or (a == W[i, 2] and b >= W[i, 3])):
        return nw
    while i > 0 and (W[i - 1, 2] > a or (W[i - 1, 2] == a and W[i - 1, 3] > b)):
        W[i] = W[i - 1]
        i -= 1
    W[i, 0] = u
    W[i, 1] = v
    W[i, 2] = a
    W[i, 3] = b
    return min(nw + 1, m)


@numba.njit(cache=True, nogil=True)
def _witness_bound(W, nw, cands, nc, rho2, r):
    """An upper bound on the squared score of each of the ``r`` basins still to be found; -1 if
    the witness list cannot tell.

    Greedy in the list's order: the first ``r`` leaves outside every found basin and more than
    ``2 rho`` apart from each other. Each basin still to be found is the best offset outside the
    basins found before it, and a disc of radius ``rho`` holds at most one of those ``r``
    leaves, so at least one of them stays outside: no basin to come scores above the ``r``-th
    (the returned ``h2``). See :func:`_witness_bound_reference`.
    """
    pick = np.empty(max(r, 1), np.int64)
    npk = 0
    for i in range(nw):
        u = W[i, 0]
        v = W[i, 1]
        if _in_basin(u, v, cands, nc, rho2):
            continue
        ok = True
        for j in range(npk):
            du = u - W[pick[j], 0]
            dv = v - W[pick[j], 1]
            if du * du + dv * dv <= 4 * rho2:
                ok = False
                break
        if not ok:
            continue
        pick[npk] = i
        npk += 1
        if npk == r:
            return W[i, 2]
    return -1


def _witness_bound_reference(leaves, cands, rho2: float, r: int) -> int:
    """Plain twin of :func:`_witness_bound` on ``leaves (L, 4)`` = ``(u, v, h2, T)`` rows (for
    tests): the same greedy choice in ``(h2, T)`` order."""
    picked: list = []
    for u, v, a, _ in sorted((tuple(x) for x in leaves), key=lambda x: (x[2], x[3])):
        if any((u - c[0]) ** 2 + (v - c[1]) ** 2 <= rho2 for c in cands):
            continue
        if any((u - p[0]) ** 2 + (v - p[1]) ** 2 <= 4 * rho2 for p in picked):
            continue
        picked.append((u, v))
        if len(picked) == r:
            return int(a)
    return -1


@numba.njit(cache=True, nogil=True)
def _witness_switch(K, size, t2, w, wst):
    """``w`` if the switch to codes pruning at ``w`` is worth it, else -1 (and no more tries).

    New codes cost about a pass over the frame plus the re-bounds they cause; they pay only
    while many cells are left to bound: at least ``wst[4]`` inner cells with a key <= ``t2``
    (bench_match: 225 and 154 left on 5003 and 5007, where the switch saved 15-20 % of the
    search; 46 on 5013, where it cost ~3 %). A later witness would come later still.
    """
    left = 0
    for i in range(size):
        if K[i, 4] < 0 and K[i, 0] <= t2:
            left += 1
    if left >= wst[4]:
        return w
    wst[1] = 0
    return -1


@numba.njit(cache=True, nogil=True)
def _bnb_run(C, D, levels, top_eval, LK, SIDE, GSET, PIP, PX, PY, PP, PW, PWC, SP, sp0, nstrips,
             xmin, n, pad, my, mx, cap2, k, LB, cls_out, gen, grade_limit, assume,
             umin, vmin, nu, nv, use_disc, gu, gv, r2, margin, rho2, K, size, cands, nc, inc, t2,
             evals, max_evals, per_level, W, wst):
    """One stretch of the best-first branch and bound with one set of codes (state carried).

    Cells are keyed ``(h2, T, v, u, -level)``: inner cells by their class lower bounds, leaves by
    their exact score, so the first leaf popped is the optimum and the following ones outside
    the basins found are the runner-up basins, in the objective's total order.

    Before the optimum is found, the search works under the assumption ``h2* <= assume`` (so it
    may prune at the margin above ``assume``): a cell pruned then goes back to the heap with the
    key ``(t2 + 1, 0)`` and payload -1 (re-bounded, or re-scored for a leaf, when it comes on
    top), and as soon as the smallest key left exceeds ``assume`` the stretch returns for a
    larger assumption (status 4).
    After the optimum it returns for new codes (status 3) once, and then (if asked for with
    ``grade_limit``) whenever the cell on top is graded no finer than
    ``grade_limit`` (every key left is at least that). A cell bounded with older codes (``gen``
    payload below the current one) is re-bounded with the current ones when it comes on top,
    and pushed back if the bound rose.

    After the optimum, the leaves scored outside the basins found go to the witness list ``W``
    (``wst = [length, on, rebound_top, limit, min_cells]``); as soon as they prove every basin
    still to be found scores at most some ``h2 <= limit`` (:func:`_witness_bound`) the stretch
    returns for codes that prune there (status 5, ``top_h2`` = that ``h2``), if enough cells are
    left for new codes to pay (:func:`_witness_switch`). With ``rebound_top`` 0 a cell of the top
    scored level bounded with older codes is split at once instead of re-bounded first (its
    children are bounded with the current codes: the same cells survive, at one pass less).

    Returns ``(K, size, nc, t2, evals, status, top_h2)``; status 0 = finished,
    2 = work bound reached (inexact), 3 = new codes wanted, 4 = larger assumption wanted
    (``top_h2`` = the smallest key left), 5 = a lower pruning threshold proven.
    """
    cbad = _cbad(LB, t2)
    hist4 = np.zeros((4, cap2 + 2), np.int64)
    lo = np.empty(SP.shape[0], np.int64)
    hi = np.empty(SP.shape[0], np.int64)
    hp = D.shape[1]
    wp = D.shape[2]
    wc = C.shape[2]
    C0 = C[0].ravel()
    valid = np.zeros(4, np.bool_)
    out4 = np.zeros((4, 2), np.int64)
    u_end = umin + nu
    v_end = vmin + nv
    max_cands = cands.shape[0]
    top = np.empty(6, np.int64)

    if size == 0 and nc == 0:
        if levels > top_eval:
            a, b = 0, 0
        else:
            a, b = _level_bound(levels, C, wc, LK, SIDE, GSET, PIP, PY, PW, PWC, SP, sp0, nstrips,
                                xmin, n, umin, vmin, pad, my, mx, hp, wp, k, LB, cbad, cls_out,
                                lo, hi)
            evals += 1
        if a >= 0:
            size = _heap_push(K, size, a, b, vmin, umin, -levels, gen)
        elif nc == 0 and assume <= cap2:
            size = _heap_push(K, size, t2 + 1, 0, vmin, umin, -levels, -1)
    # Under an assumption prunes are provisional: a cell pruned at t2 goes back to the heap
    # with the key (t2 + 1, 0) (every offset in it is above t2) and payload -1 (re-bound or
    # re-score when it comes on top). It then costs nothing unless the search gets that far
    # (a failed assumption, or runner-ups above t2), where eager re-bounding of all pruned
    # cells would redo the pruning of the whole window.
    defer = nc == 0 and assume <= cap2
    status = 0
    lower = -1  # a pruning threshold below t2 proven by the witnesses (status 5)
    while size > 0:
        if lower >= 0:
            return K, size, nc, t2, evals, 5, lower
        size = _heap_pop(K, size, top)
        h2 = top[0]
        if nc == 0 and h2 > assume:
            size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
            return K, size, nc, t2, evals, 4, h2
        if h2 > t2:
            if defer:  # (as a failed assumption: the provisional prunes are still there)
                size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
                return K, size, nc, t2, evals, 4, h2
            size = 0  # the heap is ordered: nothing left can be within the threshold
            break
        v = top[2]
        u = top[3]
        lev = -top[4]
        if lev == 0:
            if _in_basin(u, v, cands, nc, rho2):
                continue
            if top[5] < 0:
                # A leaf pruned under an assumption: its exact score now.
                if evals + 1 > max_evals:
                    size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
                    status = 2
                    break
                valid[0] = True
                valid[1] = False
                valid[2] = False
                valid[3] = False
                _leaves4(C0, wc, D, PIP, PX, PY, PP, SP, nstrips[0], xmin[0], n, u, v, pad, my,
                         mx, cap2, k, cbad, cls_out, t2, hist4, valid, out4, lo, hi)
                evals += 1
                per_level[0] += 1
                a = out4[0, 0]
                b = out4[0, 1]
                if a >= 0:
                    if a < inc[0] or (a == inc[0] and b < inc[1]):
                        inc[0] = a
                        inc[1] = b
                        inc[2] = u
                        inc[3] = v
                    size = _heap_push(K, size, a, b, v, u, 0, gen)
                    if nc > 0 and wst[1] and a <= wst[3]:  # (a higher leaf cannot lower it)
                        wst[0] = _witness_add(W, wst[0], u, v, a, b, cands, nc, rho2)
                        w = _witness_bound(W, wst[0], cands, nc, rho2, max_cands - nc)
                        if 0 <= w <= wst[3]:
                            lower = _witness_switch(K, size, t2, w, wst)
                elif defer:
                    size = _heap_push(K, size, t2 + 1, 0, v, u, 0, -1)
                continue
            cands[nc, 0] = u
            cands[nc, 1] = v
            cands[nc, 2] = h2
            cands[nc, 3] = top[1]
            nc += 1
            if nc >= max_cands:
                break
            if nc == 1:
                t2 = _thr2_nb(h2, margin, cap2)
                cbad = _cbad(LB, t2)
                return K, size, nc, t2, evals, 3, h2
            continue
        cside = 1 << lev
        u1 = min(u + cside, u_end) - 1
        v1 = min(v + cside, v_end) - 1
        inside_basin = False
        for c in range(nc):
            du = max(abs(u - cands[c, 0]), abs(u1 - cands[c, 0]))
            dv = max(abs(v - cands[c, 1]), abs(v1 - cands[c, 1]))
            if du * du + dv * dv <= rho2:
                inside_basin = True
                break
        if inside_basin:
            continue
        if size + 4 > K.shape[0]:
            K2 = np.empty((K.shape[0] * 2, 6), np.int64)
            K2[:size] = K[:size]
            K = K2
        if top[5] < gen and lev <= top_eval and (wst[2] or lev < top_eval):
            # Bounded with older codes: re-bound with the current ones (finer where it matters).
            if evals + 1 > max_evals:
                size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
                status = 2
                break
            a, b = _level_bound(lev, C, wc, LK, SIDE, GSET, PIP, PY, PW, PWC, SP, sp0, nstrips,
                                xmin, n, u, v, pad, my, mx, hp, wp, k, LB, cbad, cls_out, lo,
                                hi)
            evals += 1
            per_level[lev] += 1
            if a < 0:
                if defer:
                    size = _heap_push(K, size, t2 + 1, 0, v, u, -lev, -1)
                continue
            if a > h2 or (a == h2 and b > top[1]):
                size = _heap_push(K, size, a, b, v, u, -lev, gen)
                continue
        elif nc > 0 and h2 >= grade_limit and lev <= top_eval:
            # Every key left is at least what the current codes can tell apart: new codes.
            size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
            return K, size, nc, t2, evals, 3, h2
        half = cside >> 1
        clev = lev - 1
        nvalid = 0
        for q in range(4):
            ok = _cell_ok(u + (q & 1) * half, v + (q >> 1) * half, half, u_end, v_end, use_disc,
                          gu, gv, r2)
            valid[q] = ok
            if ok:
                nvalid += 1
        if evals + nvalid > max_evals:
            status = 2
            size = _heap_push(K, size, top[0], top[1], top[2], top[3], top[4], top[5])
            break
        if clev == 0:
            _leaves4(C0, wc, D, PIP, PX, PY, PP, SP, nstrips[0], xmin[0], n, u, v, pad, my, mx,
                     cap2, k, cbad, cls_out, t2, hist4, valid, out4, lo, hi)
            evals += nvalid
            per_level[0] += nvalid
            for q in range(4):
                a = out4[q, 0]
                if not valid[q]:
                    continue
                cu = u + (q & 1)
                cv = v + (q >> 1)
                if a < 0:
                    if defer:
                        size = _heap_push(K, size, t2 + 1, 0, cv, cu, 0, -1)
                    continue
                b = out4[q, 1]
                if a < inc[0] or (a == inc[0] and b < inc[1]):
                    inc[0] = a
                    inc[1] = b
                    inc[2] = cu
                    inc[3] = cv
                nt = _thr2_nb(a, margin, cap2)
                if nt < t2:
                    t2 = nt
                    cbad = _cbad(LB, t2)
                if a <= t2:
                    size = _heap_push(K, size, a, b, cv, cu, 0, gen)
                    if nc > 0 and wst[1] and a <= wst[3]:
                        wst[0] = _witness_add(W, wst[0], cu, cv, a, b, cands, nc, rho2)
                        w = _witness_bound(W, wst[0], cands, nc, rho2, max_cands - nc)
                        if 0 <= w <= wst[3]:
                            lower = _witness_switch(K, size, t2, w, wst)
            continue
        if clev > top_eval:
            for q in range(4):
                if valid[q]:
                    size = _heap_push(K, size, h2, top[1], v + (q >> 1) * half,
                                      u + (q & 1) * half, -clev, gen)
            continue
        _level_bound4(clev, C, wc, LK, SIDE, GSET, PIP, PY, PW, PWC, SP, sp0, nstrips, xmin, n,
                      u, v, half, pad, my, mx, hp, wp, k, LB, cbad, cls_out, valid, out4, lo, hi)
        evals += nvalid
        per_level[clev] += nvalid
        for q in range(4):
            a = out4[q, 0]
            if not valid[q]:
                continue
            if a >= 0:
                size = _heap_push(K, size, a, out4[q, 1], v + (q >> 1) * half,
                                  u + (q & 1) * half, -clev, gen)
            elif defer:
                size = _heap_push(K, size, t2 + 1, 0, v + (q >> 1) * half, u + (q & 1) * half,
                                  -clev, -1)
    return K, size, nc, t2, evals, status, 0


def _level_plan(levels: int, group_from: int) -> list[tuple[int, int]]:
    """Per cell level 0..levels: (box side, block shift) of its bound.

    Below ``group_from`` every sample is looked up on its own in the box-min of side ``2^l`` (the
    tightest bound; block shift 0). From ``group_from`` up, where the bound prunes little and a
    full pass over the samples is the cost, samples are grouped in aligned blocks of side
    ``2^(l-1)`` (per orientation plane), each looked up once (weighted by its count) in the
    box-min of side ``2^l + 2^(l-1) - 1``: still a valid bound, at up to 2^(l-1) times fewer
    lookups.
    """
    plan = []
    for lev in range(levels + 1):
        if lev >= max(2, group_from):
            plan.append(((1 << lev) + (1 << (lev - 1)) - 1, lev - 1))
        else:
            plan.append((1 << lev, 0))
    return plan


def _level_sets(s: np.ndarray, plan) -> _PointSets:
    """Set 0: the samples; then one weighted block set per grouped level of ``plan``."""
    sets = [(s[:, 0], s[:, 1], s[:, 2], np.ones(len(s), np.int64))]
    for _, bl in plan:
        if not bl:
            continue
        b = (s[:, :2] >> bl) << bl  # floor to the block corner (arithmetic shift: negatives too)
        lo = b.min(axis=0)
        span = int((b[:, 0].max() - lo[0]) >> bl) + 1
        rows = int((b[:, 1].max() - lo[1]) >> bl) + 1
        key = ((s[:, 2] * rows + ((b[:, 1] - lo[1]) >> bl)) * span + ((b[:, 0] - lo[0]) >> bl))
        uk, cnt = np.unique(key, return_counts=True)
        cell = uk % (rows * span)
        sets.append((((cell % span) << bl) + lo[0], ((cell // span) << bl) + lo[1],
                     uk // (rows * span), cnt))
    return _PointSets.build(sets)


def _top_level(cap: float) -> int:
    """Highest pyramid level worth scoring: boxes up to ~2 caps wide."""
    return int(math.ceil(math.log2(max(2.0, cap)))) + 1


def _levels_for(win: SearchWindow) -> int:
    side = max(win.nu, win.nv)
    return max(0, int(math.ceil(math.log2(side)))) if side > 1 else 0


def search_bnb(
    df: DistanceField,
    samples: np.ndarray,
    win: SearchWindow,
    k: int,
    *,
    seeds: np.ndarray | None = None,
    margin: float = 2.0,
    basin_radius: float = 8.0,
    max_candidates: int = 3,
    max_evaluations: int = 2_000_000,
    group_from: int = 4,
    max_work: float = 4e9,
    top_level: int | None = None,
    max_regrades: int = 0,
    first_assume: int = 1,
    rebuild_slack: int = 3,
    witnesses: bool = True,
):
    """Exact best-first branch and bound over the window's integer offsets (numba kernel).

    Parameters
    ----------
    df : DistanceField
    samples : (S, 2) or (S, 3) int
        Integer sample positions (projection frame), optionally with orientation planes.
    win : SearchWindow
    k : int
        Rank of the partial Hausdorff distance.
    seeds : (M, 2) int, optional
        Offsets scored first; the best one bounds the pruning threshold.
    margin : float
        Runner-up basins are searched up to this many px above the optimum.
    basin_radius : float
        Offsets within this distance of a found candidate are its basin.
    max_candidates : int
    max_evaluations : int
        Work bound; when reached the search stops with ``exact = False``.
    max_work : float
        Second work bound on evaluations times samples (each evaluation visits at most all
        samples), so the worst case stays bounded however large the model.
    group_from : int
        Cell level from which samples are grouped in blocks for cheaper, looser bounds.
    top_level : int, optional
        Highest cell level scored (default from the cap: :func:`_top_level`); larger cells
        inherit their parent's bound.
    max_regrades : int
        After the optimum is found, how many times the search may ask for codes graded above
        the smallest bound left (for an earlier stop at ``max_candidates``); 0 measured best.
    first_assume : int
        The first assumed squared optimum (see Notes).
    rebuild_slack : int
        Keep the codes after the optimum is found when their pruning threshold is at most this
        much (squared px) above the optimum's.
    witnesses : bool
        Lower the runner-up phase's pruning threshold as soon as scored leaves prove the basins
        still to be found are below it (see Notes); False keeps the optimum's margin throughout
        (same result, for comparison).

    Returns
    -------
    cands : (C, 4) int64
        ``(u, v, h2, T)`` of each basin's best offset, in the total order of the objective.
    evaluations : int
    exact : bool

    Notes
    -----
    Bounds come from thermometer codes (:class:`_Codes`): one code per pixel and box size holds,
    for every orientation plane, which of two thresholds the box-min exceeds: the pruning
    threshold, and one grading the bound for the best-first order. An exact byte per plane and
    box would be ``P`` times the memory: with four planes the box-min pyramid no longer fits the
    cache and every lookup costs several times more (measured: 3-4x), which eats the pruning
    that orientation buys. Leaves are scored exactly.

    The search runs in stretches (:func:`_bnb_run`): under an assumed optimum ``h2* <= H``
    (first ``first_assume``), pruning at the margin above ``H`` (cells pruned go back to the
    heap with the key ``(t2 + 1, 0)`` and are re-bounded when they come on top);
    then, once the optimum is known, at its margin (new codes unless the threshold only dropped
    by ``rebuild_slack`` or less). Bounds are never discarded unless provably above the final
    threshold, so the result is exact whatever the assumptions.

    The runner-up basins (phase 2) are pruned at the optimum's margin at first. The leaves it
    scores outside the basins found are *witnesses*: once ``r`` of them (the basins still to be
    found) lie outside every found basin and more than twice the basin radius apart, each basin
    to come scores at most the ``r``-th of them (a basin's disc holds at most one; the others
    stay eligible), so the search switches to codes pruning there (:func:`_witness_bound`).
    On periodic layouts the runner-ups sit well inside the margin (``h2 = 5`` or ``8`` against
    the threshold ``9``), and pruning at them instead of at the margin spares the cells between
    (bench_match 5003: ~20 % less search time, 5007 ~15 %). The candidates stay the same: only offsets
    that cannot be one of them are pruned. Weak spot: when the optimum is
    at the cap (no offset matches within ``cap`` at the rank) nothing can be pruned and the
    order rests on the tie-break, whose class-code bound is weak: the search then visits up to
    the whole window (bounded by ``max_evaluations`` / ``max_work``).
    """
    s = _as_samples(samples, df.planes)
    if not 1 <= k <= len(s):
        raise ParameterError(f"k must be in 1..{len(s)}, got {k}")
    cap2 = df.cap2
    P = df.planes
    nb, cdtype = _code_bits(P)
    levels = _levels_for(win)
    if top_level is None:
        # Boxes much wider than the cap bound nothing (an edge in nearly every box) but cost
        # code planes; in a wide window (no guess) the coarse levels prune the offsets where
        # the model leaves the tile.
        top_level = _top_level(df.cap) + 1 if levels > 8 else 3
    top = min(levels, int(top_level))
    plan = _level_plan(top, group_from)
    sizes = np.asarray(_sizes_with_steps([z for z, _ in plan]), np.int64)
    index = {int(z): j for j, z in enumerate(sizes)}
    LK = np.array([index[z] for z, _ in plan], np.int64)
    SIDE = np.array([z for z, _ in plan], np.int64)
    GSET = np.zeros(len(plan), np.int64)
    GSET[[i for i, (_, bl) in enumerate(plan) if bl]] = 1 + np.arange(sum(1 for p in plan if p[1]))
    ps = _level_sets(s, plan)
    # The code frame: where a lookup can land (samples + window + box, margins), in the padded
    # tile's coordinates -- for a small model much less than the tile, so codes build faster.
    my, mx = _code_margins(sizes)
    hp, wp = df.d2.shape[1:]
    fy = max(int(s[:, 1].min()) + win.vmin + df.pad, 0) - my
    fx = max(int(s[:, 0].min()) + win.umin + df.pad, 0) - mx
    fy1 = min(int(s[:, 1].max()) + win.vmin + win.nv - 1 + df.pad, hp - 1) + 1 + my
    fx1 = min(int(s[:, 0].max()) + win.umin + win.nu - 1 + df.pad, wp - 1) + 1 + mx
    frame = (fy, fx, max(1, fy1 - fy), max(1, fx1 - fx))
    wc = frame[3]
    my, mx = -fy, -fx  # frame index = (y + my) * wc + (x + mx) for padded-tile (x, y)
    # a point's code index and its plane's bit offset in one word (one load in the inner loop)
    PIP = ps.flat(wc) * 16 + ps.PP.astype(np.int64) * nb
    if seeds is None or len(seeds) == 0:
        seeds = np.array([[win.umin + win.nu // 2, win.vmin + win.nv // 2]])
    seeds = np.asarray(seeds, np.int64).reshape(-1, 2)
    ok = win.contains(seeds[:, 0], seeds[:, 1])
    if not ok.any():
        seeds = win.offsets()[:1] if win.radius is not None else np.array(
            [[win.umin + win.nu // 2, win.vmin + win.nv // 2]])
    else:
        seeds = seeds[ok]
    use_disc = win.radius is not None
    r2 = float(win.radius) ** 2 if use_disc else 0.0
    max_evaluations = int(max(8, min(max_evaluations, max_work / max(1, len(s)))))
    n = len(s)
    blk = (ps.PX, ps.PY, ps.PP, ps.SP, int(ps.nstrips[0]), int(ps.xmin[0]))
    if levels == 0:  # a single offset
        h2s, tts = _exact_list(df.d2, *blk, n, np.array([win.umin]), np.array([win.vmin]),
                               df.pad, cap2, int(k))
        search_bnb.last_per_level = np.zeros(1, np.int64)
        search_bnb.last_codes = 0
        return np.array([[win.umin, win.vmin, h2s[0], tts[0]]], np.int64), 1, True
    # Incumbent from the seeds (exact scores).
    h2s, tts = _exact_list(df.d2, *blk, n, seeds[:, 0].copy(), seeds[:, 1].copy(), df.pad, cap2,
                           int(k))
    b = int(np.lexsort((tts, h2s))[0])
    inc = np.array([h2s[b], tts[b], seeds[b, 0], seeds[b, 1]], np.int64)
    evals = len(seeds)
    per_level = np.zeros(levels + 1, np.int64)
    K = np.empty((1024, 6), np.int64)
    size = 0
    cands = np.zeros((int(max_candidates), 4), np.int64)
    nc = 0
    # witness list of phase 2: the best leaves outside the basins found, (u, v, h2, T); its
    # state [length, on, re-bound the top level's old cells, switch limit, cells left to switch]
    W = np.zeros((32, 4), np.int64)
    wst = np.array([0, int(bool(witnesses)), 1, -1, WITNESS_MIN_CELLS], np.int64)
    rho2 = float(basin_radius) ** 2
    common = (levels, top, LK, SIDE, GSET, PIP, ps.PX, ps.PY, ps.PP, ps.PW, ps.PWC, ps.SP,
              ps.sp0, ps.nstrips, ps.xmin, n, df.pad, my, mx, cap2, int(k))
    geo = (win.umin, win.vmin, win.nu, win.nv, use_disc, float(win.gu), float(win.gv), r2,
           float(margin), rho2)
    no_grade = np.iinfo(np.int64).max
    n_codes = 0
    rep = _representable(cap2)
    buf: list = []

    def grading(start, step=0.0):
        """The ``nb - 1`` representable squared distances from ``start`` on (grading taus); with
        ``step`` the first is the largest not beyond ``(sqrt(start) + step)^2`` (fewer rounds)."""
        g = rep[rep >= start][: max(1, nb - 1)]
        if step > 0 and len(g):
            far = rep[rep <= (math.sqrt(start) + step) ** 2]
            g = np.maximum(g, far[-1] if len(far) else g[0])
        return g if len(g) else rep[-1:]

    def build(grade, t2):
        nonlocal n_codes
        n_codes += 1
        if nb >= 2:
            # a grading threshold at or above the pruning one would grade nothing: just below it
            below = rep[rep < t2]
            grade = np.minimum(grade, below[-1] if len(below) else 0)
            taus = np.concatenate([grade, [t2]])
        else:
            taus = np.array([t2])
        codes = _codes(df.d2, sizes, taus, cap2, cdtype, out=buf[0] if buf else None,
                       frame=frame)
        if not buf:
            buf.append(codes.C)  # reused: fresh pages cost more than the build itself
        limit = int(taus[-2]) + 1 if nb >= 2 else no_grade
        return codes, limit

    def switch_limit(t2):
        """Witnesses switch the codes for any representable threshold below ``t2`` (bench_match
        5007: 8 against 9 spares ~12 % of the search; when the switch comes late, as on 5013,
        it costs about one set of codes)."""
        below = rep[rep < t2]
        return int(below[-1]) if len(below) else -1

    def run(codes, gen, limit, assume, t2):
        nonlocal K, size, nc, evals
        K, size, nc, t2, evals, status, top_h2 = _bnb_run(
            codes.C, df.d2, *common, codes.LB, codes.cls_out, gen, limit, assume, *geo, K, size,
            cands, nc, inc, t2, evals, max_evaluations, per_level, W, wst)
        return t2, status, top_h2

    # Phase 1, the optimum: best-first under the assumption h2* <= H (the last grading
    # threshold), pruning at the margin above H: nothing a later phase needs is lost if the
    # assumption holds, and the search knows it failed as soon as the smallest key left exceeds
    # H; it then restarts with the next grading (the small values first: a good match has
    # h* of a pixel or two). No incumbent is needed for the pruning to bite from the start.
    start, gen, step = int(first_assume), 0, 0.0
    while True:
        grade = grading(start, step)
        assume = int(grade[-1]) if nb >= 2 else cap2 + 1
        if assume < start:  # nothing representable left below the cap: no assumption
            assume = cap2 + 1
        t2 = min(_thr2(assume, margin, cap2), _thr2(int(inc[0]), margin, cap2))
        codes, _ = build(grade, t2)
        t2, status, top_h2 = run(codes, gen, no_grade, assume, t2)
        if status != 4:
            break
        start = int(top_h2)
        gen += 1  # the cells in the heap are re-bounded lazily, the deferred ones first
        # h2* >= start: assume up to half a margin more (cells phase 2 visits), but after the
        # first failure only the next representable value (the common h2* = 2 then costs one
        # set of codes less)
        step = 0.5 * margin if gen > 1 else 0.0
    # Phase 2, the runner-up basins: prune at the optimum's margin, grade above the optimum;
    # re-grade from the smallest key left when the codes no longer tell the cells on top apart.
    regrades = 0
    t2_wit = cap2 + 1  # pruning threshold proven by witnesses (status 5)
    switches: list = []
    if status == 3 and witnesses and nc < len(cands):
        # the leaves phase 1 scored are the first witnesses
        L = K[:size]
        L = L[(L[:, 4] == 0) & (L[:, 5] >= 0)]
        L = L[((L[:, 3] - cands[0, 0]) ** 2 + (L[:, 2] - cands[0, 1]) ** 2) > rho2]
        wst[3] = switch_limit(_thr2(int(cands[0, 2]), margin, cap2))
        L = L[L[:, 0] <= wst[3]]
        for row in L[np.lexsort((L[:, 1], L[:, 0]))][: len(W)]:
            wst[0] = _witness_add(W, wst[0], row[3], row[2], row[0], row[1], cands, nc, rho2)
        w = int(_witness_bound(W, wst[0], cands, nc, rho2, len(cands) - nc))
        if 0 <= w <= wst[3]:
            status, top_h2 = 5, w
    while status in (3, 5):
        if status == 5:
            # every basin still to be found scores at most top_h2: prune there; the cells of
            # the top level bounded with the old codes are split at once: most survive a
            # re-bound there (box-8 bounds are weak on dense tiles), which then only adds a
            # pass (bench_match 5003, threshold 5 known from the start: 37 -> 29 ms; about even
            # when the switch comes late)
            t2_wit = int(top_h2)
            switches.append((t2_wit, int(evals)))
            gen += 1
            below = rep[rep < t2_wit]
            codes, _ = build(below[-1:] if len(below) else rep[:1], t2_wit)
            wst[2] = 0
            wst[3] = switch_limit(t2_wit)
            t2, status, top_h2 = run(codes, gen, no_grade, cap2 + 1, t2_wit)
            continue
        h1 = int(cands[0, 2])
        t2 = min(_thr2(h1, margin, cap2), t2_wit)
        grade = grading(max(h1, int(top_h2)))
        if not np.array_equal(codes.taus, np.minimum(np.append(grade, t2), t2)) and (
                regrades > 0 or codes.taus[-1] > t2 + rebuild_slack):
            gen += 1  # cells bounded so far are re-bounded lazily
            codes, limit = build(grade, t2)
        limit = int(codes.taus[-2]) + 1 if regrades < max_regrades and nb >= 2 else no_grade
        if limit <= top_h2:
            limit = no_grade
        regrades += 1
        t2, status, top_h2 = run(codes, gen, limit, cap2 + 1, t2)
    exact = status != 2
    if nc == 0:
        cands[0] = [inc[2], inc[3], inc[0], inc[1]]
        nc = 1
    search_bnb.last_per_level = per_level  # diagnostics: cells scored per level
    search_bnb.last_codes = n_codes
    search_bnb.last_switches = switches  # (witnessed threshold, evaluations so far)
    return cands[:nc].copy(), int(evals), bool(exact)


def search_exhaustive(
    df: DistanceField,
    samples: np.ndarray,
    win: SearchWindow,
    k: int,
    *,
    margin: float = 2.0,
    basin_radius: float = 8.0,
    max_candidates: int = 3,
):
    """Plain reference of :func:`search_bnb`: score every offset (numpy), same total order.

    Returns ``(cands (C, 4), scores)`` where ``scores`` is ``(offsets (N, 2), h2 (N,), T (N,))``.
    """
    offs = win.offsets()
    h2, tt = score_offsets_reference(df, samples, offs, k)
    order = np.lexsort((offs[:, 0], offs[:, 1], tt, h2))
    rho2 = basin_radius ** 2
    cands: list[tuple[int, int, int, int]] = []
    t2 = None
    for i in order:  # greedy basin selection in the objective's order (stops after a few)
        if t2 is not None and h2[i] > t2:
            break
        u, v = int(offs[i, 0]), int(offs[i, 1])
        if any((u - c[0]) ** 2 + (v - c[1]) ** 2 <= rho2 for c in cands):
            continue
        cands.append((u, v, int(h2[i]), int(tt[i])))
        if len(cands) == 1:
            t2 = _thr2(int(h2[i]), margin, df.cap2)
        if len(cands) >= max_candidates:
            break
    return np.array(cands, np.int64).reshape(-1, 4), (offs, h2, tt)


# =============================================================================================
# 2. Cursory matching with parallelograms
# =============================================================================================

def _quad_descriptors(q: np.ndarray):
    """Side lengths (a, b), side directions mod pi (ta, tb) and centroids of quads (N, 4, 2)."""
    e = np.roll(q, -1, axis=1) - q  # e0..e3
    da = 0.5 * (e[:, 0] - e[:, 2])
    db = 0.5 * (e[:, 1] - e[:, 3])
    a = 0.5 * (np.linalg.norm(e[:, 0], axis=1) + np.linalg.norm(e[:, 2], axis=1))
    b = 0.5 * (np.linalg.norm(e[:, 1], axis=1) + np.linalg.norm(e[:, 3], axis=1))
    ta = np.mod(np.arctan2(da[:, 1], da[:, 0]), np.pi)
    tb = np.mod(np.arctan2(db[:, 1], db[:, 0]), np.pi)
    return a, b, ta, tb, q.mean(axis=1)


def _dtheta(t1, t2):
    d = np.abs(t1 - t2) % np.pi
    return np.minimum(d, np.pi - d)


def cursory_offsets(
    parallelograms: np.ndarray,
    quads: np.ndarray,
    win: SearchWindow,
    params: MatchParams = MatchParams(),
    *,
    max_pairs: int = 2_000_000,
) -> np.ndarray:
    """Offset seeds from image parallelograms matched to projected model quads.

    Every pair (image parallelogram, model quad) whose side lengths agree within
    ``match_cursory_side_tol`` and side directions within ``match_cursory_angle_tol_deg`` (in
    either side correspondence) votes for the offset ``centroid(image) - centroid(model)``,
    weighted by the smaller of its two agreements (the paper's min rule for "and"). Votes are
    binned at ``match_cursory_bin_px`` over the window, smoothed, and the strongest local maxima
    are returned.

    Parameters
    ----------
    parallelograms : (P, 4, 2)
        Image parallelograms (tile frame).
    quads : (Q, 4, 2)
        Visible model quads in the projection frame (:attr:`ModelEdges.quads`).
    win : SearchWindow
    params : MatchParams

    Returns
    -------
    (M, 2) int64
        Seed offsets, strongest first (possibly empty).
    """
    par = np.asarray(parallelograms, float).reshape(-1, 4, 2)
    if len(par) == 0 or len(quads) == 0:
        return np.zeros((0, 2), np.int64)
    # Bound the pair count: keep the largest shapes (they carry the most evidence).
    if len(par) * len(quads) > max_pairs:
        keep = max(1, int(max_pairs // max(1, len(quads))))
        ar = np.abs(np.cross(par[:, 1] - par[:, 0], par[:, 3] - par[:, 0]))
        par = par[np.argsort(-ar)[:keep]]
    ia, ib, ita, itb, ic = _quad_descriptors(par)
    ma, mb, mta, mtb, mc = _quad_descriptors(np.asarray(quads, float))
    tol, atol = params.match_cursory_side_tol, math.radians(params.match_cursory_angle_tol_deg)

    def agreement(a1, b1, t1, s1, a2, b2, t2, s2):
        side = np.maximum(np.abs(a1 - a2) / np.maximum(np.maximum(a1, a2), 1e-9),
                          np.abs(b1 - b2) / np.maximum(np.maximum(b1, b2), 1e-9))
        ang = np.maximum(_dtheta(t1, t2), _dtheta(s1, s2))
        return np.minimum(1 - side / tol, 1 - ang / atol)

    # Cheap prefilter on the (P, Q) grid: the longer and the shorter sides must agree.
    ilong, ishort = np.maximum(ia, ib), np.minimum(ia, ib)
    mlong, mshort = np.maximum(ma, mb), np.minimum(ma, mb)
    pre = (np.abs(ilong[:, None] - mlong[None]) <= tol * np.maximum(ilong[:, None], mlong[None])) \
        & (np.abs(ishort[:, None] - mshort[None]) <= tol * np.maximum(ishort[:, None], mshort[None]))
    pi, qi = np.nonzero(pre)
    if len(pi) == 0:
        return np.zeros((0, 2), np.int64)
    w = np.maximum(
        agreement(ia[pi], ib[pi], ita[pi], itb[pi], ma[qi], mb[qi], mta[qi], mtb[qi]),
        agreement(ia[pi], ib[pi], ita[pi], itb[pi], mb[qi], ma[qi], mtb[qi], mta[qi]))
    ok = w > 0
    pi, qi, wt = pi[ok], qi[ok], w[ok]
    if len(pi) == 0:
        return np.zeros((0, 2), np.int64)
    off = ic[pi] - mc[qi]
    ok = win.contains(np.rint(off[:, 0]), np.rint(off[:, 1]))
    off, wt = off[ok], wt[ok]
    if len(off) == 0:
        return np.zeros((0, 2), np.int64)
    bs = params.match_cursory_bin_px
    nbx = int(math.ceil(win.nu / bs)) + 1
    nby = int(math.ceil(win.nv / bs)) + 1
    bx = np.clip(((off[:, 0] - win.umin) / bs).astype(np.int64), 0, nbx - 1)
    by = np.clip(((off[:, 1] - win.vmin) / bs).astype(np.int64), 0, nby - 1)
    hist = np.bincount(by * nbx + bx, weights=wt, minlength=nbx * nby).reshape(nby, nbx)
    hist = cv2.GaussianBlur(hist.astype(np.float32), (0, 0), 1.0)
    peak = (hist >= cv2.dilate(hist, np.ones((3, 3), np.uint8))) & (hist > 1e-6)
    py, px = np.nonzero(peak)
    order = np.argsort(-hist[py, px], kind="stable")[: params.match_cursory_peaks]
    su = win.umin + (px[order] + 0.5) * bs
    sv = win.vmin + (py[order] + 0.5) * bs
    return np.column_stack([np.rint(su), np.rint(sv)]).astype(np.int64)


# =============================================================================================
# 4. Sub-pixel refinement
# =============================================================================================

@numba.njit(cache=True, nogil=True)
def _surrogate_kernel(d2, table, cap, px, py, pp, ou, ov, kk, mean, kth):
    """Trimmed mean of the kk smallest and the kk-th smallest bilinear DT value, per offset.

    ``table[v]`` is the distance of the squared distance ``v`` (exact: ``v`` is an integer).
    The kk smallest are selected by a histogram of the values (they lie in ``[0, cap]``): the
    bins below the one holding the kk-th value are summed whole, only that bin is partitioned
    -- the same values as ``np.partition`` over all of them (only the summation order differs),
    at a fraction of its cost (the refinement scores 35 offsets of ~20-30k samples).
    """
    hp = d2.shape[1]
    wp = d2.shape[2]
    Df = d2.ravel()
    plane = hp * wp
    n = px.shape[0]
    kk = min(kk, n)
    NB = 2048
    scale = NB / cap if cap > 0 else 0.0
    vals = np.empty(n, np.float64)
    hist = np.zeros(NB + 1, np.int64)
    sums = np.zeros(NB + 1, np.float64)
    buf = np.empty(n, np.float64)
    for j in range(ou.shape[0]):
        hist[:] = 0
        sums[:] = 0.0
        for i in range(n):
            x = px[i] + ou[j]
            y = py[i] + ov[j]
            x0 = int(np.floor(x))
            y0 = int(np.floor(y))
            fx = x - x0
            fy = y - y0
            if x0 >= 0 and y0 >= 0 and x0 + 1 < wp and y0 + 1 < hp:
                f = pp[i] * plane + y0 * wp + x0
                v00 = table[Df[f]]
                v10 = table[Df[f + 1]]
                v01 = table[Df[f + wp]]
                v11 = table[Df[f + wp + 1]]
            else:
                p = pp[i]
                v00 = table[d2[p, y0, x0]] if 0 <= x0 < wp and 0 <= y0 < hp else cap
                v10 = table[d2[p, y0, x0 + 1]] if 0 <= x0 + 1 < wp and 0 <= y0 < hp else cap
                v01 = table[d2[p, y0 + 1, x0]] if 0 <= x0 < wp and 0 <= y0 + 1 < hp else cap
                v11 = (table[d2[p, y0 + 1, x0 + 1]] if 0 <= x0 + 1 < wp and 0 <= y0 + 1 < hp
                       else cap)
            # the weights and their order as in the plain reference
            acc = 0.0
            acc += (1.0 - fx) * (1.0 - fy) * v00
            acc += fx * (1.0 - fy) * v10
            acc += (1.0 - fx) * fy * v01
            acc += fx * fy * v11
            vals[i] = acc
            b = int(acc * scale)
            b = b if b < NB else NB
            b = b if b > 0 else 0
            hist[b] += 1
            sums[b] += acc
        c = 0
        tot = 0.0
        bs = 0
        for bb in range(NB + 1):
            if c + hist[bb] >= kk:
                bs = bb
                break
            c += hist[bb]
            tot += sums[bb]
        m = 0
        for i in range(n):
            b = int(vals[i] * scale)
            b = b if b < NB else NB
            b = b if b > 0 else 0
            if b == bs:
                buf[m] = vals[i]
                m += 1
        r = kk - c  # 1 <= r <= m
        part = np.partition(buf[:m], r - 1)
        for i in range(r):
            tot += part[i]
        mean[j] = tot / kk
        kth[j] = part[r - 1]


def _pts_planes(pts):
    pts = np.asarray(pts, float)
    if pts.shape[1] == 3:
        return pts[:, :2], pts[:, 2].astype(np.int64)
    return pts, np.zeros(len(pts), np.int64)


def _surrogate(df, pts, offsets, kk):
    """Trimmed mean and kk-th smallest of the capped bilinear DT at ``pts + offset``.

    ``pts`` (S, 2) sub-pixel positions, or (S, 3) with each point's orientation plane.
    """
    xy, pl = _pts_planes(pts)
    offsets = np.asarray(offsets, float).reshape(-1, 2)
    mean = np.empty(len(offsets))
    kth = np.empty(len(offsets))
    _surrogate_kernel(df.d2, df.sqrt_table().astype(np.float64), float(df.cap), xy[:, 0] + df.pad,
                      xy[:, 1] + df.pad, pl, offsets[:, 0].copy(), offsets[:, 1].copy(), int(kk),
                      mean, kth)
    return mean, kth


def _surrogate_reference(df, pts, offsets, kk):
    """Plain numpy twin of :func:`_surrogate` (for tests)."""
    xy, pl = _pts_planes(pts)
    d = df.d
    _, hp, wp = d.shape
    out_m, out_k = [], []
    for ou, ov in np.asarray(offsets, float).reshape(-1, 2):
        x, y = xy[:, 0] + ou + df.pad, xy[:, 1] + ov + df.pad
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        acc = np.zeros(len(xy))
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            xi, yi = x0 + dx, y0 + dy
            w = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
            inb = (xi >= 0) & (yi >= 0) & (xi < wp) & (yi < hp)
            v = np.full(len(xy), float(df.cap))
            v[inb] = d[pl[inb], yi[inb], xi[inb]]
            acc += w * v
        part = np.sort(acc)[:kk]
        out_m.append(part.mean())
        out_k.append(part[-1])
    return np.array(out_m), np.array(out_k)


def refine_subpixel(
    df: DistanceField, pts: np.ndarray, center: tuple[float, float], kk: int
) -> tuple[float, float, float]:
    """Sub-pixel offset near an integer optimum: quadratic fit of a smooth surrogate.

    The surrogate is the trimmed mean (the ``kk`` smallest) of bilinearly interpolated DT values
    of the sub-pixel samples ``pts``; it is evaluated on a 5 x 5 grid at 0.5 px around ``center``,
    fitted by a quadratic whose minimum (kept on the grid) is the first estimate, then once more
    on a 3 x 3 grid at 0.25 px around it.

    Returns
    -------
    (u0, v0, distance_px)
        ``distance_px`` is the kk-th smallest bilinear DT value at the refined offset.
    """
    cu, cv = float(center[0]), float(center[1])
    for step, half in ((0.5, 2), (0.25, 1)):
        g = np.arange(-half, half + 1, dtype=float)
        gx, gy = np.meshgrid(g, g)
        gx, gy = gx.ravel(), gy.ravel()
        A = np.column_stack([np.ones_like(gx), gx, gy, gx * gx, gx * gy, gy * gy])
        offs = np.column_stack([cu + step * gx, cv + step * gy])
        f, _ = _surrogate(df, pts, offs, kk)
        coef, *_ = np.linalg.lstsq(A, f.astype(np.float64), rcond=None)
        _, b, c, d, e, ff = coef
        H = np.array([[2 * d, e], [e, 2 * ff]])
        best = int(np.argmin(f))
        dx, dy = gx[best], gy[best]
        if np.linalg.det(H) > 1e-12 and H[0, 0] > 0:
            sol = -np.linalg.solve(H, [b, c])
            if np.all(np.abs(sol) <= half):
                dx, dy = sol
        cu, cv = cu + step * dx, cv + step * dy
    _, kth = _surrogate(df, pts, np.array([[cu, cv]]), kk)
    return cu, cv, float(kth[0])


# =============================================================================================
# The whole match
# =============================================================================================

def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


@dataclass(frozen=True)
class _Prepared:
    """The search problem of a match: model edges, samples, window, rank (see match_edges)."""

    me: ModelEdges
    uv: np.ndarray  # (S, 3): sub-pixel samples (projection frame) that can reach the tile, plane
    splane: np.ndarray
    win: SearchWindow
    samples: np.ndarray  # (N, 3) int: deduplicated integer samples with planes
    k: int
    n_view: int
    edges_used: int


def _prepare(tile_shape, model, camera, has_guess, radius, params, with_quads,
             valid=None) -> _Prepared:
    """Model-edge samples that can come into view, the search window and the rank k (of the
    samples that can fall on the tile, on pixels holding data when ``valid`` is given)."""
    hgt, wid = tile_shape
    pad = int(math.ceil(params.match_max_distance_px)) + 1
    region = None
    if has_guess:
        gu, gv = camera.u0, camera.v0
        region = (-pad - (gu + radius) - 1, -pad - (gv + radius) - 1,
                  wid - 1 + pad - (gu - radius) + 1, hgt - 1 + pad - (gv - radius) + 1)
    me = model_edge_samples(model, camera, params, region=region, with_quads=with_quads)
    vis = me.visible
    uv = me.uv[vis]
    if len(uv) < params.match_min_samples:
        raise NoMatchError(
            f"only {len(uv)} visible model-edge samples could come into view "
            f"(at least {params.match_min_samples} needed): the model does not project onto the "
            "tile within the search window")
    si = np.rint(uv).astype(np.int64)
    win = search_window(si, (hgt, wid), guess=(camera.u0, camera.v0) if has_guess else None,
                        radius=radius)
    # Keep only samples that can enter the padded tile for some offset of the window; the others
    # are at the cap for every offset.
    reach = ((si[:, 0] + win.umin + win.nu - 1 >= -pad) & (si[:, 0] + win.umin <= wid - 1 + pad)
             & (si[:, 1] + win.vmin + win.nv - 1 >= -pad) & (si[:, 1] + win.vmin <= hgt - 1 + pad))
    uv, si, sedge = uv[reach], si[reach], me.edge[vis][reach]
    # Orientation plane of each sample: the one nearest to its projected edge's direction.
    planes = int(params.match_orientation_planes)
    splane = plane_of_direction(me.angle, planes)[sedge]
    # Deduplicate integer positions per plane (overlapping edges, shared endpoints); raster
    # order keeps the DT lookups cache-friendly.
    lo = si.min(axis=0)
    span = si.max(axis=0) - lo + 1
    npix = int(span[0]) * int(span[1])
    keys = np.unique(splane * npix + (si[:, 1] - lo[1]) * span[0] + (si[:, 0] - lo[0]))
    pix = keys % npix
    samples = np.column_stack([pix % span[0] + lo[0], pix // span[0] + lo[1],
                               keys // npix]).astype(np.int64)
    samples = samples[np.lexsort((samples[:, 0], samples[:, 1]))]
    if len(samples) > params.match_max_samples:
        samples = samples[np.linspace(0, len(samples) - 1, params.match_max_samples).astype(np.int64)]
    n_view = _view_count(samples, (hgt, wid), win, valid)
    if n_view < params.match_min_samples:
        raise NoMatchError(
            f"at most {n_view} visible model-edge samples fall inside the tile over the search "
            f"window (at least {params.match_min_samples} needed)")
    k = max(1, min(len(samples), int(math.ceil(params.match_rank_fraction * n_view))))
    return _Prepared(me, np.column_stack([uv, splane]), splane, win, samples, k, n_view,
                     int(len(np.unique(sedge))))


def match_problem(
    edge_mask: np.ndarray,
    model: CityModel,
    camera: SimpleCamera,
    *,
    has_guess: bool,
    search_radius_px: float | None,
    params: MatchParams = MatchParams(),
    gradients: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[DistanceField, np.ndarray, SearchWindow, int]:
    """The exact search problem :func:`match_edges` solves: ``(df, samples, window, k)``.

    For benchmarks and tests of :func:`search_bnb` on the very inputs of a match (the guess, if
    any, is the seed :func:`match_edges` scores first: ``round(camera.u0), round(camera.v0)``).
    """
    mask = np.asarray(edge_mask, bool)
    radius = (DEFAULT_SEARCH_RADIUS_PX if search_radius_px is None else float(search_radius_px)
              ) if has_guess else None
    pr = _prepare(mask.shape, model, camera, has_guess, radius, params, False)
    df = distance_field(mask, params.match_max_distance_px,
                        planes=int(params.match_orientation_planes), gradients=gradients,
                        tolerance_deg=params.match_orientation_tolerance_deg)
    return df, pr.samples, pr.win, pr.k


def match_edges(
    edge_mask: np.ndarray,
    model: CityModel,
    camera: SimpleCamera,
    *,
    has_guess: bool,
    search_radius_px: float | None,
    params: MatchParams = MatchParams(),
    parallelograms: np.ndarray | None = None,
    timings: dict | None = None,
    gradients: tuple[np.ndarray, np.ndarray] | None = None,
    valid: np.ndarray | None = None,
) -> MatchResult:
    """Find ``(u0, v0)`` matching the projected model edges to an image edge map.

    Parameters
    ----------
    edge_mask : (H, W) bool
        Image edges (e.g. :attr:`pipeline.edges.EdgeMap.mask`).
    model : CityModel
    camera : SimpleCamera
        Focal length and projection centre; with ``has_guess`` its ``u0, v0`` are the guess.
    has_guess : bool
        Search within ``search_radius_px`` of ``(camera.u0, camera.v0)``; otherwise every offset
        where the model projection overlaps the tile.
    search_radius_px : float or None
        Default 64 px (with a guess).
    params : MatchParams
    parallelograms : (P, 4, 2), optional
        Image parallelograms for the cursory step (used when ``match_use_parallelograms``).
    timings : dict, optional
        Receives stage times in ms (``model_edges``, ``distance``, ``cursory``, ``search``,
        ``refine``, ``match``).
    gradients : (gx, gy), optional
        Image gradients along x and y (e.g. :attr:`pipeline.edges.EdgeMap.gx`, ``gy``) giving
        the edge directions for the orientation planes; without them the directions are
        estimated from the edge map itself (:func:`edge_directions_from_mask`).
    valid : (H, W) bool, optional
        Pixels of the tile holding data (:func:`pipeline.imageio.valid_mask`): model edges
        over the others count as over the tile's outside (at the cap, and out of the rank k's
        count), since the image says nothing there.

    Returns
    -------
    MatchResult

    Raises
    ------
    NoMatchError
        (an :class:`~pipeline.errors.InputError`) when the edge map is empty or no model edge
        can come into view.
    ParameterError, CameraError
        On malformed inputs.
    """
    t_all = time.perf_counter()
    tm = timings if timings is not None else {}
    mask = np.asarray(edge_mask)
    if mask.ndim != 2 or mask.shape[0] < 1 or mask.shape[1] < 1:
        raise ParameterError(f"edge_mask must be a non-empty 2-D array, got shape {mask.shape}")
    mask = mask.astype(bool, copy=False)
    if not mask.any():
        raise NoMatchError("the image has no edges to match against (empty edge map)")
    if not isinstance(model, CityModel) or not model.faces:
        raise NoMatchError("the model has no faces to match")
    for name, val in (("u0", camera.u0), ("v0", camera.v0)):
        if not math.isfinite(val):
            raise CameraError(f"camera.{name} must be finite")
    if has_guess:
        radius = DEFAULT_SEARCH_RADIUS_PX if search_radius_px is None else float(search_radius_px)
        if not (0 <= radius <= MAX_SEARCH_RADIUS_PX) or not math.isfinite(radius):
            raise CameraError(f"search_radius_px must be in [0, {MAX_SEARCH_RADIUS_PX:g}], "
                              f"got {search_radius_px!r}")
    else:
        radius = None
    hgt, wid = mask.shape
    cap = params.match_max_distance_px
    pad = int(math.ceil(cap)) + 1

    # 1. model edges (projection frame), only the part that can come into view.
    t0 = time.perf_counter()
    use_para = bool(params.match_use_parallelograms and parallelograms is not None
                    and len(np.asarray(parallelograms)) > 0)
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != mask.shape:
            raise ParameterError(f"valid must have the edge map's shape {mask.shape}, "
                                 f"got {valid.shape}")
    pr = _prepare(mask.shape, model, camera, has_guess, radius, params, use_para, valid)
    me, uv, win, samples, k = pr.me, pr.uv, pr.win, pr.samples, pr.k
    edges_used = pr.edges_used
    planes = int(params.match_orientation_planes)
    tm["model_edges"] = _ms(t0)

    # 3a. distance transform (one per orientation plane)
    t0 = time.perf_counter()
    df = distance_field(mask, cap, planes=planes, gradients=gradients,
                        tolerance_deg=params.match_orientation_tolerance_deg, valid=valid)
    tm["distance"] = _ms(t0)

    # 2. cursory seeds
    t0 = time.perf_counter()
    seeds = []
    if has_guess:
        seeds.append([round(camera.u0), round(camera.v0)])
    if use_para:
        cs = cursory_offsets(np.asarray(parallelograms, float), me.quads, win, params)
        if len(cs):
            # Best exact score in each peak's bin neighbourhood: a tighter incumbent.
            r = int(math.ceil(params.match_cursory_bin_px))
            d = np.arange(-r, r + 1)
            du, dv = np.meshgrid(d, d)
            cand = (cs[:, None, :] + np.column_stack([du.ravel(), dv.ravel()])[None]).reshape(-1, 2)
            cand = cand[win.contains(cand[:, 0], cand[:, 1])]
            if len(cand):
                h2, tt = score_offsets(df, samples, cand, k)
                seeds.extend(cand[np.lexsort((tt, h2))[:4]].tolist())
    tm["cursory"] = _ms(t0)

    # 3b. exact search
    t0 = time.perf_counter()
    cands, evals, exact = search_bnb(
        df, samples, win, k, seeds=np.array(seeds, np.int64).reshape(-1, 2),
        margin=params.match_confidence_margin_px, basin_radius=params.match_basin_radius_px,
        max_candidates=max(2, params.match_candidates),
        max_evaluations=params.match_max_evaluations, max_work=params.match_max_work)
    tm["search"] = _ms(t0)

    # 4. sub-pixel refinement and confidence
    t0 = time.perf_counter()
    h = np.sqrt(cands[:, 2].astype(float))
    h1 = float(h[0])
    h2nd = float(h[1]) if len(h) > 1 else h1 + params.match_confidence_margin_px
    sep = np.clip((h2nd - h1) / params.match_confidence_margin_px, 0.0, 1.0)
    quality = np.clip(1.0 - h1 / cap, 0.0, 1.0)
    confidence = float(sep * quality) if exact or len(h) > 1 else float(0.5 * sep * quality)
    # Sub-pixel samples (not deduplicated) near the tile at the optimum, and the same rank
    # fraction of those inside it.
    ou, ov = float(cands[0, 0]), float(cands[0, 1])
    x, y = uv[:, 0] + ou, uv[:, 1] + ov
    near = (x >= -pad) & (x <= wid - 1 + pad) & (y >= -pad) & (y <= hgt - 1 + pad)
    inside = (x >= -0.5) & (x < wid - 0.5) & (y >= -0.5) & (y < hgt - 0.5)
    if valid is not None:  # inside the tile on data (no evidence elsewhere)
        inside[inside] = valid[np.floor(y[inside] + 0.5).astype(np.int64),
                               np.floor(x[inside] + 0.5).astype(np.int64)]
    inside = int(inside.sum())
    uv = uv[near]
    kk = max(1, min(len(uv), int(math.ceil(params.match_rank_fraction * inside))))
    # Only the optimum is refined: refining a runner-up can slide it down into the optimum's
    # basin; the others are reported at their exact grid optimum and grid distance.
    out = [(float(u), float(v), math.sqrt(float(hh2))) for u, v, hh2, _ in
           cands[: params.match_candidates]]
    if params.match_subpixel:
        out[0] = refine_subpixel(df, uv, out[0][:2], kk)
    tm["refine"] = _ms(t0)
    tm["match"] = _ms(t_all)
    return MatchResult(
        u0=out[0][0], v0=out[0][1], distance_px=out[0][2], confidence=confidence,
        candidates=out, buildings=len(model.buildings), faces=len(model.faces),
        edges_used=edges_used, exact=bool(exact), offsets_evaluated=int(evals))


def match_image(
    intensity: np.ndarray,
    model: CityModel,
    camera: SimpleCamera,
    *,
    has_guess: bool,
    search_radius_px: float | None,
    params: MatchParams = MatchParams(),
    edge_params=None,
    timings: dict | None = None,
    progress: Callable[[str, float], None] | None = None,
    feature_params: Sequence | None = None,
    valid: np.ndarray | None = None,
    nodata_margin_px: int = 3,
) -> MatchResult:
    """Detect edges (and, for the cursory step, parallelograms) in an image, then match.

    Parameters
    ----------
    intensity : (H, W) float
        Grey levels on a 0..255 scale.
    model, camera, has_guess, search_radius_px, params
        As in :func:`match_edges`.
    edge_params : pipeline.edges.EdgeParams, optional
    timings : dict, optional
        Receives ``edges`` (and ``lines``, ``shapes`` when the cursory step runs) plus the
        stages of :func:`match_edges`, in ms.
    progress : callable, optional
        ``progress(stage, fraction)`` for the job queue.
    feature_params : sequence, optional
        Instances of ``TrackingParams``, ``LineParams``, ``ShapeParams`` (any order) for the
        cursory step's line and parallelogram extraction; defaults otherwise.
    valid : (H, W) bool, optional
        Pixels holding data (:func:`pipeline.imageio.valid_mask`): edges within
        ``nodata_margin_px`` of the others are dropped (:func:`pipeline.edges.mask_edges`),
        so that the boundary of a no-data collar attracts no model edge, and the model's
        edges over no-data score as over the tile's outside (:func:`match_edges`).
    """
    from .edges import EdgeParams, detect_edges, mask_edges  # local: the matcher stands alone

    report = progress or (lambda stage, fraction: None)
    tm = timings if timings is not None else {}
    t_all = time.perf_counter()
    ep = edge_params if edge_params is not None else EdgeParams()
    # The matcher's own absolute thresholds (MatchParams.match_edge_*: stronger edges than
    # the feature extractor's), also for its cursory parallelograms.
    ep = dataclasses.replace(ep, edge_low=params.match_edge_low, edge_high=params.match_edge_high)
    report("edges", 0.0)
    t0 = time.perf_counter()
    em = detect_edges(intensity, ep)
    if valid is not None:
        em = mask_edges(em, valid, nodata_margin_px)
    tm["edges"] = _ms(t0)
    radius = search_radius_px if search_radius_px is not None else DEFAULT_SEARCH_RADIUS_PX
    para = None
    if params.match_use_parallelograms and (
            not has_guess or radius > params.match_cursory_min_radius_px):
        para = _parallelograms(intensity, ep, feature_params, tm, report, em)
    report("match", 0.6)
    res = match_edges(em.mask, model, camera, has_guess=has_guess,
                      search_radius_px=search_radius_px, params=params, parallelograms=para,
                      timings=tm, gradients=(em.gx, em.gy), valid=valid)
    tm["total"] = _ms(t_all)
    report("done", 1.0)
    return res


def _parallelograms(intensity, edge_params, feature_params, tm, report, edge_map=None):
    """Image parallelograms (P, 4, 2) from the line and shape extractor (reusing ``edge_map``)."""
    from .lines import detect_lines
    from .shapes import organise

    by_name = {type(p).__name__: p for p in (feature_params or [])}
    kw = {key: by_name[name] for key, name in (("tracking", "TrackingParams"), ("line", "LineParams"))
          if name in by_name}
    report("lines", 0.2)
    lt: dict = {}
    lines = detect_lines(intensity, edge_params, timings=lt, edge_map=edge_map, **kw)
    tm["lines"] = lt.get("edges", 0.0) + lt.get("lines", 0.0)
    report("shapes", 0.4)
    t0 = time.perf_counter()
    shape_kw = {"params": by_name["ShapeParams"]} if "ShapeParams" in by_name else {}
    shapes = organise(lines, image_shape=np.asarray(intensity).shape, **shape_kw)
    tm["shapes"] = _ms(t0)
    return np.asarray(shapes.parallelograms.vertices, float).reshape(-1, 4, 2)
