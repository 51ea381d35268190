"""AR Table preparation: a ROS1 bag extracted into a cache folder, and its DataModule.

Extraction (:func:`extract_sequence`, run once by :meth:`ARTableDataModule.prepare_data`) writes
``<cache_root>/<sequence>-<key>/`` where ``key`` hashes the bag's content fingerprint
(:func:`vimd.data.bags.bag_fingerprint`), the trajectory file and every extraction option, so
an unchanged bag is never re-extracted and a changed option or bag gets a new folder::

    image/<t>.png                 colour frames inside the evaluation window (t: "%.6f" s)
    depth/<t>.png                 16-bit PNG, millimetres (the matched depth frame)
    sparse_depth/<t>.png          16-bit PNG, metres = value / 256
    frames.npz                    timestamps, depth times, T_world_cam_gt, T_world_cam (VIO)
    imu.txt                       timestamp wx wy wz ax ay az from the IMU topic
    extract.json                  the options and counts; written last (marks completion)

The frames, their time matching and the ground truth come from
:func:`vimd.data.ar_table.extract_frames` (tolerances documented there).

Sparse depth: ``sparse_source="simulated"`` tracks corners (:func:`vimd.synthetic.vio.
track_sparse_points`) with the configured VIO error model on the GT depth, or
``"openvins"`` imports ``loop_depth`` images from ``openvins_dir/<sequence>/`` (16UC1 mm).
``sparse_outlier_m`` (paper: 0.08 m) drops points off GT by more than that at load time.
Poses for ``T_ref_tgt``: ``pose_source`` ``gt``, ``simulated`` (GT + drift model) or
``openvins`` (``openvins_dir/<sequence>/traj_estimate.txt``). ``"gtsam"`` for either source
runs :mod:`vimd.vio` on the extracted colour frames and IMU with the configured calibration
(its full output in ``vio/``); ``vio=gtsam`` on the DataModule sets both.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from vimd.data.ar_table import ExtractedFrames, extract_frames, index_extracted
from vimd.data.bags import bag_fingerprint
from vimd.data.calibrations import (
    AR_TABLE_CAM_IMU_TRANSLATION,
    AR_TABLE_HW,
    AR_TABLE_INTRINSICS,
    AR_TABLE_TIME_SHIFT,
)
from vimd.data.datamodule import VimdDataModule
from vimd.data.frame import Frame
from vimd.data.io import DatasetError, read_depth, read_rgb, write_depth_png
from vimd.data.openvins import camera_poses_at, import_openvins
from vimd.ops.geometry import pose_from_quat
from vimd.synthetic.vio import VioDriftModel, VioErrorModel, track_sparse_points, vio_poses
from vimd.vio.config import Calibration, vio_config
from vimd.vio.io import VioInput, read_imu_file, sparse_maps, write_output
from vimd.vio.pipeline import VioResult
from vimd.vio.run import run_vio

log = logging.getLogger(__name__)

SPARSE_SOURCES = ("simulated", "openvins", "gtsam")
POSE_SOURCES = ("gt", "simulated", "openvins", "gtsam")


def extract_sequence(
    bag: Path,
    trajectory: Path,
    out_dir: Path,
    *,
    color_topic: str = "/d455/color/image_raw",
    depth_topic: str = "/d455/depth/image_rect_raw",
    imu_topic: str = "/d455/imu",
    T_cam_imu: np.ndarray | None = None,
    time_shift: float = AR_TABLE_TIME_SHIFT,
    depth_tolerance: float = 0.02,
    gt_tolerance: float = 0.005,
    window_start_s: float = 0.0,
    window_s: float | None = 60.0,
    sparse_source: str = "simulated",
    pose_source: str = "simulated",
    openvins_dir: Path | None = None,
    n_points: int = 150,
    error_model: dict[str, Any] | None = None,
    drift_model: dict[str, float] | None = None,
    seed: int = 0,
    chunk: int = 256,
    vio: dict[str, Any] | None = None,
    depth_registered: bool | None = None,
    depth_registration: dict[str, Any] | None = None,
) -> dict[str, int]:
    """Extract one bag into ``out_dir`` (layout in the module docstring).

    The frames: :func:`vimd.data.ar_table.extract_frames` (``depth_registered`` and
    ``depth_registration`` are documented there); then the sparse depth of ``sparse_source``
    and the poses of ``pose_source``.

    ``vio`` (used when a source is ``"gtsam"``): ``{"intrinsics": [fx, fy, cx, cy] at
    "calibration_hw": [H, W], "options": {vimd.vio.config options}}`` (AR Table defaults).

    Returns:
        Counts: ``frames`` written, ``no_depth`` and ``no_pose`` colour frames dropped.

    Raises:
        DatasetError: a missing bag/trajectory, a missing topic (lists the bag's topics), an
            image/depth size mismatch, no frame left in the window.
    """
    if sparse_source not in SPARSE_SOURCES:
        raise ValueError(
            f"sparse_source must be 'simulated', 'openvins' or 'gtsam', got {sparse_source!r}"
        )
    if pose_source not in POSE_SOURCES:
        raise ValueError(f"pose_source must be gt|simulated|openvins|gtsam, got {pose_source!r}")
    T_C_I = np.eye(4) if T_cam_imu is None else np.asarray(T_cam_imu, dtype=np.float64)
    frames = extract_frames(
        bag,
        trajectory,
        out_dir,
        color_topic=color_topic,
        depth_topic=depth_topic,
        imu_topic=imu_topic,
        T_cam_imu=T_C_I,
        time_shift=time_shift,
        depth_tolerance=depth_tolerance,
        gt_tolerance=gt_tolerance,
        window_start_s=window_start_s,
        window_s=window_s,
        depth_registered=depth_registered,
        depth_registration=depth_registration,
    )
    (out_dir / "sparse_depth").mkdir(exist_ok=True)
    seq_ov = None if openvins_dir is None else Path(openvins_dir)
    vio_result = None
    if "gtsam" in (sparse_source, pose_source):
        vio_result = _run_gtsam_vio(
            out_dir, frames.names, frames.times, T_C_I, time_shift, vio or {}
        )
    if sparse_source == "gtsam":
        assert vio_result is not None
        _write_vio_sparse_depth(out_dir, frames.names, vio_result)
    elif sparse_source == "simulated":
        _write_tracked_sparse_depth(
            out_dir, frames, VioErrorModel(**(error_model or {})), n_points, seed, chunk
        )
    else:
        if seq_ov is None or not (seq_ov / "loop_depth").is_dir():
            raise DatasetError(f"{seq_ov}: sparse_source=openvins needs <openvins_dir>/loop_depth/")
        import_openvins(
            [out_dir / "image" / n for n in frames.names],
            out_dir,
            depth_dir=seq_ov / "loop_depth",
            tolerance=depth_tolerance,
            overwrite=True,
        )
    T_vio = _poses(pose_source, frames, vio_result, seq_ov, drift_model, seed, T_C_I, time_shift)
    np.savez(
        out_dir / "frames.npz",
        timestamps=frames.times,
        depth_timestamps=frames.depth_times,
        T_world_cam_gt=frames.T_world_cam_gt,
        T_world_cam=T_vio,
    )
    return {**frames.counts, "frames": len(frames.times)}


def _poses(
    pose_source: str,
    frames: ExtractedFrames,
    vio_result: VioResult | None,
    openvins_dir: Path | None,
    drift_model: dict[str, float] | None,
    seed: int,
    T_cam_imu: np.ndarray,
    time_shift: float,
) -> np.ndarray:
    """``(N, 4, 4)`` camera poses of ``pose_source`` (the ``T_world_cam`` of ``frames.npz``)."""
    if pose_source == "gtsam":
        assert vio_result is not None
        return vio_result.T_world_cam
    if pose_source == "gt":
        return frames.T_world_cam_gt
    if pose_source == "simulated":
        # The mocap world is z-up, as vio_poses' yaw drift (about world z) assumes.
        drift = VioDriftModel(**(drift_model or {}))
        return vio_poses(frames.T_world_cam_gt, drift, seed=seed)
    if openvins_dir is None or not (openvins_dir / "traj_estimate.txt").is_file():
        raise DatasetError(f"{openvins_dir}: pose_source=openvins needs traj_estimate.txt")
    return camera_poses_at(openvins_dir / "traj_estimate.txt", frames.times, T_cam_imu, time_shift)


def _write_vio_sparse_depth(out_dir: Path, names: list[str], result: VioResult) -> None:
    """``sparse_depth/`` from the VIO's landmarks in each frame."""
    hw = read_rgb(out_dir / "image" / names[0]).shape[:2]
    for n, fr in zip(names, result.frames, strict=True):
        depth, _ = sparse_maps(fr.uv, fr.depth, hw)
        write_depth_png(out_dir / "sparse_depth" / n, depth, "png256")


def _write_tracked_sparse_depth(
    out_dir: Path,
    frames: ExtractedFrames,
    model: VioErrorModel,
    n_points: int,
    seed: int,
    chunk: int,
) -> None:
    """``sparse_depth/`` from corners tracked on the images, with the VIO error model on the
    ground-truth depth (``chunk`` frames at a time: tracks restart between chunks)."""
    names, depth_names = frames.names, frames.depth_names
    for start in range(0, len(names), chunk):
        sl = range(start, min(start + chunk, len(names)))
        rgb = np.stack(
            [np.round(read_rgb(out_dir / "image" / names[i]) * 255).astype(np.uint8) for i in sl]
        )
        gt = np.stack([read_depth(out_dir / "depth" / depth_names[i], "png_mm") for i in sl])
        sparse, valid = track_sparse_points(rgb, gt, n_points, error_model=model, seed=seed + start)
        for k, i in enumerate(sl):
            write_depth_png(
                out_dir / "sparse_depth" / names[i], np.where(valid[k], sparse[k], 0.0), "png256"
            )


def _run_gtsam_vio(
    out_dir: Path,
    names: list[str],
    times: np.ndarray,
    T_cam_imu: np.ndarray,
    time_shift: float,
    vio: dict[str, Any],
) -> VioResult:
    """:mod:`vimd.vio` on the extracted frames and ``imu.txt``; full output in ``vio/``."""
    hw = read_rgb(out_dir / "image" / names[0]).shape[:2]
    fx, fy, cx, cy = vio.get("intrinsics", AR_TABLE_INTRINSICS)
    K0 = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    cal_hw = tuple(vio.get("calibration_hw", AR_TABLE_HW))
    cal = Calibration(K0, cal_hw, T_cam_imu, time_shift, source="AR Table calibration (config)")
    cfg = vio_config(**vio.get("options", {}))
    inp = VioInput(
        name=str(out_dir),
        kind="bag",
        frame_names=[n[:-4] for n in names],
        times=times,
        calibration=cal.for_image(hw),
        imu=read_imu_file(out_dir / "imu.txt", cfg.max_imu_gap_periods),
        load=lambda i: np.round(read_rgb(out_dir / "image" / names[i]) * 255).astype(np.uint8),
    )
    result, summary = run_vio(inp, cfg)
    write_output(out_dir / "vio", result, inp.frame_names, inp.calibration, summary)
    return result


class ARTableDataModule(VimdDataModule):
    """AR Table DataModule (``conf/data/ar_table.yaml``); evaluation-only by default.

    Args:
        root: folder with the bags and ground-truth trajectories.
        cache_root: extraction cache (``${paths.cache_dir}/ar_table``).
        sequences: test sequences (``None``: every ``*.bag`` in ``root``).
        train_sequences: sequences for fit (default none: the paper evaluates zero-shot).
        bag_pattern, gt_pattern: file names, ``{sequence}`` replaced.
        gt_root: folder of the trajectories (``None``: ``root``).
        color_topic, depth_topic, imu_topic: bag topics; ``depth_topic="auto"`` takes the
            aligned-to-colour depth when the bag has it, else the raw depth topic.
        depth_registered: whether the depth topic is registered to colour (``None``: when its
            name says ``aligned``). Unregistered depth is refused unless
        depth_intrinsics, depth_calibration_hw, depth_to_color_translation,
            depth_to_color_rotation_xyzw: the depth camera (``[fx, fy, cx, cy]`` at ``[H, W]``,
            default ``calibration_hw``) and ``T_color_depth`` are given: it is then registered
            (:func:`vimd.data.ar_table.register_depth`, z-buffered, holes invalid).
        intrinsics: ``[fx, fy, cx, cy]`` at ``calibration_hw`` (scaled to the image size).
        calibration_hw: ``[H, W]`` of the calibration (480x848).
        cam_imu_translation, cam_imu_rotation_xyzw: ``T_cam_imu`` (IMU frame in the camera).
        time_shift: ``t_imu = t_cam + time_shift`` (s).
        depth_tolerance: max colour/depth time difference (s).
        gt_tolerance: frames this close beyond the trajectory's ends take its end pose (s).
        window_start_s, window_s: evaluation window after the first colour frame (paper: one
            minute); ``window_s=None`` keeps everything.
        sparse_source, pose_source, openvins_dir, n_points, error_model, drift_model,
        extract_seed: see :func:`extract_sequence`.
        vio: ``None`` or ``"gtsam"`` (both sources from :mod:`vimd.vio`); ``vio_options``:
            its :func:`vimd.vio.config.vio_config` options.
        **kwargs: :class:`vimd.data.datamodule.VimdDataModule` options (``sparse_outlier_m``: 0.08).
    """

    name = "ar_table"

    def __init__(
        self,
        root: str,
        cache_root: str,
        sequences: list[str] | None = None,
        train_sequences: list[str] | None = None,
        bag_pattern: str = "{sequence}.bag",
        gt_pattern: str = "{sequence}_groundtruth.txt",
        gt_root: str | None = None,
        color_topic: str = "/d455/color/image_raw",
        depth_topic: str = "auto",
        imu_topic: str = "/d455/imu",
        depth_registered: bool | None = None,
        depth_intrinsics: list[float] | tuple[float, ...] | None = None,
        depth_calibration_hw: list[int] | tuple[int, int] | None = None,
        depth_to_color_translation: list[float] | tuple[float, ...] | None = None,
        depth_to_color_rotation_xyzw: list[float] | tuple[float, ...] = (0.0, 0.0, 0.0, 1.0),
        intrinsics: list[float] | tuple[float, ...] = AR_TABLE_INTRINSICS,
        calibration_hw: list[int] | tuple[int, int] = AR_TABLE_HW,
        cam_imu_translation: list[float] | tuple[float, ...] = AR_TABLE_CAM_IMU_TRANSLATION,
        cam_imu_rotation_xyzw: list[float] | tuple[float, ...] = (0.0, 0.0, 0.0, 1.0),
        time_shift: float = AR_TABLE_TIME_SHIFT,
        depth_tolerance: float = 0.02,
        gt_tolerance: float = 0.005,
        window_start_s: float = 0.0,
        window_s: float | None = 60.0,
        sparse_source: str = "simulated",
        pose_source: str = "simulated",
        openvins_dir: str | None = None,
        n_points: int = 150,
        error_model: dict[str, Any] | None = None,
        drift_model: dict[str, float] | None = None,
        extract_seed: int = 0,
        vio: str | None = None,
        vio_options: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if vio not in (None, "gtsam"):
            raise ValueError(f"vio must be null or 'gtsam', got {vio!r}")
        if vio == "gtsam":
            sparse_source = pose_source = "gtsam"
        kwargs.setdefault("val_split", "test")
        super().__init__(**kwargs)
        self.root = Path(root).expanduser()
        self.cache_root = Path(cache_root).expanduser()
        self.sequences = list(sequences) if sequences else None
        self.train_sequences = list(train_sequences or [])
        self.bag_pattern, self.gt_pattern = bag_pattern, gt_pattern
        self.gt_root = Path(gt_root) if gt_root else self.root
        self.intrinsics = tuple(float(v) for v in intrinsics)
        self.calibration_hw = (int(calibration_hw[0]), int(calibration_hw[1]))
        self.T_cam_imu = pose_from_quat(
            np.asarray(cam_imu_translation, float), np.asarray(cam_imu_rotation_xyzw, float)
        )
        self.extract_options: dict[str, Any] = {
            "color_topic": color_topic,
            "depth_topic": depth_topic,
            "imu_topic": imu_topic,
            "T_cam_imu": self.T_cam_imu.tolist(),
            "time_shift": float(time_shift),
            "depth_tolerance": float(depth_tolerance),
            "gt_tolerance": float(gt_tolerance),
            "window_start_s": float(window_start_s),
            "window_s": None if window_s is None else float(window_s),
            "sparse_source": sparse_source,
            "pose_source": pose_source,
            "openvins_dir": openvins_dir,
            "n_points": int(n_points),
            "error_model": dict(error_model or {}),
            "drift_model": dict(drift_model or {}),
            "seed": int(extract_seed),
        }
        if depth_registered is not None:
            self.extract_options["depth_registered"] = bool(depth_registered)
        if (depth_intrinsics is None) != (depth_to_color_translation is None):
            raise ValueError(
                "ARTableDataModule: registering the depth camera needs both depth_intrinsics "
                "and depth_to_color_translation (and depth_to_color_rotation_xyzw)"
            )
        if depth_intrinsics is not None and depth_to_color_translation is not None:
            T_color_depth = pose_from_quat(
                np.asarray(depth_to_color_translation, float),
                np.asarray(depth_to_color_rotation_xyzw, float),
            )
            self.extract_options["depth_registration"] = {
                "depth_intrinsics": [float(v) for v in depth_intrinsics],
                "depth_calibration_hw": [
                    int(v) for v in (depth_calibration_hw or self.calibration_hw)
                ],
                "T_color_depth": T_color_depth.tolist(),
                "color_intrinsics": list(self.intrinsics),
                "color_calibration_hw": list(self.calibration_hw),
            }
        if "gtsam" in (sparse_source, pose_source):
            # Only then: the cache keys of the other sources stay as they were.
            self.extract_options["vio"] = {
                "intrinsics": list(self.intrinsics),
                "calibration_hw": list(self.calibration_hw),
                "options": dict(vio_options or {}),
            }

    def all_sequences(self) -> list[str]:
        if self.sequences is not None:
            return self.sequences
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: AR Table root does not exist")
        found = sorted(p.stem for p in self.root.glob("*.bag"))
        if not found:
            raise DatasetError(f"{self.root}: no *.bag files")
        return found

    def _inputs(self, seq: str) -> tuple[Path, Path]:
        bag = self.root / self.bag_pattern.format(sequence=seq)
        gt = self.gt_root / self.gt_pattern.format(sequence=seq)
        for p in (bag, gt):
            if not p.is_file():
                raise DatasetError(f"{p}: missing input for AR Table sequence {seq!r}")
        return bag, gt

    def cache_dir_for(self, seq: str) -> Path:
        """``<cache_root>/<seq>-<key>``: key = bag fingerprint + trajectory hash + options."""
        bag, gt = self._inputs(seq)
        h = hashlib.sha256(bag_fingerprint(bag).encode())
        h.update(hashlib.sha256(gt.read_bytes()).digest())
        h.update(json.dumps(self.extract_options, sort_keys=True, default=str).encode())
        return self.cache_root / f"{seq}-{h.hexdigest()[:16]}"

    def prepare_data(self) -> None:
        """Extract every sequence once (skipped when its cache folder is complete)."""
        for seq in sorted({*self.all_sequences(), *self.train_sequences}):
            out = self.cache_dir_for(seq)
            if (out / "extract.json").is_file():
                continue
            bag, gt = self._inputs(seq)
            log.info("extracting %s into %s", bag, out)
            opts = dict(self.extract_options)
            opts["T_cam_imu"] = np.array(opts["T_cam_imu"])
            ov = opts.pop("openvins_dir")
            counts = extract_sequence(
                bag, gt, out, openvins_dir=None if ov is None else Path(ov) / seq, **opts
            )
            (out / "extract.json").write_text(
                json.dumps(
                    {"bag": str(bag), "options": self.extract_options, "counts": counts},
                    indent=1,
                    default=str,
                )
            )

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        seqs = self.train_sequences if split == "train" else self.all_sequences()
        if not seqs:
            raise DatasetError(
                f"{self.root}: AR Table has no {split!r} sequences configured (the paper "
                "evaluates zero-shot; set data.train_sequences to fit on it)"
            )
        out: dict[str, list[Frame]] = {}
        for seq in seqs:
            d = self.cache_dir_for(seq)
            if not (d / "extract.json").is_file():
                raise DatasetError(f"{d}: not extracted; call prepare_data() first")
            out[seq] = index_extracted(
                d, seq, self.intrinsics, self.calibration_hw, self.relative_depth_root
            )
        return out
