"""Initialisation: gravity direction, gyroscope bias, velocity and the metric scale.

*Static* (:func:`static_initialization`): when the IMU is at rest over the first
``InitConfig.static_window`` seconds, the mean specific force is gravity (it fixes roll and
pitch; yaw is free and set to zero), the mean angular rate is the gyroscope bias and the
velocity is zero.

*Moving* (:func:`rotation_aided_sfm` + :func:`align_visual_inertial`):

1. up-to-scale structure from motion of the first keyframes with the *rotations from the
   gyroscope* (bias zero at first; the smoother estimates it afterwards): over a second the
   gyro is far more precise than visual rotations on small images, and with known rotations
   the structure from motion is linear (:func:`rotation_aided_sfm`). The essential matrix
   instead mixes up rotation and translation under forward motion (measured on a 120x160
   synthetic sequence: 5 degrees of rotation error after 1.3 s);
2. linear visual-inertial alignment: with the camera-IMU extrinsic, each consecutive pair's
   preintegrated position and velocity deltas give six linear equations in the keyframe
   velocities, gravity (in the first camera frame) and the scale
   ``s``::

       s (c_j - c_i) - v_i dt - g dt^2 / 2 = R_i dP_ij - (R_cj - R_ci) t_ci
       v_j - v_i - g dt                    = R_i dV_ij

   (``c``: camera centres, ``R``: IMU orientations, ``t_ci``: the IMU origin in the camera
   frame). Solved by least squares, then refined with ``|g|`` fixed (two tangent-plane
   parameters on the gravity sphere, three Gauss-Newton steps).

Every step raises :class:`~vimd.vio.errors.InitializationError` with the reason when the data
cannot support it (too few tracks, a degenerate essential matrix, a negative scale, a gravity
estimate far from ``|g|``); the pipeline then retries with more keyframes and finally reports
the last reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from vimd.vio.backend import triangulate_linear
from vimd.vio.config import InitConfig
from vimd.vio.errors import InitializationError
from vimd.vio.imu import ImuStream


@dataclass
class StaticInit:
    """Result of the static initialisation: ``R_world_imu (3, 3)``, ``gyro_bias (3,)``."""

    R_world_imu: np.ndarray
    gyro_bias: np.ndarray


def gravity_aligned_rotation(up_in_body: np.ndarray) -> np.ndarray:
    """``R_world_body (3, 3)`` whose world z is ``up_in_body`` (zero yaw about it).

    The smallest rotation taking the body's measured "up" onto world +z.
    """
    u = np.asarray(up_in_body, dtype=np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(np.dot(u, z))
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def static_initialization(imu: ImuStream, t0: float, cfg: InitConfig) -> StaticInit | None:
    """Static initialisation from ``[t0, t0 + static_window]``; ``None`` when not at rest."""
    gyro, accel = imu.window(t0, t0 + cfg.static_window)
    if len(gyro) < 5:
        return None
    if gyro.std(0).max() > cfg.static_gyro_std or accel.std(0).max() > cfg.static_accel_std:
        return None
    if np.linalg.norm(gyro.mean(0)) > 0.1:  # turning steadily is not "at rest"
        return None
    return StaticInit(gravity_aligned_rotation(accel.mean(0)), gyro.mean(0))


def _translation_ransac(
    f0: np.ndarray, fj: np.ndarray, R_0j: np.ndarray, threshold: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Baseline direction ``c (3,)`` of camera j in camera 0 with the rotation known.

    Coplanarity of the two rays and the baseline: ``(f0 x R_0j fj) . c = 0`` per match, so
    two matches fix ``c`` (their cross product); RANSAC over such pairs, then a least-squares
    refit on the inliers. Returns ``c`` and the inlier mask.
    """
    a = np.cross(f0, fj @ R_0j.T)
    norm = np.linalg.norm(a, axis=1) + 1e-12
    best = np.zeros(len(a), bool)
    for _ in range(200):
        i, k = rng.choice(len(a), 2, replace=False)
        c = np.cross(a[i], a[k])
        if np.linalg.norm(c) < 1e-12:
            continue
        c /= np.linalg.norm(c)
        inl = np.abs(a @ c) / norm < threshold
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 8:
        raise InitializationError("no consistent baseline direction (too few inlier tracks)")
    return np.linalg.svd(a[best] / norm[best, None])[2][-1], best


