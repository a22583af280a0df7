"""Sideview's pipeline: the method of "An Automatic Method for Matching 2D ADS40 Images onto a
3D Surface Model", one module per stage, pure functions over small dataclasses.

Stages (paper section in brackets):

- :mod:`pipeline.imageio`  -- tile decoding, band selection, intensity for the edge detector
- :mod:`pipeline.edges`    -- Canny with phase, phase labelling [II.A]
- :mod:`pipeline.tracking` -- phase tracking and the fault-tolerant direction filter [II.A]
- :mod:`pipeline.lines`    -- local Hough transform per chain, sub-pixel refinement, fusing [II.B]
- :mod:`pipeline.shapes`   -- perceptual organisation: corners, U-shapes, parallelograms [II.C]
- :mod:`pipeline.features` -- the whole extractor (II.A-C) as one call
- :mod:`pipeline.camera`   -- the simplified and the full perspective camera [II.D]
- :mod:`pipeline.model`    -- city model data structures; :mod:`pipeline.dxf` reads/writes DXF
- :mod:`pipeline.matching` -- cursory and fine (Hausdorff) matching [II.D]
- :mod:`pipeline.texture`  -- side-view mapping with z-buffer occlusion [II.E]

No module here imports FastAPI: the service is a thin layer over this package.
"""

__version__ = "0.1.0"
