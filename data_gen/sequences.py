"""Synthetic frame sequences with true trajectories, and room views with several markers.

* Camera paths (marker fixed): ``line_path``, ``circle_path``, ``trolley_path`` give camera
  centres in the issue-facing marker frame (x right, y down, z OUT of the face, as in
  ``markerdepth.apps.trajectory``); ``look_at_poses`` turns them into marker -> camera poses
  ``{"R", "t"}`` of a camera looking at the marker (pan-only for a camera at the marker's
  height, as on the GFV paper's trolley).
* Object paths (camera fixed): ``object_poses`` moves the marker along a path given in the
  camera frame, slowly turning.
* Corrupted frames: ``decoy_pose`` hides the real marker and shows a smaller copy elsewhere
  (drawn farther away along another line of sight, so it looks ``scale`` times smaller); the
  frame's truth stays the real marker's, ``corrupted`` marks it.
* ``render_sequence`` yields ``(image, record)`` one frame at a time (deterministic per seed);
  ``write_sequence`` stores JPEG frames (or an MJPG/mp4 video) and ``truth.jsonl``.
* Rooms: ``room_view`` renders several different markers (one ``SceneRenderer`` each) seen
  from a camera inside the room into one image, with every marker's label.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from markerdepth.apps.trajectory import camera_in_marker
from markerdepth.atomic import atomic_write, atomic_write_bytes
from markerdepth.errors import InputError
from markerdepth.geometry.planar import (edge_lengths, is_convex, marker_object_points, project_points,
                                         rotation_from_angles)

from .compose import outline
from .photometric import apply_photometric, sample_photometric

FLIP_Z = np.array([1.0, 1.0, -1.0])


# --------------------------------------------------------------------------- paths
def line_path(n: int, start, end) -> np.ndarray:
    """``n`` camera centres evenly from ``start`` to ``end`` (issue marker frame), ``(n, 3)``."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    s = np.linspace(0.0, 1.0, int(n))[:, None]
    return a + s * (b - a)


def circle_path(n: int, radius: float, centre=(0.0, 0.0, 1.5), plane: str = "xz", turns: float = 1.0) -> np.ndarray:
    """``n`` points on a circle of ``radius`` about ``centre`` in the ``"xz"`` (horizontal,
    a trolley or robot) or ``"xy"`` (parallel to the marker) plane, ``(n, 3)``."""
    phi = 2 * math.pi * turns * np.arange(int(n)) / int(n)
    c = np.asarray(centre, float)
    if plane == "xz":
        off = np.stack([np.cos(phi), np.zeros_like(phi), np.sin(phi)], axis=1)
    elif plane == "xy":
        off = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    else:
        raise InputError(f"plane: {plane!r} is not 'xz' or 'xy'")
    return c + radius * off


def trolley_path(n: int, depth_m: float = 2.0, half_width_m: float = 0.8, wobble_m: float = 0.1) -> np.ndarray:
    """The GFV paper's trolley: the camera rolls across the marker at about ``depth_m`` (x
    from ``-half_width_m`` to ``+half_width_m``, a gentle S in depth), at the marker's height,
    so that looking at the marker is a pan-only rotation, ``(n, 3)``."""
    s = np.linspace(-1.0, 1.0, int(n))
    return np.stack([half_width_m * s, np.zeros_like(s), depth_m + wobble_m * np.sin(math.pi * s)], axis=1)


def look_at_poses(cameras, target=(0.0, 0.0, 0.0), roll_deg=0.0) -> list[dict]:
    """Marker -> camera poses ``{"R", "t"}`` of cameras at ``cameras: (n, 3)`` (issue frame)
    looking at ``target`` (issue frame), camera x level (perpendicular to the marker's y)."""
    out = []
    tgt = np.asarray(target, float) * FLIP_Z
    for k, c in enumerate(np.asarray(cameras, float)):
        ci = c * FLIP_Z  # internal marker frame, z into the face
        z = tgt - ci
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        if np.linalg.norm(x) < 1e-9:
            raise InputError(f"cameras[{k}]: looking straight along the marker's y axis")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        roll = float(np.broadcast_to(roll_deg, (len(cameras),))[k])
        if roll:
            R = rotation_from_angles(0.0, 0.0, roll).T @ R
        out.append({"R": R, "t": -R @ ci})
    return out


def object_poses(centres, max_turn_deg: float = 25.0) -> list[dict]:
    """A marker moving along ``centres: (n, 3)`` (camera frame, m) before a fixed camera,
    its pan swinging smoothly within +-``max_turn_deg``; poses ``{"R", "t"}``."""
    c = np.asarray(centres, float)
    s = np.linspace(0.0, 2 * math.pi, len(c))
    return [{"R": rotation_from_angles(0.3 * max_turn_deg * math.sin(2 * a), max_turn_deg * math.sin(a), 0.0),
             "t": c[i].copy()} for i, a in enumerate(s)]


