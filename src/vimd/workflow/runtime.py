"""The plumbing every vimd job shares, below ``train``, ``evaluate``, ``inference`` and
``export``: Hydra configs outside ``@hydra.main``, config groups, checkpoints and models,
devices, W&B runs and console noise.

* :func:`compose_config` -- the one way to compose ``conf/<name>.yaml`` outside ``@hydra.main``
  (tests, notebooks, ``vimd-prepare cache-depth``, the parameter-free models of
  :func:`load_model`); :func:`ensure_hydra_config` installs its ``hydra`` node.
* :func:`instantiate_group`, :func:`resolve_ckpt_path`, :func:`finish_wandb`.
* :func:`load_model` (a checkpoint, or ``ga`` / ``scaffold`` from ``conf/``) and
  :func:`load_checkpoint_weights`: the loaders of ``eval.py``, ``vimd-infer``,
  :func:`vimd.predict` and ``vimd-export`` (:mod:`vimd.workflow.runs` checks the files).
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.loggers import Logger, WandbLogger
from omegaconf import DictConfig, OmegaConf, open_dict

from vimd.workflow.runs import (
    MODEL_MODULES,
    CheckpointError,
    check_targets,
    checkpoint_problem,
    load_weights,
    newest_good_checkpoint,
)
from vimd.workflow.runs import load_model as load_checkpoint_model

log = logging.getLogger(__name__)

# Models without weights: built from their config, no checkpoint needed.
PARAMETER_FREE = ("ga", "scaffold")


# ---------------------------------------------------------------------------------------------
# Configs outside @hydra.main
# ---------------------------------------------------------------------------------------------


def find_conf_dir() -> Path:
    """The repository's ``conf/`` (``$VIMD_CONF_DIR`` overrides, for an installed package)."""
    env = os.environ.get("VIMD_CONF_DIR")
    candidates = [Path(env)] if env else []
    candidates += [Path(__file__).resolve().parents[3] / "conf", Path.cwd() / "conf"]
    for c in candidates:
        if (c / "train.yaml").is_file():
            return c
    raise FileNotFoundError(
        f"cannot find conf/train.yaml (looked in {[str(c) for c in candidates]}); "
        "set VIMD_CONF_DIR to the vimd config folder"
    )


def compose_config(
    config_name: str = "train",
    overrides: Sequence[str] = (),
    *,
    conf_dir: str | Path | None = None,
    job_name: str = "app",
    run_dir: str | Path | None = None,
    cwd: str | Path | None = None,
) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra ``overrides`` as ``python train.py``
    would, with Hydra's own node (``return_hydra_config=True``).

    Args:
        conf_dir: the config folder (``None``: :func:`find_conf_dir`).
        job_name: ``hydra.job.name`` (Hydra's default ``app``).
        run_dir: fills ``hydra.runtime.output_dir`` (``${hydra:runtime.output_dir}``, the run
            dir) and sets ``hydra.job.num = 0``, which only a Hydra app would do.
        cwd: fills ``hydra.runtime.cwd``.

    Install the result with :func:`ensure_hydra_config` before resolving ``${hydra:...}``.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(
        config_dir=str(conf_dir if conf_dir is not None else find_conf_dir()),
        version_base="1.3",
        job_name=job_name,
    ):
        cfg = compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)
    if run_dir is not None or cwd is not None:
        with open_dict(cfg):
            if cwd is not None:
                cfg.hydra.runtime.cwd = str(cwd)
            if run_dir is not None:
                cfg.hydra.runtime.output_dir = str(run_dir)
                cfg.hydra.job.num = 0
    return cfg


def ensure_hydra_config(cfg: DictConfig) -> None:
    """Make ``${hydra:...}`` interpolations resolvable when ``cfg`` was composed outside
    ``@hydra.main`` (the compose API of tests and notebooks).

    A config that carries its own ``hydra`` node always installs it, even when an earlier job
    of the same process left one behind: the run records, the resume checks and the
    interpolations must all describe this job.
    """
    if "hydra" in cfg:
        HydraConfig.instance().set_config(cfg)


def instantiate_group(node: DictConfig | None, what: str) -> list[Any]:
    """Instantiate every ``_target_`` entry of a config group node (callbacks, loggers)."""
    if not node:
        return []
    if not isinstance(node, DictConfig):
        raise TypeError(f"{what} config must be a mapping of name -> config, got {type(node)}")
    out = []
    for name, conf in node.items():
        if isinstance(conf, DictConfig) and "_target_" in conf:
            log.info("Instantiating %s <%s> (%s)", what, conf._target_, name)
            out.append(instantiate(conf))
    return out


