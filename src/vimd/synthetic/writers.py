"""Writers of the synthetic world in the real on-disk formats of VOID, TartanAir and AR Table.

Formats follow ``shared/reference/datasets.md``. Every writer is deterministic in ``seed``,
refuses to overwrite existing output unless ``overwrite=True`` (then it removes only the paths
it would write), and forwards ``**world_options`` to :func:`vimd.synthetic.world.world_options`
(e.g. ``fps=30``, ``speed=0.5``, ``vio_drift=None``, ``prior={"scale_field_std": 0.2}``).

Extensions beyond the public formats (documented, ignored by readers that do not know them):

* VOID: ``relative_depth/<ts>.npy`` (float32 H x W monocular prior), ``absolute_pose_gt/<ts>.txt``
  (ground-truth 4x4 camera-to-world; ``absolute_pose/`` holds the drifting "VIO" poses like
  XIVO's in the real release), ``imu.txt`` per sequence (format of :func:`write_imu_text`) and
  ``calibration.json`` (:func:`write_calibration`: K, T_cam_imu, IMU noise; what ``vimd-vio``
  reads).
* TartanAir: ``relative_depth/NNNNNN_left.npy``, ``imu.txt`` and ``calibration.json`` per
  trajectory.
* AR Table: the bag plus ``<bag stem>_groundtruth.txt`` (IMU poses, 100 Hz).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vimd.synthetic.imu import ImuData, fit_pose_splines, simulate_imu
from vimd.synthetic.parallel import run_parallel
from vimd.synthetic.randomize import plan_sequence
from vimd.synthetic.vio import track_sparse_points
from vimd.synthetic.world import (
    SequenceData,
    WorldOptions,
    derive_seed,
    generate_sequence,
    world_options,
)

# vimd.geometry (torch) is imported inside the functions that need it, so that the generation
# workers (vimd.synthetic.parallel), which import this module, start without torch.

# VOID release calibration (calibration.json, 640x480); distortion is ignored, as public
# loaders do, because the synthetic camera is an ideal pinhole.
VOID_K = np.array([[514.638, 0.0, 315.267], [0.0, 518.858, 247.358], [0.0, 0.0, 1.0]])
VOID_HW = (480, 640)
# AR Table colour camera (Kalibr, 848x480) and camera-IMU extrinsic: identity rotation, the
# IMU origin at t = (-0.0275, -0.0031, -0.0236) m in the colour camera frame (T_cam_imu).
AR_TABLE_K = np.array([[416.852, 0.0, 421.025], [0.0, 414.921, 237.762], [0.0, 0.0, 1.0]])
AR_TABLE_HW = (480, 848)
AR_TABLE_T_CAM_IMU = np.array(
    [
        [1.0, 0.0, 0.0, -0.0275],
        [0.0, 1.0, 0.0, -0.0031],
        [0.0, 0.0, 1.0, -0.0236],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# z-up world -> NED world (x north = x, y east = -y, z down = -z): a proper rotation.
ZUP_TO_NED = np.diag([1.0, -1.0, -1.0, 1.0])

VOID_FOLDERS = ("image", "sparse_depth", "validity_map", "ground_truth", "absolute_pose")
VOID_LIST_KEYS = {
    "image": "image",
    "sparse_depth": "sparse_depth",
    "validity_map": "validity_map",
    "ground_truth": "ground_truth",
    "absolute_pose": "absolute_pose",
    "intrinsics": "K",
}


@dataclass
class DemoWorldConfig:
    """The default demo dataset that the ``synthetic`` DataModule generates on first use.

    ``write_void(root, **DemoWorldConfig().as_kwargs())`` takes about 15 s of CPU time (35-45 s
    wall-clock on two busy shared cores); ``benchmarks/bench_synth.py`` prints the time.
    """

    seed: int = 0
    n_train_sequences: int = 4
    n_test_sequences: int = 2
    n_frames: int = 24
    height: int = 240
    width: int = 320
    densities: tuple[int, ...] = (150,)

    def as_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`write_void`."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def demo_dataset_options() -> dict[str, Any]:
    """Keyword arguments of :func:`write_void` for the default demo dataset (see
    :class:`DemoWorldConfig`): 4 train + 2 test sequences x 24 frames at 240x320, density 150."""
    return DemoWorldConfig().as_kwargs()


# ---------------------------------------------------------------------------------------------
# Small format helpers
# ---------------------------------------------------------------------------------------------


def encode_depth_png(depth: np.ndarray) -> np.ndarray:
    """Metres ``(H, W)`` -> VOID 16-bit PNG values ``round(d * 256)`` (0 stays 0, clipped)."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    d = np.where(d > 0, d, 0.0)
    return np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)


