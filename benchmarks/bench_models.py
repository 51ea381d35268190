"""Model benchmark: parameters, GFLOP and forward time of vimd, sml and DPT-Hybrid, per runtime.

Usage::

    .venv/bin/python benchmarks/bench_models.py [--threads 2] [--runs 10] [--warmup 3] [--quick]
        [--runtimes torch torch-bf16 compile onnxruntime ...] [--device cpu|cuda] [--targets-only]

All models run on one 480x640 frame (batch 1) with 2 reference frames; the refiner and SML at
the 288x384 working size with native 480x640 output, DPT-Hybrid at its own input size
(MiDaS "minimal": 384x512). The refiners are built from their model configs as
``python train.py model=<name>`` builds them (:data:`REFINERS`: ``vimd_paper``, the
full-size ``vimd_large`` and the default ``vimd``, the accuracy benchmark's, at 3 / 2 / 0
iterations), with the working size set to 288x384. Times are the median and minimum of
``--runs`` forwards after ``--warmup`` (``torch.inference_mode``,
``torch.set_num_threads(--threads)``; onnxruntime and OpenVINO get the same thread count).
FLOPs are counted with ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOP per multiply-add;
convolutions, matmuls and their kin only - grid_sample, interpolation and elementwise ops are
not counted); every runtime row of a model shows the eager model's count.

**Runtimes** (``--runtimes``; each row is one of :data:`DEPLOYED` with BatchNorm folded, and
SML, with the fixed graph the runtime needs):

* ``torch``: eager PyTorch fp32; ``torch-bf16``: eager under ``torch.autocast`` bfloat16;
* ``compile``: ``torch.compile`` (inductor; its compile time is printed, not timed);
* ``cudagraph`` (CUDA only): the fixed-iteration forward captured once in a CUDA graph and
  replayed (static input buffers), which removes the per-kernel launch cost;
  ``compile-cudagraphs``: ``torch.compile(mode="reduce-overhead")`` (inductor + CUDA graphs);
* ``onnxruntime``: onnxruntime on the graph ``vimd-export`` writes
  (:func:`vimd.workflow.export.onnx_graph.export_onnx`), fp32; ``onnxruntime-int8``: that
  graph with static int8 quantization (QDQ, per-channel Conv weights, activations calibrated
  on 4 synthetic inputs);
  ``onnxruntime-int8-dyn``: dynamic int8 quantization (weights only; ConvInteger);
* ``openvino``: OpenVINO on the same ONNX graph, fp32; ``openvino-bf16``: OpenVINO's bf16
  inference precision (AMX/AVX512-BF16 where the CPU has them); ``openvino-int8``: OpenVINO on
  the QDQ int8 graph.

A runtime that is not installed or fails is reported as such in the table instead of stopping
the benchmark. The ``Δ vs fp32`` column is the mean relative change of the final inverse depth
against eager fp32 of the same model on the synthetic input, with every weight perturbed
(else the zero-initialised heads make an untrained refiner return its GA input and every
runtime agrees trivially). It flags a runtime that computes something else (a wrong input
binding showed as 82 %), but on random weights and inputs most of the refiner's output is
the resampled GA input, so its small int8/bf16 changes say little about accuracy after
training; SML's (5 % for int8) is the more telling figure. Accuracy on the benchmark worlds
needs trained checkpoints (``benchmarks/bench_accuracy.py``).

Streaming: a :class:`vimd.workflow.streaming.StreamingRefiner` (BatchNorm folded) over a
sequence of frames, so each frame's feature map is computed once and reused as a reference (ms
per frame), for each of :data:`DEPLOYED`. Issue-14 targets: ``vimd`` <= 1.3x SML per
single frame and <= 1.0x streaming; the last lines time the BN-folded ``vimd`` rows, their
streaming and SML round-robin (:func:`interleaved`: ``2 * --runs`` rounds, each model once per
round) and give the median of the per-round ratios, which a shared machine's drifting speed
does not move as it moves the separate medians of the table.

Results page: a CPU run with the default runtimes saves its rows to ``<--out>/speed.json``
(with the stamp of the commit, date and machine it ran on) and writes the speed section of
``docs/results.md`` (:mod:`results_page`); ``--write-results <out>`` writes that section again
from a saved ``speed.json`` without timing anything.

For scale (issue 5): a straightforward refiner implementation took ~716 ms/frame (137.6 GFLOP)
and SML ~134 ms (15.5 GFLOP) on a comparable 2-core machine. Targets: vimd <= 0.6 x 716 ms,
<= 10 M parameters, ~90 GFLOP; streaming <= 320 ms/frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import results_page
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from vimd.files import atomic_write_text

NATIVE_HW = (480, 640)
WORKING_HW = (288, 384)
# The refiners of the table: (row name, conf/model config, overrides). vimd_paper is the
# paper's refiner, vimd_large the full-size residual recipe, vimd the accuracy benchmark's
# (the issue-14 variant, the default).
REFINERS = (
    ("vimd_paper (3 it)", "vimd_paper", []),
    ("vimd_large (3 it)", "vimd_large", []),
    ("vimd (3 it)", "vimd", []),
    ("vimd (2 it)", "vimd", ["model.iterations=2"]),
    ("vimd (0 it)", "vimd", ["model.iterations=0"]),
    # The options measured for the benchmarked refiner (docs/decisions.md): the patch cost at
    # every pixel, and the 32-channel context stage (not taken).
    ("vimd, patch_step 1 (3 it)", "vimd", ["model.net.cost.patches.step=1"]),
    ("vimd, context 32 (3 it)", "vimd", ["model.net.widths.context_stage=32"]),
)
# The refiners of the runtime table and of the streaming rows.
DEPLOYED = (
    "vimd_large (3 it)",
    "vimd (3 it)",
    "vimd (2 it)",
    "vimd, patch_step 1 (3 it)",
)
# The deployed rows the issue-14 targets are about.
FAST = tuple(n for n in DEPLOYED if n.startswith(("vimd ", "vimd,")))
REFERENCE_MS = 716.0
ITERS = 3
CPU_RUNTIMES = (
    "torch",
    "torch-bf16",
    "compile",
    "onnxruntime",
    "onnxruntime-int8",
    "onnxruntime-int8-dyn",
    "openvino",
    "openvino-bf16",
    "openvino-int8",
)
CUDA_RUNTIMES = ("torch", "torch-bf16", "compile", "cudagraph", "compile-cudagraphs")


def inputs(
    batch: int = 1, refs: int = 2, seed: int = 0, device: str | torch.device = "cpu"
) -> dict[str, torch.Tensor]:
    """One synthetic 480x640 frame with references (content is irrelevant for timing)."""
    g = torch.Generator().manual_seed(seed)
    h, w = NATIVE_HW
    K = torch.tensor([[[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]]]).repeat(
        batch, 1, 1
    )
    T = torch.eye(4).repeat(batch, refs, 1, 1)
    T[..., 0, 3] = 0.1
    x = {
        "image": torch.rand(batch, 3, h, w, generator=g),
        "ga_inv": 0.3 + torch.rand(batch, 1, h, w, generator=g),
        "scaffold": torch.rand(batch, 1, h, w, generator=g),
        "K": K,
        "ref_images": torch.rand(batch, refs, 3, h, w, generator=g),
        "T_ref_tgt": T,
    }
    # The residual recipe's inputs: scaffold ratios around 1, knot ratios at 1 of 400 pixels.
    x["scaffold_raw"] = 0.8 + 0.4 * x["scaffold"]
    knots = torch.zeros(batch, 1, h, w)
    knots[..., 10::20, 10::20] = x["scaffold_raw"][..., 10::20, 10::20]
    x["knots"] = knots
    return {k: v.to(device) for k, v in x.items()}


def _sync(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def time_ms(
    fn: Callable[[], Any], runs: int, warmup: int, device: str | torch.device = "cpu"
) -> tuple[float, float]:
    """Median and minimum wall time of ``fn`` in milliseconds (the minimum shows the noise);
    CUDA work is synchronised before every clock read."""
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        _sync(device)
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            _sync(device)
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


def perturbed(net: nn.Module, scale: float = 0.01, seed: int = 0) -> nn.Module:
    """Add ``scale`` x N(0, 1) to every weight (as tests/test_export.py does), so the refiner's
    output depends on its whole graph and runtimes can be compared on it."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g).to(p.device))
    return net


