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

from vimd.models.ga import GlobalAlignmentModel


class ScaffoldModel(GlobalAlignmentModel):
    """``inv = clamp(ga_inv * scaffold_raw)`` in the common interface (``vimd.models.prediction``).

    Args (as :class:`~vimd.models.ga.GlobalAlignmentModel`):
        min_depth: smallest predicted depth (m); inverse depth is clamped to ``1/min_depth``.
        max_depth: largest predicted depth (m).
        working_hw: optional ``(H, W)`` of the ``inv_depth_lowres`` entry; ``None``: native.
    """

    method_name = "scaffold"

    def base(self, ga_inv: torch.Tensor, scaffold_raw: torch.Tensor | None) -> torch.Tensor:
        """``ga_inv * scaffold_raw``, both ``(B, 1, H, W)``."""
        if scaffold_raw is None:
            raise ValueError("ScaffoldModel needs scaffold_raw (the un-normalised scale map)")
        if scaffold_raw.shape != ga_inv.shape:
            raise ValueError(
                f"ScaffoldModel: scaffold_raw {tuple(scaffold_raw.shape)} and ga_inv "
                f"{tuple(ga_inv.shape)} differ in shape"
            )
        return ga_inv * scaffold_raw
