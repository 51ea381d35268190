"""Shared fixtures: compose the real Hydra configs with the compose API, on the CPU, tiny."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, open_dict

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"

# Two cores: keep torch from oversubscribing them when pytest runs alongside other work.
torch.set_num_threads(min(2, os.cpu_count() or 1))
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MPLBACKEND", "Agg")


def compose_config(
    config_name: str = "train",
    overrides: list[str] | None = None,
    tmp_dir: Path | None = None,
) -> DictConfig:
    """Compose `conf/<config_name>.yaml` with overrides, as Hydra would for `python train.py`.

    With ``tmp_dir`` every path (data, cache, logs, run dir) points below it.
    """
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=overrides or [], return_hydra_config=True)
    if tmp_dir is not None:
        with open_dict(cfg):
            cfg.paths.root_dir = str(tmp_dir)
            cfg.paths.data_dir = str(tmp_dir / "data")
            cfg.paths.cache_dir = str(tmp_dir / "cache")
            cfg.paths.log_dir = str(tmp_dir / "logs")
            cfg.paths.output_dir = str(tmp_dir / "run")
            cfg.hydra.runtime.output_dir = str(tmp_dir / "run")
            cfg.hydra.job.num = 0
            cfg.hydra.runtime.cwd = str(REPO_ROOT)
    return cfg


@pytest.fixture
def cfg_factory(tmp_path: Path) -> Callable[..., DictConfig]:
    """`cfg_factory("train", ["model=sml"])` -> a composed config rooted in `tmp_path`."""

    def factory(config_name: str = "train", overrides: list[str] | None = None) -> DictConfig:
        return compose_config(config_name, overrides, tmp_path)

    yield factory
    GlobalHydra.instance().clear()
