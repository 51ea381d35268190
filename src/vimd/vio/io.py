"""VIO inputs (VOID-like sequence, TartanAir trajectory, ROS1 bag) and the VOID-layout output.

Inputs (:func:`open_input` picks by what the path holds):

* **VOID-like sequence** (a ``data/<seq>`` folder): ``image/<timestamp>.png``, ``imu.txt``
  (``t wx wy wz ax ay az``, ``#`` comments; :func:`vimd.synthetic.writers.common.write_imu_text`),
  and ``calibration.json`` (:func:`vimd.vio.config.read_calibration`) or, without it,
  ``K.txt`` plus the ``T_cam_imu (row-major 4x4): ...`` line of the ``imu.txt`` header.
  Ground truth when present: ``absolute_pose_gt/`` (poses), ``ground_truth/`` (depth).
* **TartanAir trajectory** (``.../P000``): ``image_left/NNNNNN_left.png`` at ``i / fps``,
  ``imu.txt`` and ``calibration.json`` (written by
  :func:`vimd.synthetic.writers.tartanair.write_tartanair`); ground truth ``pose_left.txt``
  and ``depth_left/``.
* **ROS1 bag**: colour and IMU topics (AR Table names by default); calibration from
  ``calibration`` (a ``calibration.json``) or the AR Table Kalibr values scaled to the image
  size; ground truth ``<stem>_groundtruth.txt`` (IMU poses) when present.

Output (:func:`write_output`), the layout every DataModule reads::

    DIR/absolute_pose/<frame>.txt   4x4 camera-to-world (metres, np.savetxt)
        sparse_depth/<frame>.png    uint16, metres x 256, 0 = no point
        validity_map/<frame>.png    uint16, 256 where a point exists
        landmarks/<frame>.txt       id u v depth(m) depth_std(m) per point (extension)
        trajectory.txt              timestamp tx ty tz qx qy qz qw (camera-to-world)
        K.txt                       3x3 intrinsics
        vio_summary.json            counts, timings, options, metrics when GT exists
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vimd.data.bags import (
    decode_image,
    header_stamp,
    imu_row,
    open_reader,
    read_messages,
    to_rgb8,
)
from vimd.data.calibrations import AR_TABLE_HW, AR_TABLE_K, AR_TABLE_T_CAM_IMU
from vimd.data.io import read_trajectory, sorted_frame_paths
from vimd.data.openvins import interpolate_poses
from vimd.data.tartanair import read_tartanair_poses
from vimd.vio.config import Calibration, check_calibration, read_calibration
from vimd.vio.errors import CalibrationError, VioInputError
from vimd.vio.imu import ImuStream
from vimd.vio.pipeline import VioResult


@dataclass
class VioInput:
    """A sequence ready for the VIO.

    Attributes:
        name: the input path (named in errors and the summary).
        kind: ``"void"``, ``"tartanair"`` or ``"bag"``.
        frame_names: output file stems, one per frame.
        times: ``(N,)`` camera timestamps (s).
        load: ``load(i) -> (H, W, 3) uint8`` RGB of frame ``i`` (or use :attr:`iterate`).
        calibration: at the image size.
        imu: the IMU stream.
        gt_T_world_cam: ``(N, 4, 4)`` ground-truth camera poses (NaN where unknown), or
            ``None``.
        gt_depth: ``gt_depth(i) -> (H, W)`` metres (0 = invalid), or ``None``.
        iterate: for streaming sources (bags), yields ``(i, image)`` in order.
    """

    name: str
    kind: str
    frame_names: list[str]
    times: np.ndarray
    calibration: Calibration
    imu: ImuStream
    load: Callable[[int], np.ndarray] | None = None
    gt_T_world_cam: np.ndarray | None = None  # noqa: N815 - the project spells poses T_a_b
    gt_depth: Callable[[int], np.ndarray] | None = None
    iterate: Callable[[], Iterator[tuple[int, np.ndarray]]] | None = None

    def images(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(index, RGB uint8 image)`` in time order."""
        if self.iterate is not None:
            yield from self.iterate()
            return
        assert self.load is not None
        for i in range(len(self.times)):
            yield i, self.load(i)


