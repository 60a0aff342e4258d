"""Pinhole camera conventions (see docs/conventions: square pixels, origin at pixel centre).

Intrinsics are always the 4-vector ``(fx, fy, cx, cy)`` in pixels.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ..errors import InputError


def check_hfov(hfov_deg: float, name: str = "--hfov") -> float:
    """Validate a horizontal angle of view in degrees (1-179)."""
    from ..config import is_real

    if not is_real(hfov_deg):  # float(True) is 1.0 and float("62") 62.0: never guess
        raise InputError(f"{name}: {hfov_deg!r} is not a number of degrees")
    value = float(hfov_deg)
    if not math.isfinite(value) or not 1.0 <= value <= 179.0:
        raise InputError(f"{name}: {hfov_deg!r} is outside 1-179 degrees")
    return value


def focal_from_hfov(hfov_deg: float, width: int) -> float:
    """fx = fy = (width / 2) / tan(hfov / 2)."""
    hfov = check_hfov(hfov_deg)
    return (width / 2.0) / math.tan(math.radians(hfov) / 2.0)


def hfov_from_focal(fx: float, width: int) -> float:
    return math.degrees(2.0 * math.atan((width / 2.0) / fx))


def intrinsics_from_hfov(hfov_deg: float, width: int, height: int) -> np.ndarray:
    """``(fx, fy, cx, cy)`` for a camera of horizontal angle of view ``hfov_deg``.

    The principal point is the image centre, ``((width - 1) / 2, (height - 1) / 2)``, in
    pixel coordinates whose origin is the centre of the top-left pixel.
    """
    check_image_size(width, height)
    f = focal_from_hfov(hfov_deg, width)
    return np.array([f, f, (width - 1) / 2.0, (height - 1) / 2.0], dtype=np.float64)


def scale_intrinsics(intr: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the same camera after resizing its images from ``from_size`` to ``to_size`` (W, H)."""
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    fx, fy, cx, cy = (float(v) for v in intr)
    return np.array([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5])


def K_matrix(intr) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in intr)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def check_image_size(width, height) -> tuple[int, int]:
    if int(width) < 8 or int(height) < 8:
        raise InputError(f"image size {width}x{height} is too small (at least 8x8)")
    return int(width), int(height)


def parse_image_size(text: str) -> tuple[int, int]:
    """Parse ``"640x480"``."""
    parts = str(text).lower().split("x")
    if len(parts) != 2:
        raise InputError(f"--image-size: {text!r} is not WIDTHxHEIGHT, e.g. 640x480")
    try:
        w, h = int(parts[0]), int(parts[1])
    except ValueError:
        raise InputError(f"--image-size: {text!r} is not WIDTHxHEIGHT, e.g. 640x480") from None
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        raise InputError(f"--image-size: {text!r} must be between 8x8 and 16384x16384")
    return w, h




# ------------------------------------------------------------------ real lenses
PINHOLE, FISHEYE = "pinhole", "fisheye"
_N_DIST = {PINHOLE: (0, 4, 5, 8, 12, 14), FISHEYE: (4,)}  # OpenCV's accepted coefficient counts
# names users' files give the distortion model (ROS camera_info, OpenCV, Kalibr)
_MODEL_NAMES = {"plumb_bob": PINHOLE, "rational_polynomial": PINHOLE, "pinhole": PINHOLE, "radtan": PINHOLE,
                "opencv": PINHOLE, "brown": PINHOLE, "": PINHOLE, "none": PINHOLE,
                "equidistant": FISHEYE, "fisheye": FISHEYE, "kannala_brandt": FISHEYE}


