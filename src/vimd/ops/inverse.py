"""Inverse of the 3x3 intrinsics, with the form it takes in an ONNX graph.

ONNX has no matrix inverse: while a graph is exported (``torch.onnx.is_in_onnx_export()``)
the intrinsics are inverted in closed form (:func:`inverse_3x3`), plain arithmetic that every
runtime runs; eagerly LAPACK's ``torch.linalg.inv``.
"""

from __future__ import annotations

import torch


def inverse_3x3(A: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse (adjugate / determinant) of ``(..., 3, 3)`` matrices."""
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


def invert_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """``K^-1`` of ``(..., 3, 3)`` intrinsics (closed form while exporting to ONNX)."""
    if torch.onnx.is_in_onnx_export():
        return inverse_3x3(K)
    return torch.linalg.inv(K)
