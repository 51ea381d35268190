"""Import OpenVINS outputs (trajectory, ``loop_depth`` sparse depth) for any sequence.

* Trajectory: ``timestamp(s) tx ty tz qx qy qz qw`` of the IMU in the global frame. Camera
  poses are ``T_G_C = T_G_I @ inv(T_C_I)`` with the camera-IMU extrinsic ``T_C_I``
  (``T_cam_imu``), evaluated at frame times ``t_cam + time_shift`` (Kalibr's
  ``t_imu = t_cam + timeshift_cam_imu``) by linear interpolation of the translation and
  spherical-linear interpolation of the rotation (``scipy.spatial.transform.Slerp``).
* Sparse depth: ``loop_depth`` 16UC1 PNGs in millimetres, matched to frames by nearest
  timestamp within a tolerance and re-encoded in the dataset's convention.

Output of :func:`import_openvins` (``layout="prepared"``, what the TartanAir loader reads)::

    OUT/pose_vio.txt                 timestamp tx ty tz qx qy qz qw (camera, OpenCV axes)
    OUT/sparse_depth/<stem>.png      16-bit, metres = value / 256

or ``layout="void"`` (a VOID sequence folder ``data/<seq>``)::

    OUT/absolute_pose/<stem>.txt     4x4 camera-to-world
    OUT/sparse_depth/<stem>.png, OUT/validity_map/<stem>.png  (values {0, 256})
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vimd.data.io import (
    DatasetError,
    check_pose,
    read_depth,
    read_trajectory,
    write_depth_png,
    write_trajectory,
)
from vimd.ops.geometry import invert_pose

log = logging.getLogger(__name__)


def interpolate_poses(
    t_src: np.ndarray,
    T_src: np.ndarray,
    t_query: np.ndarray,
    source: str = "trajectory",
    tolerance: float = 1e-6,
) -> np.ndarray:
    """Poses ``(Q, 4, 4)`` at ``t_query (Q,)`` from ``T_src (N, 4, 4)`` at ``t_src (N,)``.

    Query times up to ``tolerance`` seconds outside the span take the end pose.

    Raises:
        DatasetError: a query time farther outside the trajectory's span (names ``source``).
    """
    t_query = np.asarray(t_query, dtype=np.float64)
    eps = tolerance
    outside = (t_query < t_src[0] - eps) | (t_query > t_src[-1] + eps)
    if outside.any():
        bad = t_query[outside]
        raise DatasetError(
            f"{source}: {int(outside.sum())} frame time(s) outside the trajectory span "
            f"[{t_src[0]:.6f}, {t_src[-1]:.6f}] s, e.g. {bad[0]:.6f}"
        )
    tq = np.clip(t_query, t_src[0], t_src[-1])
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    out[:, :3, :3] = Slerp(t_src, Rotation.from_matrix(T_src[:, :3, :3]))(tq).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(tq, t_src, T_src[:, k, 3])
    return out


def camera_poses_at(
    trajectory: Path,
    times: np.ndarray,
    T_cam_imu: np.ndarray | None = None,
    time_shift: float = 0.0,
) -> np.ndarray:
    """Camera-to-world poses ``(Q, 4, 4)`` at camera times from an OpenVINS IMU trajectory."""
    t, T_G_I = read_trajectory(trajectory)
    T_C_I = np.eye(4) if T_cam_imu is None else check_pose(T_cam_imu, "T_cam_imu")
    T_G_I_q = interpolate_poses(t, T_G_I, np.asarray(times) + time_shift, str(trajectory))
    return T_G_I_q @ invert_pose(T_C_I)


def frame_times(frames: list[Path], fps: float | None = None) -> np.ndarray:
    """Frame times from file stems (VOID: ``1552097915.5257.png``) or index / ``fps``."""
    if fps is not None:
        return np.arange(len(frames)) / float(fps)
    try:
        return np.array([float(p.stem) for p in frames])
    except ValueError as err:
        raise DatasetError(
            f"{frames[0].parent}: frame names are not timestamps ({err}); pass fps"
        ) from err


def match_nearest(
    t_frames: np.ndarray, t_items: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest item per frame, and whether it is within ``tolerance`` seconds."""
    if len(t_items) == 0:
        return np.zeros(len(t_frames), int), np.zeros(len(t_frames), bool)
    order = np.argsort(t_items)
    ts = t_items[order]
    pos = np.clip(np.searchsorted(ts, t_frames), 1, max(len(ts) - 1, 1))
    left = np.clip(pos - 1, 0, len(ts) - 1)
    right = np.clip(pos, 0, len(ts) - 1)
    choose = np.where(np.abs(ts[left] - t_frames) <= np.abs(ts[right] - t_frames), left, right)
    return order[choose], np.abs(ts[choose] - t_frames) <= tolerance


