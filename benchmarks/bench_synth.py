"""Benchmark of the synthetic world: demo dataset generation time and the prior's global-fit error.

Run: ``.venv/bin/python benchmarks/bench_synth.py [--out DIR] [--keep]``. It writes the default
demo dataset (:func:`vimd.synthetic.writers.demo_dataset_options`) to a temporary folder (or
``--out``), prints the wall-clock generation time, then reads the written files back and prints
the monocular prior's error after the best dense global scale+shift fit (relative iMAE, Pearson
correlation) and the sparse point counts.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from vimd.synthetic.prior import global_fit_error
from vimd.synthetic.writers import demo_dataset_options, write_void


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write here instead of a temp dir")
    parser.add_argument("--keep", action="store_true", help="keep the temporary output")
    args = parser.parse_args()
    torch.set_num_threads(2)
    cv2.setNumThreads(2)
    root = args.out or Path(tempfile.mkdtemp(prefix="vimd_bench_synth_")) / "void_release"
    opts = demo_dataset_options()
    n_frames = (opts["n_train_sequences"] + opts["n_test_sequences"]) * opts["n_frames"]
    start, cpu_start = time.perf_counter(), time.process_time()
    write_void(root, overwrite=args.out is not None, **opts)
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    print(
        f"demo dataset: {opts['n_train_sequences']}+{opts['n_test_sequences']} sequences x "
        f"{opts['n_frames']} frames at {opts['height']}x{opts['width']}, densities "
        f"{opts['densities']}: {elapsed:.1f} s wall, {cpu:.1f} s CPU "
        f"({1000 * elapsed / n_frames:.0f} ms/frame wall)"
    )
    density = opts["densities"][0]
    lines = (root / f"void_{density}" / "test_image.txt").read_text().split()
    lines += (root / f"void_{density}" / "train_image.txt").read_text().split()
    rel, pearson, counts, sparse_err = [], [], [], []
    for line in lines:
        img = root / line
        ts = img.stem
        seq = img.parent.parent
        gt = cv2.imread(str(seq / "ground_truth" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        prior = np.load(seq / "relative_depth" / f"{ts}.npy")
        fit = global_fit_error(prior, gt)
        rel.append(fit["rel_imae"])
        pearson.append(fit["pearson"])
        valid = cv2.imread(str(seq / "validity_map" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) > 0
        sparse = cv2.imread(str(seq / "sparse_depth" / f"{ts}.png"), cv2.IMREAD_UNCHANGED) / 256.0
        counts.append(int(valid.sum()))
        sparse_err.append(np.median(np.abs(sparse[valid] - gt[valid]) / gt[valid]))
    gt_all = np.concatenate(
        [
            cv2.imread(
                str((root / line).parent.parent / "ground_truth" / f"{Path(line).stem}.png"), -1
            ).ravel()
            / 256.0
            for line in lines[:: max(1, len(lines) // 24)]
        ]
    )
    print(
        f"prior after best global scale+shift: rel. iMAE mean {np.mean(rel):.3f} "
        f"(min {np.min(rel):.3f}, max {np.max(rel):.3f}); Pearson mean {np.mean(pearson):.3f} "
        f"(min {np.min(pearson):.3f}) over {len(rel)} frames"
    )
    print(
        f"sparse points per frame: mean {np.mean(counts):.0f} (min {np.min(counts)}, target "
        f"{density}); median relative error {np.median(sparse_err):.3f}"
    )
    pct = np.percentile(gt_all[gt_all > 0], [5, 50, 95])
    inside = np.mean((gt_all > 0.2) & (gt_all < 5.0))
    print(f"GT depth 5/50/95 %: {pct.round(2)} m; fraction in 0.2-5 m: {inside:.3f}")
    if args.out is None and not args.keep:
        shutil.rmtree(root.parent)
    else:
        print(f"kept {root}")


if __name__ == "__main__":
    main()
