"""One synthetic visual-inertial sequence: scene, trajectory, renders, prior, VIO points and poses.

:class:`WorldOptions` gathers every knob of the world (scene, motion, prior, VIO errors, IMU);
:func:`world_options` builds it from flat or nested keyword arguments (what the writers'
``**world_options`` and Hydra configs pass), refusing unknown keys by name.
:func:`generate_sequence` renders one sequence.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vimd.synthetic.imu import ImuNoise
from vimd.synthetic.prior import PriorOptions, monocular_prior
from vimd.synthetic.randomize import DomainRandomization
from vimd.synthetic.raycast import pack_scene, packable
from vimd.synthetic.render import render
from vimd.synthetic.scene import Scene, SceneOptions, random_scene
from vimd.synthetic.trajectory import TrajectoryOptions, random_trajectory
from vimd.synthetic.vio import VioDriftModel, VioErrorModel, vio_poses


@dataclass
class WorldOptions:
    """Every option of the synthetic world.

    Attributes:
        scene: room and object ranges (:class:`~vimd.synthetic.scene.SceneOptions`).
        trajectory: motion (:class:`~vimd.synthetic.trajectory.TrajectoryOptions`; ``fps`` here).
        prior: monocular prior model (:class:`~vimd.synthetic.prior.PriorOptions`).
        vio_error: sparse-depth error model (:class:`~vimd.synthetic.vio.VioErrorModel`).
        vio_drift: VIO pose drift (:class:`~vimd.synthetic.vio.VioDriftModel`); ``None`` makes
            the "VIO" poses equal the ground truth.
        imu_noise: IMU noise (:class:`~vimd.synthetic.imu.ImuNoise`); ``None`` = noise-free.
        imu_rate: IMU rate in Hz.
        gravity: gravity magnitude in m/s^2.
        antialias: render blur sigma in pixels.
        exposure: exposure gain of the renderer (1 = as lit).
        display_gamma: gamma of the 8-bit encoding.
        exposure_drift: std of a per-frame random walk of the log exposure (auto-exposure).
        image_noise: std of Gaussian sensor noise in 8-bit grey levels (0 = none).
        randomize: per-sequence domain randomisation
            (:class:`~vimd.synthetic.randomize.DomainRandomization`; ``None`` = off). Only
            :func:`~vimd.synthetic.writers.void.write_void` applies it (per sequence, through
            :func:`~vimd.synthetic.plan.plan_sequence`); it is never a shortcut target.
    """

    scene: SceneOptions = field(default_factory=SceneOptions)
    trajectory: TrajectoryOptions = field(default_factory=TrajectoryOptions)
    prior: PriorOptions = field(default_factory=PriorOptions)
    vio_error: VioErrorModel = field(default_factory=VioErrorModel)
    vio_drift: VioDriftModel | None = field(default_factory=VioDriftModel)
    imu_noise: ImuNoise | None = field(default_factory=ImuNoise)
    imu_rate: float = 200.0
    gravity: float = 9.81
    antialias: float = 0.6
    exposure: float = 1.0
    display_gamma: float = 1.2
    exposure_drift: float = 0.0
    image_noise: float = 0.0
    randomize: DomainRandomization | None = None


_NESTED: dict[str, type] = {
    "scene": SceneOptions,
    "trajectory": TrajectoryOptions,
    "prior": PriorOptions,
    "vio_error": VioErrorModel,
    "vio_drift": VioDriftModel,
    "imu_noise": ImuNoise,
    "randomize": DomainRandomization,
}
# Nested options whose fields may be passed as flat shortcuts (``fps=30``). The ranges of
# ``randomize`` share names with the options they draw (``outlier_fraction``), so they are
# reachable only nested (``randomize={"outlier_fraction": [0, 0.1]}``).
_SHORTCUT_OWNERS = ("scene", "trajectory", "prior", "vio_error", "vio_drift", "imu_noise")


def _as_tuple_fields(cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """Convert list values (from YAML) to tuples where the dataclass default is a tuple."""
    defaults = {f.name: f for f in dataclasses.fields(cls)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in defaults:
            names = ", ".join(sorted(defaults))
            raise TypeError(f"unknown {cls.__name__} option {key!r}; valid options: {names}")
        f = defaults[key]
        default = f.default if f.default is not dataclasses.MISSING else None
        out[key] = tuple(value) if isinstance(default, tuple) and value is not None else value
    return out


def world_options(**kwargs: Any) -> WorldOptions:
    """Build :class:`WorldOptions` from keyword arguments.

    Accepted keys: the fields of :class:`WorldOptions` (nested options as dataclass instances or
    mappings of their fields, ``vio_drift=None`` / ``imu_noise=None`` to switch those off), and as
    shortcuts any field of a nested option class, e.g. ``fps=30``, ``speed=0.5``,
    ``outlier_fraction=0.1``, ``scale_field_std=0.2``.

    Raises:
        TypeError: for an unknown key (named in the message) or an ambiguous shortcut.
    """
    top = {f.name for f in dataclasses.fields(WorldOptions)}
    nested: dict[str, dict[str, Any]] = {name: {} for name in _NESTED}
    direct: dict[str, Any] = {}
    requested: set[str] = set()
    for key, value in kwargs.items():
        if key in top:
            if key in _NESTED and value is not None and not dataclasses.is_dataclass(value):
                if not isinstance(value, Mapping):
                    raise TypeError(
                        f"world option {key!r} must be a {_NESTED[key].__name__}, a mapping or "
                        f"None, got {type(value).__name__}"
                    )
                nested[key].update(value)
                requested.add(key)  # an empty mapping means "on, with its defaults"
            else:
                direct[key] = value
            continue
        owners = [
            n for n in _SHORTCUT_OWNERS if key in {f.name for f in dataclasses.fields(_NESTED[n])}
        ]
        if not owners:
            raise TypeError(
                f"unknown world option {key!r}; valid: {sorted(top)} or a field of "
                + ", ".join(_NESTED[n].__name__ for n in _SHORTCUT_OWNERS)
            )
        if len(owners) > 1:
            raise TypeError(f"world option {key!r} is ambiguous ({owners}); pass it nested")
        nested[owners[0]][key] = value
    for name, values in nested.items():
        if not values and name not in requested:
            continue
        if name in direct and direct[name] is None:
            raise TypeError(f"world options set {name}=None and also {sorted(values)}")
        base = direct.get(name)
        base_kwargs = dataclasses.asdict(base) if base is not None else {}
        base_kwargs.update(_as_tuple_fields(_NESTED[name], values))
        direct[name] = _NESTED[name](**base_kwargs)
    return WorldOptions(**direct)


@dataclass
class SequenceData:
    """One rendered sequence of ``N`` frames at ``(H, W)``.

    Attributes:
        timestamps: ``(N,)`` seconds.
        T_world_cam: ``(N, 4, 4)`` ground-truth camera-to-world poses (z-up world, OpenCV camera).
        T_world_cam_vio: ``(N, 4, 4)`` the "VIO" estimates.
        K: ``(3, 3)`` intrinsics.
        images: ``(N, H, W, 3) uint8`` RGB.
        depths: ``(N, H, W) float32`` z-depth in metres.
        priors: ``(N, H, W) float32`` monocular relative inverse depth.
        scene: the scene.
        seed: the sequence seed.
    """

    timestamps: np.ndarray
    T_world_cam: np.ndarray
    T_world_cam_vio: np.ndarray
    K: np.ndarray
    images: np.ndarray
    depths: np.ndarray
    priors: np.ndarray
    scene: Scene
    seed: int


def derive_seed(*parts: int | str) -> int:
    """A stable 31-bit seed from integers and strings (independent of PYTHONHASHSEED).

    Strings enter through SHA-256 (so long names that share a prefix, such as TartanAir's
    ``abandonedfactory`` and ``abandonedfactory_night``, get different seeds); negative
    integers are mapped to odd numbers so that ``-1`` and ``1`` differ.
    """
    ints: list[int] = []
    for p in parts:
        if isinstance(p, str):
            ints.append(int.from_bytes(hashlib.sha256(p.encode()).digest()[:8], "little"))
        else:
            i = int(p)
            ints.append(2 * i if i >= 0 else -2 * i - 1)
    return int(np.random.SeedSequence(ints).generate_state(1)[0] & 0x7FFFFFFF)


def generate_sequence(
    seed: int,
    n_frames: int,
    K: np.ndarray,
    height: int,
    width: int,
    options: WorldOptions | None = None,
    t0: float = 0.0,
    on_frame: Callable[[int], None] | None = None,
) -> SequenceData:
    """Render one sequence: a random scene, a trajectory, images, depths, priors and VIO poses.

    Args:
        seed: sequence seed (scene, motion, prior and drift derive from it).
        n_frames: number of frames.
        K: ``(3, 3)`` intrinsics at ``(height, width)``.
        height, width: image size.
        options: world options.
        t0: first timestamp in seconds.
        on_frame: called with the frame index after each render (progress bars).
    """
    opt = options or WorldOptions()
    scene = random_scene(derive_seed(seed, "scene"), opt.scene)
    timestamps, T = random_trajectory(
        scene, n_frames, derive_seed(seed, "traj"), opt.trajectory, t0=t0
    )
    images = np.empty((n_frames, height, width, 3), np.uint8)
    depths = np.empty((n_frames, height, width), np.float32)
    priors = np.empty((n_frames, height, width), np.float32)
    exposure = np.full(n_frames, opt.exposure)
    if opt.exposure_drift > 0:
        walk = np.random.default_rng(derive_seed(seed, "exposure")).normal(size=n_frames)
        exposure = opt.exposure * np.exp(np.cumsum(walk * opt.exposure_drift))
    noise_rng = np.random.default_rng(derive_seed(seed, "image_noise"))
    # Pack the scene once for the compiled renderer (it is the same in every frame).
    engine = "numba" if packable(scene) else "numpy"
    packed = pack_scene(scene) if engine == "numba" else None
    for i in range(n_frames):
        images[i], depths[i] = render(
            scene,
            K,
            T[i],
            height,
            width,
            antialias=opt.antialias,
            exposure=float(exposure[i]),
            gamma=opt.display_gamma,
            engine=engine,
            packed=packed,
        )
        if opt.image_noise > 0:
            noisy = images[i] + noise_rng.normal(scale=opt.image_noise, size=images[i].shape)
            images[i] = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
        priors[i] = monocular_prior(
            depths[i], derive_seed(seed, "prior", i), opt.prior, image=images[i]
        )
        if on_frame is not None:
            on_frame(i)
    T_vio = (
        T.copy() if opt.vio_drift is None else vio_poses(T, opt.vio_drift, derive_seed(seed, "vio"))
    )
    return SequenceData(
        timestamps, T, T_vio, np.asarray(K, np.float64), images, depths, priors, scene, seed
    )
