"""``vimd-export``: the refiner (``model.net``) to ONNX with a fixed number of iterations.

The exported graph takes the refiner's inputs at a fixed ``(H, W)`` and batch size and
returns the final inverse depth and log-variance (zeros for models without an uncertainty
head)::

    image (B,3,H,W), ga_inv (B,1,H,W), scaffold (B,1,H,W), K (B,3,3),
    ref_images (B,R,3,H,W), T_ref_tgt (B,R,4,4)  ->  inv_depth (B,1,H,W), log_var (B,1,H,W)

plus ``scaffold_raw (B,1,H,W)`` (the un-normalised scaffold) when the refiner reads it (its
``log`` encoding or the ``scaffold`` init base) and ``knots (B,1,H,W)`` with ``knot_inputs``.
An input the graph never reads (the min-max ``scaffold`` of the ``log`` encoding) is dropped
by the exporter; feed a session only the names it lists.

The backbone, GA and scaffold stay outside (they run once per frame in any deployment). The
export is checked against PyTorch with onnxruntime on a synthetic input and the max abs error
is printed. Feature warping uses ``grid_sample``, which ONNX has from opset 16; the ops ONNX
lacks (antialiased resize, 3x3 inverse) have their exported form in the model code
(:mod:`vimd.ops.resize`, :mod:`vimd.ops.inverse`).

The same graph runs the refiner in the other runtimes of ``vimd-infer --runtime`` and
``eval.py eval.runtime`` (:class:`OnnxRefiner`); the int8 ones quantize it first
(:func:`quantize_int8`) with activation ranges from calibration frames
(:func:`calibration_inputs`).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import logging
import os
import sys
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

log = logging.getLogger(__name__)

INPUT_NAMES = ("image", "ga_inv", "scaffold", "K", "ref_images", "T_ref_tgt")
# Inputs some refiner options add, in this order after INPUT_NAMES.
OPTIONAL_INPUTS = ("scaffold_raw", "knots")
OUTPUT_NAMES = ("inv_depth", "log_var")
MIN_OPSET = 16


@contextlib.contextmanager
def quiet_export() -> Iterator[None]:
    """No TracerWarnings (the shapes are fixed on purpose) and no deprecation chatter."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx.*")
        yield


def input_names(net: nn.Module) -> tuple[str, ...]:
    """The graph inputs of ``net``: :data:`INPUT_NAMES` plus the optional ones it reads."""
    extra = []
    if getattr(net, "needs_scaffold_raw", False):
        extra.append("scaffold_raw")
    if getattr(net, "knot_inputs", False):
        extra.append("knots")
    return INPUT_NAMES + tuple(extra)


