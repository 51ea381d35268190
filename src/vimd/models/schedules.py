"""Learning-rate schedules stepped per optimiser step (``model/scheduler=cosine``).

The epoch-stepped ``StepLR`` of the paper's recipe (``model/scheduler=step``) never decays in a
CPU budget on the large synthetic world: one epoch is 920 batches and a 2,000-step run is about
two epochs. :class:`WarmupCosineLR` decays over the optimiser steps the run will take
(``trainer.max_steps``), so the last checkpoint is taken at a small learning rate instead of at
the full one, where the validation error of long constant-rate runs jumps from one
checkpoint to the next (docs/notes/accuracy_benchmark_2026-12-20.md, section 6).
"""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LRScheduler


class WarmupCosineLR(LRScheduler):
    """Linear warm-up over ``warmup_steps``, then a half cosine from each group's base learning
    rate down to ``final_lr_ratio`` of it at ``total_steps``; constant at that floor after.

    Unlike ``CosineAnnealingLR`` it does not rise again past ``total_steps`` (a run resumed
    with a larger ``trainer.max_steps`` keeps the floor), and its value at step ``t`` is a
    closed form of ``t``, so a resumed run continues exactly where it stopped.

    Args:
        optimizer: the wrapped optimiser (its groups' ``lr`` are the base rates).
        total_steps: optimiser steps of the whole run (``${trainer.max_steps}``), > 0.
        warmup_steps: steps of the linear warm-up from ``base / warmup_steps``, < total_steps.
        final_lr_ratio: the floor as a fraction of the base rate, in [0, 1].
        last_epoch: the index of the last step (``-1``: a new run), as torch's schedulers.
    """

    # Read by DepthModule.configure_optimizers (model.scheduler_interval=null): Lightning steps
    # this schedule after every optimiser step, not every epoch.
    interval = "step"

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        total_steps: int,
        warmup_steps: int = 0,
        final_lr_ratio: float = 0.05,
        last_epoch: int = -1,
    ) -> None:
        if total_steps <= 0:
            raise ValueError(
                f"WarmupCosineLR: total_steps={total_steps}; the cosine schedule decays over "
                "the run's optimiser steps: set trainer.max_steps=N (N > 0) or "
                "model.scheduler.total_steps=N"
            )
        if not 0 <= warmup_steps < total_steps:
            raise ValueError(
                f"WarmupCosineLR: warmup_steps={warmup_steps} must be in [0, total_steps="
                f"{total_steps})"
            )
        if not 0.0 <= final_lr_ratio <= 1.0:
            raise ValueError(f"WarmupCosineLR: final_lr_ratio={final_lr_ratio} must be in [0, 1]")
        self.total_steps = int(total_steps)
        self.warmup_steps = int(warmup_steps)
        self.final_lr_ratio = float(final_lr_ratio)
        super().__init__(optimizer, last_epoch)

    def factor(self, step: int) -> float:
        """The multiplier of the base rate after ``step`` optimiser steps (0 at the start)."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        progress = min(1.0, (step - self.warmup_steps) / (self.total_steps - self.warmup_steps))
        cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.final_lr_ratio + (1.0 - self.final_lr_ratio) * cosine

    def get_lr(self) -> list[float]:  # type: ignore[override]
        """The groups' rates at ``self.last_epoch`` (torch's name for the step index here)."""
        scale = self.factor(self.last_epoch)
        return [base * scale for base in self.base_lrs]
