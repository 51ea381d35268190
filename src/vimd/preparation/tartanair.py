"""TartanAir preparation (simulated IMU, tracked sparse depth, VIO poses) and its DataModule.

:func:`prepare_trajectory` writes the ``PREPARED/<env>/<Easy|Hard>/P000/`` folder of one
trajectory (layout in :mod:`vimd.data.tartanair`, which indexes it): ``imu.txt`` simulated from
the ground-truth poses, ``sparse_depth/`` from corners tracked with the VIO error model (or an
OpenVINS import), ``pose_vio.txt`` from the drift model (or an OpenVINS run); with
``vio="gtsam"`` both come from :mod:`vimd.vio` run on the images and the simulated IMU.
:class:`TartanAirDataModule` reads the prepared trajectories (and prepares them itself with
``auto_prepare``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.calibrations import TARTANAIR_K
from vimd.data.datamodule import VimdDataModule
from vimd.data.frame import Frame
from vimd.data.io import DatasetError, read_depth, read_rgb, write_depth_png, write_trajectory
from vimd.data.openvins import camera_poses_at, import_openvins
from vimd.data.tartanair import (
    CV_WORLD_TO_ZUP,
    find_trajectories,
    index_tartanair,
    read_tartanair_poses,
    split_trajectories,
    tartanair_intrinsics,
    trajectory_frames,
)
from vimd.synthetic.imu import ImuData, ImuNoise, simulate_imu
from vimd.synthetic.vio import VioDriftModel, VioErrorModel, track_sparse_points, vio_poses
from vimd.vio.config import Calibration, vio_config
from vimd.vio.imu import ImuStream
from vimd.vio.io import VioInput, sparse_maps, write_output
from vimd.vio.run import run_vio

log = logging.getLogger(__name__)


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
    images, depths, poses_gt = _read_inputs(traj)
    out_dir.mkdir(parents=True, exist_ok=True)
    if marker.exists():
        marker.unlink()
    times = np.arange(len(images)) / fps
    # IMU = left camera (identity extrinsic): OpenCV camera axes in a z-up world. poses_gt are
    # T_cv = M P M^T (M = NED_TO_OPENCV), so the NED world is M^T T_cv and the z-up one W M^T T_cv.
    T_zup_cam = CV_WORLD_TO_ZUP @ poses_gt
    imu = _write_imu(out_dir, times, T_zup_cam, imu_rate, ImuNoise(**(imu_noise or {})), seed)
    if vio == "gtsam":
        _prepare_with_gtsam(images, out_dir, times, imu, vio_options or {})
    else:
        model = VioErrorModel(**(error_model or {}))
        if openvins_depth_dir is not None:
            counts = import_openvins(
                images, out_dir, depth_dir=Path(openvins_depth_dir), fps=fps, overwrite=True
            )
            if counts["depth_missing"]:
                log.warning("%s: %d frames without OpenVINS depth", traj, counts["depth_missing"])
        else:
            _write_tracked_sparse_depth(images, depths, out_dir, n_points, model, seed, chunk)
        if openvins_trajectory is not None:
            poses_vio = camera_poses_at(Path(openvins_trajectory), times, T_cam_imu=T_cam_imu)
        else:
            # Drift is applied in the z-up world (it acts on x, y, z and yaw about gravity).
            poses_zup = vio_poses(T_zup_cam, VioDriftModel(**(drift_model or {})), seed=seed)
            poses_vio = CV_WORLD_TO_ZUP.T @ poses_zup  # back into the world of poses_gt
        write_trajectory(out_dir / "pose_vio.txt", times, poses_vio)
    marker.write_text(json.dumps({"trajectory": str(traj), "options": options}, indent=1))
    return True


def _read_inputs(traj: Path) -> tuple[list[Path], list[Path], np.ndarray]:
    """The images, depths and ground-truth poses of ``traj``, checked to pair up."""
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
    return images, depths, poses_gt


def _write_imu(
    out_dir: Path,
    times: np.ndarray,
    T_zup_cam: np.ndarray,
    imu_rate: float,
    noise: ImuNoise,
    seed: int,
) -> ImuData:
    """``imu.txt`` simulated along the camera poses (IMU = left camera, z-up world)."""
    imu = simulate_imu(times, T_zup_cam, rate=imu_rate, noise=noise, seed=seed)
    header = "timestamp wx wy wz ax ay az (IMU = left camera, OpenCV axes, z-up world)"
    np.savetxt(
        out_dir / "imu.txt",
        np.concatenate([imu.timestamps[:, None], imu.gyro, imu.accel], axis=1),
        fmt="%.9f",
        header=header,
    )
    return imu


def _write_tracked_sparse_depth(
    images: list[Path],
    depths: list[Path],
    out_dir: Path,
    n_points: int,
    model: VioErrorModel,
    seed: int,
    chunk: int,
) -> None:
    """``sparse_depth/`` from corners tracked on the images, with the VIO error model on the
    ground-truth depth (``chunk`` frames at a time: tracks restart between chunks)."""
    sparse_dir = out_dir / "sparse_depth"
    for start in range(0, len(images), chunk):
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


def _prepare_with_gtsam(
    images: list[Path],
    out_dir: Path,
    times: np.ndarray,
    imu: ImuData,
    vio_options: dict[str, Any],
) -> None:
    """``sparse_depth/`` and ``pose_vio.txt`` from :mod:`vimd.vio` (IMU = left camera)."""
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
