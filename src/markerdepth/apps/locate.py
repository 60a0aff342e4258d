"""The camera's position in a room from markers of known position (pure NumPy).

Room map (JSON, see docs/trajectories.md)::

    {"markers": [{"name": "clock", "position_m": [x, y, z],
                  "normal": [nx, ny, nz],        # optional: out of the face, into the room
                  "rotation": [[...], [...], [...]],  # optional: marker -> room (3x3)
                  "model": "clock.onnx"}],       # optional
     "bounds_m": {"min": [x, y, z], "max": [x, y, z]},   # optional: the room's box
     "camera_height_m": 0.5,                     # optional: camera z (room z is up) ...
     "camera_height_sigma_m": 0.05}              # ... known to this sigma (default 0.05)

``rotation`` maps our internal marker frame (x right, y down, z INTO the face, as in
``markerdepth.geometry.planar``) to the room frame. With only ``normal``, a marker is taken to hang
upright (its y axis points down, room z up) to build the rotation.

Methods
-------
* ``multilateration``: weighted nonlinear least squares (Levenberg-Marquardt from linearised
  starts) on the ranges of 3+ markers; where the runtime gives each marker's direction in the
  camera frame, the angles between pairs of markers seen from the camera are added as
  rotation-free residuals ("+bearings"), and the handedness of marker triples resolves the
  mirror ambiguity. Otherwise the mirror image through the markers' plane (always there with
  3 markers) is resolved by the room-side rules: the camera is in front of every marker of
  known normal, inside ``bounds_m``, closest to ``camera_height_m``. A known camera height
  also enters the fit as one more residual (robot cameras ride at a fixed height). Covariance
  ``(J^T J)^-1`` of the sigma-weighted residuals (unscaled: the per-marker sigmas are taken at
  their word). One wrong marker: a chi-square test (99 %) on the fit; when it fails, the
  leave-one-out subsets are solved and the best one that passes its own test is kept.
* ``marker-pose``: one marker of known orientation gives the full pose:
  ``p = m + R_m c`` with ``c = -R^T t`` the camera in the marker frame.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import check_keys, loads_json, real, reals
from ..errors import InputError
from ..formats.labels import read_text
from ..geometry.lsq import levenberg_marquardt

DEFAULT_ANGLE_SIGMA_RAD = 0.003  # 1-sigma of the angle between two markers' directions
DEFAULT_ROT_SIGMA_RAD = 0.03  # 1-sigma of a single marker's orientation (homography pose)
CHI2_P = 0.99


# ------------------------------------------------------------------------------ room map
@dataclass
class RoomMarker:
    name: str
    position: np.ndarray  # (3,) room frame, m
    rotation: np.ndarray | None = None  # (3, 3) internal marker frame -> room
    normal: np.ndarray | None = None  # (3,) unit, out of the face into the room
    model: str | None = None


@dataclass
class RoomMap:
    markers: list
    bounds: tuple | None = None  # (min (3,), max (3,))
    camera_height_m: float | None = None
    camera_height_sigma_m: float = 0.05
    path: Path | None = None

    def get(self, name: str) -> RoomMarker | None:
        return next((m for m in self.markers if m.name == name), None)


MAP_KEYS = ("markers", "bounds_m", "camera_height_m", "camera_height_sigma_m")
MARKER_KEYS = ("name", "position_m", "normal", "rotation", "model")
# A marker given both a rotation and a normal: they must agree to this angle (the rotation's
# face normal is -R[:, 2]); beyond it the map contradicts itself
NORMAL_AGREE_DEG = 1.0


def _vec3(value, where: str) -> np.ndarray:
    return reals(value, where, shape=(3,))  # [true, false, 1.5] or ["0", ...] are no position


def rotation_from_normal(normal, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation (internal marker frame -> room) of an upright marker facing ``normal``.

    Marker z (into the face) = -normal, marker y (down its height) = -up made orthogonal,
    x = y cross z. Raises ``InputError`` for a vertical normal (orientation undefined).
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = -n
    y = -np.asarray(up, dtype=np.float64)
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-6:
        raise InputError("normal: a marker facing straight up or down has no upright orientation; give 'rotation'")
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


def _room_marker(m, where: str, names: set) -> RoomMarker:
    """One entry of a room map's ``markers`` (its name added to ``names``; a repeat is refused)."""
    if not isinstance(m, dict):
        raise InputError(f"{where}: expected an object")
    check_keys(m, MARKER_KEYS, where)
    if "name" not in m or not isinstance(m["name"], str) or not m["name"]:
        raise InputError(f"{where}: missing key 'name' (a non-empty string)")
    if m["name"] in names:
        raise InputError(f"{where}: duplicate name {m['name']!r}")
    names.add(m["name"])
    if "position_m" not in m:
        raise InputError(f"{where} ({m['name']}): missing key 'position_m'")
    pos = _vec3(m["position_m"], f"{where}.position_m")
    rot = normal = None
    if m.get("rotation") is not None:
        rot = reals(m["rotation"], f"{where}.rotation", shape=(3, 3))
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
            raise InputError(f"{where}.rotation: not a rotation matrix (orthonormal, det +1)")
        normal = -rot[:, 2]
    if m.get("normal") is not None:
        given = _vec3(m["normal"], f"{where}.normal")
        if np.linalg.norm(given) < 1e-9:
            raise InputError(f"{where}.normal: must not be zero")
        given = given / np.linalg.norm(given)
        if rot is not None:
            angle = math.degrees(math.acos(float(np.clip(given @ normal, -1.0, 1.0))))
            if angle > NORMAL_AGREE_DEG:
                raise InputError(f"{where}: normal {m['normal']!r} and rotation disagree by {angle:.1f} degrees "
                                 f"(the rotation's face normal is {np.round(normal, 4).tolist()}); give one of them")
        else:
            normal = given
            if abs(normal[2]) < 0.999:
                rot = rotation_from_normal(normal)
    model = m.get("model")
    if model is not None and not isinstance(model, str):
        raise InputError(f"{where}.model: expected a file name")
    return RoomMarker(m["name"], pos, rot, normal, model)