def write_png16(path: Path, array: np.ndarray) -> None:
    """Write a ``uint16`` array as a 16-bit PNG (raises if OpenCV fails)."""
    if array.dtype != np.uint16:
        raise TypeError(f"{path}: expected uint16, got {array.dtype}")
    if not cv2.imwrite(str(path), array):
        raise OSError(f"cv2.imwrite failed for {path}")


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB ``uint8 (H, W, 3)`` image (OpenCV stores BGR)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cv2.imwrite failed for {path}")


def write_imu_text(path: Path, imu: ImuData, header: str) -> None:
    """IMU side file: ``#`` header lines, then ``timestamp(s) wx wy wz ax ay az`` per sample.

    ``w`` is the body angular velocity (rad/s), ``a`` the specific force (m/s^2), both in the IMU
    frame described by ``header``; the noise-free values and biases are not written.
    """
    lines = [f"# {line}" for line in header.strip().splitlines()]
    lines.append("# timestamp(s) wx(rad/s) wy wz ax(m/s^2) ay az")
    data = np.column_stack([imu.timestamps, imu.gyro, imu.accel])
    body = "\n".join(" ".join(f"{v:.9f}" for v in row) for row in data)
    path.write_text("\n".join(lines) + "\n" + body + "\n")


def write_calibration(
    path: Path,
    K: np.ndarray,
    image_hw: tuple[int, int],
    T_cam_imu: np.ndarray,
    imu_noise: Any = None,
    imu_rate: float | None = None,
) -> None:
    """``calibration.json`` for the VIO (:func:`vimd.vio.config.read_calibration`).

    ``K`` at ``image_hw``; ``T_cam_imu`` maps IMU coordinates to camera coordinates; no time
    shift; ``imu_noise`` (an :class:`~vimd.synthetic.imu.ImuNoise`, ``None`` = noise-free) gives
    the four continuous-time densities the IMU was simulated with.
    """
    data: dict[str, Any] = {
        "K": np.asarray(K, dtype=np.float64).tolist(),
        "image_hw": [int(image_hw[0]), int(image_hw[1])],
        "T_cam_imu": np.asarray(T_cam_imu, dtype=np.float64).tolist(),
        "time_shift": 0.0,
    }
    if imu_noise is not None:
        data["imu_noise"] = {
            k: float(getattr(imu_noise, k))
            for k in (
                "accel_noise_density",
                "accel_random_walk",
                "gyro_noise_density",
                "gyro_random_walk",
            )
        }
    if imu_rate is not None:
        data["imu_rate"] = float(imu_rate)
    Path(path).write_text(json.dumps(data, indent=1))