def decoy_pose(pose: dict, intr, size: tuple[int, int], rng: np.random.Generator, width_m: float,
               height_m: float, scale=(0.4, 0.7), min_shift_frac: float = 0.25, tries: int = 200) -> dict:
    """A smaller copy of the marker elsewhere in the image: same attitude, ``1/scale`` times
    farther along another line of sight at least ``min_shift_frac`` of the image width away
    from the real marker. Raises ``InputError`` when no such place fits in the image."""
    W, H = size
    fx, fy, cx, cy = (float(v) for v in intr)
    obj = marker_object_points(width_m, height_m)
    true_c = project_points(obj, pose["R"], pose["t"], intr).mean(axis=0)
    rng_m = float(np.linalg.norm(pose["t"]))
    for _ in range(tries):
        s = rng.uniform(*scale)
        u, v = rng.uniform(0.1 * W, 0.9 * W), rng.uniform(0.1 * H, 0.9 * H)
        if math.hypot(u - true_c[0], v - true_c[1]) < min_shift_frac * W:
            continue
        d = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        t = d / np.linalg.norm(d) * rng_m / s
        q = project_points(obj, pose["R"], t, intr)
        if is_convex(q) and edge_lengths(q).min() >= 8 and q.min() >= 2 and q[:, 0].max() <= W - 3 and q[:, 1].max() <= H - 3:
            return {"R": pose["R"].copy(), "t": t, "scale": s}
    raise InputError("decoy_pose: no place for a decoy inside the image")


