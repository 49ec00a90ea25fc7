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
- ``rotation_planes``: pure rotation (pan, tilt, roll about the optical centre) in front of
  panels at 1.5 m, 4 m and 12 m with a different texture (:func:`texture_shapes`: sharp-edged
  checkers, stripes, discs and blocks, fine grain, varying contrast, weakly textured patches),
  antialiased (3x3 rays per pixel): a check that does not depend on our own value noise.
- ``noise``: dark sensor noise, new every frame, of a static camera (nothing to measure).

Extra scenes (:data:`EXTRA_SCENES`, rendered on request): ``car_crossing`` and ``car_ahead``,
walking down a street while a car-sized box crosses 6 m ahead or drives away 4 m ahead, a
large independently moving object (benchmarks/moving_objects.py).

Lenses: a pinhole (default) or a fisheye (``cv2.fisheye``'s Kannala-Brandt model, rays cast
through its exact inverse). Footage as phones store it: ``write_scene`` can drop frames
(a variable frame rate, the container's timestamps saying when each frame was taken; needs
PyAV, the ``footage`` extra) and tag an MP4 with a display rotation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .core._checks import check_integer, check_real
from .core._moved import moved_keywords
from .core.lie import exp_so3
from .errors import OptionsError

__all__ = ["SCENES", "EXTRA_SCENES", "Plane", "SyntheticClip", "render_scene", "write_scene", "look_rotation", "texture_shapes",
           "noise_frame"]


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
    pattern: str = "value_noise"  # "value_noise" (:func:`texture`) or "shapes" (:func:`texture_shapes`)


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
    model: str = "pinhole"
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def camera(self):
        """The clip's :class:`~flowmotion.io.camera.Camera`."""
        from .io.camera import Camera

        return Camera(self.K, self.dist, self.width, self.height, self.fps, f"synth:{self.name}", model=self.model)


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


def texture_shapes(s1, s2, seed, scale=1.0):
    """Sharp-edged patterns with fine grain in [0, 1], unlike :func:`texture`'s smooth value noise.

    The plane is cut into regions of ``3 scale`` metres; each holds one pattern at its own
    orientation, period (``0.15 .. 0.65 scale``), mean grey and contrast (0.08 .. 1): a
    checkerboard, square-wave stripes, discs on a jittered grid, random blocks, or (one region
    in five) a nearly uniform patch (contrast 0.03). Over all of it lies a grain of square
    texels ``scale / 50`` across (+-0.05): finer than a pixel on far planes, where only
    antialiasing keeps it from aliasing.
    """
    region = 3.0 * scale
    a = np.floor(s1 / region).astype(np.int64)
    b = np.floor(s2 / region).astype(np.int64)
    pick = _hash(a, b, seed)
    contrast = 0.08 + 0.92 * _hash(a, b, seed + 1)
    base = 0.25 + 0.5 * _hash(a, b, seed + 2)
    angle = np.pi * _hash(a, b, seed + 3)
    period = scale * (0.15 + 0.5 * _hash(a, b, seed + 4))
    p = (s1 * np.cos(angle) + s2 * np.sin(angle)) / period
    q = (-s1 * np.sin(angle) + s2 * np.cos(angle)) / period
    fp, fq = np.floor(p), np.floor(q)
    checker = np.where((fp + fq) % 2 == 0, 1.0, -1.0)
    stripes = np.where(fp % 2 == 0, 1.0, -1.0)
    # discs: one per cell of 2 periods, centre jittered, radius 0.2 .. 0.45 of the cell
    c1, c2 = np.floor(p / 2), np.floor(q / 2)
    i1, i2 = c1.astype(np.int64), c2.astype(np.int64)
    j1 = 0.3 + 0.4 * _hash(i1, i2, seed + 5)
    j2 = 0.3 + 0.4 * _hash(i1, i2, seed + 6)
    radius = 0.2 + 0.25 * _hash(i1, i2, seed + 7)
    discs = np.where((p / 2 - c1 - j1) ** 2 + (q / 2 - c2 - j2) ** 2 < radius ** 2, 1.0, -1.0)
    blocks = 2 * _hash(np.floor(p * 0.7).astype(np.int64), np.floor(q / 1.9).astype(np.int64), seed + 8) - 1
    pattern = np.select([pick < 0.2, pick < 0.4, pick < 0.6, pick < 0.8], [checker, stripes, discs, blocks], 0.0)
    contrast = np.where(pick < 0.8, contrast, 0.03)
    g = scale / 50.0
    grain = _hash(np.floor(s1 / g).astype(np.int64), np.floor(s2 / g).astype(np.int64), seed + 9) - 0.5
    return np.clip(base + 0.5 * contrast * pattern + 0.1 * grain, 0.0, 1.0)


