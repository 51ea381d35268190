"""``vimd-synth``: write the synthetic visual-inertial world in a real dataset format.

Examples::

    vimd-synth --format void --out data/void_release --seed 0 --sequences 4 --test-sequences 2 \\
        --frames 24 --height 240 --width 320 --density 150 500 1500
    vimd-synth --format void --out data/synthetic/void_release --demo      # the demo dataset
    vimd-synth --format void --out data/rand/void_release --sequences 48 --test-sequences 8 \
        --frames 24 --height 240 --width 320 --density 500 --randomize --workers 2
    vimd-synth --format tartanair --out data/tartanair --envs synthroom --difficulties Easy Hard
    vimd-synth --format bag --out data/artable/table_synth.bag --frames 60 --imu-rate 400

Existing outputs are refused unless ``--overwrite`` is given (then only the paths the writer
would produce are replaced).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from vimd.synthetic.writers.bag import write_bag
from vimd.synthetic.writers.tartanair import write_tartanair
from vimd.synthetic.writers.void import demo_dataset_options, write_void


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``vimd-synth``."""
    p = argparse.ArgumentParser(
        prog="vimd-synth",
        description="Write vimd's synthetic visual-inertial world as VOID, TartanAir or an AR "
        "Table-like ROS1 bag.",
    )
    p.add_argument("--format", required=True, choices=("void", "tartanair", "bag"))
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        help="void: the void_release folder; tartanair: the root; bag: a .bag file or a folder",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sequences",
        type=int,
        default=None,
        help="void: train sequences; tartanair: P00N per level",
    )
    p.add_argument("--test-sequences", type=int, default=None, help="void: test sequences")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument(
        "--density", type=int, nargs="+", default=None, help="void: points per frame, e.g. 150 500"
    )
    p.add_argument("--envs", nargs="+", default=["synthroom"], help="tartanair environments")
    p.add_argument(
        "--difficulties", nargs="+", default=["Easy"], choices=("Easy", "Hard"), help="tartanair"
    )
    p.add_argument("--fps", type=float, default=None, help="camera frame rate (Hz)")
    p.add_argument("--speed", type=float, default=None, help="mean camera speed (m/s)")
    p.add_argument("--imu-rate", type=float, default=None, help="IMU rate (Hz)")
    p.add_argument("--no-vio-drift", action="store_true", help="VIO poses = ground truth")
    p.add_argument("--demo", action="store_true", help="void: the default demo dataset sizes")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="void: worker processes (default: all cores; 1 = this process); same output",
    )
    p.add_argument(
        "--randomize",
        action="store_true",
        help="void: per-sequence domain randomisation with the default ranges "
        "(vimd.synthetic.randomize.DomainRandomization, the data=synthetic_large world)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _world_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    if args.fps is not None:
        kw["fps"] = args.fps
    if args.speed is not None:
        kw["speed"] = args.speed
    if args.no_vio_drift:
        kw["vio_drift"] = None
    return kw


def _sizes(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    for arg, key in (("frames", "n_frames"), ("height", "height"), ("width", "width")):
        if getattr(args, arg) is not None:
            kw[key] = getattr(args, arg)
    return kw


def run(args: argparse.Namespace) -> str:
    """Run the writer chosen by ``args``; returns a one-line summary."""
    progress = not args.no_progress
    world = _world_kwargs(args)
    if args.format == "void":
        kw: dict[str, Any] = demo_dataset_options() if args.demo else {}
        kw["seed"] = args.seed
        kw.update(_sizes(args))
        if args.sequences is not None:
            kw["n_train_sequences"] = args.sequences
        if args.test_sequences is not None:
            kw["n_test_sequences"] = args.test_sequences
        if args.density is not None:
            kw["densities"] = tuple(args.density)
        if args.imu_rate is not None:
            world["imu_rate"] = args.imu_rate
        if args.randomize:
            world["randomize"] = {}
        kw["workers"] = args.workers
        out = write_void(args.out, overwrite=args.overwrite, progress=progress, **kw, **world)
        return f"VOID release written to {out}"
    if args.demo or args.randomize or args.workers is not None:
        raise ValueError("--demo, --randomize and --workers apply to --format void only")
    if args.format == "tartanair":
        kw = {"seed": args.seed, **_sizes(args)}
        if args.sequences is not None:
            kw["n_trajectories"] = args.sequences
        if args.imu_rate is not None:
            world["imu_rate"] = args.imu_rate
        out = write_tartanair(
            args.out,
            envs=tuple(args.envs),
            difficulties=tuple(args.difficulties),
            overwrite=args.overwrite,
            progress=progress,
            **kw,
            **world,
        )
        return f"TartanAir tree written to {out}"
    bag_path = args.out if args.out.suffix == ".bag" else args.out / "table_synth.bag"
    kw = {"seed": args.seed, **_sizes(args)}
    if args.imu_rate is not None:
        kw["imu_rate"] = args.imu_rate
    bag, traj = write_bag(bag_path, overwrite=args.overwrite, progress=progress, **kw, **world)
    return f"bag written to {bag}, ground truth to {traj}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vimd-synth``; returns the exit status (2 for refused/bad input)."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    try:
        summary = run(args)
    except (FileExistsError, ValueError, TypeError) as err:
        print(f"vimd-synth: error: {err}", file=sys.stderr)
        return 2
    print(f"{summary} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
