"""Depth losses of the paper (Sec. "Loss Function") and the research-code variant.

Every prediction ``i = 1..N`` of a :class:`~vimd.models.prediction.DepthPrediction` (initial, then
each iteration) is converted to depth ``D = 1 / Z_inv`` and compared with the ground truth
``D*`` over the pixels whose GT lies in ``[min_depth, max_depth]`` (paper: 0.1-5 m):

* ``l1``        ``|D - D*|``
* ``laplace``   ``|D - D*| / b + log b`` with ``b = exp(log_var) + eps`` (paper default)
* ``gaussian``  ``0.5 (D - D*)^2 / s2 + 0.5 log s2`` with ``s2 = exp(log_var) + eps``
* ``l1_sequence`` the research code's loss (L-GRU): L1 averaged over ALL pixels, masked-out
  ones counting as zero (``unmasked_mean`` defaults to True for this kind).

``space`` picks what the L1 kinds compare: ``depth`` (the paper's ``|D - D*|``, m), ``inverse``
(``|1/D - 1/D*|``, 1/m: the pixel error of iMAE, so near surfaces weigh ~1/D^2 more than in
depth) or ``log`` (``|log D - log D*|``: relative error, between the two). The likelihood
kinds stay in depth, where their log-variance is read as a depth-error scale.

Per prediction the pixel losses are averaged over the valid pixels of the whole batch (a
masked mean; a batch without a valid pixel gives 0, not NaN). The total is the sequence
average ``sum_i gamma^(N-i) L_i / sum_i gamma^(N-i)`` (gamma = 0.85): the paper's "scales" are
the iterations, as in the code (design point 13).

Supervision:

* ``full`` - the native-resolution predictions (``inv_depth``) against the native GT.
* ``low``  - the working-resolution predictions (``inv_depth_lowres``) against the GT resized to
  that size: ``lowres_gt='min'`` (default) keeps, per low-res pixel, the smallest valid GT depth
  of its footprint (adaptive min-pooling: the nearest surface survives at depth edges and no
  depth is invented by averaging across them); ``'nearest'`` samples the nearest GT pixel.

A model without an uncertainty head (``log_var`` is ``None``) under ``laplace``/``gaussian``
falls back to ``l1`` with a one-time ``UserWarning`` (``missing_log_var='l1'``, so e.g.
``model=sml ablation=full`` composes), or raises (``missing_log_var='error'``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.prediction import DepthPrediction

LossKind = Literal["l1", "laplace", "gaussian", "l1_sequence"]
Supervision = Literal["full", "low"]
ErrorSpace = Literal["depth", "inverse", "log"]
ERROR_SPACES: tuple[str, ...] = get_args(ErrorSpace)
LowresGT = Literal["min", "nearest"]


@dataclass
class LossOutput:
    """``total`` scalar loss; ``per_prediction[i]`` scalar loss of prediction ``i``; ``weights``."""

    total: torch.Tensor
    per_prediction: list[torch.Tensor]
    weights: list[float]


def sequence_weights(n: int, gamma: float) -> list[float]:
    """``gamma^(n-i) / sum_j gamma^(n-j)`` for ``i = 1..n`` (the last prediction weighs most)."""
    if n < 1:
        raise ValueError("sequence_weights: need at least one prediction")
    raw = [gamma ** (n - i) for i in range(1, n + 1)]
    total = sum(raw)
    return [w / total for w in raw]


def downsample_gt(
    gt_depth: torch.Tensor, gt_valid: torch.Tensor, size: tuple[int, int], mode: LowresGT = "min"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize ground truth for low-resolution supervision.

    Args:
        gt_depth: ``(B, 1, H, W)`` metric depth.
        gt_valid: ``(B, 1, H, W)`` bool, where the depth may be used.
        size: ``(h, w)`` target size.
        mode: ``min`` (smallest valid depth per footprint) or ``nearest``.

    Returns:
        ``depth (B, 1, h, w)`` (0 where invalid) and ``valid (B, 1, h, w)`` bool.
    """
    if tuple(gt_depth.shape[-2:]) == tuple(size):
        return gt_depth, gt_valid
    if mode == "min":
        inf = torch.full_like(gt_depth, float("inf"))
        pooled = -F.adaptive_max_pool2d(-torch.where(gt_valid, gt_depth, inf), size)
        valid = torch.isfinite(pooled)
        return torch.where(valid, pooled, torch.zeros_like(pooled)), valid
    if mode == "nearest":
        depth = F.interpolate(gt_depth, size=size, mode="nearest")
        valid = F.interpolate(gt_valid.float(), size=size, mode="nearest") > 0.5
        return depth, valid
    raise ValueError(f"downsample_gt: lowres_gt={mode!r}; expected 'min' or 'nearest'")


