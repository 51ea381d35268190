"""Helpers of the workflow tests (train/eval/infer/export/notebooks): tiny overrides, run-dir
readers and the command-line runner. ``tests/conftest.py`` builds the session fixtures on them:
one synthetic world and one tiny trained run per test session, reused by every test."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from omegaconf import DictConfig, open_dict

from vimd.results import METRIC_KEYS as _DEPTH_METRICS
from vimd.workflow.runtime import compose_config as _compose

REPO_ROOT = Path(__file__).resolve().parents[2]
CONF_DIR = REPO_ROOT / "conf"

# 48x64 synthetic world: 2 train sequences (one is held out for validation) + 1 test sequence
# of 12 frames; the refiner works at the same size, so a step costs well under a second.
TINY_DATA = [
    "data.generation.height=48",
    "data.generation.width=64",
    "data.generation.n_frames=12",
    "data.generation.n_train_sequences=2",
    "data.generation.n_test_sequences=1",
    "data.generation.progress=false",
    "data.batch_size=2",
    "data.num_workers=0",
]
TINY_MODEL = ["model.net.working_hw=[48,64]"]
TINY_TRAINER = [
    "trainer=cpu",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=2",
    "trainer.num_sanity_val_steps=0",
    "trainer.enable_model_summary=false",
    "logger=none",
]
# Every method entry of a metrics.json holds at least these.
METRIC_KEYS = {*_DEPTH_METRICS, "n_images"}

# The tiny synthetic world as command-line overrides of `python train.py` / `python eval.py`
# (README commands exercised as written, followed by these size overrides only).
CLI_TINY = [
    *TINY_DATA,
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=2",
]


def compose_config(
    config_name: str = "train",
    overrides: list[str] | tuple[str, ...] | None = None,
    tmp_dir: Path | None = None,
) -> DictConfig:
    """Compose `conf/<config_name>.yaml` with overrides, as Hydra would for `python train.py`
    (:func:`vimd.workflow.runtime.compose_config`).

    With ``tmp_dir`` every path (data, cache, logs, run dir) points below it.
    """
    if tmp_dir is None:
        return _compose(config_name, list(overrides or []), conf_dir=CONF_DIR)
    cfg = _compose(
        config_name,
        list(overrides or []),
        conf_dir=CONF_DIR,
        run_dir=tmp_dir / "run",
        cwd=REPO_ROOT,
    )
    with open_dict(cfg):
        cfg.paths.root_dir = str(tmp_dir)
        cfg.paths.data_dir = str(tmp_dir / "data")
        cfg.paths.cache_dir = str(tmp_dir / "cache")
        cfg.paths.log_dir = str(tmp_dir / "logs")
        cfg.paths.output_dir = str(tmp_dir / "run")
    return cfg


def tiny(data_root: Path, trainer: bool = True) -> tuple[str, ...]:
    """Overrides for a tiny run reading the synthetic world generated under ``data_root``."""
    out = [*TINY_DATA, f"data.root={data_root}", *TINY_MODEL]
    return tuple(out + (TINY_TRAINER if trainer else []))


def compose(config_name: str, overrides: list[str] | tuple[str, ...], tmp: Path) -> DictConfig:
    """``conf/<config_name>.yaml`` composed with ``overrides``, every path below ``tmp``."""
    os.environ.setdefault("WANDB_MODE", "offline")
    return compose_config(config_name, list(overrides), tmp)


def read_metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def methods(metrics: dict) -> set[str]:
    """The method entries of a metrics.json (its ``units`` entry is none)."""
    return {m for m in metrics if m != "units"}


def cli_workdir(tmp: Path) -> Path:
    """A fresh working directory in which `python train.py` / `python eval.py` run as in a
    clone (the scripts and conf/ are links to the repository's); logs, caches and data land in
    it, nothing in the repository."""
    tmp.mkdir(parents=True, exist_ok=True)
    for name in ("train.py", "eval.py", "conf"):
        link = tmp / name
        if not link.exists():
            link.symlink_to(REPO_ROOT / name)
    return tmp


def run_cli(
    cwd: Path, *args: str, timeout: int = 600, env: dict | None = None
) -> subprocess.CompletedProcess[str]:
    """``python <args>`` in ``cwd``; returns the CompletedProcess (text, captured)."""
    full_env = dict(os.environ, WANDB_MODE="offline", OMP_NUM_THREADS="2", COLUMNS="200")
    full_env.pop("VIMD_ROOT", None)
    full_env |= env or {}
    return subprocess.run(
        [sys.executable, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
    )


def only_run_dir(parent: Path) -> Path:
    """The single run directory below ``parent`` (``logs/<task>/runs``)."""
    runs = [p for p in parent.iterdir() if p.is_dir()]
    assert len(runs) == 1, runs
    return runs[0]