class Camera:
    """A real camera: intrinsics ``fx, fy, cx, cy`` (px, origin at the top-left pixel's centre)
    for images of ``width`` x ``height``, and lens distortion in OpenCV's model and order
    (``pinhole``: ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]``; ``fisheye``: ``k1 k2
    k3 k4`` as ``cv2.fisheye``).

    "Ideal" pixels are where a point would be seen by the same camera without distortion
    (the same ``K``): :meth:`undistort_points` maps raw (as stored) pixels to ideal ones,
    :meth:`distort_points` back. Corner outputs stay raw (the conventions); the geometry works
    on ideal pixels. Immutable; validated on construction (``InputError`` naming ``source``).
    """

    __slots__ = ("width", "height", "fx", "fy", "cx", "cy", "dist", "model", "source")

    def __init__(self, width, height, fx, fy, cx, cy, dist=(), model: str = PINHOLE, source: str = "camera"):
        w, h = check_image_size(width, height)
        from ..config import reals, real

        vals = [real(v, f"{source}: {name}") for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy))]
        if vals[0] <= 0 or vals[1] <= 0:
            raise InputError(f"{source}: focal lengths must be positive (fx {vals[0]}, fy {vals[1]})")
        # an angle of view of 0.5-179 degrees: beyond it the numbers are a unit mistake, not a lens
        lo_f, hi_f = 0.5 * w / math.tan(math.radians(89.5)), 0.5 * w / math.tan(math.radians(0.25))
        for name, f in (("fx", vals[0]), ("fy", vals[1] * w / h)):
            if not lo_f <= f <= hi_f:
                raise InputError(f"{source}: {name} {f:.6g} px is no camera's for a {w} px wide image "
                                 f"(angle of view outside 0.5-179 degrees)")
        if not (-w <= vals[2] <= 2 * w and -h <= vals[3] <= 2 * h):
            raise InputError(f"{source}: principal point ({vals[2]:.6g}, {vals[3]:.6g}) is far outside the "
                             f"{w}x{h} image")
        model = _MODEL_NAMES.get(str(model).lower()) if isinstance(model, str) else None
        if model is None:
            raise InputError(f"{source}: distortion model must be one of {', '.join(sorted(k for k in _MODEL_NAMES if k))}")
        dist = () if dist is None else dist
        if not isinstance(dist, (list, tuple, np.ndarray)):  # true, a number, a string: not a list of coefficients
            raise InputError(f"{source}: distortion coefficients: expected a list of numbers, got {dist!r}")
        d = tuple(float(v) for v in reals(list(dist) if isinstance(dist, tuple) else dist,
                                          f"{source}: distortion coefficients").reshape(-1))
        if model == PINHOLE and len(d) in (1, 2, 3):  # k1 [k2 [p1]]: the rest zero
            d = d + (0.0,) * (4 - len(d))
        if len(d) not in _N_DIST[model]:
            raise InputError(f"{source}: {len(d)} distortion coefficients; the {model} model takes "
                             f"{' or '.join(str(n) for n in _N_DIST[model])}")
        for k, v in zip(self.__slots__, (w, h, *vals, d, model, str(source))):
            object.__setattr__(self, k, v)

    def __setattr__(self, key, value):
        raise AttributeError("Camera is immutable; use scaled() or with_() for a changed copy")

    def __repr__(self) -> str:
        d = f", dist={list(self.dist)}" if self.has_distortion else ""
        return (f"Camera({self.width}x{self.height}, fx={self.fx:.3f}, fy={self.fy:.3f}, cx={self.cx:.3f}, "
                f"cy={self.cy:.3f}{d}, model={self.model!r})")

    def __eq__(self, other) -> bool:
        return isinstance(other, Camera) and self.to_dict() == other.to_dict()

    # ------------------------------------------------------------- builders
    @classmethod
    def from_hfov(cls, hfov_deg: float, width: int, height: int) -> "Camera":
        """The simple case: horizontal angle of view, no distortion, principal point at the centre."""
        fx, fy, cx, cy = intrinsics_from_hfov(hfov_deg, width, height)
        return cls(width, height, fx, fy, cx, cy, (), PINHOLE, f"--hfov {hfov_deg}")

    @classmethod
    def from_dict(cls, d: dict, source: str = "camera") -> "Camera":
        """From :meth:`to_dict`'s form (``width, height, fx, fy, cx, cy, dist, model``)."""
        if not isinstance(d, dict):
            raise InputError(f"{source}: expected a JSON object, got {type(d).__name__}")
        from ..config import check_keys

        check_keys(d, ("width", "height", "fx", "fy", "cx", "cy", "dist", "model"), source)
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise InputError(f"{source}: lacks {', '.join(missing)}")
        from ..config import whole

        w, h = (whole(d[k], f"{source}: {k}", lo=1) for k in ("width", "height"))  # 640 or 640.0, not true or "640"
        dist = d.get("dist")
        return cls(w, h, d["fx"], d["fy"], d["cx"], d["cy"], () if dist is None else dist,
                   d.get("model", PINHOLE), source)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "dist": list(self.dist), "model": self.model}

    def with_(self, **changes) -> "Camera":
        d = {**self.to_dict(), **changes}
        return Camera(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], d["dist"], d["model"], self.source)

    # ------------------------------------------------------------- queries
    @property
    def intrinsics(self) -> np.ndarray:
        """``(fx, fy, cx, cy)`` float64."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    @property
    def K(self) -> np.ndarray:
        return K_matrix(self.intrinsics)

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in self.dist)

    @property
    def hfov_deg(self) -> float:
        return hfov_from_focal(self.fx, self.width)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for frames resized to ``width`` x ``height`` (distortion unchanged:
        it acts on normalised coordinates). Refuses another aspect (a crop, not a resize) by
        more than 1 %."""
        width, height = check_image_size(width, height)
        if (width, height) == self.size:
            return self
        a0, a1 = self.width / self.height, width / height
        if abs(a1 / a0 - 1.0) > 0.01:
            raise InputError(f"{self.source}: frames of {width}x{height} have another aspect than the camera's "
                             f"{self.width}x{self.height} (a cropped image?); give a camera file for this size")
        fx, fy, cx, cy = scale_intrinsics(self.intrinsics, self.size, (width, height))
        return Camera(width, height, fx, fy, cx, cy, self.dist, self.model, self.source)

    # ------------------------------------------------------------- mapping
    def distort_points(self, pts) -> np.ndarray:
        """Ideal pixels ``(..., 2)`` -> raw pixels (where the lens shows them), float64."""
        p = np.asarray(pts, np.float64)
        if not self.has_distortion:
            return p.copy()
        flat = p.reshape(-1, 2)
        xn = np.empty((len(flat), 1, 3))
        xn[:, 0, 0] = (flat[:, 0] - self.cx) / self.fx
        xn[:, 0, 1] = (flat[:, 1] - self.cy) / self.fy
        xn[:, 0, 2] = 1.0
        zero = np.zeros(3)
        D = np.asarray(self.dist, np.float64)
        if self.model == FISHEYE:
            out, _ = cv2.fisheye.projectPoints(xn, zero, zero, self.K, D)
        else:
            out, _ = cv2.projectPoints(xn, zero, zero, self.K, D)
        return out.reshape(p.shape)

    def undistort_points(self, pts, iterations: int = 6) -> np.ndarray:
        """Raw pixels ``(..., 2)`` -> ideal pixels, float64: OpenCV's undistortion refined by
        Gauss-Newton on :meth:`distort_points` (exact to ~1e-9 px where the lens model is
        invertible; OpenCV's few fixed-point steps alone leave up to 0.1 px at strong barrel
        distortion)."""
        p = np.asarray(pts, np.float64)
        if not self.has_distortion:
            return p.copy()
        flat = p.reshape(-1, 1, 2)
        D = np.asarray(self.dist, np.float64)
        if self.model == FISHEYE:
            u = cv2.fisheye.undistortPoints(flat, self.K, D, P=self.K).reshape(-1, 2)
        else:
            u = cv2.undistortPoints(flat, self.K, D, P=self.K).reshape(-1, 2)
        target = flat.reshape(-1, 2)
        h = 1e-3
        for _ in range(iterations):
            stacked = self.distort_points(np.concatenate([u, u + [h, 0.0], u + [0.0, h]]))
            n = len(u)
            f0, fx_, fy_ = stacked[:n], stacked[n:2 * n], stacked[2 * n:]
            r = target - f0
            if float(np.abs(r).max(initial=0.0)) < 1e-9:
                break
            a, c = (fx_ - f0)[:, 0] / h, (fx_ - f0)[:, 1] / h  # d raw / d ideal x
            b, d = (fy_ - f0)[:, 0] / h, (fy_ - f0)[:, 1] / h  # d raw / d ideal y
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            u = u + np.stack([(d * r[:, 0] - b * r[:, 1]) / det, (-c * r[:, 0] + a * r[:, 1]) / det], 1)
        return u.reshape(p.shape)

    def distortion_jacobian(self, ideal_pts) -> np.ndarray:
        """``(N, 2, 2)``: d raw px / d ideal px at ideal points ``(N, 2)`` (identity without a lens)."""
        u = np.asarray(ideal_pts, np.float64).reshape(-1, 2)
        n = len(u)
        if not self.has_distortion:
            return np.tile(np.eye(2), (n, 1, 1))
        h = 1e-3
        s = self.distort_points(np.concatenate([u - [h, 0], u + [h, 0], u - [0, h], u + [0, h]]))
        J = np.empty((n, 2, 2))
        J[:, :, 0] = (s[n:2 * n] - s[:n]) / (2 * h)
        J[:, :, 1] = (s[3 * n:] - s[2 * n:3 * n]) / (2 * h)
        return J


