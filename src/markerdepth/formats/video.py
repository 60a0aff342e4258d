"""Frame sources for ``track``: a video file (OpenCV) or a folder of frames, one frame at a
time (a generator: memory stays constant however long the video).

    src = open_frames("walk.mp4")
    for frame in src:            # Frame(index, name, image | None, error | None)
        ...
    src.n_read, src.expected, src.ended_early
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError, MarkerDepthError
from .imageio import read_image
from .labels import IMAGE_EXTS

VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv", ".mjpeg", ".mjpg"}


@dataclass
class Frame:
    """One frame: ``image`` is BGR uint8 ``(H, W, 3)``, or None with ``error`` saying why."""

    index: int
    name: str
    image: np.ndarray | None
    error: str | None = None


class FrameSource:
    """Iterate over the frames of a video file or a folder of images, once.

    ``expected`` is the number of frames announced (the folder's file count, or the video
    container's frame count, None when it does not say); after iteration ``n_read`` is the
    number of frames delivered and ``ended_early`` tells whether the video stopped before the
    announced count (a truncated file).
    """

    def __init__(self, path, max_frames: int | None = None):
        self.path = Path(path)
        self.max_frames = None if max_frames is None else int(max_frames)
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"--max-frames: must be at least 1, got {max_frames}")
        self.n_read = 0
        self._files: list[Path] | None = None
        if not self.path.exists():
            raise InputError(f"{self.path}: no such video file or folder")
        if self.path.is_dir():
            self.kind = "folder"
            try:
                self._files = sorted(q for q in self.path.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTS)
            except OSError as e:
                raise InputError(f"{self.path}: the folder cannot be listed ({e.strerror or e})") from None
            if not self._files:
                raise InputError(f"{self.path}: folder holds no image files ({', '.join(sorted(IMAGE_EXTS))})")
            self.expected = len(self._files)
        else:
            self.kind = "video"
            self.expected = self._probe_video()
        if self.max_frames is not None and self.expected is not None:
            self.expected = min(self.expected, self.max_frames)

    def _probe_video(self) -> int | None:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise InputError(f"{self.path}: cannot open as a video (unknown format, corrupt, or no "
                                 "codec); give a video OpenCV can read or a folder of frames")
            ok, img = cap.read()
            if not ok or img is None:
                raise InputError(f"{self.path}: video opened but holds no readable frame")
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            return n if n > 0 else None
        finally:
            cap.release()

    @property
    def ended_early(self) -> bool:
        return self.expected is not None and self.n_read < self.expected

    def __len__(self) -> int:
        return int(self.expected or 0)

    def __iter__(self) -> Iterator[Frame]:
        return self._iter_folder() if self.kind == "folder" else self._iter_video()

    def _limit(self, i: int) -> bool:
        return self.max_frames is not None and i >= self.max_frames

    def _iter_folder(self) -> Iterator[Frame]:
        for i, f in enumerate(self._files):
            if self._limit(i):
                return
            self.n_read += 1
            try:
                yield Frame(i, f.name, read_image(f, gray=False))
            except MarkerDepthError as e:
                yield Frame(i, f.name, None, str(e))

    def _iter_video(self) -> Iterator[Frame]:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"{self.path}: cannot open as a video")
        try:
            i, pending = 0, []
            while not self._limit(i):
                ok, img = cap.read()
                if not ok or img is None:
                    # a frame that does not decode, before the frame count the container gives: held back;
                    # when a good frame follows, it was one corrupt frame (that frame's error, reading went
                    # on); when the stream ends first (past the count, or MAX_BAD_RUN in a row: a truncated
                    # file), they were the missing tail: ended_early tells it
                    if self.expected is None or i >= self.expected or len(pending) >= MAX_BAD_RUN:
                        return
                    pending.append(i)
                    i += 1
                    continue
                for k in pending:
                    self.n_read += 1
                    yield Frame(k, f"{self.path.name}#{k:06d}", None,
                                f"{self.path.name}#{k:06d}: the frame cannot be decoded (corrupt data in the video)")
                pending = []
                self.n_read += 1
                if img.ndim == 2:
                    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
                yield Frame(i, f"{self.path.name}#{i:06d}", img)
                i += 1
        finally:
            cap.release()


MAX_BAD_RUN = 25  # undecodable frames in a row after which a video is taken as ended (truncated)


def open_frames(path, max_frames: int | None = None) -> FrameSource:
    """A ``FrameSource`` for a video file or a folder of frames; ``InputError`` if neither."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in IMAGE_EXTS:
        raise InputError(f"{p}: is a single image; track needs a video file or a folder of frames")
    return FrameSource(p, max_frames=max_frames)
