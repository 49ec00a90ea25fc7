"""Synthetic footage with known camera motion: textured piecewise-planar worlds, ray cast.

``render_scene(name, ...)`` returns frames, the camera-to-world poses and the camera;
``write_scene`` writes them in the ../shared/data layout (video, ``groundtruth.tum``,
``camera.json``). World frame: z up; camera axes OpenCV (x right, y down, z forward).

Scenes
------
- ``corridor``: walking down a corridor with boxes, gentle yaw and pitch.
- ``pan``: pure rotation (pan and tilt) in a room, no translation.
- ``fast_turn``: turning at 6 degrees per frame while walking slowly.
- ``drone``: flying over a textured ground plane, looking obliquely down.
- ``moving_object``: walking in a room while a box moves across the view.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .core.lie import exp_so3
from .errors import OptionsError

__all__ = ["SCENES", "Plane", "SyntheticClip", "render_scene", "write_scene", "look_rotation"]


@dataclass(frozen=True)
class Plane:
    """A textured rectangle: ``origin + s1 e1 + s2 e2`` with ``|s1| <= half1``, ``|s2| <= half2``."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    half1: float
    half2: float
    seed: int
    scale: float = 1.0  # texture scale (metres per base cell)
    brightness: float = 1.0


@dataclass
class SyntheticClip:
    name: str
    frames: list  # gray uint8 (H, W)
    poses: np.ndarray  # (T, 4, 4) camera-to-world
    times: np.ndarray  # (T,)
    K: np.ndarray
    width: int
    height: int
    fps: float
    description: str = ""
    moving_mask: list = field(default_factory=list)


