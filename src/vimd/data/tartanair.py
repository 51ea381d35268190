"""TartanAir v1: trajectory folders and the ``vimd-prepare tartanair`` output, indexed.

Input layout (as distributed; an extra ``<env>/<env>/`` level from the zips is accepted)::

    ROOT/<env>/{Easy,Hard}/P000/
        image_left/000000_left.png          RGB
        depth_left/000000_left_depth.npy    float32 metres (sky: very large)
        pose_left.txt                       tx ty tz qx qy qz qw per frame, NED axes
        relative_depth/000000_left.npy      optional precomputed prior

Preparation output (``prepared_root`` mirrors the trajectory ids ``<env>/<Easy|Hard>/P000``)::

    PREPARED/<env>/<Easy|Hard>/P000/
        imu.txt                  # timestamp wx wy wz ax ay az  (200 Hz, IMU = left camera,
                                 #   OpenCV camera axes, z-up world; ImuNoise of the paper)
        sparse_depth/000000_left.png   # 16-bit PNG, metres = value / 256, 0 = no point
        pose_vio.txt             # timestamp tx ty tz qx qy qz qw, camera-to-world, OpenCV
                                 #   camera axes (simulated drift, or an imported OpenVINS run)
        (sparse_depth/ comes from tracked corners + the VIO error model, or from an imported
        OpenVINS loop_depth/ folder: ``vimd-prepare tartanair --openvins-dir``, or with
        ``vio="gtsam"`` / ``--vio gtsam`` both sparse_depth/ and pose_vio.txt come from
        :mod:`vimd.vio` run on the images and the simulated imu.txt; its poses are then in the
        VIO's own gravity-aligned world, which only relative poses use)
        vio/                     # with vio="gtsam": the VIO's full output (vimd.vio.io)
        prepare.json             # the options used; written last (marks completion)

Frame ``i`` has timestamp ``i / fps`` (TartanAir has none). Ground-truth poses are converted
from NED to OpenCV axes with :func:`vimd.ops.geometry.ned_to_opencv`; non-finite and out-of-range
depths (sky) are masked by the GT range. The split is a deterministic 70/30 permutation of the
trajectories within each difficulty (seeded), unless explicit lists are given.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vimd.data.calibrations import TARTANAIR_HW, TARTANAIR_K
from vimd.data.frame import Frame
from vimd.data.io import (
    DatasetError,
    check_intrinsics,
    check_pose,
    read_rgb,
    read_trajectory,
    sorted_frame_paths,
)
from vimd.ops.geometry import NED_TO_OPENCV, ned_to_opencv, pose_from_quat

log = logging.getLogger(__name__)

DIFFICULTIES = ("Easy", "Hard")
# NED world (z down) -> z-up world: a rotation of 180 deg about x, as IMU simulation needs.
NED_WORLD_TO_ZUP = np.diag([1.0, -1.0, -1.0, 1.0])
# The world of ned_to_opencv poses (axes permuted by NED_TO_OPENCV) -> the z-up world.
CV_WORLD_TO_ZUP = NED_WORLD_TO_ZUP @ NED_TO_OPENCV.T


def find_trajectories(root: str | Path) -> dict[str, Path]:
    """``{"<env>/<Easy|Hard>/P000": folder}`` of every trajectory below ``root``."""
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(f"{root}: TartanAir root does not exist")
    found: dict[str, Path] = {}
    for pattern in ("*/*/P*", "*/*/*/P*"):
        for traj in sorted(root.glob(pattern)):
            if traj.parent.name in DIFFICULTIES and (traj / "image_left").is_dir():
                env = traj.parent.parent.name
                found.setdefault(f"{env}/{traj.parent.name}/{traj.name}", traj)
    if not found:
        raise DatasetError(f"{root}: no TartanAir trajectories <env>/<Easy|Hard>/P*/image_left")
    return found


def split_trajectories(
    ids: list[str], train_fraction: float = 0.7, seed: int = 0
) -> tuple[list[str], list[str]]:
    """Deterministic train/test split of trajectory ids, stratified by difficulty.

    Within each difficulty the sorted ids are permuted with ``seed`` and the first
    ``floor(train_fraction * n + 0.5)`` go to train (at least one to each split when ``n >= 2``).
    """
    train, test = [], []
    for diff in sorted({i.split("/")[1] for i in ids}):
        group = sorted(i for i in ids if i.split("/")[1] == diff)
        order = np.random.default_rng(seed).permutation(len(group))
        n_train = int(np.floor(train_fraction * len(group) + 0.5))  # round half up
        if len(group) >= 2:
            n_train = min(max(n_train, 1), len(group) - 1)
        train += [group[k] for k in order[:n_train]]
        test += [group[k] for k in order[n_train:]]
    return sorted(train), sorted(test)


def read_tartanair_poses(path: Path) -> np.ndarray:
    """``pose_left.txt`` -> ``(N, 4, 4)`` camera-to-world poses in OpenCV axes."""
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: pose file not found") from err
    except ValueError as err:
        raise DatasetError(f"{path}: not a numeric pose file ({err})") from err
    if data.shape[1] != 7:
        raise DatasetError(f"{path}: expected 7 columns 'tx ty tz qx qy qz qw', got {data.shape}")
    if not np.all(np.isfinite(data)):
        rows = np.unique(np.nonzero(~np.isfinite(data))[0])
        raise DatasetError(f"{path}: pose rows {rows[:10].tolist()} hold NaN/inf")
    norms = np.linalg.norm(data[:, 3:], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        bad = int(np.argmax(np.abs(norms - 1.0)))
        raise DatasetError(
            f"{path}: row {bad} is not a rigid pose (quaternion norm {norms[bad]:.4f})"
        )
    return ned_to_opencv(pose_from_quat(data[:, :3], data[:, 3:] / norms[:, None]))


def trajectory_frames(traj: Path) -> tuple[list[Path], list[Path]]:
    """Image and depth paths of a trajectory, checked to pair up one to one."""
    images = sorted_frame_paths((traj / "image_left").glob("*_left.png"))
    if not images:
        raise DatasetError(f"{traj / 'image_left'}: no *_left.png images")
    depths = [traj / "depth_left" / f"{p.stem}_depth.npy" for p in images]
    for d in depths:
        if not d.is_file():
            raise DatasetError(f"{d}: missing depth file for image {d.stem.replace('_depth', '')}")
    return images, depths


def tartanair_intrinsics(
    image_hw: tuple[int, int], K: tuple[float, ...] = TARTANAIR_K
) -> np.ndarray:
    """The fixed TartanAir intrinsics (given at 480x640) for images of size ``image_hw``.

    Other sizes scale proportionally (``fx * W / 640``, ``cx * W / 640``, ...), which is
    TartanAir's own formula ``fx = cx = W / 2``, ``cy = H / 2`` for its 90-degree camera.
    """
    fx, fy, cx, cy = K
    sy, sx = image_hw[0] / TARTANAIR_HW[0], image_hw[1] / TARTANAIR_HW[1]
    return np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]], dtype=np.float64)


def index_tartanair(
    root: str | Path,
    prepared_root: str | Path | None,
    trajectories: list[str],
    *,
    intrinsics: tuple[float, ...] = TARTANAIR_K,
    use_gt_poses: bool = False,
    fps: float = 10.0,
    relative_depth_root: str | Path | None = None,
) -> dict[str, list[Frame]]:
    """Index trajectories (ids ``env/Easy/P000``) with their preparation output.

    Priors are read from ``<traj>/relative_depth/<stem>.npy``, or with ``relative_depth_root``
    from ``<relative_depth_root>/<env>/<Easy|Hard>/P000/relative_depth/<stem>.npy``.
    """
    found = find_trajectories(root)
    out: dict[str, list[Frame]] = {}
    for tid in trajectories:
        if tid not in found:
            raise DatasetError(f"{Path(root) / tid}: trajectory not found under {root}")
        traj = found[tid]
        images, depths = trajectory_frames(traj)
        poses_gt = read_tartanair_poses(traj / "pose_left.txt")
        if len(poses_gt) != len(images):
            raise DatasetError(
                f"{traj / 'pose_left.txt'}: {len(poses_gt)} poses but {len(images)} images in "
                f"{traj / 'image_left'}"
            )
        hw = read_rgb(images[0]).shape[:2]
        K = tartanair_intrinsics(hw, tuple(intrinsics))
        check_intrinsics(K, f"{traj} (configured TartanAir intrinsics)")
        prep = None if prepared_root is None else Path(prepared_root) / tid
        if prep is None or not (prep / "prepare.json").is_file():
            raise DatasetError(
                f"{prep or tid}: TartanAir trajectory not prepared (no prepare.json); run "
                f"`vimd-prepare tartanair --root {root} --output <prepared_root>` "
                "or set data.auto_prepare=true"
            )
        if use_gt_poses:
            poses = poses_gt
        else:
            _, poses = read_trajectory(prep / "pose_vio.txt")
            if len(poses) != len(images):
                raise DatasetError(
                    f"{prep / 'pose_vio.txt'}: {len(poses)} poses but {len(images)} images"
                )
            for i, T in enumerate(poses):
                check_pose(T, f"{prep / 'pose_vio.txt'} row {i}")
        rel_dir = (
            traj / "relative_depth"
            if relative_depth_root is None
            else Path(relative_depth_root) / tid / "relative_depth"
        )
        frames = []
        for i, (img, dep) in enumerate(zip(images, depths, strict=True)):
            sparse = prep / "sparse_depth" / f"{img.stem}.png"
            if not sparse.is_file():
                raise DatasetError(f"{sparse}: missing sparse depth for {img}")
            frames.append(
                Frame(
                    sequence=tid,
                    timestamp=f"{i / fps:.6f}",
                    image_path=str(img),
                    gt_path=str(dep),
                    gt_kind="npy",
                    sparse_path=str(sparse),
                    sparse_kind="png256",
                    K=K,
                    pose=poses[i],
                    pose_gt=poses_gt[i],
                    rel_depth_path=str(rel_dir / f"{img.stem}.npy"),
                )
            )
        out[tid] = frames
    return out
