"""What a VIO front end would hand the depth network: sparse metric points and drifting poses.

Sparse points (:func:`track_sparse_points`): Shi-Tomasi corners (``cv2.goodFeaturesToTrack``)
are detected in the first frame and tracked frame to frame with pyramidal Lucas-Kanade
(``cv2.calcOpticalFlowPyrLK``) plus a forward-backward check; lost tracks are replaced by new
corners away from the surviving ones, up to ``n_points`` per frame. Each track is one VIO
landmark: its depth in a frame is the ground-truth depth at the tracked pixel times a
*per-landmark* relative error (a triangulated landmark is wrong consistently while it is
tracked) plus a small per-frame jitter, from :class:`VioErrorModel`:

* relative noise std ``sigma(d) = rel_noise * (1 + d / noise_growth_depth)`` (depth in metres),
  i.e. the error grows with depth as triangulation gets worse with distance;
* a fraction ``outlier_fraction`` of landmarks are outliers whose depth is multiplied by a
  factor log-uniform in ``outlier_range``.

Poses (:func:`vio_poses`): VIO drift is unobservable in x, y, z and yaw only (gravity fixes
roll and pitch), so the drift is a random walk in those four degrees of freedom whose step
grows with the distance travelled (``VioDriftModel``), applied in the world frame, plus small
white pose noise in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class VioErrorModel:
    """Error of sparse VIO depth (see the module docstring).

    Attributes:
        rel_noise: relative depth noise std at zero depth (0.02 = 2 %).
        noise_growth_depth: depth in metres at which the relative noise has doubled.
        jitter: per-frame relative noise std on top of the per-landmark error.
        outlier_fraction: fraction of landmarks that are outliers.
        outlier_range: multiplicative outlier factor range (log-uniform, either direction).
        min_depth, max_depth: points outside this ground-truth range are dropped (VIO points
            are limited in range; VI-Depth evaluation keeps 0.2-5 m).
    """

    rel_noise: float = 0.015
    noise_growth_depth: float = 3.0
    jitter: float = 0.003
    outlier_fraction: float = 0.03
    outlier_range: tuple[float, float] = (1.3, 2.0)
    min_depth: float = 0.2
    max_depth: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.outlier_fraction <= 1.0:
            raise ValueError(
                f"VioErrorModel.outlier_fraction must be in [0, 1], got {self.outlier_fraction}"
            )
        if self.rel_noise < 0 or self.jitter < 0 or self.noise_growth_depth <= 0:
            raise ValueError(
                "VioErrorModel needs rel_noise >= 0, jitter >= 0, noise_growth_depth > 0; got "
                f"{self.rel_noise}, {self.jitter}, {self.noise_growth_depth}"
            )
        if min(self.outlier_range) < 1.0:
            raise ValueError(f"VioErrorModel.outlier_range must be >= 1, got {self.outlier_range}")

    def landmark_factors(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Per-landmark standard-normal error draws ``(n,)`` and outlier factors ``(n,)``."""
        z = rng.normal(size=n)
        outlier = rng.random(n) < self.outlier_fraction
        lo, hi = np.log(self.outlier_range[0]), np.log(self.outlier_range[1])
        factor = np.exp(rng.uniform(lo, hi, size=n) * rng.choice([-1.0, 1.0], size=n))
        return z, np.where(outlier, factor, 1.0)

    def apply(
        self, depth: np.ndarray, z: np.ndarray, factor: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Noisy depth ``(n,)`` from true depth ``(n,)`` and the per-landmark ``z``, ``factor``."""
        sigma = self.rel_noise * (1.0 + depth / self.noise_growth_depth)
        noisy = depth * (1.0 + sigma * z + self.jitter * rng.normal(size=depth.shape)) * factor
        return np.maximum(noisy, 1e-3)


def _to_gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(image)


def track_sparse_points(
    images: np.ndarray,
    depths: np.ndarray,
    n_points: int,
    error_model: VioErrorModel | None = None,
    seed: int = 0,
    min_distance: float | None = None,
    quality_level: float = 1e-4,
    fb_threshold: float = 1.0,
    K: np.ndarray | None = None,
    T_world_cam: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse VIO-like depth maps from tracked corners.

    Args:
        images: ``(N, H, W, 3) uint8`` RGB frames (or ``(N, H, W)`` grey).
        depths: ``(N, H, W)`` ground-truth metric depth (0 = invalid).
        n_points: target number of points per frame (e.g. 150 / 500 / 1500, or 10-20). Frames
            with too little texture get fewer.
        error_model: depth error model (default :class:`VioErrorModel`).
        seed: random seed of the errors.
        min_distance: minimum corner spacing in pixels (default: from image area and
            ``n_points`` so that the requested count fits).
        quality_level: Shi-Tomasi quality level relative to the strongest corner.
        fb_threshold: forward-backward KLT error in pixels above which a track is dropped.
        K: ``(3, 3)`` intrinsics; with ``T_world_cam`` enables gyro-aided tracking.
        T_world_cam: ``(N, 4, 4)`` camera poses. When given (with ``K``), each KLT search starts
            at the rotation-compensated position ``K R_{i,i-1} K^-1 p`` (as gyro-aided VIO
            front ends do), so only the translational parallax is left to the tracker; only
            the relative *rotation* is used, never the depth.

    Returns:
        ``sparse (N, H, W) float32`` metric depth (0 where no point) and ``valid (N, H, W) bool``.
    """
    images = np.asarray(images)
    depths = np.asarray(depths)
    if images.shape[0] != depths.shape[0] or images.shape[1:3] != depths.shape[1:3]:
        raise ValueError(
            f"track_sparse_points: images {images.shape} and depths {depths.shape} disagree"
        )
    if n_points < 1:
        raise ValueError(f"track_sparse_points: n_points must be >= 1, got {n_points}")
    model = error_model or VioErrorModel()
    rng = np.random.default_rng(seed)
    n, h, w = depths.shape
    if min_distance is None:
        # Spacing that lets n_points corners fit with room to spare (a quarter of the area
        # per point; tighter spacing than that clusters points on the strongest texture).
        min_distance = float(np.clip(np.sqrt(0.25 * h * w / n_points), 2.0, 40.0))
    H_rot = _rotation_homographies(K, T_world_cam, n)
    sparse = np.zeros((n, h, w), np.float32)
    valid = np.zeros((n, h, w), bool)
    # Tracked pixels (M, 2) x, y, and each landmark's persistent error factors (M,).
    pts = np.zeros((0, 2), np.float32)
    z_lm = np.zeros(0)
    f_lm = np.zeros(0)
    prev_gray: np.ndarray | None = None
    for i in range(n):
        gray = _to_gray(images[i])
        if prev_gray is not None and len(pts):
            keep, pts = _track_corners(
                prev_gray, gray, pts, None if H_rot is None else H_rot[i], fb_threshold
            )
            z_lm, f_lm = z_lm[keep], f_lm[keep]
        if len(pts) < n_points:
            new = _detect_corners(gray, pts, n_points - len(pts), min_distance, quality_level)
            if new is not None:
                z_new, f_new = model.landmark_factors(len(new), rng)
                pts = np.concatenate([pts, new])
                z_lm = np.concatenate([z_lm, z_new])
                f_lm = np.concatenate([f_lm, f_new])
        prev_gray = gray
        if len(pts):
            _measure_landmarks(sparse[i], valid[i], depths[i], pts, z_lm, f_lm, model, rng)
    return sparse, valid


# Pyramidal Lucas-Kanade settings of the tracker: OpenCV's sample values.
_LK_PARAMS: dict[str, Any] = {
    "winSize": (15, 15),
    "maxLevel": 2,
    "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
}


def _rotation_homographies(
    K: np.ndarray | None, T_world_cam: np.ndarray | None, n: int
) -> np.ndarray | None:
    """``(n, 3, 3)`` maps of frame ``i-1``'s pixels into frame ``i`` under the cameras' relative
    rotation alone (row 0 unused), or ``None`` without ``K (3, 3)`` and ``T_world_cam
    (n, 4, 4)``."""
    if (K is None) != (T_world_cam is None):
        raise ValueError("track_sparse_points: pass both K and T_world_cam, or neither")
    if K is None or T_world_cam is None:
        return None
    Kd = np.asarray(K, dtype=np.float64)
    R = np.asarray(T_world_cam, dtype=np.float64)[:, :3, :3]
    if R.shape[0] != n:
        raise ValueError(f"track_sparse_points: {R.shape[0]} poses for {n} frames")
    H_rot = np.zeros((n, 3, 3))
    for i in range(1, n):
        # Pixels of frame i-1 under pure rotation into frame i: K R_i^T R_{i-1} K^-1.
        H_rot[i] = Kd @ R[i].T @ R[i - 1] @ np.linalg.inv(Kd)
    return H_rot


def _track_corners(
    prev_gray: np.ndarray,
    gray: np.ndarray,
    pts: np.ndarray,
    H_rot: np.ndarray | None,
    fb_threshold: float,
) -> tuple[np.ndarray, np.ndarray]:
    """KLT of ``pts (M, 2) float32`` from ``prev_gray`` to ``gray`` (both ``(H, W) uint8``),
    started at the rotation-compensated positions when ``H_rot (3, 3)`` is given.

    Returns ``keep (M,) bool`` (tracked both ways within ``fb_threshold`` pixels and inside the
    image) and the kept tracks' new positions ``(K, 2) float32``.
    """
    h, w = gray.shape
    p0 = pts.reshape(-1, 1, 2)
    if H_rot is not None:
        guess = np.c_[pts, np.ones(len(pts))] @ H_rot.T
        init = (guess[:, :2] / guess[:, 2:3]).astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            prev_gray, gray, p0, init, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **_LK_PARAMS
        )
    else:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, **_LK_PARAMS)
    pb, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, **_LK_PARAMS)
    fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
    keep = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < fb_threshold)
    p1 = p1.reshape(-1, 2)
    keep &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    return keep, p1[keep]


