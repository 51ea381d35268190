"""Scale-map scaffold: piecewise-linear interpolation of sparse scale ratios.

As VI-Depth builds it (docs/sml.md §5).

At every valid sparse pixel the *knot* value is ``sparse_inv / aligned_inv`` (how much the
globally aligned inverse depth must be scaled to hit the metric point there). The dense map is
the linear interpolation of the knots over their Delaunay triangulation, with fill value 1.0
(no correction) outside the knots' convex hull, what VI-Depth computes with
``scipy.interpolate.griddata(method="linear", fill_value=1.0)``; it is then min-max normalised
to ``[0, 1]`` per image.

``griddata`` triangulates with Qhull and then locates every pixel with a point-location walk,
the slowest step of the classical front. Here both steps are compiled with numba:

* **Triangulation** (:mod:`vimd.ops.delaunay`): an exact sweep-hull Delaunay triangulation of
  the integer knots, Qhull as its fallback.
* **Rasterisation** (:func:`_raster_kernel`): scan lines instead of a point-location walk.
  Every triangle is split at its middle vertex into two halves bounded by two straight edges,
  and along every integer row crossing a half its plane ``v = a + b x + c y`` is written at the
  columns between the two edges, boundary included. Pixels on an edge shared by two triangles
  get either plane (equal up to rounding), pixels on hull edges are inside (as in griddata),
  and the knot pixels get the knot values exactly.

Equality with griddata: a Delaunay triangulation is unique except where four or more knots are
cocircular; there both diagonals of the tied polygon are valid, Qhull picks one by its
construction order and this triangulator may pick the other, and the two interpolate
differently inside that polygon. Integer knots are often exactly cocircular (at the densities
of sparse VIO points nearly every image has such ties), so the maps agree to rounding except
at a small fraction of pixels (the tests bound it at 0.5 % with random knot values, the worst
case for it); ``benchmarks/bench_scaffold.py`` prints that fraction.

Integer rows crossing a triangle edge meet it at rationals with denominators below the image
height: an integer pixel that is not on an edge is at least ``1 / H`` away from it, and the
tolerance :data:`EDGE_EPS` (1e-7 px) classifies every pixel exactly like griddata's
barycentric test. Knots must therefore be integer pixel positions (a clear error otherwise).

Degenerate inputs (documented behaviour):

* fewer than 3 knots, or all knots collinear (no triangle exists): the raw map is the fill
  value 1.0 everywhere;
* a (nearly) constant raw map, ``max - min <= CONSTANT_TOL * max(1, |max|)``: the normalised
  map is :data:`CONSTANT_SCAFFOLD` (0.5) everywhere instead of a division by zero.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit
from scipy.spatial import cKDTree

from vimd.ops.delaunay import triangulate_uv

# Tolerance (pixels) for a pixel centre lying on a triangle edge; see the module docstring.
EDGE_EPS = 1e-7
# Value of the normalised scaffold when the raw map is constant (nothing to normalise).
CONSTANT_SCAFFOLD = 0.5
# Relative range below which a raw map counts as constant.
CONSTANT_TOL = 1e-9
# Value outside the knots' convex hull (griddata's fill_value in VI-Depth).
FILL_VALUE = 1.0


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
    fill_value=fill_value)`` with ``v, u = np.mgrid[:height, :width]`` up to rounding, except
    inside cocircular knot polygons where the two valid triangulations differ (see the module
    docstring).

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
    values = np.ascontiguousarray(values, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or values.shape != (points.shape[0],):
        raise ValueError(
            f"interpolate_linear needs points (N, 2) and values (N,), got {points.shape} "
            f"and {values.shape}"
        )
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(values))):
        raise ValueError("interpolate_linear got non-finite knot positions or values")
    if not np.array_equal(points, np.round(points)):
        # The exact predicates and on-edge test rely on knots at pixel centres (module docstring).
        raise ValueError("interpolate_linear needs integer pixel positions (u, v) as knots")
    out = np.full((height, width), fill_value, dtype=np.float64)
    _interpolate_into(points[:, 0], points[:, 1], values, out)
    return out


def _interpolate_into(u: np.ndarray, v: np.ndarray, values: np.ndarray, out: np.ndarray) -> str:
    """Rasterise the knots' triangulation into ``out`` (already holding the fill value).

    Args:
        u, v: ``(N,)`` integer-valued knot columns and rows (any numeric dtype).
        values: ``(N,)`` float64 knot values.
        out: ``(H, W)`` float32 or float64 map, written in place (the planes are evaluated in
            float64 and stored in ``out``'s dtype).

    Returns:
        the triangulation path of :func:`vimd.ops.delaunay.triangulate`.
    """
    simplices, path = triangulate_uv(u, v)
    if simplices is not None:
        _raster_kernel(
            np.ascontiguousarray(u, dtype=np.float64),
            np.ascontiguousarray(v, dtype=np.float64),
            values,
            simplices,
            EDGE_EPS,
            out,
        )
    return path


@njit(cache=True, nogil=True, inline="always")
def _raster_row(
    out: np.ndarray, y: int, xa: float, xb: float, base: float, slope: float, eps: float, width: int
) -> None:  # pragma: no cover - compiled by numba
    """Write ``base + slope * x`` at the columns of row ``y`` between ``xa`` and ``xb`` (closed,
    within ``eps``)."""
    start = max(int(np.ceil(min(xa, xb) - eps)), 0)
    stop = min(int(np.floor(max(xa, xb) + eps)), width - 1)
    row = out[y]
    for x in range(start, stop + 1):
        row[x] = base + slope * x


@njit(cache=True, nogil=True)
def _raster_kernel(
    px: np.ndarray,
    py: np.ndarray,
    pv: np.ndarray,
    simplices: np.ndarray,
    eps: float,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled by numba (exercised by every interpolation test)
    """Scan-line rasterisation of the triangles' planes into ``out`` (in place).

    Every pixel centre inside a triangle or on its closed boundary (within ``eps`` pixels) gets
    the triangle's plane ``v = a + b x + c y``; pixels on edges shared by two triangles get
    either plane (they agree there up to rounding). Zero-area triangles are skipped; the pixels
    of triangle vertices get the knot values exactly.
    """
    height, width = out.shape
    for t in range(simplices.shape[0]):
        i0, i1, i2 = simplices[t, 0], simplices[t, 1], simplices[t, 2]
        dx1, dy1, dv1 = px[i1] - px[i0], py[i1] - py[i0], pv[i1] - pv[i0]
        dx2, dy2, dv2 = px[i2] - px[i0], py[i2] - py[i0], pv[i2] - pv[i0]
        det = dx1 * dy2 - dy1 * dx2
        if det == 0.0:
            continue
        b = (dv1 * dy2 - dv2 * dy1) / det
        c = (dx1 * dv2 - dx2 * dv1) / det
        a = pv[i0] - b * px[i0] - c * py[i0]
        # Vertices sorted by row: (xa, ya) top, (xb, yb) middle, (xc, yc) bottom.
        xa, ya, xb, yb, xc, yc = px[i0], py[i0], px[i1], py[i1], px[i2], py[i2]
        if yb < ya:
            xa, ya, xb, yb = xb, yb, xa, ya
        if yc < yb:
            xb, yb, xc, yc = xc, yc, xb, yb
            if yb < ya:
                xa, ya, xb, yb = xb, yb, xa, ya
        # Edges as x = x0 + s (y - y0); one division per edge (rounding ~1e-13 px << eps).
        s_long = (xc - xa) / (yc - ya)
        y_last = min(int(yc), height - 1)
        if yb > ya:  # upper half, rows ya <= y < yb: edges a-c and a-b
            s_short = (xb - xa) / (yb - ya)
            for y in range(max(int(ya), 0), min(int(yb) - 1, y_last) + 1):
                x_long = xa + s_long * (y - ya)
                x_short = xa + s_short * (y - ya)
                _raster_row(out, y, x_long, x_short, a + c * y, b, eps, width)
        # Lower half, rows yb <= y <= yc: edges a-c and b-c (or the bottom edge b-c itself).
        s_short = (xc - xb) / (yc - yb) if yc > yb else 0.0
        for y in range(max(int(yb), 0), y_last + 1):
            x_long = xa + s_long * (y - ya)
            x_short = xb + s_short * (y - yb)
            _raster_row(out, y, x_long, x_short, a + c * y, b, eps, width)
    for t in range(simplices.shape[0]):
        i0, i1, i2 = simplices[t, 0], simplices[t, 1], simplices[t, 2]
        det = (px[i1] - px[i0]) * (py[i2] - py[i0]) - (py[i1] - py[i0]) * (px[i2] - px[i0])
        if det == 0.0:
            continue
        for k in range(3):
            i = simplices[t, k]
            u, v = int(px[i]), int(py[i])
            if 0 <= u < width and 0 <= v < height:
                out[v, u] = pv[i]


@njit(cache=True, nogil=True)
def _knots_kernel(
    depth: np.ndarray,
    valid: np.ndarray,
    inv: np.ndarray,
    min_depth: float,
    max_depth: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # pragma: no cover - compiled by numba
    """Knots of one image in one pass: :func:`scaffold_knots` plus their ratios.

    Same rule as :func:`scaffold_knots` (valid, ``min_depth < depth < max_depth`` compared in
    float64, row-major order) and ratios ``(1 / depth) / inv`` in float64.

    Returns:
        ``rows (N,)``, ``cols (N,)`` int64, ``values (N,)`` float64 and the index of a knot
        whose ``inv`` is not positive and finite (-1 when none).
    """
    h, w = depth.shape
    flat = np.empty(h * w, dtype=np.int64)
    n = 0
    for r in range(h):
        for c in range(w):
            if valid[r, c]:
                d = np.float64(depth[r, c])
                if d > min_depth and d < max_depth:
                    flat[n] = r * w + c
                    n += 1
    rows = np.empty(n, dtype=np.int64)
    cols = np.empty(n, dtype=np.int64)
    values = np.empty(n, dtype=np.float64)
    bad = -1
    for k in range(n):
        r = flat[k] // w
        c = flat[k] - r * w
        rows[k], cols[k] = r, c
        ga = np.float64(inv[r, c])
        if ga > 0.0 and ga < np.inf:
            values[k] = (1.0 / np.float64(depth[r, c])) / ga
        else:  # the caller raises, naming the sample
            bad = k
            values[k] = np.nan
    return rows, cols, values, bad


def _normalise_np(raw: np.ndarray, out: np.ndarray, tol: float) -> None:
    """:func:`normalise_scaffold` of one float32/float64 map with numpy's SIMD kernels.

    Same arithmetic (``(raw - lo) / (hi - lo)`` in ``raw``'s dtype, relative tolerance
    ``tol``); used on the CPU path because torch's thread pool made the same three ops many
    times slower on a loaded machine.
    """
    lo, hi = raw.min(), raw.max()
    if float(hi) - float(lo) <= tol * max(1.0, abs(float(hi))):
        out.fill(CONSTANT_SCAFFOLD)
        return
    np.subtract(raw, lo, out=out)
    np.divide(out, hi - lo, out=out)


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


def outlier_knots(
    points: np.ndarray, values: np.ndarray, neighbours: int = 8, threshold: float = 0.15
) -> np.ndarray:
    """Local median test on knot ratios: which knots disagree with their neighbourhood.

    A wrong VIO point (a mistracked feature, a bad triangulation) gives a knot ratio far from
    those around it, while the errors the scaffold exists to correct (a smooth wrong scale of
    the prior) change slowly over the image. A knot whose ``|log ratio - median of its
    neighbours' log ratios|`` exceeds ``threshold`` is an outlier (the median test of PIV
    vector validation, on log ratios so that a factor 2 too far and too near weigh alike).

    Args:
        points: ``(N, 2)`` knot positions ``(u, v)`` in pixels.
        values: ``(N,)`` positive knot ratios.
        neighbours: number of nearest knots forming the neighbourhood.
        threshold: largest accepted deviation in natural-log units (0.15 = 16 %).

    Returns:
        ``(N,)`` bool, True for outliers. With fewer than ``neighbours + 1`` knots none is
        rejected (no reliable neighbourhood).
    """
    n = points.shape[0]
    if n < neighbours + 1 or neighbours < 1:
        return np.zeros(n, dtype=bool)
    log_v = np.log(values)
    _, idx = cKDTree(points).query(points, k=neighbours + 1)
    local = np.median(log_v[idx[:, 1:]], axis=1)  # column 0 is the knot itself
    return np.abs(log_v - local) > threshold


def scale_scaffold(
    aligned_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
    fill_value: float = FILL_VALUE,
    outlier_threshold: float | None = None,
    outlier_neighbours: int = 8,
    return_knots: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Scale-map scaffold of a batch (VI-Depth's griddata scaffold, fast).

    Knots are the valid sparse pixels with ``min_depth < depth < max_depth`` (the same rule and
    defaults as :func:`vimd.ops.alignment.global_align`); their values are
    ``(1 / sparse_depth) / aligned_inv``.

    Args:
        aligned_inv: ``(B, 1, H, W)`` globally aligned inverse depth (1/m), positive.
        sparse_depth: ``(B, 1, H, W)`` sparse metric depth (m), 0 where no point.
        valid: ``(B, 1, H, W)`` bool validity of the sparse points.
        min_depth, max_depth: open depth interval of usable knots (m).
        fill_value: raw value outside the knots' convex hull.
        outlier_threshold: drop the knots failing :func:`outlier_knots` at this threshold
            before interpolating (``None``: keep every knot, VI-Depth's scaffold).
        outlier_neighbours: neighbourhood size of the outlier test.
        return_knots: also return the knot map.

    Returns:
        ``scaffold01 (B, 1, H, W)`` min-max normalised to ``[0, 1]`` (constant maps:
        :data:`CONSTANT_SCAFFOLD`) and ``scaffold_raw (B, 1, H, W)`` the interpolated map, both
        with ``aligned_inv``'s dtype and device; with ``return_knots`` a third
        ``(B, 1, H, W)`` map holding the ratio of every kept knot at its pixel and 0 elsewhere.
    """
    _check_shapes(aligned_inv, sparse_depth, valid)
    bsz, _, h, w = aligned_inv.shape
    raw = torch.empty((bsz, 1, h, w), dtype=aligned_inv.dtype)
    norm = torch.empty_like(raw)
    # float32/float64 maps are read and rasterised in place; other dtypes (half, bfloat16)
    # go through float64 (an exact conversion).
    direct = raw.dtype in (torch.float32, torch.float64)
    inv_t, depth_t = aligned_inv.detach().cpu(), sparse_depth.detach().cpu()
    if not direct:
        inv_t, depth_t = inv_t.double(), depth_t.double()
    inv_np, depth_np = inv_t.numpy(), depth_t.numpy()
    valid_np = valid.detach().cpu().numpy().astype(bool, copy=False)
    raw_np = raw.numpy() if direct else np.empty((bsz, 1, h, w), dtype=np.float64)
    norm_np = norm.numpy() if direct else None
    norm_tol = max(CONSTANT_TOL, 8.0 * torch.finfo(raw.dtype).eps)
    knot_map = np.zeros((bsz, 1, h, w), dtype=np.float64) if return_knots else None
    for i in range(bsz):
        rows, cols, knots = _image_knots(
            i,
            depth_np[i, 0],
            valid_np[i, 0],
            inv_np[i, 0],
            (float(min_depth), float(max_depth)),
            outlier_threshold,
            outlier_neighbours,
        )
        if knot_map is not None:
            knot_map[i, 0, rows, cols] = knots
        out = raw_np[i, 0]
        out.fill(fill_value)
        _interpolate_into(cols, rows, knots, out)
        if direct:
            _normalise_np(out, norm_np[i, 0], norm_tol)
        else:
            raw[i, 0].copy_(torch.from_numpy(out))
            normalise_scaffold(raw[i, 0], out=norm[i, 0])
    device = aligned_inv.device
    if knot_map is not None:
        knots_t = torch.from_numpy(knot_map).to(device=device, dtype=aligned_inv.dtype)
        return norm.to(device), raw.to(device), knots_t
    return norm.to(device), raw.to(device)


