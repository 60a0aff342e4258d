"""Marker detectors (torch-free): find the marker's quadrilateral in a frame."""
from .classical import Detection, DetectorConfig, TemplateDetector

__all__ = ["Detection", "DetectorConfig", "TemplateDetector"]