class RefinerExport(nn.Module):
    """The refiner with ``iters`` fixed, returning plain tensors (ONNX has no dataclasses)."""

    def __init__(self, net: nn.Module, iters: int) -> None:
        super().__init__()
        self.net = net
        self.iters = int(iters)
        self.extra_names = input_names(net)[len(INPUT_NAMES) :]

    def forward(
        self,
        image: torch.Tensor,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        K: torch.Tensor,
        ref_images: torch.Tensor,
        T_ref_tgt: torch.Tensor,
        *extra: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes as in the module docstring (``extra``: the optional inputs of
        :func:`input_names`); returns ``(inv_depth, log_var)``, ``(B,1,H,W)``."""
        kwargs = dict(zip(self.extra_names, extra, strict=True))
        pred = self.net(
            image, ga_inv, scaffold, K, ref_images, T_ref_tgt, iters=self.iters, **kwargs
        )
        inv = pred.final_inv_depth
        log_var = pred.final_log_var
        return inv, (torch.zeros_like(inv) if log_var is None else log_var)


def example_inputs(
    batch: int = 1,
    height: int = 96,
    width: int = 128,
    refs: int = 2,
    seed: int = 0,
    names: Sequence[str] = INPUT_NAMES,
) -> tuple[torch.Tensor, ...]:
    """A plausible synthetic input: depth 0.5-4 m, a pinhole K, references 5 cm to the side;
    with ``names`` holding :data:`OPTIONAL_INPUTS`, also scaffold ratios 0.7-1.4 and ~2 % knots."""
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, height, width, generator=g)
    depth = 0.5 + 3.5 * torch.rand(batch, 1, height, width, generator=g)
    ga_inv = 1.0 / depth
    scaffold = torch.rand(batch, 1, height, width, generator=g)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    K = K.expand(batch, 3, 3).clone()
    ref_images = torch.rand(batch, refs, 3, height, width, generator=g)
    T = torch.eye(4).expand(batch, refs, 4, 4).clone()
    for r in range(refs):
        T[:, r, 0, 3] = 0.05 * (1 if r % 2 == 0 else -1)
    inputs = [image, ga_inv, scaffold, K, ref_images, T]
    raw = torch.exp(0.35 * (2.0 * torch.rand(batch, 1, height, width, generator=g) - 1.0))
    if "scaffold_raw" in names:
        inputs.append(raw)
    if "knots" in names:
        inputs.append(torch.where(torch.rand(raw.shape, generator=g) < 0.02, raw, 0.0))
    return tuple(inputs)


def export_onnx(
    net: nn.Module,
    path: str | Path,
    iters: int = 3,
    height: int = 96,
    width: int = 128,
    batch: int = 1,
    refs: int = 2,
    opset: int = 17,
) -> Path:
    """Export ``net`` with ``iters`` refinement iterations to ``path`` (ONNX, ``opset``)."""
    if opset < MIN_OPSET:
        raise ValueError(f"opset {opset} < {MIN_OPSET}: ONNX GridSample needs opset >= 16")
    wrapper = RefinerExport(net, iters).eval()
    names = input_names(net)
    inputs = example_inputs(batch, height, width, refs, names=names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), quiet_export():
        torch.onnx.export(
            wrapper,
            inputs,
            str(path),
            input_names=list(names),
            output_names=list(OUTPUT_NAMES),
            opset_version=opset,
            dynamo=False,
        )
    return path


def check_onnx(
    net: nn.Module,
    path: str | Path,
    iters: int = 3,
    height: int = 96,
    width: int = 128,
    batch: int = 1,
    refs: int = 2,
    seed: int = 1,
) -> dict[str, float]:
    """Max abs difference of onnxruntime vs PyTorch on a fresh input, per output."""
    import onnxruntime as ort

    wrapper = RefinerExport(net, iters).eval()
    names = input_names(net)
    inputs = example_inputs(batch, height, width, refs, seed=seed, names=names)
    with torch.no_grad():
        expected = [t.numpy() for t in wrapper(*inputs)]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    # The exporter drops inputs the graph never reads (the min-max scaffold of a refiner with
    # the log encoding): feed what the session asks for.
    wanted = {i.name for i in sess.get_inputs()}
    feed = {name: t.numpy() for name, t in zip(names, inputs, strict=True) if name in wanted}
    got = sess.run(list(OUTPUT_NAMES), feed)
    out = {}
    for name, e, o in zip(OUTPUT_NAMES, expected, got, strict=True):
        if o.shape != e.shape:
            raise ValueError(f"{path}: ONNX output {name} has shape {o.shape}, expected {e.shape}")
        if not np.isfinite(o).all():
            raise FloatingPointError(f"{path}: ONNX output {name} holds NaN/inf")
        out[name] = float(np.max(np.abs(o - e)))
    return out


def onnx_session(path: str | Path, threads: int | None = None) -> Any:
    """An onnxruntime CPU session for ``path`` with ``threads`` intra-op threads (``None``:
    torch's count, so both runtimes compete for the same cores) and all graph optimisations."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads or torch.get_num_threads())
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


@dataclass(frozen=True)
class _Port:
    name: str


class OpenVinoSession:
    """An OpenVINO CPU model with onnxruntime's session interface (``get_inputs()``,
    ``run(output_names, feed)``), so :class:`OnnxRefiner` and the benchmark drive both engines
    the same way.

    Args:
        path: the ONNX graph (:func:`export_onnx`).
        threads: inference threads (``None``: torch's count, as :func:`onnx_session`).
        precision: OpenVINO's inference precision hint: ``f32``, or ``bf16`` (AMX/AVX512-BF16
            where the CPU has them; OpenVINO falls back to f32 where it has not).
    """

    def __init__(
        self, path: str | Path, threads: int | None = None, precision: str = "f32"
    ) -> None:
        import openvino as ov

        if precision not in ("f32", "bf16"):
            raise ValueError(f"OpenVinoSession: precision={precision!r}; expected f32 or bf16")
        core = ov.Core()
        capabilities = core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")
        if precision == "bf16" and "BF16" not in capabilities:
            # Silently f32: a bf16 accuracy or speed figure from this machine would be f32's.
            log.warning(
                "OpenVINO: this CPU has no bf16 support (capabilities %s): openvino-bf16 runs "
                "in f32 here; torch-bf16 emulates bf16 on any CPU",
                capabilities,
            )
        self.compiled = core.compile_model(
            core.read_model(str(path)),
            "CPU",
            {
                "INFERENCE_PRECISION_HINT": precision,
                "INFERENCE_NUM_THREADS": int(threads or torch.get_num_threads()),
                "PERFORMANCE_HINT": "LATENCY",
            },
        )
        self.request = self.compiled.create_infer_request()
        # A port may carry several tensor names (OpenVINO's own first): the graph's input
        # names are those that export_onnx gave.
        self._inputs = []
        for port in self.compiled.inputs:
            names = port.get_names()
            ours = [n for n in names if n in INPUT_NAMES + OPTIONAL_INPUTS]
            self._inputs.append(_Port(ours[0] if ours else port.get_any_name()))

    def get_inputs(self) -> list[_Port]:
        return list(self._inputs)

    def run(self, output_names: Sequence[str], feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        missing = [p.name for p in self._inputs if p.name not in feed]
        if missing:
            raise ValueError(f"OpenVinoSession: inputs {missing} not fed")
        result = self.request.infer({p.name: feed[p.name] for p in self._inputs})
        return [np.asarray(result[self.compiled.output(n)]) for n in output_names]


def clean_identity_initializers(src: str | Path, dst: str | Path) -> Path:
    """Copy of the ONNX graph ``src`` in which ``Identity(initializer)`` nodes (the exporter's
    dedup of equal weights) are replaced by initializers: onnxruntime's quantizers need every
    Conv weight to be an initializer ("Expected onnx::Conv_... to be an initializer")."""
    import onnx

    model = onnx.load(str(src))
    inits = {i.name: i for i in model.graph.initializer}
    keep = []
    for node in model.graph.node:
        if node.op_type == "Identity" and node.input[0] in inits:
            t = onnx.TensorProto()
            t.CopyFrom(inits[node.input[0]])
            t.name = node.output[0]
            model.graph.initializer.append(t)
        else:
            keep.append(node)
    del model.graph.node[:]
    model.graph.node.extend(keep)
    onnx.save(model, str(dst))
    return Path(dst)


@contextlib.contextmanager
def quiet_quantizer() -> Iterator[None]:
    """No "consider pre-processing" warnings from onnxruntime's quantizer (root logger)."""
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


class _FeedReader:
    """onnxruntime's ``CalibrationDataReader`` protocol over a list of input feeds."""

    def __init__(self, feeds: Iterable[dict[str, np.ndarray]]) -> None:
        self._feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)


# Activation-range estimators of the static int8 calibration (onnxruntime's names).
CALIBRATION_METHODS = ("minmax", "entropy", "percentile")


def quantize_int8(
    src: str | Path,
    dst: str | Path,
    feeds: Sequence[dict[str, np.ndarray]],
    method: str = "minmax",
) -> Path:
    """Statically quantize the fp32 graph ``src`` to int8 into ``dst`` (written whole or not
    at all): every Conv in QDQ form, weights int8 per output channel, activations uint8 with
    ranges measured by running ``feeds`` (the graph's inputs, one dict per calibration frame)
    through the fp32 graph. onnxruntime runs the QDQ graph with int8 kernels and OpenVINO
    compiles it to int8 (``onnxruntime-int8``, ``openvino-int8``).

    Args:
        method: the range estimator, one of :data:`CALIBRATION_METHODS`.
    """
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    methods = {
        "minmax": CalibrationMethod.MinMax,
        "entropy": CalibrationMethod.Entropy,
        "percentile": CalibrationMethod.Percentile,
    }
    if method not in methods:
        raise ValueError(
            f"calibration method {method!r}; expected one of {', '.join(CALIBRATION_METHODS)}"
        )
    if not feeds:
        raise ValueError(f"quantize_int8: no calibration frames for {src}")
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    stem = f".{dst.name}.{os.getpid()}"
    clean = dst.with_name(f"{stem}.clean.onnx")
    tmp = dst.with_name(f"{stem}.tmp.onnx")
    try:
        clean_identity_initializers(src, clean)
        with quiet_quantizer():
            quantize_static(
                str(clean),
                str(tmp),
                _FeedReader(feeds),
                quant_format=QuantFormat.QDQ,
                # Conv is ~all the refiner's arithmetic; quantizing the grid_sample warps,
                # norms and the cosine cost as well would cost accuracy for little time.
                op_types_to_quantize=["Conv"],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=methods[method],
            )
        os.replace(tmp, dst)
    finally:
        for leftover in (clean, tmp, *dst.parent.glob(f"{stem}*")):
            leftover.unlink(missing_ok=True)
    return dst


# vimd-infer's exported-graph runtimes: the session of each.
GRAPH_RUNTIMES: dict[str, Any] = {
    "onnxruntime": lambda path, threads: onnx_session(path, threads),
    "onnxruntime-int8": lambda path, threads: onnx_session(path, threads),
    "openvino": lambda path, threads: OpenVinoSession(path, threads, "f32"),
    "openvino-bf16": lambda path, threads: OpenVinoSession(path, threads, "bf16"),
    "openvino-int8": lambda path, threads: OpenVinoSession(path, threads, "f32"),
}
# The graph runtimes that run the statically quantized graph (:func:`quantize_int8`); they need
# calibration frames (:func:`calibration_inputs`).
INT8_RUNTIMES = ("onnxruntime-int8", "openvino-int8")
# Where a trained refiner can run: eager torch (fp32 or under bf16 autocast) or one of the
# graph runtimes.
RUNTIMES = ("torch", "torch-bf16", *GRAPH_RUNTIMES)


def calibration_inputs(
    module: nn.Module, dataset: Any, frames: int, device: torch.device | str = "cpu"
) -> list[dict[str, torch.Tensor]]:
    """The refiner's inputs for ``frames`` frames of ``dataset`` spread evenly over it (the
    calibration frames of an int8 graph), computed as inference computes them
    (``DepthModule.refiner_inputs``: the backbone, GA and scaffold of each frame).

    Args:
        module: the ``DepthModule``.
        dataset: a ``vimd.data.MultiViewDataset`` (a sample per index).
        frames: how many (all of them when the dataset has fewer).
        device: where the module runs.

    Returns:
        one dict per frame of ``(1, ...)`` CPU float32 tensors keyed by the refiner's input
        names (``None`` inputs dropped).
    """
    from vimd.data.sample import collate_samples
    from vimd.workflow.runtime import to_device

    if frames < 1:
        raise ValueError(f"calibration frames must be >= 1, got {frames}")
    n = len(dataset)
    if n == 0:
        raise ValueError("calibration: the dataset has no frames")
    picks = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(frames, n))})
    out = []
    with torch.no_grad():
        for i in picks:
            batch = to_device(collate_samples([dataset[i]]), torch.device(device))
            _, _, inputs = module.refiner_inputs(batch)
            out.append({k: v.detach().float().cpu() for k, v in inputs.items() if v is not None})
    return out