def parse_room_map(obj, source: str = "room map") -> RoomMap:
    """Validate a decoded room-map object; errors name the key."""
    if not isinstance(obj, dict):
        raise InputError(f"{source}: expected a JSON object with a 'markers' list")
    if "markers" not in obj:
        raise InputError(f"{source}: missing key 'markers'")
    check_keys(obj, MAP_KEYS, source)  # a misspelt optional key (camera_heigth_m) is not silently dropped
    if not isinstance(obj["markers"], list) or not obj["markers"]:
        raise InputError(f"{source}: 'markers' must be a non-empty list")
    markers, names = [], set()
    for i, m in enumerate(obj["markers"]):
        markers.append(_room_marker(m, f"{source}: markers[{i}]", names))
    bounds = None
    if obj.get("bounds_m") is not None:
        b = obj["bounds_m"]
        if not isinstance(b, dict) or "min" not in b or "max" not in b:
            raise InputError(f"{source}: bounds_m must be an object with keys 'min' and 'max'")
        lo, hi = _vec3(b["min"], f"{source}: bounds_m.min"), _vec3(b["max"], f"{source}: bounds_m.max")
        if np.any(hi <= lo):
            raise InputError(f"{source}: bounds_m.max must exceed bounds_m.min on every axis")
        bounds = (lo, hi)
    height = obj.get("camera_height_m")
    if height is not None:
        height = real(height, f"{source}: camera_height_m")
    hs = real(obj.get("camera_height_sigma_m", 0.05), f"{source}: camera_height_sigma_m", positive=True)
    return RoomMap(markers, bounds, height, hs)


def read_room_map(path) -> RoomMap:
    """Read a room-map JSON file (format in the module docstring)."""
    p = Path(path)
    obj = loads_json(read_text(p, "room map"), f"{p}: room map")  # a key given twice is refused
    room = parse_room_map(obj, str(p))
    room.path = p
    return room