def corrupt_mask(n: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """``(n,)`` bool, exactly ``round(fraction * n)`` frames marked corrupted at random."""
    k = int(round(float(fraction) * n))
    m = np.zeros(int(n), bool)
    m[rng.choice(int(n), k, replace=False)] = True
    return m


# ------------------------------------------------------------------------- sequences
@dataclass
class SequenceFrame:
    frame: int
    corrupted: bool
    camera_in_marker_m: list  # truth, issue frame (mode camera)
    marker_in_camera_m: list  # truth (mode object)
    label: dict  # the renderer's label of what was drawn (the decoy in corrupted frames)

    def to_json(self) -> dict:
        return {"frame": self.frame, "corrupted": self.corrupted, "camera_in_marker_m": self.camera_in_marker_m,
                "marker_in_camera_m": self.marker_in_camera_m, "label": self.label}


def render_sequence(renderer, poses: list[dict], intr, corrupted=None, seed: int = 0,
                    damage: bool = True, distractors: bool = False) -> Iterator[tuple[np.ndarray, SequenceFrame]]:
    """Render ``poses`` one frame at a time: ``(BGR image, SequenceFrame)``.

    ``corrupted: (n,)`` bool marks frames where the real marker is hidden and a smaller decoy
    is drawn (``decoy_pose``). Frame ``i`` uses ``default_rng([seed, i])``: deterministic and
    independent of the others. Distractors are off by default (a sequence's background should
    not jump from frame to frame; the renderer draws a new one per call).
    """
    n = len(poses)
    bad = np.zeros(n, bool) if corrupted is None else np.asarray(corrupted, bool)
    if bad.shape != (n,):
        raise InputError(f"corrupted: expected {n} flags, got {bad.shape}")
    size = renderer.config.image_size
    for i, pose in enumerate(poses):
        rng = np.random.default_rng([int(seed), i])
        draw = [decoy_pose(pose, intr, size, rng, renderer.width_m, renderer.height_m)] if bad[i] else [pose]
        img, label = renderer.render(draw, rng, intrinsics=intr, damage=damage, distractors=distractors)
        R, t = np.asarray(pose["R"]), np.asarray(pose["t"])
        rec = SequenceFrame(i, bool(bad[i]), camera_in_marker(R, t)[0].tolist(), t.tolist(), label)
        yield img, rec


def write_sequence(out_dir, frames: Iterator, video: str | None = None, fps: float = 15.0,
                   jpeg_quality: int = 92) -> Path:
    """Store rendered frames: ``out_dir/frames/frame_000000.jpg`` ... (or, with ``video`` a
    file name ending .avi/.mp4, one video file) and ``out_dir/truth.jsonl``. Returns the frames
    folder or the video path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = None
    target = out / (video if video else "frames")
    if not video:
        target.mkdir(exist_ok=True)
    with atomic_write(out / "truth.jsonl", "w") as fh:
        for img, rec in frames:
            if video:
                if writer is None:
                    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if target.suffix.lower() == ".avi" else "mp4v"))
                    writer = cv2.VideoWriter(str(target), fourcc, float(fps), (img.shape[1], img.shape[0]))
                    if not writer.isOpened():
                        raise InputError(f"{target}: OpenCV cannot write this video format")
                writer.write(img)
            else:
                ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                atomic_write_bytes(target / f"frame_{rec.frame:06d}.jpg", enc.tobytes())
            fh.write(json.dumps(rec.to_json()) + "\n")
    if writer is not None:
        writer.release()
    return target


# ------------------------------------------------------------------------------ rooms
@dataclass
class WallMarker:
    """A marker in a room: centre ``position`` (room frame, z up), ``rotation`` internal marker
    frame -> room (see ``markerdepth.apps.locate.rotation_from_normal``)."""

    name: str
    position: np.ndarray
    rotation: np.ndarray
    width_m: float
    height_m: float


def camera_in_room(position, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """Rotation camera -> room of a level camera at ``position`` looking along compass
    ``yaw_deg`` (0 = +x, 90 = +y), tilted up by ``pitch_deg``. Room z is up."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(y) * math.cos(p), math.sin(y) * math.cos(p), math.sin(p)])
    right = np.array([math.sin(y), -math.cos(y), 0.0])
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def marker_pose_in_camera(m: WallMarker, cam_pos, R_cr) -> dict:
    """Pose ``{"R", "t"}`` (marker -> camera) of wall marker ``m`` seen from a camera at
    ``cam_pos`` with rotation camera -> room ``R_cr``."""
    return {"R": R_cr.T @ m.rotation, "t": R_cr.T @ (np.asarray(m.position, float) - np.asarray(cam_pos, float))}


def visible(m: WallMarker, pose: dict, intr, size, margin: float = 4.0) -> bool:
    """The marker faces the camera and lies wholly inside the image."""
    W, H = size
    pc = marker_object_points(m.width_m, m.height_m) @ pose["R"].T + pose["t"]
    if np.any(pc[:, 2] <= 0.05) or float(pose["R"][:, 2] @ pose["t"]) <= 0:
        return False
    q = project_points(marker_object_points(m.width_m, m.height_m), pose["R"], pose["t"], intr)
    return bool(q.min() >= margin and q[:, 0].max() <= W - 1 - margin and q[:, 1].max() <= H - 1 - margin
                and edge_lengths(q).min() >= 10)


def room_view(renderers: dict, markers: list, cam_pos, R_cr, intr, rng: np.random.Generator,
              damage: bool = True) -> tuple[np.ndarray, dict]:
    """One image of a room with several different markers (``renderers[name]`` draws marker
    ``name``; each marker's template is warped at its true pose).

    The first visible marker is drawn by its renderer with background and distractors, the
    others are warped onto that image (template outline convention of ``data_gen.compose``),
    then camera damage is applied once. Returns ``(BGR image, {name: label})`` with a label
    (``corners_px``, ``range_m``, ``position_m``, ``rotation``) for every visible marker.
    """
    size = next(iter(renderers.values())).config.image_size
    W, H = size
    seen = []
    for m in markers:
        pose = marker_pose_in_camera(m, cam_pos, R_cr)
        if m.name in renderers and visible(m, pose, intr, size):
            seen.append((m, pose))
    if not seen:
        raise InputError("room_view: no marker is visible from this camera")
    first, pose0 = seen[0]
    img, _ = renderers[first.name].render([pose0], rng, intrinsics=intr, damage=False, distractors=True)
    labels = {}
    for m, pose in seen:
        q = project_points(marker_object_points(m.width_m, m.height_m), pose["R"], pose["t"], intr)
        if m is not first:
            tpl = renderers[m.name].template
            th, tw = tpl.shape[:2]
            Hm = cv2.getPerspectiveTransform(outline(tw, th).astype(np.float32), q.astype(np.float32))
            scale = math.sqrt(max(float(abs(np.linalg.det(Hm[:2, :2]))), 1e-12))
            src = cv2.GaussianBlur(tpl, (0, 0), 0.5 / scale) if scale < 0.7 else tpl  # anti-alias
            mask = cv2.warpPerspective(np.full((th, tw), 255, np.uint8), Hm, (W, H), flags=cv2.INTER_LINEAR)
            warped = cv2.warpPerspective(src, Hm, (W, H), flags=cv2.INTER_LINEAR)
            a = (mask.astype(np.float32) / 255.0)[..., None]
            img = (warped * a + img * (1 - a)).astype(np.uint8)
        labels[m.name] = {"corners_px": q.tolist(), "range_m": float(np.linalg.norm(pose["t"])),
                          "position_m": pose["t"].tolist(), "rotation": pose["R"].tolist()}
    if damage:
        cfg = renderers[first.name].config
        params = sample_photometric(rng, cfg)
        img, _ = apply_photometric(img.astype(np.float32) / 255.0, params, rng, renderers[first.name].noise_bank)
    return img, labels