_TEXTURES = {"value_noise": texture, "shapes": texture_shapes}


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


def _render(planes, moving, R_wc, c, rays_c, t):
    """Ray-cast one frame's radiance (0.5 where nothing is hit) and where the moving objects
    are; ``rays_c`` (..., 3): the rays in camera axes; ``moving`` = list of
    (planes, pose(t) -> (R, p)) objects."""
    u = rays_c[..., 0]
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
            tex = _TEXTURES[pl.pattern](s1[ok], s2[ok], pl.seed, pl.scale) * pl.brightness
            value[ok] = tex
            moving_hit[ok] = is_moving

    cast(planes, c, d, False)
    for plist, pose in moving:
        Ro, po = pose(t)  # object-to-world
        cast(plist, Ro.T @ (c - po), d @ Ro, True)
    return value, moving_hit


def _to_gray(value) -> np.ndarray:
    return np.clip(value * 220 + 18, 0, 255).astype(np.uint8)


def _forward(yaw, pitch) -> list:
    """The viewing direction (world axes, z up) of a camera turned by ``yaw`` about z and
    tilted up by ``pitch`` (radians), for :func:`look_rotation`."""
    return [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]


def _scene_definition(name: str):
    """Static planes, moving objects, camera path t -> (R_wc, c), duration scale, description."""
    if name == "corridor":
        planes = _room(40.0, 3.0, 2.6, 11, x0=-2.0) + _box([6, 0.9, 0.5], [0.8, 0.8, 1.0], 40) \
            + _box([10, -0.8, 0.6], [0.6, 0.6, 1.2], 50) + _box([14, 0.7, 0.4], [0.5, 0.7, 0.8], 60)

        def path(t):
            yaw = np.radians(10) * np.sin(2 * np.pi * 0.25 * t)
            pitch = np.radians(5) * np.sin(2 * np.pi * 0.4 * t + 0.5)
            f = _forward(yaw, pitch)
            return look_rotation(f), np.array([1.2 * t, 0.3 * np.sin(2 * np.pi * 0.2 * t), 1.5])
        return planes, [], path, "walking down a corridor (1.2 m/s) with boxes, yaw +-10 deg, pitch +-5 deg"
    if name == "pan":
        planes = _room(8.0, 7.0, 3.0, 21, x0=-4.0) + _box([2.0, 1.0, 0.5], [0.8, 0.8, 1.0], 70)

        def path(t):
            yaw = np.radians(25) * t
            pitch = np.radians(8) * np.sin(2 * np.pi * 0.3 * t)
            f = _forward(yaw, pitch)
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
            f = _forward(yaw, np.radians(-60))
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
    if name == "rotation_planes":
        centre = np.array([0.0, 0.0, 1.6])
        planes = []
        # (azimuth deg, distance m, height offset m, half width, half height, slant deg, texture scale)
        for k, (az, dist, dz, hw, hh, slant, scale) in enumerate([
                (-10, 1.5, -0.2, 0.45, 0.6, 0, 0.4), (80, 1.5, 0.3, 0.45, 0.6, 20, 0.4),
                (170, 1.5, 0.0, 0.45, 0.6, -15, 0.4), (260, 1.5, -0.4, 0.45, 0.6, 0, 0.4),
                (25, 4.0, 0.5, 1.4, 1.1, 30, 0.8), (115, 4.0, -0.6, 1.4, 1.1, -25, 0.8),
                (205, 4.0, 0.2, 1.4, 1.1, 0, 0.8), (295, 4.0, -0.3, 1.4, 1.1, 40, 0.8)]):
            a, n = np.radians(az), np.radians(az + slant)
            origin = centre + dist * np.array([np.cos(a), np.sin(a), 0.0]) + [0.0, 0.0, dz]
            planes.append(Plane(origin, np.array([-np.sin(n), np.cos(n), 0.0]), np.array([0.0, 0.0, 1.0]), hw, hh,
                                200 + 10 * k, scale, 1.0, "shapes"))
        X, Y, Z = np.eye(3)
        for k, (axis, e1, e2) in enumerate([(X, Y, Z), (-X, Y, Z), (Y, X, Z), (-Y, X, Z), (Z, X, Y), (-Z, X, Y)]):
            planes.append(Plane(centre + 12.0 * axis, e1, e2, 12.0, 12.0, 300 + 10 * k, 2.0, 0.9, "shapes"))

        def path(t):
            yaw = np.radians(36) * t + np.radians(5) * np.sin(2 * np.pi * 0.6 * t)
            pitch = np.radians(10) * np.sin(2 * np.pi * 0.35 * t + 0.3)
            roll = np.radians(4) * np.sin(2 * np.pi * 0.25 * t + 1.0)
            f = _forward(yaw, pitch)
            return look_rotation(f, roll=roll), centre
        return planes, [], path, ("pure rotation about the optical centre: pan 36 +- 19 deg/s, tilt +-10 deg, roll "
                                  "+-4 deg; shape-textured panels at 1.5 m and 4 m before a background at 12 m")
    if name == "speed_change":
        planes = _room(40.0, 4.0, 2.8, 61, x0=-2.0) + _box([5, 1.1, 0.5], [0.8, 0.8, 1.0], 65) \
            + _box([8, -1.0, 0.6], [0.6, 0.6, 1.2], 75) + _box([11, 0.9, 0.4], [0.5, 0.7, 0.8], 85)

        def path(t):
            # speed 0.9 - 0.6 cos(pi t): 0.3 m/s at t = 0, 1.5 m/s at t = 1 s, braking to 0.3 m/s at t = 2 s
            yaw = np.radians(12) * np.sin(2 * np.pi * 0.35 * t)
            pitch = np.radians(4) * np.sin(2 * np.pi * 0.5 * t + 0.3)
            f = _forward(yaw, pitch)
            x = 0.9 * t - 0.6 / np.pi * np.sin(np.pi * t)
            return look_rotation(f), np.array([x, 0.25 * np.sin(2 * np.pi * 0.3 * t), 1.4])
        return planes, [], path, ("accelerating from 0.3 to 1.5 m/s and braking back (0.9 - 0.6 cos(pi t) m/s) down "
                                  "a hall with boxes, yaw +-12 deg, pitch +-4 deg")
    if name in ("car_crossing", "car_ahead"):
        planes = _room(60.0, 12.0, 8.0, 61, x0=-5.0)  # a street between facades
        car = _box([0, 0, 0], [4.2, 1.8, 1.5], 97, 0.3)

        def car_pose(t):
            if name == "car_crossing":  # 6 m ahead, crossing from right to left at 5 m/s
                return np.eye(3), np.array([6.0, -5.0 + 5.0 * t, 0.75])
            return np.eye(3), np.array([4.0 + 3.0 * t, -0.8, 0.75])  # 4 m ahead, driving away at 3 m/s

        def path(t):
            yaw = np.radians(3) * np.sin(2 * np.pi * 0.4 * t)
            return look_rotation([np.cos(yaw), np.sin(yaw), -0.03]), np.array([2.0 * t, 0.0, 1.5])
        return planes, [(car, car_pose)], path, (
            "a street, walking 2 m/s with yaw +-3 deg, while a car (4.2 x 1.8 x 1.5 m) "
            + ("crosses 6 m ahead at 5 m/s" if name == "car_crossing" else "4 m ahead drives away at 3 m/s"))
    if name == "noise":
        def path(t):
            return np.eye(3), np.zeros(3)
        return [], [], path, (f"dark sensor noise (mean {NOISE_MEAN:g}, std {NOISE_STD:g} grey levels), new every "
                              "frame; static camera, nothing to see")
    raise OptionsError(f"unknown scene {name!r}; choose from {', '.join(SCENES + EXTRA_SCENES)}")


