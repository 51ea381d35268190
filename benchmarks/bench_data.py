"""Loader throughput of every vimd DataModule at 480x640, with 0 and 2 DataLoader workers.

Fixtures are written in the real formats by the ``vimd.synthetic`` writers into a temporary
folder (VOID layout for ``void``/``synthetic``; TartanAir tree + ``vimd-prepare tartanair``;
an AR Table-like ROS1 bag, extracted once). Each measurement iterates the training loader
(augmentations on) after one warm-up epoch and reports samples per second and milliseconds
per batch, so it can be compared with the training step time ("a training step must not wait
on data": the loader's ms/batch divided by the workers must stay below the step time).

Usage::

    .venv/bin/python benchmarks/bench_data.py [--frames 10] [--batch-size 4] [--workers 0 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from vimd.data.datamodule import VimdDataModule


def build_fixtures(root: Path, frames: int, hw: tuple[int, int]) -> None:
    """Write the VOID, TartanAir (+ preparation) and AR Table fixtures under ``root``."""
    from vimd.synthetic.writers.bag import write_bag
    from vimd.synthetic.writers.tartanair import write_tartanair
    from vimd.synthetic.writers.void import write_void
    from vimd.workflow.prepare_cli import main as prepare_main

    h, w = hw
    t0 = time.perf_counter()
    write_void(
        root / "void_release",
        seed=0,
        n_train_sequences=1,
        n_test_sequences=1,
        n_frames=frames,
        height=h,
        width=w,
    )
    write_tartanair(
        root / "tartanair",
        seed=0,
        envs=["bench"],
        difficulties=["Easy", "Hard"],
        n_frames=frames,
        height=h,
        width=w,
    )
    prepare_main(
        [
            "tartanair",
            "--root",
            str(root / "tartanair"),
            "--output",
            str(root / "tartanair_vimd"),
            "--no-progress",
        ]
    )
    write_bag(root / "bags" / "table1.bag", seed=0, n_frames=frames, height=h, width=w)
    print(f"fixtures written in {time.perf_counter() - t0:.1f} s under {root}")


def make_datamodules(root: Path, batch_size: int, workers: int) -> dict[str, VimdDataModule]:
    from vimd.preparation.ar_table import ARTableDataModule
    from vimd.preparation.tartanair import TartanAirDataModule
    from vimd.preparation.void import VoidDataModule

    common = {
        "batch_size": batch_size,
        "num_workers": workers,
        "persistent_workers": True,  # as the real configs: start-up paid once, not per epoch
        "min_translation": 0.02,
        "train_targets": "all",
        "val_split": "none",
    }
    return {
        "void/synthetic": VoidDataModule(root=str(root / "void_release"), density=150, **common),
        "tartanair": TartanAirDataModule(
            root=str(root / "tartanair"),
            prepared_root=str(root / "tartanair_vimd"),
            gt_min_depth=0.1,
            sparse_min_depth=0.1,
            max_translation=None,
            max_rotation_deg=None,
            **common,
        ),
        "ar_table": ARTableDataModule(
            # The writer scales the 848x480 calibration to the image size, as the loader does.
            root=str(root / "bags"),
            cache_root=str(root / "ar_cache"),
            time_shift=0.0,
            train_sequences=["table1"],
            **common,
        ),
    }


def measure(dm: VimdDataModule, epochs: int) -> tuple[float, float, int]:
    """``(samples/s, ms/batch, samples)`` over ``epochs`` passes of the train loader."""
    dm.prepare_data()
    dm.setup("fit")
    loader = dm.train_dataloader()
    for _ in loader:  # warm-up epoch: worker start-up and first decodes are not throughput
        pass
    n = batches = 0
    t0 = time.perf_counter()
    for _ in range(epochs):
        for batch in loader:
            n += batch["image"].shape[0]
            batches += 1
    dt = time.perf_counter() - t0
    return n / dt, 1000.0 * dt / max(batches, 1), n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=10, help="frames per sequence")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--root", default=None, help="keep/reuse the fixtures in this folder")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="vimd_bench_data_") as tmp:
        root = Path(args.root) if args.root else Path(tmp)
        if not (root / "bags").is_dir():
            build_fixtures(root, args.frames, (args.height, args.width))
        print(f"\n{'datamodule':<16}{'workers':>8}{'samples':>9}{'samples/s':>11}{'ms/batch':>10}")
        for workers in args.workers:
            for name, dm in make_datamodules(root, args.batch_size, workers).items():
                rate, ms, n = measure(dm, args.epochs)
                print(f"{name:<16}{workers:>8}{n:>9}{rate:>11.1f}{ms:>10.1f}")


if __name__ == "__main__":
    main()