def _check_shapes(
    aligned_inv: torch.Tensor, sparse_depth: torch.Tensor, valid: torch.Tensor
) -> None:
    """Raise a ValueError unless all three are ``(B, 1, H, W)`` of one shape."""
    if aligned_inv.ndim != 4 or aligned_inv.shape[1] != 1:
        raise ValueError(f"aligned_inv must be (B, 1, H, W), got {tuple(aligned_inv.shape)}")
    for name, t in (("sparse_depth", sparse_depth), ("valid", valid)):
        if t.shape != aligned_inv.shape:
            raise ValueError(
                f"{name} has shape {tuple(t.shape)}, expected {tuple(aligned_inv.shape)} "
                "like aligned_inv"
            )


def _image_knots(
    i: int,
    depth: np.ndarray,
    valid: np.ndarray,
    inv: np.ndarray,
    depth_range: tuple[float, float],
    outlier_threshold: float | None,
    outlier_neighbours: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kept knots of sample ``i``: ``rows, cols (N,)`` int64 and their ratios ``(N,)``.

    ``depth, valid, inv (H, W)``: its sparse depth, validity and aligned inverse depth, which
    must be positive and finite at the knots (a ValueError naming the sample otherwise).
    """
    rows, cols, knots, bad = _knots_kernel(depth, valid, inv, depth_range[0], depth_range[1])
    if bad >= 0:
        ga = inv[rows, cols].astype(np.float64)
        raise ValueError(
            f"aligned_inv of sample {i} is not positive and finite at the sparse points "
            f"(min {ga.min():.3g}); pass the clamped output of global_align"
        )
    if outlier_threshold is not None:
        points = np.stack([cols, rows], axis=1).astype(np.float64)
        keep = ~outlier_knots(points, knots, outlier_neighbours, outlier_threshold)
        knots, rows, cols = knots[keep], rows[keep], cols[keep]
    return rows, cols, knots
