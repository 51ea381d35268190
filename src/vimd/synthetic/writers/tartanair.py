"""The synthetic world as TartanAir v1 trajectories (:func:`write_tartanair`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.io import write_rgb
from vimd.synthetic.imu import simulate_imu
from vimd.synthetic.world import (
    SequenceData,
    WorldOptions,
    derive_seed,
    generate_sequence,
    world_options,
)
from vimd.synthetic.writers.common import (
    check_sizes,
    claim_outputs,
    progress_bar,
    refuse_randomize,
    write_calibration,
    write_imu_text,
)

# z-up world -> NED world (x north = x, y east = -y, z down = -z): a proper rotation.
ZUP_TO_NED = np.diag([1.0, -1.0, -1.0, 1.0])

# Written into every imu.txt: kept byte for byte (the module path it names is the writer's
# public name), so generated trees do not change.
TARTANAIR_IMU_HEADER = """synthetic TartanAir IMU (vimd.synthetic.writers.write_tartanair)
IMU frame = the left camera's NED body frame (x forward, y right, z down), no offset
world = NED (gravity +9.81 m/s^2 along +z): a level camera at rest reads a = (0, 0, -9.81)
frame i (image_left/NNNNNN_left.png) was taken at t = i / fps with fps = {fps:g} Hz
IMU rate {rate:g} Hz; noise: {noise}"""


def tartanair_intrinsics(height: int, width: int) -> np.ndarray:
    """TartanAir's pinhole ``fx = fy = cx = W / 2``, ``cy = H / 2`` (320/320/240 at 640x480)."""
    return np.array([[width / 2, 0.0, width / 2], [0.0, width / 2, height / 2], [0.0, 0.0, 1.0]])


def zup_to_tartanair_pose(T_world_cam: np.ndarray) -> np.ndarray:
    """z-up world / OpenCV-camera poses ``(..., 4, 4)`` -> TartanAir NED world / NED-camera poses.

    ``P = ZUP_TO_NED @ T @ M`` with ``M`` = :data:`vimd.ops.geometry.NED_TO_OPENCV` (NED camera
    coordinates -> OpenCV camera coordinates). Reading back with
    :func:`vimd.ops.geometry.ned_to_opencv` gives ``M @ ZUP_TO_NED @ T``: the same camera in the
    axis-permuted NED world, in which gravity points along +y.
    """
    # Lazy: ops.geometry imports torch, which the torch-free generation workers avoid.
    from vimd.ops.geometry import NED_TO_OPENCV

    return ZUP_TO_NED @ np.asarray(T_world_cam, dtype=np.float64) @ NED_TO_OPENCV


def write_tartanair(
    root: Path,
    *,
    seed: int = 0,
    envs: Sequence[str] = ("synthroom",),
    difficulties: Sequence[str] = ("Easy",),
    n_trajectories: int = 1,
    n_frames: int = 12,
    height: int = 480,
    width: int = 640,
    overwrite: bool = False,
    progress: bool = False,
    **world_kwargs: Any,
) -> Path:
    """Write a TartanAir v1 tree at ``root``.

    Layout::

        <env>/<Easy|Hard>/P00N/image_left/NNNNNN_left.png          RGB 8-bit
                               depth_left/NNNNNN_left_depth.npy    float32 metres (H, W)
                               pose_left.txt                       tx ty tz qx qy qz qw (NED)
                               relative_depth/NNNNNN_left.npy      float32 monocular prior
                               imu.txt                             IMU (header documents it)

    Intrinsics :func:`tartanair_intrinsics`; poses :func:`zup_to_tartanair_pose`. "Hard"
    trajectories move 1.6x faster with 1.5x larger view changes and twice the roll.

    Returns:
        ``root``.
    """
    check_sizes(n_frames=n_frames, height=height, width=width, n_trajectories=n_trajectories)
    if n_frames < 3:
        raise ValueError(f"write_tartanair needs n_frames >= 3 for the IMU spline, got {n_frames}")
    for diff in difficulties:
        if diff not in ("Easy", "Hard"):
            raise ValueError(f"TartanAir difficulty must be 'Easy' or 'Hard', got {diff!r}")
    if not envs:
        raise ValueError("write_tartanair needs at least one environment name")
    opt = world_options(**world_kwargs)
    refuse_randomize(opt, "write_tartanair")
    root = Path(root)
    claim_outputs([root / env for env in envs], overwrite)
    K = tartanair_intrinsics(height, width)
    jobs = [(e, d, k) for e in envs for d in difficulties for k in range(n_trajectories)]
    with progress_bar(progress, len(jobs) * n_frames, "TartanAir") as bar:
        for env, diff, k in jobs:
            seq_opt = _hard_options(opt) if diff == "Hard" else opt
            seq_seed = derive_seed(seed, "tartanair", env, diff, k)
            data = generate_sequence(
                seq_seed, n_frames, K, height, width, seq_opt, on_frame=lambda _: bar.advance()
            )
            _write_trajectory(root / env / diff / f"P{k:03d}", data, K, opt, seq_seed)
    return root


def _hard_options(opt: WorldOptions) -> WorldOptions:
    """The world options of a "Hard" trajectory: faster, larger view changes, more roll."""
    tr = opt.trajectory
    hard = replace(
        tr,
        speed=tr.speed * 1.6,
        target_step=tr.target_step * 1.5,
        max_roll_deg=tr.max_roll_deg * 2.0,
    )
    return replace(opt, trajectory=hard)


def _write_trajectory(
    out: Path, data: SequenceData, K: np.ndarray, opt: WorldOptions, seed: int
) -> None:
    """One ``P00N`` folder: images, depths, priors, NED poses, the IMU and its calibration.

    ``K (3, 3)`` at the images' size; ``opt`` gives the IMU (rate, noise, gravity), ``seed``
    its noise.
    """
    # Lazy: ops.geometry imports torch, which the torch-free generation workers avoid.
    from vimd.ops.geometry import NED_TO_OPENCV, pose_to_quat

    for folder in ("image_left", "depth_left", "relative_depth"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    for i in range(data.images.shape[0]):
        write_rgb(out / "image_left" / f"{i:06d}_left.png", data.images[i])
        np.save(out / "depth_left" / f"{i:06d}_left_depth.npy", data.depths[i].astype(np.float32))
        np.save(out / "relative_depth" / f"{i:06d}_left.npy", data.priors[i].astype(np.float32))
    t, q = pose_to_quat(zup_to_tartanair_pose(data.T_world_cam))
    np.savetxt(out / "pose_left.txt", np.column_stack([t, q]), fmt="%.10e")
    # IMU frame = camera NED body frame: T_cam_imu = M (NED -> OpenCV camera axes).
    imu = simulate_imu(
        data.timestamps,
        data.T_world_cam @ NED_TO_OPENCV,
        opt.imu_rate,
        opt.imu_noise,
        opt.gravity,
        derive_seed(seed, "imu"),
    )
    write_imu_text(
        out / "imu.txt",
        imu,
        TARTANAIR_IMU_HEADER.format(fps=opt.trajectory.fps, rate=opt.imu_rate, noise=opt.imu_noise),
    )
    write_calibration(
        out / "calibration.json", K, data.images.shape[1:3], NED_TO_OPENCV, opt.imu_noise, imu.rate
    )
