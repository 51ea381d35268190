"""Compiled (numba) ray casting and shading of :mod:`vimd.synthetic.scene` scenes.

The numpy methods of the primitives (:meth:`~vimd.synthetic.primitives.Primitive.intersect`,
``normal``, ``albedo``) evaluate every primitive on every ray and allocate a dozen temporary
arrays per primitive; with 20-60 primitives (cluttered desks) that is most of the generator's
time. Here a scene is packed once per frame into flat arrays (:func:`pack_scene`) and one
compiled loop per pixel finds the first hit, its normal, its albedo and its shading, without
temporaries. Two things make it cheap:

* **tile culling**: the image is cut into 16 x 16 pixel tiles; a primitive is tested on a
  tile's rays only if its bounding sphere meets the tile's bounding cone of rays;
* **per-ray bounding spheres** in front of the exact box and cylinder tests, as in numpy.

Every formula repeats the numpy code's arithmetic in the same order (IEEE float64, no
fast-math), so the output equals the numpy renderer's to the last bit except where numpy's
BLAS products (``dirs @ R``) round differently, which moves hits by ~1e-16 m and, in practice,
never changes a stored value: the demo world's files are byte-identical
(``tests/test_synthetic_randomize.py`` checks a frame against the numpy path).

Primitive codes: 0 room, 1 box, 2 sphere, 3 cylinder. Texture patterns: 0 checker, 1 tiles,
2 stripes, 3 noise (the order of :attr:`~vimd.synthetic.texture.Texture.PATTERNS`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vimd.synthetic.primitives import EPS, Box, Cylinder, Room, Sphere
from vimd.synthetic.scene import Scene
from vimd.synthetic.texture import Texture

TILE = 16
_KINDS = {Room: 0, Box: 1, Sphere: 2, Cylinder: 3}


def packable(scene: Scene) -> bool:
    """Whether every primitive and texture is one of the built-in types (else: numpy path)."""
    for k, p in enumerate(scene.primitives):
        if type(p) not in _KINDS or (k == 0) != (type(p) is Room):
            return False
        textures = p.textures if isinstance(p, Room) else [p.texture]
        if any(type(t) is not Texture for t in textures):
            return False
    return True


def _seed_mix(seed: int) -> int:
    """The seed term of :func:`vimd.synthetic.texture._hash3` (Python integers, as there)."""
    return (seed * 2654435761) & 0xFFFFFFFF


def _pack_texture(tex: Texture) -> tuple[np.ndarray, np.ndarray]:
    d1 = tex.direction / np.linalg.norm(tex.direction)
    d2 = np.cross(d1, np.array([0.3, 0.5, 0.8]))
    d2 /= np.linalg.norm(d2) + 1e-12
    f = np.zeros(20)
    f[0:3], f[3:6] = tex.color_a, tex.color_b
    f[6], f[7], f[8] = tex.cell, tex.noise_scale, tex.noise_amount
    f[9:12], f[12:15], f[15:18] = tex.offset, d1, d2
    i = np.array(
        [
            Texture.PATTERNS.index(tex.pattern),
            # value_noise seeds: the modulation's two octaves, the blotch pattern's two.
            _seed_mix(tex.seed),
            _seed_mix(tex.seed + 7919),
            _seed_mix(tex.seed + 101),
            _seed_mix(tex.seed + 101 + 7919),
        ],
        dtype=np.int64,
    )
    return f, i


def pack_scene(scene: Scene) -> tuple[np.ndarray, ...]:
    """Flat arrays of a scene: ``kind (P,)``, ``geom (P, 16)``, ``bound (P, 4)``,
    ``tex_f (T, 20)``, ``tex_i (T, 5)``, ``tex_of (P,)`` (first texture of each primitive),
    ``lights (L, 7)`` (position, colour, falloff)."""
    P = len(scene.primitives)
    kind = np.zeros(P, np.int64)
    geom = np.zeros((P, 16))
    bound = np.zeros((P, 4))
    tex_of = np.zeros(P, np.int64)
    tex_f, tex_i = [], []
    for k, prim in enumerate(scene.primitives):
        kind[k] = _KINDS[type(prim)]
        tex_of[k] = len(tex_f)
        if isinstance(prim, Room):
            geom[k, 0:3], geom[k, 3:6] = prim.lo, prim.hi
            bound[k] = [0.0, 0.0, 0.0, np.inf]
            textures = prim.textures
        elif isinstance(prim, Box):
            geom[k, 0:3], geom[k, 3:6] = prim.center, prim.half
            geom[k, 6:15] = prim.R.ravel()
            bound[k, :3] = prim.center
            bound[k, 3] = float(np.linalg.norm(prim.half)) + 1e-6
            textures = [prim.texture]
        elif isinstance(prim, Sphere):
            geom[k, 0:3], geom[k, 3] = prim.center, prim.radius
            bound[k, :3], bound[k, 3] = prim.center, prim.radius
            textures = [prim.texture]
        else:
            assert isinstance(prim, Cylinder)
            geom[k, 0:2] = prim.center_xy
            geom[k, 2], geom[k, 3], geom[k, 4] = prim.radius, prim.z0, prim.z1
            bound[k, :3] = [*prim.center_xy, 0.5 * (prim.z0 + prim.z1)]
            bound[k, 3] = float(np.hypot(prim.radius, 0.5 * (prim.z1 - prim.z0))) + 1e-6
            textures = [prim.texture]
        for tex in textures:
            f, i = _pack_texture(tex)
            tex_f.append(f)
            tex_i.append(i)
    lights = np.array(
        [[*light.position, *light.color, light.falloff] for light in scene.lights]
    ).reshape(-1, 7)
    return kind, geom, bound, np.stack(tex_f), np.stack(tex_i), tex_of, lights


# ---------------------------------------------------------------------------------------------
# Kernels (compiled; numpy's arithmetic order, see the module docstring)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, error_model="numpy")
def _hash3(ix: int, iy: int, iz: int, seed_mix: int) -> float:  # pragma: no cover - compiled
    m = np.uint64(0xFFFFFFFF)
    a = ((np.uint64(ix & 0xFFFFFFFF) * np.uint64(73856093)) & m) ^ (
        (np.uint64(iy & 0xFFFFFFFF) * np.uint64(19349663)) & m
    )
    h = a ^ ((np.uint64(iz & 0xFFFFFFFF) * np.uint64(83492791)) & m) ^ np.uint64(seed_mix)
    h ^= h >> np.uint64(13)
    h = (h * np.uint64(1274126177)) & m
    h ^= h >> np.uint64(16)
    return float(h & np.uint64(0xFFFFFF)) / float(0x1000000)


@njit(cache=True, nogil=True, error_model="numpy")
def _value_noise2(
    x: float, y: float, z: float, scale: float, seed0: int, seed1: int
) -> float:  # pragma: no cover - compiled
    """:func:`vimd.synthetic.texture.value_noise` with two octaves at one point."""
    total = 0.0
    amp = 1.0
    norm = 0.0
    for octave in range(2):
        # scale / 2**octave, as in numpy (exact either way; no pow call per pixel).
        s = scale if octave == 0 else scale / 2.0
        seed = seed0 if octave == 0 else seed1
        px, py, pz = x / s, y / s, z / s
        fx0, fy0, fz0 = math.floor(px), math.floor(py), math.floor(pz)
        fx, fy, fz = px - fx0, py - fy0, pz - fz0
        fx = fx * fx * (3.0 - 2.0 * fx)
        fy = fy * fy * (3.0 - 2.0 * fy)
        fz = fz * fz * (3.0 - 2.0 * fz)
        ix, iy, iz = int(fx0), int(fy0), int(fz0)
        acc = 0.0
        for dx in range(2):
            wx = fx if dx else 1.0 - fx
            for dy in range(2):
                wy = fy if dy else 1.0 - fy
                for dz in range(2):
                    wz = fz if dz else 1.0 - fz
                    acc += wx * wy * wz * _hash3(ix + dx, iy + dy, iz + dz, seed)
        total += amp * acc
        norm += amp
        amp *= 0.5
    return total / norm


@njit(cache=True, nogil=True, error_model="numpy")
def _albedo(
    x: float,
    y: float,
    z: float,
    nx: float,
    ny: float,
    nz: float,
    tf: np.ndarray,
    ti: np.ndarray,
    row: int,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:meth:`vimd.synthetic.texture.Texture.__call__` at one point (normal given), texture
    ``row`` of the packed tables (rows are indexed in place: no per-pixel array views)."""
    px, py, pz = x + tf[row, 9], y + tf[row, 10], z + tf[row, 11]
    cell = tf[row, 6]
    pattern = ti[row, 0]
    if pattern == 0 or pattern == 1:
        q = (
            np.int64(math.floor(px / cell + 1e-4))
            + np.int64(math.floor(py / cell + 1e-4))
            + np.int64(math.floor(pz / cell + 1e-4))
        )
        m = float(q & 1)
        if pattern == 1:
            m = m * 0.6 + 0.2
            ax, ay, az = abs(nx), abs(ny), abs(nz)
            across = 0 if (ax >= ay and ax >= az) else (1 if ay >= az else 2)
            grout = False
            for k in range(3):
                c = px if k == 0 else (py if k == 1 else pz)
                fr = c / cell - math.floor(c / cell)
                if k != across and min(fr, 1.0 - fr) < 0.04:
                    grout = True
            if grout:
                m = -0.6
    elif pattern == 2:
        s1 = math.floor((px * tf[row, 12] + py * tf[row, 13] + pz * tf[row, 14]) / cell)
        s2 = math.floor((px * tf[row, 15] + py * tf[row, 16] + pz * tf[row, 17]) / (1.7 * cell))
        m = float((s1 + s2) % 2.0)
    else:
        m = 1.0 if _value_noise2(px, py, pz, cell * 2.0, ti[row, 3], ti[row, 4]) > 0.5 else 0.0
    n = _value_noise2(px, py, pz, tf[row, 7], ti[row, 1], ti[row, 2])
    mod = 1.0 + tf[row, 8] * (2.0 * n - 1.0)
    for c in range(3):
        base = tf[row, c] * 0.25 if m < 0 else tf[row, c] * (1.0 - m) + tf[row, 3 + c] * m
        v = base * mod
        out[c] = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _slab_axis(
    o: float, d: float, lo: float, hi: float, t_near: float, t_far: float
) -> tuple[float, float]:  # pragma: no cover - compiled
    """One axis of the slab test (the numpy ``_slab``, NaN = inside that slab for every t)."""
    inv = 1.0 / d
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    if np.isnan(t1):
        return t_near, t_far
    return max(t_near, min(t1, t2)), min(t_far, max(t1, t2))


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sphere_hit(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    cx: float,
    cy: float,
    cz: float,
    r: float,
) -> tuple[bool, float, float, float]:  # pragma: no cover - compiled
    """Bounding-sphere test; returns (hit, a, b, disc) as the numpy helpers compute them."""
    ocx, ocy, ocz = ox - cx, oy - cy, oz - cz
    a = dx * dx + dy * dy + dz * dz
    b = dx * ocx + dy * ocy + dz * ocz
    disc = b * b - a * ((ocx * ocx + ocy * ocy + ocz * ocz) - r * r)
    hit = disc >= 0 and (-b + math.sqrt(max(disc, 0.0))) > 0
    return hit, a, b, disc


