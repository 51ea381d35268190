"""`train(cfg)`: the training job behind ``python train.py`` (a plain function, so tests and
sweepers call it directly).

One job = one Hydra run directory (``paths.output_dir``)::

    <run dir>/
      .hydra/                 composed config, overrides, hydra config, overrides_history
      config_resolved.yaml    the config with every interpolation resolved
      checkpoints/            last.ckpt and the best by val/model/imae
      metrics.json|.md|.csv   the final test: {method: {reduction %: {metric: value}}}
      images/                 dashboard panels (callbacks.image_logger.save_dir)
      wandb/ or csv/          the logger's files

Steps: seed -> instantiate data, model, callbacks, loggers, trainer -> fit (skipped for the
parameter-free ``ga`` model) -> test with the best checkpoint (else the last, else the
in-memory weights) -> write the metrics files and print the GA-vs-model table.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
from hydra.utils import instantiate
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import Logger
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from vimd.results import clean_metrics, print_results, reduction_key, write_metrics_files
from vimd.workflow.callbacks import LogHyperparams
from vimd.workflow.runs.checkpoint_config import ConfigInCheckpoint
from vimd.workflow.runs.checkpoint_files import load_weights, resolve_ckpt_path
from vimd.workflow.runs.errors import RunConfigError
from vimd.workflow.runs.overrides import hydra_choices
from vimd.workflow.runs.records import (
    has_record,
    is_fresh,
    remove_failed_run,
    restore_run_config,
    write_records,
)
from vimd.workflow.runtime import (
    OptionError,
    check_depth_ranges,
    check_seed,
    ensure_hydra_config,
    finish_wandb,
    instantiate_group,
    option_text,
    quiet_third_party,
)

log = logging.getLogger(__name__)

# The per-step cosine schedule (conf/model/scheduler/cosine.yaml), whose steps are checked.
_COSINE = "vimd.models.schedules.WarmupCosineLR"


def plain_config(cfg: DictConfig) -> dict[str, Any]:
    """Resolved config as plain containers (for logger hyperparameters), without ``hydra``."""
    container = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(container, dict)
    container.pop("hydra", None)
    return container


def best_or_last_checkpoint(callbacks: list[Callback]) -> str | None:
    """The checkpoint to test: the ModelCheckpoint callback's best, else its last, else ``None``."""
    for cb in callbacks:
        if isinstance(cb, ModelCheckpoint):
            if cb.best_model_path and Path(cb.best_model_path).is_file():
                return cb.best_model_path
            if cb.last_model_path and Path(cb.last_model_path).is_file():
                return cb.last_model_path
    return None


def collect_test_results(
    model: L.LightningModule, reduction: float
) -> dict[str, dict[str, dict[str, float]]]:
    """``{method: {reduction: metrics}}`` of the module's last test epoch."""
    per_method = model.test_results()
    return {m: {reduction_key(reduction): clean_metrics(v)} for m, v in per_method.items()}


def _number(node: Any, key: str) -> tuple[str, Any]:
    """``(the key a user sets, its value)`` of ``node[key]``: ``optim.lr`` when the model's
    ``lr`` is the ``${optim.lr}`` interpolation, else the node's own key."""
    target = node._get_full_key(key)
    if OmegaConf.is_interpolation(node, key):
        target = str(node._get_node(key)._value()).strip("${}")
    return target, node.get(key)


def _as_float(key: str, value: Any, advice: str) -> float:
    try:
        if isinstance(value, bool):
            raise ValueError
        number = float(value)
    except (TypeError, ValueError):
        raise OptionError(key, value, f"not a number; {advice}") from None
    if not math.isfinite(number):
        raise OptionError(key, value, advice)
    return number


def check_train_options(cfg: DictConfig) -> None:
    """The optimiser's learning rate and the cosine schedule's steps, checked before the data,
    the model or a run record is made (else they fail after the first batch, or inside
    Lightning, with a traceback)."""
    model = cfg.get("model") or {}
    optimizer = model.get("optimizer")
    if isinstance(optimizer, DictConfig) and "lr" in optimizer:
        key, value = _number(optimizer, "lr")
        if _as_float(key, value, "use a learning rate >= 0, e.g. 1e-4") < 0:
            raise OptionError(key, value, "the learning rate must be >= 0, e.g. 1e-4")
    scheduler = model.get("scheduler")
    if not isinstance(scheduler, DictConfig) or scheduler.get("_target_") != _COSINE:
        return
    key, total = _number(scheduler, "total_steps")
    advice = (
        "the cosine schedule decays over the run's optimiser steps: set trainer.max_steps=N "
        "(N > 0) or model.scheduler.total_steps=N, or use model/scheduler=step"
    )
    steps = _as_float(key, total, advice)
    if steps <= 0:
        raise OptionError(key, total, advice)
    warmup = _as_float("model.scheduler.warmup_steps", scheduler.get("warmup_steps", 0), "")
    if not 0 <= warmup < steps:
        raise OptionError(
            "model.scheduler.warmup_steps",
            scheduler.get("warmup_steps"),
            f"must be in [0, {key}={option_text(total)})",
        )
    ratio = _as_float("model.scheduler.final_lr_ratio", scheduler.get("final_lr_ratio", 0.05), "")
    if not 0.0 <= ratio <= 1.0:
        raise OptionError(
            "model.scheduler.final_lr_ratio", ratio, "must be in [0, 1] (of the base rate)"
        )


