"""The ``scaffold`` baseline: GA times the raw scale scaffold (no parameters, nothing to train).

The bar every learned model must clear: the scaffold interpolates the per-point ratios
``sparse_inv / ga_inv`` linearly over the image (1 outside the knots' hull), so
``ga_inv * scaffold_raw`` passes through every kept sparse point and corrects the prior's
local scale between them - with no network at all. Where the prior's error is smooth and the
points are clean it already halves GA's error; where points are wrong it copies their error,
which the aligner's knot outlier test (``model.aligner.outlier_threshold``) removes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.base import DepthPrediction


class ScaffoldModel(nn.Module):
    """``inv = clamp(ga_inv * scaffold_raw)``, the common model interface of ``vimd.models.base``.

    Args:
        min_depth: smallest predicted depth (m); inverse depth is clamped to ``1/min_depth``.
        max_depth: largest predicted depth (m).
        working_hw: optional ``(H, W)`` of the ``inv_depth_lowres`` entry (low-resolution
            supervision/evaluation sees the learned models' size); ``None``: native.
    """

    method_name = "scaffold"

    def __init__(
        self,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        working_hw: tuple[int, int] | list[int] | None = None,
    ) -> None:
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(
                f"ScaffoldModel: need 0 < min_depth ({min_depth}) < max_depth ({max_depth})"
            )
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.working_hw = None if working_hw is None else (int(working_hw[0]), int(working_hw[1]))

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
        """``ga_inv``, ``scaffold_raw (B, 1, H, W)`` -> ``DepthPrediction(inv_depth=[(B,1,H,W)])``.

        The other inputs are accepted for the common signature and ignored.
        """
        if scaffold_raw is None:
            raise ValueError("ScaffoldModel needs scaffold_raw (the un-normalised scale map)")
        if scaffold_raw.shape != ga_inv.shape:
            raise ValueError(
                f"ScaffoldModel: scaffold_raw {tuple(scaffold_raw.shape)} and ga_inv "
                f"{tuple(ga_inv.shape)} differ in shape"
            )
        inv = (ga_inv * scaffold_raw).clamp(1.0 / self.max_depth, 1.0 / self.min_depth)
        low = inv
        if self.working_hw is not None and tuple(inv.shape[-2:]) != self.working_hw:
            low = F.interpolate(inv, size=self.working_hw, mode="area")
        return DepthPrediction(inv_depth=[inv], inv_depth_lowres=[low])
