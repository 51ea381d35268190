"""The refiner (``model.net``) to ONNX with a fixed number of iterations.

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
(:mod:`vimd.ops.resize`, :mod:`vimd.ops.inverse`), nothing is patched while exporting.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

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
