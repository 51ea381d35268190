"""Training throughput: samples/s of a training step and how much of it is the network.

Usage::

    .venv/bin/python benchmarks/bench_train_step.py [--data synthetic] [--model vimd]
        [--steps 20] [--warmup 3] [--workers 0 2] [--threads 1] [--device cpu] [override ...]

The step is the accuracy benchmark's (``experiment=synthetic_benchmark``: cached prior, 128x160
working size, batch 4 unless overridden), composed as ``python train.py`` would compose it, on
``--data`` (default the demo world ``synthetic``, generated once like ``make demo`` does; the
benchmark's own ``synthetic_large`` has the same 240x320 frames). Extra arguments are Hydra
overrides (``model.net.widths.hidden=32``, ``data.batch_size=8``).

Each step is split into

* **data**: the wait for the next batch (loading, augmentation, collation; with workers only
  what they did not hide), then the host-to-device copy on CUDA;
* **front**: ``DepthModule.align_prior`` (the cached prior, global alignment, the scaffold),
  timed on the same batch;
* **network**: forward of the refiner, loss, backward and the optimizer step (the step's time
  less the front's).

It prints one row per worker count: ms per step (median), samples/s, and each part's share.
The issue-14 target is the network at >= 85 % of the step.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Iterator
from typing import Any

import torch
from hydra.utils import instantiate

from vimd.workflow.runtime import compose_config, ensure_hydra_config, to_device


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _batches(datamodule: Any) -> Iterator[dict[str, Any]]:
    """The training loader's batches, epoch after epoch."""
    while True:
        yield from datamodule.train_dataloader()


def bench(
    overrides: list[str], workers: int, steps: int, warmup: int, device: torch.device
) -> dict[str, float]:
    """Median ms per step of each part (data, front, network, step) and samples/s."""
    cfg = compose_config("train", [*overrides, f"data.num_workers={workers}"])
    ensure_hydra_config(cfg)
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup("fit")
    module = instantiate(cfg.model).to(device)
    module.train()
    optim = module.configure_optimizers()
    optimizer = optim["optimizer"] if isinstance(optim, dict) else optim
    parts: dict[str, list[float]] = {"data": [], "front": [], "network": [], "step": []}
    batch_size = 0
    batches = _batches(datamodule)
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        batch = to_device(next(batches), device)
        _sync(device)
        t1 = time.perf_counter()
        with torch.no_grad():
            module.align_prior(batch)
        _sync(device)
        t2 = time.perf_counter()
        loss, _ = module.model_step(batch, "train")
        optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        optimizer.step()
        _sync(device)
        t3 = time.perf_counter()
        if i < warmup:
            continue
        batch_size = int(batch["image"].shape[0])
        front = t2 - t1
        parts["data"].append((t1 - t0) * 1e3)
        parts["front"].append(front * 1e3)
        parts["network"].append((t3 - t2 - front) * 1e3)
        parts["step"].append((t3 - t0 - front) * 1e3)
    out = {k: statistics.median(v) for k, v in parts.items()}
    out["samples_s"] = batch_size * 1e3 / out["step"]
    out["batch_size"] = batch_size
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="synthetic")
    parser.add_argument("--model", default="vimd")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args, overrides = parser.parse_known_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    base = ["experiment=synthetic_benchmark", f"data={args.data}", f"model={args.model}"]
    base += ["logger=none", *overrides]
    print(
        f"training step of {' '.join(base)} on {device} ({args.threads} threads), "
        f"median of {args.steps} steps"
    )
    print("| workers | batch | step ms | samples/s | data | front (GA + scaffold) | network |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for workers in args.workers:
        r = bench(base, workers, args.steps, args.warmup, device)
        share = {k: 100.0 * r[k] / r["step"] for k in ("data", "front", "network")}
        print(
            f"| {workers} | {r['batch_size']:.0f} | {r['step']:.1f} | {r['samples_s']:.2f} | "
            f"{r['data']:.1f} ms ({share['data']:.1f} %) | "
            f"{r['front']:.1f} ms ({share['front']:.1f} %) | "
            f"{r['network']:.1f} ms ({share['network']:.1f} %) |",
            flush=True,
        )


if __name__ == "__main__":
    main()
