"""Depth losses against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from vimd.models.losses import DepthLoss, downsample_gt, pixel_loss, sequence_weights
from vimd.models.prediction import DepthPrediction


def gt_2x2() -> tuple[torch.Tensor, torch.Tensor]:
    """GT depths 1, 2, 4 m and one out-of-range 6 m pixel."""
    gt = torch.tensor([[1.0, 2.0], [4.0, 6.0]]).view(1, 1, 2, 2)
    return gt, torch.ones_like(gt, dtype=torch.bool)


def test_sequence_weights() -> None:
    w = sequence_weights(3, 0.85)
    s = 1 + 0.85 + 0.85**2
    assert w == pytest.approx([0.85**2 / s, 0.85 / s, 1 / s])
    assert sequence_weights(1, 0.85) == [1.0]


def test_l1_masked_mean_on_depth() -> None:
    gt, valid = gt_2x2()
    pred_depth = torch.tensor([[1.5, 2.0], [3.0, 1.0]]).view(1, 1, 2, 2)
    out = DepthLoss(kind="l1")(DepthPrediction([1.0 / pred_depth]), gt, valid)
    # 6 m is outside [0.1, 5]: mean of |0.5|, 0, |1| over 3 pixels
    assert out.total.item() == pytest.approx(1.5 / 3, rel=1e-6)


def test_l1_in_inverse_and_log_space() -> None:
    """``space``: the same predictions measured as iMAE's pixel error and as log error."""
    gt, valid = gt_2x2()
    pred_depth = torch.tensor([[2.0, 2.0], [2.0, 1.0]]).view(1, 1, 2, 2)
    pred = DepthPrediction([1.0 / pred_depth])
    inverse = DepthLoss(kind="l1", space="inverse")(pred, gt, valid)
    # valid pixels 1, 2, 4 m against 2 m: |1 - 1/2|, 0, |1/4 - 1/2|
    assert inverse.total.item() == pytest.approx((0.5 + 0.25) / 3, rel=1e-6)
    log = DepthLoss(kind="l1", space="log")(pred, gt, valid)
    assert log.total.item() == pytest.approx(2 * math.log(2.0) / 3, rel=1e-6)
    # An exact prediction costs nothing in every space.
    exact = DepthPrediction([1.0 / gt])
    for space in ("depth", "inverse", "log"):
        out = DepthLoss(kind="l1", space=space)(exact, gt, valid)
        assert out.total.item() == pytest.approx(0.0, abs=1e-6)


def test_loss_space_needs_an_l1_kind() -> None:
    with pytest.raises(ValueError, match="space='log' needs an L1 kind"):
        DepthLoss(kind="laplace", space="log")
    with pytest.raises(ValueError, match="space='disparity'"):
        DepthLoss(kind="l1", space="disparity")  # type: ignore[arg-type]


def test_l1_sequence_unmasked_mean_and_gamma() -> None:
    gt, valid = gt_2x2()
    p1 = torch.full_like(gt, 1.0 / 2.0)  # depth 2 everywhere
    p2 = 1.0 / gt.clamp(max=5.0)  # exact on the valid pixels
    pred = DepthPrediction([p1, p2])
    ref = DepthLoss(kind="l1_sequence", gamma=0.5, min_depth=0.2, max_depth=5.0)(pred, gt, valid)
    # p1 errors 1, 0, 2 (sum 3) / all 4 pixels; p2 error 0; weights 0.5/1.5 and 1/1.5
    assert ref.per_prediction[0].item() == pytest.approx(3 / 4)
    assert ref.per_prediction[1].item() == pytest.approx(0.0, abs=1e-6)
    assert ref.total.item() == pytest.approx((0.5 * 0.75) / 1.5)
    masked = DepthLoss(kind="l1", gamma=0.5)(pred, gt, valid)
    assert masked.per_prediction[0].item() == pytest.approx(3 / 3)


