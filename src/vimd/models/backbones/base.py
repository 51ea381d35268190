"""The depth-backbone interface: image batch -> relative inverse depth at the input resolution."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


class DepthBackbone(nn.Module):
    """A monocular depth network giving affine-invariant (relative) inverse depth.

    Subclasses implement :meth:`forward` and own their preprocessing (resize rule, multiple of
    32, mean/std) and the bicubic resize back to the input size, so callers only ever see
    ``(B, 1, H, W)`` at the resolution they passed in.

    A backbone is frozen unless built with ``train_backbone=True``: its parameters do not
    require gradients, it runs without autograd, and it stays in eval mode even when the
    surrounding LightningModule calls ``.train()`` (dropout/BN statistics of a frozen network
    must not change).
    """

    def __init__(self, train_backbone: bool = False) -> None:
        super().__init__()
        self._trainable = bool(train_backbone)

    @property
    def trainable(self) -> bool:
        """Whether the backbone is fine-tuned (``train_backbone=True``)."""
        return self._trainable

    def freeze_if_needed(self) -> None:
        """Apply the frozen state; subclasses call this at the end of ``__init__``."""
        if not self._trainable:
            self.requires_grad_(False)
            self.train(False)

    def train(self, mode: bool = True) -> DepthBackbone:
        """Like ``nn.Module.train``, but a frozen backbone always stays in eval mode."""
        return super().train(mode and self._trainable)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, 1, H, W)`` relative inverse depth."""
        raise NotImplementedError(f"{type(self).__name__} does not implement forward")

    def predict(self, batch: dict[str, Any]) -> torch.Tensor:
        """Relative inverse depth ``(B, 1, H, W)`` for a collated batch (uses ``batch["image"]``).

        A frozen backbone runs under ``torch.no_grad`` (nothing upstream needs its graph).
        """
        if "image" not in batch:
            raise KeyError(f"{type(self).__name__}.predict needs batch['image']")
        with torch.set_grad_enabled(self._trainable and torch.is_grad_enabled()):
            return self(batch["image"])
