"""Scale scaffold: a true Delaunay triangulation, equality with scipy's griddata away from
cocircular ties (and at most 0.5 % differing pixels at the benchmark's densities), degenerate
cases, normalisation and the public call's options."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.interpolate import griddata
from scipy.spatial import ConvexHull

from vimd.ops.delaunay import MAX_SPAN, triangulate
from vimd.ops.scaffold import (
    CONSTANT_SCAFFOLD,
    FILL_VALUE,
    interpolate_linear,
    outlier_knots,
    scaffold_knots,
    scale_scaffold,
)

H, W = 48, 64
# The equality bar with griddata (issue 14): at most this fraction of the pixels may differ by
# more than DIFF_TOL, because the two diagonals of a cocircular quad are both Delaunay.
MAX_DIFF_FRACTION = 0.005
DIFF_TOL = 1e-5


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


def _in_circle(p: np.ndarray, tri: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Exact (int64) in-circle determinants of points ``q (M, 2)`` against the positively
    oriented triangles ``tri (T, 3)``: ``(T, M)``, > 0 strictly inside, 0 on the circle."""
    P = p.astype(np.int64)
    a, b, c = (P[tri[:, k]][:, None, :] - q.astype(np.int64)[None] for k in range(3))
    ap, bp, cp = ((x**2).sum(-1) for x in (a, b, c))
    return (
        a[..., 0] * (b[..., 1] * cp - bp * c[..., 1])
        - a[..., 1] * (b[..., 0] * cp - bp * c[..., 0])
        + ap * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0])
    )


def _assert_delaunay(points: np.ndarray, simplices: np.ndarray) -> None:
    """Every triangle positively oriented, no point strictly inside any circumcircle, every
    point a vertex, and the triangles tile the convex hull (exact integer areas)."""
    P = points.astype(np.int64)
    a, b, c = (P[simplices[:, k]] for k in range(3))
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert (area2 > 0).all()
    assert (_in_circle(points, simplices, points) <= 0).all()
    assert set(np.unique(simplices)) == set(range(len(points)))
    assert area2.sum() == round(2 * ConvexHull(points).volume)


def _tie_triangles(points: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """Indices of the triangles next to an edge whose opposite vertices are cocircular: the
    only places where another valid Delaunay triangulation (Qhull's) may differ."""
    edges: dict[tuple[int, int], tuple[int, int]] = {}
    ties: set[int] = set()
    for t, tri in enumerate(simplices):
        for k in range(3):
            i, j, opp = int(tri[k]), int(tri[(k + 1) % 3]), int(tri[(k + 2) % 3])
            if (j, i) in edges:
                t2, opp2 = edges[(j, i)]
                if _in_circle(points, simplices[[t]], points[[opp2]])[0, 0] == 0:
                    ties.update((t, t2))
            else:
                edges[(i, j)] = (t, opp)
    return np.array(sorted(ties), dtype=np.int64)


def _triangle_mask(points: np.ndarray, simplices: np.ndarray, h: int, w: int) -> np.ndarray:
    """``(h, w)`` bool: pixels inside or on any of the triangles."""
    mask = np.zeros((h, w), dtype=bool)
    for tri in simplices:
        a, b, c = points[tri]
        lo = np.maximum(np.floor(np.minimum(np.minimum(a, b), c)), 0).astype(int)
        hi = np.minimum(np.ceil(np.maximum(np.maximum(a, b), c)), [w - 1, h - 1]).astype(int)
        if (hi < lo).any():
            continue
        v, u = np.mgrid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]

        def side(p: np.ndarray, q: np.ndarray, u=u, v=v) -> np.ndarray:
            return (q[0] - p[0]) * (v - p[1]) - (q[1] - p[1]) * (u - p[0])

        inside = (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0)
        mask[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1] |= inside
    return mask


def _barycentric(
    points: np.ndarray, values: np.ndarray, simplices: np.ndarray, h: int, w: int
) -> np.ndarray:
    """Brute-force linear interpolation on a given triangulation (fill 1.0 outside)."""
    out = np.full((h, w), FILL_VALUE)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    for tri in simplices:
        (x0, y0), (x1, y1), (x2, y2) = points[tri]
        det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        l1 = ((u - x0) * (y2 - y0) - (x2 - x0) * (v - y0)) / det
        l2 = ((x1 - x0) * (v - y0) - (u - x0) * (y1 - y0)) / det
        inside = (l1 >= -1e-12) & (l2 >= -1e-12) & (l1 + l2 <= 1 + 1e-12)
        val = values[tri[0]] + l1 * (values[tri[1]] - values[tri[0]])
        val += l2 * (values[tri[2]] - values[tri[0]])
        out[inside] = val[inside]
    return out


