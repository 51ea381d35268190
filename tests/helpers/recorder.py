"""A Lightning callback for tests: the raw weights after every optimizer step, saved to a file
at the end of training (a config target, so ``train(cfg)`` builds it like any callback)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch


class WeightRecorder(pl.Callback):
    """Saves ``{"steps": [state_dict after step 1, 2, ...]}`` (float tensors only) to ``path``."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)
        self.steps: list[dict[str, torch.Tensor]] = []

    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, *_: Any
    ) -> None:
        state = pl_module.state_dict()
        self.steps.append(
            {k: v.detach().clone() for k, v in state.items() if v.is_floating_point()}
        )

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        torch.save({"steps": self.steps}, self.path)