def config_net(model: str, overrides: list[str] = ()) -> nn.Module:
    """The refiner of ``conf/model/<model>.yaml`` as ``python train.py model=<model>`` builds
    it, at the VOID working size (288x384), in eval mode with random weights."""
    from hydra.utils import instantiate

    from vimd.workflow.runtime import compose_config

    cfg = compose_config(
        "train",
        [f"model={model}", f"model.net.working_hw=[{WORKING_HW[0]},{WORKING_HW[1]}]"]
        + list(overrides),
    )
    return instantiate(cfg.model.net).eval()


def streaming_call(refiner: nn.Module) -> Callable[[], Any]:
    """One frame of a StreamingRefiner (BatchNorm folded) per call: four images in turn, the
    camera 5 cm further along x each frame, every frame's features computed once and reused
    as a reference by the next two."""
    from vimd.workflow.streaming import StreamingRefiner

    x = inputs()
    stream = StreamingRefiner(refiner, cache_size=4)
    g = torch.Generator().manual_seed(1)
    images = [torch.rand(1, 3, *NATIVE_HW, generator=g) for _ in range(4)]
    frame = iter(range(10**9))

    def call() -> Any:
        i = next(frame)
        pose = torch.eye(4)[None].clone()
        pose[0, 0, 3] = 0.05 * i
        return stream.step(
            images[i % 4],
            x["ga_inv"],
            x["scaffold"],
            x["K"],
            pose,
            scaffold_raw=x["scaffold_raw"],
            knots=x["knots"],
        )

    return call


