"""Load the pipeline's compiled kernels at start-up, so the first client does not pay for it.

numba caches compiled kernels on disk (``cache=True``), but loading them still takes a moment per
kernel on first use; a tiny synthetic tile through every endpoint's work does it once, on a
background thread, while the server already answers.
"""
from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np

log = logging.getLogger("sideview")


def _tiny_inputs() -> tuple[bytes, bytes, bytes, dict]:
    import io

    import cv2
    import tifffile

    from pipeline.dxf import export_dxf
    from pipeline.model_build import box_building, model_from_buildings

    img = np.full((96, 96), 60, np.uint8)
    cv2.rectangle(img, (30, 28), (66, 70), 200, -1)
    ok, png = cv2.imencode(".png", img)
    # A 16-bit 4-band TIFF too: the uint16 intensity and stretch kernels compile separately.
    tif = io.BytesIO()
    tifffile.imwrite(tif, np.repeat(img[:, :, None].astype(np.uint16) * 257, 4, axis=2),
                     photometric="minisblack", planarconfig="contig")
    model = model_from_buildings([box_building((0.0, 0.0, 0.0), (8.0, 8.0, 10.0), "warmup")])
    camera = {"focal_px": 9657.0, "center": [4.0, 4.0, 1931.0], "u0": 48.0, "v0": 48.0,
              "search_radius_px": 8}
    return png.tobytes(), tif.getvalue(), export_dxf(model, "3dface"), camera


def warm_up() -> None:
    from . import work

    t0 = time.perf_counter()
    try:
        png, tif, dxf, camera = _tiny_inputs()
        for kind in work.KINDS:
            for image in (png, tif):
                try:
                    work.run(kind, image, dxf, camera, {})
                except Exception as exc:  # a tiny scene may not match; the kernels are loaded
                    log.debug("warm-up %s: %s", kind, exc)
        # The no-data kernels (mask, masked intensity): the background as the no-data value.
        for image, nodata in ((png, 60), (tif, 60 * 257)):
            try:
                work.run("features", image, None, None, {"nodata": nodata})
            except Exception as exc:
                log.debug("warm-up no-data: %s", exc)
        # The tiny tile shows no vertical vanishing point, so the parallelogram ranker (its
        # model file and tree-walk kernel) is loaded here.
        from pipeline.ranker import default_ensemble

        model = default_ensemble()
        model.predict_proba(np.zeros((1, len(model.features))))
    except Exception:
        log.exception("warm-up failed")
    log.info("warm-up done", extra={"duration_ms": round((time.perf_counter() - t0) * 1e3, 1)})


def start_background() -> threading.Thread:
    th = threading.Thread(target=warm_up, name="sideview-warmup", daemon=True)
    th.start()
    return th