def train(cfg: DictConfig) -> float | None:
    """Train and test one configuration; returns the best ``val/model/imae`` (or, without
    training, the test ``imae`` of the model) for sweepers, ``None`` when neither exists.

    ``ckpt_path=last`` (or any checkpoint) into a run dir that already holds a run resumes that
    run with its own recorded config (:func:`vimd.workflow.runs.records.restore_run_config`); its
    records are rewritten only after the checkpoint was shown to fit the model. A job that fails
    before it wrote a checkpoint leaves no run dir behind.
    """
    ensure_hydra_config(cfg)
    quiet_third_party()
    output_dir = Path(cfg.paths.output_dir)
    rank0 = rank_zero_only.rank == 0
    fresh = is_fresh(output_dir)
    loggers: list[Logger] = []
    try:
        resumed = not fresh and has_record(output_dir)
        if resumed and cfg.get("ckpt_path") in (None, "") and rank0:
            raise RunConfigError(
                f"{output_dir} already holds a run; resume it with `ckpt_path=last "
                f"hydra.run.dir={output_dir}` or train into a new run dir"
            )
        resumed = resumed and cfg.get("ckpt_path") not in (None, "")
        if resumed:
            cfg = restore_run_config(cfg, output_dir)
            log.info("resuming the run in %s with its recorded config", output_dir)
        check_train_options(cfg)
        check_depth_ranges(cfg)
        seed = check_seed(cfg.get("seed"))
        if seed is not None:
            L.seed_everything(seed, workers=True, verbose=False)

        log.info("Instantiating datamodule <%s>", cfg.data._target_)
        datamodule: L.LightningDataModule = instantiate(cfg.data)
        log.info("Instantiating model <%s>", cfg.model._target_)
        model: L.LightningModule = instantiate(cfg.model)
        method = getattr(model, "method_name", "model")
        trainable = any(p.requires_grad for p in model.parameters()) and method != "ga"
        ckpt_path = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir) if trainable else None
        if ckpt_path is not None:
            # Fails here, naming the file, before any record of the run is rewritten.
            load_weights(model, ckpt_path)
        callbacks: list[Callback] = instantiate_group(cfg.get("callbacks"), "callback")
        callbacks += [ConfigInCheckpoint(plain_config(cfg), hydra_choices())]
        callbacks += [LogHyperparams(plain_config(cfg))]
        loggers = instantiate_group(cfg.get("logger"), "logger")
        if not loggers:
            # LearningRateMonitor refuses a Trainer without logger (logger=none runs, tests).
            callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
        trainer: L.Trainer = instantiate(
            cfg.trainer, callbacks=callbacks, logger=loggers if loggers else False
        )
        if rank0:
            write_records(cfg, output_dir, resumed=resumed, extra={"ckpt_path": ckpt_path})

        result: float | None = None
        if trainable:
            trainer.fit(model, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
            score = next(
                (
                    cb.best_model_score
                    for cb in callbacks
                    if isinstance(cb, ModelCheckpoint) and cb.best_model_score is not None
                ),
                trainer.callback_metrics.get("val/model/imae"),
            )
            result = None if score is None else float(score)
        else:
            log.info("method %s has no trainable parameter: skipping fit", method)
        if cfg.get("test", True):
            if trainer.fast_dev_run:
                ckpt = None  # fast_dev_run writes no checkpoint: test the in-memory weights
            else:
                ckpt = best_or_last_checkpoint(callbacks) if trainable else None
            log.info("Testing with %s", ckpt or "the in-memory weights")
            # verbose=False: our table below replaces Lightning's.
            trainer.test(
                model, datamodule=datamodule, ckpt_path=ckpt, weights_only=True, verbose=False
            )
            if trainer.is_global_zero:
                results = collect_test_results(model, float(getattr(datamodule, "reduction", 0)))
                # Shown first: a failed write (a full disk) must not lose the numbers.
                print_results(results, title=f"test: {method} ({output_dir})")
                written = write_metrics_files(results, output_dir)
                names = ", ".join(p.name for p in written.values())
                print(f"train.py: wrote {names} to {output_dir}")
            if result is None:
                value = trainer.callback_metrics.get("test/model/imae")
                result = None if value is None else float(value)
    except BaseException:
        finish_wandb(loggers, exit_code=1)
        loggers = []
        if fresh and rank0:
            remove_failed_run(output_dir)
        raise
    finally:
        finish_wandb(loggers)
    return result
