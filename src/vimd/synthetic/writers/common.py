"""What the format writers share: IMU side files, ``calibration.json``, claiming outputs,
progress bars and argument checks.

numpy only at import time: :mod:`vimd.ops.geometry` (torch) is imported inside the functions that
need it, so that the generation workers (:mod:`vimd.synthetic.parallel`), which import the VOID
writer, start without torch.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vimd.synthetic.imu import ImuData
from vimd.synthetic.world import WorldOptions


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


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int, description: str) -> Iterator[Any]:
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


def claim_outputs(paths: Sequence[Path], overwrite: bool) -> None:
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


def checked_extrinsic(
    T: np.ndarray | Sequence[Sequence[float]] | None, default: np.ndarray
) -> np.ndarray:
    """A validated 4x4 camera-IMU extrinsic (a copy of ``default`` when ``None``)."""
    if T is None:
        return default.copy()
    T = np.asarray(T, dtype=np.float64)
    # Lazy: ops.geometry imports torch, which the generation workers start without.
    from vimd.ops.geometry import is_rigid

    if T.shape != (4, 4) or not is_rigid(T):
        raise ValueError(f"T_cam_imu must be a 4x4 rigid transform, got {T.tolist()}")
    return T


def check_sizes(**sizes: int) -> None:
    """Raise a ValueError naming the first of ``sizes`` below 1."""
    for name, value in sizes.items():
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")


def refuse_randomize(opt: WorldOptions, writer: str) -> None:
    """Per-sequence randomisation is implemented by ``write_void`` only."""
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
