"""Exceptions raised by the pipeline.

The pipeline knows nothing about HTTP; the service maps each class to a status in one table
(``service/errors.py``). Every message is written for the client: it says what was wrong with the
input and, where useful, what is supported instead.
"""
from __future__ import annotations


class SideviewError(Exception):
    """Base class of every error the pipeline raises on purpose."""

    title = "Sideview error"


class InputError(SideviewError, ValueError):
    """The input could not be used (undecodable, inconsistent, no usable content)."""

    title = "Invalid input"


class ImageDecodeError(InputError):
    """The image part is empty, truncated, not an image, or has an unsupported layout."""

    title = "Undecodable image"


class ModelError(InputError):
    """The DXF is undecodable or holds no 3D geometry Sideview can use."""

    title = "Unusable city model"


class UnsupportedMediaError(SideviewError, ValueError):
    """The payload is of a media type Sideview does not read."""

    title = "Unsupported media type"


class LimitExceededError(SideviewError, ValueError):
    """The input exceeds a configured limit (bytes, pixels, faces)."""

    title = "Input too large"


class ParameterError(SideviewError, ValueError):
    """A ``params`` or ``camera`` field is unknown, of the wrong type or out of range."""

    title = "Invalid parameters"


class CameraError(ParameterError):
    """The camera JSON is invalid or inconsistent with the model."""

    title = "Invalid camera"
