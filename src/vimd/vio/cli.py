"""``vimd-vio``: run the GTSAM VIO on a bag, a TartanAir trajectory or a VOID-like sequence.

Examples::

    vimd-vio data/ar_table/table1.bag --out out/table1
    vimd-vio data/tartanair/office/Easy/P000 --out out/office_P000 --fps 10
    vimd-vio data/void_release/void_150/data/synth_test_000 --out out/void_seq \\
        --set backend.window=15 frontend.max_features=400

Writes the VOID-layout output of :mod:`vimd.vio.io` into ``--out`` and prints a summary
(frames, keyframes, tracks, points per frame, real-time factor, and ATE / sparse-depth error
when the input has ground truth). Exit status: 0 on success, 2 on a bad input or a VIO
failure (one ``vimd-vio: error: ...`` line naming the input).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from vimd.vio.config import vio_config
from vimd.vio.errors import VioError
from vimd.vio.io import open_input
from vimd.vio.run import run_and_write


def parse_overrides(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["backend.window=15", ...]`` -> ``{"backend": {"window": 15}}`` (values as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects key=value, got {item!r}")
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(value)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vimd-vio", description=__doc__.split("\n")[0])
    p.add_argument("input", help="a ROS1 .bag, a TartanAir trajectory or a VOID-like sequence")
    p.add_argument("--out", required=True, help="output folder (VOID layout)")
    p.add_argument("--fps", type=float, default=10.0, help="TartanAir frame rate (Hz)")
    p.add_argument("--imu", default=None, help="IMU file instead of the input's imu.txt")
    p.add_argument("--calibration", default=None, help="calibration.json (K, T_cam_imu, ...)")
    p.add_argument("--color-topic", default="/d455/color/image_raw")
    p.add_argument("--imu-topic", default="/d455/imu")
    p.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="VIO options (vimd.vio.config)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--no-progress", action="store_true")
    return p


def _print_summary(summary: dict[str, Any], out: Path) -> None:
    lines = [
        f"frames {summary['frames']}, keyframes {summary['keyframes']}, tracks "
        f"{summary['tracks']}, landmarks {summary['landmarks']} (init: {summary['init']})",
        f"points per frame {summary['points_per_frame_mean']:.1f}, "
        f"{summary['frames_per_s']:.1f} frames/s, real-time factor "
        f"{summary['real_time_factor']:.2f}",
    ]
    tr = summary.get("trajectory")
    if tr and tr.get("ate_undefined"):
        lines.append(
            f"{tr['ate_undefined']}; RPE {tr['rpe_trans_m']:.4f} m / {tr['rpe_rot_deg']:.3f} "
            f"deg over {tr['rpe_delta_frames']:.0f} frames"
        )
    elif tr and "ate_rmse_m_se3" in tr:
        lines.append(
            f"ATE {tr['ate_rmse_m_se3']:.4f} m SE(3) ({tr['ate_percent_se3']:.2f} % of "
            f"{tr['path_length_m']:.2f} m), {tr['ate_rmse_m_sim3']:.4f} m Sim(3) (scale "
            f"{tr['sim3_scale']:.3f}); RPE {tr['rpe_trans_m']:.4f} m / {tr['rpe_rot_deg']:.3f} "
            f"deg over {tr['rpe_delta_frames']:.0f} frames"
        )
    sd = summary.get("sparse_depth")
    if sd and sd.get("depth_points"):
        lines.append(
            f"sparse depth vs GT: median rel {100 * sd['depth_median_rel']:.2f} %, outliers "
            f"(>25 %) {100 * sd['depth_outliers_25']:.2f} % of {sd['depth_points']:.0f} points"
        )
    lines.append(f"-> {out}")
    print("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vimd-vio``; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    try:
        cfg = vio_config(**parse_overrides(args.set))
        if out.exists() and any(out.iterdir()):
            if not args.overwrite:
                raise VioError(f"{out}: output folder exists and is not empty (--overwrite)")
            shutil.rmtree(out)
        inp = open_input(
            Path(args.input),
            fps=args.fps,
            imu_path=Path(args.imu) if args.imu else None,
            calibration_path=Path(args.calibration) if args.calibration else None,
            color_topic=args.color_topic,
            imu_topic=args.imu_topic,
            max_gap_periods=cfg.max_imu_gap_periods,
        )
        summary = run_and_write(inp, out, cfg, progress=not args.no_progress)
    except (VioError, TypeError, ValueError, FileNotFoundError) as err:
        print(f"vimd-vio: error: {err}", file=sys.stderr)
        return 2
    _print_summary(summary, out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