def camera_from_metadata(cam: dict, source: str = "model") -> Camera | None:
    """The :class:`Camera` a model file's ``camera`` entry describes, or None when it holds no
    intrinsics (an ``hfov`` camera is built for the frame size by the caller)."""
    if isinstance(cam.get("lens"), dict):
        return Camera.from_dict(cam["lens"], f"{source}: camera.lens")
    intr = cam.get("intrinsics")
    if not intr:
        return None
    W, H = cam["image_size"]
    return Camera(W, H, *intr[:4], (), PINHOLE, f"{source}: camera")


# ------------------------------------------------------------------ camera files
def _fs_numbers(node, what: str, source: str) -> list[float]:
    """The numbers of a FileStorage node: an ``opencv-matrix``, a ``{rows, cols, data}`` map (ROS)
    or a plain sequence."""
    if node.isNone() or node.empty():
        return []
    if node.isMap():
        m = None
        try:
            m = node.mat()
        except cv2.error:
            m = None
        if m is not None and getattr(m, "size", 0):
            return [float(v) for v in np.asarray(m, np.float64).reshape(-1)]
        node = node.getNode("data")
        if node.isNone():
            raise InputError(f"{source}: {what} has no data")
    if node.isSeq():
        out = []
        for i in range(node.size()):
            item = node.at(i)
            if not (item.isReal() or item.isInt()):
                raise InputError(f"{source}: {what} holds a non-number")
            out.append(float(item.real()))
        return out
    if node.isReal() or node.isInt():
        return [float(node.real())]
    raise InputError(f"{source}: {what} is not a matrix or a list of numbers")


