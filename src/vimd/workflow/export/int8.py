"""Static int8 quantisation of the refiner's ONNX graph (QDQ Conv, per-channel weights) and the
calibration frames its activation ranges are measured on."""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vimd.data.sample import collate_samples
from vimd.workflow.runtime import to_device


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