# ---------------------------------------------------------------------- observations
@dataclass
class Observation:
    """One marker seen from the camera: its range and, when known, direction and pose."""

    name: str
    range_m: float
    range_sigma_m: float
    direction: np.ndarray | None = None  # (3,) unit, marker centre in the camera frame
    rotation: np.ndarray | None = None  # (3, 3) marker -> camera (internal marker frame)

    def __post_init__(self):  # checked when made: a range of -2 m or True is no observation
        where = f"observation {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"observation: name {self.name!r} is not a marker name")
        self.range_m = real(self.range_m, f"{where}: range_m", positive=True)
        self.range_sigma_m = real(self.range_sigma_m, f"{where}: range_sigma_m", positive=True)
        if self.direction is not None:
            d = reals(self.direction, f"{where}: direction", shape=(3,))
            if abs(float(np.linalg.norm(d)) - 1.0) > 1e-3:
                raise InputError(f"{where}: direction is not a unit vector")
            self.direction = d
        if self.rotation is not None:
            R = reals(self.rotation, f"{where}: rotation", shape=(3, 3))
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
                raise InputError(f"{where}: rotation is not a rotation matrix (orthonormal, det +1)")
            self.rotation = R


def observation_from_result(name: str, result: dict) -> Observation | None:
    """An ``Observation`` from a runtime result (a ``RangeResult`` or its dict, as the results
    files hold it), or None when the marker was not found."""
    found = result.get("found")
    if not isinstance(found, bool):  # "false" is a string, and truthy: never guess
        raise InputError(f"{name}: found {found!r} is not true or false")
    if not found or result.get("range_m") is None:
        return None
    rng = real(result["range_m"], f"{name}: range_m", positive=True)
    sig = result.get("range_sigma_m")
    sig = real(sig, f"{name}: range_sigma_m") if sig is not None else 0.0
    sig = sig if sig > 0 else 0.02 * rng
    direction = rotation = None
    if result.get("position_m") is not None:
        v = reals(result["position_m"], f"{name}: position_m", shape=(3,))
        if np.linalg.norm(v) > 0:
            direction = v / np.linalg.norm(v)
    if result.get("rotation") is not None:
        rotation = reals(result["rotation"], f"{name}: rotation", shape=(3, 3))
    return Observation(name, rng, max(sig, 1e-4 * rng), direction, rotation)


# ---------------------------------------------------------------------------- result
@dataclass
class LocateResult:
    position: np.ndarray  # (3,)
    covariance: np.ndarray  # (3, 3)
    method: str
    markers_used: list
    markers_rejected: list = field(default_factory=list)
    chi2: float | None = None
    dof: int | None = None
    consistent: bool = True
    notes: list = field(default_factory=list)

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def to_json(self) -> dict:
        out = {"position_m": [round(float(v), 6) for v in self.position],
               "sigma_m": [round(float(v), 6) for v in self.sigma],
               "covariance_m2": np.round(self.covariance, 9).tolist(),
               "markers_used": list(self.markers_used), "markers_rejected": list(self.markers_rejected),
               "method": self.method, "consistent": self.consistent}
        if self.chi2 is not None:
            out.update(chi2=round(float(self.chi2), 4), dof=self.dof)
        if self.notes:
            out["notes"] = list(self.notes)
        return out


