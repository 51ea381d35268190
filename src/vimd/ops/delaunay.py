"""Exact Delaunay triangulation of integer points: the scale scaffold's triangulator.

:func:`triangulate` finds the Delaunay triangulation of knots on the integer pixel grid, the one
``scipy.interpolate.griddata`` builds with Qhull, with a compiled sweep-hull algorithm
(:func:`sweep_hull_delaunay`, the algorithm of Delaunator: points sorted by distance from the
circumcentre of a seed triangle, each one joined to the hull edges it sees, then Lawson flips)
and **exact integer predicates**. Knots live on the integer pixel grid, so orientation and
in-circle tests are int64 determinants (exact while the knots span less than :data:`MAX_SPAN`
pixels), the seed triangle is chosen by exact comparisons so its circumcircle is empty, and the
sweep order is an exact integer key; every point is therefore strictly outside the hull when it
is added and the result is a true Delaunay triangulation of the points. Qhull stays as the
fallback (knots spread over more than :data:`MAX_SPAN` pixels, duplicate knots);
``benchmarks/bench_scaffold.py`` times both.

The sweep follows Delaunator's steps: :func:`_seed_triangle`, :func:`_sweep_order` and
:func:`_start_hull` once, then :func:`sweep_hull_delaunay`'s loop inserts the points one by one,
and :func:`_legalize` flips each new triangle until it is locally Delaunay.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial import Delaunay, QhullError

# Knot coordinates may span at most this many pixels for the exact int64 predicates: the
# in-circle determinant is a sum of terms up to 6 * span**4 < 2**63.
MAX_SPAN = 30_000
# Bound on |coordinate * d - N| in the exact sweep key (its square, doubled, fits in int64).
_KEY_BOUND = 2.0e9
# Status codes of sweep_hull_delaunay.
_OK, _DEGENERATE, _FALLBACK = 0, 1, 2


def triangulate(points: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The Delaunay triangulation of integer knots, and which way it was found.

    Args:
        points: ``(N, 2)`` float64 integer-valued ``(u, v)``.

    Returns:
        ``simplices (T, 3)`` int64 vertex indices (``None`` when the knots cannot be
        triangulated) and the path taken: ``"sweep"`` (:func:`sweep_hull_delaunay`, exact
        integer predicates), ``"qhull"`` (scipy's :class:`~scipy.spatial.Delaunay` with
        griddata's default options: knots spanning :data:`MAX_SPAN` pixels or more, duplicate
        knots) or ``"none"`` (fewer than 3 knots, or all collinear / coincident).
    """
    return triangulate_uv(points[:, 0], points[:, 1])


def triangulate_uv(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray | None, str]:
    """:func:`triangulate` of ``(N,)`` coordinate arrays (no ``(N, 2)`` stack on the fast path)."""
    n = u.shape[0]
    if n < 3:
        return None, "none"
    if (
        float(np.ptp(u)) < MAX_SPAN
        and float(np.ptp(v)) < MAX_SPAN
        and max(float(np.abs(u).max()), float(np.abs(v).max())) < 2.0**52
    ):
        simplices, status = sweep_hull_delaunay(
            np.ascontiguousarray(u, dtype=np.int64),
            np.ascontiguousarray(v, dtype=np.int64),
        )
        if status == _OK:
            return simplices, "sweep"
        if status == _DEGENERATE:
            return None, "none"
    try:
        # Default options: the triangulation LinearNDInterpolator (griddata) builds.
        points = np.stack([u, v], axis=1).astype(np.float64)
        return Delaunay(points).simplices.astype(np.int64), "qhull"
    except QhullError:  # all knots collinear (or coincident): no triangle exists
        return None, "none"


@njit(cache=True, nogil=True, inline="always")
def _orient(X: np.ndarray, Y: np.ndarray, a: int, b: int, c: int) -> int:  # pragma: no cover
    """Twice the signed area of triangle ``(a, b, c)`` (exact, int64); > 0: counter-clockwise
    in the ``(x, y)`` frame of the formula."""
    return (X[b] - X[a]) * (Y[c] - Y[a]) - (Y[b] - Y[a]) * (X[c] - X[a])


@njit(cache=True, nogil=True, inline="always")
def _in_circle(
    X: np.ndarray, Y: np.ndarray, a: int, b: int, c: int, p: int
) -> bool:  # pragma: no cover
    """Whether ``p`` is strictly inside the circumcircle of the positive triangle ``(a, b, c)``
    (exact int64 determinant; cocircular points are not inside, so ties never flip)."""
    dx, dy = X[a] - X[p], Y[a] - Y[p]
    ex, ey = X[b] - X[p], Y[b] - Y[p]
    fx, fy = X[c] - X[p], Y[c] - Y[p]
    ap, bp, cp = dx * dx + dy * dy, ex * ex + ey * ey, fx * fx + fy * fy
    return dx * (ey * cp - bp * fy) - dy * (ex * cp - bp * fx) + ap * (ex * fy - ey * fx) > 0