def bench_streaming(refiner: nn.Module, frames: int, warmup: int) -> tuple[float, float]:
    """Median and minimum ms per frame of :func:`streaming_call` over ``frames`` frames."""
    return time_ms(streaming_call(refiner), frames, warmup)


def interleaved(
    calls: dict[str, Callable[[], Any]], reference: str, rounds: int, warmup: int
) -> dict[str, tuple[float, float]]:
    """Median ms of each call and its median ratio to ``reference``'s, timed round-robin.

    Every round runs each call once, so a change of the shared machine's speed (other tenants;
    SML's own time moved up to 2x within one sequential run) falls on all of them alike, and the
    per-round ratios cancel it where medians of separate blocks do not.
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    with torch.inference_mode():
        for i in range(warmup + rounds):
            for name, fn in calls.items():
                t0 = time.perf_counter()
                fn()
                if i >= warmup:
                    times[name].append((time.perf_counter() - t0) * 1000.0)
    ref = times[reference]
    return {
        name: (
            statistics.median(ts),
            statistics.median(t / r for t, r in zip(ts, ref, strict=True)),
        )
        for name, ts in times.items()
    }


# --------------------------------------------------------------------------------------------
# Runtimes: each builder returns a callable running one forward and returning the final
# inverse depth (B, 1, H, W) as a float32 CPU-comparable tensor or array.
# --------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One table row."""

    model: str
    runtime: str
    params: float | None = None
    gflop: float | None = None
    ms: float | None = None
    ms_min: float | None = None
    delta: float | None = None  # mean relative change of the inverse depth vs eager fp32
    note: str = ""


def _final(out: Any) -> torch.Tensor:
    """The final inverse depth of a DepthPrediction, an ORT/OV output or a tensor, float32."""
    if hasattr(out, "final_inv_depth"):
        out = out.final_inv_depth
    if isinstance(out, np.ndarray):
        out = torch.from_numpy(out)
    return out.detach().float().cpu()


def _calibration_feeds(names: list[str], n: int = 4) -> list[dict[str, np.ndarray]]:
    """A few synthetic inputs (the benchmark has no dataset) as int8 calibration frames."""
    return [{k: v.numpy() for k, v in inputs(seed=10 + s).items() if k in names} for s in range(n)]


