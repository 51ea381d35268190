"""Ray casting of RGB images and metric z-depth.

Two engines give the same result: the compiled one (:mod:`vimd.synthetic.raycast`, numba, the
default for the built-in primitives and textures, and much faster) and the reference one that
calls each primitive's numpy methods (any :class:`~vimd.synthetic.primitives.Primitive` subclass).

For every pixel centre ``(u, v)`` the ray direction in the world is ``R K^-1 [u, v, 1]^T`` with
``T_world_cam = [R | c]`` (OpenCV camera axes: x right, y down, z forward). Because this
direction has unit z-component in the camera frame, the ray parameter ``t`` of the first hit
*is* the z-depth along the optical axis (the depth convention of VOID and TartanAir), so no
conversion from ray length is needed.

Shading is Lambertian with an ambient term and point lights without shadows (an extra ray per
light would double the cost and the refiner does not need shadows), followed by a light
Gaussian blur (``sigma=antialias`` px) that stands in for anti-aliasing of the sharp procedural
textures, so that KLT tracking and photometric warping behave as on real images. ``exposure``
scales the linear radiance before clipping and ``gamma`` is the 8-bit encoding's gamma.
"""

from __future__ import annotations

import cv2
import numpy as np

from vimd.synthetic.raycast import cast_and_shade, packable
from vimd.synthetic.scene import Scene

_RAY_CACHE: dict[tuple[bytes, int, int], np.ndarray] = {}


def camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Camera-frame ray directions ``(H*W, 3)`` with unit z for every pixel centre (row-major).

    Cached per ``(K, H, W)`` (a sequence renders many frames with one camera); treat the result
    as read-only.
    """
    key = (np.asarray(K, dtype=np.float64).tobytes(), int(height), int(width))
    cached = _RAY_CACHE.get(key)
    if cached is not None:
        return cached
    if len(_RAY_CACHE) > 8:
        _RAY_CACHE.clear()
    v, u = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    pix = np.stack([u.ravel(), v.ravel(), np.ones(height * width)], axis=0)
    rays = (np.linalg.inv(np.asarray(K, dtype=np.float64)) @ pix).T
    rays = rays / rays[:, 2:3]
    rays.setflags(write=False)
    _RAY_CACHE[key] = rays
    return rays


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits of rays ``origin + t * dirs`` against every primitive.

    Args:
        scene: the scene.
        origin: ``(3,)`` ray origin (world).
        dirs: ``(N, 3)`` world directions.

    Returns:
        ``t (N,)`` (inf for a miss) and ``index (N,)`` of the primitive hit (-1 for a miss).
    """
    t_all = np.stack([p.intersect(origin, dirs) for p in scene.primitives])  # (P, N)
    index = np.argmin(t_all, axis=0)
    t = t_all[index, np.arange(dirs.shape[0])]
    index = np.where(np.isfinite(t), index, -1)
    return t, index


def _cast_and_shade_numpy(
    scene: Scene, origin: np.ndarray, dirs: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference path: the primitives' own numpy methods, one primitive at a time.

    Same outputs as :func:`vimd.synthetic.raycast.cast_and_shade`; used for primitive or
    texture types the compiled path does not know, and by the tests as the reference.
    """
    t, index = cast(scene, origin, dirs)
    points = origin[None] + t[:, None] * dirs
    color = np.zeros((height * width, 3))
    for k, prim in enumerate(scene.primitives):
        sel = index == k
        if not np.any(sel):
            continue
        p = points[sel]
        n = prim.normal(p)
        shade = np.full((p.shape[0], 3), scene.ambient)
        for light in scene.lights:
            to_light = light.position[None] - p
            dist2 = np.einsum("ij,ij->i", to_light, to_light)
            lam = np.maximum(np.einsum("ij,ij->i", n, to_light) / np.sqrt(dist2), 0.0)
            shade += (lam / (1.0 + light.falloff * dist2))[:, None] * light.color[None]
        color[sel] = prim.albedo(p, n) * shade
    return t, index, color


def render(
    scene: Scene,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    height: int,
    width: int,
    antialias: float = 0.6,
    exposure: float = 1.0,
    gamma: float = 1.2,
    engine: str = "auto",
    packed: tuple[np.ndarray, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        scene: the scene (world z up).
        K: ``(3, 3)`` intrinsics at ``(height, width)``.
        T_world_cam: ``(4, 4)`` camera-to-world pose (OpenCV camera axes).
        height, width: image size in pixels.
        antialias: Gaussian blur sigma in pixels applied to the RGB image (0 = none).
        exposure: gain on the linear radiance before clipping (under/over-exposure).
        gamma: display gamma of the 8-bit encoding (``value = radiance ** (1 / gamma)``).
        engine: ``"numba"`` (compiled, :mod:`vimd.synthetic.raycast`), ``"numpy"`` (the
            primitives' own methods) or ``"auto"`` (numba when every primitive and texture is
            a built-in type). Both give the same images and depths.
        packed: :func:`vimd.synthetic.raycast.pack_scene` of ``scene``, to pack a scene once
            for all frames of a sequence (numba engine only; must match ``scene``).

    Returns:
        ``rgb (H, W, 3) uint8`` and ``depth (H, W) float32`` z-depth in metres (0 where a ray
        hits nothing, which cannot happen inside a closed room).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"render needs K (3, 3) and T_world_cam (4, 4), got {K.shape}, {T.shape}")
    if height <= 0 or width <= 0:
        raise ValueError(f"render needs a positive image size, got {height}x{width}")
    if exposure <= 0 or gamma <= 0:
        raise ValueError(f"render needs exposure > 0 and gamma > 0, got {exposure}, {gamma}")
    R, origin = T[:3, :3], T[:3, 3]
    dirs = camera_rays(K, height, width) @ R.T
    if engine == "auto":
        engine = "numba" if packable(scene) else "numpy"
    if engine == "numba":
        t, index, color = cast_and_shade(scene, origin, dirs, height, width, packed)
    elif engine == "numpy":
        t, index, color = _cast_and_shade_numpy(scene, origin, dirs, height, width)
    else:
        raise ValueError(f"render: engine must be 'auto', 'numba' or 'numpy', got {engine!r}")
    if exposure != 1.0:
        color = color * exposure
    rgb = (
        (np.clip(color, 0.0, 1.0) ** (1 / gamma) * 255.0)
        .reshape(height, width, 3)
        .astype(np.float32)
    )
    if antialias > 0:
        rgb = cv2.GaussianBlur(rgb, (0, 0), antialias)
    rgb_u8 = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
    depth = np.where(index >= 0, t, 0.0).reshape(height, width).astype(np.float32)
    return rgb_u8, depth
