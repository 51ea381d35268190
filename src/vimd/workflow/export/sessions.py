"""Sessions of an exported refiner graph: onnxruntime's, and OpenVINO's behind the same
interface (``get_inputs()``, ``run(output_names, feed)``)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vimd.workflow.export.onnx_graph import INPUT_NAMES, OPTIONAL_INPUTS, OUTPUT_NAMES

log = logging.getLogger(__name__)


def graph_damage(path: str | Path) -> str | None:
    """Why the ONNX graph file at ``path`` cannot be run (a truncated or overwritten file: not
    parsed as ONNX, not a valid model, or without the refiner's outputs); ``None`` when it is
    intact. A graph cut inside a field fails to parse; one cut between fields parses to a model
    that the checker or the output names give away."""
    import onnx
    from google.protobuf.message import DecodeError

    try:
        model = onnx.load(str(path))
        onnx.checker.check_model(model)
    except (DecodeError, onnx.checker.ValidationError, ValueError) as err:
        return f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else 'unreadable'}"
    missing = sorted(set(OUTPUT_NAMES) - {o.name for o in model.graph.output})
    return f"the outputs {missing} are missing" if missing else None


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