class OnnxGraphs:
    """The fp32 / int8 ONNX graphs of one model, written once into a temporary folder."""

    def __init__(self, net: nn.Module, name: str, folder: Path) -> None:
        self.net, self.name, self.folder = net, name, folder
        self._paths: dict[str, Path] = {}

    def fp32(self) -> Path:
        if "fp32" not in self._paths:
            from vimd.workflow.export.onnx_graph import export_onnx

            path = self.folder / f"{self.name}.onnx"
            # The model's own iteration count, so the graph computes what eager torch does.
            iters = getattr(self.net, "iterations", None)
            export_onnx(self.net, path, ITERS if iters is None else iters, *NATIVE_HW)
            self._paths["fp32"] = path
        return self._paths["fp32"]

    def clean(self) -> Path:
        if "clean" not in self._paths:
            from vimd.workflow.export.int8 import clean_identity_initializers

            dst = self.folder / f"{self.name}.clean.onnx"
            self._paths["clean"] = clean_identity_initializers(self.fp32(), dst)
        return self._paths["clean"]

    def int8_static(self) -> Path:
        """The QDQ graph of ``vimd-infer``/``eval.py``'s int8 runtimes
        (:func:`vimd.workflow.export.int8.quantize_int8`), calibrated on synthetic inputs."""
        if "int8" not in self._paths:
            import onnxruntime as ort

            from vimd.workflow.export.int8 import quantize_int8

            src = self.fp32()
            names = [i.name for i in ort.InferenceSession(str(src)).get_inputs()]
            dst = self.folder / f"{self.name}.int8.onnx"
            self._paths["int8"] = quantize_int8(src, dst, _calibration_feeds(names))
        return self._paths["int8"]

    def int8_dynamic(self) -> Path:
        if "int8dyn" not in self._paths:
            from onnxruntime.quantization import QuantType, quantize_dynamic

            from vimd.workflow.export.int8 import quiet_quantizer

            dst = self.folder / f"{self.name}.int8dyn.onnx"
            with quiet_quantizer():
                quantize_dynamic(str(self.clean()), str(dst), weight_type=QuantType.QInt8)
            self._paths["int8dyn"] = dst
        return self._paths["int8dyn"]


def _ort_call(path: Path, x: dict[str, torch.Tensor], threads: int) -> Callable[[], Any]:
    from vimd.workflow.export.sessions import onnx_session

    sess = onnx_session(path, threads)
    feed = {i.name: x[i.name].cpu().numpy() for i in sess.get_inputs()}
    return lambda: sess.run(["inv_depth"], feed)[0]


def _ov_call(
    path: Path, x: dict[str, torch.Tensor], threads: int, precision: str
) -> Callable[[], Any]:
    from vimd.workflow.export.sessions import OpenVinoSession

    sess = OpenVinoSession(path, threads, precision)
    feed = {i.name: x[i.name].cpu().numpy() for i in sess.get_inputs()}
    return lambda: sess.run(["inv_depth"], feed)[0]


def _cudagraph_call(model: nn.Module, x: dict[str, torch.Tensor]) -> Callable[[], Any]:
    """Capture one forward in a CUDA graph (static inputs) and return its replay."""
    static = {k: v.clone() for k, v in x.items()}
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.inference_mode(), torch.cuda.stream(stream):
        for _ in range(3):  # warm-up on a side stream (cuDNN autotuning, allocations)
            model(**static)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.inference_mode(), torch.cuda.graph(graph):
        out = _final_device(model(**static))

    def replay() -> torch.Tensor:
        graph.replay()
        return out

    return replay


def _final_device(out: Any) -> torch.Tensor:
    return out.final_inv_depth if hasattr(out, "final_inv_depth") else out


