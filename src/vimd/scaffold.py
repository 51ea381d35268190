"""Scale-map scaffold: piecewise-linear interpolation of sparse scale ratios (VI-Depth, sml.md §5).

At every valid sparse pixel the *knot* value is ``sparse_inv / aligned_inv`` (how much the
globally aligned inverse depth must be scaled to hit the metric point there). The dense map is
the linear interpolation of the knots over their Delaunay triangulation, with fill value 1.0
(no correction) outside the knots' convex hull, exactly what VI-Depth computes with
``scipy.interpolate.griddata(method="linear", fill_value=1.0)``; it is then min-max normalised
to ``[0, 1]`` per image.

``griddata`` locates every pixel in the triangulation with a point-location walk, which costs
tens of milliseconds per 480x640 image. Here the triangulation is the same (scipy's
:class:`~scipy.spatial.Delaunay` with griddata's default Qhull options on the same points in the
same order, so even ties between cocircular knots are broken identically), but pixels are
found by *scan-line rasterisation* of the triangles, vectorised in numpy:

1. every triangle is split at its middle vertex into two halves bounded by two straight edges;
   every integer row crossing a half gives one span of columns;
2. a pixel belongs to the triangle that contains its centre nudged by ``(d, d^2)`` for an
   infinitesimal ``d > 0`` (a fill rule: rows ``y_top <= y < y_bottom`` and columns
   ``x_left <= x < x_right``), so the triangles partition the hull's pixels exactly, without
   overlaps at shared edges;
3. along its row, each span's piece of its triangle's plane ``v = a + b x + c y`` (minus the
   fill value) is linear in ``x``; its second differences are four numbers at columns
   ``start, start + 1, stop, stop + 1``. One ``torch.bincount`` sums them over all spans into
   a per-row second-difference image, and two cumulative sums along the rows rebuild the
   piecewise-linear map (the fill value where no span lies); right of a row's last span, the
   rounding left by the cumulative sums is reset to the exact fill value;
4. the fill rule leaves out pixels on right- and bottom-facing hull edges, which griddata counts
   as inside: every lattice point on an outer edge is written with the 1-D interpolation of the
   edge's two end knots (the interpolant's value there).

Knots live on the integer pixel grid (sparse depth maps), so edge crossings of a row are
rationals with denominators below the image height: an integer pixel that is not on an edge
is at least ``1 / H`` away from it, and the tolerance :data:`EDGE_EPS` (1e-7 px) classifies
every pixel exactly like griddata's barycentric test. Knots must therefore be integer pixel
positions (a clear error otherwise).

Degenerate inputs (documented behaviour):

* fewer than 3 knots, or all knots collinear (Qhull cannot triangulate them): the raw map is the
  fill value 1.0 everywhere;
* a (nearly) constant raw map, ``max - min <= CONSTANT_TOL * max(1, |max|)``: the normalised
  map is :data:`CONSTANT_SCAFFOLD` (0.5) everywhere instead of a division by zero.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from scipy.spatial import Delaunay, QhullError

# Tolerance (pixels) for a pixel centre lying on a triangle edge; see the module docstring.
EDGE_EPS = 1e-7
# Value of the normalised scaffold when the raw map is constant (nothing to normalise).
CONSTANT_SCAFFOLD = 0.5
# Relative range below which a raw map counts as constant.
CONSTANT_TOL = 1e-9
# Value outside the knots' convex hull (griddata's fill_value in VI-Depth).
FILL_VALUE = 1.0


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Run the enclosed torch ops on one intra-op thread, then restore the setting.

    The rasteriser's bincount and cumulative sums are memory-bound and gain little from a
    second thread, but OpenMP's spin-waiting makes them 10-20x slower when the cores are shared
    with other processes (measured on the 2-core development machine). With OpenMP the setting
    is per calling thread, so other threads are not affected.
    """
    previous = torch.get_num_threads()
    if previous == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def scaffold_knots(
    sparse_depth: np.ndarray,
    valid: np.ndarray,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Knot positions of one image: valid sparse pixels with ``min_depth < depth < max_depth``.

    Args:
        sparse_depth: ``(H, W)`` sparse metric depth (m), 0 where no point.
        valid: ``(H, W)`` bool validity of the sparse points.
        min_depth, max_depth: open depth interval of usable points (m).

    Returns:
        ``points (N, 2)`` float64 ``(u, v)`` = (column, row), in row-major order (the order of
        ``np.nonzero``; Delaunay ties depend on it), and the integer ``rows (N,)``, ``cols (N,)``.
    """
    depth = np.asarray(sparse_depth)
    # Compare in float64 whatever the map's dtype (the rule global_align applies); NaN and inf
    # fail one of the two strict tests.
    mask = np.greater(depth, np.float64(min_depth))
    mask &= np.less(depth, np.float64(max_depth))
    mask &= np.asarray(valid, dtype=bool)
    rows, cols = np.divmod(np.flatnonzero(mask), depth.shape[1])
    points = np.stack([cols, rows], axis=1).astype(np.float64)
    return points, rows, cols


def interpolate_linear(
    points: np.ndarray,
    values: np.ndarray,
    height: int,
    width: int,
    fill_value: float = FILL_VALUE,
) -> np.ndarray:
    """Linear interpolation of scattered knots over their Delaunay triangulation, on a pixel grid.

    Equals ``scipy.interpolate.griddata(points, values, (u, v), method="linear",
    fill_value=fill_value)`` with ``v, u = np.mgrid[:height, :width]``.

    Args:
        points: ``(N, 2)`` knot positions ``(u, v)``: integer pixel coordinates (sparse depth
            maps live on the pixel grid); they may lie outside the output grid.
        values: ``(N,)`` knot values.
        height, width: output grid size.
        fill_value: value outside the convex hull, and everywhere when the knots cannot be
            triangulated (fewer than 3, or collinear).

    Returns:
        ``(height, width)`` float64 map.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or values.shape != (points.shape[0],):
        raise ValueError(
            f"interpolate_linear needs points (N, 2) and values (N,), got {points.shape} "
            f"and {values.shape}"
        )
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(values))):
        raise ValueError("interpolate_linear got non-finite knot positions or values")
    if not np.array_equal(points, np.round(points)):
        # The exact on-edge test relies on knots at pixel centres (see the module docstring).
        raise ValueError("interpolate_linear needs integer pixel positions (u, v) as knots")
    out_fill = np.full((height, width), fill_value, dtype=np.float64)
    if points.shape[0] < 3:
        return out_fill
    try:
        # Default options: the triangulation LinearNDInterpolator (griddata) builds.
        tri = Delaunay(points)
    except QhullError:  # all knots collinear (or coincident): no triangle exists
        return out_fill
    return _rasterise(points, values, tri, height, width, fill_value)