def look_rotation(forward, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along ``forward`` (OpenCV axes)."""
    f = np.asarray(forward, float)
    f = f / np.linalg.norm(f)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.column_stack([right, down, f])
    if roll:
        R = R @ exp_so3([0.0, 0.0, roll])
    return R


def _hash(ix, iy, seed):
    h = (ix.astype(np.uint32) * np.uint32(73856093)) ^ (iy.astype(np.uint32) * np.uint32(19349663)) \
        ^ np.uint32((seed * 83492791) & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return h.astype(np.float64) / 4294967296.0


def _value_noise(s1, s2, seed):
    i1 = np.floor(s1)
    i2 = np.floor(s2)
    f1 = s1 - i1
    f2 = s2 - i2
    f1 = f1 * f1 * (3 - 2 * f1)
    f2 = f2 * f2 * (3 - 2 * f2)
    a = i1.astype(np.int64)
    b = i2.astype(np.int64)
    v00 = _hash(a, b, seed)
    v10 = _hash(a + 1, b, seed)
    v01 = _hash(a, b + 1, seed)
    v11 = _hash(a + 1, b + 1, seed)
    return (v00 * (1 - f1) + v10 * f1) * (1 - f2) + (v01 * (1 - f1) + v11 * f1) * f2


def texture(s1, s2, seed, scale=1.0):
    """Multi-octave value noise in [0, 1] with detail from ``scale`` down to ``scale / 16`` metres."""
    out = np.zeros_like(s1)
    amp, total = 1.0, 0.0
    for octave in range(5):
        freq = (2.0 ** octave) / scale
        out += amp * _value_noise(s1 * freq + 17.3 * octave, s2 * freq - 5.1 * octave, seed + 7 * octave)
        total += amp
        amp *= 0.6
    out /= total
    return np.clip((out - 0.5) * 2.2 + 0.5, 0.0, 1.0)


def _box(centre, size, seed, scale=0.5):
    c = np.asarray(centre, float)
    sx, sy, sz = (0.5 * np.asarray(size, float)).tolist()
    X, Y, Z = np.eye(3)
    return [
        Plane(c + [sx, 0, 0], Y, Z, sy, sz, seed, scale), Plane(c - [sx, 0, 0], Y, Z, sy, sz, seed + 1, scale),
        Plane(c + [0, sy, 0], X, Z, sx, sz, seed + 2, scale), Plane(c - [0, sy, 0], X, Z, sx, sz, seed + 3, scale),
        Plane(c + [0, 0, sz], X, Y, sx, sy, seed + 4, scale), Plane(c - [0, 0, sz], X, Y, sx, sy, seed + 5, scale),
    ]


def _room(length, width, height, seed, x0=0.0):
    X, Y, Z = np.eye(3)
    cx = x0 + length / 2
    return [
        Plane(np.array([cx, 0, 0.0]), X, Y, length / 2, width / 2, seed, 0.8, 0.9),  # floor
        Plane(np.array([cx, 0, height]), X, Y, length / 2, width / 2, seed + 1, 0.8, 1.1),  # ceiling
        Plane(np.array([cx, width / 2, height / 2]), X, Z, length / 2, height / 2, seed + 2, 0.6),
        Plane(np.array([cx, -width / 2, height / 2]), X, Z, length / 2, height / 2, seed + 3, 0.6),
        Plane(np.array([x0, 0, height / 2]), Y, Z, width / 2, height / 2, seed + 4, 0.6),
        Plane(np.array([x0 + length, 0, height / 2]), Y, Z, width / 2, height / 2, seed + 5, 0.6),
    ]


def _render(planes, moving, R_wc, c, K, width, height, t):
    """Ray-cast one gray frame; ``moving`` = list of (planes, pose(t) -> (R, p)) objects."""
    Kinv = np.linalg.inv(K)
    u, v = np.meshgrid(np.arange(width) + 0.0, np.arange(height) + 0.0)
    rays_c = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
    d = rays_c @ R_wc.T  # world directions
    best_t = np.full(u.shape, np.inf)
    value = np.full(u.shape, 0.5)
    moving_hit = np.zeros(u.shape, bool)

    def cast(plist, origin, dirs, is_moving):
        nonlocal best_t, value, moving_hit
        for pl in plist:
            n = np.cross(pl.e1, pl.e2)
            denom = dirs @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = ((pl.origin - origin) @ n) / denom
            ok = (tt > 1e-6) & (tt < best_t) & (np.abs(denom) > 1e-9)
            if not ok.any():
                continue
            P = origin + tt[..., None] * dirs - pl.origin
            s1 = P @ pl.e1
            s2 = P @ pl.e2
            ok &= (np.abs(s1) <= pl.half1) & (np.abs(s2) <= pl.half2)
            if not ok.any():
                continue
            best_t = np.where(ok, tt, best_t)
            tex = texture(s1[ok], s2[ok], pl.seed, pl.scale) * pl.brightness
            value[ok] = tex
            moving_hit[ok] = is_moving

    cast(planes, c, d, False)
    for plist, pose in moving:
        Ro, po = pose(t)  # object-to-world
        cast(plist, Ro.T @ (c - po), d @ Ro, True)
    img = np.clip(value * 220 + 18, 0, 255).astype(np.uint8)
    return img, moving_hit


def _scene_definition(name: str):
    """Static planes, moving objects, camera path t -> (R_wc, c), duration scale, description."""
    if name == "corridor":
        planes = _room(40.0, 3.0, 2.6, 11, x0=-2.0) + _box([6, 0.9, 0.5], [0.8, 0.8, 1.0], 40) \
            + _box([10, -0.8, 0.6], [0.6, 0.6, 1.2], 50) + _box([14, 0.7, 0.4], [0.5, 0.7, 0.8], 60)

        def path(t):
            yaw = np.radians(10) * np.sin(2 * np.pi * 0.25 * t)
            pitch = np.radians(5) * np.sin(2 * np.pi * 0.4 * t + 0.5)
            f = [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
            return look_rotation(f), np.array([1.2 * t, 0.3 * np.sin(2 * np.pi * 0.2 * t), 1.5])
        return planes, [], path, "walking down a corridor (1.2 m/s) with boxes, yaw +-10 deg, pitch +-5 deg"
    if name == "pan":
        planes = _room(8.0, 7.0, 3.0, 21, x0=-4.0) + _box([2.0, 1.0, 0.5], [0.8, 0.8, 1.0], 70)

        def path(t):
            yaw = np.radians(25) * t
            pitch = np.radians(8) * np.sin(2 * np.pi * 0.3 * t)
            f = [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
            return look_rotation(f), np.array([0.0, 0.0, 1.5])
        return planes, [], path, "pure rotation: pan 25 deg/s with tilt +-8 deg, no translation"
    if name == "fast_turn":
        planes = _room(10.0, 10.0, 3.0, 31, x0=-5.0) + _box([2.5, 2.0, 0.5], [1, 1, 1], 80) \
            + _box([-2.0, -2.5, 0.6], [1.2, 0.8, 1.2], 90)

        def path(t):
            yaw = np.radians(180) * t  # 6 deg per frame at 30 fps
            f = [np.cos(yaw), np.sin(yaw), 0.0]
            return look_rotation(f), np.array([0.3 * t, 0.0, 1.5])
        return planes, [], path, "fast turn: 180 deg/s (6 deg/frame at 30 fps) while moving 0.3 m/s"
    if name == "drone":
        X, Y = np.eye(3)[:2]
        planes = [Plane(np.array([0.0, 0.0, 0.0]), X, Y, 400.0, 400.0, 41, 2.5)]

        def path(t):
            yaw = np.radians(5) * np.sin(2 * np.pi * 0.1 * t)
            f = [np.cos(yaw) * np.cos(np.radians(-60)), np.sin(yaw) * np.cos(np.radians(-60)), np.sin(np.radians(-60))]
            return look_rotation(f), np.array([6.0 * t, 0.0, 20.0])
        return planes, [], path, "drone at 20 m over a ground plane, 6 m/s, looking 60 deg down, yaw +-5 deg"
    if name == "moving_object":
        planes = _room(12.0, 6.0, 3.0, 51, x0=-2.0)
        box = _box([0, 0, 0], [0.8, 0.8, 0.8], 95, 0.3)

        def box_pose(t):
            return exp_so3([0, 0, 0.8 * t]), np.array([4.0, -1.5 + 1.0 * t, 1.2])

        def path(t):
            yaw = np.radians(6) * np.sin(2 * np.pi * 0.3 * t)
            return look_rotation([np.cos(yaw), np.sin(yaw), -0.05]), np.array([0.5 * t, 0.0, 1.5])
        return planes, [(box, box_pose)], path, "walking 0.5 m/s in a room while a box crosses the view at 1 m/s"
    raise OptionsError(f"unknown scene {name!r}; choose from {', '.join(SCENES)}")


SCENES = ("corridor", "pan", "fast_turn", "drone", "moving_object")


def render_scene(name: str, n_frames: int = 60, width: int = 320, height: int = 240, fps: float = 30.0,
                 hfov_deg: float = 70.0, progress: Optional[Callable[[int], None]] = None) -> SyntheticClip:
    """Render ``n_frames`` of scene ``name`` with a pinhole camera of ``hfov_deg``."""
    planes, moving, path, description = _scene_definition(name)
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    frames, poses, masks = [], [], []
    times = np.arange(n_frames) / fps
    for i, t in enumerate(times):
        R, c = path(t)
        img, mask = _render(planes, moving, R, c, K, width, height, t)
        frames.append(img)
        masks.append(mask)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c
        poses.append(T)
        if progress:
            progress(i)
    return SyntheticClip(name, frames, np.array(poses), times, K, width, height, fps, description, masks)


def write_scene(clip: SyntheticClip, out_dir, codec: str = "ffv1") -> dict:
    """Write video + ``groundtruth.tum`` + ``camera.json`` (the ../shared/data layout).

    ``codec``: ``ffv1`` (lossless, .mkv), ``vp9`` (.mp4, small, plays in Rerun) or ``mjpg`` (.avi).
    Returns the written paths.
    """
    import json

    import cv2
    from scipy.spatial.transform import Rotation

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ext, fourcc = {"ffv1": (".mkv", "FFV1"), "vp9": (".mp4", "vp09"), "mjpg": (".avi", "MJPG")}[codec]
    video = out / f"{clip.name}{ext}"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*fourcc), clip.fps, (clip.width, clip.height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot encode {codec} here")
    for img in clip.frames:
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    with open(out / "groundtruth.tum", "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes, world z up)\n")
        for t, T in zip(clip.times, clip.poses):
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            fh.write(f"{t:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
    camera = {"K": clip.K.tolist(), "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "width": clip.width, "height": clip.height,
              "fps": clip.fps, "model": "pinhole", "scene": clip.name, "description": clip.description}
    (out / "camera.json").write_text(json.dumps(camera, indent=2))
    return {"video": str(video), "groundtruth": str(out / "groundtruth.tum"), "camera": str(out / "camera.json")}
