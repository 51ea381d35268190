"""Evaluation of a VIO run: trajectory error with ``evo`` and sparse-depth error against GT.

Trajectory (:func:`trajectory_errors`): ``evo.core`` only (its plotting and CLI stack are not
imported). The estimate is aligned to the ground truth by Umeyama, SE(3) (a VIO is metric, so
this is the fair alignment) or Sim(3) (``correct_scale``: also shows how far off the scale
is), then

* ATE: RMSE of the translation error after alignment (m, and % of the GT path length).
  Undefined when the alignment is (a camera at rest, or moving along a line only): then its
  fields are ``None`` and ``ate_undefined`` says why;
* RPE: RMSE of the relative translation (m) and rotation (deg) error over ``delta`` frames
  (alignment-free: it measures drift).

Sparse depth (:func:`sparse_depth_errors`): at every output point the GT depth of its pixel;
relative error ``|d - d_gt| / d_gt``, its median and mean, and the outlier rate (relative
error above 25 %).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

from vimd.vio.io import sparse_maps
from vimd.vio.pipeline import VioResult

# Below this GT path length (m) a degenerate alignment is reported as the camera not moving.
_AT_REST_M = 0.01
_ATE_FIELDS = (
    "ate_rmse_m_se3",
    "ate_percent_se3",
    "ate_rmse_m_sim3",
    "ate_percent_sim3",
    "sim3_scale",
)


def _undefined_ate(path_length_m: float) -> dict[str, float | str | None]:
    """The ATE fields of a trajectory that cannot be aligned, with the reason."""
    if path_length_m < _AT_REST_M:
        reason = (
            f"no motion: ATE undefined (the ground truth moves {path_length_m:.3g} m; aligning "
            "a trajectory needs motion)"
        )
    else:
        reason = (
            f"ATE undefined: the alignment is degenerate (over {path_length_m:.3g} m the "
            "ground truth or the estimate moves along a line at most)"
        )
    return {**dict.fromkeys(_ATE_FIELDS), "ate_undefined": reason}


def trajectory_errors(
    t: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray, delta: int = 10
) -> dict[str, float | str | None]:
    """ATE / RPE of camera poses ``(N, 4, 4)`` against GT ``(N, 4, 4)`` at times ``(N,)``.

    Frames whose GT pose is not finite (outside a mocap span) are left out. When the
    trajectory cannot be aligned the ATE fields are ``None`` and ``ate_undefined`` gives the
    reason; the RPE, which needs no alignment, is still computed.
    """
    from evo.core import metrics
    from evo.core.geometry import GeometryException
    from evo.core.trajectory import PoseTrajectory3D

    keep = np.all(np.isfinite(np.asarray(T_gt)), axis=(1, 2))
    t, T_est, T_gt = np.asarray(t)[keep], np.asarray(T_est)[keep], np.asarray(T_gt)[keep]
    if len(t) < 3:
        return {"evaluated_frames": float(len(t))}

    ref = PoseTrajectory3D(poses_se3=list(np.asarray(T_gt)), timestamps=np.asarray(t))
    est = PoseTrajectory3D(poses_se3=list(np.asarray(T_est)), timestamps=np.asarray(t))
    out: dict[str, float | str | None] = {
        "path_length_m": float(ref.path_length),
        "evaluated_frames": float(len(t)),
    }
    for name, sim3 in (("se3", False), ("sim3", True)):
        e = copy.deepcopy(est)
        try:
            _, _, s = e.align(ref, correct_scale=sim3)
        except GeometryException:  # Umeyama's covariance has rank < 2
            out.update(_undefined_ate(float(ref.path_length)))
            break
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, e))
        rmse = float(ape.get_statistic(metrics.StatisticsType.rmse))
        out[f"ate_rmse_m_{name}"] = rmse
        out[f"ate_percent_{name}"] = 100.0 * rmse / max(float(ref.path_length), 1e-9)
        if sim3:
            out["sim3_scale"] = float(s)
    d = int(min(delta, max(1, len(t) - 1)))
    for rel, key in (
        (metrics.PoseRelation.translation_part, "rpe_trans_m"),
        (metrics.PoseRelation.rotation_angle_deg, "rpe_rot_deg"),
    ):
        rpe = metrics.RPE(rel, delta=d, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        out[key] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    out["rpe_delta_frames"] = float(d)
    return out


def sparse_depth_errors(
    result: VioResult,
    gt_depth: Callable[[int], np.ndarray],
    image_hw: tuple[int, int],
    max_frames: int | None = None,
) -> dict[str, float]:
    """Relative error of the output sparse depth against GT depth maps (module docstring)."""
    rel = []
    n = len(result.frames) if max_frames is None else min(max_frames, len(result.frames))
    for i in range(n):
        fr = result.frames[i]
        depth, valid = sparse_maps(fr.uv, fr.depth, image_hw)
        gt = gt_depth(i)
        ok = valid & np.isfinite(gt) & (gt > 0)
        rel.append(np.abs(depth[ok] - gt[ok]) / gt[ok])
    r = np.concatenate(rel) if rel else np.zeros(0)
    if not len(r):
        return {"depth_points": 0.0}
    return {
        "depth_points": float(len(r)),
        "depth_median_rel": float(np.median(r)),
        "depth_mean_rel": float(np.mean(r)),
        "depth_outliers_25": float(np.mean(r > 0.25)),
    }
