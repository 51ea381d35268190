"""Run the VIO on an opened input and write its output (what ``vimd-vio`` and the DataModules
call)."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from vimd.vio.config import VioConfig
from vimd.vio.evaluation import sparse_depth_errors, trajectory_errors
from vimd.vio.io import VioInput, write_output
from vimd.vio.pipeline import VioResult, VisualInertialOdometry

log = logging.getLogger(__name__)


def run_vio(
    inp: VioInput, config: VioConfig | None = None, progress: bool = False
) -> tuple[VioResult, dict[str, Any]]:
    """Run the VIO over every frame of ``inp``; returns the result and the summary dict.

    The summary holds frames, keyframes, tracks, landmarks, points per frame, processing
    frames/s and real-time factor (sequence duration / processing time), and, when the input
    has ground truth, the ATE/RPE (:func:`~vimd.vio.evaluation.trajectory_errors`) and the
    sparse-depth errors.
    """
    cfg = config or VioConfig()
    vio = VisualInertialOdometry(inp.calibration, inp.imu, cfg, inp.name)
    wall0 = time.perf_counter()
    n = len(inp.times)
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
        ) as bar:
            task = bar.add_task("VIO", total=n)
            for i, image in inp.images():
                vio.process(inp.times[i], image)
                bar.advance(task)
    else:
        for i, image in inp.images():
            vio.process(inp.times[i], image)
    result = vio.finish()
    wall = time.perf_counter() - wall0
    duration = float(inp.times[-1] - inp.times[0]) if n > 1 else 0.0
    pts = np.array([len(f.depth) for f in result.frames])
    summary: dict[str, Any] = {
        "input": inp.name,
        "kind": inp.kind,
        "frames": len(result.frames),
        "keyframes": result.n_keyframes,
        "tracks": result.n_tracks,
        "landmarks": result.n_landmarks,
        "landmark_outliers": result.n_outliers,
        "points_per_frame_mean": float(pts.mean()),
        "points_per_frame_median": float(np.median(pts)),
        "init": result.init_mode,
        "duration_s": duration,
        "processing_s": result.processing_s,
        "wall_s": wall,
        "frames_per_s": len(result.frames) / max(result.processing_s, 1e-9),
        "real_time_factor": duration / max(result.processing_s, 1e-9),
        "backend_s": result.stats.get("backend_s", 0.0),
        "image_hw": list(inp.calibration.image_hw),
        "config": cfg.as_dict(),
    }
    if inp.gt_T_world_cam is not None:
        summary["trajectory"] = trajectory_errors(
            result.timestamps, result.T_world_cam, inp.gt_T_world_cam
        )
        if summary["trajectory"].get("ate_undefined"):
            # A static recording is a valid input: its outputs are still written.
            log.warning("%s: %s", inp.name, summary["trajectory"]["ate_undefined"])
    if inp.gt_depth is not None:
        summary["sparse_depth"] = sparse_depth_errors(
            result, inp.gt_depth, inp.calibration.image_hw
        )
    return result, summary


def run_and_write(
    inp: VioInput, out_dir: Path, config: VioConfig | None = None, progress: bool = False
) -> dict[str, Any]:
    """:func:`run_vio`, then :func:`~vimd.vio.io.write_output` into ``out_dir``."""
    result, summary = run_vio(inp, config, progress)
    write_output(out_dir, result, inp.frame_names, inp.calibration, summary)
    return summary
