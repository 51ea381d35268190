"""Scale scaffold: equality with scipy's griddata, degenerate cases, normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import griddata

from vimd.scaffold import (
    CONSTANT_SCAFFOLD,
    FILL_VALUE,
    _triangulate,
    interpolate_linear,
    scaffold_knots,
    scale_scaffold,
)

H, W = 48, 64


def _griddata(points: np.ndarray, values: np.ndarray, h: int, w: int) -> np.ndarray:
    """VI-Depth's reference: griddata linear with fill value 1.0 on the pixel grid."""
    v, u = np.mgrid[0:h, 0:w]
    return griddata(points, values, (u, v), method="linear", fill_value=1.0)


def _random_points(n: int, h: int, w: int, rng: np.random.Generator, step: int = 1) -> np.ndarray:
    """``n`` distinct integer pixels; ``step > 1`` puts them on a coarse lattice, which makes
    many cocircular quadruples (Delaunay ties) and collinear hull points."""
    gh, gw = (h - 1) // step + 1, (w - 1) // step + 1
    idx = rng.choice(gh * gw, size=n, replace=False)
    return np.stack([(idx % gw) * step, (idx // gw) * step], axis=1).astype(np.float64)


@pytest.mark.parametrize(
    "n, step, seed",
    [(3, 1, 0), (4, 1, 1), (12, 1, 2), (60, 1, 3), (300, 1, 4), (40, 4, 5), (150, 4, 6)],
)
def test_interpolation_equals_griddata(n: int, step: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = _random_points(n, H, W, rng, step)
    values = rng.uniform(0.3, 3.0, size=n)
    ours = interpolate_linear(points, values, H, W)
    ref = _griddata(points, values, H, W)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-5)
    # Inside and outside the hull both occur (the fill value matters) unless the hull is
    # nearly the whole image.
    assert np.isclose(ref, 1.0).any() or n > 100


def test_equals_griddata_on_hull_edges_and_vertices() -> None:
    """Axis-aligned and diagonal hull edges run through many pixel centres: those pixels are
    inside (griddata's tolerance), the pixels just beyond are outside."""
    points = np.array([[5, 5], [40, 5], [40, 30], [5, 30], [20, 40], [22, 17]], dtype=np.float64)
    values = np.array([2.0, 0.5, 3.0, 1.5, 0.8, 1.2])
    ours = interpolate_linear(points, values, H, W)
    ref = _griddata(points, values, H, W)
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    # Right edge u = 40 and bottom-right diagonal are interpolated, not filled.
    assert ours[17, 40] == pytest.approx(0.5 + (3.0 - 0.5) * 12 / 25)
    assert ours[17, 41] == 1.0
    assert ours[5, 5] == 2.0 and ours[30, 40] == 3.0


def test_cocircular_ties_are_broken_like_griddata() -> None:
    """Cocircular knots (rectangles of a lattice; the 16 integer points of a circle, with and
    without its centre) with values far from coplanar: the diagonals of a tied polygon
    interpolate very differently, so only Qhull's own tie-breaking matches griddata."""
    v, u = np.mgrid[4:44:9, 3:60:11]
    lattice = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    dv, du = np.mgrid[-8:9, -8:9]
    on_circle = du**2 + dv**2 == 65  # 65 = 1 + 64 = 16 + 49: 16 lattice points
    ring = np.stack([32 + du[on_circle], 22 + dv[on_circle]], axis=1).astype(np.float64)
    assert len(ring) == 16
    for points in (lattice, np.concatenate([ring, [[32.0, 22.0]]]), ring):
        values = np.random.default_rng(len(points)).uniform(0.2, 5.0, size=len(points))
        ours = interpolate_linear(points, values, H, W)
        np.testing.assert_allclose(ours, _griddata(points, values, H, W), atol=1e-9)


def test_knots_outside_the_grid() -> None:
    """Knots may lie outside the output grid (negative or beyond the size); triangles are
    clipped to it."""
    rng = np.random.default_rng(8)
    points = np.stack(
        [rng.integers(-30, W + 30, size=80), rng.integers(-20, H + 20, size=80)], axis=1
    ).astype(np.float64)
    points = np.unique(points, axis=0)
    values = rng.uniform(0.5, 2.0, size=len(points))
    np.testing.assert_allclose(
        interpolate_linear(points, values, H, W), _griddata(points, values, H, W), atol=1e-9
    )


def test_triangulation_path() -> None:
    """Qhull (griddata's triangulation) for triangulable knots, none for degenerate ones."""
    rng = np.random.default_rng(9)
    simplices, path = _triangulate(_random_points(50, H, W, rng))
    assert path == "qhull" and simplices.ndim == 2 and simplices.shape[1] == 3
    for pts in ([[3, 4], [10, 20]], [[0, 0], [5, 5], [10, 10]], [[1, 1], [1, 1], [1, 1]]):
        assert _triangulate(np.array(pts, dtype=np.float64)) == (None, "none")


def test_known_plane_is_reproduced() -> None:
    """Knot values from a plane give that plane inside the hull and 1.0 outside."""
    rng = np.random.default_rng(7)
    points = _random_points(30, H, W, rng)
    plane = lambda u, v: 0.5 + 0.01 * u - 0.02 * v  # noqa: E731
    ours = interpolate_linear(points, plane(points[:, 0], points[:, 1]), H, W)
    v, u = np.mgrid[0:H, 0:W]
    inside = ~np.isnan(griddata(points, np.zeros(30), (u, v), method="linear"))
    np.testing.assert_allclose(ours[inside], plane(u, v)[inside], atol=1e-12)
    assert np.all(ours[~inside] == FILL_VALUE)


def test_degenerate_knots_give_fill_value() -> None:
    """Fewer than 3 knots, or collinear knots (no triangle), give the fill value everywhere."""
    for pts in ([[3, 4]], [[3, 4], [10, 20]], [[0, 0], [5, 5], [10, 10], [20, 20]]):
        p = np.array(pts, dtype=np.float64)
        out = interpolate_linear(p, np.linspace(2.0, 3.0, len(p)), H, W)
        assert np.all(out == 1.0)
    with pytest.raises(ValueError, match="integer pixel"):
        interpolate_linear(np.array([[0.5, 0], [5, 0], [0, 5]]), np.ones(3), H, W)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        interpolate_linear(np.zeros((3, 3)), np.ones(3), H, W)


def _batch(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    aligned = 0.2 + torch.rand(1, 1, H, W, generator=g, dtype=torch.float64)
    valid = torch.zeros(1, 1, H, W, dtype=torch.bool)
    idx = torch.randperm(H * W, generator=g)[:n]
    valid.view(-1)[idx] = True
    sparse = torch.where(
        valid, 0.5 + 3 * torch.rand(1, 1, H, W, generator=g, dtype=torch.float64), 0.0
    )
    return aligned, sparse, valid


def test_scale_scaffold_matches_griddata_and_normalises() -> None:
    aligned, sparse, valid = _batch(80, 0)
    a2, s2, v2 = _batch(50, 1)
    aligned, sparse, valid = (torch.cat(x) for x in ((aligned, a2), (sparse, s2), (valid, v2)))
    scaffold01, raw = scale_scaffold(aligned.float(), sparse.float(), valid)
    assert scaffold01.shape == raw.shape == (2, 1, H, W) and raw.dtype == torch.float32
    for i in range(2):
        points, rows, cols = scaffold_knots(sparse[i, 0].numpy(), valid[i, 0].numpy())
        knots = (1.0 / sparse[i, 0].numpy()[rows, cols]) / aligned[i, 0].numpy()[rows, cols]
        ref = _griddata(points, knots, H, W)
        np.testing.assert_allclose(raw[i, 0].numpy(), ref, rtol=1e-5, atol=1e-5)
        lo, hi = ref.min(), ref.max()
        np.testing.assert_allclose(scaffold01[i, 0].numpy(), (ref - lo) / (hi - lo), atol=1e-5)
    assert scaffold01.min() == 0.0 and scaffold01.max() == 1.0


def test_knot_values_are_ratio_of_sparse_to_aligned_inverse_depth() -> None:
    """At a knot the raw scaffold is exactly (1 / sparse) / aligned."""
    aligned, sparse, valid = _batch(40, 2)
    _, raw = scale_scaffold(aligned, sparse, valid)
    expected = (1.0 / sparse[valid]) / aligned[valid]
    assert torch.allclose(raw[valid], expected, atol=1e-12)


def test_knots_outside_depth_range_are_ignored() -> None:
    aligned, sparse, valid = _batch(40, 3)
    far = sparse.clone()
    far[valid] = 20.0  # beyond max_depth = 8 m: no knot is usable
    scaffold01, raw = scale_scaffold(aligned, far, valid)
    assert torch.all(raw == 1.0)


def test_constant_map_and_too_few_points_documented_constant() -> None:
    """Fewer than 3 knots: raw map = fill value everywhere; knots that all have value 1 with a
    hull covering everything also give a constant map; the normalised map is then the
    documented constant instead of a division by zero."""
    aligned, sparse, valid = _batch(2, 4)
    scaffold01, raw = scale_scaffold(aligned, sparse, valid)
    assert torch.all(raw == 1.0) and torch.all(scaffold01 == CONSTANT_SCAFFOLD)
    # Knots at the image corners with value 1: the hull covers the image, the map is 1.
    aligned = torch.full((1, 1, H, W), 0.5, dtype=torch.float64)
    valid = torch.zeros(1, 1, H, W, dtype=torch.bool)
    valid[0, 0, [0, 0, -1, -1], [0, -1, 0, -1]] = True
    sparse = torch.where(valid, torch.full_like(aligned, 2.0), 0.0)
    for dtype in (torch.float64, torch.float32):
        scaffold01, raw = scale_scaffold(aligned.to(dtype), sparse.to(dtype), valid)
        assert torch.allclose(raw, torch.ones_like(raw), atol=1e-12)
        assert torch.all(scaffold01 == CONSTANT_SCAFFOLD) and scaffold01.dtype == dtype


def test_bad_inputs_raise() -> None:
    aligned, sparse, valid = _batch(20, 5)
    with pytest.raises(ValueError, match="valid has shape"):
        scale_scaffold(aligned, sparse, valid[..., :5])
    with pytest.raises(ValueError, match="not positive"):
        scale_scaffold(torch.zeros_like(aligned), sparse, valid)


def test_full_resolution_equals_griddata_1500_points() -> None:
    """The benchmark's setting (480x640, 1500 points) against griddata."""
    rng = np.random.default_rng(11)
    points = _random_points(1500, 480, 640, rng)
    values = rng.uniform(0.5, 2.0, size=1500)
    ours = interpolate_linear(points, values, 480, 640)
    np.testing.assert_allclose(ours, _griddata(points, values, 480, 640), atol=1e-5)