def _check_against_griddata(
    points: np.ndarray, values: np.ndarray, h: int, w: int, ours: np.ndarray
) -> float:
    """``ours`` equals griddata to DIFF_TOL outside the cocircular-tie triangles; returns the
    fraction of pixels differing by more than DIFF_TOL."""
    ref = _griddata(points, values, h, w)
    simplices, _ = triangulate(points)
    differ = np.abs(ours - ref) > DIFF_TOL
    if simplices is not None:
        ties = _tie_triangles(points, simplices)
        differ_outside = differ & ~_triangle_mask(points, simplices[ties], h, w)
    else:
        differ_outside = differ
    assert not differ_outside.any(), f"{differ_outside.sum()} pixels differ away from ties"
    return float(differ.mean())


@pytest.mark.parametrize(
    "n, step, seed",
    [(3, 1, 0), (4, 1, 1), (12, 1, 2), (60, 1, 3), (300, 1, 4), (40, 4, 5), (150, 4, 6)],
)
def test_interpolation_equals_griddata(n: int, step: int, seed: int) -> None:
    """A true Delaunay triangulation, rasterised exactly, equal to griddata except inside
    cocircular polygons (lattices, ``step > 1``, are full of them)."""
    rng = np.random.default_rng(seed)
    points = _random_points(n, H, W, rng, step)
    values = rng.uniform(0.3, 3.0, size=n)
    ours = interpolate_linear(points, values, H, W)
    simplices, path = triangulate(points)
    assert path == "sweep"
    _assert_delaunay(points, simplices)
    np.testing.assert_allclose(ours, _barycentric(points, values, simplices, H, W), atol=1e-9)
    _check_against_griddata(points, values, H, W, ours)
    # Inside and outside the hull both occur (the fill value matters) unless the hull is
    # nearly the whole image.
    assert np.isclose(ours, 1.0).any() or n > 100


def test_triangulation_is_delaunay_on_many_random_and_lattice_sets() -> None:
    """Exact predicates: a valid Delaunay triangulation of every set, random or on lattices
    of steps 2-8 (many cocircular and collinear points), shifted partly off the grid."""
    rng = np.random.default_rng(12)
    for trial in range(60):
        step = int(rng.choice([1, 2, 4, 8]))
        gh, gw = (H - 1) // step + 1, (W - 1) // step + 1
        n = int(rng.integers(3, min(200, gh * gw) + 1))
        points = _random_points(n, H, W, rng, step) - (20 if trial % 3 == 0 else 0)
        simplices, path = triangulate(points)
        if path == "none":  # collinear: Qhull cannot triangulate them either
            assert np.linalg.matrix_rank(points - points[0]) < 2
            continue
        assert path == "sweep"
        _assert_delaunay(points, simplices)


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


def test_cocircular_ties_give_a_valid_triangulation() -> None:
    """Cocircular knots (rectangles of a lattice; the 16 integer points of a circle, with and
    without its centre) with values far from coplanar: both diagonals of a tied polygon are
    Delaunay, so the map may differ from griddata inside the tied polygons only, and equals
    the exact interpolation on the triangulation it chose."""
    v, u = np.mgrid[4:44:9, 3:60:11]
    lattice = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    dv, du = np.mgrid[-8:9, -8:9]
    on_circle = du**2 + dv**2 == 65  # 65 = 1 + 64 = 16 + 49: 16 lattice points
    ring = np.stack([32 + du[on_circle], 22 + dv[on_circle]], axis=1).astype(np.float64)
    assert len(ring) == 16
    for points in (lattice, np.concatenate([ring, [[32.0, 22.0]]]), ring):
        values = np.random.default_rng(len(points)).uniform(0.2, 5.0, size=len(points))
        ours = interpolate_linear(points, values, H, W)
        simplices, _ = triangulate(points)
        _assert_delaunay(points, simplices)
        # The ring with its centre has one triangulation (the fan); the others have ties.
        assert (len(_tie_triangles(points, simplices)) > 0) == (len(points) != 17)
        np.testing.assert_allclose(ours, _barycentric(points, values, simplices, H, W), atol=1e-9)
        _check_against_griddata(points, values, H, W, ours)


def test_knots_outside_the_grid() -> None:
    """Knots may lie outside the output grid (negative or beyond the size); triangles are
    clipped to it."""
    rng = np.random.default_rng(8)
    points = np.stack(
        [rng.integers(-30, W + 30, size=80), rng.integers(-20, H + 20, size=80)], axis=1
    ).astype(np.float64)
    points = np.unique(points, axis=0)
    values = rng.uniform(0.5, 2.0, size=len(points))
    _check_against_griddata(points, values, H, W, interpolate_linear(points, values, H, W))


