"""Exceptions with messages that name the input and the problem."""
from __future__ import annotations


class MarkerDepthError(Exception):
    """Base class: every error the tool raises on bad input."""


class InputError(MarkerDepthError, ValueError):
    """A user-supplied value, file or image is unusable."""


class ImageReadError(InputError):
    """An image file cannot be read or decoded."""


class ModelFileError(MarkerDepthError):
    """A model file is missing, not ONNX, not ours, or of an unknown schema version."""


class TrainingError(MarkerDepthError):
    """Training cannot proceed (e.g. template without texture, no usable data)."""