def _rasterise(
    points: np.ndarray,
    values: np.ndarray,
    tri: Delaunay,
    height: int,
    width: int,
    fill_value: float,
) -> np.ndarray:
    """Scan-line rasterisation of the triangles' planes; see the module docstring.

    Args:
        points: ``(N, 2)`` integer-valued ``(u, v)``; values ``(N,)``; tri: their triangulation.

    Returns:
        ``(height, width)`` float64 map.
    """
    simplices = tri.simplices
    px = points[simplices, 0]  # (T, 3)
    py = points[simplices, 1]
    pv = values[simplices]
    # Plane v = a + b x + c y through the three vertices (Cramer's rule on the edge vectors).
    dx1, dy1, dv1 = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0], pv[:, 1] - pv[:, 0]
    dx2, dy2, dv2 = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0], pv[:, 2] - pv[:, 0]
    det = dx1 * dy2 - dy1 * dx2
    # Zero-area triangles (collinear knots) own no pixel; their edges are fixed up below.
    flat = det == 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        b = (dv1 * dy2 - dv2 * dy1) / det
        c = (dx1 * dv2 - dx2 * dv1) / det
    a = pv[:, 0] - b * px[:, 0] - c * py[:, 0]

    # Sort each triangle's vertices by row: y0 <= y1 <= y2 (integers).
    order = np.argsort(py, axis=1, kind="stable")
    xs = np.take_along_axis(px, order, axis=1)
    ys = np.take_along_axis(py, order, axis=1)
    x0, x1, x2 = xs[:, 0], xs[:, 1], xs[:, 2]
    y0, y1, y2 = ys[:, 0], ys[:, 1], ys[:, 2]
    # A pixel belongs to the triangle containing the pixel centre nudged by (d, d^2), d -> 0+:
    # rows y0 <= y < y1 (lower half, edges 0-2 and 0-1) and y1 <= y < y2 (upper half, edges
    # 0-2 and 1-2), and in a row the columns xl <= x < xr. This partitions the hull exactly.
    first = np.concatenate([y0, y1])
    last = np.concatenate([y1, y2]) - 1.0
    first = np.maximum(first, 0.0)
    last = np.minimum(last, float(height - 1))
    last[np.concatenate([flat, flat])] = -1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        s02 = np.where(y2 > y0, (x2 - x0) / (y2 - y0), 0.0)
        s01 = np.where(y1 > y0, (x1 - x0) / (y1 - y0), 0.0)
        s12 = np.where(y2 > y1, (x2 - x1) / (y2 - y1), 0.0)
    # Each edge as x = p + q * y.
    p02, p01, p12 = x0 - s02 * y0, x0 - s01 * y0, x1 - s12 * y1
    counts = (last - first + 1.0).astype(np.int64)
    nonempty = np.flatnonzero(counts > 0)
    counts = counts[nonempty]
    if counts.size == 0:
        out = np.full((height, width), fill_value, dtype=np.float64)
        _fix_hull_edges(out, points, values, tri, flat)
        return out
    # Per half: first row minus its offset among the spans, its two edges x = p + q y, and its
    # triangle's plane (offset by the fill value); they are expanded to one column per span.
    tri_of_half = nonempty % simplices.shape[0]
    offsets = np.cumsum(counts) - counts
    params = np.stack(
        [
            first[nonempty] - offsets,
            np.concatenate([p02, p02])[nonempty],
            np.concatenate([s02, s02])[nonempty],
            np.concatenate([p01, p12])[nonempty],
            np.concatenate([s01, s12])[nonempty],
            a[tri_of_half] - fill_value,
            b[tri_of_half],
            c[tri_of_half],
        ]
    )
    # (8, S): one column per (half, row) span (a gather along axis 1 is faster than repeat).
    span = np.take(params, np.repeat(np.arange(counts.size), counts), axis=1)
    y = span[0] + np.arange(span.shape[1])
    xa = span[1] + span[2] * y
    xb = span[3] + span[4] * y
    start = np.clip(np.ceil(np.minimum(xa, xb) - EDGE_EPS), 0.0, float(width))
    stop = np.clip(np.ceil(np.maximum(xa, xb) - EDGE_EPS), 0.0, float(width))
    slope = span[6]
    alpha = span[5] + span[7] * y  # the plane minus the fill value along row y: alpha + slope x
    v_start = alpha + slope * start
    v_stop = alpha + slope * stop
    # Second differences along the row of the span's linear piece on [start, stop): two
    # cumulative sums rebuild it. Empty spans (start == stop, at vertices) cancel out. Entries
    # at columns >= W only affect pixels past the row's end: they go to a spare bin.
    size = height * width
    start_i, stop_i = start.astype(np.int64), stop.astype(np.int64)
    cols = np.stack([start_i, start_i + 1, stop_i, stop_i + 1])  # (4, S)
    idx = y.astype(np.int64) * width + cols
    idx[cols >= width] = size
    wts = np.stack([v_start, slope - v_start, -v_stop, v_stop - slope])
    # Left of a row's first span the sums are exactly the fill value; right of its last span
    # they are the fill value up to rounding of the added and removed pieces: reset them.
    row_stop = np.zeros(height)
    np.maximum.at(row_stop, y.astype(np.int64), stop)
    with _one_torch_thread():
        diff = torch.bincount(
            torch.from_numpy(idx.ravel()),
            weights=torch.from_numpy(wts.ravel()),
            minlength=size + 1,
        )[:size].view(height, width)
        diff[:, 0] += fill_value  # the constant fill value: +fill at column 0, -fill at column 1
        diff[:, 1] -= fill_value
        values_t = torch.cumsum(torch.cumsum(diff, dim=1), dim=1)
        u = torch.arange(width, dtype=torch.float64)
        values_t.masked_fill_(u[None, :] >= torch.from_numpy(row_stop)[:, None], fill_value)
    out = values_t.numpy()
    _fix_hull_edges(out, points, values, tri, flat)
    return out