def test_triangulation_path() -> None:
    """The exact sweep for triangulable knots; Qhull for duplicate knots and knots spanning
    MAX_SPAN pixels or more (beyond the exact int64 range); none for degenerate ones."""
    rng = np.random.default_rng(9)
    points = _random_points(50, H, W, rng)
    simplices, path = triangulate(points)
    assert path == "sweep" and simplices.ndim == 2 and simplices.shape[1] == 3
    duplicated = np.concatenate([points, points[:3]])
    assert triangulate(duplicated)[1] == "qhull"
    wide = np.concatenate([points, [[MAX_SPAN + 10.0, 5.0]]])
    assert triangulate(wide)[1] == "qhull"
    values = rng.uniform(0.5, 2.0, size=len(wide))
    _check_against_griddata(wide, values, H, W, interpolate_linear(wide, values, H, W))
    for pts in ([[3, 4], [10, 20]], [[0, 0], [5, 5], [10, 10]], [[1, 1], [1, 1], [1, 1]]):
        assert triangulate(np.array(pts, dtype=np.float64)) == (None, "none")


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
        ours = interpolate_linear(points, knots, H, W)
        # float32 in/out: the float64 planes rounded once.
        np.testing.assert_allclose(raw[i, 0].numpy(), ours, rtol=1e-6, atol=1e-6)
        _check_against_griddata(points, knots, H, W, raw[i, 0].double().numpy())
        lo, hi = ours.min(), ours.max()
        np.testing.assert_allclose(scaffold01[i, 0].numpy(), (ours - lo) / (hi - lo), atol=1e-5)
        assert scaffold01[i, 0].min() == 0.0 and scaffold01[i, 0].max() == 1.0


def test_scale_scaffold_dtypes_agree() -> None:
    """float64 and float32 (rasterised in place), float16 and bfloat16 (through float64) give
    the same maps to their precision."""
    aligned, sparse, valid = _batch(70, 6)
    ref01, ref_raw = scale_scaffold(aligned, sparse, valid)
    assert ref_raw.dtype == torch.float64
    for dtype, tol in ((torch.float32, 1e-6), (torch.float16, 1e-3), (torch.bfloat16, 1e-2)):
        s01, raw = scale_scaffold(aligned.to(dtype), sparse.to(dtype), valid)
        assert s01.dtype == raw.dtype == dtype
        assert float(s01.min()) >= 0.0 and float(s01.max()) <= 1.0
        # Knot values move with the input's rounding, so compare relative to the map range.
        scale = float(ref_raw.max() - ref_raw.min())
        assert float((raw.double() - ref_raw).abs().max()) <= 4 * tol * max(scale, 1.0)
        if dtype == torch.float32:
            torch.testing.assert_close(s01.double(), ref01, atol=1e-5, rtol=0)


def test_scale_scaffold_options_outliers_and_knot_map() -> None:
    """``outlier_threshold`` drops the knots :func:`outlier_knots` flags before interpolating
    and ``return_knots`` maps every kept knot's ratio at its pixel."""
    aligned, sparse, valid = _batch(120, 7)
    sparse = sparse.clone()
    bad = valid.view(-1).nonzero()[:6, 0]
    sparse.view(-1)[bad] *= 3.0  # gross outliers
    s01, raw, knot_map = scale_scaffold(
        aligned, sparse, valid, outlier_threshold=0.15, outlier_neighbours=8, return_knots=True
    )
    points, rows, cols = scaffold_knots(sparse[0, 0].numpy(), valid[0, 0].numpy())
    ratios = (1.0 / sparse[0, 0].numpy()[rows, cols]) / aligned[0, 0].numpy()[rows, cols]
    keep = ~outlier_knots(points, ratios, 8, 0.15)
    assert 0 < (~keep).sum() < len(keep)
    expected_map = np.zeros((H, W))
    expected_map[rows[keep], cols[keep]] = ratios[keep]
    np.testing.assert_array_equal(knot_map[0, 0].numpy(), expected_map)
    np.testing.assert_allclose(
        raw[0, 0].numpy(), interpolate_linear(points[keep], ratios[keep], H, W), atol=1e-12
    )
    _, plain = scale_scaffold(aligned, sparse, valid)
    assert not torch.allclose(plain, raw)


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
    for bad in (torch.zeros_like(aligned), torch.full_like(aligned, float("nan"))):
        with pytest.raises(ValueError, match="not positive"):
            scale_scaffold(bad, sparse, valid)
        with pytest.raises(ValueError, match="not positive"):
            scale_scaffold(bad.float(), sparse.float(), valid)


@pytest.mark.parametrize("n", [150, 500, 1500])
def test_full_resolution_griddata_bar(n: int) -> None:
    """The benchmark's setting (480x640) against griddata: equal away from ties, and at most
    0.5 % of the pixels differing by more than 1e-5 (issue 14's bar) over four images."""
    rng = np.random.default_rng(11 + n)
    for _ in range(4):
        points = _random_points(n, 480, 640, rng)
        values = rng.uniform(0.5, 2.0, size=n)
        ours = interpolate_linear(points, values, 480, 640)
        assert _check_against_griddata(points, values, 480, 640, ours) <= MAX_DIFF_FRACTION