SCENES = ("corridor", "pan", "fast_turn", "drone", "moving_object", "rotation_planes", "noise", "speed_change")
# Rendered on request (render_scene, benchmarks/moving_objects.py), not by every benchmark's loop.
EXTRA_SCENES = ("car_crossing", "car_ahead")
SUPERSAMPLE = {"rotation_planes": 3}  # rays per pixel side of a scene when not given (1: one ray per pixel centre)
NOISE_MEAN, NOISE_STD, NOISE_SEED = 28.0, 10.0, 1313


def noise_frame(index: int, width: int, height: int, mean: float = NOISE_MEAN, std: float = NOISE_STD) -> np.ndarray:
    """Frame ``index`` of the ``noise`` scene: dark sensor noise, drawn anew for every frame
    (seeded by the index), half white and half blurred over about a pixel (as demosaicing
    leaves it), ``mean`` and ``std`` in grey levels."""
    import cv2

    rng = np.random.default_rng([NOISE_SEED, index])
    white = rng.standard_normal((height, width))
    blurred = cv2.GaussianBlur(rng.standard_normal((height, width)), (0, 0), 1.2)
    blurred /= blurred.std()
    img = mean + std * np.sqrt(0.5) * (white + blurred)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


_FRAME_SOURCES = {"noise": noise_frame}  # scenes whose frames are not ray cast