def _detect_corners(
    gray: np.ndarray,
    pts: np.ndarray,
    n_wanted: int,
    min_distance: float,
    quality_level: float,
) -> np.ndarray | None:
    """Up to ``n_wanted`` new Shi-Tomasi corners ``(M, 2) float32`` of ``gray (H, W)`` at least
    ``min_distance`` from the tracked ``pts (K, 2)``, or ``None`` when there is none."""
    mask = np.full(gray.shape, 255, np.uint8)
    for x, y in np.round(pts).astype(int):
        cv2.circle(mask, (int(x), int(y)), int(np.ceil(min_distance)), 0, -1)
    new = cv2.goodFeaturesToTrack(
        gray,
        maxCorners=n_wanted,
        qualityLevel=quality_level,
        minDistance=min_distance,
        mask=mask,
        blockSize=3,
    )
    if new is None:
        return None
    return new.reshape(-1, 2).astype(np.float32)


def _measure_landmarks(
    sparse: np.ndarray,
    valid: np.ndarray,
    depth: np.ndarray,
    pts: np.ndarray,
    z_lm: np.ndarray,
    f_lm: np.ndarray,
    model: VioErrorModel,
    rng: np.random.Generator,
) -> None:
    """Write the noisy depth of the landmarks at ``pts (M, 2)`` into one frame's ``sparse
    (H, W) float32`` and ``valid (H, W) bool`` (in place), from the true ``depth (H, W)`` and
    the landmarks' error factors ``z_lm, f_lm (M,)``."""
    h, w = depth.shape
    col = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    d_true = depth[row, col].astype(np.float64)
    ok = np.isfinite(d_true) & (d_true > model.min_depth) & (d_true < model.max_depth)
    d_noisy = model.apply(d_true[ok], z_lm[ok], f_lm[ok], rng)
    sparse[row[ok], col[ok]] = d_noisy.astype(np.float32)
    valid[row[ok], col[ok]] = True


