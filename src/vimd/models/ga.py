"""The ``ga`` baseline: global alignment only (no parameters, nothing to train)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.prediction import DepthPrediction


class GlobalAlignmentModel(nn.Module):
    """Return the globally aligned inverse depth itself, clamped to the prediction range.

    Has the common model signature (``vimd.models.prediction``) so GA rows of every table go through
    the same LightningModule, evaluation and export code as the learned models.

    Args:
        min_depth: smallest predicted depth (m); inverse depth is clamped to ``1/min_depth``.
        max_depth: largest predicted depth (m).
        working_hw: optional ``(H, W)`` for the ``inv_depth_lowres`` entry (so low-resolution
            supervision/evaluation sees the same size as the learned models); ``None``: native.
    """

    method_name = "ga"

    def __init__(
        self,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        working_hw: tuple[int, int] | list[int] | None = None,
    ) -> None:
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(
                f"{type(self).__name__}: need 0 < min_depth ({min_depth}) < max_depth ({max_depth})"
            )
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.working_hw = None if working_hw is None else (int(working_hw[0]), int(working_hw[1]))

    def base(self, ga_inv: torch.Tensor, scaffold_raw: torch.Tensor | None) -> torch.Tensor:
        """The prediction before the clamp, ``(B, 1, H, W)``: GA itself."""
        return ga_inv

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
    ) -> DepthPrediction:
        """``ga_inv (B, 1, H, W)`` -> ``DepthPrediction(inv_depth=[clamped ga_inv])``.

        The other inputs are accepted for the common signature and ignored.
        """
        inv = self.base(ga_inv, scaffold_raw).clamp(1.0 / self.max_depth, 1.0 / self.min_depth)
        low = inv
        if self.working_hw is not None and tuple(inv.shape[-2:]) != self.working_hw:
            low = F.interpolate(inv, size=self.working_hw, mode="area")
        return DepthPrediction(inv_depth=[inv], inv_depth_lowres=[low])