@njit(cache=True, nogil=True, inline="always")
def _hash_key(x: float, y: float, cx: float, cy: float, size: int) -> int:  # pragma: no cover
    """Bucket of the pseudo-angle of ``(x, y)`` around the sweep centre (a search hint only)."""
    dx, dy = x - cx, y - cy
    s = abs(dx) + abs(dy)
    if s == 0.0:
        return 0
    p = dx / s
    angle = (3.0 - p if dy > 0 else 1.0 + p) / 4.0
    return int(np.floor(angle * size)) % size


@njit(cache=True, nogil=True, inline="always")
def _link(halfedges: np.ndarray, a: int, b: int) -> None:  # pragma: no cover
    halfedges[a] = b
    if b != -1:
        halfedges[b] = a


@njit(cache=True, nogil=True, inline="always")
def _add_triangle(
    triangles: np.ndarray,
    halfedges: np.ndarray,
    t: int,
    i0: int,
    i1: int,
    i2: int,
    a: int,
    b: int,
    c: int,
) -> int:  # pragma: no cover
    """Write triangle ``t`` (first half-edge index) with its three twins; returns ``t``."""
    triangles[t], triangles[t + 1], triangles[t + 2] = i0, i1, i2
    _link(halfedges, t, a)
    _link(halfedges, t + 1, b)
    _link(halfedges, t + 2, c)
    return t


@njit(cache=True, nogil=True)
def _legalize(
    a: int,
    triangles: np.ndarray,
    halfedges: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    hull_start: int,
    hull_prev: np.ndarray,
    hull_tri: np.ndarray,
    stack: np.ndarray,
) -> tuple[int, bool]:  # pragma: no cover - compiled by numba
    """Lawson flips from half-edge ``a`` until every edge reached is locally Delaunay.

    Returns the half-edge before ``a`` in its final triangle (the new hull edge of the caller)
    and False when the flip stack overflowed (then the caller falls back to Qhull).
    """
    i = 0
    ar = 0
    ok = True
    while True:
        b = halfedges[a]
        a0 = a - a % 3
        ar = a0 + (a + 2) % 3
        if b == -1:  # hull edge: nothing to flip
            if i == 0:
                break
            i -= 1
            a = stack[i]
            continue
        b0 = b - b % 3
        al = a0 + (a + 1) % 3
        bl = b0 + (b + 2) % 3
        p0, pr, pl, p1 = triangles[ar], triangles[a], triangles[al], triangles[bl]
        if _in_circle(X, Y, p0, pr, pl, p1):
            triangles[a] = p1
            triangles[b] = p0
            hbl = halfedges[bl]
            if hbl == -1:  # the flipped edge was on the hull: repoint the hull's triangle
                e = hull_start
                while True:
                    if hull_tri[e] == bl:
                        hull_tri[e] = a
                        break
                    e = hull_prev[e]
                    if e == hull_start:
                        break
            _link(halfedges, a, hbl)
            _link(halfedges, b, halfedges[ar])
            _link(halfedges, ar, bl)
            if i < stack.shape[0]:
                stack[i] = b0 + (b + 1) % 3
                i += 1
            else:
                ok = False
        else:
            if i == 0:
                break
            i -= 1
            a = stack[i]
    return ar, ok


@njit(cache=True, nogil=True)
def _seed_triangle(X: np.ndarray, Y: np.ndarray) -> tuple[int, int, int]:  # pragma: no cover
    """The sweep's first triangle ``(i0, i1, i2)``, positively oriented, its circumcircle empty;
    ``i1`` or ``i2`` is -1 when no triangle exists (fewer than 3 distinct points, collinear)."""
    n = X.shape[0]
    # Seed i0: the point nearest the bounding-box centre (any point would do).
    cx = 0.5 * (X.min() + X.max())
    cy = 0.5 * (Y.min() + Y.max())
    i0 = 0
    best_f = np.inf
    for i in range(n):
        d = (X[i] - cx) ** 2 + (Y[i] - cy) ** 2
        if d < best_f:
            best_f, i0 = d, i
    # i1: the nearest neighbour of i0 (exact), so every other point sees i0-i1 at <= 90 deg.
    i1 = -1
    best = 0
    for i in range(n):
        d = (X[i] - X[i0]) ** 2 + (Y[i] - Y[i0]) ** 2
        if d > 0 and (i1 < 0 or d < best):
            best, i1 = d, i
    if i1 < 0:
        return i0, -1, -1
    # i2: the smallest circumcircle through i0-i1, compared exactly: its centre's distance
    # from the edge's midpoint is proportional to (|c|^2 - b.c) / |b x c|. That circle is empty.
    bx, by = X[i1] - X[i0], Y[i1] - Y[i0]
    i2 = -1
    num_best, den_best = 0, 1
    for i in range(n):
        if i == i0 or i == i1:  # noqa: SIM109 (plain compares compile best in numba)
            continue
        qx, qy = X[i] - X[i0], Y[i] - Y[i0]
        cr = bx * qy - by * qx
        if cr == 0:
            continue
        num = qx * qx + qy * qy - (bx * qx + by * qy)
        den = abs(cr)
        if i2 < 0 or num * den_best < num_best * den:
            i2, num_best, den_best = i, num, den
    if i2 < 0:
        return i0, i1, -1
    if _orient(X, Y, i0, i1, i2) < 0:
        i1, i2 = i2, i1
    return i0, i1, i2


