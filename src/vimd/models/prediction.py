"""What every depth-completion model (``vimd``, ``sml``, ``ga``) takes and returns.

All models share one forward signature so the LightningModule, evaluation, inference and export
treat them alike::

    prediction = model(image, ga_inv, scaffold, K, ref_images, T_ref_tgt, iters=None,
                       scaffold_raw=None, knots=None)

with, at the native resolution ``(H, W)`` of the batch:

* ``image``      ``(B, 3, H, W)`` target RGB in [0, 1]
* ``ga_inv``     ``(B, 1, H, W)`` globally aligned inverse depth (1/m)
* ``scaffold``   ``(B, 1, H, W)`` scale-map scaffold, min-max normalised to [0, 1]
* ``K``          ``(B, 3, 3)``    intrinsics at ``(H, W)``
* ``ref_images`` ``(B, R, 3, H, W)`` reference images
* ``T_ref_tgt``  ``(B, R, 4, 4)`` target-to-reference poses
* ``iters``      refinement iterations at test time (``None``: the model's configured number)
* ``scaffold_raw`` ``(B, 1, H, W)`` the scaffold before normalisation: the interpolated ratios
  ``sparse_inv / ga_inv`` (1 outside the knots' hull). Keyword-only; models that need the
  magnitude of the correction (``scaffold``, the refiner's ``log`` encoding) require it, the
  others ignore it.
* ``knots``      ``(B, 1, H, W)`` the ratio of every knot of the scaffold at its pixel, 0
  elsewhere (keyword-only; used by the refiner's ``knot_inputs``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import torch


@dataclass
class DepthPrediction:
    """Predictions of one forward pass, first (initial) to last (final).

    ``inv_depth[i]`` and ``log_var[i]`` are ``(B, 1, H, W)`` at the native resolution;
    ``*_lowres`` the same at the model's working resolution (for low-resolution supervision).
    ``log_var`` is ``None`` for models without an uncertainty head. ``features`` holds the
    refiner's target ``(B, C, h, w)`` and reference ``(B, R, C, h, w)`` features in training
    (for :class:`vimd.models.correspondence.CorrespondenceLoss`), ``None`` otherwise.
    """

    inv_depth: list[torch.Tensor]
    inv_depth_lowres: list[torch.Tensor] = field(default_factory=list)
    log_var: list[torch.Tensor] | None = None
    log_var_lowres: list[torch.Tensor] | None = None
    features: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def final_inv_depth(self) -> torch.Tensor:
        """``(B, 1, H, W)`` the last prediction."""
        return self.inv_depth[-1]

    @property
    def final_log_var(self) -> torch.Tensor | None:
        """``(B, 1, H, W)`` the last log-variance, if the model has an uncertainty head."""
        return None if self.log_var is None else self.log_var[-1]


@runtime_checkable
class DepthModel(Protocol):
    """What :class:`vimd.models.depth_module.DepthModule` needs of its ``net`` (an ``nn.Module``):
    the common forward signature of this module's docstring and a ``method_name``."""

    method_name: str

    def __call__(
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
    ) -> DepthPrediction: ...