def build_runtime(
    runtime: str,
    model: nn.Module,
    x: dict[str, torch.Tensor],
    graphs: OnnxGraphs,
    threads: int,
) -> tuple[Callable[[], Any], str]:
    """The timed callable of ``model`` under ``runtime`` and a note (compile time...)."""
    call_model = lambda: model(**x)  # noqa: E731
    if runtime == "torch":
        return call_model, ""
    if runtime == "torch-bf16":
        dev = next(model.parameters()).device.type

        def bf16() -> Any:
            with torch.autocast(dev, dtype=torch.bfloat16):
                return model(**x)

        return bf16, "autocast"
    if runtime == "compile":
        compiled = torch.compile(model, dynamic=False)
        t0 = time.perf_counter()
        with torch.inference_mode():
            compiled(**x)
        return lambda: compiled(**x), f"compile {time.perf_counter() - t0:.0f} s"
    if runtime == "cudagraph":
        return _cudagraph_call(model, x), "static inputs"
    if runtime == "compile-cudagraphs":
        compiled = torch.compile(model, mode="reduce-overhead", dynamic=False)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for _ in range(3):  # records the CUDA graph after the warm-up runs
                compiled(**x)
        return lambda: compiled(**x), f"compile {time.perf_counter() - t0:.0f} s"
    if runtime == "onnxruntime":
        return _ort_call(graphs.fp32(), x, threads), ""
    if runtime == "onnxruntime-int8":
        return _ort_call(graphs.int8_static(), x, threads), "static QDQ"
    if runtime == "onnxruntime-int8-dyn":
        return _ort_call(graphs.int8_dynamic(), x, threads), "dynamic"
    if runtime == "openvino":
        return _ov_call(graphs.fp32(), x, threads, "f32"), ""
    if runtime == "openvino-bf16":
        return _ov_call(graphs.fp32(), x, threads, "bf16"), ""
    if runtime == "openvino-int8":
        return _ov_call(graphs.int8_static(), x, threads, "f32"), "QDQ graph"
    raise ValueError(f"unknown runtime {runtime!r}")


def bench_runtimes(
    models: dict[str, nn.Module],
    runtimes: list[str],
    args: argparse.Namespace,
    device: torch.device,
) -> list[Row]:
    """One row per model and runtime; failures become rows with the reason."""
    torch.set_num_threads(args.threads)  # every runtime gets the same thread count
    x = inputs(device=device)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="vimd-bench-") as tmp:
        for name, model in models.items():
            model.eval()
            params, _ = size(model)
            flops = gflop(lambda model=model: model(**x))
            with torch.inference_mode():
                ref = _final(model(**x))
            graphs = OnnxGraphs(model, name.split()[0], Path(tmp))
            for runtime in runtimes:
                row = Row(name, runtime, params, flops)
                try:
                    call, row.note = build_runtime(runtime, model, x, graphs, args.threads)
                    with torch.inference_mode():
                        out = _final(call())
                    diff = (out - ref).abs()
                    row.delta = 100.0 * float((diff / ref.abs().clamp_min(1e-6)).mean())
                    row.ms, row.ms_min = time_ms(call, args.runs, args.warmup, device)
                except ImportError as e:
                    row.note = f"not installed ({e.name})"
                except Exception as e:  # a failing runtime is a table entry, not a crash
                    row.note = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:80]}"
                rows.append(row)
                ms = "-" if row.ms is None else f"{row.ms:.1f} ms (min {row.ms_min:.1f})"
                print(f"  {name} / {runtime}: {ms} {row.note}", flush=True)
    return rows


def _fmt(v: float | None, spec: str) -> str:
    return "" if v is None else format(v, spec)


