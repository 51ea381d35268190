"""TartanAir v1: trajectory folders, the ``vimd-prepare tartanair`` output, and the DataModule.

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

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.calibrations import TARTANAIR_HW, TARTANAIR_K
from vimd.data.datamodule import VimdDataModule
from vimd.data.frame import Frame
from vimd.data.io import (
    DatasetError,
    check_intrinsics,
    check_pose,
    read_depth,
    read_rgb,
    read_trajectory,
    write_depth_png,
    write_trajectory,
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
    images = sorted((traj / "image_left").glob("*_left.png"))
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


# ---------------------------------------------------------------------------------------------
# Preparation: simulated IMU, tracked sparse depth, VIO-like poses.
# ---------------------------------------------------------------------------------------------


def prepare_trajectory(
    traj: Path,
    out_dir: Path,
    *,
    fps: float = 10.0,
    imu_rate: float = 200.0,
    imu_noise: dict[str, float] | None = None,
    n_points: int = 150,
    error_model: dict[str, Any] | None = None,
    drift_model: dict[str, float] | None = None,
    openvins_trajectory: Path | None = None,
    openvins_depth_dir: Path | None = None,
    T_cam_imu: np.ndarray | None = None,
    seed: int = 0,
    chunk: int = 256,
    overwrite: bool = False,
    vio: str = "simulated",
    vio_options: dict[str, Any] | None = None,
) -> bool:
    """Prepare one trajectory (see the module docstring for the output). Idempotent.

    Args:
        traj: the trajectory folder (``.../<env>/Easy/P000``).
        out_dir: its output folder.
        fps: assumed frame rate (frame ``i`` at ``i / fps``).
        imu_rate: IMU rate (200 Hz in the paper).
        imu_noise: :class:`vimd.synthetic.imu.ImuNoise` fields (default: the paper's values).
        n_points: sparse points per frame for the tracker.
        error_model: :class:`vimd.synthetic.vio.VioErrorModel` fields.
        drift_model: :class:`vimd.synthetic.vio.VioDriftModel` fields.
        openvins_trajectory: an OpenVINS ``traj_estimate`` to use instead of simulated drift.
        openvins_depth_dir: OpenVINS ``loop_depth`` 16UC1 mm images (named by timestamp
            ``i / fps``) to use instead of tracked sparse depth.
        T_cam_imu: camera-IMU extrinsic for the OpenVINS import (default identity).
        seed: seed of noise, tracking errors and drift.
        chunk: frames tracked per chunk (bounds memory; tracks restart between chunks).
        overwrite: redo a finished trajectory.
        vio: ``"simulated"`` (the VIO error and drift models above) or ``"gtsam"`` (run
            :mod:`vimd.vio` on the images and the simulated IMU for sparse depth and poses).
        vio_options: :func:`vimd.vio.config.vio_config` options for ``vio="gtsam"``.

    Returns:
        ``True`` when work was done, ``False`` when skipped as already finished.
    """
    from vimd.synthetic.imu import ImuNoise, simulate_imu
    from vimd.synthetic.vio import VioDriftModel, VioErrorModel, track_sparse_points, vio_poses

    marker = out_dir / "prepare.json"
    options = {
        "fps": fps,
        "imu_rate": imu_rate,
        "imu_noise": imu_noise or {},
        "n_points": n_points,
        "error_model": error_model or {},
        "drift_model": drift_model or {},
        "openvins_trajectory": str(openvins_trajectory) if openvins_trajectory else None,
        "openvins_depth_dir": str(openvins_depth_dir) if openvins_depth_dir else None,
        "seed": seed,
        "chunk": chunk,
    }
    if vio not in ("simulated", "gtsam"):
        raise ValueError(f"vio must be 'simulated' or 'gtsam', got {vio!r}")
    if vio == "gtsam":  # recorded only when used, so existing preparations keep their options
        options["vio"] = {"source": vio, **(vio_options or {})}
    if marker.is_file() and not overwrite:
        previous = json.loads(marker.read_text()).get("options")
        if previous == json.loads(json.dumps(options)):
            return False
        log.info("%s: options changed, re-preparing", out_dir)
    images, depths = trajectory_frames(traj)
    poses_gt = read_tartanair_poses(traj / "pose_left.txt")
    if len(poses_gt) != len(images):
        raise DatasetError(
            f"{traj / 'pose_left.txt'}: {len(poses_gt)} poses but {len(images)} images"
        )
    if len(images) < 3:
        raise DatasetError(
            f"{traj}: {len(images)} frames; at least 3 are needed for the IMU spline"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    if marker.exists():
        marker.unlink()
    times = np.arange(len(images)) / fps
    # IMU = left camera (identity extrinsic): OpenCV camera axes in a z-up world. poses_gt are
    # T_cv = M P M^T (M = NED_TO_OPENCV), so the NED world is M^T T_cv and the z-up one W M^T T_cv.
    T_zup_cam = CV_WORLD_TO_ZUP @ poses_gt
    imu = simulate_imu(
        times, T_zup_cam, rate=imu_rate, noise=ImuNoise(**(imu_noise or {})), seed=seed
    )
    header = "timestamp wx wy wz ax ay az (IMU = left camera, OpenCV axes, z-up world)"
    np.savetxt(
        out_dir / "imu.txt",
        np.concatenate([imu.timestamps[:, None], imu.gyro, imu.accel], axis=1),
        fmt="%.9f",
        header=header,
    )
    if vio == "gtsam":
        _prepare_with_gtsam(images, out_dir, times, imu, vio_options or {})
        marker.write_text(json.dumps({"trajectory": str(traj), "options": options}, indent=1))
        return True
    model = VioErrorModel(**(error_model or {}))
    sparse_dir = out_dir / "sparse_depth"
    if openvins_depth_dir is not None:
        from vimd.data.openvins import import_openvins

        counts = import_openvins(
            images, out_dir, depth_dir=Path(openvins_depth_dir), fps=fps, overwrite=True
        )
        if counts["depth_missing"]:
            log.warning("%s: %d frames without OpenVINS depth", traj, counts["depth_missing"])
    for start in range(0, len(images) if openvins_depth_dir is None else 0, chunk):
        idx = range(start, min(start + chunk, len(images)))
        rgb = np.stack([np.round(read_rgb(images[i]) * 255).astype(np.uint8) for i in idx])
        gt_list = [read_depth(depths[i], "npy") for i in idx]
        for i, d in zip(idx, gt_list, strict=True):
            # np.stack would only say "all input arrays must have the same shape".
            if d.shape != rgb.shape[1:3]:
                raise DatasetError(
                    f"{depths[i]}: depth shape {d.shape} does not match its image {images[i]} "
                    f"{rgb.shape[1:3]}; the file is damaged or belongs to another trajectory"
                )
        gt = np.stack(gt_list)
        gt = np.where(np.isfinite(gt), gt, 0.0)
        sparse, valid = track_sparse_points(rgb, gt, n_points, error_model=model, seed=seed + start)
        for k, i in enumerate(idx):
            write_depth_png(
                sparse_dir / f"{images[i].stem}.png", np.where(valid[k], sparse[k], 0.0), "png256"
            )
    if openvins_trajectory is not None:
        from vimd.data.openvins import camera_poses_at

        poses_vio = camera_poses_at(Path(openvins_trajectory), times, T_cam_imu=T_cam_imu)
    else:
        # Drift is applied in the z-up world (it acts on x, y, z and yaw about gravity).
        poses_zup = vio_poses(T_zup_cam, VioDriftModel(**(drift_model or {})), seed=seed)
        poses_vio = CV_WORLD_TO_ZUP.T @ poses_zup  # back into the world of poses_gt
    write_trajectory(out_dir / "pose_vio.txt", times, poses_vio)
    marker.write_text(json.dumps({"trajectory": str(traj), "options": options}, indent=1))
    return True


def _prepare_with_gtsam(
    images: list[Path],
    out_dir: Path,
    times: np.ndarray,
    imu: Any,
    vio_options: dict[str, Any],
) -> None:
    """``sparse_depth/`` and ``pose_vio.txt`` from :mod:`vimd.vio` (IMU = left camera)."""
    from vimd.vio.config import Calibration, vio_config
    from vimd.vio.imu import ImuStream
    from vimd.vio.io import VioInput, write_output
    from vimd.vio.run import run_vio

    hw = read_rgb(images[0]).shape[:2]
    cal = Calibration(tartanair_intrinsics(hw), hw, np.eye(4), source=str(images[0].parent))
    stream = ImuStream(imu.timestamps, imu.gyro, imu.accel, str(out_dir / "imu.txt"))
    stream.check()
    inp = VioInput(
        name=str(images[0].parent.parent),
        kind="tartanair",
        frame_names=[p.stem for p in images],
        times=times,
        calibration=cal,
        imu=stream,
        load=lambda i: np.round(read_rgb(images[i]) * 255).astype(np.uint8),
    )
    result, summary = run_vio(inp, vio_config(**vio_options))
    write_output(out_dir / "vio", result, inp.frame_names, cal, summary)
    for name, fr in zip(inp.frame_names, result.frames, strict=True):
        from vimd.vio.io import sparse_maps

        depth, _ = sparse_maps(fr.uv, fr.depth, hw)
        write_depth_png(out_dir / "sparse_depth" / f"{name}.png", depth, "png256")
    write_trajectory(out_dir / "pose_vio.txt", times, result.T_world_cam)


class TartanAirDataModule(VimdDataModule):
    """TartanAir DataModule (``conf/data/tartanair.yaml``).

    Args:
        root: the TartanAir folder (``<env>/<Easy|Hard>/P*``).
        prepared_root: the ``vimd-prepare tartanair`` output folder.
        train_fraction: share of trajectories (per difficulty) in train (0.7).
        split_seed: seed of the trajectory split.
        train_trajectories, test_trajectories: explicit id lists (override the split).
        environments: restrict to these environments (``None``: all found).
        intrinsics: ``[fx, fy, cx, cy]`` at 480x640 (scaled to the actual image size).
        fps: assumed frame rate for the timestamps.
        use_gt_poses: use ground-truth instead of VIO poses for ``T_ref_tgt``.
        auto_prepare: run the preparation in :meth:`prepare_data` for unprepared trajectories.
        prepare: options of :func:`prepare_trajectory` for ``auto_prepare``.
        vio: sparse/pose source of the preparation, ``"simulated"`` or ``"gtsam"``
            (``vimd-prepare tartanair --vio gtsam``); :meth:`prepare_data` checks that the
            prepared trajectories used it.
        **kwargs: :class:`vimd.data.datamodule.VimdDataModule` options.
    """

    name = "tartanair"

    def __init__(
        self,
        root: str,
        prepared_root: str,
        train_fraction: float = 0.7,
        split_seed: int = 0,
        train_trajectories: list[str] | None = None,
        test_trajectories: list[str] | None = None,
        environments: list[str] | None = None,
        intrinsics: list[float] | tuple[float, ...] = TARTANAIR_K,
        fps: float = 10.0,
        use_gt_poses: bool = False,
        auto_prepare: bool = False,
        prepare: dict[str, Any] | None = None,
        vio: str = "simulated",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if vio not in ("simulated", "gtsam"):
            raise ValueError(f"vio must be 'simulated' or 'gtsam', got {vio!r}")
        self.vio = vio
        self.root = str(root)
        self.prepared_root = str(prepared_root)
        self.train_fraction = float(train_fraction)
        self.split_seed = int(split_seed)
        self.train_trajectories = list(train_trajectories) if train_trajectories else None
        self.test_trajectories = list(test_trajectories) if test_trajectories else None
        self.environments = list(environments) if environments else None
        self.intrinsics = tuple(float(v) for v in intrinsics)
        if len(self.intrinsics) != 4:
            raise ValueError(f"intrinsics must be [fx, fy, cx, cy], got {intrinsics}")
        self.fps = float(fps)
        self.use_gt_poses = bool(use_gt_poses)
        self.auto_prepare = bool(auto_prepare)
        self.prepare_options = dict(prepare or {})

    def trajectory_ids(self) -> list[str]:
        ids = sorted(find_trajectories(self.root))
        if self.environments is not None:
            ids = [i for i in ids if i.split("/")[0] in self.environments]
            if not ids:
                raise DatasetError(f"{self.root}: none of the environments {self.environments}")
        return ids

    def splits(self) -> tuple[list[str], list[str]]:
        ids = self.trajectory_ids()
        train, test = split_trajectories(ids, self.train_fraction, self.split_seed)
        return self.train_trajectories or train, self.test_trajectories or test

    def prepare_data(self) -> None:
        """Check (or with ``auto_prepare`` run) the preparation of every trajectory."""
        found = find_trajectories(self.root)
        train, test = self.splits()
        for tid in (*train, *test):
            out = Path(self.prepared_root) / tid
            if tid not in found:
                raise DatasetError(f"{Path(self.root) / tid}: trajectory not found")
            if self.auto_prepare:
                prepare_trajectory(
                    found[tid], out, fps=self.fps, **{"vio": self.vio, **self.prepare_options}
                )
            elif not (out / "prepare.json").is_file():
                raise DatasetError(
                    f"{out}: not prepared; run `vimd-prepare tartanair --root {self.root} "
                    f"--output {self.prepared_root}` or set data.auto_prepare=true"
                )
            used = json.loads((out / "prepare.json").read_text())["options"].get("vio", {})
            if used.get("source", "simulated") != self.vio:
                raise DatasetError(
                    f"{out / 'prepare.json'}: prepared with vio={used.get('source', 'simulated')}"
                    f" but data.vio={self.vio}; run `vimd-prepare tartanair --vio {self.vio} "
                    "--overwrite ...` or set data.auto_prepare=true"
                )

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        train, test = self.splits()
        return index_tartanair(
            self.root,
            self.prepared_root,
            train if split == "train" else test,
            intrinsics=self.intrinsics,
            use_gt_poses=self.use_gt_poses,
            fps=self.fps,
            relative_depth_root=self.relative_depth_root,
        )
