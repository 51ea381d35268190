"""Where a trained refiner runs (``vimd-infer --runtime``, ``eval.py eval.runtime``): eager
torch, torch under bf16 autocast, or its exported graph in onnxruntime or OpenVINO (fp32, bf16,
int8), exported once per input signature into a cache folder."""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vimd.models.prediction import DepthPrediction
from vimd.workflow.export.int8 import CALIBRATION_METHODS, quantize_int8
from vimd.workflow.export.onnx_graph import OUTPUT_NAMES, export_onnx, input_names
from vimd.workflow.export.sessions import OpenVinoSession, graph_damage, onnx_session

log = logging.getLogger(__name__)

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


def _drop_if_damaged(path: Path) -> None:
    """Delete the cached graph ``path`` when it cannot be run, so that it is built again.

    The cache is vimd's own: a file cut short (a full disk, a killed copy) or overwritten is
    rebuilt with one warning instead of failing inside the runtime.
    """
    if not path.is_file():
        return
    damage = graph_damage(path)
    if damage is not None:
        log.warning("the cached refiner graph %s is damaged (%s): exporting it again", path, damage)
        path.unlink(missing_ok=True)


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
                "frames (vimd.workflow.export.int8.calibration_inputs)"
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
            _drop_if_damaged(path)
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
        _drop_if_damaged(path)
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
