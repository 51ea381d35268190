"""The one way a checkpoint (or a parameter-free model of ``conf/``) becomes a ``DepthModule``:
the loader of ``eval.py``, ``vimd-infer``, :func:`vimd.predict`, ``vimd-export`` and the
benchmarks.

The model config is the checkpoint's own (:mod:`~vimd.workflow.runs.checkpoint_config`), then
only the model keys the user gave; it is allow-listed (:mod:`~vimd.workflow.runs.config_safety`:
its classes, and its trust switches and weight files against the user's own config) before it
is instantiated, and the weights are checked as they load
(:mod:`~vimd.workflow.runs.checkpoint_files`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from vimd.workflow.runs.checkpoint_config import (
    checkpoint_config,
    config_differences,
    model_config_for_checkpoint,
)
from vimd.workflow.runs.checkpoint_files import load_weights
from vimd.workflow.runs.config_safety import (
    MODEL_MODULES,
    check_targets,
    check_trusted_keys,
    upgrade_moved_targets,
)
from vimd.workflow.runs.overrides import plain
from vimd.workflow.runtime import compose_config

log = logging.getLogger(__name__)

# Models without weights: built from their config, no checkpoint needed.
PARAMETER_FREE = ("ga", "scaffold")


def parameter_free_config(model: str, overrides: Sequence[str] = ()) -> DictConfig:
    """``{"model": ..., "optim": {"lr": 0}}`` of a parameter-free model (``ga``, ``scaffold``)
    composed from ``conf/`` (``model=<model>``, the precomputed backbone, no experiment), then
    the ``model.KEY=VALUE`` dotlist ``overrides``."""
    composed = compose_config(
        "train", [f"model={model}", "model/backbone=precomputed", "~experiment"]
    )
    cfg = OmegaConf.create(
        {"model": OmegaConf.to_container(composed.model, resolve=False), "optim": {"lr": 0.0}}
    )
    if overrides:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    return cfg


def load_model(
    checkpoint: str | Path | None,
    *,
    config: str | Path | DictConfig | None = None,
    composed: DictConfig | None = None,
    overrides: Sequence[str] = (),
    model: str | None = None,
    who: str = "vimd",
) -> tuple[torch.nn.Module, DictConfig]:
    """Rebuild a checkpoint's ``DepthModule`` and load its weights.

    Args:
        checkpoint: Lightning ``.ckpt`` (``None`` only with a parameter-free ``model``).
        config: a run config (file or DictConfig) with a ``model`` node to use instead of the
            checkpoint's own (a warning lists where they differ).
        composed: the job's composed config (``eval.py``); ``None`` for the CLIs without one.
        overrides: with ``composed``, the job's Hydra overrides (only the model keys count);
            without it, a ``model.KEY=VALUE`` dotlist (``vimd-infer --set``), see
            :func:`~vimd.workflow.runs.checkpoint_config.model_config_for_checkpoint`.
        model: a parameter-free model, ``"ga"`` or ``"scaffold"`` (GA x scaffold), built from
            ``conf/model/<model>.yaml`` (:func:`parameter_free_config`); a ``checkpoint``
            given with it is loaded into it.
        who: the program named in the messages (``eval.py``, ``vimd-infer``).

    Returns:
        ``(module, model config)``; the module is in eval mode.
    """
    if model in PARAMETER_FREE:
        cfg = parameter_free_config(model, overrides)
        check_targets(cfg.model, f"{who} --set", MODEL_MODULES, prefix="model.")
        module = instantiate(cfg.model)
        if checkpoint is not None:
            load_weights(module, checkpoint)
        return module.eval(), cfg.model
    if checkpoint is None:
        raise ValueError("load_model: give a checkpoint (or model='ga' / 'scaffold')")
    stored, where = _stored_config(checkpoint, config, who)
    model_cfg = model_config_for_checkpoint(stored, composed, overrides, where, who)
    # The stored config comes from the checkpoint or its run folder: never run its code, and
    # never let it unpickle or load a file the user did not name.
    check_targets(model_cfg, where, MODEL_MODULES, prefix="model.")
    check_trusted_keys(model_cfg, where, _own_config(config, composed, overrides), "model.")
    module = instantiate(model_cfg)
    load_weights(module, checkpoint)
    return module.eval(), model_cfg


def _own_config(
    config: str | Path | DictConfig | None, composed: DictConfig | None, overrides: Sequence[str]
) -> DictConfig:
    """The user's own config a checkpoint's trust switches and weight paths must agree with: a
    config object passed in, else the job's composed config, else the ``--set`` dotlist (no
    composed config: every switch off, no weights file unless set there)."""
    if isinstance(config, DictConfig):
        return config if "model" in config else OmegaConf.create({"model": config})
    if composed is not None:
        return composed
    return OmegaConf.from_dotlist(list(overrides))


def _stored_config(
    checkpoint: str | Path, config: str | Path | DictConfig | None, who: str
) -> tuple[DictConfig, str]:
    """``(config, where it came from)`` to rebuild ``checkpoint`` with: ``config`` when given
    (warning where its model differs from the checkpoint's own), else the checkpoint's."""
    if isinstance(config, DictConfig):
        return config, "the given config"
    if config is None:
        return checkpoint_config(checkpoint)
    stored, where = upgrade_moved_targets(OmegaConf.load(config), str(config)), str(config)
    try:
        own, own_where = checkpoint_config(checkpoint)
    except FileNotFoundError:
        own = None
    if own is not None and "model" in own:
        diffs = config_differences(plain(stored.get("model", {})), plain(own.model))
        if diffs:
            log.warning(
                "%s: %s differs from the config of %s in %d model key(s) (%s): using %s",
                who,
                where,
                own_where,
                len(diffs),
                ", ".join(diffs),
                where,
            )
    return stored, where
