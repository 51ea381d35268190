"""Camera geometry: intrinsics scaling, back-projection, projection, feature warping, poses.

Conventions used everywhere in vimd:

* Camera axes are OpenCV's: x right, y down, z forward.
* Poses are 4x4 camera-to-world matrices ``T_world_cam``.
* The relative pose that maps target-camera points into a reference camera is
  ``T_ref_tgt = inv(T_world_ref) @ T_world_tgt``.
* Pixel ``(u, v)`` is the centre of column ``u`` and row ``v`` (integer pixel centres).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from vimd.ops.inverse import invert_intrinsics

# TartanAir stores poses in NED axes (x forward, y right, z down); this permutation maps NED
# axes onto OpenCV camera axes (x right, y down, z forward).
NED_TO_OPENCV = np.array(
    [[0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]],
    dtype=np.float64,
)


def scale_intrinsics(
    K: torch.Tensor | np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> torch.Tensor | np.ndarray:
    """Rescale intrinsics from an image of size ``from_hw`` to ``to_hw``.

    Uses the pixel-centre convention ``c' = (c + 0.5) * s - 0.5`` and ``f' = f * s`` per axis.

    Args:
        K: ``(..., 3, 3)`` intrinsics (torch or numpy; the type is preserved).
        from_hw: ``(H, W)`` the intrinsics refer to.
        to_hw: ``(H', W')`` of the resized image.
    """
    sy = to_hw[0] / from_hw[0]
    sx = to_hw[1] / from_hw[1]
    out = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def pixel_grid(
    height: int, width: int, device: torch.device | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(3, H, W)``: rows ``u``, ``v`` and ones."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a 3-D point in its camera frame.

    Args:
        depth: ``(B, 1, H, W)`` metric depth along the optical axis (z).
        K: ``(B, 3, 3)`` intrinsics at the depth map's resolution.

    Returns:
        ``(B, 3, H, W)`` points ``z * K^-1 [u, v, 1]^T``.
    """
    b, _, h, w = depth.shape
    grid = pixel_grid(h, w, depth.device, depth.dtype).reshape(1, 3, h * w)
    rays = invert_intrinsics(K.to(depth.dtype)) @ grid  # (B, 3, HW)
    return (rays * depth.reshape(b, 1, h * w)).reshape(b, 3, h, w)


