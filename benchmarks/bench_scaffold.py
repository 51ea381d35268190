"""Benchmark the scale scaffold against scipy's griddata (VI-Depth's implementation).

For 150, 500 and 1500 random sparse points at 480x640 it prints, in milliseconds (median and
minimum over ``--repeats`` runs; the minimum is the figure least disturbed by other processes
on a shared machine):

* ``scale_scaffold``: the public call end to end (float32 torch tensors in: knot extraction,
  triangulation, rasterisation, normalisation, both maps out), and its speed-up over griddata;
* ``interp``: :func:`vimd.ops.scaffold.interpolate_linear` alone (float64 knots to float64 map);
* ``griddata``: ``scipy.interpolate.griddata(method="linear", fill_value=1.0)`` on the same
  knots (interpolation only: it gets the knots for free);
* ``sweep`` / ``qhull``: the triangulation alone, by :func:`vimd.ops.delaunay.sweep_hull_delaunay`
  (exact sweep) and by scipy's Qhull (what griddata uses);
* ``differ``: the fraction of pixels where the map differs from griddata's by more than 1e-5,
  the largest and the mean over ``--images`` random images (cocircular knots have two valid
  Delaunay diagonals; the bar is 0.5 %), and the triangulation path taken.

The speed targets (issue 14): ``scale_scaffold`` <= 3 ms at 1500 points, <= 1 ms at 150, and
>= 5x griddata. All ratios come from one run; the load average is printed with them because
absolute times on a shared machine move with it. The first call, which compiles the numba
kernels (or loads them from numba's cache), is timed separately and reported above the table.

On a loaded machine run it with ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1``: griddata's
BLAS thread pool otherwise contends with the other processes and its median jumped from 12 ms
to over 1 s at 150 points (the scaffold's kernels are single-threaded either way).

Usage: ``python benchmarks/bench_scaffold.py [--repeats 30] [--points 150 500 1500]``
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.interpolate import griddata
from scipy.spatial import Delaunay

from vimd.ops.delaunay import sweep_hull_delaunay, triangulate
from vimd.ops.scaffold import (
    interpolate_linear,
    scaffold_knots,
    scale_scaffold,
)

DIFF_TOL = 1e-5


def _times_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median and minimum wall time of ``fn`` in ms (after one warm-up call)."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(samples)), float(np.min(samples))


def _image(
    n: int, h: int, w: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A sparse depth map with ``n`` valid points (as a dataset sample holds it), an aligned
    inverse depth, and the knots ``points (n, 2)`` with their ratios."""
    depth = np.zeros((h, w))
    idx = rng.choice(h * w, size=n, replace=False)
    depth.flat[idx] = rng.uniform(0.3, 5.0, size=n)
    aligned = rng.uniform(0.2, 2.0, size=(h, w))
    points, rows, cols = scaffold_knots(depth, depth > 0)
    knots = (1.0 / depth[rows, cols]) / aligned[rows, cols]
    return depth, aligned, points, knots


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[150, 500, 1500])
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--griddata-repeats", type=int, default=10)
    parser.add_argument("--images", type=int, default=10, help="images for the differ column")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    h, w = args.height, args.width
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    interpolate_linear(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]), np.ones(3), 8, 8)
    one = torch.zeros(1, 1, 8, 8)
    scale_scaffold(one + 1.0, one, one > 0)
    first_ms = 1e3 * (time.perf_counter() - t0)
    print(f"first call (numba compile or cache load, not in the table): {first_ms:.0f} ms")
    print(
        f"scale scaffold at {h}x{w}, torch threads {torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.2f}; ms median (min)"
    )
    header = (
        f"{'points':>6} | {'scale_scaffold':>15} | {'vs griddata':>11} | {'interp':>15} | "
        f"{'griddata':>15} | {'sweep':>5} | {'qhull':>5} | {'differ max (mean)':>17} | path"
    )
    print(header)
    print("-" * len(header))
    for n in args.points:
        print(_bench_one(n, h, w, rng, args), flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


def _bench_one(n: int, h: int, w: int, rng: np.random.Generator, args: argparse.Namespace) -> str:
    """One table row for ``n`` random sparse points."""
    depth, aligned, points, knots = _image(n, h, w, rng)
    v_grid, u_grid = np.mgrid[0:h, 0:w]

    def reference(p: np.ndarray = points, k: np.ndarray = knots) -> np.ndarray:
        return griddata(p, k, (u_grid, v_grid), method="linear", fill_value=1.0)

    t_aligned = torch.from_numpy(aligned)[None, None].float()
    t_depth = torch.from_numpy(depth)[None, None].float()
    t_valid = t_depth > 0
    u, v = points[:, 0].astype(np.int64), points[:, 1].astype(np.int64)
    e2e_med, e2e_min = _times_ms(lambda: scale_scaffold(t_aligned, t_depth, t_valid), args.repeats)
    ours_med, ours_min = _times_ms(lambda: interpolate_linear(points, knots, h, w), args.repeats)
    grid_med, grid_min = _times_ms(reference, args.griddata_repeats)
    sweep_med, _ = _times_ms(lambda: sweep_hull_delaunay(u, v), args.repeats)
    qhull_med, _ = _times_ms(lambda: Delaunay(points), args.repeats)
    fractions = []
    for k in range(args.images):
        p, kn = (points, knots) if k == 0 else _image(n, h, w, rng)[2:]
        diff = np.abs(interpolate_linear(p, kn, h, w) - reference(p, kn))
        fractions.append(float((diff > DIFF_TOL).mean()))
    path = triangulate(points)[1]
    return (
        f"{n:>6} | {e2e_med:6.2f} ({e2e_min:6.2f}) | "
        f"{grid_med / e2e_med:4.1f}x ({grid_min / e2e_min:3.0f}x) | "
        f"{ours_med:6.2f} ({ours_min:6.2f}) | {grid_med:6.2f} ({grid_min:6.2f}) | "
        f"{sweep_med:5.2f} | {qhull_med:5.2f} | "
        f"{100 * max(fractions):6.3f}% ({100 * np.mean(fractions):5.3f}%) | {path}"
    )


if __name__ == "__main__":
    main()
