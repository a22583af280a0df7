"""The camera of paper section II.D: the full 11-parameter perspective matrix and the simplified
nadir camera that Sideview actually matches with (CONVENTIONS.md section 2).

The simplified camera::

    u = u0 + alpha * (X - Cx) / (Cz - Z)
    v = v0 + alpha * (Cy - Y) / (Cz - Z)

Departure from the paper: the paper writes the simplification as ``theta = 0, R = I``. With its own
matrix, ``theta = 0`` makes ``cot(theta)`` infinite; the intended "no skew" is ``theta = pi/2``.
And ``R = I`` holds in a camera frame whose y axis points down the image; expressed in the model's
east/north/up frame the same camera has ``R = diag(1, -1, -1)`` (image y runs south, the camera
looks down). :meth:`SimpleCamera.to_perspective` returns exactly that specialisation, and the tests
check that both forms project identically.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import CameraError

__all__ = ["SimpleCamera", "PerspectiveCamera", "parse_camera", "DEFAULT_SEARCH_RADIUS_PX"]

DEFAULT_SEARCH_RADIUS_PX = 64.0
#: The largest search radius accepted: twice the width of a full ADS40 strip (12,000 px).
MAX_SEARCH_RADIUS_PX = 24_000.0


@dataclass(frozen=True)
class PerspectiveCamera:
    """The paper's general pinhole camera ``M = K [R | t]`` with 11 parameters.

    Parameters
    ----------
    alpha, beta : float
        Focal lengths in pixels along image x and y.
    u0, v0 : float
        Principal point in pixels.
    theta : float
        Angle between the image axes in radians (``pi/2`` means no skew).
    R : (3, 3) ndarray
        World-to-camera rotation (rows r1, r2, r3).
    t : (3,) ndarray
        Translation, so a world point X is ``R @ X + t`` in the camera frame.
    """

    alpha: float
    beta: float
    u0: float
    v0: float
    theta: float = math.pi / 2
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def matrix(self) -> np.ndarray:
        """The 3 x 4 projection matrix M exactly as written in the paper."""
        r1, r2, r3 = np.asarray(self.R, float)
        tx, ty, tz = np.asarray(self.t, float)
        a, b, u0, v0, th = self.alpha, self.beta, self.u0, self.v0, self.theta
        cot, sin = math.cos(th) / math.sin(th), math.sin(th)
        return np.array(
            [
                [*(a * r1 - a * cot * r2 + u0 * r3), a * tx - a * cot * ty + u0 * tz],
                [*(b / sin * r2 + v0 * r3), b / sin * ty + v0 * tz],
                [*r3, tz],
            ]
        )

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points; returns ``(uv (N, 2), depth (N,))``."""
        pts = np.asarray(points, float).reshape(-1, 3)
        h = pts @ self.matrix()[:, :3].T + self.matrix()[:, 3]
        depth = h[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = h[:, :2] / depth[:, None]
        return uv, depth


@dataclass(frozen=True)
class SimpleCamera:
    """The simplified nadir camera of CONVENTIONS.md: square pixels, no skew, axes aligned.

    Parameters
    ----------
    focal_px : float
        Focal length alpha in pixels (ADS40: 62.77 mm / 6.5 um = 9657 px).
    center : (Cx, Cy, Cz)
        Projection centre in model coordinates (metres); Cz above every model point.
    u0, v0 : float
        Where the nadir point (Cx, Cy) falls in the tile's pixel frame.
    """

    focal_px: float
    center: tuple[float, float, float]
    u0: float = 0.0
    v0: float = 0.0

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project model points (N, 3) to pixels.

        Returns
        -------
        uv : (N, 2) float64
            Pixel coordinates (x = column, y = row, pixel centres at integers).
        depth : (N,) float64
            ``Cz - Z``, the distance below the camera (the z-buffer key; > 0 for visible points).
        """
        pts = np.asarray(points, float).reshape(-1, 3)
        cx, cy, cz = self.center
        depth = cz - pts[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = self.focal_px / depth
        uv = np.empty((len(pts), 2))
        uv[:, 0] = self.u0 + s * (pts[:, 0] - cx)
        uv[:, 1] = self.v0 + s * (cy - pts[:, 1])
        return uv, depth

    def unproject(self, uv: np.ndarray, z: np.ndarray | float) -> np.ndarray:
        """Model points at height ``z`` that project to ``uv`` (inverse of :meth:`project`)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        z = np.broadcast_to(np.asarray(z, float), (len(uv),))
        cx, cy, cz = self.center
        s = (cz - z) / self.focal_px
        return np.column_stack([cx + (uv[:, 0] - self.u0) * s, cy - (uv[:, 1] - self.v0) * s, z])

    def with_offset(self, u0: float, v0: float) -> "SimpleCamera":
        """The same camera with another (u0, v0): a pure translation of the projection."""
        return replace(self, u0=float(u0), v0=float(v0))

    def to_perspective(self) -> PerspectiveCamera:
        """This camera as the paper's 11-parameter form (alpha = beta, theta = pi/2)."""
        cx, cy, cz = self.center
        R = np.diag([1.0, -1.0, -1.0])
        t = -R @ np.array([cx, cy, cz], float)
        return PerspectiveCamera(
            alpha=self.focal_px, beta=self.focal_px, u0=self.u0, v0=self.v0,
            theta=math.pi / 2, R=R, t=t,
        )


def _number(obj: Mapping[str, Any], key: str, *, required: bool) -> float | None:
    if key not in obj or obj[key] is None:
        if required:
            raise CameraError(f"camera.{key} is required")
        return None
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CameraError(f"camera.{key} must be a finite number, got {v!r}")
    return float(v)


def parse_camera(obj: Any) -> tuple[SimpleCamera, bool, float | None]:
    """Validate the ``camera`` JSON object of a request.

    Returns
    -------
    camera : SimpleCamera
        With ``u0, v0`` set to the given guess (0, 0 when absent).
    has_offset : bool
        Whether both ``u0`` and ``v0`` were given.
    search_radius_px : float or None
        The requested search radius, None when absent.

    Raises
    ------
    CameraError
        On a missing field, a non-finite number, ``focal_px <= 0`` or a radius out of range.
    """
    if not isinstance(obj, Mapping):
        raise CameraError("camera must be a JSON object")
    known = {"focal_px", "center", "u0", "v0", "search_radius_px"}
    unknown = sorted(set(obj) - known)
    if unknown:
        raise CameraError(f"unknown camera field(s) {unknown}; known fields are {sorted(known)}")
    focal = _number(obj, "focal_px", required=True)
    if focal <= 0:
        raise CameraError(f"camera.focal_px must be > 0, got {focal}")
    center = obj.get("center")
    if (
        not isinstance(center, (list, tuple))
        or len(center) != 3
        or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in center)
        or not all(math.isfinite(c) for c in center)
    ):
        raise CameraError("camera.center must be [Cx, Cy, Cz], three finite numbers")
    u0 = _number(obj, "u0", required=False)
    v0 = _number(obj, "v0", required=False)
    if (u0 is None) != (v0 is None):
        raise CameraError("camera.u0 and camera.v0 must be given together")
    radius = _number(obj, "search_radius_px", required=False)
    if radius is not None and not (0 <= radius <= MAX_SEARCH_RADIUS_PX):
        raise CameraError(
            f"camera.search_radius_px must be in [0, {MAX_SEARCH_RADIUS_PX:g}], got {radius:g}"
        )
    cam = SimpleCamera(
        focal_px=focal,
        center=(float(center[0]), float(center[1]), float(center[2])),
        u0=u0 or 0.0,
        v0=v0 or 0.0,
    )
    return cam, u0 is not None, radius