@njit(cache=True, nogil=True)
def _sweep_order(
    X: np.ndarray, Y: np.ndarray, i0: int, i1: int, i2: int
) -> tuple[np.ndarray, float, float, bool]:  # pragma: no cover
    """The points ``(N,)`` in order of their distance from the seed's circumcentre (an exact
    integer key), the centre ``(x, y)``, and False when the key would leave int64."""
    n = X.shape[0]
    # Circumcentre of the seed relative to i0, exactly (Nx / d, Ny / d).
    bx, by = X[i1] - X[i0], Y[i1] - Y[i0]
    qx, qy = X[i2] - X[i0], Y[i2] - Y[i0]
    b2, q2 = bx * bx + by * by, qx * qx + qy * qy
    d = 2 * (bx * qy - by * qx)
    nx = qy * b2 - by * q2
    ny = bx * q2 - qx * b2
    # Exact sweep key: squared distance to the centre times d^2.
    lim = 0.0
    for i in range(n):
        lim = max(lim, abs(float(X[i] - X[i0]) * d - nx), abs(float(Y[i] - Y[i0]) * d - ny))
    if lim > _KEY_BOUND:
        return np.empty(0, dtype=np.int64), 0.0, 0.0, False
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        kx = (X[i] - X[i0]) * d - nx
        ky = (Y[i] - Y[i0]) * d - ny
        keys[i] = kx * kx + ky * ky
    return np.argsort(keys), X[i0] + nx / d, Y[i0] + ny / d, True


@njit(cache=True, nogil=True)
def _start_hull(
    X: np.ndarray, Y: np.ndarray, i0: int, i1: int, i2: int, fcx: float, fcy: float
) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray
]:  # pragma: no cover
    """The sweep's state with the seed triangle as the hull, sized for ``N`` points: the
    triangles' vertices and twin half-edges ``(3 T,)``, the flip stack, the hull's linked list
    ``hull_prev, hull_next (N,)``, each hull vertex's outer half-edge ``hull_tri (N,)`` and the
    angular hash of hull vertices around the centre ``(fcx, fcy)``."""
    n = X.shape[0]
    max_tri = max(2 * n - 5, 1)
    triangles = np.empty(3 * max_tri, dtype=np.int64)
    halfedges = np.empty(3 * max_tri, dtype=np.int64)
    stack = np.empty(3 * max_tri + 16, dtype=np.int64)
    hull_prev = np.empty(n, dtype=np.int64)
    hull_next = np.empty(n, dtype=np.int64)
    hull_tri = np.empty(n, dtype=np.int64)
    hash_size = max(int(np.ceil(np.sqrt(n))), 1)
    hull_hash = np.full(hash_size, -1, dtype=np.int64)
    hull_next[i0] = i1
    hull_prev[i2] = i1
    hull_next[i1] = i2
    hull_prev[i0] = i2
    hull_next[i2] = i0
    hull_prev[i1] = i0
    hull_tri[i0], hull_tri[i1], hull_tri[i2] = 0, 1, 2
    hull_hash[_hash_key(X[i0], Y[i0], fcx, fcy, hash_size)] = i0
    hull_hash[_hash_key(X[i1], Y[i1], fcx, fcy, hash_size)] = i1
    hull_hash[_hash_key(X[i2], Y[i2], fcx, fcy, hash_size)] = i2
    _add_triangle(triangles, halfedges, 0, i0, i1, i2, -1, -1, -1)

    return triangles, halfedges, stack, hull_prev, hull_next, hull_tri, hull_hash


