"""Writers of the synthetic world in the real on-disk formats of VOID, TartanAir and AR Table.

Formats follow ``shared/reference/datasets.md``. Every writer is deterministic in ``seed``,
refuses to overwrite existing output unless ``overwrite=True`` (then it removes only the paths
it would write), and forwards ``**world_options`` to :func:`vimd.synthetic.world.world_options`
(e.g. ``fps=30``, ``speed=0.5``, ``vio_drift=None``, ``prior={"scale_field_std": 0.2}``).

Extensions beyond the public formats (documented, ignored by readers that do not know them):

* VOID: ``relative_depth/<ts>.npy`` (float32 H x W monocular prior), ``absolute_pose_gt/<ts>.txt``
  (ground-truth 4x4 camera-to-world; ``absolute_pose/`` holds the drifting "VIO" poses like
  XIVO's in the real release) and ``imu.txt`` per sequence (format of :func:`write_imu_text`).
* TartanAir: ``relative_depth/NNNNNN_left.npy`` and ``imu.txt`` per trajectory.
* AR Table: the bag plus ``<bag stem>_groundtruth.txt`` (IMU poses, 100 Hz).
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vimd.geometry import scale_intrinsics
from vimd.synthetic.imu import ImuData, simulate_imu
from vimd.synthetic.vio import track_sparse_points
from vimd.synthetic.world import (
    SequenceData,
    derive_seed,
    generate_sequence,
    world_options,
)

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

    ``write_void(root, **DemoWorldConfig().as_kwargs())`` takes about 20-30 s on two cores
    (``benchmarks/bench_synth.py`` prints the time).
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
            f"{existing[0]} already exists; pass overwrite=True (vimd-synth --overwrite) to replace it"
        )
    for p in existing:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _check_sizes(**sizes: int) -> None:
    for name, value in sizes.items():
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")


# ---------------------------------------------------------------------------------------------
# VOID
# ---------------------------------------------------------------------------------------------


def void_intrinsics(height: int, width: int) -> np.ndarray:
    """The VOID calibration ``(3, 3)`` scaled from 480x640 to ``(height, width)``."""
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
    VIO poses equal the truth.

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
    root = Path(root)
    _claim([root / f"void_{d}" for d in densities], overwrite)
    K = void_intrinsics(height, width)
    splits = [("train", i) for i in range(n_train_sequences)] + [
        ("test", i) for i in range(n_test_sequences)
    ]
    lists: dict[tuple[int, str], dict[str, list[str]]] = {
        (d, s): {k: [] for k in VOID_LIST_KEYS} for d in densities for s in ("train", "test")
    }
    with _progress(progress, len(splits) * n_frames, "VOID") as bar:
        for idx, (split, i) in enumerate(splits):
            name = f"synth_{split}_{i:03d}"
            seq_seed = derive_seed(seed, "void", split, i)
            t0 = 1552097915.0 + 1000.0 * idx
            data = generate_sequence(
                seq_seed, n_frames, K, height, width, opt, t0=t0, on_frame=lambda _: bar.advance()
            )
            stamps = [f"{t:.4f}" for t in data.timestamps]
            if len(set(stamps)) != len(stamps):
                raise ValueError(f"fps={opt.trajectory.fps} too high for 4-decimal VOID timestamps")
            imu = simulate_imu(
                data.timestamps,
                data.T_world_cam,
                opt.imu_rate,
                opt.imu_noise,
                opt.gravity,
                derive_seed(seq_seed, "imu"),
            )
            for d in densities:
                sparse, valid = track_sparse_points(
                    data.images,
                    data.depths,
                    d,
                    opt.vio_error,
                    seed=derive_seed(seq_seed, "sparse", d),
                )
                rel_seq = f"void_{d}/data/{name}"
                _write_void_sequence(root / rel_seq, data, stamps, sparse, valid, imu)
                for ts in stamps:
                    entry = lists[(d, split)]
                    for key, folder in VOID_LIST_KEYS.items():
                        ext = "txt" if folder == "absolute_pose" else "png"
                        entry[key].append(
                            f"{rel_seq}/K.txt"
                            if folder == "K"
                            else f"{rel_seq}/{folder}/{ts}.{ext}"
                        )
    for (d, split), entry in lists.items():
        for key, lines in entry.items():
            (root / f"void_{d}" / f"{split}_{key}.txt").write_text(
                "".join(f"{line}\n" for line in lines)
            )
    return root


def _write_void_sequence(
    seq_dir: Path,
    data: SequenceData,
    stamps: list[str],
    sparse: np.ndarray,
    valid: np.ndarray,
    imu: ImuData,
) -> None:
    for folder in (*VOID_FOLDERS, "absolute_pose_gt", "relative_depth"):
        (seq_dir / folder).mkdir(parents=True, exist_ok=True)
    np.savetxt(seq_dir / "K.txt", data.K)
    write_imu_text(
        seq_dir / "imu.txt",
        imu,
        "synthetic IMU (vimd.synthetic); IMU frame = camera frame (OpenCV axes: x right, y down,\n"
        "z forward), z-up world, gravity 9.81 m/s^2 along world -z; timestamps match image/<ts>",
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
