"""vimd.ops.uncertainty on cases with known answers: perfect, reversed and random rankings, and
Laplace errors with a right and a wrong predicted scale."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vimd.models.losses import DepthLoss, pixel_loss
from vimd.ops.uncertainty import (
    UncertaintyEvaluator,
    aurg,
    ause,
    coverage,
    interval_half_width,
    plot_calibration,
    plot_sparsification,
    sparsification_curve,
)


def test_perfect_ranking_has_zero_ause_and_matches_oracle() -> None:
    rng = np.random.default_rng(0)
    err = rng.exponential(size=500)
    c = sparsification_curve(err, 3.0 * err + 1.0, num_steps=20)  # monotone in the error
    np.testing.assert_allclose(c["model"], c["oracle"])
    assert ause(c) == pytest.approx(0.0, abs=1e-12)
    assert aurg(c) > 0.0


def test_reversed_ranking_has_the_analytic_ause() -> None:
    # Errors 1..N, uncertainty ranking them backwards. Keeping the n = (1 - f) N smallest errors
    # gives mean (n + 1) / 2; keeping the n largest gives N - (n - 1) / 2. Their gap is f N, so
    # AUSE over fractions 0..0.95 (trapezoid, exact for a line) is N * 0.95^2 / 2.
    n = 100
    err = np.arange(1, n + 1, dtype=np.float64)
    c = sparsification_curve(err, -err, num_steps=20)
    f = c["fractions"]
    np.testing.assert_allclose(c["oracle"], ((1 - f) * n + 1) / 2)
    np.testing.assert_allclose(c["model"], n - ((1 - f) * n - 1) / 2)
    assert ause(c) == pytest.approx(n * 0.95**2 / 2)
    assert aurg(c) < 0.0  # worse than random


def test_rmse_curve_and_constant_uncertainty_is_random() -> None:
    err = np.array([3.0, 4.0, 0.0, 0.0])
    c = sparsification_curve(err, np.ones(4), num_steps=2, metric="rmse")
    assert c["model"][0] == pytest.approx(np.sqrt(25 / 4))
    # the oracle removes the 4 first, keeping {0, 0}
    assert c["oracle"][1] == pytest.approx(0.0)
    np.testing.assert_allclose(c["random"], c["model"][0])


def test_valid_mask_and_nonfinite_are_ignored() -> None:
    err = torch.tensor([[1.0, 2.0], [float("nan"), 100.0]])
    unc = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    valid = torch.tensor([[True, True], [True, False]])
    c = sparsification_curve(err, unc, valid, num_steps=2)
    assert c["model"][0] == pytest.approx(1.5)


def test_bad_input_raises_clear_errors() -> None:
    with pytest.raises(ValueError, match="no valid pixel"):
        sparsification_curve(np.ones(3), np.ones(3), np.zeros(3, bool))
    with pytest.raises(ValueError, match="elements"):
        sparsification_curve(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="level"):
        interval_half_width(np.ones(2), 1.0)
    with pytest.raises(ValueError, match="scale must be > 0"):
        coverage(np.ones(2), np.array([1.0, 0.0]))


@pytest.mark.parametrize("distribution", ["laplace", "gaussian"])
def test_coverage_of_a_calibrated_scale_matches_the_levels(distribution: str) -> None:
    rng = np.random.default_rng(1)
    scale = rng.uniform(0.05, 0.5, size=200_000)
    sampler = rng.laplace if distribution == "laplace" else rng.normal
    err = sampler(0.0, scale)
    lv, inside, n = coverage(err, scale, distribution=distribution)
    np.testing.assert_allclose(inside / n, lv, atol=0.006)


def test_overconfident_laplace_scale_has_the_analytic_coverage() -> None:
    # Predicted b is half the true one: t_p = -(b/2) ln(1-p), so coverage 1 - (1-p)^(1/2).
    rng = np.random.default_rng(2)
    b = np.full(200_000, 0.2)
    err = rng.laplace(0.0, b)
    lv, inside, n = coverage(err, b / 2)
    np.testing.assert_allclose(inside / n, 1 - np.sqrt(1 - lv), atol=0.006)


def test_evaluator_accumulates_batches_and_plots(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    B, H, W = 3, 16, 20
    gt = 1.0 + 3.0 * torch.rand(B, 1, H, W, generator=g)
    b = 0.05 + 0.3 * torch.rand(B, 1, H, W, generator=g)
    noise = torch.distributions.Laplace(0.0, 1.0).sample((B, 1, H, W)) * b
    pred = gt + noise
    valid = torch.ones(B, 1, H, W, dtype=torch.bool)
    valid[2] = False  # an image with no valid pixel is skipped, not an error
    ev = UncertaintyEvaluator(num_steps=10)
    ev.update(pred[:2], gt[:2], valid[:2], b[:2])
    ev.update(pred[2:], gt[2:], valid[2:], b[2:])
    out = ev.compute()
    assert out["n_images"] == 2 and out["n_pixels"] == 2 * H * W
    # The true scale ranks errors far better than random, and is roughly calibrated.
    assert out["aurg_mae"] > 0.0 and out["ause_mae"] >= 0.0
    assert out["ece"] < 0.08
    # A constant uncertainty ranks no better than chance: its AUSE is larger.
    ev2 = UncertaintyEvaluator(num_steps=10)
    ev2.update(pred[:2], gt[:2], valid[:2], torch.full_like(b[:2], 0.1))
    assert ev2.compute()["ause_mae"] > out["ause_mae"]

    p1 = plot_sparsification(out["curves"], tmp_path / "sparsification.png")
    p2 = plot_calibration(
        out["calibration"]["expected"], out["calibration"]["observed"], tmp_path / "cal.png"
    )
    for p in (p1, p2):
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100


def test_error_scale_matches_the_loss_definition() -> None:
    lv = torch.tensor([0.0, float(np.log(2.0))])
    laplace = DepthLoss(kind="laplace", eps=1e-3)
    torch.testing.assert_close(laplace.error_scale(lv), torch.tensor([1.001, 2.001]))
    gaussian = DepthLoss(kind="gaussian", eps=1e-3)
    torch.testing.assert_close(gaussian.error_scale(lv), torch.tensor([1.001, 2.001]).sqrt())
    # the likelihood the loss minimises uses the same parameter: at |err| = b its gradient in
    # log_var vanishes (d/dlv (err / b + log b) = 0 at b = err)
    lv = torch.tensor([float(np.log(0.5))], requires_grad=True)
    loss = pixel_loss(torch.tensor([1.5]), torch.tensor([1.0]), lv, "laplace", 0.0)
    loss.backward()
    assert abs(float(lv.grad)) < 1e-6


def test_evaluator_without_data_raises() -> None:
    with pytest.raises(ValueError, match="no image"):
        UncertaintyEvaluator().compute()