def _fix_hull_edges(
    out: np.ndarray, points: np.ndarray, values: np.ndarray, tri: Delaunay, flat: np.ndarray
) -> None:
    """Write the pixels on the triangulation's outer edges (in place).

    The nudge rule leaves pixels on right- and bottom-facing hull edges outside, but griddata
    counts them inside; on such an edge the interpolant is the 1-D interpolation of its two end
    knots. Edges next to zero-area triangles are treated the same way.

    Args:
        out: ``(H, W)`` map to update; points ``(N, 2)`` integer ``(u, v)``; values ``(N,)``;
        tri: the triangulation; flat: ``(T,)`` zero-area triangles.
    """
    simplices, neighbors = tri.simplices, tri.neighbors
    outer = neighbors < 0
    if np.any(flat):
        outer |= flat[np.maximum(neighbors, 0)] & (neighbors >= 0)
    outer &= ~flat[:, None]
    s_idx, k_idx = np.nonzero(outer)
    # The edge opposite vertex k of triangle s joins vertices (k + 1) % 3 and (k + 2) % 3.
    va = simplices[s_idx, (k_idx + 1) % 3]
    vb = simplices[s_idx, (k_idx + 2) % 3]
    pa, pb = points[va].astype(np.int64), points[vb].astype(np.int64)
    delta = pb - pa
    steps = np.gcd(np.abs(delta[:, 0]), np.abs(delta[:, 1]))  # lattice points on the edge - 1
    edge = np.repeat(np.arange(steps.size), steps + 1)
    offsets = np.cumsum(steps + 1) - (steps + 1)
    i = np.arange(edge.size) - offsets[edge]
    frac = i / steps[edge]
    col = pa[edge, 0] + (delta[edge, 0] // steps[edge]) * i
    row = pa[edge, 1] + (delta[edge, 1] // steps[edge]) * i
    val = values[va][edge] * (1.0 - frac) + values[vb][edge] * frac
    h, w = out.shape
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out[row[inside], col[inside]] = val[inside]


def normalise_scaffold(raw: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Min-max normalise one raw scale map to ``[0, 1]``.

    A (nearly) constant map, range ``<= tol * max(1, |max|)`` with ``tol`` the larger of
    :data:`CONSTANT_TOL` and 8 ulps of the dtype, becomes :data:`CONSTANT_SCAFFOLD` everywhere.

    Args:
        raw: ``(H, W)`` floating-point map.
        out: optional ``(H, W)`` tensor to write into.

    Returns:
        ``(H, W)`` map in ``[0, 1]`` (``out`` when given); the minimum maps to exactly 0 and the
        maximum to exactly 1.
    """
    if out is None:
        out = torch.empty_like(raw)
    lo, hi = torch.aminmax(raw)
    tol = max(CONSTANT_TOL, 8.0 * torch.finfo(raw.dtype).eps) * max(1.0, abs(float(hi)))
    if float(hi - lo) <= tol:
        return out.fill_(CONSTANT_SCAFFOLD)
    # A division (not a multiplication by the reciprocal) keeps the result inside [0, 1].
    torch.sub(raw, lo, out=out)
    return out.div_(hi - lo)


def scale_scaffold(
    aligned_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
    fill_value: float = FILL_VALUE,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale-map scaffold of a batch (VI-Depth's griddata scaffold, fast).

    Knots are the valid sparse pixels with ``min_depth < depth < max_depth`` (the same rule and
    defaults as :func:`vimd.alignment.global_align`); their values are
    ``(1 / sparse_depth) / aligned_inv``.

    Args:
        aligned_inv: ``(B, 1, H, W)`` globally aligned inverse depth (1/m), positive.
        sparse_depth: ``(B, 1, H, W)`` sparse metric depth (m), 0 where no point.
        valid: ``(B, 1, H, W)`` bool validity of the sparse points.
        min_depth, max_depth: open depth interval of usable knots (m).
        fill_value: raw value outside the knots' convex hull.

    Returns:
        ``scaffold01 (B, 1, H, W)`` min-max normalised to ``[0, 1]`` (constant maps:
        :data:`CONSTANT_SCAFFOLD`) and ``scaffold_raw (B, 1, H, W)`` the interpolated map, both
        with ``aligned_inv``'s dtype and device.
    """
    if aligned_inv.ndim != 4 or aligned_inv.shape[1] != 1:
        raise ValueError(f"aligned_inv must be (B, 1, H, W), got {tuple(aligned_inv.shape)}")
    for name, t in (("sparse_depth", sparse_depth), ("valid", valid)):
        if t.shape != aligned_inv.shape:
            raise ValueError(
                f"{name} has shape {tuple(t.shape)}, expected {tuple(aligned_inv.shape)} "
                "like aligned_inv"
            )
    with _one_torch_thread():
        return _scale_scaffold(aligned_inv, sparse_depth, valid, min_depth, max_depth, fill_value)


def _scale_scaffold(
    aligned_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float,
    max_depth: float,
    fill_value: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`scale_scaffold` after its checks (same arguments and shapes)."""
    bsz, _, h, w = aligned_inv.shape
    # Views of CPU tensors (no copies); knot values are taken in float64 below.
    inv_np = aligned_inv.detach().cpu().numpy()
    depth_np = sparse_depth.detach().cpu().numpy()
    valid_np = valid.detach().cpu().numpy().astype(bool, copy=False)
    raw = torch.empty((bsz, 1, h, w), dtype=aligned_inv.dtype)
    norm = torch.empty_like(raw)
    for i in range(bsz):
        points, rows, cols = scaffold_knots(depth_np[i, 0], valid_np[i, 0], min_depth, max_depth)
        ga = inv_np[i, 0, rows, cols].astype(np.float64)
        if not np.all(np.isfinite(ga) & (ga > 0)):
            raise ValueError(
                f"aligned_inv of sample {i} is not positive and finite at the sparse points "
                f"(min {ga.min():.3g}); pass the clamped output of global_align"
            )
        knots = (1.0 / depth_np[i, 0, rows, cols].astype(np.float64)) / ga
        raw[i, 0].copy_(torch.from_numpy(interpolate_linear(points, knots, h, w, fill_value)))
        normalise_scaffold(raw[i, 0], out=norm[i, 0])
    device = aligned_inv.device
    return norm.to(device), raw.to(device)