def likelihood_parameter(log_var: torch.Tensor, eps: float) -> torch.Tensor:
    """``exp(log_var) + eps``: the Laplace scale ``b`` or the Gaussian variance ``s2`` of the
    losses (the one place this formula lives; ``eps`` bounds ``log b`` from below)."""
    return torch.exp(log_var) + eps


def error_scale(log_var: torch.Tensor, kind: LossKind, eps: float) -> torch.Tensor:
    """The predicted scale of the depth error (m) a model trained with ``kind`` reports:
    ``b`` for Laplace (and the L1 kinds, whose head, if any, is read as Laplace), the standard
    deviation ``sqrt(s2)`` for Gaussian. Same shape as ``log_var``."""
    param = likelihood_parameter(log_var, eps)
    return param.sqrt() if kind == "gaussian" else param


def pixel_loss(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    log_var: torch.Tensor | None,
    kind: LossKind,
    eps: float,
    space: ErrorSpace = "depth",
) -> torch.Tensor:
    """Per-pixel loss ``(B, 1, H, W)`` of depth predictions (see the module docstring).

    ``gt_depth`` must be positive where the loss is used (invalid pixels may hold anything:
    the caller masks them out with ``where``)."""
    if kind in ("l1", "l1_sequence"):
        if space == "inverse":
            return (1.0 / pred_depth - 1.0 / gt_depth.clamp_min(1e-6)).abs()
        if space == "log":
            return (torch.log(pred_depth) - torch.log(gt_depth.clamp_min(1e-6))).abs()
        if space != "depth":
            raise ValueError(f"pixel_loss: space={space!r}; expected one of {ERROR_SPACES}")
    elif space != "depth":
        raise ValueError(
            f"pixel_loss: space={space!r} is defined for the L1 kinds, not {kind!r} (its "
            "log-variance is a depth-error scale)"
        )
    err = (pred_depth - gt_depth).abs()
    if kind in ("l1", "l1_sequence"):
        return err
    if log_var is None:
        raise ValueError(f"pixel_loss: kind={kind!r} needs a log-variance")
    var = likelihood_parameter(log_var, eps)
    if kind == "laplace":
        return err / var + torch.log(var)
    if kind == "gaussian":
        return 0.5 * err.square() / var + 0.5 * torch.log(var)
    raise ValueError(f"unknown loss kind {kind!r}; expected l1, laplace, gaussian or l1_sequence")