def import_openvins(
    frames: list[Path],
    output: Path,
    *,
    trajectory: Path | None = None,
    depth_dir: Path | None = None,
    fps: float | None = None,
    T_cam_imu: np.ndarray | None = None,
    time_shift: float = 0.0,
    tolerance: float = 0.005,
    layout: str = "prepared",
    overwrite: bool = False,
) -> dict[str, int]:
    """Import an OpenVINS trajectory and/or ``loop_depth`` images for the given frames.

    Args:
        frames: the sequence's image files in time order (their stems name the outputs).
        output: output folder (see the module docstring).
        trajectory: OpenVINS trajectory file (IMU poses), or ``None``.
        depth_dir: folder of ``<timestamp>.png`` 16UC1 mm sparse depth, or ``None``.
        fps: frame rate when the frame names are indices, not timestamps.
        T_cam_imu: ``(4, 4)`` camera-IMU extrinsic (identity by default).
        time_shift: ``t_imu = t_cam + time_shift``.
        tolerance: max seconds between a frame and its depth image.
        layout: ``"prepared"`` or ``"void"``.
        overwrite: replace existing outputs (otherwise finished files are skipped).

    Returns:
        Counts: ``poses`` written, ``depth`` written, ``depth_missing`` frames without a
        depth image within tolerance (they get an empty sparse map and a logged warning).
    """
    if trajectory is None and depth_dir is None:
        raise ValueError("import_openvins needs a trajectory and/or a depth_dir")
    if layout not in ("prepared", "void"):
        raise ValueError(f"layout must be 'prepared' or 'void', got {layout!r}")
    if not frames:
        raise DatasetError(f"{output}: no frames to import for")
    times = frame_times(frames, fps)
    counts = {"poses": 0, "depth": 0, "depth_missing": 0}
    output.mkdir(parents=True, exist_ok=True)
    if trajectory is not None:
        poses = camera_poses_at(trajectory, times, T_cam_imu, time_shift)
        if layout == "prepared":
            target = output / "pose_vio.txt"
            if overwrite or not target.exists():
                write_trajectory(target, times, poses)
                counts["poses"] = len(poses)
        else:
            for f, T in zip(frames, poses, strict=True):
                target = output / "absolute_pose" / f"{f.stem}.txt"
                if overwrite or not target.exists():
                    target.parent.mkdir(parents=True, exist_ok=True)
                    np.savetxt(target, T, fmt="%.9f")
                    counts["poses"] += 1
    if depth_dir is not None:
        files = sorted(Path(depth_dir).glob("*.png"))
        if not files:
            raise DatasetError(f"{depth_dir}: no sparse depth PNGs")
        t_depth = frame_times(files)
        idx, ok = match_nearest(times, t_depth, tolerance)
        for f, i, good in zip(frames, idx, ok, strict=True):
            target = output / "sparse_depth" / f"{f.stem}.png"
            if target.exists() and not overwrite:
                continue
            if good:
                depth = read_depth(files[i], "png_mm")
                counts["depth"] += 1
            else:
                log.warning("%s: no sparse depth within %.3f s in %s", f, tolerance, depth_dir)
                counts["depth_missing"] += 1
                shape = read_depth(files[0], "png_mm").shape
                depth = np.zeros(shape, np.float32)
            write_depth_png(target, depth, "png256")
            if layout == "void":
                write_depth_png(
                    output / "validity_map" / f"{f.stem}.png", (depth > 0) * 1.0, "png256"
                )
    return counts