def _read_rgb_u8(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise VioInputError(f"{path}: unreadable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_imu_file(path: Path, max_gap_periods: float = 5.0) -> ImuStream:
    """``t wx wy wz ax ay az`` rows (``#`` comments) -> a checked :class:`ImuStream`."""
    if not path.is_file():
        raise VioInputError(f"{path}: IMU file not found (the VIO needs the IMU stream)")
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as err:
        raise VioInputError(f"{path}: not a numeric IMU table ({err})") from err
    return ImuStream.from_array(data, str(path), max_gap_periods)


_T_CAM_IMU_LINE = re.compile(r"T_cam_imu \(row-major 4x4\):\s*(.*)")


def _calibration_from_void(seq: Path, hw: tuple[int, int]) -> Calibration:
    """``calibration.json``, else ``K.txt`` + the ``T_cam_imu`` line of ``imu.txt``."""
    cal_path = seq / "calibration.json"
    if cal_path.is_file():
        return read_calibration(cal_path).for_image(hw)
    K_path, imu_path = seq / "K.txt", seq / "imu.txt"
    T = None
    if imu_path.is_file():
        with open(imu_path) as fh:
            for line in fh:
                if not line.startswith("#"):
                    break
                m = _T_CAM_IMU_LINE.search(line)
                if m:
                    T = np.array([float(v) for v in m.group(1).split()]).reshape(4, 4)
    if not K_path.is_file() or T is None:
        raise CalibrationError(
            f"{seq}: no calibration for the VIO: needs calibration.json (K, image_hw, "
            "T_cam_imu), or K.txt plus a 'T_cam_imu (row-major 4x4): ...' line in the imu.txt "
            "header"
        )
    K = np.loadtxt(K_path)
    return Calibration(K, hw, T, source=f"{K_path} + {imu_path}")


def _check_image_size(cal: Calibration, hw: tuple[int, int], source: str) -> None:
    """Refuse intrinsics whose principal point does not lie inside the images."""
    cx, cy = cal.K[0, 2], cal.K[1, 2]
    h, w = hw
    if not (0.25 * w < cx < 0.75 * w and 0.25 * h < cy < 0.75 * h):
        raise CalibrationError(
            f"{source}: principal point ({cx:.1f}, {cy:.1f}) is far from the centre of the "
            f"{h}x{w} images: the calibration does not belong to these images"
        )


def open_void_sequence(
    seq: Path,
    max_gap_periods: float = 5.0,
    imu_path: Path | None = None,
    calibration: Calibration | None = None,
) -> VioInput:
    """A VOID-like sequence folder (see the module docstring); ``imu_path`` and
    ``calibration`` replace the sequence's own ``imu.txt`` and calibration."""
    images = sorted_frame_paths((seq / "image").glob("*.png"))
    if not images:
        raise VioInputError(f"{seq / 'image'}: no *.png frames")
    try:
        order = np.argsort([float(p.stem) for p in images])
    except ValueError as err:
        raise VioInputError(f"{seq / 'image'}: frame names are not timestamps ({err})") from err
    images = [images[i] for i in order]
    times = np.array([float(p.stem) for p in images])
    first = _read_rgb_u8(images[0])
    hw = (int(first.shape[0]), int(first.shape[1]))
    cal = _calibration_from_void(seq, hw) if calibration is None else calibration.for_image(hw)
    _check_image_size(cal, hw, cal.source)
    imu = read_imu_file(imu_path or seq / "imu.txt", max_gap_periods)
    gt_poses = None
    gt_dir = seq / "absolute_pose_gt"
    if gt_dir.is_dir() and all((gt_dir / f"{p.stem}.txt").is_file() for p in images):
        gt_poses = np.stack([_read_pose(gt_dir / f"{p.stem}.txt") for p in images])
    gt_depth = None
    if (seq / "ground_truth").is_dir():

        def gt_depth(i: int) -> np.ndarray:
            d = cv2.imread(str(seq / "ground_truth" / images[i].name), cv2.IMREAD_UNCHANGED)
            return d.astype(np.float32) / 256.0

    return VioInput(
        name=str(seq),
        kind="void",
        frame_names=[p.stem for p in images],
        times=times,
        calibration=cal,
        imu=imu,
        load=lambda i: _read_rgb_u8(images[i]),
        gt_T_world_cam=gt_poses,
        gt_depth=gt_depth,
    )


def _read_pose(path: Path) -> np.ndarray:
    T = np.loadtxt(path)
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4):
        raise VioInputError(f"{path}: pose must be 3x4 or 4x4, got {T.shape}")
    return T


def open_tartanair_trajectory(
    traj: Path,
    fps: float = 10.0,
    imu_path: Path | None = None,
    calibration: Calibration | None = None,
    max_gap_periods: float = 5.0,
) -> VioInput:
    """A TartanAir trajectory folder (see the module docstring)."""
    images = sorted_frame_paths((traj / "image_left").glob("*_left.png"))
    if not images:
        raise VioInputError(f"{traj / 'image_left'}: no *_left.png images")
    first = _read_rgb_u8(images[0])
    hw = (int(first.shape[0]), int(first.shape[1]))
    if calibration is None:
        cal_path = traj / "calibration.json"
        if not cal_path.is_file():
            raise CalibrationError(
                f"{cal_path}: missing; the VIO needs the camera-IMU extrinsic of the IMU in "
                f"{imu_path or traj / 'imu.txt'} (pass --calibration)"
            )
        calibration = read_calibration(cal_path)
    cal = calibration.for_image(hw)
    _check_image_size(cal, hw, cal.source)
    imu = read_imu_file(imu_path or traj / "imu.txt", max_gap_periods)
    gt = None
    if (traj / "pose_left.txt").is_file():
        gt = read_tartanair_poses(traj / "pose_left.txt")
        if len(gt) != len(images):
            raise VioInputError(
                f"{traj / 'pose_left.txt'}: {len(gt)} poses but {len(images)} images"
            )
    depth_dir = traj / "depth_left"

    def gt_depth(i: int) -> np.ndarray:
        d = np.load(depth_dir / f"{images[i].stem}_depth.npy")
        return np.where(np.isfinite(d), d, 0.0).astype(np.float32)

    return VioInput(
        name=str(traj),
        kind="tartanair",
        frame_names=[p.stem for p in images],
        times=np.arange(len(images)) / float(fps),
        calibration=cal,
        imu=imu,
        load=lambda i: _read_rgb_u8(images[i]),
        gt_T_world_cam=gt,
        gt_depth=gt_depth if depth_dir.is_dir() else None,
    )


def ar_table_calibration(hw: tuple[int, int]) -> Calibration:
    """The AR Table colour camera (Kalibr) and ``T_cam_imu``, scaled to ``hw``."""
    cal = Calibration(
        AR_TABLE_K, AR_TABLE_HW, AR_TABLE_T_CAM_IMU, time_shift=0.0, source="AR Table defaults"
    )
    return cal.for_image(hw)


def open_bag(
    bag: Path,
    color_topic: str = "/d455/color/image_raw",
    imu_topic: str = "/d455/imu",
    calibration: Calibration | None = None,
    max_gap_periods: float = 5.0,
) -> VioInput:
    """A ROS1 bag (see the module docstring); images are streamed, IMU read up front."""
    if not bag.is_file():
        raise VioInputError(f"{bag}: bag file not found")
    with contextlib.closing(open_reader(bag)) as reader:
        topics = {c.topic: c for c in reader.connections}
        for topic, role in ((color_topic, "image"), (imu_topic, "IMU")):
            if topic not in topics:
                raise VioInputError(
                    f"{bag}: no {role} topic {topic!r}; the bag has {sorted(topics)}"
                )
        rows = []
        for _, t_ns, msg in read_messages(reader, bag, [topics[imu_topic]]):
            rows.append(imu_row(msg, t_ns))
        times = []
        hw: tuple[int, int] | None = None
        for _, t_ns, msg in read_messages(reader, bag, [topics[color_topic]]):
            times.append(header_stamp(msg, t_ns))
            if hw is None:
                hw = (int(msg.height), int(msg.width))
    if not times or hw is None:
        raise VioInputError(f"{bag}: image topic {color_topic!r} has no messages")
    if not rows:
        raise VioInputError(f"{bag}: IMU topic {imu_topic!r} has no messages")
    imu = ImuStream.from_array(np.array(rows), f"{bag}:{imu_topic}", max_gap_periods)
    cal = (calibration or ar_table_calibration(hw)).for_image(hw)
    _check_image_size(cal, hw, cal.source)
    t_arr = np.array(times)
    gt = None
    gt_path = bag.with_name(f"{bag.stem}_groundtruth.txt")
    if gt_path.is_file():
        t_gt, T_gt = read_trajectory(gt_path)
        t_imu = t_arr + cal.time_shift
        inside = (t_imu >= t_gt[0]) & (t_imu <= t_gt[-1])
        if inside.sum() >= 2:
            # Frames outside the mocap span get NaN poses (left out of the evaluation).
            gt = np.full((len(t_arr), 4, 4), np.nan)
            T_w_imu = interpolate_poses(t_gt, T_gt, t_imu[inside], str(gt_path))
            gt[inside] = T_w_imu @ np.linalg.inv(cal.T_cam_imu)

    def iterate() -> Iterator[tuple[int, np.ndarray]]:
        with contextlib.closing(open_reader(bag)) as reader:
            conn = [c for c in reader.connections if c.topic == color_topic]
            for i, (_, _, msg) in enumerate(read_messages(reader, bag, conn)):
                arr, enc = decode_image(msg, f"{bag}:{color_topic}")
                yield i, to_rgb8(arr, enc)

    return VioInput(
        name=str(bag),
        kind="bag",
        frame_names=[f"{t:.6f}" for t in t_arr],
        times=t_arr,
        calibration=cal,
        imu=imu,
        iterate=iterate,
        gt_T_world_cam=gt,
    )


def open_input(
    path: Path,
    *,
    fps: float = 10.0,
    imu_path: Path | None = None,
    calibration_path: Path | None = None,
    color_topic: str = "/d455/color/image_raw",
    imu_topic: str = "/d455/imu",
    max_gap_periods: float = 5.0,
) -> VioInput:
    """Open a bag, a TartanAir trajectory or a VOID-like sequence (by its contents)."""
    path = Path(path)
    cal = read_calibration(calibration_path) if calibration_path is not None else None
    if path.is_file() and path.suffix == ".bag":
        return open_bag(path, color_topic, imu_topic, cal, max_gap_periods)
    if (path / "image_left").is_dir():
        return open_tartanair_trajectory(path, fps, imu_path, cal, max_gap_periods)
    if (path / "image").is_dir():
        return open_void_sequence(path, max_gap_periods, imu_path, cal)
    raise VioInputError(
        f"{path}: not a VIO input: expected a ROS1 .bag, a TartanAir trajectory (image_left/) "
        "or a VOID-like sequence (image/ + imu.txt)"
    )


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------


def sparse_maps(
    uv: np.ndarray, depth: np.ndarray, hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(P, 2)`` / ``(P,)`` -> depth ``(H, W) float32`` (0 = none) and validity
    ``(H, W) bool`` at the rounded pixels (the nearer point wins a shared pixel)."""
    h, w = hw
    out = np.zeros((h, w), np.float32)
    if len(depth):
        col = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
        order = np.argsort(-depth)  # far first, so the near point is written last
        out[row[order], col[order]] = depth[order]
    return out, out > 0


def _png16(path: Path, arr: np.ndarray) -> None:
    if not cv2.imwrite(str(path), arr.astype(np.uint16)):
        raise OSError(f"cv2.imwrite failed for {path}")


def write_output(
    out_dir: Path,
    result: VioResult,
    frame_names: list[str],
    calibration: Calibration,
    summary: dict[str, Any],
) -> Path:
    """Write the VOID-layout output (module docstring); returns the summary path."""
    out_dir = Path(out_dir)
    for sub in ("absolute_pose", "sparse_depth", "validity_map", "landmarks"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    hw = calibration.image_hw
    rows = []
    for name, fr in zip(frame_names, result.frames, strict=True):
        np.savetxt(out_dir / "absolute_pose" / f"{name}.txt", fr.T_world_cam, fmt="%.9f")
        depth, valid = sparse_maps(fr.uv, fr.depth, hw)
        enc = np.clip(np.round(depth.astype(np.float64) * 256.0), 0, 65535).astype(np.uint16)
        _png16(out_dir / "sparse_depth" / f"{name}.png", enc)
        _png16(out_dir / "validity_map" / f"{name}.png", (valid & (enc > 0)) * 256)
        np.savetxt(
            out_dir / "landmarks" / f"{name}.txt",
            np.column_stack([fr.ids, fr.uv, fr.depth, fr.depth_std]).reshape(-1, 5),
            fmt=["%d", "%.3f", "%.3f", "%.5f", "%.5f"],
            header="id u v depth(m) depth_std(m)",
        )
        q = Rotation.from_matrix(fr.T_world_cam[:3, :3]).as_quat()
        rows.append([fr.t, *fr.T_world_cam[:3, 3], *q])
    np.savetxt(
        out_dir / "trajectory.txt",
        np.array(rows).reshape(-1, 8),
        fmt="%.9f",
        header="timestamp(s) tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes)",
    )
    np.savetxt(out_dir / "K.txt", calibration.K)
    check_calibration(calibration.K, calibration.T_cam_imu, str(out_dir))
    path = out_dir / "vio_summary.json"
    path.write_text(json.dumps(summary, indent=1, default=float))
    return path