@njit(cache=True, nogil=True)
def sweep_hull_delaunay(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, int]:  # pragma: no cover
    """Sweep-hull Delaunay triangulation of integer points (Delaunator's algorithm, exact).

    Mirrors ``Delaunator.update()`` of mapbox/delaunator (V. Agafonkin), with exact integer
    predicates and sweep key in place of its floating-point ones.

    Args:
        X, Y: ``(N,)`` int64 coordinates, spanning less than :data:`MAX_SPAN`.

    Returns:
        ``simplices (T, 3)`` int64, every triangle positively oriented, and a status:
        ``_OK``, ``_DEGENERATE`` (no triangle: fewer than 3 distinct points or all collinear)
        or ``_FALLBACK`` (duplicate points, or a bound of the exact arithmetic was hit: use
        Qhull).
    """
    n = X.shape[0]
    empty = np.zeros((0, 3), dtype=np.int64)
    if n < 3:
        return empty, _DEGENERATE
    i0, i1, i2 = _seed_triangle(X, Y)
    if i2 < 0:
        return empty, _DEGENERATE
    ids, fcx, fcy, ok = _sweep_order(X, Y, i0, i1, i2)
    if not ok:
        return empty, _FALLBACK

    triangles, halfedges, stack, hull_prev, hull_next, hull_tri, hull_hash = _start_hull(
        X, Y, i0, i1, i2, fcx, fcy
    )
    hash_size = hull_hash.shape[0]
    hull_start = i0
    n_tri = 3

    # Delaunator's insertion loop, step by step: find a hull edge the point sees, join the point
    # to it and to every further visible edge forward and backward (each new triangle
    # legalised), then relink the hull. It stays one loop because numba does not inline calls
    # made inside it: a helper per step passes its arrays with reference counting on every
    # point, which made the whole triangulation measurably slower.
    for k in range(n):
        i = ids[k]
        if i == i0 or i == i1 or i == i2:  # noqa: SIM109
            continue
        # A hull edge the point sees (strictly): the hash gives a nearby hull vertex.
        key = _hash_key(X[i], Y[i], fcx, fcy, hash_size)
        start = hull_start
        for j in range(hash_size):
            h = hull_hash[(key + j) % hash_size]
            if h != -1 and h != hull_next[h]:
                start = h
                break
        start = hull_prev[start]
        e = start
        while True:
            q = hull_next[e]
            if _orient(X, Y, e, q, i) < 0:
                break
            e = q
            if e == start:
                e = -1
                break
        if e == -1:
            # Not outside the hull: with exact keys only a duplicate point gets here.
            return empty, _FALLBACK
        t = _add_triangle(triangles, halfedges, n_tri, e, i, hull_next[e], -1, -1, hull_tri[e])
        n_tri += 3
        ar, ok = _legalize(
            t + 2, triangles, halfedges, X, Y, hull_start, hull_prev, hull_tri, stack
        )
        if not ok:
            return empty, _FALLBACK
        hull_tri[i] = ar
        hull_tri[e] = t
        # Walk forward along the hull, adding the triangles of every further visible edge.
        nn = hull_next[e]
        while True:
            q = hull_next[nn]
            if _orient(X, Y, nn, q, i) >= 0:
                break
            t = _add_triangle(triangles, halfedges, n_tri, nn, i, q, hull_tri[i], -1, hull_tri[nn])
            n_tri += 3
            ar, ok = _legalize(
                t + 2,
                triangles,
                halfedges,
                X,
                Y,
                hull_start,
                hull_prev,
                hull_tri,
                stack,
            )
            if not ok:
                return empty, _FALLBACK
            hull_tri[i] = ar
            hull_next[nn] = nn  # removed from the hull
            nn = q
        # And backward, when the first edge tried was already visible.
        if e == start:
            while True:
                q = hull_prev[e]
                if _orient(X, Y, q, e, i) >= 0:
                    break
                t = _add_triangle(
                    triangles, halfedges, n_tri, q, i, e, -1, hull_tri[e], hull_tri[q]
                )
                n_tri += 3
                _, ok = _legalize(
                    t + 2,
                    triangles,
                    halfedges,
                    X,
                    Y,
                    hull_start,
                    hull_prev,
                    hull_tri,
                    stack,
                )
                if not ok:
                    return empty, _FALLBACK
                hull_tri[q] = t
                hull_next[e] = e
                e = q
        hull_start = e
        hull_prev[i] = e
        hull_next[e] = i
        hull_prev[nn] = i
        hull_next[i] = nn
        hull_hash[_hash_key(X[i], Y[i], fcx, fcy, hash_size)] = i
        hull_hash[_hash_key(X[e], Y[e], fcx, fcy, hash_size)] = e
    return triangles[:n_tri].reshape(-1, 3).copy(), _OK
