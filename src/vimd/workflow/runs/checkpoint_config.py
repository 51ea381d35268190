"""The config a checkpoint carries, and the model config it is rebuilt with.

Every checkpoint ``train.py`` writes carries the run's resolved config under
:data:`RUN_CONFIG_KEY` (plain containers, so it loads with ``weights_only=True``); older
checkpoints fall back to the run dir's ``config_resolved.yaml``.
:func:`model_config_for_checkpoint` takes the checkpoint's ``model`` node, then only the model
keys the user gave on the command line (``model.net.working_hw=[...]``, ``model=...``,
``model/backbone=...``, ``ablation=...``); a warning lists every key where the composed config
and the checkpoint differ.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from omegaconf import DictConfig, OmegaConf

from vimd.workflow.runs.checkpoint_files import read_checkpoint
from vimd.workflow.runs.config_safety import upgrade_moved_targets
from vimd.workflow.runs.overrides import (
    flatten,
    hydra_choices,
    is_group,
    keys_set_by,
    parse_overrides,
    plain,
)

log = logging.getLogger(__name__)

RUN_CONFIG_KEY = "vimd_config"


class ConfigInCheckpoint(pl.Callback):
    """Store the run's resolved config (and Hydra's group choices) in every checkpoint, under
    :data:`RUN_CONFIG_KEY`, as plain containers (``weights_only=True`` loads them)."""

    def __init__(self, config: Mapping[str, Any], choices: Mapping[str, Any] | None = None):
        super().__init__()
        self.config = dict(config)
        self.choices = {str(k): (None if v is None else str(v)) for k, v in (choices or {}).items()}

    def on_save_checkpoint(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        checkpoint[RUN_CONFIG_KEY] = {"config": self.config, "choices": self.choices}


def find_run_config(checkpoint: str | Path) -> Path:
    """The resolved config of the run a checkpoint belongs to (``<run>/checkpoints/x.ckpt``)."""
    ckpt = Path(checkpoint)
    for run in (ckpt.parent.parent, ckpt.parent):
        for name in ("config_resolved.yaml", ".hydra/config.yaml"):
            if (run / name).is_file():
                return run / name
    raise FileNotFoundError(
        f"{ckpt} carries no '{RUN_CONFIG_KEY}' and there is no config_resolved.yaml next to it "
        f"(looked in {ckpt.parent.parent} and {ckpt.parent}); pass the run's config "
        "(--config <run dir>/config_resolved.yaml)"
    )


def checkpoint_config(checkpoint: str | Path) -> tuple[DictConfig, str]:
    """``(config, where it came from)`` of a checkpoint: its embedded config, else its run's."""
    p = Path(checkpoint)
    # Only the config is read here: the weights are verified when they are loaded.
    data = read_checkpoint(p, verify=False, mmap=True)
    stored = data.get(RUN_CONFIG_KEY)
    if isinstance(stored, dict) and isinstance(stored.get("config"), dict):
        where = f"{p} ({RUN_CONFIG_KEY})"
        return upgrade_moved_targets(OmegaConf.create(stored["config"]), where), where
    path = find_run_config(p)
    return upgrade_moved_targets(OmegaConf.load(path), str(path)), str(path)


def _resolved_model(cfg: DictConfig, where: str) -> DictConfig:
    if "model" not in cfg or not isinstance(cfg.model, DictConfig):
        raise KeyError(f"config {where} has no 'model' node")
    return OmegaConf.create(plain(cfg.model))


_ABSENT = object()


def _fmt(v: Any) -> str:
    return "<absent>" if v is _ABSENT else repr(v)


def config_differences(composed: Mapping[str, Any], stored: Mapping[str, Any]) -> list[str]:
    """Dotted keys (sorted) whose values differ between two plain nested dicts."""
    a, b = flatten(composed), flatten(stored)
    return sorted(k for k in a.keys() | b.keys() if a.get(k, _ABSENT) != b.get(k, _ABSENT))


def model_config_for_checkpoint(
    stored: DictConfig,
    composed: DictConfig | None = None,
    overrides: Sequence[str] = (),
    where: str = "checkpoint",
    who: str = "vimd",
) -> DictConfig:
    """The ``model`` node to rebuild a checkpoint's model with.

    Args:
        stored: the checkpoint's (or its run's) config, with a ``model`` node.
        composed: the job's composed config (``eval.py``); ``None`` for the CLIs without one.
        overrides: with ``composed``, the job's Hydra overrides (only the model keys count:
            ``model.*``, ``model=``, ``model/...=``, ``ablation=``); without it, a dotlist of
            ``model.KEY=VALUE`` (``vimd-infer --set``).
        where, who: names for the messages.

    Returns:
        the checkpoint's model config with only the user's model keys replaced. Logs a warning
        listing every key where ``composed`` and the checkpoint differ, and which one is used.
    """
    model = _resolved_model(stored, where)
    user_keys: set[str] = set()
    if composed is None:
        for _op, key, _value in parse_overrides(overrides):
            if not key.startswith("model."):
                raise ValueError(f"{who}: override {key!r} is not a model key (model.KEY=VALUE)")
        if overrides:
            merged = OmegaConf.merge(
                OmegaConf.create({"model": plain(model)}), OmegaConf.from_dotlist(list(overrides))
            )
            model = OmegaConf.create(plain(merged.model))
        return model

    comp_model = _resolved_model(composed, "composed")
    choices = hydra_choices()
    for op, key, value in parse_overrides(overrides):
        if is_group(key, choices):
            if key == "model":
                model = OmegaConf.create(plain(comp_model))
                user_keys |= set(flatten(plain(comp_model)))
            elif key.startswith("model/"):
                sub = key[len("model/") :].replace("/", ".")
                OmegaConf.update(model, sub, plain(OmegaConf.select(comp_model, sub)), merge=False)
                user_keys |= {f"{sub}.{k}" for k in flatten(plain(comp_model.get(sub)) or {})}
            elif key == "ablation" and value not in ("", "null"):
                for sub in keys_set_by("ablation", value):
                    OmegaConf.update(
                        model, sub, plain(OmegaConf.select(comp_model, sub)), merge=False
                    )
                    user_keys.add(sub)
        elif key.startswith("model."):
            sub = key[len("model.") :]
            if op == "delete":
                parent, _, leaf = sub.rpartition(".")
                node = OmegaConf.select(model, parent) if parent else model
                if isinstance(node, DictConfig) and leaf in node:
                    node.pop(leaf)
            else:
                value_node = OmegaConf.select(comp_model, sub)
                OmegaConf.update(model, sub, plain(value_node), merge=False, force_add=True)
            user_keys.add(sub)
    diffs = config_differences(plain(comp_model), plain(_resolved_model(stored, where)))
    if diffs:
        a, b = flatten(plain(comp_model)), flatten(plain(_resolved_model(stored, where)))
        lines = []
        for k in diffs:
            given = any(k == u or k.startswith(u + ".") for u in user_keys)
            used = "command line" if given else "checkpoint"
            lines.append(
                f"  model.{k}: checkpoint {_fmt(b.get(k, _ABSENT))}, composed "
                f"{_fmt(a.get(k, _ABSENT))} -> {used}"
            )
        log.warning(
            "%s: the model config of %s differs from the composed config in %d key(s); the "
            "checkpoint's values are used unless given on the command line:\n%s",
            who,
            where,
            len(diffs),
            "\n".join(lines),
        )
    return model
