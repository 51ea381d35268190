"""Depth metrics of the paper's protocol (VI-Depth's evaluation, docs/datasets.md §1).

Per image, over the pixels where the ground truth is valid (``min_gt < gt < max_gt``, strict,
and the optional validity mask) and with the prediction clamped to ``[min_pred, max_pred]``:

=========  =========================================  =======
key        definition                                 unit
=========  =========================================  =======
mae        mean |d - g|                               mm
rmse       sqrt(mean (d - g)^2)                       mm
absrel     mean |d - g| / g                           --
imae       mean |1/d - 1/g|                           1/km
irmse      sqrt(mean (1/d - 1/g)^2)                   1/km
iabsrel    mean |1/d - 1/g| / (1/g)                   --
=========  =========================================  =======

The dataset figure is the mean of the per-image values over images.

Images without a single valid ground-truth pixel have no defined metric: their per-image values
are NaN (documented, and the only source of NaN: a NaN prediction at a valid pixel raises).
:class:`DepthMetrics` excludes such images from the means and counts them in ``n_empty``.
"""

from __future__ import annotations

import warnings

import torch
from torchmetrics import Metric

from vimd.results import METRIC_KEYS


def metric_mask(
    gt_depth: torch.Tensor,
    min_gt: float = 0.2,
    max_gt: float = 5.0,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Evaluation mask ``(B, 1, H, W)`` bool: ``min_gt < gt < max_gt`` (finite) and ``valid``."""
    mask = torch.isfinite(gt_depth) & (gt_depth > min_gt) & (gt_depth < max_gt)
    if valid is not None:
        mask &= valid.bool()
    return mask


def compute_depth_metrics(
    pred_depth: torch.Tensor,
    gt_depth: torch.Tensor,
    min_gt: float = 0.2,
    max_gt: float = 5.0,
    min_pred: float = 0.1,
    max_pred: float = 8.0,
    valid: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Per-image depth metrics (see the module docstring for definitions and units).

    Args:
        pred_depth: ``(B, 1, H, W)`` predicted metric depth (m); ``+inf`` is clamped to
            ``max_pred``, NaN at an evaluated pixel raises ``ValueError``.
        gt_depth: ``(B, 1, H, W)`` ground-truth depth (m), invalid pixels outside the range.
        min_gt, max_gt: strict ground-truth validity range (m).
        min_pred, max_pred: prediction clamp (m).
        valid: optional ``(B, 1, H, W)`` bool ground-truth validity (``gt_valid``), AND-ed in.

    Returns:
        Dict ``mae, rmse, absrel, imae, irmse, iabsrel`` of ``(B,)`` float64 tensors; NaN for
        images without a valid pixel. Computed without gradients.
    """
    if pred_depth.shape != gt_depth.shape or pred_depth.ndim != 4:
        raise ValueError(
            f"pred_depth {tuple(pred_depth.shape)} and gt_depth {tuple(gt_depth.shape)} must "
            "both be (B, 1, H, W)"
        )
    if valid is not None and valid.shape != gt_depth.shape:
        raise ValueError(f"valid has shape {tuple(valid.shape)}, expected {tuple(gt_depth.shape)}")
    if not 0 < min_pred < max_pred:
        raise ValueError(f"need 0 < min_pred < max_pred, got {min_pred}, {max_pred}")
    with torch.no_grad():
        bsz = pred_depth.shape[0]
        mask = metric_mask(gt_depth, min_gt, max_gt, valid).reshape(bsz, -1)
        pred = pred_depth.detach().double().reshape(bsz, -1)
        gt = gt_depth.detach().double().reshape(bsz, -1)
        bad = torch.isnan(pred) & mask
        if bad.any():
            raise ValueError(
                f"pred_depth has {int(bad.sum())} NaN values at evaluated pixels "
                f"(samples {sorted(set(torch.nonzero(bad)[:, 0].tolist()))})"
            )
        pred = pred.clamp(min_pred, max_pred)
        # Neutral values off the mask keep every expression finite; the mask zeroes them.
        gt = torch.where(mask, gt, torch.ones_like(gt))
        pred = torch.where(mask, pred, torch.ones_like(pred))
        m = mask.double()
        count = m.sum(dim=1)
        denom = torch.where(count > 0, count, torch.full_like(count, float("nan")))
        err = (pred - gt).abs()
        ierr = (1.0 / pred - 1.0 / gt).abs()
        out = {
            "mae": 1000.0 * (err * m).sum(dim=1) / denom,
            "rmse": 1000.0 * torch.sqrt((err.square() * m).sum(dim=1) / denom),
            "absrel": (err / gt * m).sum(dim=1) / denom,
            "imae": 1000.0 * (ierr * m).sum(dim=1) / denom,
            "irmse": 1000.0 * torch.sqrt((ierr.square() * m).sum(dim=1) / denom),
            "iabsrel": (ierr * gt * m).sum(dim=1) / denom,
        }
    return out


class DepthMetrics(Metric):
    """Dataset-level depth metrics: the mean over images of :func:`compute_depth_metrics`.

    States are sums of per-image values and image counts (``dist_reduce_fx="sum"``), so the
    metric is exact under DDP. Images without valid ground truth are excluded from the means and
    counted in ``n_empty``.

    ``compute()`` returns ``{key: mean for key in METRIC_KEYS}`` plus ``n_images`` (images that
    entered the means) and ``n_empty``; with no image at all the means are NaN and a warning is
    issued.
    """

    full_state_update = False
    is_differentiable = False
    higher_is_better = False

    def __init__(
        self,
        min_gt: float = 0.2,
        max_gt: float = 5.0,
        min_pred: float = 0.1,
        max_pred: float = 8.0,
        **kwargs: object,
    ) -> None:
        super().__init__(**kwargs)
        self.min_gt, self.max_gt = min_gt, max_gt
        self.min_pred, self.max_pred = min_pred, max_pred
        for key in METRIC_KEYS:
            self.add_state(
                f"sum_{key}", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum"
            )
        self.add_state("n_images", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("n_empty", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        pred_depth: torch.Tensor,
        gt_depth: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> None:
        """Add a batch: ``pred_depth``, ``gt_depth``, optional ``valid``, all ``(B, 1, H, W)``."""
        values = compute_depth_metrics(
            pred_depth,
            gt_depth,
            self.min_gt,
            self.max_gt,
            self.min_pred,
            self.max_pred,
            valid,
        )
        has_gt = ~torch.isnan(values["mae"])
        for key in METRIC_KEYS:
            state = getattr(self, f"sum_{key}")
            setattr(self, f"sum_{key}", state + values[key][has_gt].sum().to(state.dtype))
        self.n_images += has_gt.sum()
        self.n_empty += (~has_gt).sum()

    def compute(self) -> dict[str, torch.Tensor]:
        """Means over images, plus ``n_images`` and ``n_empty``."""
        n = self.n_images
        if int(n) == 0:
            warnings.warn(
                "DepthMetrics.compute: no image with valid ground truth was added; metrics are NaN",
                RuntimeWarning,
                stacklevel=2,
            )
        denom = n.double() if int(n) > 0 else torch.tensor(float("nan"), dtype=torch.float64)
        out = {key: getattr(self, f"sum_{key}") / denom for key in METRIC_KEYS}
        out["n_images"] = n
        out["n_empty"] = self.n_empty
        return out
