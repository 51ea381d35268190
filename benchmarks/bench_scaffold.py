"""Benchmark the scale scaffold against scipy's griddata (VI-Depth's implementation).

For 150, 500 and 1500 random sparse points at 480x640 it prints, in milliseconds, the
interpolation by :func:`vimd.scaffold.interpolate_linear` ("ours"), by
``scipy.interpolate.griddata(method="linear", fill_value=1.0)``, their ratio, the share of
ours spent in scipy's Delaunay triangulation (which both use), the end-to-end
:func:`vimd.scaffold.scale_scaffold` on torch tensors, and the largest difference between the
two maps, and which triangulation path was taken (see :func:`vimd.scaffold._triangulate`).
Times are the median and the minimum over ``--repeats`` runs (the minimum is the figure least
disturbed by other processes on a shared machine). The first call, which compiles the numba
rasteriser (or loads it from numba's cache), is timed separately and reported above the table.

Usage: ``python benchmarks/bench_scaffold.py [--repeats 30] [--points 150 500 1500]``
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.interpolate import griddata
from scipy.spatial import Delaunay

from vimd.scaffold import _triangulate, interpolate_linear, scaffold_knots, scale_scaffold


def _times_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median and minimum wall time of ``fn`` in ms (after one warm-up call)."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(samples)), float(np.min(samples))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[150, 500, 1500])
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--griddata-repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    h, w = args.height, args.width
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    interpolate_linear(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]), np.ones(3), 8, 8)
    first_ms = 1e3 * (time.perf_counter() - t0)
    print(f"first call (numba compile or cache load, not in the table): {first_ms:.0f} ms")
    print(f"scale scaffold at {h}x{w}, torch threads {torch.get_num_threads()}; ms median (min)")
    header = (
        f"{'points':>6} | {'ours':>15} | {'griddata':>15} | {'ratio':>11} | "
        f"{'delaunay':>8} | {'scale_scaffold':>15} | {'max |diff|':>10} | path"
    )
    print(header)
    print("-" * len(header))
    for n in args.points:
        print(_bench_one(n, h, w, rng, args.repeats, args.griddata_repeats))


def _bench_one(
    n: int, h: int, w: int, rng: np.random.Generator, repeats: int, griddata_repeats: int
) -> str:
    """One table row for ``n`` random sparse points."""
    # Sparse depth map with n valid points, as a dataset sample holds it.
    depth = np.zeros((h, w))
    idx = rng.choice(h * w, size=n, replace=False)
    depth.flat[idx] = rng.uniform(0.3, 5.0, size=n)
    aligned = rng.uniform(0.2, 2.0, size=(h, w))
    points, rows, cols = scaffold_knots(depth, depth > 0)
    knots = (1.0 / depth[rows, cols]) / aligned[rows, cols]
    v_grid, u_grid = np.mgrid[0:h, 0:w]

    def reference() -> np.ndarray:
        return griddata(points, knots, (u_grid, v_grid), method="linear", fill_value=1.0)

    t_aligned = torch.from_numpy(aligned)[None, None].float()
    t_depth = torch.from_numpy(depth)[None, None].float()
    t_valid = t_depth > 0
    ours_med, ours_min = _times_ms(lambda: interpolate_linear(points, knots, h, w), repeats)
    grid_med, grid_min = _times_ms(reference, griddata_repeats)
    tri_med, _ = _times_ms(lambda: Delaunay(points), repeats)
    e2e_med, e2e_min = _times_ms(lambda: scale_scaffold(t_aligned, t_depth, t_valid), repeats)
    diff = float(np.abs(interpolate_linear(points, knots, h, w) - reference()).max())
    path = _triangulate(points)[1]
    return (
        f"{n:>6} | {ours_med:6.2f} ({ours_min:6.2f}) | {grid_med:6.2f} ({grid_min:6.2f}) | "
        f"{grid_med / ours_med:4.1f}x ({grid_min / ours_min:4.1f}x) | "
        f"{100 * tri_med / ours_med:7.0f}% | {e2e_med:6.2f} ({e2e_min:6.2f}) | {diff:10.1e} | "
        f"{path}"
    )


if __name__ == "__main__":
    main()
