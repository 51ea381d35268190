"""The dataset commands of ``vimd-prepare`` (the CLI itself is :mod:`vimd.workflow.prepare_cli`).

Subcommands (:func:`add_commands`)::

    vimd-prepare tartanair --root TARTANAIR --output PREPARED [--trajectories env/Easy/P000 ...]
        Simulated 200 Hz IMU (paper noise), tracked sparse depth with the VIO error model and
        VIO-like poses (or an OpenVINS run with --openvins-dir, or the GTSAM VIO of vimd.vio
        with --vio gtsam) per trajectory; layout in
        vimd.data.tartanair. Idempotent: finished trajectories with the same options are skipped.
    vimd-prepare openvins --frames IMAGE_DIR --output OUT [--trajectory traj.txt]
                          [--depth-dir loop_depth/] [--layout prepared|void]
        Import an OpenVINS trajectory (IMU poses + camera-IMU extrinsic) and/or its 16UC1 mm
        sparse depth for any sequence (layouts in vimd.data.openvins).
    vimd-prepare ar_table --root BAGS --cache-root CACHE [--sequences table1 ...]
        Extract bags explicitly (the ar_table DataModule does it on first use otherwise).

Each command raises :class:`vimd.data.io.DatasetError` naming the file and problem.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from vimd.data.io import DatasetError, sorted_frame_paths
from vimd.data.openvins import import_openvins
from vimd.data.tartanair import find_trajectories
from vimd.ops.geometry import pose_from_quat
from vimd.preparation.ar_table import ARTableDataModule
from vimd.preparation.tartanair import prepare_trajectory

log = logging.getLogger("vimd.prepare")


def _progress(items: list[str], description: str, enabled: bool) -> Iterator[str]:
    """Iterate ``items`` with a rich progress bar (plain iteration when disabled)."""
    if not enabled:
        yield from items
        return
    from rich.progress import track

    yield from track(items, description=description)


def _extrinsic(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    return pose_from_quat(np.asarray(translation, float), np.asarray(rotation, float))


def _add_error_model(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("VIO error model (vimd.synthetic.vio.VioErrorModel)")
    g.add_argument("--n-points", type=int, default=150, help="sparse points per frame")
    g.add_argument("--rel-noise", type=float, default=None, help="relative depth noise std")
    g.add_argument("--jitter", type=float, default=None, help="per-frame relative jitter std")
    g.add_argument("--outlier-fraction", type=float, default=None)
    g.add_argument("--min-depth", type=float, default=None)
    g.add_argument("--max-depth", type=float, default=None)


def _error_model(args: argparse.Namespace) -> dict[str, float]:
    keys = {
        "rel_noise": args.rel_noise,
        "jitter": args.jitter,
        "outlier_fraction": args.outlier_fraction,
        "min_depth": args.min_depth,
        "max_depth": args.max_depth,
    }
    return {k: v for k, v in keys.items() if v is not None}


def cmd_tartanair(args: argparse.Namespace) -> int:
    found = find_trajectories(args.root)
    ids = args.trajectories or sorted(found)
    missing = [i for i in ids if i not in found]
    if missing:
        raise DatasetError(f"{args.root}: trajectories not found: {missing}")
    imu_noise = {
        k: v
        for k, v in {
            "accel_noise_density": args.accel_noise_density,
            "accel_random_walk": args.accel_random_walk,
            "gyro_noise_density": args.gyro_noise_density,
            "gyro_random_walk": args.gyro_random_walk,
        }.items()
        if v is not None
    }
    T_cam_imu = _extrinsic(args.cam_imu_translation, args.cam_imu_rotation)
    done = skipped = 0
    for tid in _progress(ids, "TartanAir", not args.no_progress):
        ov = ov_depth = None
        if args.openvins_dir is not None:
            # <openvins_dir>/<id>/traj_estimate.txt (required), loop_depth/ (optional).
            ov = Path(args.openvins_dir) / tid / "traj_estimate.txt"
            if not ov.is_file():
                raise DatasetError(f"{ov}: OpenVINS trajectory missing for {tid}")
            if (ov.parent / "loop_depth").is_dir():
                ov_depth = ov.parent / "loop_depth"
        worked = prepare_trajectory(
            found[tid],
            Path(args.output) / tid,
            fps=args.fps,
            imu_rate=args.imu_rate,
            imu_noise=imu_noise,
            n_points=args.n_points,
            error_model=_error_model(args),
            openvins_trajectory=ov,
            openvins_depth_dir=ov_depth,
            T_cam_imu=T_cam_imu if ov is not None else None,
            seed=args.seed,
            overwrite=args.overwrite,
            vio=args.vio,
        )
        done += worked
        skipped += not worked
    print(f"prepared {done} trajectories, skipped {skipped} already finished -> {args.output}")
    return 0


def cmd_openvins(args: argparse.Namespace) -> int:
    frames_dir = Path(args.frames)
    frames = sorted_frame_paths(frames_dir.glob("*.png"))
    if not frames:
        raise DatasetError(f"{frames_dir}: no *.png frames")
    if args.fps is None:
        try:
            frames.sort(key=lambda p: float(p.stem))
        except ValueError as err:
            raise DatasetError(f"{frames_dir}: frame names are not timestamps; pass --fps") from err
    counts = import_openvins(
        frames,
        Path(args.output),
        trajectory=Path(args.trajectory) if args.trajectory else None,
        depth_dir=Path(args.depth_dir) if args.depth_dir else None,
        fps=args.fps,
        T_cam_imu=_extrinsic(args.cam_imu_translation, args.cam_imu_rotation),
        time_shift=args.time_shift,
        tolerance=args.tolerance,
        layout=args.layout,
        overwrite=args.overwrite,
    )
    print(f"imported {counts} -> {args.output}")
    return 0


def cmd_ar_table(args: argparse.Namespace) -> int:
    dm = ARTableDataModule(
        root=args.root,
        cache_root=args.cache_root,
        sequences=args.sequences,
        color_topic=args.color_topic,
        depth_topic=args.depth_topic,
        imu_topic=args.imu_topic,
        time_shift=args.time_shift,
        window_s=None if args.window_s <= 0 else args.window_s,
        n_points=args.n_points,
        error_model=_error_model(args),
    )
    for seq in _progress(dm.all_sequences(), "AR Table", not args.no_progress):
        dm.sequences = [seq]
        dm.prepare_data()
        print(f"{seq}: {dm.cache_dir_for(seq)}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add the ``tartanair``, ``openvins`` and ``ar_table`` subcommands to ``sub`` (each sets
    ``func``, called with the parsed arguments)."""
    t = sub.add_parser("tartanair", help="simulate IMU, sparse depth and VIO poses")
    t.add_argument("--root", required=True, help="TartanAir folder (<env>/<Easy|Hard>/P*)")
    t.add_argument("--output", required=True, help="preparation output folder")
    t.add_argument("--trajectories", nargs="*", default=None, help="ids env/Easy/P000 (all)")
    t.add_argument("--fps", type=float, default=10.0, help="assumed frame rate (Hz)")
    t.add_argument("--imu-rate", type=float, default=200.0)
    t.add_argument("--accel-noise-density", type=float, default=None)
    t.add_argument("--accel-random-walk", type=float, default=None)
    t.add_argument("--gyro-noise-density", type=float, default=None)
    t.add_argument("--gyro-random-walk", type=float, default=None)
    t.add_argument(
        "--openvins-dir",
        default=None,
        help="import <dir>/<id>/traj_estimate.txt (and loop_depth/ when present) per trajectory",
    )
    t.add_argument(
        "--vio",
        choices=["simulated", "gtsam"],
        default="simulated",
        help="sparse depth + poses: the VIO error/drift models, or vimd.vio (GTSAM) run on the "
        "images and the simulated IMU",
    )
    _add_extrinsic(t)
    _add_error_model(t)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--overwrite", action="store_true")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_tartanair)

    o = sub.add_parser("openvins", help="import an OpenVINS trajectory and/or sparse depth")
    o.add_argument("--frames", required=True, help="the sequence's image folder")
    o.add_argument("--output", required=True)
    o.add_argument("--trajectory", default=None, help="timestamp tx ty tz qx qy qz qw (IMU)")
    o.add_argument("--depth-dir", default=None, help="loop_depth 16UC1 mm PNGs <timestamp>.png")
    o.add_argument("--fps", type=float, default=None, help="frame names are indices at this rate")
    o.add_argument("--time-shift", type=float, default=0.0, help="t_imu = t_cam + shift")
    o.add_argument("--tolerance", type=float, default=0.005, help="depth matching (s)")
    o.add_argument("--layout", choices=["prepared", "void"], default="prepared")
    o.add_argument("--overwrite", action="store_true")
    _add_extrinsic(o)
    o.set_defaults(func=cmd_openvins)

    a = sub.add_parser("ar_table", help="extract AR Table bags into the cache")
    a.add_argument("--root", required=True)
    a.add_argument("--cache-root", required=True)
    a.add_argument("--sequences", nargs="*", default=None)
    a.add_argument("--color-topic", default="/d455/color/image_raw")
    a.add_argument(
        "--depth-topic",
        default="auto",
        help="auto: the aligned-to-colour depth topic when the bag has one (see data=ar_table)",
    )
    a.add_argument("--imu-topic", default="/d455/imu")
    a.add_argument("--time-shift", type=float, default=0.002524)
    a.add_argument("--window-s", type=float, default=60.0, help="<= 0: whole bag")
    a.add_argument("--no-progress", action="store_true")
    _add_error_model(a)
    a.set_defaults(func=cmd_ar_table)


def _add_extrinsic(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cam-imu-translation", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    p.add_argument(
        "--cam-imu-rotation",
        type=float,
        nargs=4,
        default=[0.0, 0.0, 0.0, 1.0],
        help="T_cam_imu rotation quaternion x y z w",
    )
