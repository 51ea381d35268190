"""The ``precomputed`` backbone: relative depth cached on disk by ``vimd-prepare cache-depth``."""

from __future__ import annotations

from typing import Any

import torch

from vimd.models.backbones.base import DepthBackbone


class PrecomputedBackbone(DepthBackbone):
    """Returns the sample's cached prior ``batch["rel_depth"]`` instead of running a network.

    The dataset loads ``relative_depth/<ts>.npy`` (beside ``image/`` or under a cache root)
    into ``rel_depth``; training then never runs the frozen depth network again. It has no
    parameters, so it is never trainable.
    """

    def __init__(self) -> None:
        super().__init__(train_backbone=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Not available: there is no network. Use :meth:`predict` with a batch."""
        raise RuntimeError(
            "the precomputed backbone has no network to run on images; it reads "
            "batch['rel_depth'] in predict(batch). Choose model/backbone=dpt_hybrid or "
            "timm_dpt to compute depth from images"
        )

    def predict(self, batch: dict[str, Any]) -> torch.Tensor:
        """``batch["rel_depth"]`` ``(B, 1, H, W)``, checked against ``batch["image"]``."""
        if "rel_depth" not in batch:
            raise KeyError(
                "model/backbone=precomputed needs batch['rel_depth'], but the dataset gave no "
                "relative depth: run `vimd-prepare cache-depth backbone=dpt_hybrid data=<name>` "
                "to write relative_depth/<ts>.npy, use a dataset that ships relative_depth/, "
                "or pick model/backbone=dpt_hybrid to run the network on the fly"
            )
        rel = batch["rel_depth"]
        if rel.ndim == 3:  # (B, H, W) from a loader that dropped the channel axis
            rel = rel.unsqueeze(1)
        if rel.ndim != 4 or rel.shape[1] != 1:
            raise ValueError(f"batch['rel_depth'] must be (B, 1, H, W), got {tuple(rel.shape)}")
        image = batch.get("image")
        if image is not None and tuple(image.shape[-2:]) != tuple(rel.shape[-2:]):
            raise ValueError(
                f"batch['rel_depth'] is {tuple(rel.shape[-2:])} but batch['image'] is "
                f"{tuple(image.shape[-2:])}; the cache must be written at the image resolution"
            )
        if not torch.isfinite(rel).all():
            raise ValueError("batch['rel_depth'] holds NaN or inf; re-run vimd-prepare cache-depth")
        return rel.float()
