"""Domain randomisation: every sequence of a world draws its own scene, camera, motion and errors.

A refiner trained on one narrow world learns that world's quirks (one prior distortion, one
noise level, one field of view) and fails on data from another generator. Drawing each
sequence's generator settings from wide ranges makes those quirks nuisance variables, so what
is left to learn is the correction that holds across them.

:class:`DomainRandomization` holds the ranges; it is the ``randomize`` option of
:class:`~vimd.synthetic.world.WorldOptions` (``generation: {randomize: {...}}`` in a Hydra data
config; ``None``, the default, switches it off and leaves the world exactly as before).
:func:`vimd.synthetic.plan.plan_sequence` draws one sequence's settings from its own seed, so a
sequence comes out the same whichever process generates it and in whichever order. A range
``(lo, hi)`` is drawn uniformly unless its field says log-uniform; ``(v, v)`` fixes a value.

What is drawn per sequence (the defaults are the training ranges of ``data=synthetic_large``):

* scene family (:data:`SCENE_FAMILIES`): rooms, long corridors, cluttered desks with shelves
  (many small objects 0.3-1.3 m from the camera), large halls (up to ~12 m deep);
* textures: pattern scale, contrast and noise, the fraction of near-textureless surfaces;
* lighting and exposure: ambient level, light intensity, exposure gain, display gamma,
  frame-to-frame exposure drift, sensor noise, render blur;
* intrinsics: horizontal field of view, pixel aspect, principal-point offset;
* motion: translation per frame, view-turn rate, roll, rotation-dominant segments, shake;
* monocular-prior error families (:data:`PRIOR_FAMILIES`), each switched on with probability
  ``prior_family_prob`` (at least one per sequence), with its own amplitude range;
* sparse points: the number of tracked points, depth-dependent noise, outliers, range;
* VIO pose drift and noise.

The drawn values are written next to each sequence (``world.json``) by
:func:`vimd.synthetic.writers.void.write_void`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

# Scene families: SceneOptions fields (over its defaults) and TrajectoryOptions fields.
SCENE_FAMILIES: dict[str, dict[str, dict[str, Any]]] = {
    "room": {"scene": {}, "trajectory": {}},
    "corridor": {
        "scene": {
            "room_length": (8.0, 14.0),
            "room_width": (1.6, 2.6),
            "room_height": (2.4, 3.0),
            "n_objects": (2, 6),
            "object_size": (0.2, 0.6),
            "free_radius": 0.3,
            "n_lights": (2, 3),
        },
        "trajectory": {"clearance": 0.35, "min_view_distance": 2.5},
    },
    "hall": {
        "scene": {
            "room_length": (8.0, 12.0),
            "room_width": (6.0, 10.0),
            "room_height": (3.5, 5.5),
            "n_objects": (10, 18),
            "object_size": (0.5, 1.8),
            "n_lights": (2, 4),
            "texture_cell": (0.15, 0.6),
        },
        "trajectory": {"min_view_distance": 3.0},
    },
    "cluttered": {
        "scene": {
            "room_length": (3.5, 5.0),
            "room_width": (3.0, 4.5),
            "n_objects": (2, 6),
            "clutter": True,
        },
        "trajectory": {"clearance": 0.18, "min_view_distance": 0.35},
    },
}

# Monocular-prior error families and the PriorOptions fields each one sets.
PRIOR_FAMILIES = (
    "scale_field",  # smooth scale (and shift) field: scale_field_std, grid, shift_field_std
    "compression",  # depth-range compression/stretch: gamma_range
    "tilt",  # a plane in inverse depth: tilt
    "edge_bleed",  # foreground fattening: edge_bleed
    "texture_copy",  # image texture in the prior: texture_copy
    "noise",  # per-pixel noise: noise_std
    "detail_field",  # a fine-lattice scale field: detail_field_std, detail_grid
)


def _check_range(name: str, value: tuple[float, float], low: float | None = None) -> None:
    lo, hi = value
    if lo > hi or (low is not None and lo < low):
        bound = "" if low is None else f" with low >= {low}"
        raise ValueError(
            f"DomainRandomization.{name} must be a range (low, high){bound}, got {value}"
        )


@dataclass
class DomainRandomization:
    """Per-sequence ranges of the synthetic world (see the module docstring).

    Attributes (ranges ``(low, high)``; "log" = drawn log-uniformly):
        scene_families: names from :data:`SCENE_FAMILIES` to draw from.
        scene_weights: their probabilities (``None`` = equal).
        texture_scale: factor (log) on the family's texture cell size (small = fine, busy).
        texture_contrast: the per-sequence contrast range lies inside this.
        texture_noise: the per-sequence value-noise amount range lies inside this.
        plain_fraction: fraction of near-textureless surfaces.
        ambient: ambient light level.
        light_intensity: point-light intensity factor.
        exposure: exposure gain (log).
        display_gamma: gamma of the 8-bit encoding.
        exposure_drift: std of the per-frame log-exposure random walk.
        image_noise: sensor noise std in 8-bit grey levels.
        antialias: render blur sigma in pixels.
        hfov_deg: horizontal field of view in degrees.
        aspect: ``fy / fx``.
        principal_offset: principal-point offset as a fraction of the image size (either way).
        step_per_frame: mean camera translation per frame in metres (speed = step * fps).
        target_step: metres the look-at target moves per waypoint (view-turn rate).
        max_roll_deg: roll range at the waypoints.
        rotation_segments: probability of a rotation-dominant waypoint interval.
        shake_translation: hand-shake std in metres.
        shake_rotation_deg: hand-shake std in degrees.
        prior_families: names from :data:`PRIOR_FAMILIES` that may be switched on.
        prior_family_prob: probability of each (at least one is on per sequence).
        scale_field_std, scale_field_grid, shift_field_std: the ``scale_field`` family.
        gamma: the ``compression`` family (log; the frame-wise exponent is drawn within 5 %).
        tilt, edge_bleed, texture_copy, noise_std: those families' amplitudes.
        detail_field_std, detail_grid: the ``detail_field`` family.
        blur_sigma: prior blur (every sequence; fraction of the width).
        density: number of tracked points per frame (log); ``None`` = the density folder's.
        rel_noise, noise_growth_depth, jitter: VIO depth noise (depth-dependent).
        outlier_fraction: fraction of outlier landmarks.
        outlier_factor: bounds of the outlier factor: the sequence's range runs from a low
            value in ``[f0, f0 + 0.4]`` to a high one (log) up to ``f1``.
        vio_max_depth: the range of the tracked points (farther ones are dropped).
        translation_drift, yaw_drift_deg, translation_noise, rotation_noise_deg: VIO drift
            (log; see :class:`~vimd.synthetic.vio.VioDriftModel`).
    """

    scene_families: tuple[str, ...] = ("room", "corridor", "cluttered", "hall")
    scene_weights: tuple[float, ...] | None = (0.35, 0.2, 0.2, 0.25)
    texture_scale: tuple[float, float] = (0.4, 2.5)
    texture_contrast: tuple[float, float] = (0.1, 0.8)
    texture_noise: tuple[float, float] = (0.05, 0.5)
    plain_fraction: tuple[float, float] = (0.0, 0.5)
    ambient: tuple[float, float] = (0.1, 0.6)
    light_intensity: tuple[float, float] = (0.5, 1.6)
    exposure: tuple[float, float] = (0.6, 1.7)
    display_gamma: tuple[float, float] = (1.0, 1.8)
    exposure_drift: tuple[float, float] = (0.0, 0.03)
    image_noise: tuple[float, float] = (0.0, 3.0)
    antialias: tuple[float, float] = (0.4, 1.0)
    hfov_deg: tuple[float, float] = (50.0, 90.0)
    aspect: tuple[float, float] = (0.98, 1.02)
    principal_offset: float = 0.03
    step_per_frame: tuple[float, float] = (0.01, 0.08)
    target_step: tuple[float, float] = (0.3, 1.0)
    max_roll_deg: tuple[float, float] = (0.0, 15.0)
    rotation_segments: tuple[float, float] = (0.0, 0.5)
    shake_translation: tuple[float, float] = (0.0, 0.004)
    shake_rotation_deg: tuple[float, float] = (0.0, 0.4)
    prior_families: tuple[str, ...] = (
        "scale_field",
        "compression",
        "tilt",
        "edge_bleed",
        "texture_copy",
        "noise",
    )
    prior_family_prob: float = 0.5
    scale_field_std: tuple[float, float] = (0.05, 0.45)
    scale_field_grid: tuple[int, int] = (2, 8)
    shift_field_std: tuple[float, float] = (0.0, 0.1)
    gamma: tuple[float, float] = (0.5, 1.8)
    tilt: tuple[float, float] = (0.05, 0.3)
    edge_bleed: tuple[float, float] = (0.004, 0.025)
    texture_copy: tuple[float, float] = (0.02, 0.12)
    noise_std: tuple[float, float] = (0.005, 0.04)
    detail_field_std: tuple[float, float] = (0.1, 0.3)
    detail_grid: tuple[int, int] = (12, 24)
    blur_sigma: tuple[float, float] = (0.0, 0.02)
    density: tuple[int, int] | None = (50, 1500)
    rel_noise: tuple[float, float] = (0.005, 0.04)
    noise_growth_depth: tuple[float, float] = (1.5, 6.0)
    jitter: tuple[float, float] = (0.0, 0.01)
    outlier_fraction: tuple[float, float] = (0.0, 0.10)
    outlier_factor: tuple[float, float] = (1.1, 4.0)
    vio_max_depth: tuple[float, float] = (5.0, 10.0)
    translation_drift: tuple[float, float] = (0.002, 0.03)
    yaw_drift_deg: tuple[float, float] = (0.05, 0.8)
    translation_noise: tuple[float, float] = (0.0005, 0.005)
    rotation_noise_deg: tuple[float, float] = (0.02, 0.2)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list):  # from YAML
                setattr(self, f.name, tuple(value))
        unknown = set(self.scene_families) - set(SCENE_FAMILIES)
        if not self.scene_families or unknown:
            raise ValueError(
                f"DomainRandomization.scene_families: unknown or empty {sorted(unknown)}; "
                f"valid: {sorted(SCENE_FAMILIES)}"
            )
        if self.scene_weights is not None and (
            len(self.scene_weights) != len(self.scene_families)
            or min(self.scene_weights) < 0
            or sum(self.scene_weights) <= 0
        ):
            raise ValueError(
                f"DomainRandomization.scene_weights {self.scene_weights} must be one "
                f"non-negative weight per family {self.scene_families}"
            )
        unknown = set(self.prior_families) - set(PRIOR_FAMILIES)
        if unknown:
            raise ValueError(
                f"DomainRandomization.prior_families: unknown {sorted(unknown)}; "
                f"valid: {PRIOR_FAMILIES}"
            )
        if not 0.0 <= self.prior_family_prob <= 1.0:
            raise ValueError("DomainRandomization.prior_family_prob must be in [0, 1]")
        positive = {
            "texture_scale",
            "exposure",
            "display_gamma",
            "hfov_deg",
            "aspect",
            "gamma",
            "noise_growth_depth",
            "vio_max_depth",
            "translation_drift",
            "yaw_drift_deg",
            "translation_noise",
            "rotation_noise_deg",
            "step_per_frame",
        }
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if (
                isinstance(value, tuple)
                and len(value) == 2
                and f.name
                not in (
                    "scene_families",
                    "scene_weights",
                    "prior_families",
                )
            ):
                _check_range(f.name, value, 1e-9 if f.name in positive else 0.0)
        if not 0 < self.hfov_deg[1] < 180:
            raise ValueError(
                f"DomainRandomization.hfov_deg must lie in (0, 180), got {self.hfov_deg}"
            )
        if self.scale_field_grid[0] < 2 or self.detail_grid[0] < 2:
            raise ValueError("DomainRandomization: field grids must be >= 2")
        if self.density is not None:
            _check_range("density", self.density, 1)
        _check_range("outlier_factor", self.outlier_factor, 1.0)
        for name in ("outlier_fraction", "plain_fraction", "rotation_segments"):
            if getattr(self, name)[1] > 1.0:
                raise ValueError(f"DomainRandomization.{name} must lie in [0, 1]")


def intrinsics_from_fov(
    height: int, width: int, hfov_deg: float, aspect: float = 1.0, offset: tuple = (0.0, 0.0)
) -> np.ndarray:
    """Pinhole ``K (3, 3)`` with horizontal field of view ``hfov_deg`` at ``(height, width)``.

    ``fy = aspect * fx``; the principal point sits at the centre shifted by ``offset``
    (fractions of width and height).
    """
    fx = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2.0)
    cx = (width - 1) / 2.0 + offset[0] * width
    cy = (height - 1) / 2.0 + offset[1] * height
    return np.array([[fx, 0.0, cx], [0.0, aspect * fx, cy], [0.0, 0.0, 1.0]])


def horizontal_fov_deg(K: np.ndarray, width: int) -> float:
    """The horizontal field of view in degrees of ``K`` at image width ``width``."""
    return float(np.rad2deg(2.0 * np.arctan(0.5 * width / float(K[0, 0]))))