_K_KEYS = ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix", "M", "M1", "intrinsics")
_D_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion_coeffs", "D", "D1", "dist")


def _fs_camera_matrix(root, src: str) -> tuple[float, float, float, float]:
    """``fx, fy, cx, cy`` from a FileStorage root's camera matrix (3 x 3, upper triangular, or
    the four numbers)."""
    kk = next((k for k in _K_KEYS if not root.getNode(k).isNone()), None)
    if kk is None:
        raise InputError(f"{src}: no camera matrix (looked for {', '.join(_K_KEYS[:4])})")
    K = _fs_numbers(root.getNode(kk), kk, src)
    if len(K) == 4:
        return tuple(K)
    if len(K) != 9:
        raise InputError(f"{src}: {kk} has {len(K)} numbers, expected 9 (3 x 3) or 4 (fx fy cx cy)")
    if abs(K[1]) > 1e-9 * abs(K[0]) or K[3] or K[6] or K[7] or abs(K[8] - 1.0) > 1e-9:
        raise InputError(f"{src}: {kk} is not an upper-triangular [fx 0 cx; 0 fy cy; 0 0 1] matrix")
    return K[0], K[4], K[2], K[5]


def _fs_image_size(root, src: str) -> list[int]:
    """``[width, height]`` from ``image_width`` / ``image_height`` (or ``width`` / ``height``),
    else ``image_size``."""
    size = []
    for keys in (("image_width", "width"), ("image_height", "height")):
        k = next((k for k in keys if not root.getNode(k).isNone()), None)
        if k is None:
            size.append(None)
            continue
        node = root.getNode(k)
        if not node.isReal() and not node.isInt():  # a string ("640") reads as a huge real: never guess
            raise InputError(f"{src}: {k} is not a number")
        v = node.real()
        if not (v > 0 and float(v).is_integer()):
            raise InputError(f"{src}: {k} {v!r} is not a positive integer")
        size.append(int(v))
    if None in size:
        sz = root.getNode("image_size")
        vals = _fs_numbers(sz, "image_size", src) if not sz.isNone() else []
        if len(vals) != 2:
            raise InputError(f"{src}: no image size (image_width and image_height)")
        size = [int(vals[0]), int(vals[1])]
    return size


