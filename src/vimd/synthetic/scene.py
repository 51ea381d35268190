"""Indoor scenes: a room with boxes, spheres and cylinders, lights, and seeded random rooms.

A :class:`Scene` is its primitives (:mod:`vimd.synthetic.primitives`, the first one the
:class:`~vimd.synthetic.primitives.Room`) with their solid textures
(:mod:`vimd.synthetic.texture`), point lights and an ambient term; world frame z up, metres.

:func:`random_scene` builds a seeded room of 4-6 m with furniture-like objects standing on
the floor, one or two point lights, and random textures (ranges: :class:`SceneOptions`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vimd.synthetic.primitives import Box, Cylinder, Primitive, Room, Sphere
from vimd.synthetic.texture import Texture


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