LENSES = ("pinhole", "fisheye")
FISHEYE_K = (0.08, -0.03, 0.01, -0.002)  # Kannala-Brandt k1..k4 of an action-camera-like lens


def lens_camera(lens: str, width: int, height: int, hfov_deg: float, fisheye_k=FISHEYE_K):
    """The camera of a synthetic lens: ``hfov_deg`` across the image width, principal point at
    the centre; a fisheye's focal length puts ``theta = hfov/2`` at the image's side edge."""
    from .io.camera import Camera

    if lens not in LENSES:
        raise OptionsError(f"lens must be one of {', '.join(LENSES)}, got {lens!r}")
    half = np.radians(hfov_deg) / 2
    if lens == "pinhole":
        if not 0 < hfov_deg < 179:
            raise OptionsError(f"a pinhole's field of view must be below 179 degrees, got {hfov_deg:g}")
        f = 0.5 * width / np.tan(half)
        dist = np.zeros(5)
    else:
        k = np.asarray(fisheye_k, float)
        theta_d = half * (1 + k[0] * half**2 + k[1] * half**4 + k[2] * half**6 + k[3] * half**8)
        f = 0.5 * width / theta_d
        dist = k
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return Camera(K, dist, width, height, None, f"synth {lens}", model=lens)


def _pixel_rays(camera, offset=(0.0, 0.0)) -> np.ndarray:
    """(H, W, 3) ray of every pixel centre (moved by ``offset`` pixels), camera axes
    (``(x, y, 1)``, x = X/Z)."""
    u, v = np.meshgrid(np.arange(camera.width) + offset[0], np.arange(camera.height) + offset[1])
    xn = camera.normalize(np.column_stack([u.ravel(), v.ravel()]))
    if np.any(~np.isfinite(xn)):
        raise OptionsError("the lens sees beyond 90 degrees off its axis at the image corners; "
                           "use a smaller field of view")
    return np.concatenate([xn, np.ones((len(xn), 1))], axis=1).reshape(camera.height, camera.width, 3)