def project(
    points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points: ``(B, 3, H, W)`` points in the camera frame.
        K: ``(B, 3, 3)`` intrinsics.
        eps: smallest |z| used in the division (points behind or on the camera plane still get
            finite pixels; callers mask them with the returned depth).

    Returns:
        ``pixels (B, 2, H, W)`` as ``(u, v)`` and ``depth (B, 1, H, W)`` (the points' z).
    """
    b, _, h, w = points.shape
    cam = K.to(points.dtype) @ points.reshape(b, 3, h * w)
    z = cam[:, 2:3]
    safe_z = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    pixels = cam[:, :2] / safe_z
    return pixels.reshape(b, 2, h, w), z.reshape(b, 1, h, w)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms ``T (B, 4, 4)`` to points ``(B, 3, H, W)``."""
    b, _, h, w = points.shape
    flat = points.reshape(b, 3, h * w)
    out = T[:, :3, :3].to(points.dtype) @ flat + T[:, :3, 3:].to(points.dtype)
    return out.reshape(b, 3, h, w)


def reprojection(
    K: torch.Tensor, T_ref_tgt: torch.Tensor, hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the target's pixels land in a reference view, as a linear function of inverse depth.

    A target pixel ``p`` at inverse depth ``q`` maps to ``K (R K^-1 p / q + t)``; multiplied by
    ``q`` that is ``rays + q * offset`` with ``rays = K R K^-1 p`` (the homography of the plane
    at infinity) and ``offset = K t``. Both are in :func:`torch.nn.functional.grid_sample`'s
    normalised coordinates (``align_corners=True``: -1 / +1 at the border pixels' centres), so
    that every depth hypothesis of a cost costs one multiply-add and one division per pixel.

    Args:
        K: ``(B, 3, 3)`` intrinsics at ``hw`` (shared by both views).
        T_ref_tgt: ``(B, 4, 4)`` target-to-reference rigid transforms.
        hw: ``(H, W)`` of the target and reference images.

    Returns:
        ``rays (B, 3, H * W)`` and ``offset (B, 3, 1)``: ``rays + q * offset`` is
        ``(z * gx, z * gy, z) * q`` with ``z`` the point's depth in the reference camera. Planes
        rather than points: every per-depth operation then runs over contiguous planes with one
        scalar per batch row (the ``(B, HW, 3)`` layout broadcasts over a last dimension of 3,
        a strided path on the CPU).
    """
    h, w = hw
    dtype = K.dtype if K.is_floating_point() else torch.float32
    K = K.to(dtype)
    T = T_ref_tgt.to(dtype)
    # grid_sample's coordinates: g = 2 u / (W - 1) - 1, folded into the projection.
    to_grid = torch.tensor(
        [[2.0 / max(w - 1, 1), 0.0, -1.0], [0.0, 2.0 / max(h - 1, 1), -1.0], [0.0, 0.0, 1.0]],
        dtype=dtype,
        device=K.device,
    )
    P = to_grid @ K  # (B, 3, 3)
    grid = pixel_grid(h, w, K.device, dtype).reshape(1, 3, h * w)
    rays = (P @ T[:, :3, :3] @ invert_intrinsics(K)) @ grid  # (B, 3, HW)
    offset = P @ T[:, :3, 3:]  # (B, 3, 1)
    return rays, offset


def sample_reprojected(
    features_ref: torch.Tensor,
    rays: torch.Tensor,
    offset: torch.Tensor,
    inv_depth_tgt: torch.Tensor,
    min_depth: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample reference features at the target pixels' projections (:func:`reprojection`).

    Args:
        features_ref: ``(B, C, H, W)`` reference features (or an image).
        rays, offset: ``(B, 3, h * w)`` and ``(B, 3, 1)`` from :func:`reprojection` (made for
            the reference's ``(H, W)``; ``h * w`` rays: all its pixels, or a subset of them).
        inv_depth_tgt: ``(B, 1, h, w)`` target inverse depth (1/m) at the rays' pixels, clamped
            to >= 1e-6.
        min_depth: reference-frame depth below which a projection counts as behind the camera.

    Returns:
        ``warped (B, C, h, w)`` (bilinear, zeros outside) and ``valid (B, 1, h, w)`` (float
        0/1): 1 where the projection lands inside the reference image and in front of it.
    """
    b, _, h_ref, w_ref = features_ref.shape
    h, w = inv_depth_tgt.shape[-2:]
    q = inv_depth_tgt.clamp_min(1e-6).reshape(b, 1, h * w).to(rays.dtype)
    cam = torch.addcmul(rays, offset, q)  # (B, 3, HW) = (z gx, z gy, z) * q
    zq = cam[:, 2:]
    safe = torch.where(zq.abs() < 1e-12, 1e-12, zq)
    g = cam[:, :2] / safe  # (B, 2, HW)
    warped = F.grid_sample(
        features_ref,
        g.transpose(1, 2).reshape(b, h, w, 2).to(features_ref.dtype),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    # A border pixel that maps onto itself must stay valid: back-projection and projection
    # round to ~1e-13 px, which can land just outside the image (seen with float64 inverses);
    # the tolerance is 1e-4 px in grid units.
    g_abs = g.abs()
    inside = (g_abs[:, :1] <= 1.0 + 2e-4 / max(w_ref - 1, 1)) & (
        g_abs[:, 1:] <= 1.0 + 2e-4 / max(h_ref - 1, 1)
    )
    valid = inside & (zq > min_depth * q)
    return warped, valid.reshape(b, 1, h, w).to(features_ref.dtype)


def warp(
    features_ref: torch.Tensor,
    inv_depth_tgt: torch.Tensor,
    K: torch.Tensor,
    T_ref_tgt: torch.Tensor,
    min_depth: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample reference features at the target pixels' projections into the reference view.

    Every target pixel is back-projected with its depth ``1 / inv_depth_tgt``, moved into the
    reference camera with ``T_ref_tgt`` and projected; the reference features are sampled there
    bilinearly (zeros outside the image). One :func:`reprojection` and one
    :func:`sample_reprojected`: costs over several depths share the first.

    Args:
        features_ref: ``(B, C, H, W)`` reference features (or an image).
        inv_depth_tgt: ``(B, 1, H, W)`` target inverse depth (1/m) at the same resolution.
        K: ``(B, 3, 3)`` intrinsics at that resolution (shared by both views).
        T_ref_tgt: ``(B, 4, 4)`` target-to-reference rigid transform.
        min_depth: reference-frame depth below which a projection counts as behind the camera.

    Returns:
        ``warped (B, C, H, W)`` and ``valid (B, 1, H, W)`` (float 0/1): 1 where the projection
        lands inside the reference image and in front of the camera.
    """
    rays, offset = reprojection(K.to(inv_depth_tgt.dtype), T_ref_tgt, features_ref.shape[-2:])
    return sample_reprojected(features_ref, rays, offset, inv_depth_tgt, min_depth)


# ---------------------------------------------------------------------------------------------
# Poses (numpy, float64): scipy's Rotation does the quaternion work.
# ---------------------------------------------------------------------------------------------


def pose_from_quat(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 pose(s) from translation ``(..., 3)`` and scalar-last quaternion ``(..., 4)``."""
    translation = np.asarray(translation, dtype=np.float64)
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    batch = translation.shape[:-1]
    T = np.tile(np.eye(4), (*batch, 1, 1))
    T[..., :3, :3] = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(*batch, 3, 3)
    T[..., :3, 3] = translation
    return T


def pose_to_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split pose(s) ``(..., 4, 4)`` into translation ``(..., 3)`` and quaternion ``(..., 4)``
    (scalar-last, xyzw)."""
    T = np.asarray(T, dtype=np.float64)
    batch = T.shape[:-2]
    quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(*batch, 4)
    return T[..., :3, 3].copy(), quat


def ned_to_opencv(T_ned: np.ndarray) -> np.ndarray:
    """Convert TartanAir NED camera-to-world pose(s) ``(..., 4, 4)`` to OpenCV axes.

    ``T_cv = M @ P @ inv(M)`` with ``M`` = :data:`NED_TO_OPENCV` (docs/datasets.md §2).
    """
    return NED_TO_OPENCV @ np.asarray(T_ned, dtype=np.float64) @ NED_TO_OPENCV.T


def opencv_to_ned(T_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_to_opencv`."""
    return NED_TO_OPENCV.T @ np.asarray(T_cv, dtype=np.float64) @ NED_TO_OPENCV


def invert_pose(T: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Closed-form inverse of rigid transform(s) ``(..., 4, 4)`` (numpy or torch)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    if isinstance(T, torch.Tensor):
        out = torch.zeros_like(T)
        Rt = R.transpose(-1, -2)
    else:
        out = np.zeros_like(np.asarray(T, dtype=np.float64))
        Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -(Rt @ t)
    out[..., 3, 3] = 1.0
    return out


def relative_pose(
    T_world_ref: np.ndarray | torch.Tensor, T_world_tgt: np.ndarray | torch.Tensor
) -> np.ndarray | torch.Tensor:
    """``T_ref_tgt = inv(T_world_ref) @ T_world_tgt``: maps target-camera points into the
    reference camera."""
    return invert_pose(T_world_ref) @ T_world_tgt


def is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    """True if ``T`` is a finite 4x4 (or 3x4) rigid transform (orthonormal R with det +1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=atol) or abs(np.linalg.det(R) - 1.0) > atol:
        return False
    return T.shape == (3, 4) or np.allclose(T[3], [0, 0, 0, 1], atol=atol)


def perturb_pose(
    T: np.ndarray,
    max_translation: float,
    max_rotation_deg: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Compose pose ``T (4, 4)`` with a random rigid error, to mimic VIO drift.

    The error has a translation of uniform length in ``[0, max_translation]`` (metres) along a
    random direction, and a rotation of uniform angle in ``[0, max_rotation_deg]`` about a random
    axis. It is applied on the right (in the camera frame): ``T @ dT``.
    """
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction) + 1e-12
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    dT = np.eye(4)
    dT[:3, :3] = Rotation.from_rotvec(
        axis * np.deg2rad(rng.uniform(0.0, max_rotation_deg))
    ).as_matrix()
    dT[:3, 3] = direction * rng.uniform(0.0, max_translation)
    return np.asarray(T, dtype=np.float64) @ dT


def rotation_angle_deg(T: np.ndarray) -> float:
    """Rotation angle of a pose in degrees."""
    return float(np.rad2deg(Rotation.from_matrix(np.asarray(T)[:3, :3]).magnitude()))
