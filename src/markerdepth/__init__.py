"""markerdepth: range a known planar marker from one camera image.

The runtime (``markerdepth.Ranger``) needs only NumPy, OpenCV and ONNX Runtime.
Training, rendering and export (``markerdepth.models``, ``markerdepth.training``,
``markerdepth.data_gen``, ``markerdepth.export``) need the ``train`` extra (torch, kornia, onnx).
"""
from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "Ranger", "MarkerDepthError"]

from .errors import MarkerDepthError


def __getattr__(name: str):
    # Lazy so that ``import markerdepth`` stays cheap and torch-free.
    if name == "Ranger":
        from .runtime.ranger import Ranger

        return Ranger
    raise AttributeError(f"module 'markerdepth' has no attribute {name!r}")