@moved_keywords({"width": "size=(width, height)", "height": "size=(width, height)"})
def render_scene(name: str, n_frames: int = 60, size: tuple[int, int] = (320, 240), fps: float = 30.0,
                 hfov_deg: float = 70.0, progress: Optional[Callable[[int], None]] = None,
                 lens: str = "pinhole", supersample: Optional[int] = None) -> SyntheticClip:
    """Render ``n_frames`` of scene ``name`` at ``size`` (width, height) pixels and ``fps``
    through a ``lens`` (:data:`LENSES`) with ``hfov_deg`` across the image width;
    ``progress(i)`` after frame i; ``supersample`` n: n x n rays per pixel (on a regular grid
    inside it), their radiance averaged (antialiasing); default the scene's own
    (:data:`SUPERSAMPLE`, else 1)."""
    if not isinstance(size, (tuple, list)) or len(size) != 2:
        raise OptionsError(f"size must be (width, height) in pixels, got {size!r}")
    width, height = (check_integer(v, "size", 16, 8192, error=OptionsError) for v in size)
    n_frames = check_integer(n_frames, "n_frames", 1, error=OptionsError)
    fps = check_real(fps, "fps", 0.0, lower_open=True, error=OptionsError)
    hfov_deg = check_real(hfov_deg, "hfov_deg", 0.0, lower_open=True, error=OptionsError)
    planes, moving, path, description = _scene_definition(name)
    n_sub = SUPERSAMPLE.get(name, 1) if supersample is None else int(supersample)
    if not 1 <= n_sub <= 8:
        raise OptionsError(f"supersample must be 1 to 8 rays per pixel side, got {supersample!r}")
    camera = lens_camera(lens, width, height, hfov_deg)
    K = camera.K
    source = _FRAME_SOURCES.get(name)
    if source is None:
        offsets = (np.arange(n_sub) + 0.5) / n_sub - 0.5
        rays = _pixel_rays(camera) if n_sub == 1 else \
            np.stack([_pixel_rays(camera, (du, dv)) for dv in offsets for du in offsets], axis=2)  # (H, W, n^2, 3)
    frames, poses, masks = [], [], []
    times = np.arange(n_frames) / fps
    for i, t in enumerate(times):
        R, c = path(t)
        if source is not None:
            img, mask = source(i, width, height), np.zeros((height, width), bool)
        else:
            value, mask = _render(planes, moving, R, c, rays, t)
            if n_sub > 1:
                value, mask = value.mean(axis=2), mask.mean(axis=2) >= 0.5
            img = _to_gray(value)
        frames.append(img)
        masks.append(mask)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c
        poses.append(T)
        if progress:
            progress(i)
    if n_sub > 1 and source is None:
        description += f"; {n_sub}x{n_sub} rays per pixel, averaged"
    return SyntheticClip(name, frames, np.array(poses), times, K, width, height, fps,
                         description + (f"; fisheye lens k = {list(FISHEYE_K)}" if lens == "fisheye" else ""), masks,
                         camera.model, camera.dist)


CODECS = {"ffv1": (".mkv", "FFV1"), "vp9": (".mp4", "vp09"), "mjpg": (".avi", "MJPG"), "mp4v": (".mp4", "mp4v")}