@njit(cache=True, nogil=True, error_model="numpy")
def _intersect(
    kind: int,
    g: np.ndarray,
    bound: np.ndarray,
    q: int,
    o: np.ndarray,
    dx: float,
    dy: float,
    dz: float,
) -> float:  # pragma: no cover - compiled
    """``t`` of the first hit of the ray ``o + t (dx, dy, dz)`` with primitive ``q``.

    ``g`` is the packed geometry table; rows are indexed in place (a per-pixel array view
    would cost reference counting).
    """
    if kind == 0:
        t_near, t_far = _slab_axis(o[0], dx, g[q, 0], g[q, 3], -np.inf, np.inf)
        t_near, t_far = _slab_axis(o[1], dy, g[q, 1], g[q, 4], t_near, t_far)
        t_near, t_far = _slab_axis(o[2], dz, g[q, 2], g[q, 5], t_near, t_far)
        return t_far if t_far > EPS else np.inf
    if kind == 2:
        _, a, b, disc = _sphere_hit(
            o[0], o[1], o[2], dx, dy, dz, g[q, 0], g[q, 1], g[q, 2], g[q, 3]
        )
        if disc < 0:
            return np.inf
        sq = math.sqrt(max(disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        return t0 if t0 > EPS else (t1 if t1 > EPS else np.inf)
    hit, _, _, _ = _sphere_hit(
        o[0], o[1], o[2], dx, dy, dz, bound[q, 0], bound[q, 1], bound[q, 2], bound[q, 3]
    )
    if not hit:
        return np.inf
    if kind == 1:
        # Local frame: (o - c) @ R and d @ R (R = g[q, 6:15] row-major, local -> world).
        rx, ry, rz = o[0] - g[q, 0], o[1] - g[q, 1], o[2] - g[q, 2]
        t_near, t_far = -np.inf, np.inf
        for j in range(3):
            lo_j = rx * g[q, 6 + j] + ry * g[q, 9 + j] + rz * g[q, 12 + j]
            ld_j = dx * g[q, 6 + j] + dy * g[q, 9 + j] + dz * g[q, 12 + j]
            t_near, t_far = _slab_axis(lo_j, ld_j, -g[q, 3 + j], g[q, 3 + j], t_near, t_far)
        return t_near if (t_near <= t_far and t_near > EPS) else np.inf
    # Cylinder (the numpy _intersect_exact).
    ox, oy = o[0] - g[q, 0], o[1] - g[q, 1]
    r, z0, z1 = g[q, 2], g[q, 3], g[q, 4]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r**2
    disc = b * b - a * c
    t_side = (-b - math.sqrt(max(disc, 0.0))) / a
    z_side = o[2] + t_side * dz
    ok = disc >= 0 and a > 1e-12 and t_side > EPS and z_side >= z0 and z_side <= z1
    t_best = t_side if ok else np.inf
    for cap in range(2):
        zc = z0 if cap == 0 else z1
        t_cap = (zc - o[2]) / dz
        px = ox + t_cap * dx
        py = oy + t_cap * dy
        if np.isfinite(t_cap) and t_cap > EPS and px * px + py * py <= r**2 and t_cap < t_best:
            t_best = t_cap
    return t_best


@njit(cache=True, nogil=True, error_model="numpy")
def _normal(
    kind: int, g: np.ndarray, q: int, px: float, py: float, pz: float
) -> tuple[float, float, float, int]:  # pragma: no cover - compiled
    """Unit normal at the surface point ``p`` of primitive ``q``, and the room face (0-5)."""
    if kind == 0:
        best = 0
        best_d = np.inf
        # Faces -x, +x, -y, +y, -z, +z; the first smallest distance wins, as np.argmin.
        for face in range(6):
            axis = face // 2
            c = px if axis == 0 else (py if axis == 1 else pz)
            dist = c - g[q, axis] if face % 2 == 0 else g[q, 3 + axis] - c
            if abs(dist) < best_d:
                best_d = abs(dist)
                best = face
        sign = 1.0 if best % 2 == 0 else -1.0
        axis = best // 2
        return (
            sign if axis == 0 else 0.0,
            sign if axis == 1 else 0.0,
            sign if axis == 2 else 0.0,
            best,
        )
    if kind == 1:
        axis = 0
        best_v = -1.0
        value = 0.0
        rx, ry, rz = px - g[q, 0], py - g[q, 1], pz - g[q, 2]
        for j in range(3):
            local = (rx * g[q, 6 + j] + ry * g[q, 9 + j] + rz * g[q, 12 + j]) / g[q, 3 + j]
            if abs(local) > best_v:  # the first largest, as np.argmax
                best_v = abs(local)
                axis = j
                value = local
        s = 1.0 if value > 0 else (-1.0 if value < 0 else 0.0)
        # n_local @ R.T: row k of R times the one non-zero entry.
        return s * g[q, 6 + axis], s * g[q, 9 + axis], s * g[q, 12 + axis], 0
    if kind == 2:
        vx, vy, vz = px - g[q, 0], py - g[q, 1], pz - g[q, 2]
        norm = math.sqrt(vx * vx + vy * vy + vz * vz)
        return vx / norm, vy / norm, vz / norm, 0
    rx, ry = px - g[q, 0], py - g[q, 1]
    r = math.sqrt(rx * rx + ry * ry)
    rr = max(r, 1e-12)
    d_side = abs(r - g[q, 2])
    d_bot = abs(pz - g[q, 3])
    d_top = abs(pz - g[q, 4])
    if min(d_bot, d_top) < d_side:
        return 0.0, 0.0, (1.0 if d_top < d_bot else -1.0), 0
    return rx / rr, ry / rr, 0.0, 0


@njit(cache=True, nogil=True, error_model="numpy")
def _cull(
    origin: np.ndarray,
    dirs: np.ndarray,
    height: int,
    width: int,
    bound: np.ndarray,
    tile: int,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Per tile, the primitives whose bounding sphere meets the tile's cone of rays.

    Returns ``count (n_tiles,)`` and ``ids (n_tiles, P)`` (primitive 0, the room, always).
    """
    ty, tx = (height + tile - 1) // tile, (width + tile - 1) // tile
    P = bound.shape[0]
    count = np.zeros(ty * tx, np.int64)
    ids = np.zeros((ty * tx, P), np.int64)
    axis = np.empty(3)
    for a in range(ty):
        for b in range(tx):
            t = a * tx + b
            y0, y1 = a * tile, min((a + 1) * tile, height) - 1
            x0, x1 = b * tile, min((b + 1) * tile, width) - 1
            # Cone axis: the mean of the four corner directions (normalised); half-angle:
            # the largest angle to a corner (rays of a pinhole tile lie inside that cone).
            axis[:] = 0.0
            for yy, xx in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)):
                k = yy * width + xx
                dn = math.sqrt(dirs[k, 0] ** 2 + dirs[k, 1] ** 2 + dirs[k, 2] ** 2)
                for c in range(3):
                    axis[c] += dirs[k, c] / dn
            an = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
            for c in range(3):
                axis[c] /= an
            cos_half = 1.0
            for yy, xx in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)):
                k = yy * width + xx
                dn = math.sqrt(dirs[k, 0] ** 2 + dirs[k, 1] ** 2 + dirs[k, 2] ** 2)
                cs = (dirs[k, 0] * axis[0] + dirs[k, 1] * axis[1] + dirs[k, 2] * axis[2]) / dn
                cos_half = min(cos_half, cs)
            half = math.acos(max(-1.0, min(1.0, cos_half))) + 1e-3
            for p in range(P):
                r = bound[p, 3]
                vx = bound[p, 0] - origin[0]
                vy = bound[p, 1] - origin[1]
                vz = bound[p, 2] - origin[2]
                dist = math.sqrt(vx * vx + vy * vy + vz * vz)
                keep = True
                if not np.isinf(r) and dist > r:
                    # Angle between the axis and the centre, minus the sphere's angular radius.
                    ca = (vx * axis[0] + vy * axis[1] + vz * axis[2]) / dist
                    ang = math.acos(max(-1.0, min(1.0, ca)))
                    keep = ang - math.asin(min(1.0, r / dist)) <= half
                if keep:
                    ids[t, count[t]] = p
                    count[t] += 1
    return count, ids


@njit(cache=True, nogil=True, error_model="numpy")
def _render_kernel(
    origin: np.ndarray,
    dirs: np.ndarray,
    height: int,
    width: int,
    kind: np.ndarray,
    geom: np.ndarray,
    bound: np.ndarray,
    tex_f: np.ndarray,
    tex_i: np.ndarray,
    tex_of: np.ndarray,
    lights: np.ndarray,
    ambient: float,
    tile: int,
    t_out: np.ndarray,
    index_out: np.ndarray,
    color_out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    count, ids = _cull(origin, dirs, height, width, bound, tile)
    tx = (width + tile - 1) // tile
    alb = np.empty(3)
    for k in range(height * width):
        t_tile = (k // width // tile) * tx + (k % width) // tile
        dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
        best_t = np.inf
        best = -1
        for j in range(count[t_tile]):
            q = ids[t_tile, j]
            t = _intersect(kind[q], geom, bound, q, origin, dx, dy, dz)
            if t < best_t:  # strict: the first of equal hits wins, as np.argmin
                best_t = t
                best = q
        t_out[k] = best_t
        index_out[k] = best
        if best < 0:
            continue
        px = origin[0] + best_t * dx
        py = origin[1] + best_t * dy
        pz = origin[2] + best_t * dz
        nx, ny, nz, face = _normal(kind[best], geom, best, px, py, pz)
        tex = tex_of[best] + (face if kind[best] == 0 else 0)
        _albedo(px, py, pz, nx, ny, nz, tex_f, tex_i, tex, alb)
        s0 = s1 = s2 = ambient
        for li in range(lights.shape[0]):
            lx = lights[li, 0] - px
            ly = lights[li, 1] - py
            lz = lights[li, 2] - pz
            dist2 = lx * lx + ly * ly + lz * lz
            lam = max((nx * lx + ny * ly + nz * lz) / math.sqrt(dist2), 0.0)
            w = lam / (1.0 + lights[li, 6] * dist2)
            s0 += w * lights[li, 3]
            s1 += w * lights[li, 4]
            s2 += w * lights[li, 5]
        color_out[k, 0] = alb[0] * s0
        color_out[k, 1] = alb[1] * s1
        color_out[k, 2] = alb[2] * s2


def cast_and_shade(
    scene: Scene,
    origin: np.ndarray,
    dirs: np.ndarray,
    height: int,
    width: int,
    packed: tuple[np.ndarray, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits and linear colour of the row-major pixel rays ``dirs (H*W, 3)``.

    Returns ``t (H*W,)`` (inf for a miss), ``index (H*W,)`` of the primitive hit (-1 for a
    miss) and ``color (H*W, 3)`` (albedo x shading, before exposure and gamma). ``packed``:
    :func:`pack_scene` of ``scene`` computed beforehand (once per sequence).
    """
    kind, geom, bound, tex_f, tex_i, tex_of, lights = packed or pack_scene(scene)
    n = height * width
    t = np.empty(n)
    index = np.empty(n, np.int64)
    color = np.zeros((n, 3))
    _render_kernel(
        np.ascontiguousarray(origin, dtype=np.float64),
        np.ascontiguousarray(dirs, dtype=np.float64),
        height,
        width,
        kind,
        geom,
        bound,
        tex_f,
        tex_i,
        tex_of,
        lights,
        float(scene.ambient),
        TILE,
        t,
        index,
        color,
    )
    return t, index, color