def read_imu_text(path: Path) -> np.ndarray:
    """Read an IMU side file to ``(M, 7)``: timestamp, wx wy wz, ax ay az."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[1] != 7:
        raise ValueError(f"{path}: expected 7 columns (t wx wy wz ax ay az), got {data.shape[1]}")
    return data


@contextlib.contextmanager
def _progress(enabled: bool, total: int, description: str) -> Iterator[Any]:
    """A rich progress bar (or a no-op) whose ``advance()`` moves by one frame."""
    if not enabled:

        class _Null:
            def advance(self, n: int = 1) -> None:
                pass

        yield _Null()
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    ) as bar:
        task = bar.add_task(description, total=total)

        class _Bar:
            def advance(self, n: int = 1) -> None:
                bar.advance(task, n)

        yield _Bar()


def _claim(paths: Sequence[Path], overwrite: bool) -> None:
    """Refuse existing outputs unless ``overwrite``; with it, remove exactly those paths."""
    existing = [p for p in paths if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{existing[0]} already exists; pass overwrite=True (vimd-synth --overwrite) "
            "to replace it"
        )
    for p in existing:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _extrinsic(T: np.ndarray | Sequence[Sequence[float]] | None, default: np.ndarray) -> np.ndarray:
    """A validated 4x4 camera-IMU extrinsic (``default`` when ``None``)."""
    if T is None:
        return default.copy()
    T = np.asarray(T, dtype=np.float64)
    from vimd.geometry import is_rigid

    if T.shape != (4, 4) or not is_rigid(T):
        raise ValueError(f"T_cam_imu must be a 4x4 rigid transform, got {T.tolist()}")
    return T


def _check_sizes(**sizes: int) -> None:
    for name, value in sizes.items():
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")


# ---------------------------------------------------------------------------------------------
# VOID
# ---------------------------------------------------------------------------------------------


def void_intrinsics(height: int, width: int) -> np.ndarray:
    """The VOID calibration ``(3, 3)`` scaled from 480x640 to ``(height, width)``."""
    from vimd.geometry import scale_intrinsics

    return np.asarray(scale_intrinsics(VOID_K, VOID_HW, (height, width)), dtype=np.float64)


def write_void(
    root: Path,
    *,
    seed: int = 0,
    n_train_sequences: int = 2,
    n_test_sequences: int = 1,
    n_frames: int = 12,
    height: int = 480,
    width: int = 640,
    densities: tuple[int, ...] = (150,),
    overwrite: bool = False,
    progress: bool = False,
    T_cam_imu: np.ndarray | None = None,
    workers: int | None = None,
    revision: int = 0,
    **world_kwargs: Any,
) -> Path:
    """Write a VOID release tree at ``root`` (the ``void_release`` folder).

    Layout per density ``N``::

        void_N/data/<seq>/image/<ts>.png             RGB 8-bit
                         sparse_depth/<ts>.png       uint16, metres = value / 256, 0 = no point
                         validity_map/<ts>.png       uint16 {0, 256}
                         ground_truth/<ts>.png       uint16, metres = value / 256, 0 = invalid
                         absolute_pose/<ts>.txt      4x4 camera-to-world "VIO" pose (np.savetxt)
                         absolute_pose_gt/<ts>.txt   4x4 ground-truth camera-to-world pose
                         relative_depth/<ts>.npy     float32 (H, W) monocular prior
                         K.txt                       3x3 intrinsics
                         imu.txt                     IMU in the camera frame (see the header)
        void_N/{train,test}_{image,sparse_depth,validity_map,ground_truth,absolute_pose,
                intrinsics}.txt                      lines relative to root: void_N/data/...

    Sequences are ``synth_train_NNN`` and ``synth_test_NNN`` (different rooms), timestamps
    ``t0 + i / fps`` written with four decimals like ``1552097915.5257``. Images, ground truth
    and poses are identical for all densities; only the sparse points differ. Intrinsics: the
    VOID calibration scaled to ``(height, width)`` (no distortion). With ``vio_drift=None`` the
    VIO poses equal the truth. ``T_cam_imu`` (4x4, default identity) places the IMU of
    ``imu.txt`` in the camera frame (``T_world_imu = T_world_cam @ T_cam_imu``).

    With ``randomize`` among the world options
    (:class:`~vimd.synthetic.randomize.DomainRandomization`) every sequence draws its own
    scene family, intrinsics (its ``K.txt``), motion, prior errors, VIO errors and, when
    ``randomize.density`` is set, its number of tracked points (the same in every
    ``void_<d>`` folder, whose name is then nominal); the drawn values are written to
    ``<seq>/world.json``.

    ``workers`` processes generate the sequences in parallel (``None`` = all cores, except
    for tiny trees below :data:`AUTO_PARALLEL_PIXELS` pixel-frames, which are generated in
    this process; ``0`` = all cores; ``1`` = in this process). Every sequence is seeded by
    ``(seed, split, index)`` alone, so the tree is the same for any number of workers.

    ``revision`` does not change the output: it is a tag that a data config sets in its
    ``generation`` dict so that :class:`vimd.data.void.SyntheticDataModule`, whose cache key
    hashes that dict (not the code), regenerates a cached tree after a generator change.

    Returns:
        ``root``.
    """
    _check_sizes(n_frames=n_frames, height=height, width=width)
    if n_train_sequences < 0 or n_test_sequences < 0 or n_train_sequences + n_test_sequences < 1:
        raise ValueError(
            f"need at least one sequence, got n_train_sequences={n_train_sequences}, "
            f"n_test_sequences={n_test_sequences}"
        )
    densities = tuple(int(d) for d in densities)
    if not densities or min(densities) < 1:
        raise ValueError(f"densities must be positive point counts, got {densities}")
    opt = world_options(**world_kwargs)
    T_ci = _extrinsic(T_cam_imu, np.eye(4))
    root = Path(root)
    _claim([root / f"void_{d}" for d in densities], overwrite)
    K = void_intrinsics(height, width)
    splits = [("train", i) for i in range(n_train_sequences)] + [
        ("test", i) for i in range(n_test_sequences)
    ]
    lists: dict[tuple[int, str], dict[str, list[str]]] = {
        (d, s): {k: [] for k in VOID_LIST_KEYS} for d in densities for s in ("train", "test")
    }
    jobs = [
        _VoidJob(
            root=root,
            name=f"synth_{split}_{i:03d}",
            seed=derive_seed(seed, "void", split, i),
            t0=1552097915.0 + 1000.0 * idx,
            n_frames=n_frames,
            height=height,
            width=width,
            densities=densities,
            options=opt,
            K=K,
            T_cam_imu=T_ci,
        )
        for idx, (split, i) in enumerate(splits)
    ]
    n_workers = min(resolve_workers(workers), len(jobs))
    if workers is None and len(jobs) * n_frames * height * width < AUTO_PARALLEL_PIXELS:
        n_workers = 1  # starting processes (about 1-2 s) would cost more than it saves
    results: list[list[str] | None] = [None] * len(jobs)
    with _progress(progress, len(splits) * n_frames, "VOID") as bar:
        if n_workers <= 1:
            for k, job in enumerate(jobs):
                results[k] = _write_void_job(job, on_frame=lambda _: bar.advance())
        else:
            # Fresh worker interpreters (vimd.synthetic.parallel explains why not fork/spawn).
            # Each sequence depends only on its own seed: the same output for any worker count.
            results = list(
                run_parallel(
                    "vimd.synthetic.writers:_write_void_job",
                    jobs,
                    n_workers,
                    on_done=lambda _: bar.advance(n_frames),
                )
            )
    for job, (split, _), stamps in zip(jobs, splits, results, strict=True):
        assert stamps is not None
        for d in densities:
            rel_seq = f"void_{d}/data/{job.name}"
            entry = lists[(d, split)]
            for ts in stamps:
                for key, folder in VOID_LIST_KEYS.items():
                    ext = "txt" if folder == "absolute_pose" else "png"
                    entry[key].append(
                        f"{rel_seq}/K.txt" if folder == "K" else f"{rel_seq}/{folder}/{ts}.{ext}"
                    )
    for (d, split), entry in lists.items():
        for key, lines in entry.items():
            (root / f"void_{d}" / f"{split}_{key}.txt").write_text(
                "".join(f"{line}\n" for line in lines)
            )
    return root


# Below this many generated pixels (frames x H x W) ``workers=None`` stays in one process.
AUTO_PARALLEL_PIXELS = 2_000_000


def _refuse_randomize(opt: WorldOptions, writer: str) -> None:
    """Per-sequence randomisation is implemented by :func:`write_void` only."""
    if opt.randomize is not None:
        raise ValueError(f"{writer}: the randomize option applies to write_void only")


def resolve_workers(workers: int | None) -> int:
    """Worker processes for ``workers`` (``None`` or ``0`` = every core this process may use)."""
    if workers is None or int(workers) <= 0:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover - not Linux
            return max(1, os.cpu_count() or 1)
    return int(workers)


@dataclass
class _VoidJob:
    """Everything one worker needs to generate and write one VOID sequence (picklable)."""

    root: Path
    name: str
    seed: int
    t0: float
    n_frames: int
    height: int
    width: int
    densities: tuple[int, ...]
    options: WorldOptions
    K: np.ndarray
    T_cam_imu: np.ndarray


def _write_void_job(job: _VoidJob, on_frame: Callable[[int], None] | None = None) -> list[str]:
    """Generate one sequence (randomised per :func:`plan_sequence`) and write it for every
    density; returns its timestamps (the list lines are written by the parent)."""
    plan = plan_sequence(job.options, job.seed, job.height, job.width, job.K)
    opt = plan.options
    data = generate_sequence(
        job.seed, job.n_frames, plan.K, job.height, job.width, opt, t0=job.t0, on_frame=on_frame
    )
    stamps = [f"{t:.4f}" for t in data.timestamps]
    if len(set(stamps)) != len(stamps):
        raise ValueError(f"fps={opt.trajectory.fps} too high for 4-decimal VOID timestamps")
    imu = simulate_imu(
        data.timestamps,
        data.T_world_cam @ job.T_cam_imu,
        opt.imu_rate,
        opt.imu_noise,
        opt.gravity,
        derive_seed(job.seed, "imu"),
    )
    for d in job.densities:
        # Randomised worlds draw the point count per sequence; void_<d> is then the nominal
        # density of the folder (see DomainRandomization.density).
        n_points = d if plan.n_points is None else plan.n_points
        sparse, valid = track_sparse_points(
            data.images,
            data.depths,
            n_points,
            opt.vio_error,
            seed=derive_seed(job.seed, "sparse", d),
            K=data.K,
            T_world_cam=data.T_world_cam,
        )
        seq_dir = job.root / f"void_{d}" / "data" / job.name
        _write_void_sequence(
            seq_dir, data, stamps, sparse, valid, imu, job.T_cam_imu, opt.gravity, opt.imu_noise
        )
        if plan.info:
            (seq_dir / "world.json").write_text(json.dumps(plan.info, indent=1))
    return stamps


def _write_void_sequence(
    seq_dir: Path,
    data: SequenceData,
    stamps: list[str],
    sparse: np.ndarray,
    valid: np.ndarray,
    imu: ImuData,
    T_cam_imu: np.ndarray,
    gravity: float,
    imu_noise: Any = None,
) -> None:
    for folder in (*VOID_FOLDERS, "absolute_pose_gt", "relative_depth"):
        (seq_dir / folder).mkdir(parents=True, exist_ok=True)
    np.savetxt(seq_dir / "K.txt", data.K)
    write_imu_text(
        seq_dir / "imu.txt",
        imu,
        "synthetic IMU (vimd.synthetic); IMU axes: T_cam_imu below (identity = the camera's\n"
        f"OpenCV axes: x right, y down, z forward); z-up world, gravity {gravity:g} m/s^2 along\n"
        "world -z; timestamps match image/<ts>\n"
        "T_cam_imu (row-major 4x4): " + " ".join(f"{v:.6g}" for v in T_cam_imu.ravel()),
    )
    write_calibration(
        seq_dir / "calibration.json",
        data.K,
        data.images.shape[1:3],
        T_cam_imu,
        imu_noise,
        imu.rate,
    )
    for i, ts in enumerate(stamps):
        write_rgb(seq_dir / "image" / f"{ts}.png", data.images[i])
        write_png16(
            seq_dir / "sparse_depth" / f"{ts}.png",
            encode_depth_png(np.where(valid[i], sparse[i], 0.0)),
        )
        write_png16(seq_dir / "validity_map" / f"{ts}.png", (valid[i].astype(np.uint16) * 256))
        write_png16(seq_dir / "ground_truth" / f"{ts}.png", encode_depth_png(data.depths[i]))
        np.savetxt(seq_dir / "absolute_pose" / f"{ts}.txt", data.T_world_cam_vio[i])
        np.savetxt(seq_dir / "absolute_pose_gt" / f"{ts}.txt", data.T_world_cam[i])
        np.save(seq_dir / "relative_depth" / f"{ts}.npy", data.priors[i].astype(np.float32))


# ---------------------------------------------------------------------------------------------
# TartanAir
# ---------------------------------------------------------------------------------------------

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

    ``P = ZUP_TO_NED @ T @ M`` with ``M`` = :data:`vimd.geometry.NED_TO_OPENCV` (NED camera
    coordinates -> OpenCV camera coordinates). Reading back with
    :func:`vimd.geometry.ned_to_opencv` gives ``M @ ZUP_TO_NED @ T``: the same camera in the
    axis-permuted NED world, in which gravity points along +y.
    """
    from vimd.geometry import NED_TO_OPENCV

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
    _check_sizes(n_frames=n_frames, height=height, width=width, n_trajectories=n_trajectories)
    if n_frames < 3:
        raise ValueError(f"write_tartanair needs n_frames >= 3 for the IMU spline, got {n_frames}")
    for diff in difficulties:
        if diff not in ("Easy", "Hard"):
            raise ValueError(f"TartanAir difficulty must be 'Easy' or 'Hard', got {diff!r}")
    if not envs:
        raise ValueError("write_tartanair needs at least one environment name")
    from vimd.geometry import NED_TO_OPENCV, pose_to_quat

    opt = world_options(**world_kwargs)
    _refuse_randomize(opt, "write_tartanair")
    root = Path(root)
    _claim([root / env for env in envs], overwrite)
    K = tartanair_intrinsics(height, width)
    jobs = [(e, d, k) for e in envs for d in difficulties for k in range(n_trajectories)]
    with _progress(progress, len(jobs) * n_frames, "TartanAir") as bar:
        for env, diff, k in jobs:
            seq_opt = opt
            if diff == "Hard":
                tr = opt.trajectory
                hard = replace(
                    tr,
                    speed=tr.speed * 1.6,
                    target_step=tr.target_step * 1.5,
                    max_roll_deg=tr.max_roll_deg * 2.0,
                )
                seq_opt = replace(opt, trajectory=hard)
            seq_seed = derive_seed(seed, "tartanair", env, diff, k)
            data = generate_sequence(
                seq_seed, n_frames, K, height, width, seq_opt, on_frame=lambda _: bar.advance()
            )
            out = root / env / diff / f"P{k:03d}"
            for folder in ("image_left", "depth_left", "relative_depth"):
                (out / folder).mkdir(parents=True, exist_ok=True)
            for i in range(n_frames):
                write_rgb(out / "image_left" / f"{i:06d}_left.png", data.images[i])
                np.save(
                    out / "depth_left" / f"{i:06d}_left_depth.npy",
                    data.depths[i].astype(np.float32),
                )
                np.save(
                    out / "relative_depth" / f"{i:06d}_left.npy", data.priors[i].astype(np.float32)
                )
            t, q = pose_to_quat(zup_to_tartanair_pose(data.T_world_cam))
            np.savetxt(out / "pose_left.txt", np.column_stack([t, q]), fmt="%.10e")
            # IMU frame = camera NED body frame: T_cam_imu = M (NED -> OpenCV camera axes).
            imu = simulate_imu(
                data.timestamps,
                data.T_world_cam @ NED_TO_OPENCV,
                opt.imu_rate,
                opt.imu_noise,
                opt.gravity,
                derive_seed(seq_seed, "imu"),
            )
            write_imu_text(
                out / "imu.txt",
                imu,
                TARTANAIR_IMU_HEADER.format(
                    fps=opt.trajectory.fps, rate=opt.imu_rate, noise=opt.imu_noise
                ),
            )
            write_calibration(
                out / "calibration.json", K, (height, width), NED_TO_OPENCV, opt.imu_noise, imu.rate
            )
    return root


