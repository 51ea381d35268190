"""The ops the refiner uses that ONNX has no symbol for, and their exportable stand-ins.

:func:`export_onnx <vimd.workflow.export.onnx_graph.export_onnx>` routes ``torch.linalg.inv``
(3x3) and antialiased ``F.interpolate`` through these while it traces the refiner.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F


def inverse_3x3(A: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse (adjugate / determinant) of ``(..., 3, 3)`` matrices.

    ONNX has no matrix inverse; this one exports as plain arithmetic.
    """
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = torch.stack(
        [
            torch.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
            torch.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
            torch.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1),
        ],
        -2,
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return co / det[..., None, None]


@contextlib.contextmanager
def onnx_friendly_inverse() -> Iterator[None]:
    """Route ``torch.linalg.inv`` of 3x3 matrices (the intrinsics in
    ``vimd.ops.geometry.backproject``) through :func:`inverse_3x3` while exporting."""
    original = torch.linalg.inv

    def inv(A: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        if A.shape[-2:] == (3, 3) and not args and not kwargs:
            return inverse_3x3(A)
        return original(A, *args, **kwargs)

    torch.linalg.inv = inv
    try:
        yield
    finally:
        torch.linalg.inv = original


def antialias_matrix(in_size: int, out_size: int, mode: str = "bicubic") -> torch.Tensor:
    """``(out_size, in_size)`` float32 weights of PyTorch's antialiased 1-D resampling.

    ``F.interpolate(x, size, mode, align_corners=False, antialias=True)`` of ``(N, C, H, W)``
    equals ``A_h @ x @ A_w.T`` with these matrices (PIL-style filters: bicubic ``a = -0.5`` or
    triangle, support stretched by the scale when shrinking, rows normalised). The weights are
    computed in float32 the way ATen's CPU kernel computes them, so the two agree to ~1e-6;
    ONNX has no antialiased resize, but a MatMul with constants exports everywhere.
    """
    f32 = np.float32
    if mode == "bicubic":
        interp = 4

        def filt(x: float) -> float:
            x, a = abs(x), -0.5
            if x < 1:
                return ((a + 2) * x - (a + 3)) * x * x + 1
            if x < 2:
                return (((x - 5) * x + 8) * x - 4) * a
            return 0.0

    elif mode == "bilinear":
        interp = 2

        def filt(x: float) -> float:
            x = abs(x)
            return 1.0 - x if x < 1 else 0.0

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


@contextlib.contextmanager
def onnx_friendly_resize() -> Iterator[None]:
    """Route antialiased ``F.interpolate`` (bicubic/bilinear, 4-D; the refiner's
    ``resize`` when an input is larger than its working size) through
    :func:`antialias_matrix` while exporting: ``aten::_upsample_bicubic2d_aa`` has no ONNX
    symbolic."""
    original = F.interpolate

    def interpolate(x: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
        size = kwargs.get("size", args[0] if args else None)
        mode = kwargs.get("mode", args[2] if len(args) > 2 else "nearest")
        if (
            kwargs.get("antialias", False)
            and mode in ("bicubic", "bilinear")
            and x.dim() == 4
            and size is not None
            and kwargs.get("scale_factor") is None
            and not kwargs.get("align_corners", False)
        ):
            out_h, out_w = (int(size), int(size)) if isinstance(size, int) else map(int, size)
            a_h = antialias_matrix(int(x.shape[-2]), out_h, mode).to(x.device, x.dtype)
            a_w = antialias_matrix(int(x.shape[-1]), out_w, mode).to(x.device, x.dtype)
            return torch.matmul(torch.matmul(a_h, x), a_w.transpose(0, 1))
        return original(x, *args, **kwargs)

    F.interpolate = interpolate
    try:
        yield
    finally:
        F.interpolate = original