def chi2_ppf(p: float, k: int) -> float:
    """Wilson-Hilferty approximation of the chi-square quantile (k >= 1 degrees of freedom)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(p)
    a = 2.0 / (9.0 * k)
    return k * (1.0 - a + z * math.sqrt(a)) ** 3


# -------------------------------------------------------------------- multilateration
def _pairs(n: int) -> list:
    return list(itertools.combinations(range(n), 2))


def _residuals(p, M, rho, sig, U, asig, height=None) -> np.ndarray:
    d = M - p[None, :]
    dist = np.linalg.norm(d, axis=1)
    r = [(dist - rho) / sig]
    if height is not None:
        r.append(np.array([(p[2] - height[0]) / height[1]]))
    if U is not None:
        dn = d / np.maximum(dist, 1e-12)[:, None]
        pr = _pairs(len(M))
        if pr:
            i, j = np.array(pr).T
            ang = np.arccos(np.clip(np.sum(dn[i] * dn[j], axis=1), -1.0, 1.0))
            meas = np.arccos(np.clip(np.sum(U[i] * U[j], axis=1), -1.0, 1.0))
            r.append((ang - meas) / asig)
    return np.concatenate(r)


def _jacobian(p, args, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        cols.append((_residuals(p + e, *args) - _residuals(p - e, *args)) / (2 * h))
    return np.stack(cols, axis=1)


def _lm(p0, args, iters: int = 100) -> tuple[np.ndarray, float]:
    """The camera position from ``p0`` by the package's one Levenberg-Marquardt solver
    (``lsq.levenberg_marquardt``): ``(position (3,), sum of squared residuals)``."""
    res = levenberg_marquardt(lambda p: _residuals(p, *args), lambda p: _jacobian(p, args), p0, max_iter=iters,
                              gtol=1e-12, ftol=1e-12, xtol=1e-10)
    return res.params, res.ssr


def linear_starts(M, rho) -> list:
    """Linearised multilateration starts, ``M: (N, 3)``, ``rho: (N,)``.

    Subtracting the first sphere's equation from the others gives a linear system; with
    markers spanning 3-D it has one solution, which is returned with the two points mirrored
    through the markers' best-fit plane (for coplanar or nearly coplanar markers, whose
    solution lies on a line through that plane).
    """
    M = np.asarray(M, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    c = M.mean(axis=0)
    _, s, vt = np.linalg.svd(M - c)
    normal = vt[-1]
    A = 2.0 * (M[1:] - M[0])
    b = np.sum(M[1:] ** 2, axis=1) - np.sum(M[0] ** 2) - rho[1:] ** 2 + rho[0] ** 2
    starts = []
    if len(M) >= 4 and s[-1] > 0.05 * s[0]:
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        starts.append(x)
    x0, *_ = np.linalg.lstsq(A, b, rcond=1e-3)  # min-norm: in-plane part
    x0 = x0 - ((x0 - c) @ normal) * normal
    h2 = float(np.mean(rho ** 2 - np.sum((M - x0) ** 2, axis=1)))
    h = math.sqrt(max(h2, 0.0)) or 0.1 * float(np.mean(rho))
    starts += [x0 + h * normal, x0 - h * normal]
    return starts


def _chirality_score(p, M, U) -> float:
    """Fraction of well-conditioned marker triples whose handedness from ``p`` matches the
    measured directions (1 = all match, 0 = mirror image); NaN when none is conditioned."""
    d = M - p
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    hits, tot = 0, 0
    for i, j, k in itertools.combinations(range(len(M)), 3):
        du = np.linalg.det(np.stack([U[i], U[j], U[k]]))
        dm = np.linalg.det(np.stack([d[i], d[j], d[k]]))
        if abs(du) > 1e-3 and abs(dm) > 1e-3:
            tot += 1
            hits += int(np.sign(du) == np.sign(dm))
    return hits / tot if tot else float("nan")


def _plausibility(p, room: RoomMap | None, markers, U) -> tuple:
    """Sort key (lower = more plausible) from the room-side rules."""
    key = []
    if U is not None and len(markers) >= 3:
        cs = _chirality_score(p, np.stack([m.position for m in markers]), U)
        key.append(0.0 if math.isnan(cs) else -cs)
    behind = sum(1 for m in markers if m.normal is not None and float(m.normal @ (p - m.position)) <= 0)
    key.append(behind)
    if room is not None and room.bounds is not None:
        lo, hi = room.bounds
        key.append(float(np.sum(np.clip(lo - p, 0, None) + np.clip(p - hi, 0, None))))
    if room is not None and room.camera_height_m is not None:
        key.append(round(abs(float(p[2]) - room.camera_height_m), 2))
    return tuple(key)


def multilaterate(markers, obs, room: RoomMap | None = None, use_bearings: bool = True,
                  angle_sigma_rad: float = DEFAULT_ANGLE_SIGMA_RAD) -> LocateResult:
    """Weighted nonlinear least squares on 3+ markers' ranges (and pairwise bearing angles).

    ``markers``: RoomMarker list, ``obs``: Observation list in the same order. Raises
    ``InputError`` for fewer than three markers, or when a mirror ambiguity is left that
    no room-side rule resolves.
    """
    n = len(obs)
    if n < 3 or len(markers) != n:
        raise InputError(f"multilateration needs three or more markers, got {n}")
    M = np.stack([m.position for m in markers])
    rho = np.array([o.range_m for o in obs], dtype=np.float64)
    sig = np.array([o.range_sigma_m for o in obs], dtype=np.float64)
    U = None
    if use_bearings and all(o.direction is not None for o in obs):
        U = np.stack([o.direction for o in obs])
    height = None
    if room is not None and room.camera_height_m is not None:
        height = (room.camera_height_m, room.camera_height_sigma_m)
    args = (M, rho, sig, U, float(angle_sigma_rad), height)
    sols = []
    for s0 in linear_starts(M, rho):
        p, cost = _lm(s0, args)
        if not any(np.linalg.norm(p - q) < 1e-4 * (1 + np.mean(rho)) for q, _ in sols):
            sols.append((p, cost))
    nres = n + (len(_pairs(n)) if U is not None else 0) + (height is not None)
    dof = nres - 3
    notes = []
    ranked = sorted(sols, key=lambda pc: (_plausibility(pc[0], room, markers, U), pc[1]))
    best_p, best_c = ranked[0]
    J = _jacobian(best_p, args)
    cov = np.linalg.pinv(J.T @ J)
    sd = math.sqrt(max(float(np.trace(cov)), 1e-18))
    for q, c in ranked[1:]:
        same_key = _plausibility(q, room, markers, U) == _plausibility(best_p, room, markers, U)
        if same_key and c < best_c + 4.0 and np.linalg.norm(q - best_p) > 3.0 * sd and dof > 0:
            # Near-ambiguous (e.g. markers at similar heights, ranges only): keep the better
            # fit, widen the covariance to cover the other one, and say so.
            dq = q - best_p
            cov = cov + np.outer(dq, dq) / 4.0
            notes.append(f"the mirror position {np.round(q, 3).tolist()} fits almost as well "
                         f"(chi2 {c:.1f} vs {best_c:.1f}); sigma_m covers both")
            break
        if same_key and c < best_c + 4.0 and np.linalg.norm(q - best_p) > 3.0 * sd:
            raise InputError(
                f"{n} markers ({', '.join(o.name for o in obs)}) fit two mirror-image positions "
                f"{np.round(best_p, 3).tolist()} and {np.round(q, 3).tolist()}; add 'normal' or "
                "'rotation' to the markers, 'bounds_m' or 'camera_height_m' to the room map, or "
                "use more markers at different heights")
        if not same_key and c < best_c:
            notes.append(f"a better-fitting position {np.round(q, 3).tolist()} was ruled out by the room-side rules")
    method = "multilateration+bearings" if U is not None else "multilateration"
    return LocateResult(best_p, cov, method, [o.name for o in obs], chi2=best_c, dof=dof, notes=notes)


def locate_from_ranges(room: RoomMap, obs, use_bearings: bool = True,
                       angle_sigma_rad: float = DEFAULT_ANGLE_SIGMA_RAD, p_chi2: float = CHI2_P) -> LocateResult:
    """Multilateration robust to one wrong marker (chi-square test, then leave-one-out)."""
    markers = _match(room, obs)
    full = multilaterate(markers, obs, room, use_bearings, angle_sigma_rad)
    if full.dof > 0 and full.chi2 <= chi2_ppf(p_chi2, full.dof):
        return full
    if len(obs) >= 4:
        best = None
        for k in range(len(obs)):
            sub_o = obs[:k] + obs[k + 1:]
            sub_m = markers[:k] + markers[k + 1:]
            try:
                r = multilaterate(sub_m, sub_o, room, use_bearings, angle_sigma_rad)
            except InputError:
                continue
            if r.dof > 0 and r.chi2 <= chi2_ppf(p_chi2, r.dof) and (best is None or r.chi2 < best.chi2):
                best = r
                best.markers_rejected = [obs[k].name]
        if best is not None:
            best.notes.append(f"{best.markers_rejected[0]} is inconsistent with the other markers "
                              f"(chi2 {full.chi2:.1f} on {full.dof} dof with it)")
            return best
    if full.dof > 0:
        full.consistent = False
        full.notes.append(f"the markers disagree (chi2 {full.chi2:.1f} on {full.dof} dof) and no single "
                          "marker explains it; the position uses all of them")
    elif full.chi2 > chi2_ppf(p_chi2, 1):
        # no redundancy, yet the ranges do not meet: no point is at all of them (0.1 m from markers 4 m apart)
        full.consistent = False
        full.notes.append(f"the ranges cannot all hold (chi2 {full.chi2:.1f} with no redundancy): no point is at "
                          "these ranges from every marker; the position is the closest compromise")
    else:
        full.notes.append("no redundancy: three ranges fit exactly, a wrong marker cannot be detected")
    return full


def _match(room: RoomMap, obs) -> list:
    out = []
    for o in obs:
        m = room.get(o.name)
        if m is None:
            src = room.path or "room map"
            raise InputError(f"{src}: no marker named {o.name!r} (names: {', '.join(x.name for x in room.markers)})")
        out.append(m)
    return out


# ---------------------------------------------------------------- one-marker pose
def pose_from_marker(marker: RoomMarker, obs: Observation, rot_sigma_rad: float = DEFAULT_ROT_SIGMA_RAD,
                     t=None) -> LocateResult:
    """Camera position from one marker of known orientation.

    ``p = m + R_m (-R^T t)``: ``R`` (marker -> camera) and ``t = range * direction`` from the
    observation, ``R_m`` (marker -> room) from the map. Covariance: the range sigma along the
    line of sight and ``range * rot_sigma_rad`` across it (the marker's orientation error
    dominates there), turned into the room frame.
    """
    if marker.rotation is None:
        raise InputError(f"{marker.name}: the room map gives no orientation ('rotation' or 'normal')")
    if obs.rotation is None or obs.direction is None:
        raise InputError(f"{obs.name}: the observation has no pose (rotation and position)")
    tt = obs.range_m * obs.direction if t is None else np.asarray(t, dtype=np.float64)
    A = marker.rotation @ obs.rotation.T  # camera -> room
    p = marker.position - A @ tt
    u = obs.direction
    cov_c = obs.range_sigma_m ** 2 * np.outer(u, u) + (obs.range_m * rot_sigma_rad) ** 2 * (np.eye(3) - np.outer(u, u))
    return LocateResult(p, A @ cov_c @ A.T, "marker-pose", [obs.name])


def fuse(results: list, method: str) -> LocateResult:
    """Inverse-covariance weighted mean of independent position estimates."""
    infos = [np.linalg.inv(r.covariance) for r in results]
    cov = np.linalg.inv(sum(infos))
    p = cov @ sum(i @ r.position for i, r in zip(infos, results))
    return LocateResult(p, cov, method, [n for r in results for n in r.markers_used])


def locate_camera(room: RoomMap, observations, use_bearings: bool = True,
                  angle_sigma_rad: float = DEFAULT_ANGLE_SIGMA_RAD,
                  rot_sigma_rad: float = DEFAULT_ROT_SIGMA_RAD) -> LocateResult:
    """The camera's position from whatever was seen (``observations``: list, None = unseen).

    Three or more markers: ``locate_from_ranges``. One or two markers: the full pose from
    those of known orientation (fused). Otherwise ``InputError`` saying what is missing.
    """
    if not isinstance(room, RoomMap):
        raise InputError(f"room: expected a RoomMap (read_room_map), got {type(room).__name__}")
    obs = [o for o in observations if o is not None]
    bad = [type(o).__name__ for o in obs if not isinstance(o, Observation)]
    if bad:
        raise InputError(f"observations: expected Observation (observation_from_result), got {bad[0]}")
    _match(room, obs)  # a marker the map does not know: named first
    names = [o.name for o in obs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"observations: marker {twice[0]!r} is seen twice; one observation a marker")
    angle_sigma_rad = real(angle_sigma_rad, "angle_sigma_rad", positive=True)
    rot_sigma_rad = real(rot_sigma_rad, "rot_sigma_rad", positive=True)
    if len(obs) >= 3:
        return locate_from_ranges(room, obs, use_bearings, angle_sigma_rad)
    markers = _match(room, obs)
    posed = [pose_from_marker(m, o, rot_sigma_rad) for m, o in zip(markers, obs)
             if m.rotation is not None and o.rotation is not None and o.direction is not None]
    if not posed:
        seen = ", ".join(o.name for o in obs) or "none"
        flat = [m.name for m in markers if m.rotation is None and m.normal is not None]
        why = (f"; {', '.join(flat)} {'has' if len(flat) == 1 else 'have'} only a vertical normal, which leaves the "
               "turn about it open: give its 'rotation'" if flat else
               ": give 'rotation' or 'normal' for a marker in the room map")
        raise InputError(f"fewer than three usable markers (found: {seen}) and none of known orientation{why}, "
                         "or show more markers")
    if len(posed) == 1:
        return posed[0]
    return fuse(posed, "marker-pose-fused")
