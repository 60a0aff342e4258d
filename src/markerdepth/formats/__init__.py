"""What comes in and goes out as files: the formats every other layer reads.

``imageio`` (decoding any image with its bit depth, size limits before decoding), ``video``
(frames from files, folders, videos and cameras), ``labels`` (labels.jsonl, marker.json, area
tables, image lists). NumPy and OpenCV only.
"""