def test_laplace_and_gaussian_nll_values() -> None:
    gt, valid = gt_2x2()
    pred_depth = torch.tensor([[1.5, 2.0], [3.0, 1.0]]).view(1, 1, 2, 2)
    lv = torch.tensor([[0.0, math.log(2.0)], [-1.0, 0.0]]).view(1, 1, 2, 2)
    eps = 1e-3
    pred = DepthPrediction([1.0 / pred_depth], log_var=[lv])
    b = torch.exp(lv) + eps
    err = (pred_depth - gt).abs()
    lap = (err / b + torch.log(b))[valid & (gt <= 5)].mean()
    gau = (0.5 * err**2 / b + 0.5 * torch.log(b))[valid & (gt <= 5)].mean()
    assert DepthLoss("laplace", eps=eps)(pred, gt, valid).total.item() == pytest.approx(lap.item())
    assert DepthLoss("gaussian", eps=eps)(pred, gt, valid).total.item() == pytest.approx(gau.item())


def test_laplace_minimum_at_b_equal_abs_error() -> None:
    """d/db (e/b + log b) = 0 at b = e: the NLL teaches the head the expected |error|."""
    err = torch.tensor(0.3)
    bs = torch.linspace(0.05, 1.0, 200)
    values = torch.stack(
        [pixel_loss(err, torch.tensor(0.0), torch.log(b - 1e-6), "laplace", 1e-6) for b in bs]
    )
    assert bs[values.argmin()].item() == pytest.approx(0.3, abs=0.01)


def test_missing_log_var_falls_back_to_l1_or_raises() -> None:
    gt, valid = gt_2x2()
    pred = DepthPrediction([torch.full_like(gt, 0.5)])
    with pytest.warns(UserWarning, match="falling back to L1"):
        out = DepthLoss("laplace")(pred, gt, valid)
    assert out.total.item() == pytest.approx(DepthLoss("l1")(pred, gt, valid).total.item())
    with pytest.raises(ValueError, match="log-variance"):
        DepthLoss("gaussian", missing_log_var="error")(pred, gt, valid)


def test_lowres_supervision_min_pooling() -> None:
    gt = torch.tensor(
        [[1.0, 3.0, 2.0, 2.0], [3.0, 3.0, 0.0, 2.0], [0.0, 0.0, 4.0, 4.0], [0.0, 0.0, 4.0, 9.0]]
    ).view(1, 1, 4, 4)
    valid = gt > 0
    low, low_valid = downsample_gt(gt, valid & (gt <= 5), (2, 2), "min")
    assert low.view(-1).tolist() == [1.0, 2.0, 0.0, 4.0]
    assert low_valid.view(-1).tolist() == [True, True, False, True]
    near, near_valid = downsample_gt(gt, valid, (2, 2), "nearest")
    assert near.view(-1).tolist() == [1.0, 2.0, 0.0, 4.0] and near_valid.sum() == 3
    # the loss uses the low-res list with the pooled GT
    pred_low = 1.0 / torch.tensor([[1.0, 2.0], [1.0, 5.0]]).view(1, 1, 2, 2)
    full = torch.full((1, 1, 4, 4), 0.5)
    pred = DepthPrediction([full], inv_depth_lowres=[pred_low])
    out = DepthLoss("l1", supervision="low")(pred, gt, valid)
    assert out.total.item() == pytest.approx(1.0 / 3)  # errors 0, 0, |5-4| over 3 pixels


def test_no_valid_pixel_gives_zero_not_nan_and_gradients_flow() -> None:
    gt = torch.zeros(1, 1, 3, 3)
    inv = torch.full_like(gt, 0.5, requires_grad=True)
    out = DepthLoss("laplace")(DepthPrediction([inv], log_var=[torch.zeros_like(gt)]), gt, gt > 0)
    assert out.total.item() == 0.0
    gt2, valid2 = gt_2x2()
    inv2 = torch.full_like(gt2, 0.5, requires_grad=True)
    lv = torch.zeros_like(gt2, requires_grad=True)
    DepthLoss("laplace")(DepthPrediction([inv2], log_var=[lv]), gt2, valid2).total.backward()
    assert inv2.grad.abs().sum() > 0 and lv.grad.abs().sum() > 0
    assert inv2.grad[0, 0, 1, 1] == 0  # the out-of-range 6 m pixel is masked


def test_bad_options_and_shape_mismatch() -> None:
    with pytest.raises(ValueError, match="kind"):
        DepthLoss("huber")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="supervision"):
        DepthLoss(supervision="mid")  # type: ignore[arg-type]
    gt, valid = gt_2x2()
    with pytest.raises(ValueError, match="GT is"):
        DepthLoss("l1")(DepthPrediction([torch.ones(1, 1, 3, 3)]), gt, valid)