def write_scene(clip: SyntheticClip, out_dir, codec: str = "ffv1", drop_every: int = 0,
                rotation_tag_deg: int = 0) -> dict:
    """Write video + ``groundtruth.tum`` + ``camera.json`` (the ../shared/data layout).

    Parameters
    ----------
    codec : str
        ``ffv1`` (lossless, .mkv), ``vp9`` (.mp4, small, plays in Rerun), ``mjpg`` (.avi) or
        ``mp4v`` (.mp4, MPEG-4 part 2, what many cameras write).
    drop_every : int
        Drop every ``drop_every``-th frame (frames 2, 2 + n, ...; 1, 3, ... for 2) as a phone
        under load does:
        the video is written with each kept frame's own time (a variable frame rate; needs
        PyAV, ``pip install flowmotion[footage]``), ``groundtruth.tum`` lists the kept frames.
    rotation_tag_deg : int
        0, 90, 180 or 270: an MP4's display rotation (as phones store portrait video), written
        into its track header; the frames stay as rendered (the sensor's orientation).

    Returns the written paths.
    """
    import json

    import cv2
    from scipy.spatial.transform import Rotation

    if codec not in CODECS:
        raise OptionsError(f"codec must be one of {', '.join(CODECS)}, got {codec!r}")
    if rotation_tag_deg not in (0, 90, 180, 270):
        raise OptionsError(f"rotation tag must be 0, 90, 180 or 270 degrees, got {rotation_tag_deg!r}")
    if rotation_tag_deg and CODECS[codec][0] != ".mp4":
        raise OptionsError("a rotation tag needs an MP4 codec (vp9 or mp4v)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ext, fourcc = CODECS[codec]
    video = out / f"{clip.name}{ext}"
    drop_at = min(2, drop_every - 1) if drop_every else -1  # frames 2, 2 + n, ... (1, 3, ... for n = 2)
    keep = [i for i in range(len(clip.frames)) if not (drop_every and i % drop_every == drop_at)]
    if drop_every:
        if drop_every < 2:
            raise OptionsError("drop_every must be at least 2 (or 0: keep every frame)")
        if ext == ".avi":
            raise OptionsError("AVI has no per-frame times: a variable frame rate needs ffv1 (.mkv), vp9 or mp4v "
                               "(.mp4)")
        _write_timed_video(video, codec, [clip.frames[i] for i in keep], [float(clip.times[i]) for i in keep],
                           clip.fps)
    else:
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*fourcc), clip.fps, (clip.width, clip.height))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot encode {codec} here")
        for img in clip.frames:
            writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        writer.release()
    if rotation_tag_deg:
        tag_mp4_rotation(video, rotation_tag_deg)
    with open(out / "groundtruth.tum", "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes, world z up)\n")
        for i in keep:
            t, T = clip.times[i], clip.poses[i]
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            fh.write(f"{t:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
    camera = {"model": clip.model, "K": clip.K.tolist(), "dist": np.asarray(clip.dist, float).tolist(),
              "width": clip.width, "height": clip.height, "fps": clip.fps, "scene": clip.name,
              "description": clip.description}
    if drop_every:
        camera["description"] += f"; every {drop_every}th frame dropped (variable frame rate)"
    if rotation_tag_deg:
        camera["description"] += f"; display rotation tag {rotation_tag_deg} deg (calibration of the stored frames)"
    (out / "camera.json").write_text(json.dumps(camera, indent=2))
    return {"video": str(video), "groundtruth": str(out / "groundtruth.tum"), "camera": str(out / "camera.json")}


def _write_timed_video(path: Path, codec: str, frames: list, times: list, fps: float) -> None:
    """A video whose frames carry the given times (s) as presentation timestamps (PyAV)."""
    import fractions

    try:
        import av
    except ImportError:
        raise OptionsError("dropping frames (a variable frame rate) needs PyAV: pip install 'flowmotion[footage]'") \
            from None
    name, pix_fmt = {"ffv1": ("ffv1", "gray"), "vp9": ("libvpx-vp9", "yuv420p"), "mjpg": ("mjpeg", "yuvj420p"),
                     "mp4v": ("mpeg4", "yuv420p")}[codec]
    time_base = fractions.Fraction(1, 60000)  # exact for 24, 25, 30, 50, 60, 120 fps; MPEG-4 allows at most 65535
    with av.open(str(path), "w") as container:
        stream = container.add_stream(name, rate=fractions.Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = pix_fmt
        stream.time_base = time_base
        stream.codec_context.time_base = time_base
        for img, t in zip(frames, times):
            frame = av.VideoFrame.from_ndarray(img, format="gray").reformat(format=pix_fmt)
            frame.pts = int(round(t * 60000))
            frame.time_base = time_base
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _find_box(data: bytes, names: tuple, start: int = 0, end: Optional[int] = None) -> Optional[int]:
    """Offset of the type field of the ISO-BMFF box at ``names`` (a path of box types, the
    first matching box at each level), or None."""
    import struct

    end = len(data) if end is None else end
    pos = start
    while pos + 8 <= end:
        size, kind = struct.unpack(">I4s", data[pos:pos + 8])
        header = 8
        if size == 1:
            size, header = struct.unpack(">Q", data[pos + 8:pos + 16])[0], 16
        elif size == 0:
            size = end - pos
        if size < header:
            return None
        if kind == names[0]:
            if len(names) == 1:
                return pos + 4
            return _find_box(data, names[1:], pos + header, pos + size)
        pos += size
    return None


def tag_mp4_rotation(path, degrees: int) -> None:
    """Write a display rotation into an MP4's first video track header (``tkhd`` matrix), as
    phones do for portrait video: players (and OpenCV, unless told not to) turn the frames
    clockwise by ``degrees``. The frames themselves are not touched."""
    import struct

    path = Path(path)
    data = bytearray(path.read_bytes())
    i = _find_box(data, (b"moov", b"trak", b"tkhd"))
    if i is None:
        raise OptionsError(f"{path}: no MP4 track header to tag")
    version = data[i + 4]
    # size(4) 'tkhd' version+flags(4) times/ids/duration (20 or 32) reserved(8) layer, group,
    # volume, reserved (2 each), then the 3x3 matrix of 16.16 / 2.30 fixed-point numbers
    offset = i + 4 + 4 + (32 if version == 1 else 20) + 8 + 8
    c = round(np.cos(np.radians(degrees)))
    s = round(np.sin(np.radians(degrees)))
    one = 0x10000
    matrix = [c * one, s * one, 0, -s * one, c * one, 0, 0, 0, 0x40000000]
    data[offset:offset + 36] = struct.pack(">9i", *matrix)
    path.write_bytes(bytes(data))
