"""Global alignment: exact recovery, clamping, fallbacks, and the robust variants."""

from __future__ import annotations

import pytest
import torch

from vimd.ops.alignment import (
    FIT_AFFINE,
    FIT_IDENTITY,
    FIT_SCALE,
    global_align,
    robust_global_align,
)

H, W = 48, 64


def _scene(
    scales: list[float], shifts: list[float], density: float = 0.05, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Relative inverse depth ``rel``, true metric inverse depth ``s * rel + t`` and sparse
    samples of its depth (noise-free), for one sample per (scale, shift)."""
    g = torch.Generator().manual_seed(seed)
    b = len(scales)
    rel = 0.2 + 1.5 * torch.rand(b, 1, H, W, generator=g, dtype=torch.float64)
    s = torch.tensor(scales, dtype=torch.float64).view(-1, 1, 1, 1)
    t = torch.tensor(shifts, dtype=torch.float64).view(-1, 1, 1, 1)
    inv_true = s * rel + t
    valid = torch.rand(b, 1, H, W, generator=g) < density
    sparse = torch.where(valid, 1.0 / inv_true, torch.zeros_like(inv_true))
    return rel, inv_true, sparse, valid


def test_recovers_known_scale_and_shift_exactly() -> None:
    scales, shifts = [0.7, 1.3, 2.5], [0.05, -0.02, 0.3]
    rel, inv_true, sparse, valid = _scene(scales, shifts)
    aligned, s, t, fit = global_align(rel, sparse, valid)
    assert torch.allclose(s, torch.tensor(scales, dtype=s.dtype), rtol=1e-10)
    assert torch.allclose(t, torch.tensor(shifts, dtype=t.dtype), atol=1e-10)
    assert fit.tolist() == [FIT_AFFINE] * 3
    clamped = inv_true.clamp(1 / 8.0, 1 / 0.1)
    assert torch.allclose(aligned, clamped, atol=1e-10)
    assert aligned.shape == rel.shape and s.shape == t.shape == (3,)


def test_float32_inputs_and_named_outputs() -> None:
    rel, _, sparse, valid = _scene([1.7], [0.1])
    out = global_align(rel.float(), sparse.float(), valid)
    assert out._fields == ("aligned", "scale", "shift", "fit")
    assert out.aligned.dtype == out.scale.dtype == torch.float32
    assert abs(out.scale.item() - 1.7) < 1e-4 and abs(out.shift.item() - 0.1) < 1e-4
    assert out.fit.tolist() == [FIT_AFFINE]


def test_output_is_clamped_and_points_outside_range_ignored() -> None:
    """Points outside (min_depth, max_depth) do not enter the fit; the output is clamped to
    [1/max_depth, 1/min_depth], or to clamp_depth when given."""
    rel, inv_true, sparse, valid = _scene([0.6], [0.0], density=0.2)  # depths 1..8.3 m
    # Corrupt every point deeper than 2 m: with max_depth = 2 they are ignored.
    far = valid & (sparse > 2.0)
    assert far.sum() > 10
    corrupted = torch.where(far, sparse * 1.5, sparse)
    aligned, s, t, _ = global_align(rel, corrupted, valid, min_depth=0.2, max_depth=2.0)
    assert abs(s.item() - 0.6) < 1e-9 and abs(t.item()) < 1e-9
    assert aligned.min() >= 1 / 2.0 - 1e-12 and aligned.max() <= 1 / 0.2 + 1e-12
    assert (aligned == 0.5).any()  # some pixels are deeper than 2 m and were clamped
    aligned2, _, _, _ = global_align(
        rel, corrupted, valid, min_depth=0.2, max_depth=2.0, clamp_depth=(0.1, 8.0)
    )
    inside = (inv_true > 1 / 8.0) & (inv_true < 10.0)
    assert torch.allclose(aligned2[inside], inv_true[inside], atol=1e-9)


def test_fallback_single_point_scale_only() -> None:
    """One point: no affine fit; the scale-only fit puts that point exactly on its depth."""
    rel, _, _, _ = _scene([1.0], [0.0])
    valid = torch.zeros_like(rel, dtype=torch.bool)
    valid[0, 0, 10, 20] = True
    sparse = torch.where(valid, torch.full_like(rel, 2.0), torch.zeros_like(rel))
    aligned, s, t, fit = global_align(rel, sparse, valid)
    assert fit.item() == FIT_SCALE and t.item() == 0.0
    assert abs(s.item() - 0.5 / rel[0, 0, 10, 20].item()) < 1e-12
    assert abs(aligned[0, 0, 10, 20].item() - 0.5) < 1e-12


def test_fallback_singular_system_scale_only() -> None:
    """All points at the same relative depth: scale and shift are not separable."""
    rel = torch.full((1, 1, H, W), 0.8, dtype=torch.float64)
    valid = torch.zeros_like(rel, dtype=torch.bool)
    valid[0, 0, ::7, ::5] = True
    sparse = torch.where(valid, torch.full_like(rel, 1.25), torch.zeros_like(rel))
    aligned, s, t, fit = global_align(rel, sparse, valid)
    assert fit.item() == FIT_SCALE
    assert abs(s.item() - 1.0) < 1e-12 and t.item() == 0.0
    assert torch.allclose(aligned, torch.full_like(rel, 0.8))


def test_fallback_negative_scale() -> None:
    """Points whose inverse depth falls as the relative inverse depth rises (a flipped
    prediction) give a negative affine scale: rejected; the scale-only fit is positive here."""
    rel, _, _, _ = _scene([1.0], [0.0])
    valid = torch.zeros_like(rel, dtype=torch.bool)
    valid[0, 0, 5, 5] = valid[0, 0, 30, 40] = True
    rel[0, 0, 5, 5], rel[0, 0, 30, 40] = 1.0, 2.0
    sparse = torch.zeros_like(rel)
    sparse[0, 0, 5, 5], sparse[0, 0, 30, 40] = 1.0 / 2.0, 1.0 / 1.5  # inverse depths 2, 1.5
    _, s, t, fit = global_align(rel, sparse, valid)
    assert fit.item() == FIT_SCALE and t.item() == 0.0
    assert abs(s.item() - (1.0 * 2.0 + 2.0 * 1.5) / (1.0 + 4.0)) < 1e-12


def test_fallback_identity_without_points() -> None:
    """No valid point (or only points outside the range): identity, then the clamp."""
    rel, _, sparse, valid = _scene([1.0, 1.0], [0.0, 0.0])
    valid[0] = False
    sparse[1] = torch.where(valid[1], torch.full_like(sparse[1], 20.0), sparse[1])  # > max
    aligned, s, t, fit = global_align(rel, sparse, valid)
    assert fit.tolist() == [FIT_IDENTITY, FIT_IDENTITY]
    assert s.tolist() == [1.0, 1.0] and t.tolist() == [0.0, 0.0]
    assert torch.allclose(aligned, rel.clamp(1 / 8.0, 10.0))


def test_mixed_batch_fits_are_independent() -> None:
    rel, _, sparse, valid = _scene([2.0, 0.5], [0.1, 0.0])
    valid[1] = False
    _, s, t, fit = global_align(rel, sparse, valid)
    assert fit.tolist() == [FIT_AFFINE, FIT_IDENTITY]
    assert abs(s[0].item() - 2.0) < 1e-10 and abs(t[0].item() - 0.1) < 1e-10


def test_bad_inputs_raise_clear_errors() -> None:
    rel, _, sparse, valid = _scene([1.0], [0.0])
    with pytest.raises(ValueError, match="sparse_depth has shape"):
        global_align(rel, sparse[..., :10], valid)
    bad = rel.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        global_align(bad, sparse, valid)
    with pytest.raises(ValueError, match="method must be"):
        robust_global_align(rel, sparse, valid, method="lmeds")  # type: ignore[arg-type]


def _with_outliers(
    sparse: torch.Tensor, valid: torch.Tensor, seed: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """0.5 % multiplicative noise on every point and 20 % of them replaced by gross outliers
    (depths uniform in 0.3..4.3 m, unrelated to the scene)."""
    g = torch.Generator().manual_seed(seed)
    noisy = sparse * (1.0 + 0.005 * torch.randn(sparse.shape, generator=g, dtype=sparse.dtype))
    rank = torch.rand(sparse.shape, generator=g, dtype=sparse.dtype)
    out = valid & (rank < 0.2)
    gross = 0.3 + 4.0 * torch.rand(sparse.shape, generator=g, dtype=sparse.dtype)
    return torch.where(out, gross, noisy), out


@pytest.mark.parametrize("method", ["huber", "ransac"])
def test_robust_variant_survives_20_percent_outliers(method: str) -> None:
    scales, shifts = [0.7, 1.3, 2.0], [0.05, -0.02, 0.1]
    rel, inv_true, sparse, valid = _scene(scales, shifts, density=0.1)
    corrupted, out = _with_outliers(sparse, valid)
    frac = (out.sum() / valid.sum()).item()
    assert 0.17 < frac < 0.23
    s_true = torch.tensor(scales, dtype=torch.float64)
    # Plain least squares is visibly wrong on these points: the test has teeth.
    _, s_ls, _, _ = global_align(rel, corrupted, valid)
    assert ((s_ls - s_true).abs() / s_true).max() > 0.05
    aligned, s, t, fit = robust_global_align(rel, corrupted, valid, method=method)
    assert fit.tolist() == [FIT_AFFINE] * 3
    assert ((s - s_true).abs() / s_true).max() < 0.01
    rel_err = ((aligned - inv_true).abs() / inv_true).mean(dim=(1, 2, 3))
    assert rel_err.max() < 0.01


def test_robust_variant_is_exact_without_outliers_and_reproducible() -> None:
    rel, _, sparse, valid = _scene([1.1], [0.2])
    for method in ("huber", "ransac"):
        _, s, t, _ = robust_global_align(rel, sparse, valid, method=method)
        assert abs(s.item() - 1.1) < 1e-8 and abs(t.item() - 0.2) < 1e-8
    corrupted, _ = _with_outliers(sparse, valid, seed=3)
    a = robust_global_align(rel, corrupted, valid, method="ransac", seed=7)
    b = robust_global_align(rel, corrupted, valid, method="ransac", seed=7)
    assert torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])


def test_robust_variant_keeps_fallbacks() -> None:
    rel, _, sparse, valid = _scene([1.0, 1.0], [0.0, 0.0])
    valid[0] = False
    for method in ("huber", "ransac"):
        _, _, _, fit = robust_global_align(rel, sparse, valid, method=method)
        assert fit.tolist() == [FIT_IDENTITY, FIT_AFFINE]
