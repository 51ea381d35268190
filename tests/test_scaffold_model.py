"""model=scaffold (GA x raw scale scaffold) and the aligner's knot outlier test, against
independent computations (numpy least squares + scipy griddata)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import griddata
from test_depth_module import build

from vimd.ops.alignment import SparseAligner
from vimd.ops.scaffold import outlier_knots

H, W = 48, 64


def smooth_world(seed: int = 0, n_points: int = 60, outliers: int = 0) -> dict[str, torch.Tensor]:
    """A prior with a smooth, spatially varying scale error and sparse points on the truth."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[:H, :W].astype(np.float64)
    gt = 1.0 + 2.0 * (u / W) + 0.5 * np.sin(v / 9.0)  # 1-3.5 m
    distortion = np.exp(0.3 * np.sin(u / 17.0 + 0.5) * np.cos(v / 13.0))  # +-35 % local scale
    rel = 2.5 * distortion / gt + 0.1
    idx = rng.choice(H * W, size=n_points, replace=False)
    sparse = np.zeros(H * W)
    sparse[idx] = gt.ravel()[idx]
    if outliers:
        bad = idx[:outliers]
        sparse[bad] *= rng.choice([0.5, 1.8], size=outliers)
    sparse = sparse.reshape(H, W)

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).float()[None, None]

    return {"rel": t(rel), "sparse": t(sparse), "valid": t(sparse) > 0, "gt": t(gt)}


def reference_scaffold_prediction(rel: np.ndarray, sparse: np.ndarray) -> np.ndarray:
    """GA by numpy least squares, then GA x griddata(ratios, linear, fill 1): VI-Depth's recipe."""
    rows, cols = np.nonzero((sparse > 0.2) & (sparse < 5.0))
    x, y = rel[rows, cols].astype(np.float64), 1.0 / sparse[rows, cols].astype(np.float64)
    scale, shift = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)[0]
    ga = np.clip(scale * rel + shift, 1 / 8.0, 1 / 0.1)
    ratios = y / ga[rows, cols]
    v, u = np.mgrid[:H, :W]
    raw = griddata(np.stack([cols, rows], 1), ratios, (u, v), method="linear", fill_value=1.0)
    return np.clip(ga * raw, 1 / 8.0, 1 / 0.1)


def batch_of(world: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {
        "image": torch.rand(1, 3, H, W),
        "rel_depth": world["rel"],
        "sparse_depth": world["sparse"],
        "sparse_valid": world["valid"],
        "K": torch.tensor([[[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]]),
        "ref_images": torch.rand(1, 2, 3, H, W),
        "T_ref_tgt": torch.eye(4).repeat(1, 2, 1, 1),
    }


def test_scaffold_model_equals_griddata_reference(cfg_factory) -> None:
    module = build(cfg_factory, ["model=scaffold"])
    assert module.method_name == "scaffold"
    assert not any(p.requires_grad for p in module.parameters())  # nothing to train
    world = smooth_world()
    with torch.no_grad():
        out = module.forward_batch(batch_of(world))
    ours = out.prediction.final_inv_depth[0, 0].double().numpy()
    ref = reference_scaffold_prediction(world["rel"][0, 0].numpy(), world["sparse"][0, 0].numpy())
    np.testing.assert_allclose(ours, ref, rtol=2e-5, atol=1e-6)
    # It passes through the sparse points and beats GA on a smooth prior error.
    gt_inv = 1.0 / world["gt"][0, 0].double().numpy()
    ga = out.ga_inv[0, 0].double().numpy()
    assert np.abs(ours - gt_inv).mean() < 0.5 * np.abs(ga - gt_inv).mean()


def test_outlier_knots_finds_gross_errors_only() -> None:
    rng = np.random.default_rng(1)
    points = rng.integers(0, 200, size=(300, 2)).astype(np.float64)
    # A smooth ratio field (+-30 % across the image) with 2 % noise, and 15 gross outliers.
    values = np.exp(0.3 * np.sin(points[:, 0] / 60.0) + 0.02 * rng.normal(size=300))
    bad = rng.choice(300, size=15, replace=False)
    values[bad] *= rng.choice([0.6, 1.6], size=15)
    flagged = outlier_knots(points, values, neighbours=8, threshold=0.15)
    assert set(np.flatnonzero(flagged)) >= set(bad)
    assert flagged.sum() <= 15 + 3  # at most 1 % of the inliers
    # Too few knots for a neighbourhood: none rejected.
    assert not outlier_knots(points[:5], values[:5]).any()


def test_robust_aligner_removes_outliers_from_the_scaffold() -> None:
    world = smooth_world(seed=2, n_points=120, outliers=8)
    gt_inv = 1.0 / world["gt"]
    plain = SparseAligner("ls")(world["rel"], world["sparse"], world["valid"])
    robust = SparseAligner("huber", outlier_threshold=0.15)(
        world["rel"], world["sparse"], world["valid"]
    )

    def err(a) -> float:
        return float(((a.ga_inv * a.scaffold_raw) - gt_inv).abs().mean())

    assert err(robust) < 0.6 * err(plain)
    assert robust.fit.tolist() == [0]  # an affine fit
    with pytest.raises(ValueError, match="method"):
        SparseAligner("median")
