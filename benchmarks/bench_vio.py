"""Benchmark of the GTSAM VIO (vimd.vio) on synthetic sequences with ground truth.

Run: ``.venv/bin/python benchmarks/bench_vio.py [--seeds 0 1 2] [--frames 60]
[--sizes 240x320 480x640] [--formats void tartanair] [--fps 10] [--set KEY=VALUE ...]``.

Per sequence it writes a synthetic VOID sequence (``write_void``: IMU in the camera frame,
the paper's IMU noise) or TartanAir trajectory (``write_tartanair``: IMU in the NED body frame,
the paper's noise) to a temporary folder, runs the VIO and prints one row:

* ATE RMSE after SE(3) alignment (m and % of the GT path length), the Sim(3) scale;
* RPE RMSE over 10 frames (translation m, rotation deg);
* sparse depth against GT depth: median relative error and outlier rate (error > 25 %);
* points per frame; frames/s of the VIO itself (``process`` calls, images already decoded)
  and its CPU ms per frame (the load-independent figure on a shared machine).

The last row is the mean over sequences. The issue's targets: ATE <= 1 % of the path,
depth median <= 3 % with <= 5 % outliers, >= 150 points per frame, >= 30 frames/s at 240x320
and >= 15 frames/s at 480x640 on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from vimd.synthetic.writers.tartanair import write_tartanair
from vimd.synthetic.writers.void import write_void
from vimd.vio.cli import parse_overrides
from vimd.vio.config import vio_config
from vimd.vio.io import open_input
from vimd.vio.run import run_vio


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def make_sequence(fmt: str, seed: int, frames: int, hw: tuple[int, int], fps: float, tmp: Path):
    """Write one synthetic sequence; returns the folder the VIO reads."""
    h, w = hw
    if fmt == "void":
        root = write_void(
            tmp / f"void_{seed}_{h}x{w}" / "void_release",
            seed=seed,
            n_train_sequences=0,
            n_test_sequences=1,
            n_frames=frames,
            height=h,
            width=w,
            fps=fps,
            workers=1,
        )
        return root / "void_150" / "data" / "synth_test_000"
    root = write_tartanair(
        tmp / f"ta_{seed}_{h}x{w}", seed=seed, n_frames=frames, height=h, width=w, fps=fps
    )
    return root / "synthroom" / "Easy" / "P000"


def bench_one(seq: Path, cfg: Any, fps: float) -> dict[str, float]:
    inp = open_input(seq, fps=fps)
    cpu0 = _cpu_s()
    result, s = run_vio(inp, cfg)
    cpu = _cpu_s() - cpu0
    tr, sd = s["trajectory"], s["sparse_depth"]
    return {
        "frames": s["frames"],
        "path_m": tr["path_length_m"],
        "ate_m": tr["ate_rmse_m_se3"],
        "ate_pct": tr["ate_percent_se3"],
        "scale": tr["sim3_scale"],
        "rpe_m": tr["rpe_trans_m"],
        "rpe_deg": tr["rpe_rot_deg"],
        "depth_med": 100 * sd.get("depth_median_rel", np.nan),
        "depth_out": 100 * sd.get("depth_outliers_25", np.nan),
        "pts": s["points_per_frame_mean"],
        "fps": s["frames_per_s"],
        "cpu_ms": 1000 * cpu / s["frames"],
    }


COLUMNS = [
    ("frames", "{:.0f}"),
    ("path_m", "{:.2f}"),
    ("ate_m", "{:.4f}"),
    ("ate_pct", "{:.2f}"),
    ("scale", "{:.3f}"),
    ("rpe_m", "{:.4f}"),
    ("rpe_deg", "{:.3f}"),
    ("depth_med", "{:.2f}"),
    ("depth_out", "{:.2f}"),
    ("pts", "{:.0f}"),
    ("fps", "{:.1f}"),
    ("cpu_ms", "{:.0f}"),
]
HEADER = (
    "| sequence | size | frames | path m | ATE m | ATE % | Sim3 scale | RPE m | RPE deg | "
    "depth med % | outliers % | pts/frame | frames/s | CPU ms/frame |"
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--sizes", nargs="+", default=["240x320", "480x640"])
    p.add_argument("--formats", nargs="+", default=["void", "tartanair"])
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    cfg = vio_config(**parse_overrides(args.set))
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(HEADER)
    print("|" + "---|" * (len(COLUMNS) + 2))
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            hw = tuple(int(v) for v in size.split("x"))
            rows = []
            for fmt in args.formats:
                for seed in args.seeds:
                    seq = make_sequence(fmt, seed, args.frames, hw, args.fps, Path(tmp))
                    try:
                        row = bench_one(seq, cfg, args.fps)
                    except ValueError as err:  # a VIO failure is a result, not a crash
                        print(f"| {fmt} seed {seed} | {size} | failed: {err} |")
                        continue
                    rows.append(row)
                    cells = " | ".join(f.format(row[k]) for k, f in COLUMNS)
                    print(f"| {fmt} seed {seed} | {size} | {cells} |", flush=True)
            if rows:
                mean = {k: float(np.mean([r[k] for r in rows])) for k, _ in COLUMNS}
                cells = " | ".join(f.format(mean[k]) for k, f in COLUMNS)
                print(f"| **mean** | {size} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