def print_table(rows: list[Row], sml_ms: float | None, title: str) -> None:
    """The markdown table: model / runtime / params / GFLOP / ms median (min) / ratios."""
    sml_by_runtime = {r.runtime: r.ms for r in rows if r.model.startswith("sml") and r.ms}
    print(title)
    print(
        "| model | runtime | params (M) | GFLOP | median ms | min ms | vs sml (torch fp32) | "
        "vs sml (same runtime) | Δ vs fp32 | note |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        ratio = r.ms / sml_ms if (r.ms and sml_ms) else None
        same = sml_by_runtime.get(r.runtime)
        ratio_same = r.ms / same if (r.ms and same) else None
        print(
            f"| {r.model} | {r.runtime} | {_fmt(r.params, '.2f')} | {_fmt(r.gflop, '.1f')} | "
            f"{_fmt(r.ms, '.1f')} | {_fmt(r.ms_min, '.1f')} | {_fmt(ratio, '.2f')} | "
            f"{_fmt(ratio_same, '.2f')} | "
            f"{'' if r.delta is None else f'{r.delta:.3f} %'} | {r.note} |"
        )


def target_lines(
    refiners: dict[str, nn.Module], x: dict[str, torch.Tensor], args: argparse.Namespace
) -> list[str]:
    """The issue-14 target lines: the BN-folded ``refiners``, their streaming and SML (eager
    fp32, CPU) timed round-robin (:func:`interleaved`, ``2 * --runs`` rounds)."""
    from vimd.models.sml import SMLModel

    sml = SMLModel().eval()
    calls: dict[str, Callable[[], Any]] = {"sml": lambda: sml(**x)}
    for name, net in refiners.items():
        fused = net.fused_for_inference()
        calls[name] = lambda fused=fused: fused(**x)
        calls[f"{name}, streaming"] = streaming_call(net.fused_for_inference())
    ratios = interleaved(calls, "sml", rounds=2 * args.runs, warmup=args.warmup)
    load = os.getloadavg()[0]
    lines = [
        f"issue-14 targets, {2 * args.runs} interleaved rounds (median ms, median of the "
        f"per-round ratios to sml; sml {ratios['sml'][0]:.1f} ms; load average {load:.2f}):"
    ]
    for name in refiners:
        (ms, ratio), (ms_s, ratio_s) = ratios[name], ratios[f"{name}, streaming"]
        lines.append(
            f"  {name}: {ms:.1f} ms, {ratio:.2f}x sml per frame (target <= 1.3); "
            f"streaming {ms_s:.1f} ms, {ratio_s:.2f}x (target <= 1.0)"
        )
    return lines


def speed_record(
    rows: list[Row],
    streams: dict[str, tuple[float, float]],
    runtime_rows: list[Row],
    targets: list[str],
    args: argparse.Namespace,
    stamp: results_page.Stamp,
) -> dict[str, Any]:
    """What ``speed.json`` holds: the eager, streaming and runtime rows, the per-model target
    lines (the first of :func:`target_lines` is its header) and the settings."""
    streaming = [
        Row(f"{name} streaming, per frame (BN folded)", "torch", ms=ms, ms_min=ms_min)
        for name, (ms, ms_min) in streams.items()
    ]
    device = getattr(args, "device", "cpu")
    where = torch.cuda.get_device_name(device) if device.startswith("cuda") else "CPU"
    settings = (
        f"{where}, batch 1, {NATIVE_HW[0]}x{NATIVE_HW[1]} frames, {WORKING_HW[0]}x{WORKING_HW[1]} "
        f"working size, two references, {args.threads} threads, median and minimum of "
        f"{args.runs} forwards after {args.warmup}"
    )
    groups = {"eager": rows, "streaming": streaming, "runtimes": runtime_rows}
    record: dict[str, Any] = {k: [dataclasses.asdict(r) for r in v] for k, v in groups.items()}
    return record | {"targets": targets[1:], "settings": settings, "stamp": stamp}


def speed_section(record: dict[str, Any]) -> str:
    """The speed section of docs/results.md from a :func:`speed_record` (or its JSON): one
    table (eager rows, streaming, then each runtime; "vs SML" against SML on the same
    runtime, eager SML for the eager and streaming rows) and the round-robin target lines."""
    stamp = record["stamp"]
    stamp = stamp if isinstance(stamp, results_page.Stamp) else results_page.Stamp(**stamp)
    eager_sml = next((r["ms"] for r in record["eager"] if r["model"] == "sml"), None)
    sml_by_runtime = {r["runtime"]: r["ms"] for r in record["runtimes"] if r["model"] == "sml"}
    table = []
    for group in ("eager", "streaming", "runtimes"):
        for r in record[group]:
            sml = sml_by_runtime.get(r["runtime"]) if group == "runtimes" else eager_sml
            ratio = r["ms"] / sml if r["ms"] and sml else None
            delta = r.get("delta")
            table.append(
                [
                    r["model"],
                    r["runtime"],
                    _fmt(r.get("params"), ".2f"),
                    _fmt(r.get("gflop"), ".1f"),
                    _fmt(r["ms"], ".1f"),
                    _fmt(r.get("ms_min"), ".1f"),
                    _fmt(ratio, ".2f"),
                    "" if delta is None else f"{delta:.3f} %",
                    r.get("note", ""),
                ]
            )
    header = ["model", "runtime", "params (M)", "GFLOP", "median ms", "min ms", "vs SML"]
    header += ["Δ vs fp32", "note"]
    lines = [
        "## Speed",
        "",
        stamp.text(),
        "",
        f"`benchmarks/bench_models.py`: {record['settings']}. Eager rows: PyTorch fp32 as "
        "`python train.py model=<name>` builds the refiner; streaming: ms per frame of a "
        "stream, every frame encoded once; runtime rows: the deployed graphs (BatchNorm "
        "folded, perturbed weights), Δ vs fp32 the mean relative change of the inverse depth "
        "against eager fp32. vs SML: the time over SML's on the same runtime.",
        "",
        results_page.markdown_table(header, table, numeric=range(2, 8)),
    ]
    if record.get("targets"):
        lines += [
            "",
            "Issue-14 targets, timed round-robin (median of the per-round ratios to SML):",
            "",
        ]
        lines += [f"- {line.strip()}" for line in record["targets"]]
    return "\n".join(lines)


def save_speed_record(record: dict[str, Any], out: Path) -> Path:
    """``<out>/speed.json``, the input of ``--write-results``."""
    data = record | {"stamp": dataclasses.asdict(record["stamp"])}
    return atomic_write_text(out / "speed.json", json.dumps(data, indent=1) + "\n")


def write_results_page(out: Path, page: Path = results_page.PAGE) -> Path:
    """Write docs/results.md's speed section from ``<out>/speed.json``."""
    record = json.loads((out / "speed.json").read_text())
    return results_page.write_section("speed", speed_section(record), page)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default="cpu", help="cpu | cuda")
    parser.add_argument(
        "--runtimes",
        nargs="+",
        default=None,
        help=f"CPU: {' '.join(CPU_RUNTIMES)}; CUDA: {' '.join(CUDA_RUNTIMES)} (default: all)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="skip DPT-Hybrid, the extras and (on the CPU) torch.compile and dynamic int8",
    )
    parser.add_argument(
        "--targets-only",
        action="store_true",
        help="only the issue-14 target lines (round-robin timing of vimd and SML)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="where speed.json goes (logs/bench_models[_cuda])"
    )
    parser.add_argument(
        "--write-results",
        type=Path,
        metavar="OUT",
        help="write the speed section of --results-page from OUT/speed.json, time nothing",
    )
    parser.add_argument("--results-page", type=Path, default=results_page.PAGE)
    args = parser.parse_args(argv)
    if args.write_results is not None:
        print(f"wrote {write_results_page(args.write_results.resolve(), args.results_page)}")
        return
    given = sys.argv[1:] if argv is None else argv
    stamp = results_page.Stamp.now(" ".join(["python benchmarks/bench_models.py", *given]))
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_models: --device cuda but torch sees no CUDA device")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    runtimes = args.runtimes or list(CUDA_RUNTIMES if device.type == "cuda" else CPU_RUNTIMES)
    if args.quick and args.runtimes is None and device.type == "cpu":
        # A CPU compile takes about a minute per model; on CUDA it is the point of the check.
        runtimes = [r for r in runtimes if r not in ("compile", "onnxruntime-int8-dyn")]

    from vimd.models.sml import SMLModel

    x = inputs(device=device)
    if args.targets_only:
        if device.type != "cpu":
            raise SystemExit("bench_models: --targets-only times the CPU targets; drop --device")
        fast = {name: config_net(m, ov) for name, m, ov in REFINERS if name in FAST}
        print("\n".join(target_lines(fast, x, args)))
        return
    rows: list[Row] = []

    def run(name: str, model: nn.Module, call: Callable[[], Any]) -> float:
        model.eval()
        params, _ = size(model)
        flops = gflop(call)
        ms, ms_min = time_ms(call, args.runs, args.warmup, device)
        rows.append(Row(name, "torch", params, flops, ms, ms_min))
        print(f"  {name}: {ms:.1f} ms (min {ms_min:.1f})", flush=True)
        return ms

    load0 = os.getloadavg()[0]
    nets = {name: config_net(model, ov) for name, model, ov in REFINERS}
    for name, net in nets.items():
        net.to(device)
        run(name, net, lambda net=net: net(**x))
    ms_vimd = next(r.ms for r in rows if r.model == "vimd_large (3 it)")
    if not args.quick:
        paper = nets["vimd_paper (3 it)"]
        nchw = config_net("vimd_paper", ["model.net.layout.channels_last=false"]).to(device)
        nchw.load_state_dict(paper.state_dict())
        run("vimd_paper (NCHW)", nchw, lambda: nchw(**x))
        every = config_net("vimd_paper", ["model.net.layout.upsample_intermediate=true"]).to(device)
        every.load_state_dict(paper.state_dict())
        run("vimd_paper (upsample every it)", every, lambda: every(**x))
    sml = SMLModel().to(device)
    ms_sml = run("sml", sml, lambda: sml(**x))
    if not args.quick:
        from vimd.models.backbones import DPTHybridBackbone

        dpt = DPTHybridBackbone().to(device)
        image = x["image"]
        run("dpt_hybrid (384x512 input)", dpt, lambda: dpt(image))
    streams: dict[str, tuple[float, float]] = {}
    if device.type == "cpu":
        for name in DEPLOYED:
            streams[name] = bench_streaming(
                nets[name].fused_for_inference(), frames=args.runs, warmup=args.warmup
            )

    # Before the runtimes: timed after them, one run read 1.25x / 1.21x where every other read
    # 0.85-0.95x / 0.79-0.89x (their sessions' thread pools are the likely competitor).
    targets = target_lines({n: nets[n] for n in FAST}, x, args) if device.type == "cpu" else []

    # Runtimes: the deployable forms (BN folded refiners, SML) with perturbed weights.
    print("runtimes:", " ".join(runtimes), flush=True)
    deploy = {f"{n}, BN folded": perturbed(nets[n]).fused_for_inference() for n in DEPLOYED}
    deploy["sml"] = perturbed(SMLModel()).to(device)
    runtime_rows = bench_runtimes(deploy, runtimes, args, device)
    load1 = os.getloadavg()[0]

    where = (
        f"CUDA {torch.cuda.get_device_name(device)}"
        if device.type == "cuda"
        else f"CPU ({os.cpu_count()} cores): {args.threads} threads"
    )
    common = (
        f"{where}, batch 1, 480x640 native, 288x384 working, median of {args.runs}, "
        f"load average {load0:.2f} -> {load1:.2f}"
    )
    print()
    print_table(rows, ms_sml, f"Models, eager torch fp32 ({common})")
    for name, (ms, ms_min) in streams.items():
        print(
            f"| {name} streaming, per frame (BN folded) | torch | | | {ms:.1f} | {ms_min:.1f} | "
            f"{ms / ms_sml:.2f} | | | |"
        )
    print()
    print_table(runtime_rows, ms_sml, f"Runtimes ({common})")
    print()
    print(f"ratio vimd_large / sml (eager fp32): {ms_vimd / ms_sml:.2f}")
    print("\n".join(targets))
    if device.type == "cpu":
        ms_paper = next(r.ms for r in rows if r.model == "vimd_paper (3 it)")
        print(
            f"vimd_paper vs the 716 ms straightforward implementation: "
            f"{ms_paper / REFERENCE_MS:.2f}x "
            f"(target <= 0.60x = {0.6 * REFERENCE_MS:.0f} ms); streaming target <= 320 ms/frame"
        )
    record = speed_record(rows, streams, runtime_rows, targets, args, stamp)
    suffix = "" if device.type == "cpu" else f"_{device.type}"
    out = (args.out or results_page.REPO / "logs" / f"bench_models{suffix}").resolve()
    print(f"wrote {save_speed_record(record, out)}")
    if device.type == "cpu" and args.runtimes is None:  # the page's table is the CPU one
        print(f"wrote {write_results_page(out, args.results_page)}")


if __name__ == "__main__":
    main()