class DepthLoss(nn.Module):
    """Sequence-weighted depth loss over all predictions of a model.

    Args:
        kind: ``l1`` | ``laplace`` (paper) | ``gaussian`` | ``l1_sequence`` (research code).
        gamma: sequence weighting factor (paper 0.85).
        supervision: ``full`` (native resolution, paper) or ``low`` (working resolution).
        min_depth: smallest GT depth supervised (m; paper 0.1).
        max_depth: largest GT depth supervised (m; paper 5.0).
        eps: the epsilon of ``b = exp(log_var) + eps``; bounds ``log b`` from below.
        lowres_gt: GT downsampling for ``supervision='low'``: ``min`` or ``nearest``.
        unmasked_mean: divide by all pixels instead of the valid ones (``None``: True only for
            ``l1_sequence``).
        missing_log_var: ``l1`` (fall back with a warning) or ``error`` when a likelihood loss
            gets a prediction without log-variance.
        space: what the L1 kinds compare: ``depth`` (paper), ``inverse`` or ``log`` (module
            docstring).
    """

    def __init__(
        self,
        kind: LossKind = "laplace",
        gamma: float = 0.85,
        supervision: Supervision = "full",
        min_depth: float = 0.1,
        max_depth: float = 5.0,
        eps: float = 1e-3,
        lowres_gt: LowresGT = "min",
        unmasked_mean: bool | None = None,
        missing_log_var: Literal["l1", "error"] = "l1",
        space: ErrorSpace = "depth",
    ) -> None:
        super().__init__()
        if space not in ERROR_SPACES:
            raise ValueError(f"DepthLoss: space={space!r}; expected one of {ERROR_SPACES}")
        if space != "depth" and kind in ("laplace", "gaussian"):
            raise ValueError(
                f"DepthLoss: space={space!r} needs an L1 kind (l1, l1_sequence), not "
                f"kind={kind!r}: the likelihood's log-variance is a depth-error scale"
            )
        if kind not in ("l1", "laplace", "gaussian", "l1_sequence"):
            raise ValueError(
                f"DepthLoss: kind={kind!r}; expected l1, laplace, gaussian or l1_sequence"
            )
        if supervision not in ("full", "low"):
            raise ValueError(f"DepthLoss: supervision={supervision!r}; expected 'full' or 'low'")
        if lowres_gt not in ("min", "nearest"):
            raise ValueError(f"DepthLoss: lowres_gt={lowres_gt!r}; expected 'min' or 'nearest'")
        if missing_log_var not in ("l1", "error"):
            raise ValueError(
                f"DepthLoss: missing_log_var={missing_log_var!r}; expected l1 or error"
            )
        if not 0 < gamma <= 1:
            raise ValueError(f"DepthLoss: gamma={gamma} must be in (0, 1]")
        if not 0 <= min_depth < max_depth:
            raise ValueError(
                f"DepthLoss: need 0 <= min_depth ({min_depth}) < max_depth ({max_depth})"
            )
        self.kind = kind
        self.gamma = gamma
        self.supervision = supervision
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.eps = eps
        self.lowres_gt = lowres_gt
        self.unmasked_mean = kind == "l1_sequence" if unmasked_mean is None else unmasked_mean
        self.missing_log_var = missing_log_var
        self.space = space
        self._warned = False

    def error_scale(self, log_var: torch.Tensor) -> torch.Tensor:
        """The depth-error scale (m) of this loss's log-variance (:func:`error_scale`)."""
        return error_scale(log_var, self.kind, self.eps)

    @property
    def needs_log_var(self) -> bool:
        """Whether this loss uses the model's log-variances."""
        return self.kind in ("laplace", "gaussian")

    def _effective_kind(self, has_log_var: bool) -> LossKind:
        if not self.needs_log_var or has_log_var:
            return self.kind
        msg = (
            f"DepthLoss(kind={self.kind!r}) got a prediction without log-variance (a model "
            "without uncertainty head)"
        )
        if self.missing_log_var == "error":
            raise ValueError(msg + "; set loss.kind=l1 or enable the model's uncertainty head")
        if not self._warned:
            warnings.warn(msg + "; falling back to L1", UserWarning, stacklevel=3)
            self._warned = True
        return "l1"

    def forward(
        self, prediction: DepthPrediction, gt_depth: torch.Tensor, gt_valid: torch.Tensor
    ) -> LossOutput:
        """Loss of all predictions.

        Args:
            prediction: the model output; ``inv_depth`` (full) or ``inv_depth_lowres`` (low),
                each ``(B, 1, h, w)``, with matching ``log_var`` lists when present.
            gt_depth: ``(B, 1, H, W)`` metric GT depth at native resolution.
            gt_valid: ``(B, 1, H, W)`` bool.

        Returns:
            :class:`LossOutput` (``total`` is a scalar tensor).
        """
        if self.supervision == "full":
            invs, log_vars = prediction.inv_depth, prediction.log_var
        else:
            invs, log_vars = prediction.inv_depth_lowres, prediction.log_var_lowres
            if not invs:
                raise ValueError(
                    "DepthLoss(supervision='low'): the prediction has no inv_depth_lowres"
                )
        kind = self._effective_kind(log_vars is not None)
        weights = sequence_weights(len(invs), self.gamma)
        cache: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        valid_full = gt_valid.bool() & torch.isfinite(gt_depth)
        valid_full &= (gt_depth >= self.min_depth) & (gt_depth <= self.max_depth)
        losses = []
        for i, inv in enumerate(invs):
            size = (int(inv.shape[-2]), int(inv.shape[-1]))
            if size not in cache:
                if self.supervision == "full" and size != tuple(gt_depth.shape[-2:]):
                    raise ValueError(
                        f"DepthLoss(supervision='full'): prediction {i} is {size} but the GT is "
                        f"{tuple(gt_depth.shape[-2:])}"
                    )
                cache[size] = downsample_gt(gt_depth, valid_full, size, self.lowres_gt)
            gt, valid = cache[size]
            pred_depth = 1.0 / inv.clamp_min(1e-6)
            log_var = None if log_vars is None else log_vars[i]
            per_pixel = pixel_loss(pred_depth, gt, log_var, kind, self.eps, self.space)
            mask = valid.to(per_pixel.dtype)
            denom = mask.numel() if self.unmasked_mean else mask.sum().clamp_min(1.0)
            # where() rather than multiply: a non-finite loss at an invalid pixel stays out.
            losses.append(torch.where(valid, per_pixel, torch.zeros_like(per_pixel)).sum() / denom)
        total = sum(w * l for w, l in zip(weights, losses, strict=True))
        return LossOutput(total=total, per_prediction=losses, weights=weights)
