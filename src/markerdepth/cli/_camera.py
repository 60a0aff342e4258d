"""The camera options every command shares: ``--camera FILE`` (a real camera: intrinsics and
lens distortion) or ``--hfov DEG`` (the simple case), never both."""
from __future__ import annotations

from ..errors import InputError

CAMERA_HELP = ("camera file: ROS camera_info YAML, or OpenCV FileStorage YAML/JSON/XML as written after "
               "cv2.calibrateCamera (camera_matrix, distortion_coefficients, image_width, image_height); "
               "`markerdepth calibrate` writes one. Frames of another size are scaled (same aspect only)")


def add_camera_args(p, hfov_help: str, hfov_default=None) -> None:
    """``--camera FILE`` and ``--hfov DEG`` on parser ``p``."""
    p.add_argument("--camera", metavar="FILE", help=CAMERA_HELP)
    p.add_argument("--hfov", type=float, default=hfov_default, metavar="DEG", help=hfov_help)


def camera_from_args(args):
    """The ``Camera`` of ``--camera`` (None without it); ``InputError`` when both are given."""
    if getattr(args, "camera", None) is None:
        return None
    if getattr(args, "hfov", None) is not None and args.hfov != getattr(args, "_hfov_default", None):
        raise InputError("give --camera FILE or --hfov DEG, not both")
    from ..geometry.camera import load_camera_file

    return load_camera_file(args.camera)
