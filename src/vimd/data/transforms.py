"""Geometry-aware resizing, cropping, sparse-point reduction and training augmentations.

All functions work on numpy arrays of one view (``(H, W, 3)`` images, ``(H, W)`` depth maps)
and keep the intrinsics consistent with the pixels:

* resizing rescales K with :func:`vimd.ops.geometry.scale_intrinsics`; images are resampled with
  area/linear filtering, dense depth with nearest neighbour (blurring depth across an edge
  would invent points floating between foreground and background);
* sparse points are moved as points (their pixel centres are rescaled and rounded), so a
  down-scale never averages two points and an up-scale never duplicates one;
* a horizontal flip mirrors images and depth, sets ``cx' = W - 1 - cx`` and conjugates the
  relative poses with the mirror ``M = diag(-1, 1, 1, 1)`` (``T' = M T M``), so warping the
  flipped reference with the flipped depth and pose still reproduces the flipped target.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from vimd.ops.geometry import perturb_pose, scale_intrinsics

MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])


def stable_seed(*parts: object) -> int:
    """A process-independent 32-bit seed from strings/ints (Python's ``hash`` is salted)."""
    return zlib.crc32("\x1f".join(str(p) for p in parts).encode("utf-8"))


def resize_image(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize ``(H, W, C)`` float image to ``hw``; area filter when shrinking, linear otherwise."""
    h, w = image.shape[:2]
    if (h, w) == tuple(hw):
        return image
    interp = cv2.INTER_AREA if hw[0] < h and hw[1] < w else cv2.INTER_LINEAR
    return cv2.resize(image, (hw[1], hw[0]), interpolation=interp)


def resize_depth_nearest(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a dense ``(H, W)`` depth/mask map with nearest neighbour (never blends depths).

    Nearest is evaluated at the resized pixel centres with the same pixel-centre convention as
    :func:`vimd.ops.geometry.scale_intrinsics`, so the depth stays aligned with the rescaled K.
    """
    h, w = depth.shape
    if (h, w) == tuple(hw):
        return depth
    rows = np.clip(np.floor((np.arange(hw[0]) + 0.5) * h / hw[0]).astype(np.int64), 0, h - 1)
    cols = np.clip(np.floor((np.arange(hw[1]) + 0.5) * w / hw[1]).astype(np.int64), 0, w - 1)
    return depth[rows[:, None], cols[None, :]]


def resize_dense_prior(prior: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a smooth dense prediction ``(H, W)`` (the monocular prior) with area/linear."""
    return resize_image(prior[:, :, None], hw).reshape(hw)


def resize_sparse(
    depth: np.ndarray, valid: np.ndarray, hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Move sparse points ``(H, W)`` to a grid of size ``hw`` as points.

    Each valid pixel centre ``u`` maps to ``round((u + 0.5) * s - 0.5)``; when two points land
    in one pixel the nearer one is kept (it occludes the other).

    Returns:
        ``depth (H', W')`` float32 and ``valid (H', W')`` bool.
    """
    h, w = depth.shape
    if (h, w) == tuple(hw):
        return depth, valid
    v, u = np.nonzero(valid)
    z = depth[v, u]
    u2 = np.clip(np.round((u + 0.5) * hw[1] / w - 0.5).astype(np.int64), 0, hw[1] - 1)
    v2 = np.clip(np.round((v + 0.5) * hw[0] / h - 0.5).astype(np.int64), 0, hw[0] - 1)
    out = np.full(hw, np.inf, dtype=np.float32)
    np.minimum.at(out, (v2, u2), z.astype(np.float32))
    out_valid = np.isfinite(out)
    out[~out_valid] = 0.0
    return out, out_valid


def crop_intrinsics(K: np.ndarray, top: int, left: int) -> np.ndarray:
    """Intrinsics after cropping ``top`` rows and ``left`` columns off an image."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def center_crop_box(hw: tuple[int, int], crop_hw: tuple[int, int]) -> tuple[int, int]:
    """``(top, left)`` of a centred crop; the crop must fit inside the image."""
    if crop_hw[0] > hw[0] or crop_hw[1] > hw[1]:
        raise ValueError(f"crop {crop_hw} is larger than the image {hw}")
    return (hw[0] - crop_hw[0]) // 2, (hw[1] - crop_hw[1]) // 2


def resized_intrinsics(
    K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> np.ndarray:
    """:func:`vimd.ops.geometry.scale_intrinsics` for numpy (float64 in, float64 out)."""
    return np.asarray(scale_intrinsics(np.asarray(K, dtype=np.float64), from_hw, to_hw))


def reduce_sparse(valid: np.ndarray, percent: float, seed: int) -> np.ndarray:
    """Drop ``round(percent / 100 * N)`` of the ``N`` valid sparse points, chosen with ``seed``.

    Used for the paper's 10/50/80 % reduction table; seeding per sample makes evaluation
    reproducible regardless of worker count or order.

    Args:
        valid: ``(H, W)`` bool validity.
        percent: 0-100.
        seed: per-sample seed.

    Returns:
        ``(H, W)`` bool validity with the dropped points cleared.
    """
    if not 0.0 <= percent <= 100.0:
        raise ValueError(f"reduction must be a percentage in [0, 100], got {percent}")
    if percent == 0.0:
        return valid
    idx = np.flatnonzero(valid)
    n_drop = int(round(percent / 100.0 * idx.size))
    rng = np.random.default_rng(seed)
    out = valid.copy().reshape(-1)
    out[rng.choice(idx, size=n_drop, replace=False)] = False
    return out.reshape(valid.shape)


@dataclass
class AugmentConfig:
    """Training augmentations (all off when a value is 0 / ``False``).

    Photometric jitter is drawn once per sample and applied identically to the target and its
    references, so the multi-view photometric relation between them is preserved.

    Attributes:
        brightness: multiply by a factor in ``[1 - b, 1 + b]``.
        contrast: blend with the mean grey by a factor in ``[1 - c, 1 + c]``.
        saturation: blend with the grey image by a factor in ``[1 - s, 1 + s]``.
        gamma: raise to a power in ``[1 - g, 1 + g]``.
        hflip_prob: probability of a geometry-consistent horizontal flip.
        pose_noise: perturb the reference poses (off by default, as in the paper: the research
            code computed such noise but trained on the VIO poses as they are).
        pose_translation: with ``pose_noise``, perturbation up to this many metres. The default
            (1 cm) is the size of real VIO relative-pose error between keyframes; noise far
            above it (e.g. 0.10 m) drowns the depth signal of a 0.10 m keyframe baseline.
        pose_rotation_deg: ... and up to this many degrees (default 0.3).
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    gamma: float = 0.1
    hflip_prob: float = 0.5
    pose_noise: bool = False
    pose_translation: float = 0.01
    pose_rotation_deg: float = 0.3


def photometric(views: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Jitter gamma/brightness/contrast/saturation of ``(V, H, W, 3)`` uint8 RGB views alike.

    One set of factors is drawn per call and applied to every view (target and references).
    Works on uint8 with OpenCV (a lookup table for gamma and brightness, ``convertScaleAbs``
    for contrast about each view's mean grey, ``addWeighted`` with the grey image for
    saturation): far cheaper than float arrays at 480x640, which keeps the loader ahead of the
    training step.
    """
    g = float(rng.uniform(1 - cfg.gamma, 1 + cfg.gamma)) if cfg.gamma > 0 else 1.0
    b = float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)) if cfg.brightness > 0 else 1.0
    c = float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) if cfg.contrast > 0 else 1.0
    s = float(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)) if cfg.saturation > 0 else 1.0
    lut = np.clip(np.round(np.power(np.arange(256) / 255.0, g) * b * 255.0), 0, 255)
    lut = lut.astype(np.uint8)
    out = np.empty_like(views)
    for i, view in enumerate(views):
        img = cv2.LUT(np.ascontiguousarray(view), lut)
        if c != 1.0:
            mean = float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())
            img = cv2.convertScaleAbs(img, alpha=c, beta=(1.0 - c) * mean)
        if s != 1.0:
            grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
            img = cv2.addWeighted(img, s, grey, 1.0 - s, 0.0)
        out[i] = img
    return out


def hflip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of a horizontally mirrored image: ``cx' = W - 1 - cx`` (skew negated)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] = width - 1 - K[0, 2]
    out[0, 1] = -K[0, 1]
    return out


def hflip_pose(T: np.ndarray) -> np.ndarray:
    """Mirror-conjugate relative pose(s) ``(..., 4, 4)``: ``M T M`` (still a rotation, det +1)."""
    return MIRROR_X @ T @ MIRROR_X


def perturb_poses(
    T: np.ndarray, max_translation: float, max_rotation_deg: float, rng: np.random.Generator
) -> np.ndarray:
    """Apply :func:`vimd.ops.geometry.perturb_pose` to each of ``(R, 4, 4)`` relative poses."""
    if max_translation <= 0 and max_rotation_deg <= 0:
        return T
    return np.stack([perturb_pose(t, max_translation, max_rotation_deg, rng) for t in T])
