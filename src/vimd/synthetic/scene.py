"""Analytic indoor scenes: a room with boxes, spheres and cylinders, with procedural textures.

World frame: z up (gravity along -z), metres. Every primitive answers three questions for a
batch of rays ``o + t d`` (``o (3,)`` one origin, ``d (N, 3)`` directions that need not be unit
length):

* :meth:`Primitive.intersect` -> ``t (N,)``, the smallest ``t > eps`` of a hit (``inf`` if none);
* :meth:`Primitive.normal` -> ``(N, 3)`` unit outward normals at surface points;
* :meth:`Primitive.albedo` -> ``(N, 3)`` RGB reflectance in [0, 1] at surface points.

Textures are *solid* (functions of the world point), so a surface point looks the same from
every view: this is what makes the rendered sequences photometrically consistent for
multi-view warping. Each texture mixes two colours with a pattern that has sharp corners
(checker, tiles, stripes) and modulates the result with fractal value noise, so no surface is
flat-coloured and corner detectors find features everywhere.

:func:`random_scene` builds a seeded room of 4-6 m with furniture-like objects standing on
the floor, one or two point lights, and random textures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EPS = 1e-6


# ---------------------------------------------------------------------------------------------
# Procedural textures
# ---------------------------------------------------------------------------------------------


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) on the integer lattice (vectorised)."""
    # Integer mixing (a cheap PCG-like hash): wrap-around arithmetic in uint32 is intended.
    h = (
        ix.astype(np.uint32) * np.uint32(73856093)
        ^ iy.astype(np.uint32) * np.uint32(19349663)
        ^ iz.astype(np.uint32) * np.uint32(83492791)
        ^ np.uint32((seed * 2654435761) & 0xFFFFFFFF)
    )
    h ^= h >> np.uint32(13)
    h *= np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return (h & np.uint32(0xFFFFFF)).astype(np.float64) / float(0x1000000)


