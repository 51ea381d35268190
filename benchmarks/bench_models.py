"""Model benchmark: parameters, fp32 MB, GFLOP and CPU forward time of vimd, sml and DPT-Hybrid.

Usage::

    .venv/bin/python benchmarks/bench_models.py [--threads 2] [--runs 10] [--warmup 3] [--quick]

All models run on one 480x640 frame (batch 1) with 2 reference frames; the refiner and SML at
the 288x384 working size with native 480x640 output, DPT-Hybrid at its own input size
(MiDaS "minimal": 384x512). Times are the median of ``--runs`` forwards after ``--warmup``
(``torch.inference_mode``, ``torch.set_num_threads(--threads)``). FLOPs are counted with
``torch.utils.flop_counter.FlopCounterMode`` (2 FLOP per multiply-add; convolutions, matmuls
and their kin only - grid_sample, interpolation and elementwise ops are not counted).

Streaming: a :class:`vimd.models.refiner.StreamingRefiner` (BatchNorm folded) over a sequence of
frames, so each frame's feature map is computed once and reused as a reference (ms per frame).

For scale (issue 5): a straightforward refiner implementation took ~716 ms/frame (137.6 GFLOP)
and SML ~134 ms (15.5 GFLOP) on a comparable 2-core machine. Targets: vimd <= 0.6 x 716 ms,
<= 10 M parameters, ~90 GFLOP; streaming <= 320 ms/frame.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

NATIVE_HW = (480, 640)
REFERENCE_MS = 716.0


def inputs(batch: int = 1, refs: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """One synthetic 480x640 frame with references (content is irrelevant for timing)."""
    g = torch.Generator().manual_seed(seed)
    h, w = NATIVE_HW
    K = torch.tensor([[[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]]]).repeat(
        batch, 1, 1
    )
    T = torch.eye(4).repeat(batch, refs, 1, 1)
    T[..., 0, 3] = 0.1
    return {
        "image": torch.rand(batch, 3, h, w, generator=g),
        "ga_inv": 0.3 + torch.rand(batch, 1, h, w, generator=g),
        "scaffold": torch.rand(batch, 1, h, w, generator=g),
        "K": K,
        "ref_images": torch.rand(batch, refs, 3, h, w, generator=g),
        "T_ref_tgt": T,
    }


def time_ms(fn: Callable[[], Any], runs: int, warmup: int) -> tuple[float, float]:
    """Median and minimum wall time of ``fn`` in milliseconds (the minimum shows the noise)."""
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times), min(times)


def gflop(fn: Callable[[], Any]) -> float:
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def size(model: nn.Module) -> tuple[float, float]:
    """Parameters (M) and fp32 size (MB) of parameters + buffers."""
    n = sum(p.numel() for p in model.parameters())
    nbytes = sum(p.numel() * 4 for p in model.parameters())
    nbytes += sum(b.numel() * 4 for b in model.buffers() if b.is_floating_point())
    return n / 1e6, nbytes / 2**20


def bench_streaming(refiner: nn.Module, frames: int, warmup: int) -> tuple[float, float]:
    """Median and minimum ms per frame of a StreamingRefiner over ``frames`` frames."""
    from vimd.models.refiner import StreamingRefiner

    x = inputs()
    stream = StreamingRefiner(refiner, cache_size=4)
    g = torch.Generator().manual_seed(1)
    images = [torch.rand(1, 3, *NATIVE_HW, generator=g) for _ in range(4)]
    times = []
    with torch.inference_mode():
        for i in range(warmup + frames):
            pose = torch.eye(4)[None].clone()
            pose[0, 0, 3] = 0.05 * i
            t0 = time.perf_counter()
            stream.step(images[i % 4], x["ga_inv"], x["scaffold"], x["K"], pose)
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times), min(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="skip DPT-Hybrid and the extras")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    from vimd.models.refiner import VIMDRefiner
    from vimd.models.sml import SMLModel

    x = inputs()
    rows: list[tuple[str, float, float, float, float, float]] = []

    def run(name: str, model: nn.Module, call: Callable[[], Any]) -> float:
        model.eval()
        params, mb = size(model)
        flops = gflop(call)
        ms, ms_min = time_ms(call, args.runs, args.warmup)
        rows.append((name, params, mb, flops, ms, ms_min))
        print(f"  {name}: {ms:.1f} ms (min {ms_min:.1f})", flush=True)
        return ms

    vimd = VIMDRefiner()
    ms_vimd = run("vimd (paper, 3 it, 2 refs)", vimd, lambda: vimd(**x))
    vimd_fused = vimd.fused_for_inference()
    run("vimd (paper, BN folded)", vimd_fused, lambda: vimd_fused(**x))
    vimd0 = VIMDRefiner(iterations=0)
    run("vimd 0 iterations", vimd0, lambda: vimd0(**x))
    if not args.quick:
        vimd_nchw = VIMDRefiner(channels_last=False)
        vimd_nchw.load_state_dict(vimd.state_dict())
        run("vimd (paper, NCHW)", vimd_nchw, lambda: vimd_nchw(**x))
        vimd_all = VIMDRefiner(upsample_intermediate=True)
        vimd_all.load_state_dict(vimd.state_dict())
        run("vimd (upsample every it)", vimd_all, lambda: vimd_all(**x))
    sml = SMLModel()
    ms_sml = run("sml", sml, lambda: sml(**x))
    if not args.quick:
        from vimd.models.backbones import DPTHybridBackbone

        dpt = DPTHybridBackbone()
        image = x["image"]
        run("dpt_hybrid (384x512 input)", dpt, lambda: dpt(image))

    stream_ms, stream_min = bench_streaming(vimd, frames=args.runs, warmup=args.warmup)

    print()
    print(
        f"CPU: {args.threads} threads, batch 1, 480x640 native, 288x384 working, "
        f"median of {args.runs}"
    )
    print("| model | params (M) | fp32 MB | GFLOP | median ms | min ms |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, params, mb, flops, ms, ms_min in rows:
        print(f"| {name} | {params:.2f} | {mb:.1f} | {flops:.1f} | {ms:.1f} | {ms_min:.1f} |")
    print(f"| vimd streaming, per frame | | | | {stream_ms:.1f} | {stream_min:.1f} |")
    print()
    print(f"ratio vimd / sml: {ms_vimd / ms_sml:.2f}")
    print(
        f"vimd vs the 716 ms straightforward implementation: {ms_vimd / REFERENCE_MS:.2f}x "
        f"(target <= 0.60x = {0.6 * REFERENCE_MS:.0f} ms); streaming target <= 320 ms/frame"
    )


if __name__ == "__main__":
    main()