def load_camera_file(path) -> Camera:
    """Read a camera file: ROS ``camera_info`` YAML (``image_width``, ``image_height``,
    ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``), OpenCV FileStorage
    YAML / JSON / XML as written after ``cv2.calibrateCamera`` (``camera_matrix``,
    ``distortion_coefficients``, ``image_width``, ``image_height``; ``cameraMatrix`` / ``K`` and
    ``distCoeffs`` / ``D`` also accepted), or markerdepth's own JSON (``width, height, fx, fy,
    cx, cy, dist, model``). Raises ``InputError`` naming the file and the problem."""
    from pathlib import Path

    p = Path(path)
    src = f"camera file {p}"
    if not p.is_file():
        raise InputError(f"{src}: not found")
    try:
        raw = p.read_bytes()
        text = raw.decode("utf-8-sig")  # a leading byte-order mark (Windows editors) is not content
    except UnicodeDecodeError:
        raise InputError(f"{src}: not UTF-8 text") from None
    except OSError as e:
        raise InputError(f"{src}: cannot be read ({e.strerror})") from None
    if len(raw) > 1 << 20:
        raise InputError(f"{src}: {len(raw)} bytes is too large for a camera file")
    stripped = text.lstrip()
    if not stripped:
        raise InputError(f"{src}: the file is empty")
    if stripped[0] in "{[":
        from ..config import loads_json

        obj = loads_json(text, src)  # a key given twice is refused, not silently the last
        if not isinstance(obj, dict):
            raise InputError(f"{src}: expected a JSON object, got a {type(obj).__name__}")
        if "fx" in obj:
            return Camera.from_dict(obj, src)
    # OpenCV's parser reports some malformed files as a cv2.error, others as a SystemError (an error
    # set inside the binding): both are this file's fault and are named as such
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
                             | (cv2.FILE_STORAGE_FORMAT_JSON if stripped.startswith("{") else 0))
    except (cv2.error, SystemError) as e:
        raise InputError(f"{src}: not a YAML, JSON or XML camera file ({str(e).strip().splitlines()[-1][:160]})") from None
    try:
        if not fs.isOpened():
            raise InputError(f"{src}: not a YAML, JSON or XML camera file")
        root = fs.root()
        if not root.isMap():
            raise InputError(f"{src}: expected a map of keys (camera_matrix, distortion_coefficients, ...)")
        fx, fy, cx, cy = _fs_camera_matrix(root, src)
        dk = next((k for k in _D_KEYS if not root.getNode(k).isNone()), None)
        dist = _fs_numbers(root.getNode(dk), dk, src) if dk else []
        mnode = root.getNode("distortion_model")
        if not mnode.isNone() and not mnode.isString():
            raise InputError(f"{src}: distortion_model is not a name (plumb_bob, rational_polynomial, equidistant, ...)")
        model = mnode.string() if not mnode.isNone() else PINHOLE
        size = _fs_image_size(root, src)
    except (cv2.error, SystemError) as e:
        raise InputError(f"{src}: not a camera file OpenCV can read ({str(e).strip().splitlines()[-1][:160]})") from None
    finally:
        fs.release()
    # ROS writes 8 rational coefficients as given; some tools pad the 5 with zeros: drop them
    while len(dist) > 5 and len(dist) not in _N_DIST[_MODEL_NAMES.get(model.lower(), PINHOLE)] and dist[-1] == 0.0:
        dist = dist[:-1]
    return Camera(size[0], size[1], fx, fy, cx, cy, dist, model, src)


def save_camera_file(camera: Camera, path, rms_px: float | None = None, extra: dict | None = None) -> None:
    """Write ``camera`` as an OpenCV FileStorage file (YAML for ``.yaml`` / ``.yml``, JSON for
    ``.json``, XML for ``.xml``) with the keys ``cv2.calibrateCamera`` users write, plus
    ``distortion_model`` (ROS' name) and optionally the calibration's RMS reprojection error.
    Written atomically."""
    from pathlib import Path

    from ..atomic import atomic_write_bytes

    p = Path(path)
    ext = p.suffix.lower()
    if ext not in (".yaml", ".yml", ".json", ".xml"):
        raise InputError(f"{p}: a camera file must end in .yaml, .yml, .json or .xml")
    fmt = {".json": cv2.FILE_STORAGE_FORMAT_JSON, ".xml": cv2.FILE_STORAGE_FORMAT_XML}.get(ext,
                                                                                         cv2.FILE_STORAGE_FORMAT_YAML)
    fs = cv2.FileStorage(f"camera{ext}", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | fmt)
    fs.write("image_width", int(camera.width))
    fs.write("image_height", int(camera.height))
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_model", "equidistant" if camera.model == FISHEYE else
             ("rational_polynomial" if len(camera.dist) > 5 else "plumb_bob"))
    fs.write("distortion_coefficients", np.asarray(camera.dist or (0.0,) * 5, np.float64).reshape(1, -1))
    if rms_px is not None:
        fs.write("rms_reprojection_error_px", float(rms_px))
    for k, v in (extra or {}).items():
        fs.write(k, v)
    text = fs.releaseAndGetString()
    atomic_write_bytes(p, text.encode("utf-8"))