@dataclass
class VioDriftModel:
    """VIO pose error (see the module docstring).

    Attributes:
        translation_drift: translation random-walk std per sqrt(metre travelled), metres.
        yaw_drift_deg: yaw random-walk std per sqrt(metre travelled), degrees.
        translation_noise: white translation noise std per frame, metres.
        rotation_noise_deg: white rotation noise std per frame, degrees.
    """

    translation_drift: float = 0.01
    yaw_drift_deg: float = 0.3
    translation_noise: float = 0.003
    rotation_noise_deg: float = 0.1


def vio_poses(
    T_world_cam: np.ndarray, drift: VioDriftModel | None = None, seed: int = 0
) -> np.ndarray:
    """Ground-truth poses ``(N, 4, 4)`` -> "VIO" estimates ``(N, 4, 4)`` with drift and noise.

    The first pose is exact (VIO is initialised there); drift then accumulates with the
    distance travelled. ``drift=None`` uses :class:`VioDriftModel` defaults.
    """
    model = drift or VioDriftModel()
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"vio_poses expects (N, 4, 4) poses, got {T.shape}")
    rng = np.random.default_rng(seed)
    n = T.shape[0]
    step = np.r_[0.0, np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)]
    sq = np.sqrt(step)
    dt = np.cumsum(rng.normal(size=(n, 3)) * sq[:, None] * model.translation_drift, axis=0)
    dyaw = np.cumsum(rng.normal(size=n) * sq * np.deg2rad(model.yaw_drift_deg))
    out = np.empty_like(T)
    for i in range(n):
        D = np.eye(4)
        # Drift: a yaw about world z around the start position, plus a translation.
        Rz = Rotation.from_rotvec([0.0, 0.0, dyaw[i]]).as_matrix()
        p0 = T[0, :3, 3]
        D[:3, :3] = Rz
        D[:3, 3] = p0 - Rz @ p0 + dt[i]
        E = np.eye(4)
        if i > 0:
            E[:3, :3] = Rotation.from_rotvec(
                rng.normal(size=3) * np.deg2rad(model.rotation_noise_deg)
            ).as_matrix()
            E[:3, 3] = rng.normal(size=3) * model.translation_noise
        out[i] = D @ T[i] @ E
    return out
