"""The whole feature extractor of paper sections II.A-C as one call.

tile -> intensity -> edges with phase -> tracked, direction-filtered chains -> local-Hough lines ->
fused lines -> corners, U-shapes, parallelograms.
"""
from __future__ import annotations

import gc
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from .imageio import ImageParams, Tile, intensity_image, valid_mask
from .edges import detect_edges, mask_edges
from .lines import LINE_PARAM_CLASSES, LineSegments, detect_lines
from .params import effective_params, parse_params
from .shapes import SHAPE_PARAM_CLASSES, Shapes, organise

#: ``Parallelograms.source`` codes as written in the JSON.
SOURCE_NAMES = ("closed", "complemented", "facade")

__all__ = ["FEATURE_PARAM_CLASSES", "FeatureResult", "parse_feature_params", "extract_features",
           "features_to_json", "features_to_geojson", "features_to_bytes"]

FEATURE_PARAM_CLASSES = (ImageParams, *LINE_PARAM_CLASSES, *SHAPE_PARAM_CLASSES)

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class FeatureResult:
    """Lines, corners and parallelograms of one tile, with the parameters and timings used."""

    lines: LineSegments
    shapes: Shapes
    params: dict[str, Any]
    timings_ms: dict[str, float] = field(default_factory=dict)


def parse_feature_params(data: Mapping[str, Any] | None) -> list[Any]:
    """Validate a flat ``params`` object against every stage of the extractor."""
    return parse_params(FEATURE_PARAM_CLASSES, data)


def extract_features(
    tile: Tile,
    params: Mapping[str, Any] | list[Any] | None = None,
    *,
    progress: Progress | None = None,
    valid: Any = "auto",
) -> FeatureResult:
    """Run the paper's line and parallelogram extractor on a tile.

    Parameters
    ----------
    tile : Tile
        A decoded tile (:func:`pipeline.imageio.load_image`).
    params : mapping or list, optional
        The flat ``params`` object, or the already parsed stage instances.
    progress : callable, optional
        ``progress(stage, fraction)``, called as stages complete.
    valid : (H, W) bool ndarray, None or "auto"
        The pixels holding data, if the caller already has :func:`pipeline.imageio.valid_mask`
        of this tile and params (None: every pixel); "auto" computes it.
    """
    inst = params if isinstance(params, list) else parse_feature_params(params)
    image_p, *rest = inst
    line_p = rest[: len(LINE_PARAM_CLASSES)]
    shape_p = rest[len(LINE_PARAM_CLASSES) :]
    report = progress or (lambda stage, fraction: None)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if isinstance(valid, str) and valid == "auto":
        valid = valid_mask(tile, image_p)  # None when every pixel holds data
    gray = intensity_image(tile, image_p, valid)
    timings["intensity"] = (time.perf_counter() - t0) * 1e3
    report("edges", 0.05)
    # One edge map serves the lines (II.A-B) and the shapes' edge-support evidence (II.C).
    t1 = time.perf_counter()
    edge_map = detect_edges(gray, line_p[0])
    if valid is not None:
        edge_map = mask_edges(edge_map, valid, image_p.nodata_margin_px)
    timings["edges"] = (time.perf_counter() - t1) * 1e3
    report("lines", 0.3)
    t2 = time.perf_counter()
    lines = detect_lines(gray, *line_p, edge_map=edge_map)
    timings["lines"] = (time.perf_counter() - t2) * 1e3
    report("shapes", 0.7)
    t3 = time.perf_counter()
    shapes = organise(lines, *shape_p, image_shape=gray.shape, edges=edge_map)
    timings["shapes"] = (time.perf_counter() - t3) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    report("done", 1.0)
    return FeatureResult(lines, shapes, effective_params(inst), timings)