class AutocastRefiner(nn.Module):
    """A refiner run eagerly under ``torch.autocast`` bfloat16, its outputs returned in
    float32 (``vimd-infer --runtime torch-bf16``, ``eval.runtime=torch-bf16``): what bf16
    inference costs in accuracy, on any CPU (emulated where the CPU lacks bf16 kernels) and on
    GPUs.

    Args:
        net: the PyTorch refiner (``DepthModule.net``).
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net.eval()
        self.method_name = getattr(net, "method_name", "vimd")

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """The refiner's signature (``vimd.models.prediction``); every output tensor of the
        returned ``DepthPrediction`` is float32."""
        from dataclasses import fields

        device = next(self.net.parameters()).device.type
        with torch.autocast(device, dtype=torch.bfloat16):
            pred = self.net(*args, **kwargs)
        for f in fields(pred):
            value = getattr(pred, f.name)
            if isinstance(value, list):
                setattr(pred, f.name, [t.float() for t in value])
            elif isinstance(value, tuple):
                setattr(pred, f.name, tuple(t.float() for t in value))
        return pred


def use_runtime(
    module: nn.Module,
    runtime: str,
    cache_dir: str | Path,
    who: str,
    calibration: Sequence[dict[str, torch.Tensor]] | None = None,
    calibration_method: str = "minmax",
) -> None:
    """Run ``module.net`` (a ``DepthModule``'s refiner) in ``runtime`` from now on.

    ``torch`` leaves the module as it is; a graph runtime replaces the net by an
    :class:`OnnxRefiner` around it (exported into ``cache_dir`` on first use), so every caller
    of the module (``vimd-infer``, ``eval.py``) runs the same graph the same way.

    Args:
        module: the ``DepthModule``.
        runtime: a key of :data:`RUNTIMES`.
        cache_dir: folder of the exported graphs.
        who: the option that asked, named in the errors (``--runtime``, ``eval.runtime``).
        calibration: the int8 runtimes' calibration frames (:func:`calibration_inputs`).
        calibration_method: their range estimator (:data:`CALIBRATION_METHODS`).
    """
    if runtime not in RUNTIMES:
        raise ValueError(f"{who}: runtime {runtime!r}; expected one of {', '.join(RUNTIMES)}")
    if runtime == "torch":
        return
    net = getattr(module, "net", None)
    if not isinstance(net, nn.Module) or not any(True for _ in net.parameters()):
        name = getattr(module, "method_name", type(module).__name__)
        raise ValueError(
            f"{who}={runtime} runs the model's network; {name!r} has none to export "
            f"(use {who}=torch)"
        )
    if runtime == "torch-bf16":
        module.net = AutocastRefiner(net)
    else:
        module.net = OnnxRefiner(
            net,
            cache_dir,
            runtime=runtime,
            calibration=calibration,
            calibration_method=calibration_method,
        )


def tensors_digest(feeds: Sequence[dict[str, torch.Tensor]], extra: str = "") -> str:
    """A short SHA-256 of a list of named tensors (and ``extra``): the cache key of an int8
    graph, which depends on its calibration frames as much as on the weights."""
    h = hashlib.sha256(extra.encode())
    for feed in feeds:
        for name in sorted(feed):
            h.update(name.encode())
            h.update(feed[name].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def weights_digest(net: nn.Module) -> str:
    """A short SHA-256 of the net's class, graph inputs and state dict: the cache key that
    keeps an exported graph from being reused for other weights or options."""
    h = hashlib.sha256(f"{type(net).__module__}.{type(net).__qualname__}".encode())
    h.update(repr(input_names(net)).encode())
    for name, t in net.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


class OnnxRefiner(nn.Module):
    """A refiner run from its exported graph by onnxruntime or OpenVINO, called like the
    refiner (``vimd-infer --runtime onnxruntime|openvino|openvino-bf16|...-int8``).

    The graph is exported on first use for each input signature (height, width, references,
    iterations), at batch 1, into ``cache_dir`` as ``refiner-<weights digest>-<H>x<W>-r<R>-
    it<iters>.onnx``, and reused from there by later runs; a batch is run one sample at a
    time, so the last, smaller batch of a sequence needs no second graph. Only the inputs the
    session lists are fed (the exporter drops the ones the graph never reads).

    The int8 runtimes (:data:`INT8_RUNTIMES`) quantize that graph (:func:`quantize_int8`) with
    activation ranges from ``calibration``, cached beside it as ``...-it<iters>.int8-<digest of
    the frames and method>.onnx``.

    Args:
        net: the PyTorch refiner (``DepthModule.net``), kept for the export.
        cache_dir: folder of the exported graphs.
        threads: the runtime's intra-op threads (``None``: torch's count).
        runtime: a key of :data:`GRAPH_RUNTIMES` (``onnxruntime``, ``openvino``,
            ``openvino-bf16``, ``onnxruntime-int8``, ``openvino-int8``).
        calibration: the int8 runtimes' calibration frames, one dict of ``(1, ...)`` refiner
            inputs per frame at the size the refiner will run (:func:`calibration_inputs`).
        calibration_method: the range estimator (:data:`CALIBRATION_METHODS`).
    """

    def __init__(
        self,
        net: nn.Module,
        cache_dir: str | Path,
        threads: int | None = None,
        runtime: str = "onnxruntime",
        calibration: Sequence[dict[str, torch.Tensor]] | None = None,
        calibration_method: str = "minmax",
    ) -> None:
        super().__init__()
        if runtime not in GRAPH_RUNTIMES:
            raise ValueError(
                f"OnnxRefiner: runtime {runtime!r}; expected one of {', '.join(GRAPH_RUNTIMES)}"
            )
        if runtime in INT8_RUNTIMES and not calibration:
            raise ValueError(
                f"OnnxRefiner: runtime {runtime} quantizes the graph and needs calibration "
                "frames (vimd.workflow.export.calibration_inputs)"
            )
        if calibration_method not in CALIBRATION_METHODS:
            raise ValueError(
                f"OnnxRefiner: calibration method {calibration_method!r}; expected one of "
                f"{', '.join(CALIBRATION_METHODS)}"
            )
        self.runtime = runtime
        self.calibration = list(calibration or [])
        self.calibration_method = calibration_method
        self.net = net.eval()
        self.cache_dir = Path(cache_dir)
        self.threads = threads
        self.digest = weights_digest(net)
        self.names = input_names(net)
        self._sessions: dict[tuple[int, int, int, int], Any] = {}
        # Whether the net predicts a log-variance (the graph returns zeros when it does not).
        self.has_log_var: bool | None = getattr(net, "uncertainty", None)

    def graph_path(self, height: int, width: int, refs: int, iters: int) -> Path:
        """Where the graph of one input signature is cached."""
        return self.cache_dir / f"refiner-{self.digest}-{height}x{width}-r{refs}-it{iters}.onnx"

    def session(self, height: int, width: int, refs: int, iters: int) -> Any:
        """The session of one input signature, exporting its graph when it is not cached."""
        key = (height, width, refs, iters)
        if key not in self._sessions:
            path = self.graph_path(*key)
            if not path.is_file():
                tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
                log.info("vimd-infer: exporting the refiner to %s", path)
                try:
                    export_onnx(self.net, tmp, iters, height, width, 1, refs)
                    os.replace(tmp, path)  # a concurrent run sees the whole file or none
                finally:
                    tmp.unlink(missing_ok=True)
            if self.runtime in INT8_RUNTIMES:
                path = self.int8_graph(path, height, width, refs)
            self._sessions[key] = GRAPH_RUNTIMES[self.runtime](path, self.threads)
        return self._sessions[key]

    def int8_graph(self, fp32: Path, height: int, width: int, refs: int) -> Path:
        """The int8 graph of ``fp32`` calibrated on :attr:`calibration` (cached)."""
        for i, f in enumerate(self.calibration):
            h, w = (int(n) for n in f["image"].shape[-2:])
            r = int(f["ref_images"].shape[1])
            if (h, w, r) != (height, width, refs):
                raise ValueError(
                    f"OnnxRefiner: calibration frame {i} is {h}x{w} with {r} references; the "
                    f"refiner runs at {height}x{width} with {refs}: calibrate on frames of the "
                    "size the model is run at"
                )
        digest = tensors_digest(self.calibration, self.calibration_method)
        path = fp32.with_name(f"{fp32.stem}.int8-{digest}.onnx")
        if not path.is_file():
            import onnxruntime as ort

            wanted = {i.name for i in ort.InferenceSession(str(fp32)).get_inputs()}
            feeds = [{k: v.numpy() for k, v in f.items() if k in wanted} for f in self.calibration]
            log.info(
                "quantizing the refiner to int8 (%d calibration frames, %s): %s",
                len(feeds),
                self.calibration_method,
                path,
            )
            quantize_int8(fp32, path, feeds, self.calibration_method)
        return path

    def forward(
        self,
        image: torch.Tensor,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        K: torch.Tensor,
        ref_images: torch.Tensor,
        T_ref_tgt: torch.Tensor,
        iters: int | None = None,
        *,
        scaffold_raw: torch.Tensor | None = None,
        knots: torch.Tensor | None = None,
    ) -> Any:
        """The refiner's signature; returns a ``DepthPrediction`` holding the final prediction
        only (the graph returns no intermediate iterations)."""
        from vimd.models.prediction import DepthPrediction

        iters = int(getattr(self.net, "iterations", 0) if iters is None else iters)
        tensors = dict(
            image=image,
            ga_inv=ga_inv,
            scaffold=scaffold,
            K=K,
            ref_images=ref_images,
            T_ref_tgt=T_ref_tgt,
            scaffold_raw=scaffold_raw,
            knots=knots,
        )
        missing = [n for n in self.names if tensors[n] is None]
        if missing:
            raise ValueError(f"OnnxRefiner: the graph needs {missing} (SparseAligner's outputs)")
        if self.has_log_var is None:  # no attribute says: ask the net once
            with torch.no_grad():
                pred = self.net(**{k: v[:1] for k, v in tensors.items() if v is not None})
            self.has_log_var = pred.final_log_var is not None
        h, w = int(image.shape[-2]), int(image.shape[-1])
        sess = self.session(h, w, int(ref_images.shape[1]), iters)
        wanted = [i.name for i in sess.get_inputs()]
        inv_out, var_out = [], []
        for b in range(image.shape[0]):
            feed = {n: tensors[n][b : b + 1].detach().cpu().float().numpy() for n in wanted}
            inv, log_var = sess.run(list(OUTPUT_NAMES), feed)
            inv_out.append(torch.from_numpy(inv))
            var_out.append(torch.from_numpy(log_var))
        inv_t = torch.cat(inv_out).to(image.device)
        var_t = torch.cat(var_out).to(image.device) if self.has_log_var else None
        return DepthPrediction(inv_depth=[inv_t], log_var=None if var_t is None else [var_t])


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``vimd-export``."""
    from vimd.workflow.runtime import load_model

    p = argparse.ArgumentParser(
        prog="vimd-export",
        description="Export a vimd run's refiner to ONNX with fixed iterations and check it "
        "against PyTorch with onnxruntime.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="Lightning .ckpt of a run")
    p.add_argument("--config", type=Path, default=None, help="run config (default: from the run)")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.add_argument("--iters", type=int, default=3, help="refinement iterations baked in")
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--refs", type=int, default=2, help="number of reference images")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")
    args = p.parse_args(argv)
    try:
        module = load_model(args.checkpoint, args.config, args.overrides)
        net = module.net.eval()
        path = export_onnx(
            net, args.out, args.iters, args.height, args.width, args.batch, args.refs, args.opset
        )
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        print(f"vimd-export: {e}", file=sys.stderr)
        return 2
    print(f"vimd-export: wrote {path} ({path.stat().st_size / 1e6:.1f} MB, opset {args.opset})")
    if not args.no_check:
        try:
            errors = check_onnx(
                net, path, args.iters, args.height, args.width, args.batch, args.refs
            )
        except ImportError:
            print("vimd-export: onnxruntime is not installed; skipped the check")
            return 0
        for name, err in errors.items():
            print(f"vimd-export: max abs error onnxruntime vs PyTorch, {name}: {err:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