def _reproj_ok(
    X: np.ndarray, poses: list[np.ndarray], rays: list[np.ndarray], threshold: float
) -> bool:
    """Point in front of every camera with a ray error below ``threshold`` (normalised)."""
    for T, f in zip(poses, rays, strict=True):
        Xc = T[:3, :3].T @ (X - T[:3, 3])
        if Xc[2] <= 1e-6 or np.linalg.norm(Xc[:2] / Xc[2] - f[:2]) > threshold:
            return False
    return True


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _skew(f: np.ndarray) -> np.ndarray:
    return np.array([[0, -f[2], f[1]], [f[2], 0, -f[0]], [-f[1], f[0], 0]])


def rotation_aided_sfm(
    features: list[tuple[np.ndarray, np.ndarray]],
    R_c0_c: list[np.ndarray],
    K: np.ndarray,
    min_tracks: int = 20,
    pixel_threshold: float = 1.5,
    seed: int = 0,
) -> tuple[list[np.ndarray], dict[int, np.ndarray]]:
    """Up-to-scale camera poses and points of the first keyframes, rotations from the gyro.

    With the rotations known the structure from motion is linear and well conditioned even
    for forward motion on small images (where the essential matrix confuses rotation and
    translation): the baseline of the first keyframe to the farthest one sharing
    ``min_tracks`` tracks (RANSAC, :func:`_translation_ransac`), those points triangulated,
    every other keyframe's position from its known points (linear least squares, refit
    without the points off by more than ``pixel_threshold``), then every track triangulated
    from all its keyframes.

    Args:
        features: per keyframe ``(ids (N,), pixels (N, 2))``.
        R_c0_c: per keyframe the camera rotation into the first camera's frame ``(3, 3)``.
        K: ``(3, 3)`` intrinsics.
        min_tracks: tracks the first keyframe must share with its partner.
        pixel_threshold: inlier threshold (pixels).
        seed: RANSAC seed.

    Returns:
        ``T_c0_ck (4, 4)`` per keyframe (unit first-to-partner baseline) and
        ``{track id: point (3,)}`` in the first camera frame.
    """
    n = len(features)
    K_inv = np.linalg.inv(K)
    thr = pixel_threshold / K[0, 0]
    j, Tj, points = _first_baseline(features, K_inv, R_c0_c, min_tracks, thr, seed)
    rays = [_rays(uv, K_inv) for _, uv in features]
    poses: dict[int, np.ndarray] = {0: np.eye(4), j: Tj}
    for k in [m for m in range(1, n) if m != j]:
        ids_k = features[k][0]
        sel = [(i, f) for i, f in zip(ids_k, rays[k], strict=True) if int(i) in points]
        if len(sel) < 6:
            raise InitializationError(
                f"keyframe {k} of the initialisation sees only {len(sel)} reconstructed points"
            )
        X = np.array([points[int(i)] for i, _ in sel])
        F = np.array([f for _, f in sel])
        poses[k] = _pose(R_c0_c[k], _position_from_points(R_c0_c[k], X, F, thr))
    Ts = [poses[k] for k in range(n)]
    return Ts, _triangulate_tracks(features, rays, Ts, thr)


