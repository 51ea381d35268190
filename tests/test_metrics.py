"""Depth metrics against hand-computed values; masks, clamps, empty images, accumulation."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from vimd.ops.metrics import METRIC_KEYS, DepthMetrics, compute_depth_metrics


def _img(rows: list[list[float]]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)[None, None]


# gt 0.2 and 5.0 are excluded (strict range), 6.0 is out of range; pred 0.05 clamps to 0.1.
GT = _img([[1.0, 2.0, 4.0], [0.2, 5.0, 6.0]])
PRED = _img([[1.1, 1.5, 0.05], [9.0, 9.0, 9.0]])


def test_hand_computed_values() -> None:
    m = compute_depth_metrics(PRED, GT)
    # Evaluated pairs (pred, gt): (1.1, 1), (1.5, 2), (0.1, 4); errors 0.1, 0.5, 3.9 m.
    ierr = [1 / 1.1 - 1.0, 1 / 1.5 - 0.5, 1 / 0.1 - 1 / 4]
    expected = {
        "mae": 1000 * (0.1 + 0.5 + 3.9) / 3,  # 1500 mm
        "rmse": 1000 * math.sqrt((0.01 + 0.25 + 15.21) / 3),
        "absrel": (0.1 / 1 + 0.5 / 2 + 3.9 / 4) / 3,
        "imae": 1000 * sum(abs(e) for e in ierr) / 3,
        "irmse": 1000 * math.sqrt(sum(e * e for e in ierr) / 3),
        "iabsrel": (abs(ierr[0]) * 1.0 + abs(ierr[1]) * 2.0 + abs(ierr[2]) * 4.0) / 3,
    }
    assert set(m) == set(METRIC_KEYS)
    for key, value in expected.items():
        assert m[key].shape == (1,)
        assert m[key].item() == pytest.approx(value, rel=1e-12), key
    assert m["mae"].item() == pytest.approx(1500.0)
    assert m["absrel"].item() == pytest.approx(1.325 / 3)


def test_perfect_prediction_is_zero_and_ranges_are_arguments() -> None:
    m = compute_depth_metrics(GT.clone(), GT)
    assert all(m[k].item() == 0.0 for k in METRIC_KEYS)
    # Widening the GT range brings in 0.2, 5.0 and 6.0 (pred 9.0 clamped to 8.0 by default).
    m_wide = compute_depth_metrics(PRED, GT, min_gt=0.1, max_gt=10.0)
    err = [0.1, 0.5, 3.9, 7.8, 3.0, 2.0]
    assert m_wide["mae"].item() == pytest.approx(1000 * sum(err) / 6)
    m_clamp = compute_depth_metrics(PRED, GT, min_gt=0.1, max_gt=10.0, max_pred=9.0)
    err = [0.1, 0.5, 3.9, 8.8, 4.0, 3.0]
    assert m_clamp["mae"].item() == pytest.approx(1000 * sum(err) / 6)


def test_validity_mask_and_infinite_prediction() -> None:
    valid = torch.ones_like(GT, dtype=torch.bool)
    valid[0, 0, 0, 2] = False  # drops the (0.1, 4) pair
    pred = PRED.clone()
    pred[0, 0, 0, 1] = float("inf")  # clamped to 8 m
    m = compute_depth_metrics(pred, GT, valid=valid)
    assert m["mae"].item() == pytest.approx(1000 * (0.1 + 6.0) / 2)
    assert m["imae"].item() == pytest.approx(1000 * (abs(1 / 1.1 - 1) + abs(1 / 8 - 1 / 2)) / 2)


def test_per_image_values_and_empty_image() -> None:
    """Per-image values in a batch; an image without valid GT gives NaN (documented)."""
    gt = torch.cat([GT, torch.zeros_like(GT), GT * 0 + 2.0])
    pred = torch.cat([PRED, PRED, torch.full_like(GT, 2.5)])
    m = compute_depth_metrics(pred, gt)
    assert m["mae"].shape == (3,)
    assert m["mae"][0].item() == pytest.approx(1500.0)
    assert all(math.isnan(m[k][1].item()) for k in METRIC_KEYS)
    assert m["mae"][2].item() == pytest.approx(500.0)
    assert m["absrel"][2].item() == pytest.approx(0.25)
    assert m["imae"][2].item() == pytest.approx(1000 * (1 / 2 - 1 / 2.5))
    assert m["iabsrel"][2].item() == pytest.approx((1 / 2 - 1 / 2.5) * 2)


def test_nan_prediction_raises_but_nan_outside_mask_is_ignored() -> None:
    pred = PRED.clone()
    pred[0, 0, 1, 2] = float("nan")  # gt 6.0: not evaluated
    assert compute_depth_metrics(pred, GT)["mae"].item() == pytest.approx(1500.0)
    pred[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        compute_depth_metrics(pred, GT)
    with pytest.raises(ValueError, match="must"):
        compute_depth_metrics(PRED[..., :2], GT)


@pytest.mark.filterwarnings("ignore:The ``compute`` method of metric")
def test_depth_metrics_accumulates_mean_over_images_and_skips_empty() -> None:
    metric = DepthMetrics()
    b1_pred = torch.cat([PRED, torch.full_like(GT, 2.5)])
    b1_gt = torch.cat([GT, torch.full_like(GT, 2.0)])
    metric.update(b1_pred, b1_gt)
    metric.update(PRED, torch.zeros_like(GT))  # no valid GT: excluded and counted
    metric.update(torch.full_like(GT, 1.0), torch.full_like(GT, 1.0))
    out = metric.compute()
    assert out["n_images"].item() == 3 and out["n_empty"].item() == 1
    assert out["mae"].item() == pytest.approx((1500.0 + 500.0 + 0.0) / 3)
    assert out["absrel"].item() == pytest.approx((1.325 / 3 + 0.25 + 0.0) / 3)
    assert all(math.isfinite(out[k].item()) for k in METRIC_KEYS)
    metric.reset()
    with pytest.warns(RuntimeWarning, match="no image"):
        empty = metric.compute()
    assert empty["n_images"].item() == 0 and math.isnan(empty["mae"].item())


def test_depth_metrics_merge_equals_single_process() -> None:
    """What DDP does: states of two ranks reduced with their dist_reduce_fx (sum) give the same
    dataset means as one metric that saw everything."""
    g = torch.Generator().manual_seed(0)
    gt = 0.3 + 4.5 * torch.rand(6, 1, 8, 10, generator=g, dtype=torch.float64)
    pred = gt * (1 + 0.2 * torch.randn(gt.shape, generator=g, dtype=torch.float64))
    single, rank0, rank1 = DepthMetrics(), DepthMetrics(), DepthMetrics()
    single.update(pred, gt)
    rank0.update(pred[:4], gt[:4])
    rank1.update(pred[4:], gt[4:])
    rank0.merge_state(rank1)
    a, b = single.compute(), rank0.compute()
    for key in METRIC_KEYS:
        assert a[key].item() == pytest.approx(b[key].item(), rel=1e-12)
    per_image = compute_depth_metrics(pred, gt)
    assert a["rmse"].item() == pytest.approx(per_image["rmse"].mean().item(), rel=1e-12)
    assert b["n_images"].item() == 6


def _ddp_worker(rank: int, world: int, init_file: str, out_file: str) -> None:
    """One rank: update with its half of the images, compute (torchmetrics syncs the states)."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        gt, pred = _ddp_data()
        metric = DepthMetrics()
        metric.update(pred[rank::world], gt[rank::world])
        out = metric.compute()
        if rank == 0:
            torch.save({k: v.cpu() for k, v in out.items()}, out_file)
    finally:
        dist.destroy_process_group()


def _ddp_data() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    gt = 0.3 + 4.5 * torch.rand(5, 1, 6, 7, generator=g, dtype=torch.float64)
    gt[3] = 0.0  # one image without valid GT, on rank 1
    pred = gt * (1 + 0.3 * torch.rand(gt.shape, generator=g, dtype=torch.float64)) + 0.05
    return gt, pred


@pytest.mark.slow
def test_depth_metrics_real_ddp_two_processes(tmp_path: Path) -> None:
    """Two gloo processes with uneven shards (3 and 2 images, one empty) give the single-process
    means: the sum states are reduced across ranks."""
    import torch.multiprocessing as mp

    out_file = tmp_path / "ddp.pt"
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(out_file)), nprocs=2, join=True)
    ddp = torch.load(out_file, weights_only=True)
    gt, pred = _ddp_data()
    single = DepthMetrics()
    single.update(pred, gt)
    ref = single.compute()
    assert ddp["n_images"].item() == 4 and ddp["n_empty"].item() == 1
    for key in METRIC_KEYS:
        assert ddp[key].item() == pytest.approx(ref[key].item(), rel=1e-12)
