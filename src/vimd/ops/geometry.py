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
    rays = torch.linalg.inv(K.to(depth.dtype)) @ grid  # (B, 3, HW)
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
    bilinearly (zeros outside the image).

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
    _, _, h, w = features_ref.shape
    depth = 1.0 / inv_depth_tgt.clamp_min(1e-6)
    points_ref = transform_points(T_ref_tgt, backproject(depth, K))
    pixels, z = project(points_ref, K)
    u, v = pixels[:, 0], pixels[:, 1]
    # align_corners=True maps -1/+1 onto the centres of the border pixels, matching our
    # integer-pixel-centre convention.
    gx = 2.0 * u / max(w - 1, 1) - 1.0
    gy = 2.0 * v / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1).to(features_ref.dtype)
    warped = F.grid_sample(
        features_ref, grid, mode="bilinear", padding_mode="zeros", align_corners=True
    )
    # A border pixel that maps onto itself must stay valid: back-projection and projection
    # round to ~1e-13 px, which can land just outside [0, w - 1] (seen with float64 inverses).
    tol = 1e-4
    inside = (u >= -tol) & (u <= w - 1 + tol) & (v >= -tol) & (v <= h - 1 + tol)
    valid = (inside & (z[:, 0] > min_depth)).unsqueeze(1).to(features_ref.dtype)
    return warped, valid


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
