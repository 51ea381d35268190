"""Shared helpers of the workflow tests (train/eval/infer/export/notebooks): tiny overrides and
one tiny trained run per test session, reused by every test that needs a checkpoint."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import compose_config
from omegaconf import DictConfig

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
METRIC_KEYS = {"mae", "rmse", "absrel", "imae", "irmse", "iabsrel", "n_images"}

_SESSION: dict[str, Path] = {}


def shared_data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One generated synthetic world per session (generation is deterministic and cached)."""
    if "data" not in _SESSION:
        _SESSION["data"] = tmp_path_factory.mktemp("synthetic")
    return _SESSION["data"]


def tiny(tmp_path_factory: pytest.TempPathFactory, trainer: bool = True) -> list[str]:
    """Overrides for a tiny run reading the session's synthetic world."""
    root = shared_data_root(tmp_path_factory)
    out = [*TINY_DATA, f"data.root={root}", *TINY_MODEL]
    return out + (TINY_TRAINER if trainer else [])


def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Train the default model once (1 epoch, 2 steps) and return its run dir."""
    if "run" not in _SESSION:
        from vimd.train import train

        run_root = tmp_path_factory.mktemp("trained")
        overrides = [
            *tiny(tmp_path_factory),
            "callbacks.image_logger.every_n_steps=1",
            "logger=wandb",  # offline (WANDB_MODE unset or offline in tests)
        ]
        cfg = compose_config("train", overrides, run_root)
        train(cfg)
        _SESSION["run"] = Path(cfg.paths.output_dir)
    return _SESSION["run"]


def read_metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def compose(config_name: str, overrides: list[str], tmp: Path) -> DictConfig:
    os.environ.setdefault("WANDB_MODE", "offline")
    return compose_config(config_name, overrides, tmp)


def methods(metrics: dict) -> set[str]:
    """The method entries of a metrics.json (its ``units`` entry is none)."""
    return {m for m in metrics if m != "units"}


# The tiny synthetic world as command-line overrides of `python train.py` / `python eval.py`
# (README commands exercised as written, followed by these size overrides only).
CLI_TINY = [
    *TINY_DATA,
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=2",
]
REPO_ROOT = Path(__file__).resolve().parents[1]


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


def run_cli(cwd: Path, *args: str, timeout: int = 600, env: dict | None = None):  # noqa: ANN201
    """``python <args>`` in ``cwd``; returns the CompletedProcess (text, captured)."""
    import subprocess
    import sys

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