def resolve_ckpt_path(ckpt_path: str | None, output_dir: Path) -> str | None:
    """``None`` | ``last`` (-> ``<run dir>/checkpoints/last.ckpt``) | a run dir | a file.

    A file that is empty or not a complete ``torch.save`` archive (an interrupted save, a full
    disk) is refused here, before anything of the run is touched, with a
    :class:`vimd.workflow.runs.CheckpointError` naming it and the newest good checkpoint beside it.
    """
    if ckpt_path is None or str(ckpt_path) == "":
        return None
    p = Path(str(ckpt_path))
    if str(ckpt_path) == "last":
        p = output_dir / "checkpoints" / "last.ckpt"
        if not p.is_file():
            raise FileNotFoundError(
                f"ckpt_path=last but {p} does not exist; resume with the old run dir: "
                "`python train.py ckpt_path=last hydra.run.dir=<that run dir>`"
            )
    elif p.is_dir():
        candidates = [p / "checkpoints" / "last.ckpt", p / "last.ckpt"]
        found = [c for c in candidates if c.is_file()]
        if not found:
            raise FileNotFoundError(f"ckpt_path={p} is a directory without checkpoints/last.ckpt")
        p = found[0]
    elif not p.is_file():
        raise FileNotFoundError(f"ckpt_path={p} does not exist")
    problem = checkpoint_problem(p)
    if problem is not None:
        good = newest_good_checkpoint(p.parent, exclude=p)
        hint = (
            f"the newest good checkpoint there is {good}: resume with ckpt_path={good}"
            if good is not None
            else "no other complete checkpoint is in that folder: retrain, or restore a copy"
        )
        raise CheckpointError(f"ckpt_path: checkpoint {p} {problem}; {hint}")
    return str(p)


# ---------------------------------------------------------------------------------------------
# Models and checkpoints
# ---------------------------------------------------------------------------------------------


def load_checkpoint_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
    """Load a Lightning checkpoint's ``state_dict`` into ``model`` (``weights_only=True``):
    see :func:`vimd.workflow.runs.load_weights`."""
    return load_weights(model, path)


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
    config: str | Path | DictConfig | None = None,
    overrides: Sequence[str] = (),
    model: str | None = None,
) -> torch.nn.Module:
    """Instantiate ``DepthModule`` for a checkpoint and load its weights: the one loader of
    ``vimd-infer``, :func:`vimd.predict` and ``vimd-export``
    (:func:`vimd.workflow.runs.load_model`, which ``eval.py`` calls with its composed config).

    Args:
        checkpoint: Lightning ``.ckpt`` (``None`` only with a parameter-free ``model``).
        config: a run config (file or DictConfig) with a ``model`` node to use instead of the
            checkpoint's own (a warning lists where they differ).
        overrides: ``model.KEY=VALUE`` dotlist applied to the checkpoint's model config
            (``model.iterations=0``).
        model: a parameter-free model, ``"ga"`` or ``"scaffold"`` (GA x scaffold), built from
            ``conf/model/<model>.yaml`` (:func:`parameter_free_config`).
    """
    if model in PARAMETER_FREE:
        cfg = parameter_free_config(model, overrides)
        check_targets(cfg.model, "vimd-infer --set", MODEL_MODULES, prefix="model.")
        module = instantiate(cfg.model)
        if checkpoint is not None:
            load_weights(module, checkpoint)
        return module.eval()
    if checkpoint is None:
        raise ValueError("load_model: give a checkpoint (or model='ga' / 'scaffold')")
    module, _ = load_checkpoint_model(
        checkpoint, config=config, overrides=overrides, who="vimd-infer"
    )
    return module


def to_device(batch: Any, device: torch.device) -> Any:
    """A collated batch with every tensor (in nested dicts too) on ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch


# ---------------------------------------------------------------------------------------------
# Loggers and console noise
# ---------------------------------------------------------------------------------------------


def finish_wandb(loggers: list[Logger], exit_code: int | None = None) -> None:
    """Close the W&B run so the next multirun job starts its own (``exit_code=1``: failed)."""
    if any(isinstance(lg, WandbLogger) for lg in loggers):
        import wandb

        wandb.finish(exit_code=exit_code)


class _DropMessages:
    """A logging filter dropping records whose message starts with one of ``prefixes``."""

    def __init__(self, prefixes: Sequence[str]) -> None:
        self.prefixes = tuple(prefixes)

    def filter(self, record: Any) -> bool:
        return not str(record.getMessage()).lstrip().startswith(self.prefixes)


_QUIET = {"done": False}


def quiet_third_party() -> None:
    """Silence what every run printed and no user acts on: Lightning's litlogger/litmodels
    tips, the ``LeafSpec`` deprecation warning of Lightning's pytree helper, ONNX tracer
    warnings. Our own messages and real warnings stay. Idempotent."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    if _QUIET["done"]:
        return
    _QUIET["done"] = True
    tips = _DropMessages(["💡 Tip:"])
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(tips)