def _rays(uv: np.ndarray, K_inv: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` -> rays ``(N, 3)`` at depth 1 (normalised image coordinates)."""
    return np.c_[uv, np.ones(len(uv))] @ K_inv.T


def _first_baseline(
    features: list[tuple[np.ndarray, np.ndarray]],
    K_inv: np.ndarray,
    R_c0_c: list[np.ndarray],
    min_tracks: int,
    thr: float,
    seed: int,
) -> tuple[int, np.ndarray, dict[int, np.ndarray]]:
    """The farthest keyframe ``j`` sharing ``min_tracks`` tracks with the first one, its pose
    ``T_c0_cj`` (unit baseline) and the shared points triangulated (first camera frame)."""
    ids0, uv0 = features[0]
    pair = None
    for j in range(len(features) - 1, 0, -1):
        common, i0, ij = np.intersect1d(ids0, features[j][0], return_indices=True)
        if len(common) >= max(min_tracks, 8):
            pair = (j, common, _rays(uv0[i0], K_inv), _rays(features[j][1][ij], K_inv))
            break
    if pair is None:
        raise InitializationError(
            f"no keyframe shares {min_tracks} tracks with the first one (structure from motion)"
        )
    j, common, f0, fj = pair
    c, inl = _translation_ransac(f0, fj, R_c0_c[j], thr, np.random.default_rng(seed))
    T0 = np.eye(4)
    # The sign of the baseline: the one that puts the points in front of both cameras.
    best_n, points, T_best = -1, {}, T0
    for sign in (1.0, -1.0):
        Tj = _pose(R_c0_c[j], sign * c)
        pts = {}
        for i, a, b in zip(common[inl], f0[inl], fj[inl], strict=True):
            X = triangulate_linear([T0, Tj], [a, b])
            if np.all(np.isfinite(X)) and _reproj_ok(X, [T0, Tj], [a, b], thr):
                pts[int(i)] = X
        if len(pts) > best_n:
            best_n, points, T_best = len(pts), pts, Tj
    if len(points) < min_tracks // 2:
        raise InitializationError(
            f"only {len(points)} points triangulated between keyframes 0 and {j}"
        )
    return j, T_best, points


def _position_from_points(R: np.ndarray, X: np.ndarray, F: np.ndarray, thr: float) -> np.ndarray:
    """A camera's position ``(3,)`` from known points ``X (P, 3)`` seen along rays ``F (P, 3)``
    with its rotation ``R`` known: linear least squares, refit without the points off by more
    than ``thr`` (normalised image units) or behind the camera."""
    keep = np.ones(len(X), bool)
    ck = np.zeros(3)
    for _ in range(3):
        # f x R^T (X - c) = 0  ->  [f]x R^T c = [f]x R^T X  (3 rows, rank 2, per point)
        A = np.concatenate([_skew(f) @ R.T for f in F[keep]])
        b = np.concatenate([_skew(f) @ R.T @ x for x, f in zip(X[keep], F[keep], strict=True)])
        ck = np.linalg.lstsq(A, b, rcond=None)[0]
        Xc = (X - ck) @ R
        err = np.linalg.norm(Xc[:, :2] / Xc[:, 2:3] - F[:, :2], axis=1)
        new_keep = (err < thr) & (Xc[:, 2] > 0)
        if new_keep.sum() < 6 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return ck


def _triangulate_tracks(
    features: list[tuple[np.ndarray, np.ndarray]],
    rays: list[np.ndarray],
    poses: list[np.ndarray],
    thr: float,
) -> dict[int, np.ndarray]:
    """Every track seen in two or more keyframes, triangulated from all of them (the ones that
    reproject within ``thr``)."""
    obs: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, (ids_k, _) in enumerate(features):
        for i, f in zip(ids_k, rays[k], strict=True):
            obs.setdefault(int(i), []).append((k, f))
    out: dict[int, np.ndarray] = {}
    for i, o in obs.items():
        if len(o) < 2:
            continue
        Ts = [poses[k] for k, _ in o]
        fs = [f for _, f in o]
        X = triangulate_linear(Ts, fs)
        if np.all(np.isfinite(X)) and _reproj_ok(X, Ts, fs, thr):
            out[i] = X
    return out


@dataclass
class Alignment:
    """Visual-inertial alignment: ``scale``, ``gravity (3,)`` in the first camera frame,
    ``velocities (N, 3)`` of the IMU at the keyframes (first camera frame, metric)."""

    scale: float
    gravity: np.ndarray
    velocities: np.ndarray


def align_visual_inertial(
    preintegrated: list[gtsam.PreintegratedCombinedMeasurements],
    T_c0_c: list[np.ndarray],
    T_cam_imu: np.ndarray,
    gravity: float,
    max_gravity_error: float,
) -> Alignment:
    """Step 3 of the module docstring.

    Args:
        preintegrated: ``N - 1`` preintegrations between consecutive keyframes (with the
            estimated gyro bias).
        T_c0_c: ``N`` up-to-scale camera poses in the first camera frame.
        T_cam_imu: ``(4, 4)`` camera-IMU extrinsic.
        gravity: the gravity magnitude (m/s^2).
        max_gravity_error: relative |g| error above which the alignment is rejected.
    """
    n = len(T_c0_c)
    R_ci, t_ci = T_cam_imu[:3, :3], T_cam_imu[:3, 3]
    R_imu = [T[:3, :3] @ R_ci for T in T_c0_c]
    lever = [T[:3, :3] @ t_ci for T in T_c0_c]  # IMU origin offset from the camera centre
    c = [T[:3, 3] for T in T_c0_c]

    def system(g_fixed: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        n_x = 3 * n + (3 if g_fixed is None else 0) + 1
        rows, rhs = [], []
        for i, pim in enumerate(preintegrated):
            dt = pim.deltaTij()
            dP, dV = np.asarray(pim.deltaPij()), np.asarray(pim.deltaVij())
            A = np.zeros((6, n_x))
            b = np.zeros(6)
            A[0:3, 3 * i : 3 * i + 3] = -dt * np.eye(3)
            A[0:3, -1] = c[i + 1] - c[i]
            b[0:3] = R_imu[i] @ dP - (lever[i + 1] - lever[i])
            A[3:6, 3 * i : 3 * i + 3] = -np.eye(3)
            A[3:6, 3 * i + 3 : 3 * i + 6] = np.eye(3)
            b[3:6] = R_imu[i] @ dV
            if g_fixed is None:
                A[0:3, 3 * n : 3 * n + 3] = -0.5 * dt * dt * np.eye(3)
                A[3:6, 3 * n : 3 * n + 3] = -dt * np.eye(3)
            else:
                b[0:3] += 0.5 * dt * dt * g_fixed
                b[3:6] += dt * g_fixed
            # Position rows in metres, velocity rows in m/s over ~dt: weight them alike.
            A[3:6] *= dt
            b[3:6] *= dt
            rows.append(A)
            rhs.append(b)
        return np.concatenate(rows), np.concatenate(rhs)

    A, b = system(None)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    g = x[3 * n : 3 * n + 3]
    g_norm = float(np.linalg.norm(g))
    if not np.isfinite(g_norm) or abs(g_norm - gravity) > max_gravity_error * gravity:
        raise InitializationError(
            f"visual-inertial alignment found |g| = {g_norm:.2f} m/s^2 instead of {gravity:g} "
            "(too little acceleration or rotation to observe scale and gravity)"
        )
    # Refine on the sphere |g| = gravity: g = gravity * normalize(g0 + B w).
    g_dir = g / g_norm
    for _ in range(3):
        B = np.linalg.svd(g_dir[None])[2][1:].T  # (3, 2) tangent basis
        A2 = np.zeros((A.shape[0], 3 * n + 2 + 1))
        A_full, b_full = system(None)
        A2[:, : 3 * n] = A_full[:, : 3 * n]
        A2[:, 3 * n : 3 * n + 2] = A_full[:, 3 * n : 3 * n + 3] @ (gravity * B)
        A2[:, -1] = A_full[:, -1]
        rhs = b_full - A_full[:, 3 * n : 3 * n + 3] @ (gravity * g_dir)
        y = np.linalg.lstsq(A2, rhs, rcond=None)[0]
        g_dir = g_dir + B @ y[3 * n : 3 * n + 2]
        g_dir /= np.linalg.norm(g_dir)
    A, b = system(gravity * g_dir)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    scale = float(x[-1])
    if not np.isfinite(scale) or scale <= 1e-6:
        raise InitializationError(
            f"visual-inertial alignment found a non-positive scale {scale:.3g}"
        )
    return Alignment(scale, gravity * g_dir, x[: 3 * n].reshape(n, 3))