def value_noise(points: np.ndarray, scale: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal 3-D value noise in [0, 1].

    Args:
        points: ``(N, 3)`` world points.
        scale: size in metres of the coarsest lattice cell.
        seed: lattice seed.
        octaves: number of octaves (each half the cell size, half the amplitude).

    Returns:
        ``(N,)`` noise values, smooth in space.
    """
    total = np.zeros(points.shape[0])
    amp, norm = 1.0, 0.0
    with np.errstate(over="ignore"):
        for octave in range(octaves):
            p = points / (scale / 2**octave)
            i0 = np.floor(p)
            f = p - i0
            f = f * f * (3.0 - 2.0 * f)  # smoothstep: continuous derivative across cells
            i0 = i0.astype(np.int64)
            acc = np.zeros(points.shape[0])
            for dx in (0, 1):
                wx = f[:, 0] if dx else 1.0 - f[:, 0]
                for dy in (0, 1):
                    wy = f[:, 1] if dy else 1.0 - f[:, 1]
                    for dz in (0, 1):
                        wz = f[:, 2] if dz else 1.0 - f[:, 2]
                        acc += (
                            wx
                            * wy
                            * wz
                            * _hash3(
                                i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed + 7919 * octave
                            )
                        )
            total += amp * acc
            norm += amp
            amp *= 0.5
    return total / norm


@dataclass
class Texture:
    """A solid texture: two colours mixed by a sharp pattern, modulated by value noise.

    Attributes:
        color_a, color_b: ``(3,)`` RGB in [0, 1].
        pattern: ``"checker"`` (3-D checkerboard), ``"tiles"`` (checker with dark grout lines),
            ``"stripes"`` (plaid of bands along ``direction`` and a second direction) or
            ``"noise"`` (thresholded blotches).
        cell: pattern period in metres.
        noise_scale: coarsest value-noise cell in metres.
        noise_amount: how strongly the noise darkens/brightens (0 = none).
        direction: ``(3,)`` stripe direction.
        offset: ``(3,)`` shifts the pattern so that neighbouring objects do not line up.
        seed: noise seed.
    """

    color_a: np.ndarray
    color_b: np.ndarray
    pattern: str = "checker"
    cell: float = 0.25
    noise_scale: float = 0.3
    noise_amount: float = 0.35
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    seed: int = 0

    PATTERNS = ("checker", "tiles", "stripes", "noise")

    def __post_init__(self) -> None:
        if self.pattern not in self.PATTERNS:
            raise ValueError(f"Texture.pattern={self.pattern!r}; expected one of {self.PATTERNS}")
        if self.cell <= 0:
            raise ValueError(f"Texture.cell must be > 0, got {self.cell}")

    def __call__(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Albedo ``(N, 3)`` in [0, 1] at world points ``(N, 3)``.

        ``normals (N, 3)`` (optional) let the ``tiles`` pattern draw grout lines only along the
        surface's own directions.
        """
        p = points + self.offset
        # Tiny bias keeps points lying exactly on a cell boundary (axis-aligned walls at
        # integer multiples of the cell) from flickering between the two colours.
        q = np.floor(p / self.cell + 1e-4).astype(np.int64)
        if self.pattern == "checker":
            m = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float64)
        elif self.pattern == "tiles":
            m = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float64) * 0.6 + 0.2
            frac = p / self.cell - np.floor(p / self.cell)
            # Grout: near a cell border along a direction that runs along the surface. The
            # axis most aligned with the normal crosses the surface, so it is ignored; without
            # normals only crossings of two borders are marked.
            near = np.minimum(frac, 1.0 - frac) < 0.04
            if normals is not None:
                across = np.argmax(np.abs(normals), axis=1)
                near[np.arange(len(near)), across] = False
                grout = near.any(axis=1)
            else:
                grout = near.sum(axis=1) >= 2
            m = np.where(grout, -0.6, m)
        elif self.pattern == "stripes":
            # Two crossing band families (plaid): single bands would have no corners.
            d1 = self.direction / np.linalg.norm(self.direction)
            d2 = np.cross(d1, np.array([0.3, 0.5, 0.8]))
            d2 /= np.linalg.norm(d2) + 1e-12
            s1 = np.floor(p @ d1 / self.cell)
            s2 = np.floor(p @ d2 / (1.7 * self.cell))
            m = ((s1 + s2) % 2).astype(np.float64)
        else:  # noise blotches with sharp contours
            m = (value_noise(p, self.cell * 2.0, self.seed + 101, octaves=2) > 0.5).astype(
                np.float64
            )
        m = m[:, None]
        base = self.color_a[None] * (1.0 - m) + self.color_b[None] * m
        base = np.where(m < 0, self.color_a[None] * 0.25, base)
        n = value_noise(p, self.noise_scale, self.seed, octaves=2)
        mod = 1.0 + self.noise_amount * (2.0 * n - 1.0)
        return np.clip(base * mod[:, None], 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Primitives
# ---------------------------------------------------------------------------------------------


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


@dataclass
class Light:
    """A point light: world position ``(3,)``, RGB intensity ``(3,)`` and distance falloff."""

    position: np.ndarray
    color: np.ndarray
    falloff: float = 0.05  # intensity / (1 + falloff * r^2)


@dataclass
class Scene:
    """Primitives (``primitives[0]`` is the :class:`Room`), lights and ambient light.

    ``camera_box`` (``(2, 3)`` lower/upper corner, optional) confines the camera path to a
    region (e.g. in front of a cluttered table) and ``anchors`` (``(M, 3)``, optional) replaces
    the look-at candidates of :func:`vimd.synthetic.trajectory.random_trajectory`; both are
    ``None`` for the plain rooms.
    """

    primitives: list[Primitive]
    lights: list[Light]
    ambient: float = 0.35
    camera_box: np.ndarray | None = None
    anchors: np.ndarray | None = None

    @property
    def room(self) -> Room:
        room = self.primitives[0]
        if not isinstance(room, Room):
            raise TypeError("Scene.primitives[0] must be the Room")
        return room

    def free_space_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``(N,)`` from points ``(N, 3)`` to the nearest surface (negative inside)."""
        return np.min(np.stack([p.signed_distance(points) for p in self.primitives]), axis=0)


# ---------------------------------------------------------------------------------------------
# Random scenes
# ---------------------------------------------------------------------------------------------


@dataclass
class SceneOptions:
    """Ranges for :func:`random_scene` (metres unless stated).

    The defaults give rooms of 4-6 m by 3.5-5.5 m, 2.6-3.2 m high, so that most rendered depths
    lie in 0.5-5 m, with 4-9 objects standing on the floor or along the walls. Corridors and
    halls are the same room model with other ranges (see
    :data:`vimd.synthetic.randomize.SCENE_FAMILIES`).

    Options beyond the plain rooms (their defaults reproduce them exactly):

    * ``texture_contrast``, ``texture_noise``: ranges of the brightness contrast of a texture's
      two colours and of its value-noise modulation (low values = low texture);
    * ``plain_fraction``: probability that a surface is near-textureless (contrast and noise
      below 5 %: blank walls on which corner trackers find little);
    * ``light_intensity``: range of the overall light intensity factor;
    * ``clutter``: add a table against a wall with shelf boards above it and
      ``n_small_objects`` small objects (``small_object_size`` metres) on them, and confine the
      camera to ``clutter_view`` metres in front of the table (close-range scenes).
    """

    room_length: tuple[float, float] = (4.0, 6.0)
    room_width: tuple[float, float] = (3.5, 5.5)
    room_height: tuple[float, float] = (2.6, 3.2)
    n_objects: tuple[int, int] = (8, 14)
    object_size: tuple[float, float] = (0.3, 1.0)
    free_radius: float = 0.4  # objects keep this far from the room centre (camera space)
    n_lights: tuple[int, int] = (1, 2)
    ambient: tuple[float, float] = (0.25, 0.45)
    texture_cell: tuple[float, float] = (0.08, 0.35)
    texture_contrast: tuple[float, float] = (0.35, 0.7)
    texture_noise: tuple[float, float] = (0.2, 0.45)
    plain_fraction: float = 0.0
    light_intensity: tuple[float, float] = (0.8, 1.1)
    clutter: bool = False
    n_small_objects: tuple[int, int] = (15, 35)
    small_object_size: tuple[float, float] = (0.05, 0.22)
    clutter_view: tuple[float, float] = (0.35, 1.3)

    def __post_init__(self) -> None:
        for f in (
            "room_length",
            "room_width",
            "room_height",
            "n_objects",
            "object_size",
            "n_lights",
            "ambient",
            "texture_cell",
            "texture_contrast",
            "texture_noise",
            "light_intensity",
            "n_small_objects",
            "small_object_size",
            "clutter_view",
        ):
            lo, hi = getattr(self, f)
            if not 0 <= lo <= hi:
                raise ValueError(
                    f"SceneOptions.{f} must be a range 0 <= low <= high, got {(lo, hi)}"
                )
        if self.room_length[0] < 2.0 or self.room_width[0] < 1.2 or self.room_height[0] < 2.0:
            raise ValueError(
                "SceneOptions: rooms must be at least 2 m long and high and 1.2 m wide"
            )
        if not 0.0 <= self.plain_fraction <= 1.0:
            raise ValueError(
                f"SceneOptions.plain_fraction must be in [0, 1], got {self.plain_fraction}"
            )
        if self.n_lights[0] < 1:
            raise ValueError(f"SceneOptions.n_lights needs at least one light, got {self.n_lights}")


_DEFAULT_SCENE_OPTIONS = SceneOptions()


def _random_texture(
    rng: np.random.Generator, cell: tuple[float, float], opt: SceneOptions | None = None
) -> Texture:
    """A random texture; ``opt`` supplies the contrast/noise ranges and the plain fraction.

    The draws are made in the same order whatever the options, and the plain-surface draw only
    when ``plain_fraction > 0``, so the default options reproduce the original scenes.
    """
    opt = opt or _DEFAULT_SCENE_OPTIONS
    hue_a = rng.uniform(0.15, 0.95, size=3)
    # The second colour differs clearly in brightness so the pattern has strong gradients.
    contrast = rng.uniform(*opt.texture_contrast)
    plain = opt.plain_fraction > 0 and rng.random() < opt.plain_fraction
    if plain:
        contrast = rng.uniform(0.0, 0.05)
    hue_b = np.clip(hue_a * (1.0 - contrast) + rng.uniform(0.0, 0.3, size=3) * contrast, 0, 1)
    if rng.random() < 0.5:
        hue_a, hue_b = hue_b, hue_a
    direction = rng.normal(size=3)
    # Same draw order as the keyword arguments below always had (pattern, cell, noise, ...).
    pattern = str(rng.choice(Texture.PATTERNS))
    cell_size = float(rng.uniform(*cell))
    noise_scale = float(rng.uniform(0.1, 0.5))
    noise_amount = float(rng.uniform(*opt.texture_noise))
    if plain:  # no grout lines either: a near-uniform surface
        noise_amount *= 0.1
        pattern = "checker"
    return Texture(
        color_a=hue_a,
        color_b=hue_b,
        pattern=pattern,
        cell=cell_size,
        noise_scale=noise_scale,
        noise_amount=noise_amount,
        direction=direction / np.linalg.norm(direction),
        offset=rng.uniform(-1.0, 1.0, size=3),
        seed=int(rng.integers(0, 2**31 - 1)),
    )


def random_scene(seed: int, options: SceneOptions | None = None) -> Scene:
    """A seeded random room: walls/floor/ceiling, boxes, spheres, cylinders and lights.

    The room spans ``[-L/2, L/2] x [-W/2, W/2] x [0, H]``. Objects are placed outside a disc of
    radius ``options.free_radius`` around the room centre so the camera has space to move.
    """
    opt = options or SceneOptions()
    rng = np.random.default_rng(seed)
    L = rng.uniform(*opt.room_length)
    W = rng.uniform(*opt.room_width)
    H = rng.uniform(*opt.room_height)
    lo, hi = np.array([-L / 2, -W / 2, 0.0]), np.array([L / 2, W / 2, H])
    room = Room(lo, hi, [_random_texture(rng, opt.texture_cell, opt) for _ in range(6)])
    prims: list[Primitive] = [room]
    n_obj = int(rng.integers(opt.n_objects[0], opt.n_objects[1] + 1))
    attempts = 0
    while len(prims) < n_obj + 1 and attempts < 200:
        attempts += 1
        size = rng.uniform(*opt.object_size)
        xy = rng.uniform(lo[:2] + 0.3, hi[:2] - 0.3)
        if np.linalg.norm(xy) < opt.free_radius + size:
            continue
        kind = rng.choice(["box", "box", "sphere", "cylinder"])
        tex = _random_texture(rng, opt.texture_cell, opt)
        prim: Primitive
        if kind == "box":
            half = np.array([size, size * rng.uniform(0.5, 1.5), size * rng.uniform(0.6, 2.0)]) / 2
            half[2] = min(half[2], 0.45 * H)
            prim = Box(np.array([*xy, half[2]]), half, float(rng.uniform(0, np.pi)), tex)
        elif kind == "sphere":
            r = size / 2
            # Resting on the floor or floating at table height.
            z = r if rng.random() < 0.5 else rng.uniform(r + 0.4, 1.4)
            prim = Sphere(np.array([*xy, z]), r, tex)
        else:
            r = size / 2 * rng.uniform(0.4, 0.9)
            prim = Cylinder(xy, r, 0.0, float(rng.uniform(0.5, 0.85 * H)), tex)
        # Keep objects inside the room and apart from each other (no interpenetration needed
        # for correctness, but it looks less odd).
        probe = np.array([[*xy, 0.5]])
        if room.signed_distance(probe)[0] < size / 2 + 0.05:
            continue
        if any(p.signed_distance(probe)[0] < size / 2 + 0.1 for p in prims[1:]):
            continue
        prims.append(prim)
    n_lights = int(rng.integers(opt.n_lights[0], opt.n_lights[1] + 1))
    lights = [
        Light(
            position=np.array(
                [
                    rng.uniform(lo[0] + 0.5, hi[0] - 0.5),
                    rng.uniform(lo[1] + 0.5, hi[1] - 0.5),
                    H - 0.2,
                ]
            ),
            color=rng.uniform(0.8, 1.0, size=3) * rng.uniform(*opt.light_intensity) / n_lights,
            falloff=float(rng.uniform(0.02, 0.08)),
        )
        for _ in range(n_lights)
    ]
    scene = Scene(prims, lights, ambient=float(rng.uniform(*opt.ambient)))
    if opt.clutter:
        _add_clutter(scene, rng, opt)
    return scene


def _small_object(
    rng: np.random.Generator, xy: np.ndarray, base_z: float, size: float, tex: Texture
) -> Primitive:
    """A small box, sphere or cylinder of about ``size`` metres resting at height ``base_z``."""
    kind = rng.choice(["box", "sphere", "cylinder"])
    if kind == "box":
        half = np.array([size, size * rng.uniform(0.5, 1.5), size * rng.uniform(0.4, 1.8)]) / 2
        return Box(np.array([*xy, base_z + half[2]]), half, float(rng.uniform(0, np.pi)), tex)
    if kind == "sphere":
        r = size / 2
        return Sphere(np.array([*xy, base_z + r]), r, tex)
    r = size / 2 * rng.uniform(0.5, 1.0)
    return Cylinder(xy, r, base_z, base_z + size * rng.uniform(0.8, 2.5), tex)


def _add_clutter(scene: Scene, rng: np.random.Generator, opt: SceneOptions) -> None:
    """A desk against a wall, shelf boards above it, many small objects; camera in front.

    Close-range clutter (objects of 5-20 cm at 0.3-1.3 m) is what a hand-held device sees on
    tables and shelves: many depth edges and large inverse depths, unlike a room's walls.
    Sets ``scene.camera_box`` (the free space in front of the desk at standing/sitting eye
    height) and ``scene.anchors`` (the small objects, as look-at targets).
    """
    room = scene.room
    lo, hi = room.lo, room.hi
    axis = int(rng.integers(2))  # the desk's back faces a wall normal to this axis
    other = 1 - axis
    side = 1.0 if rng.random() < 0.5 else -1.0  # +1: the wall at hi[axis]
    wall = hi[axis] if side > 0 else lo[axis]
    depth, width, height = rng.uniform(0.6, 0.9), rng.uniform(1.0, 1.8), rng.uniform(0.68, 0.8)
    width = min(width, hi[other] - lo[other] - 0.6)
    centre = np.zeros(3)
    centre[axis] = wall - side * (rng.uniform(0.02, 0.3) + depth / 2)
    centre[other] = rng.uniform(lo[other] + width / 2 + 0.25, hi[other] - width / 2 - 0.25)
    half = np.zeros(3)
    half[axis], half[other], half[2] = depth / 2, width / 2, height / 2
    centre[2] = height / 2
    cell = (opt.texture_cell[0] * 0.3, opt.texture_cell[1] * 0.5)
    # Objects already standing where the desk goes would intersect it: drop them.
    desk = Box(centre, half, 0.0, _random_texture(rng, opt.texture_cell, opt))
    keep = [p for p in scene.primitives[1:] if desk.signed_distance(_probe(p))[0] > 0.3]
    prims: list[Primitive] = [room, *keep, desk]
    surfaces = [(centre.copy(), half[axis], half[other], height)]  # (centre, half a, half b, z)
    shelf_depth = rng.uniform(0.22, 0.35)
    for z in np.arange(height + rng.uniform(0.3, 0.45), hi[2] - 0.35, rng.uniform(0.35, 0.45)):
        c = centre.copy()
        c[axis] = wall - side * shelf_depth / 2
        c[2] = z - 0.012
        h = np.zeros(3)
        h[axis], h[other], h[2] = shelf_depth / 2, width / 2 * rng.uniform(0.6, 1.0), 0.012
        prims.append(Box(c, h, 0.0, _random_texture(rng, opt.texture_cell, opt)))
        surfaces.append((c, h[axis], h[other], z))
    n_small = int(rng.integers(opt.n_small_objects[0], opt.n_small_objects[1] + 1))
    anchors = []
    for _ in range(n_small):
        c, ha, hb, z = surfaces[int(rng.integers(len(surfaces)))]
        size = float(rng.uniform(*opt.small_object_size))
        m = size / 2 + 0.01
        xy = np.zeros(2)
        xy[axis] = c[axis] + rng.uniform(-max(ha - m, 0.0), max(ha - m, 0.0))
        xy[other] = c[other] + rng.uniform(-max(hb - m, 0.0), max(hb - m, 0.0))
        obj = _small_object(rng, xy, z, size, _random_texture(rng, cell, opt))
        prims.append(obj)
        anchors.append(_probe(obj)[0])
    scene.primitives = prims
    view_lo, view_hi = np.zeros(3), np.zeros(3)
    front = centre[axis] - side * depth / 2
    near, far = front - side * opt.clutter_view[0], front - side * opt.clutter_view[1]
    view_lo[axis], view_hi[axis] = min(near, far), max(near, far)
    view_lo[other], view_hi[other] = centre[other] - width / 2, centre[other] + width / 2
    view_lo[2], view_hi[2] = height + 0.25, min(height + 0.9, hi[2] - 0.3)
    scene.camera_box = np.stack([view_lo, view_hi])
    scene.anchors = np.array(anchors) if anchors else None


def _probe(prim: Primitive) -> np.ndarray:
    """A representative point ``(1, 3)`` of a primitive (its centre)."""
    if isinstance(prim, Cylinder):
        return np.array([[*prim.center_xy, 0.5 * (prim.z0 + prim.z1)]])
    return np.asarray(prim.center, dtype=np.float64)[None]  # type: ignore[attr-defined]