@contextmanager
def _gc_paused() -> Iterator[None]:
    """Hold the cyclic garbage collector off while a large acyclic structure is built.

    The body of a dense tile is ~150,000 new dicts and lists; each 700 of them trigger a
    collection that walks the young (and every so often all) containers, which made building
    the body ~3x slower than the building itself (48 vs 15 ms on 33,000 lines). Nothing built
    here is cyclic, so nothing is lost; the previous state is restored (another thread that
    paused it meanwhile keeps its own pause).
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def features_to_json(result: FeatureResult, tile: Tile) -> dict[str, Any]:
    """The JSON body of ``POST /features`` (CONVENTIONS.md)."""
    with _gc_paused():
        return _features_to_json(result, tile)


def features_to_bytes(result: FeatureResult, tile: Tile, *, geojson: bool = False) -> bytes:
    """The serialized body of ``POST /features``: :func:`features_to_json` (or, with
    ``geojson``, :func:`features_to_geojson`) written by orjson.

    The body is built, written and freed with the collector paused: freed there by reference
    counting, its ~150,000 containers are never scanned. Returned alive, the first collection
    after the pause walks all of them (12 of the 42 ms of building a dense tile's body).
    orjson writes a non-finite float as null, so a NaN cannot make the body invalid JSON.
    """
    with _gc_paused():
        body = (features_to_geojson if geojson else features_to_json)(result, tile)
        out = orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)
        del body
    return out


def _line_columns(result: FeatureResult) -> tuple[list, ...]:
    """Per-line columns: the end points p1, p2 as (N, 2) float arrays (the GeoJSON maps them
    before listing them), length, support and contrast as Python lists.

    Columns via tolist() (one C call each) and then zipped: ~10x faster than indexing numpy
    scalars per line, which matters for the tens of thousands of lines of a 4096^2 tile.
    """
    ln = result.lines
    p1, p2 = np.asarray(ln.p1, float).reshape(-1, 2), np.asarray(ln.p2, float).reshape(-1, 2)
    length = np.hypot(*(p2 - p1).T) if len(ln) else np.zeros(0)
    return (p1, p2, length.tolist(), np.asarray(ln.support).astype(int).tolist(),
            np.asarray(ln.contrast, float).tolist())


def _corner_columns(result: FeatureResult) -> tuple[Any, list, list]:
    """Corner vertices (C, 2) float, their two line ids and beliefs as lists."""
    c = result.shapes.corners
    return (np.asarray(c.vertex, float).reshape(-1, 2),
            np.asarray(c.lines).astype(int).reshape(-1, 2).tolist(),
            np.asarray(c.belief, float).tolist())


def _parallelograms_json(result: FeatureResult) -> list[dict[str, Any]]:
    p = result.shapes.parallelograms
    n_p = len(p.belief)
    absorbed = getattr(p, "absorbed", np.zeros(n_p, bool))
    source = getattr(p, "source", None)
    source = np.zeros(n_p, int) if source is None else np.asarray(source)
    names = np.array(SOURCE_NAMES)[source].tolist() if n_p else []
    return [
        {"id": i, "vertices": v, "belief": b, "complemented": cm, "absorbed": ab, "source": sn,
         "lines": [int(j) for j in l]}
        for i, (v, b, cm, ab, sn, l) in enumerate(zip(
            np.asarray(p.vertices, float).reshape(-1, 4, 2).tolist(),
            np.asarray(p.belief, float).tolist(),
            np.asarray(p.complemented, bool).tolist(),
            np.asarray(absorbed, bool).tolist(),
            names,
            p.lines,
        ))
    ]


def _image_json(tile: Tile) -> dict[str, Any]:
    return {"width": tile.width, "height": tile.height, "bands": tile.bands, "dtype": tile.dtype}


def _timings_json(result: FeatureResult) -> dict[str, float]:
    return {k: round(v, 3) for k, v in result.timings_ms.items()}


def _features_to_json(result: FeatureResult, tile: Tile) -> dict[str, Any]:
    p1, p2, length, support, contrast = _line_columns(result)
    lines = [
        {"id": i, "p1": a, "p2": b, "length": n, "support": s, "contrast": c}
        for i, (a, b, n, s, c) in enumerate(zip(p1.tolist(), p2.tolist(), length, support,
                                                 contrast))
    ]
    vertex, clines, cbelief = _corner_columns(result)
    corners = [
        {"id": i, "vertex": v, "lines": l, "belief": b}
        for i, (v, l, b) in enumerate(zip(vertex.tolist(), clines, cbelief))
    ]
    vp = getattr(result.shapes, "vanishing_point", None)
    return {
        "image": _image_json(tile),
        "lines": lines,
        "corners": corners,
        "parallelograms": _parallelograms_json(result),
        "vertical_vanishing_point": None if vp is None else [float(vp[0]), float(vp[1])],
        "params": result.params,
        "timings_ms": _timings_json(result),
    }


def features_to_geojson(result: FeatureResult, tile: Tile) -> dict[str, Any]:
    """The RFC 7946 FeatureCollection variant of ``POST /features``.

    Coordinates are in the pixel frame unless the tile is georeferenced (GeoTIFF tie point and
    pixel scale, or a ModelTransformation without rotation), in which case they are in the
    tile's map coordinates. Built from the same
    columns as :func:`features_to_json` (not from its body: a dense tile's 46,000 features
    then cost one dict each fewer, and the coordinates are mapped as arrays).
    """
    with _gc_paused():
        return _features_to_geojson(result, tile)


def _map_xy(pts: np.ndarray, gt) -> np.ndarray:
    """(N, 2) pixel points in the output frame: ``x' = gt0 + x gt1``, ``y' = gt2 + y gt3``
    (float64, the same operations per value as on Python floats)."""
    if gt is None:
        return pts
    return np.column_stack([gt[0] + pts[:, 0] * gt[1], gt[2] + pts[:, 1] * gt[3]])


def _features_to_geojson(result: FeatureResult, tile: Tile) -> dict[str, Any]:
    gt = tile.geotransform
    p1, p2, length, support, contrast = _line_columns(result)
    feats = [
        {"type": "Feature", "id": f"line-{i}",
         "geometry": {"type": "LineString", "coordinates": [a, b]},
         "properties": {"kind": "line", "id": i, "length": n, "support": s, "contrast": c,
                        "belief": None}}
        for i, (a, b, n, s, c) in enumerate(zip(_map_xy(p1, gt).tolist(),
                                                 _map_xy(p2, gt).tolist(), length, support,
                                                 contrast))
    ]
    vertex, clines, cbelief = _corner_columns(result)
    feats += [
        {"type": "Feature", "id": f"corner-{i}",
         "geometry": {"type": "Point", "coordinates": v},
         "properties": {"kind": "corner", "id": i, "belief": b, "lines": l}}
        for i, (v, l, b) in enumerate(zip(_map_xy(vertex, gt).tolist(), clines, cbelief))
    ]
    for p in _parallelograms_json(result):
        ring = _map_xy(np.asarray(p["vertices"], float).reshape(4, 2), gt).tolist()
        # RFC 7946 right-hand rule: the exterior ring is counter-clockwise in the numbers as written.
        area2 = sum(
            ring[i][0] * ring[(i + 1) % 4][1] - ring[(i + 1) % 4][0] * ring[i][1] for i in range(4)
        )
        if area2 < 0:
            ring = ring[::-1]
        ring.append(ring[0])
        feats.append(
            {"type": "Feature", "id": f"parallelogram-{p['id']}",
             "geometry": {"type": "Polygon", "coordinates": [ring]},
             "properties": {"kind": "parallelogram", "id": p["id"], "belief": p["belief"],
                            "complemented": p["complemented"], "lines": p["lines"]}}
        )
    return {"type": "FeatureCollection", "features": feats,
            "properties": {"image": _image_json(tile), "timings_ms": _timings_json(result),
                           "georeferenced": gt is not None}}
