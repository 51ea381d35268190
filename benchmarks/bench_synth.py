"""Benchmark of the synthetic world: generation speed (frames/s) and the prior's global-fit error.

Run: ``.venv/bin/python benchmarks/bench_synth.py [--worlds demo synthetic_large] [--workers N]
[--out DIR] [--keep]``. For each world it writes the VOID tree of that data config's
``generation`` options (``demo`` = :func:`vimd.synthetic.writers.void.demo_dataset_options`, i.e.
``data=synthetic``; any other name = ``conf/data/<name>.yaml``) to a temporary folder (or
``--out/<world>``) with ``--workers`` processes (default: all cores), prints the wall-clock
time and frames per second of the whole pipeline (render, prior, tracking, IMU, writing) and
its CPU time per frame (the load-independent figure on a shared machine), then
reads the written files back and prints the monocular prior's error after the best dense
global scale+shift fit (relative iMAE, Pearson correlation), the sparse point counts and the
ground-truth depth range.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from omegaconf import OmegaConf

from vimd.synthetic.prior import global_fit_error
from vimd.synthetic.writers.void import demo_dataset_options, write_void

CONF_DATA = Path(__file__).resolve().parents[1] / "conf" / "data"


def world_generation(name: str) -> tuple[dict[str, Any], float]:
    """``write_void`` keyword arguments of a world (``demo`` or a ``conf/data`` file name) and
    the ground-truth depth cap of its data config (the range the prior fit is measured on)."""
    if name == "demo":
        return demo_dataset_options(), 5.0
    cfg = OmegaConf.load(CONF_DATA / f"{name}.yaml")
    gen = OmegaConf.to_container(cfg.data.generation, resolve=True)
    assert isinstance(gen, dict)
    return {str(k): v for k, v in gen.items()}, float(cfg.data.get("gt_max_depth", 5.0))


def report(root: Path, density: int, max_depth: float) -> None:
    """Prior fit, sparse counts and depth range of a written tree (every frame)."""
    lines = (root / f"void_{density}" / "test_image.txt").read_text().split()
    lines += (root / f"void_{density}" / "train_image.txt").read_text().split()
    rel, pearson, counts, sparse_err, gts = [], [], [], [], []
    for n, line in enumerate(lines):
        img = root / line
        ts, seq = img.stem, img.parent.parent
        gt = cv2.imread(str(seq / "ground_truth" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        prior = np.load(seq / "relative_depth" / f"{ts}.npy")
        fit = global_fit_error(prior, gt, max_depth=max_depth)
        rel.append(fit["rel_imae"])
        pearson.append(fit["pearson"])
        valid = cv2.imread(str(seq / "validity_map" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) > 0
        sparse = cv2.imread(str(seq / "sparse_depth" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        counts.append(int(valid.sum()))
        if valid.any():
            sparse_err.append(np.median(np.abs(sparse[valid] - gt[valid]) / gt[valid]))
        if n % max(1, len(lines) // 24) == 0:
            gts.append(gt.ravel())
    print(
        f"  prior after best global scale+shift (0.2-{max_depth:g} m): rel. iMAE mean "
        f"{np.mean(rel):.3f} "
        f"(min {np.min(rel):.3f}, max {np.max(rel):.3f}); Pearson mean {np.mean(pearson):.3f} "
        f"(min {np.min(pearson):.3f}) over {len(rel)} frames"
    )
    print(
        f"  sparse points per frame: mean {np.mean(counts):.0f} (min {np.min(counts)}, max "
        f"{np.max(counts)}, folder {density}); median relative error {np.median(sparse_err):.3f}"
    )
    gt_all = np.concatenate(gts)
    pct = np.percentile(gt_all[gt_all > 0], [5, 50, 95])
    inside = np.mean((gt_all > 0.2) & (gt_all < 5.0))
    print(f"  GT depth 5/50/95 %: {pct.round(2)} m; fraction in 0.2-5 m: {inside:.3f}")


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (the workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", nargs="+", default=["demo", "synthetic_large"])
    parser.add_argument("--workers", type=int, default=0, help="0 = all cores")
    parser.add_argument("--out", type=Path, default=None, help="write under here, not a temp dir")
    parser.add_argument("--keep", action="store_true", help="keep the temporary output")
    parser.add_argument("--no-report", action="store_true", help="timings only")
    args = parser.parse_args()
    cv2.setNumThreads(2)
    base = args.out or Path(tempfile.mkdtemp(prefix="vimd_bench_synth_"))
    for name in args.worlds:
        opts, max_depth = world_generation(name)
        opts.pop("progress", None)
        opts["workers"] = args.workers
        root = base / name / "void_release"
        n_frames = (opts["n_train_sequences"] + opts["n_test_sequences"]) * opts["n_frames"]
        cpu0 = _cpu_seconds()
        start = time.perf_counter()
        write_void(root, overwrite=True, **opts)
        elapsed = time.perf_counter() - start
        cpu_ms = 1000.0 * (_cpu_seconds() - cpu0) / n_frames
        cores = len(os.sched_getaffinity(0))
        print(
            f"{name}: {opts['n_train_sequences']}+{opts['n_test_sequences']} sequences x "
            f"{opts['n_frames']} frames at {opts['height']}x{opts['width']}, densities "
            f"{opts['densities']}, workers {args.workers or 'all'}: {elapsed:.1f} s wall, "
            f"{n_frames / elapsed:.1f} frames/s; {cpu_ms:.0f} CPU ms/frame (workers included: "
            f"{1000.0 * cores / cpu_ms:.1f} frames/s on {cores} idle cores), load average "
            f"{os.getloadavg()[0]:.1f}"
        )
        if not args.no_report:
            report(root, int(opts["densities"][0]), max_depth)
    if args.out is None and not args.keep:
        shutil.rmtree(base)
    else:
        print(f"kept {base}")


if __name__ == "__main__":
    main()
