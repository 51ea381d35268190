"""Image-plane resizing of the refiner's inputs, with the form it takes in an ONNX graph.

Shrinking antialiases (a bicubic or triangle filter stretched by the scale), as PIL does: an
input larger than the working size is low-passed before it is sampled. ONNX has no
antialiased resize (``aten::_upsample_bicubic2d_aa`` has no ONNX symbolic), so while a graph
is exported (``torch.onnx.is_in_onnx_export()``) the same resampling is written as two
matrix products with constant weights (:func:`antialias_matrix`), which every runtime runs.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

ResizeMode = Literal["bicubic", "bilinear", "area"]
RESIZE_MODES: tuple[str, ...] = ("bicubic", "bilinear", "area")


def resize(x: torch.Tensor, size: tuple[int, int], mode: ResizeMode = "bicubic") -> torch.Tensor:
    """Resize ``(N, C, H, W)`` to ``size``; antialiased when shrinking with bicubic/bilinear."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "area":
        return F.interpolate(x, size=size, mode="area")
    shrink = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    if shrink and torch.onnx.is_in_onnx_export():
        return antialiased_matmul(x, size, mode)
    return F.interpolate(x, size=size, mode=mode, align_corners=False, antialias=shrink)


def antialiased_matmul(
    x: torch.Tensor, size: tuple[int, int], mode: Literal["bicubic", "bilinear"]
) -> torch.Tensor:
    """``F.interpolate(x, size, mode, align_corners=False, antialias=True)`` of ``(N, C, H, W)``
    as ``A_h @ x @ A_w.T`` (:func:`antialias_matrix`), the form an ONNX graph can hold."""
    a_h = antialias_matrix(int(x.shape[-2]), int(size[0]), mode).to(x.device, x.dtype)
    a_w = antialias_matrix(int(x.shape[-1]), int(size[1]), mode).to(x.device, x.dtype)
    return torch.matmul(torch.matmul(a_h, x), a_w.transpose(0, 1))


def _bicubic(x: float) -> float:
    x, a = abs(x), -0.5
    if x < 1:
        return ((a + 2) * x - (a + 3)) * x * x + 1
    if x < 2:
        return (((x - 5) * x + 8) * x - 4) * a
    return 0.0


def _triangle(x: float) -> float:
    x = abs(x)
    return 1.0 - x if x < 1 else 0.0


def antialias_matrix(in_size: int, out_size: int, mode: str = "bicubic") -> torch.Tensor:
    """``(out_size, in_size)`` float32 weights of PyTorch's antialiased 1-D resampling.

    ``F.interpolate(x, size, mode, align_corners=False, antialias=True)`` of ``(N, C, H, W)``
    equals ``A_h @ x @ A_w.T`` with these matrices (PIL-style filters: bicubic ``a = -0.5`` or
    triangle, support stretched by the scale when shrinking, rows normalised). The weights are
    computed in float32 the way ATen's CPU kernel computes them, so the two agree to ~1e-6.
    """
    f32 = np.float32
    if mode == "bicubic":
        interp, filt = 4, _bicubic
    elif mode == "bilinear":
        interp, filt = 2, _triangle
    else:
        raise ValueError(f"antialias_matrix: mode {mode!r} (bicubic | bilinear)")
    scale = f32(in_size) / f32(out_size)
    support = f32(interp * 0.5) * scale if scale >= 1 else f32(interp * 0.5)
    invscale = f32(1.0) / scale if scale >= 1 else f32(1.0)
    out = np.zeros((out_size, in_size), np.float32)
    for i in range(out_size):
        center = scale * f32(i + 0.5)
        lo = max(int(center - support + f32(0.5)), 0)
        hi = min(int(center + support + f32(0.5)), in_size)
        w = np.asarray(
            [filt(float(f32((f32(j) - center + f32(0.5)) * invscale))) for j in range(lo, hi)],
            np.float32,
        )
        total = f32(w.sum(dtype=np.float32))
        out[i, lo:hi] = w / total if total else 0.0
    return torch.from_numpy(out)
