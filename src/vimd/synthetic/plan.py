"""One sequence's settings drawn from the world's domain randomisation.

:func:`plan_sequence` turns a :class:`~vimd.synthetic.world.WorldOptions` whose ``randomize``
holds :class:`~vimd.synthetic.randomize.DomainRandomization` ranges into the options of one
sequence (scene family, textures, lighting, intrinsics, motion, prior errors, sparse points,
VIO drift), drawn from the sequence seed alone. It sits above both :mod:`vimd.synthetic.world`
(the options it fills) and :mod:`vimd.synthetic.randomize` (the ranges it draws from).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from vimd.synthetic.prior import PriorOptions
from vimd.synthetic.randomize import SCENE_FAMILIES, DomainRandomization, intrinsics_from_fov
from vimd.synthetic.vio import VioDriftModel, VioErrorModel
from vimd.synthetic.world import WorldOptions


@dataclass
class SequencePlan:
    """One sequence's drawn settings.

    Attributes:
        options: the sequence's :class:`~vimd.synthetic.world.WorldOptions` (``randomize``
            cleared).
        K: ``(3, 3)`` intrinsics at the generated size.
        n_points: tracked points per frame (``None`` = the density folder's count).
        info: the drawn values, JSON-serialisable (written as ``world.json``).
    """

    options: WorldOptions
    K: np.ndarray
    n_points: int | None
    info: dict[str, Any] = field(default_factory=dict)


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _log_uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(np.exp(rng.uniform(np.log(r[0]), np.log(r[1]))))


def _sub_range(rng: np.random.Generator, r: tuple[float, float]) -> tuple[float, float]:
    """A random sub-range of ``r`` (two sorted draws)."""
    a, b = sorted(rng.uniform(r[0], r[1], size=2))
    return float(a), float(b)


def _prior_options(rng: np.random.Generator, r: DomainRandomization) -> tuple[PriorOptions, list]:
    """The sequence's prior: each family on with ``prior_family_prob``, at least one."""
    families = list(r.prior_families)
    on = [f for f in families if rng.random() < r.prior_family_prob]
    if families and not on:
        on = [families[int(rng.integers(len(families)))]]
    kw: dict[str, Any] = {
        "gamma_range": (1.0, 1.0),
        "scale_field_std": 0.0,
        "shift_field_std": 0.0,
        "noise_std": 0.002,
        "blur_sigma": _uniform(rng, r.blur_sigma),
    }
    if "scale_field" in on:
        kw["scale_field_std"] = _uniform(rng, r.scale_field_std)
        kw["grid"] = int(rng.integers(r.scale_field_grid[0], r.scale_field_grid[1] + 1))
        kw["shift_field_std"] = _uniform(rng, r.shift_field_std)
    if "compression" in on:
        g = _log_uniform(rng, r.gamma)
        kw["gamma_range"] = (g / 1.05, g * 1.05)
    if "tilt" in on:
        kw["tilt"] = _uniform(rng, r.tilt)
    if "edge_bleed" in on:
        kw["edge_bleed"] = _uniform(rng, r.edge_bleed)
    if "texture_copy" in on:
        kw["texture_copy"] = _uniform(rng, r.texture_copy)
    if "noise" in on:
        kw["noise_std"] = _uniform(rng, r.noise_std)
    if "detail_field" in on:
        kw["detail_field_std"] = _uniform(rng, r.detail_field_std)
        kw["detail_grid"] = int(rng.integers(r.detail_grid[0], r.detail_grid[1] + 1))
    return PriorOptions(**kw), on


def plan_sequence(
    base: WorldOptions, seed: int, height: int, width: int, K_default: np.ndarray
) -> SequencePlan:
    """Draw one sequence's settings from ``base.randomize`` (or return ``base`` unchanged).

    Args:
        base: the world's options; fields that are not randomised (IMU, fps, the prior's
            global scale/shift) are kept.
        seed: the sequence seed (the draws depend on nothing else).
        height, width: generated image size.
        K_default: intrinsics used when randomisation is off.
    """
    r = base.randomize
    if r is None:
        return SequencePlan(base, np.asarray(K_default, np.float64), None, {})
    rng = np.random.default_rng([int(seed), 0xD0A1])
    weights = None
    if r.scene_weights is not None:
        weights = np.asarray(r.scene_weights, dtype=np.float64)
        weights = weights / weights.sum()
    family = str(r.scene_families[int(rng.choice(len(r.scene_families), p=weights))])
    fam = SCENE_FAMILIES[family]
    scene = replace(base.scene, **fam["scene"])
    tex_scale = _log_uniform(rng, r.texture_scale)
    scene = replace(
        scene,
        texture_cell=(scene.texture_cell[0] * tex_scale, scene.texture_cell[1] * tex_scale),
        texture_contrast=_sub_range(rng, r.texture_contrast),
        texture_noise=_sub_range(rng, r.texture_noise),
        plain_fraction=_uniform(rng, r.plain_fraction),
        ambient=(a := _uniform(rng, r.ambient), a),
        light_intensity=(li := _uniform(rng, r.light_intensity), li),
    )
    fps = base.trajectory.fps
    step = _uniform(rng, r.step_per_frame)
    trajectory = replace(
        base.trajectory,
        **fam["trajectory"],
        speed=step * fps,
        target_step=_uniform(rng, r.target_step),
        max_roll_deg=_uniform(rng, r.max_roll_deg),
        rotation_segments=_uniform(rng, r.rotation_segments),
        shake_translation=_uniform(rng, r.shake_translation),
        shake_rotation_deg=_uniform(rng, r.shake_rotation_deg),
    )
    hfov = _uniform(rng, r.hfov_deg)
    aspect = _uniform(rng, r.aspect)
    offset = tuple(rng.uniform(-r.principal_offset, r.principal_offset, size=2))
    K = intrinsics_from_fov(height, width, hfov, aspect, offset)
    prior, prior_on = _prior_options(rng, r)
    prior = replace(
        prior, global_scale=base.prior.global_scale, global_shift=base.prior.global_shift
    )
    f_lo = _uniform(rng, (r.outlier_factor[0], min(r.outlier_factor[0] + 0.4, r.outlier_factor[1])))
    f_hi = _log_uniform(rng, (min(f_lo * 1.1, r.outlier_factor[1]), r.outlier_factor[1]))
    vio_error = VioErrorModel(
        rel_noise=_uniform(rng, r.rel_noise),
        noise_growth_depth=_uniform(rng, r.noise_growth_depth),
        jitter=_uniform(rng, r.jitter),
        outlier_fraction=_uniform(rng, r.outlier_fraction),
        outlier_range=(f_lo, max(f_hi, f_lo)),
        min_depth=base.vio_error.min_depth,
        max_depth=_uniform(rng, r.vio_max_depth),
    )
    vio_drift = (
        None
        if base.vio_drift is None
        else VioDriftModel(
            translation_drift=_log_uniform(rng, r.translation_drift),
            yaw_drift_deg=_log_uniform(rng, r.yaw_drift_deg),
            translation_noise=_log_uniform(rng, r.translation_noise),
            rotation_noise_deg=_log_uniform(rng, r.rotation_noise_deg),
        )
    )
    n_points = None if r.density is None else int(round(_log_uniform(rng, r.density)))
    options = replace(
        base,
        scene=scene,
        trajectory=trajectory,
        prior=prior,
        vio_error=vio_error,
        vio_drift=vio_drift,
        exposure=_log_uniform(rng, r.exposure),
        display_gamma=_uniform(rng, r.display_gamma),
        exposure_drift=_uniform(rng, r.exposure_drift),
        image_noise=_uniform(rng, r.image_noise),
        antialias=_uniform(rng, r.antialias),
        randomize=None,
    )
    info = {
        "family": family,
        "hfov_deg": hfov,
        "step_per_frame": step,
        "n_points": n_points,
        "prior_families": prior_on,
        "options": _jsonable(dataclasses.asdict(options)),
    }
    return SequencePlan(options, K, n_points, info)


def _jsonable(obj: Any) -> Any:
    """Tuples/arrays/numpy scalars -> JSON types."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
