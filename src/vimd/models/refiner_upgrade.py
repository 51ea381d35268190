"""Stored refiner configs of the flat 45-key ``VIMDRefiner`` (commit 3b1dba3 and before) as
the typed parts of :mod:`vimd.models.refiner_config`.

Checkpoints store their resolved config;
:func:`vimd.workflow.runs.config_safety.upgrade_moved_targets` calls
:func:`upgrade_flat_refiner_config` on every ``model.net`` node that still has the flat keys, so
a checkpoint written by that code rebuilds the same refiner (same parameter names, same
outputs). An option that was removed (docs/decisions.md) is accepted only at the value that
left it off.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

REFINER_TARGET = "vimd.models.refiner.VIMDRefiner"
RESTORE_COMMIT = "3b1dba3"

# The flat constructor of 3b1dba3: every key and its default (absent keys take these).
FLAT_DEFAULTS: dict[str, Any] = {
    "working_hw": (288, 384),
    "iterations": 3,
    "cost": "cosine",
    "feature_dim": 64,
    "hidden_dim": 128,
    "context_dim": 32,
    "proj_dim": 32,
    "num_refs": 2,
    "detach": True,
    "uncertainty": True,
    "min_depth": 0.1,
    "max_depth": 8.0,
    "pretrained_path": None,
    "feature_model": "resnet18",
    "ga_mean": 0.729,
    "ga_std": 0.210,
    "scaffold_mean": 0.404,
    "scaffold_std": 0.117,
    "context_norm": "batch",
    "upsample_intermediate": False,
    "channels_last": True,
    "input_resize": "bicubic",
    "head_dim": 16,
    "context_width": 48,
    "scaffold_encoding": "minmax",
    "depth_encoding": "fixed",
    "init_base": "ga",
    "init_scale": "relu",
    "output_upsample": "depth",
    "cost_hypotheses": (1.0,),
    "cost_validity": False,
    "cost_invalid": "zero",
    "cost_parallax": False,
    "cost_contrast": False,
    "cost_vertex": False,
    "knot_inputs": False,
    "context_image": False,
    "image_cost": False,
    "feature_cost": True,
    "patch_grid": "reference",
    "patch_step": 1,
    "pose_refinement": 0,
    "pose_realign": False,
    "pose_prior_rotation_deg": 0.25,
    "pose_prior_translation_m": 0.005,
}
# Removed options: the values they may still hold (those that left them off).
REMOVED: dict[str, tuple[Any, ...]] = {
    "cost": ("cosine",),
    "cost_invalid": ("zero", "consistent"),
    "cost_parallax": (False,),
    "context_image": (False,),
    "patch_grid": ("reference",),
    "pose_realign": (False,),
}
# Flat key -> (part, key in the part) for the keys that move one-to-one.
MOVED: dict[str, tuple[str, str]] = {
    "hidden_dim": ("widths", "hidden"),
    "context_dim": ("widths", "context"),
    "proj_dim": ("widths", "projection"),
    "head_dim": ("widths", "head"),
    "context_width": ("widths", "context_stage"),
    "context_norm": ("widths", "context_norm"),
    "depth_encoding": ("inputs", "depth"),
    "scaffold_encoding": ("inputs", "scaffold"),
    "knot_inputs": ("inputs", "knots"),
    "ga_mean": ("inputs", "ga_mean"),
    "ga_std": ("inputs", "ga_std"),
    "scaffold_mean": ("inputs", "scaffold_mean"),
    "scaffold_std": ("inputs", "scaffold_std"),
    "input_resize": ("inputs", "resize"),
    "init_base": ("init", "base"),
    "init_scale": ("init", "scale"),
    "output_upsample": ("init", "upsample"),
    "cost_hypotheses": ("cost", "hypotheses"),
    "cost_validity": ("cost", "validity"),
    "cost_invalid": ("cost", "invalid"),
    "cost_contrast": ("cost", "contrast"),
    "cost_vertex": ("cost", "vertex"),
    "channels_last": ("layout", "channels_last"),
    "upsample_intermediate": ("layout", "upsample_intermediate"),
}
# Kept at the top of model.net.
TOP_LEVEL = ("working_hw", "iterations", "num_refs", "detach", "uncertainty")
TOP_LEVEL += ("min_depth", "max_depth")
# Flat keys that the new layout does not have at the top of model.net ("cost" is a string
# there, a mapping now).
FLAT_ONLY = frozenset(FLAT_DEFAULTS) - frozenset(TOP_LEVEL) - {"cost"}


def is_flat_refiner_config(net: Mapping) -> bool:
    """Whether ``net`` (a ``model.net`` node) is a refiner config with the flat keys."""
    if net.get("_target_") != REFINER_TARGET:
        return False
    return isinstance(net.get("cost"), str) or any(k in FLAT_ONLY for k in net)


def upgrade_flat_refiner_config(net: Mapping) -> dict:
    """The flat ``model.net`` keys of 3b1dba3's ``VIMDRefiner`` -> the nested parts.

    Keys other than the 45 (``_target_``, Hydra's ``_recursive_`` ...) are kept as they are;
    interpolations (``${..iterations}``) stay at the top level, where they resolve.

    Raises:
        ValueError: a removed option set to a value other than the one that left it off (one
            line naming the key and the commit that has it).
    """
    flat = {**FLAT_DEFAULTS, **{k: v for k, v in net.items() if k in FLAT_DEFAULTS}}
    for key, allowed in REMOVED.items():
        if flat[key] not in allowed:
            raise ValueError(
                f"model.net.{key}={flat[key]!r}: this refiner option was removed "
                f"(docs/decisions.md); commit {RESTORE_COMMIT} has it"
            )
    out: dict[str, Any] = {k: v for k, v in net.items() if k not in FLAT_DEFAULTS}
    out.update({k: flat[k] for k in TOP_LEVEL})
    parts: dict[str, dict[str, Any]] = {p: {} for p in ("widths", "inputs", "init", "cost")}
    parts["layout"] = {}
    for key, (part, name) in MOVED.items():
        parts[part][name] = flat[key]
    cost = parts["cost"]
    cost["hypotheses"] = list(cost["hypotheses"])
    cost["features"] = None
    if flat["feature_cost"]:
        cost["features"] = {
            "dim": flat["feature_dim"],
            "model": flat["feature_model"],
            "pretrained_path": flat["pretrained_path"],
        }
    cost["patches"] = None
    if flat["image_cost"]:
        alignment = None
        if flat["pose_refinement"]:
            alignment = {
                "iterations": flat["pose_refinement"],
                "prior_rotation_deg": flat["pose_prior_rotation_deg"],
                "prior_translation_m": flat["pose_prior_translation_m"],
            }
        cost["patches"] = {"step": flat["patch_step"], "pose_alignment": alignment}
    out.update(parts)
    if isinstance(out["working_hw"], tuple):
        out["working_hw"] = list(out["working_hw"])
    return out
