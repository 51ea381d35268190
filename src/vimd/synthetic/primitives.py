"""Analytic shapes of the indoor scenes: the room (its inside), boxes, spheres and cylinders.

World frame: z up (gravity along -z), metres. Every primitive answers, for a batch of rays
``o + t d`` (``o (3,)`` one origin, ``d (N, 3)`` directions that need not be unit length) or of
points:

* :meth:`Primitive.intersect` -> ``t (N,)``, the smallest ``t > eps`` of a hit (``inf`` if none);
* :meth:`Primitive.normal` -> ``(N, 3)`` unit outward normals at surface points;
* :meth:`Primitive.albedo` -> ``(N, 3)`` RGB reflectance in [0, 1] at surface points (its
  :class:`~vimd.synthetic.texture.Texture`);
* :meth:`Primitive.signed_distance` -> ``(N,)`` distance to the free space border.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vimd.synthetic.texture import Texture

EPS = 1e-6


class Primitive:
    """Base class: ray intersection, normals and albedo of one analytic shape."""

    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:  # pragma: no cover
        """``t (N,)`` of the first hit with ``t > eps`` along ``origin + t * dirs``; inf if none."""
        raise NotImplementedError

    def normal(self, points: np.ndarray) -> np.ndarray:  # pragma: no cover
        """Unit normals ``(N, 3)`` facing out of the solid (into the room for :class:`Room`)."""
        raise NotImplementedError

    def signed_distance(self, points: np.ndarray) -> np.ndarray:  # pragma: no cover
        """Approximate signed distance ``(N,)`` from points ``(N, 3)`` to the free space border
        (positive in free space), used to keep cameras away from surfaces."""
        raise NotImplementedError

    def albedo(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """RGB reflectance ``(N, 3)`` at surface points ``(N, 3)`` (normals ``(N, 3)`` optional)."""
        return self.texture(points, normals)


def _slab(
    origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Entry/exit ``t`` of rays through the axis-aligned box ``[lo, hi]`` (slab method)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo[None] - origin[None]) * inv
        t2 = (hi[None] - origin[None]) * inv
    # A zero direction component gives +-inf (or nan if the origin lies on the slab plane);
    # nan means "inside that slab for every t", so replace it with the unbounded interval.
    tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    tmax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
    return tmin.max(axis=1), tmax.min(axis=1)


def _bounding_sphere_hits(
    origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float
) -> np.ndarray:
    """Mask ``(N,)`` of rays that meet the sphere ``(center, radius)`` in front of the origin.

    Used to cull rays before the more expensive exact tests of boxes and cylinders.
    """
    oc = origin - center
    a = np.einsum("ij,ij->i", dirs, dirs)
    b = dirs @ oc
    disc = b * b - a * (oc @ oc - radius * radius)
    return (disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0.0)) > 0)


@dataclass
class Room(Primitive):
    """The inside of the axis-aligned box ``[lo, hi]``: floor, ceiling and four walls.

    Each of the six faces has its own texture (``textures[k]`` for faces ordered
    ``-x, +x, -y, +y, floor (-z), ceiling (+z)``).
    """

    lo: np.ndarray
    hi: np.ndarray
    textures: list[Texture]

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float64)
        self.hi = np.asarray(self.hi, dtype=np.float64)
        if np.any(self.hi <= self.lo):
            raise ValueError(f"Room needs hi > lo per axis, got lo={self.lo}, hi={self.hi}")
        if len(self.textures) != 6:
            raise ValueError(f"Room needs 6 face textures, got {len(self.textures)}")

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        # From inside, every ray leaves through exactly one face: the exit t of the slab test.
        _, t_exit = _slab(origin, dirs, self.lo, self.hi)
        return np.where(t_exit > EPS, t_exit, np.inf)

    def face_index(self, points: np.ndarray) -> np.ndarray:
        """Face ``(N,)`` in 0..5 (order of :attr:`textures`) nearest to each point."""
        d = np.concatenate([points - self.lo[None], self.hi[None] - points], axis=1)  # (N, 6)
        # columns: -x -y -z +x +y +z -> reorder to -x +x -y +y -z +z
        d = d[:, [0, 3, 1, 4, 2, 5]]
        return np.argmin(np.abs(d), axis=1)

    def normal(self, points: np.ndarray) -> np.ndarray:
        inward = np.array(
            [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
        )
        return inward[self.face_index(points)]

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        return np.minimum(
            (points - self.lo[None]).min(axis=1), (self.hi[None] - points).min(axis=1)
        )

    def albedo(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        face = self.face_index(points)
        out = np.empty((points.shape[0], 3))
        for k, tex in enumerate(self.textures):
            sel = face == k
            if np.any(sel):
                out[sel] = tex(points[sel], None if normals is None else normals[sel])
        return out


@dataclass
class Box(Primitive):
    """A box with centre ``center``, half extents ``half``, rotated by ``yaw`` about world z."""

    center: np.ndarray
    half: np.ndarray
    yaw: float
    texture: Texture

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64)
        self.half = np.asarray(self.half, dtype=np.float64)
        if np.any(self.half <= 0):
            raise ValueError(f"Box half extents must be > 0, got {self.half}")
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        self.R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # local -> world

    def _to_local(self, points: np.ndarray) -> np.ndarray:
        return (points - self.center[None]) @ self.R

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        t = np.full(dirs.shape[0], np.inf)
        cand = _bounding_sphere_hits(
            origin, dirs, self.center, float(np.linalg.norm(self.half)) + 1e-6
        )
        if not np.any(cand):
            return t
        o = (origin - self.center) @ self.R
        d = dirs[cand] @ self.R
        t_near, t_far = _slab(o, d, -self.half, self.half)
        hit = (t_near <= t_far) & (t_near > EPS)
        t[cand] = np.where(hit, t_near, np.inf)
        return t

    def normal(self, points: np.ndarray) -> np.ndarray:
        local = self._to_local(points) / self.half[None]
        axis = np.argmax(np.abs(local), axis=1)
        n_local = np.zeros_like(local)
        n_local[np.arange(len(axis)), axis] = np.sign(local[np.arange(len(axis)), axis])
        return n_local @ self.R.T

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        q = np.abs(self._to_local(points)) - self.half[None]
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        return outside + inside


@dataclass
class Sphere(Primitive):
    """A sphere of centre ``center`` and radius ``radius``."""

    center: np.ndarray
    radius: float
    texture: Texture

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64)
        if self.radius <= 0:
            raise ValueError(f"Sphere radius must be > 0, got {self.radius}")

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        oc = origin - self.center
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        c = oc @ oc - self.radius**2
        disc = b * b - a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        t = np.where(t0 > EPS, t0, np.where(t1 > EPS, t1, np.inf))
        return np.where(disc >= 0, t, np.inf)

    def normal(self, points: np.ndarray) -> np.ndarray:
        n = points - self.center[None]
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points - self.center[None], axis=1) - self.radius


@dataclass
class Cylinder(Primitive):
    """A vertical solid cylinder: axis through ``(cx, cy)``, ``z`` in ``[z0, z1]``, with caps."""

    center_xy: np.ndarray
    radius: float
    z0: float
    z1: float
    texture: Texture

    def __post_init__(self) -> None:
        self.center_xy = np.asarray(self.center_xy, dtype=np.float64)
        if self.radius <= 0 or self.z1 <= self.z0:
            raise ValueError(
                f"Cylinder needs radius > 0 and z1 > z0, got r={self.radius}, "
                f"z=[{self.z0}, {self.z1}]"
            )

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        t = np.full(dirs.shape[0], np.inf)
        center = np.array([*self.center_xy, 0.5 * (self.z0 + self.z1)])
        bound = float(np.hypot(self.radius, 0.5 * (self.z1 - self.z0))) + 1e-6
        cand = _bounding_sphere_hits(origin, dirs, center, bound)
        if np.any(cand):
            t[cand] = self._intersect_exact(origin, dirs[cand])
        return t

    def _intersect_exact(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        ox, oy = origin[0] - self.center_xy[0], origin[1] - self.center_xy[1]
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        z_side = origin[2] + t_side * dz
        side_ok = (
            (disc >= 0) & (a > 1e-12) & (t_side > EPS) & (z_side >= self.z0) & (z_side <= self.z1)
        )
        t_best = np.where(side_ok, t_side, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for zc in (self.z0, self.z1):
                t_cap = (zc - origin[2]) / dz
                px = ox + t_cap * dx
                py = oy + t_cap * dy
                cap_ok = np.isfinite(t_cap) & (t_cap > EPS) & (px * px + py * py <= self.radius**2)
                t_best = np.where(cap_ok & (t_cap < t_best), t_cap, t_best)
        return t_best

    def normal(self, points: np.ndarray) -> np.ndarray:
        rel = points[:, :2] - self.center_xy[None]
        r = np.linalg.norm(rel, axis=1)
        n = np.zeros_like(points)
        n[:, :2] = rel / np.maximum(r, 1e-12)[:, None]
        # Points on a cap are closer to the cap plane than to the side surface.
        d_side = np.abs(r - self.radius)
        d_bot = np.abs(points[:, 2] - self.z0)
        d_top = np.abs(points[:, 2] - self.z1)
        cap = np.minimum(d_bot, d_top) < d_side
        n[cap] = 0.0
        n[cap, 2] = np.where(d_top[cap] < d_bot[cap], 1.0, -1.0)
        return n

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        r = np.linalg.norm(points[:, :2] - self.center_xy[None], axis=1) - self.radius
        zc = 0.5 * (self.z0 + self.z1)
        h = np.abs(points[:, 2] - zc) - 0.5 * (self.z1 - self.z0)
        q = np.stack([r, h], axis=1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