# ---------------------------------------------------------------------------------------------
# AR Table (ROS1 bag)
# ---------------------------------------------------------------------------------------------


def ar_table_intrinsics(height: int, width: int) -> np.ndarray:
    """The AR Table colour intrinsics (848x480 Kalibr) scaled to ``(height, width)``."""
    from vimd.geometry import scale_intrinsics

    return np.asarray(scale_intrinsics(AR_TABLE_K, AR_TABLE_HW, (height, width)), dtype=np.float64)


def write_bag(
    path: Path,
    *,
    seed: int = 0,
    n_frames: int = 12,
    height: int = 480,
    width: int = 640,
    color_topic: str = "/d455/color/image_raw",
    depth_topic: str = "/d455/aligned_depth_to_color/image_raw",
    imu_topic: str = "/d455/imu",
    imu_rate: float = 400.0,
    overwrite: bool = False,
    progress: bool = False,
    T_cam_imu: np.ndarray | None = None,
    **world_kwargs: Any,
) -> tuple[Path, Path]:
    """Write an AR Table-like ROS1 bag and its ground-truth trajectory.

    Bag contents (``rosbags``, ROS1 Noetic types):

    * ``color_topic``: ``sensor_msgs/Image`` ``rgb8`` at the world's frame rate (default 30 Hz
      here, like the D455 colour stream, unless ``fps`` is passed);
    * ``depth_topic``: ``sensor_msgs/Image`` ``16UC1``, millimetres, registered to the colour
      camera (same pixels and timestamps), under the RealSense driver's aligned-depth name;
    * ``imu_topic``: ``sensor_msgs/Imu`` at ``imu_rate`` Hz in the IMU frame, orientation unset
      (``orientation_covariance[0] = -1``, as the RealSense driver does).

    Camera model: :data:`AR_TABLE_K` scaled to ``(height, width)`` (:func:`ar_table_intrinsics`,
    i.e. fx 416.852 * W/848 ...), no distortion. Camera-IMU extrinsic ``T_cam_imu``, default
    :data:`AR_TABLE_T_CAM_IMU` (identity rotation, IMU at (-0.0275, -0.0031, -0.0236) m in the
    camera frame), no camera-IMU time shift. The trajectory file
    ``<stem>_groundtruth.txt`` holds ``# timestamp(s) tx ty tz qx qy qz qw``: the IMU pose
    ``T_world_imu = T_world_cam @ T_cam_imu`` at 100 Hz in the z-up "mocap" world.

    Returns:
        ``(bag_path, trajectory_path)``.
    """
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    _check_sizes(n_frames=n_frames, height=height, width=width)
    if n_frames < 3:
        raise ValueError(f"write_bag needs n_frames >= 3 for the IMU spline, got {n_frames}")
    if imu_rate <= 0:
        raise ValueError(f"imu_rate must be > 0, got {imu_rate}")
    world_kwargs = (
        {"fps": 30.0, **world_kwargs} if "trajectory" not in world_kwargs else world_kwargs
    )
    opt = world_options(**world_kwargs)
    _refuse_randomize(opt, "write_bag")
    T_ci = _extrinsic(T_cam_imu, AR_TABLE_T_CAM_IMU)
    path = Path(path)
    traj_path = path.with_name(f"{path.stem}_groundtruth.txt")
    _claim([path, traj_path], overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    K = ar_table_intrinsics(height, width)
    t0 = 1680000000.0
    with _progress(progress, n_frames, "bag") as bar:
        data = generate_sequence(
            derive_seed(seed, "bag"),
            n_frames,
            K,
            height,
            width,
            opt,
            t0=t0,
            on_frame=lambda _: bar.advance(),
        )
    T_world_imu = data.T_world_cam @ T_ci
    imu = simulate_imu(
        data.timestamps,
        T_world_imu,
        imu_rate,
        opt.imu_noise,
        opt.gravity,
        derive_seed(seed, "bag-imu"),
    )
    ts = get_typestore(Stores.ROS1_NOETIC)
    Image = ts.types["sensor_msgs/msg/Image"]
    Imu = ts.types["sensor_msgs/msg/Imu"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]

    def header(seq: int, t: float, frame: str) -> Any:
        ns = int(round(t * 1e9))
        return Header(seq=seq, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    with Writer(path) as writer:
        c_color = writer.add_connection(color_topic, "sensor_msgs/msg/Image", typestore=ts)
        c_depth = writer.add_connection(depth_topic, "sensor_msgs/msg/Image", typestore=ts)
        c_imu = writer.add_connection(imu_topic, "sensor_msgs/msg/Imu", typestore=ts)
        # Messages in time order, as a recorder would write them.
        events: list[tuple[float, int, int]] = [(t, 0, i) for i, t in enumerate(data.timestamps)]
        events += [(t, 1, k) for k, t in enumerate(imu.timestamps)]
        events.sort()
        cov = np.zeros(9)
        no_orientation = np.r_[-1.0, np.zeros(8)]
        for t, kind, i in events:
            t_ns = int(round(t * 1e9))
            if kind == 0:
                rgb = np.ascontiguousarray(data.images[i])
                msg = Image(
                    header=header(i, t, "d455_color_optical_frame"),
                    height=height,
                    width=width,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=3 * width,
                    data=rgb.reshape(-1),
                )
                writer.write(c_color, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
                depth_mm = np.clip(np.round(data.depths[i] * 1000.0), 0, 65535).astype("<u2")
                msg = Image(
                    header=header(i, t, "d455_color_optical_frame"),
                    height=height,
                    width=width,
                    encoding="16UC1",
                    is_bigendian=0,
                    step=2 * width,
                    data=np.frombuffer(depth_mm.tobytes(), dtype=np.uint8),
                )
                writer.write(c_depth, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
            else:
                msg = Imu(
                    header=header(i, t, "d455_imu_optical_frame"),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=no_orientation,
                    angular_velocity=Vector3(x=imu.gyro[i, 0], y=imu.gyro[i, 1], z=imu.gyro[i, 2]),
                    angular_velocity_covariance=cov,
                    linear_acceleration=Vector3(
                        x=imu.accel[i, 0], y=imu.accel[i, 1], z=imu.accel[i, 2]
                    ),
                    linear_acceleration_covariance=cov,
                )
                writer.write(c_imu, t_ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Imu"))
    # Ground truth at 100 Hz from the same splines the IMU was simulated from.
    pos, rot = fit_pose_splines(data.timestamps, T_world_imu)
    n_gt = int(np.floor((data.timestamps[-1] - data.timestamps[0]) * 100.0 + 1e-9)) + 1
    t_gt = data.timestamps[0] + np.arange(n_gt) / 100.0
    rows = np.column_stack([t_gt, pos(t_gt), rot(t_gt).as_quat()])
    np.savetxt(traj_path, rows, fmt="%.9f", header="timestamp(s) tx ty tz qx qy qz qw")
    return path, traj_path
