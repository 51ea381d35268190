"""Every config option composes (train and eval), and the experiment-workflow groups
(trainer, logger, callbacks) instantiate into working Lightning objects."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import lightning as L
import pytest
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, RichProgressBar
from lightning.pytorch.loggers import CSVLogger, WandbLogger
from omegaconf import DictConfig, OmegaConf

from vimd.workflow.callbacks import DepthImageLogger, RNGStateCheckpoint
from vimd.workflow.runtime import instantiate_group

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


GROUPS = ["data", "model", "model/backbone", "ablation", "trainer", "logger", "callbacks"]
GROUPS += ["debug", "experiment"]
# Every option with train.yaml; with eval.yaml the groups an evaluation changes (the others
# are the same files, so composing them twice would only cost time).
CASES = [("train", g, o) for g in GROUPS for o in options(g)]
CASES += [("eval", g, o) for g in ("data", "model", "experiment") for o in options(g)]


def test_every_group_has_options() -> None:
    for g in GROUPS:
        assert options(g), f"conf/{g}/ has no options"
    assert {"default", "cpu", "gpu", "ddp", "debug"} <= set(options("trainer"))
    assert {"wandb", "csv", "none"} <= set(options("logger"))
    assert {"default", "none"} <= set(options("callbacks"))
    assert {"default", "fdr"} <= set(options("debug"))
    assert {
        "paper_void150",
        "paper_tartanair",
        "paper_artable_zeroshot",
        "paper_reduction",
        "paper_ablation",
    } <= set(options("experiment"))


@pytest.mark.parametrize(
    ("config_name", "group", "option"), CASES, ids=[f"{c}:{g}={o}" for c, g, o in CASES]
)
def test_option_composes(
    cfg_factory: Callable[..., DictConfig], config_name: str, group: str, option: str
) -> None:
    cfg = cfg_factory(config_name, [f"{group}={option}"])
    assert cfg.data._target_.startswith("vimd.")
    assert cfg.model._target_ == "vimd.models.depth_module.DepthModule"
    assert cfg.trainer._target_ == "lightning.pytorch.trainer.Trainer"
    assert cfg.optim.lr > 0
    choices = cfg.hydra.runtime.choices
    if group not in ("experiment", "debug"):
        assert choices[group] == option


def test_experiments_carry_the_paper_hyperparameters(
    cfg_factory: Callable[..., DictConfig],
) -> None:
    for name, lr in (("paper_void150", 1e-4), ("paper_tartanair", 1e-5)):
        cfg = cfg_factory("train", [f"experiment={name}"])
        assert cfg.model.optimizer._target_ == "torch.optim.AdamW"
        assert cfg.model.optimizer.lr == pytest.approx(lr)
        assert cfg.model.optimizer.weight_decay == pytest.approx(1e-3)
        assert (cfg.model.scheduler.step_size, cfg.model.scheduler.gamma) == (8, 0.5)
        assert cfg.trainer.max_epochs == 25 and cfg.data.batch_size == 8
        assert list(cfg.model.backbone.input_hw) == [224, 384]
        assert cfg.hydra.runtime.choices["model/backbone"] == "dpt_hybrid"
    red = cfg_factory("eval", ["experiment=paper_reduction"])
    assert list(red.eval.reduction) == [0, 10, 50, 80]
    zs = cfg_factory("eval", ["experiment=paper_artable_zeroshot"])
    assert list(zs.eval.iters) == [0, 3] and zs.data.sparse_outlier_m == pytest.approx(0.08)
    abl = cfg_factory("train", ["experiment=paper_ablation"])
    rows = str(abl.hydra.sweeper.params.ablation).split(",")
    assert set(rows) <= set(options("ablation")) and len(rows) == 5
    # A command-line choice wins over the experiment's defaults.
    overridden = cfg_factory("train", ["experiment=paper_void150", "model=ga"])
    assert overridden.model.method_name == "ga"


def test_trainer_logger_callbacks_instantiate(
    cfg_factory: Callable[..., DictConfig], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("WANDB_MODE", raising=False)
    cfg = cfg_factory("train", ["logger=wandb", "trainer=cpu"])
    HydraConfig.instance().set_config(cfg)
    # wandb is offline unless WANDB_MODE says otherwise
    assert cfg.logger.wandb.mode == "offline" and cfg.logger.wandb.offline is False
    monkeypatch.setenv("WANDB_MODE", "online")
    assert cfg.logger.wandb.mode == "online"
    monkeypatch.setenv("WANDB_MODE", "offline")

    callbacks = instantiate_group(cfg.callbacks, "callback")
    kinds = {type(c) for c in callbacks}
    assert {
        ModelCheckpoint,
        LearningRateMonitor,
        RichProgressBar,
        DepthImageLogger,
        RNGStateCheckpoint,
    } <= kinds
    ckpt = next(c for c in callbacks if isinstance(c, ModelCheckpoint))
    assert ckpt.monitor == "val/model/imae" and ckpt.mode == "min"
    assert Path(ckpt.dirpath) == tmp_path / "run" / "checkpoints"
    # last.ckpt comes from its own every-epoch callback (not the monitored one's save_last).
    last = [c for c in callbacks if isinstance(c, ModelCheckpoint) and c.filename == "last"]
    assert len(last) == 1 and last[0].monitor is None and last[0].dirpath == ckpt.dirpath
    loggers = instantiate_group(cfg.logger, "logger")
    assert isinstance(loggers[0], WandbLogger)
    assert loggers[0]._wandb_init["mode"] == "offline"
    # No `anonymous` for wandb.init: W&B warned on every run that it has no effect.
    assert "anonymous" not in loggers[0]._wandb_init
    csv_cfg = cfg_factory("train", ["logger=csv"])
    csv_logger = instantiate_group(csv_cfg.logger, "logger")[0]
    assert isinstance(csv_logger, CSVLogger)
    # Lightning's CSV log has its own name: the run dir's metrics.csv is the test table.
    csv_logger.log_metrics({"train/loss": 1.0}, step=0)
    csv_logger.save()
    assert [p.name for p in (tmp_path / "run" / "csv").rglob("*.csv")] == ["train_log.csv"]
    assert instantiate_group(cfg_factory("train", ["logger=none"]).logger, "logger") == []
    assert instantiate_group(cfg_factory("eval").callbacks, "callback") == []

    for option in ("default", "cpu", "debug"):
        tcfg = cfg_factory("train", [f"trainer={option}"]).trainer
        trainer = instantiate(tcfg, logger=False, callbacks=[], enable_progress_bar=False)
        assert isinstance(trainer, L.Trainer)
    ddp = cfg_factory("train", ["trainer=ddp"]).trainer
    assert ddp.strategy == "ddp" and ddp.devices == 2 and ddp.sync_batchnorm
    assert cfg_factory("train", ["debug=fdr"]).trainer.fast_dev_run is True


def test_slurm_launcher_example_composes(cfg_factory: Callable[..., DictConfig]) -> None:
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    cfg = cfg_factory("train", ["hydra/launcher=slurm_example"])
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert launcher.gpus_per_node == 2 and launcher.tasks_per_node == 2


def test_train_py_cfg_job_composes() -> None:
    env = dict(os.environ, HYDRA_FULL_ERROR="1")
    out = subprocess.run(
        [sys.executable, "train.py", "--cfg", "job", "model=sml", "ablation=no_gru"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "_target_: vimd.models.depth_module.DepthModule" in out.stdout
    assert "iterations: 0" in out.stdout  # the no_gru ablation reached the model


def test_model_configs_own_their_defaults(cfg_factory: Callable[..., DictConfig]) -> None:
    """No ablation applies unless named: model=sml keeps its own loss and iterations."""
    sml = cfg_factory("train", ["model=sml"])
    assert sml.model.loss.kind == "l1" and sml.model.iterations == 0
    assert cfg_factory("train", ["model=vimd_large"]).model.loss.kind == "laplace"
    named = cfg_factory("train", ["model=sml", "ablation=full"])
    assert named.model.loss.kind == "laplace"  # an ablation named on the command line applies


def test_demo_sizing_lives_in_the_experiment(cfg_factory: Callable[..., DictConfig]) -> None:
    """`python train.py` is the demo; another dataset gets the paper's schedule, not the demo's."""
    demo = cfg_factory("train", [])
    assert demo.data._target_.endswith("SyntheticDataModule")
    assert (demo.trainer.max_epochs, demo.optim.lr) == (4, 1.0e-4)
    assert list(demo.model.net.working_hw) == [128, 160]
    explicit = cfg_factory("train", ["experiment=demo"])
    assert explicit.data._target_.endswith("SyntheticDataModule")
    assert explicit.trainer.max_epochs == 4
    void = cfg_factory("train", ["data=void"])
    assert (void.trainer.max_epochs, void.optim.lr) == (25, 1.0e-4)
    assert list(void.model.net.working_hw) == [288, 384]
    # The data config sets only data (and the paper's per-dataset rate).
    synthetic = (CONF / "data" / "synthetic.yaml").read_text()
    assert "trainer:" not in synthetic and "working_hw" not in synthetic
    # Training pose noise is off by default in every dataset config.
    for name in ("synthetic", "void", "tartanair", "ar_table"):
        assert cfg_factory("train", [f"data={name}"]).data.augmentation.pose_noise is False


def test_benchmark_recipe_per_model(cfg_factory: Callable[..., DictConfig]) -> None:
    """`python train.py` and `experiment=synthetic_benchmark` train the same refiner,
    `model=vimd` (the patch cost at every second pixel of a cell, the VIO poses aligned
    photometrically, a 32-channel update), the benchmark for 1,300 steps under a cosine
    learning rate; `model=sml` under it gets the shared sizing and loss, the full-size refiner
    and the paper's keep their own costs and the VIO poses."""
    bench = cfg_factory("train", ["experiment=synthetic_benchmark"])
    net = bench.model.net
    assert bench.hydra.runtime.choices["model"] == "vimd"
    assert bench.model.method_name == "vimd" and net.cost.features is None
    assert net.widths.hidden == 32 and list(net.working_hw) == [128, 160]
    # the update reads the cost's contrast and vertex over the references seeing every
    # hypothesis; the patch cost at every second pixel of a cell, the context at full width
    assert net.cost.contrast and net.cost.vertex and net.cost.invalid == "consistent"
    assert net.cost.patches.step == 2 and net.widths.context_stage == 48
    # the VIO poses aligned photometrically before the iterations, under the VIO error's prior
    alignment = net.cost.patches.pose_alignment
    assert alignment.iterations == 5
    assert (alignment.prior_rotation_deg, alignment.prior_translation_m) == (0.25, 0.005)
    # the default model is the benchmark's, with its model-side recipe (not its schedule)
    default = cfg_factory("train", [])
    assert default.hydra.runtime.choices["model"] == "vimd"
    for key in ("net.widths", "net.inputs", "net.init", "net.cost", "loss", "uncertainty"):
        assert OmegaConf.select(default.model, key) == OmegaConf.select(bench.model, key), key
    void = cfg_factory("train", ["model=vimd", "data=void"]).model
    assert (void.loss.kind, void.loss.space, void.uncertainty) == ("l1", "log", False)
    assert (void.training_poses, void.training_gt_fraction) == ("auto", 0.5)
    assert bench.model.scheduler._target_ == "vimd.models.schedules.WarmupCosineLR"
    assert bench.model.scheduler.total_steps == bench.trainer.max_steps == 1300
    # the paper's per-epoch StepLR stays one option away
    step = cfg_factory("train", ["experiment=synthetic_benchmark", "model/scheduler=step"])
    assert step.model.scheduler._target_ == "torch.optim.lr_scheduler.StepLR"
    assert bench.data.min_translation == 0.10 and bench.optim.lr == 3.0e-4
    # the measured recipe: every frame a target of the 200-sequence world, L1, no variance head
    assert bench.data.train_targets == "all" and bench.data.generation.n_train_sequences == 200
    assert bench.model.loss.kind == "l1" and not bench.model.uncertainty
    # L1 on log depth, for SML too; the paper's depth L1 and Laplace loss in the paper's refiner
    assert bench.model.loss.space == "log"
    assert cfg_factory("train", ["model=vimd_paper"]).model.loss.space == "depth"
    assert not bench.model.net.uncertainty and bench.trainer.val_check_interval == 0.25
    assert bench.model.training_poses == "auto" and not bench.model.use_gt_poses
    assert cfg_factory("train", ["model=vimd_large"]).model.training_poses == "vio"
    sml = cfg_factory("train", ["experiment=synthetic_benchmark", "model=sml"])
    assert sml.model.method_name == "sml" and "widths" not in sml.model.net
    assert sml.model.scheduler.total_steps == 1300 and sml.model.loss.space == "log"
    assert list(sml.model.net.working_hw) == [128, 160] and sml.data.min_translation == 0.10
    assert sml.model.training_gt_fraction == 0.5
    full = cfg_factory("train", ["experiment=synthetic_benchmark", "model=vimd_large"])
    assert full.model.net.widths.hidden == 128 and full.model.net.cost.features.model == "resnet18"
    assert full.model.net.cost.patches.pose_alignment is None  # measured on the fast refiner only
    large = cfg_factory("train", ["model=vimd_large"]).model.net.cost
    assert not large.contrast and not large.vertex and large.invalid == "zero"
    paper = cfg_factory("train", ["model=vimd_paper"]).model.net
    assert paper.cost.patches is None and list(paper.cost.hypotheses) == [1.0]
    assert paper.inputs.scaffold == "minmax" and paper.init.base == "ga"
    # every refiner config builds, complete in itself (no defaults chain on another refiner)
    for name in ("vimd", "vimd_large", "vimd_paper"):
        text = (CONF / "model" / f"{name}.yaml").read_text()
        assert not re.search(r"^\s*- vimd", text, re.MULTILINE), name
        composed = cfg_factory("train", [f"model={name}", "model.net.working_hw=[32,48]"])
        instantiate(composed.model.net)
    # the out-of-distribution test worlds use the training world's keyframe spacing
    for world in ("synthetic_ood_prior", "synthetic_ood_noise"):
        assert cfg_factory("eval", [f"data={world}"]).data.min_translation == 0.10
