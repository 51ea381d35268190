"""End-to-end training runs on the tiny synthetic world: the default run, checkpoints and
metrics files, exact resume after a crash, and a multirun over every ablation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import lightning.pytorch as pl
import pytest
import torch
from helpers.workflow import (
    CLI_TINY,
    METRIC_KEYS,
    cli_workdir,
    compose,
    methods,
    read_metrics,
    run_cli,
)
from omegaconf import OmegaConf, open_dict

from vimd.workflow.runs.checkpoint_files import resolve_ckpt_path
from vimd.workflow.runs.errors import CheckpointError
from vimd.workflow.train import train

REPO = Path(__file__).resolve().parents[1]


def test_default_run_end_to_end(trained_run: Path) -> None:
    """The session run (model=vimd_large, data=synthetic), fit + test."""
    run = trained_run
    metrics = read_metrics(run)
    assert methods(metrics) - {"scaffold"} == {"ga", "vimd"}
    for method in methods(metrics):
        assert list(metrics[method]) == ["0"]
        assert set(metrics[method]["0"]) >= METRIC_KEYS
        assert metrics[method]["0"]["n_images"] > 0
    assert (run / "metrics.md").read_text().count("|") > 10
    assert (run / "metrics.csv").read_text().startswith("reduction %,metric,unit,ga,")
    resolved = OmegaConf.load(run / "config_resolved.yaml")
    assert resolved.model.method_name == "vimd" and "${" not in OmegaConf.to_yaml(resolved)
    ckpts = sorted(p.name for p in (run / "checkpoints").glob("*.ckpt"))
    assert "last.ckpt" in ckpts and any(p.startswith("epoch_000") for p in ckpts)
    # Checkpoints hold only tensors and primitives: they load with weights_only=True.
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
    assert ckpt["global_step"] == 2 and "state_dict" in ckpt and ckpt["optimizer_states"]
    # Panels were written every step and at validation, all the same width (one column per
    # tile, each with a title and a colour bar).
    images = sorted((run / "images").glob("*.png"))
    assert any("train_panels" in p.name for p in images)
    assert any("val_panels_step" in p.name for p in images)
    shapes = {cv2.imread(str(p)).shape for p in images}
    assert len({s[1] for s in shapes}) == 1 and next(iter(shapes))[1] > 4 * 64
    # The run dir's metrics.csv is ours alone; Lightning's CSV logger (logger=csv) is elsewhere.
    assert not list(run.rglob("*/metrics.csv"))
    # The offline W&B run (logger=wandb) holds the same panels as media files.
    (wandb_run,) = list((run / "wandb").glob("offline-run-*"))
    panels = list((wandb_run / "files" / "media" / "images").rglob("*.png"))
    assert panels and all(cv2.imread(str(p)) is not None for p in panels)


def test_fast_dev_run_and_ga_skip_fit(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> None:
    tmp = tmp_path_factory.mktemp("fdr")
    cfg = compose("train", [*tiny_overrides, "debug=fdr"], tmp)
    assert cfg.trainer.fast_dev_run is True
    train(cfg)
    assert methods(read_metrics(Path(cfg.paths.output_dir))) - {"scaffold"} == {"ga", "vimd"}

    tmp2 = tmp_path_factory.mktemp("ga")
    cfg = compose("train", [*tiny_overrides, "model=ga"], tmp2)
    with open_dict(cfg):
        cfg.callbacks.keep = {"_target_": "test_train.KeepTestMetrics"}
    KeepTestMetrics.metrics = {}
    train(cfg)
    run = Path(cfg.paths.output_dir)
    assert methods(read_metrics(run)) - {"scaffold"} == {"ga"}
    # GA as "the model" equals the GA baseline computed in the same pass: metrics.json has one
    # "ga" entry for both, so compare the two rows the module logged.
    logged = KeepTestMetrics.metrics
    for k in ("mae", "rmse", "imae"):
        assert f"test/ga/{k}" in logged and f"test/model/{k}" in logged
        assert logged[f"test/model/{k}"] == pytest.approx(logged[f"test/ga/{k}"])
    assert not (run / "checkpoints").exists() or not list((run / "checkpoints").glob("*.ckpt"))


def test_resolve_ckpt_path_errors(tmp_path: Path) -> None:
    assert resolve_ckpt_path(None, tmp_path) is None
    with pytest.raises(FileNotFoundError, match="hydra.run.dir"):
        resolve_ckpt_path("last", tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_ckpt_path(str(tmp_path / "nope.ckpt"), tmp_path)
    (tmp_path / "checkpoints").mkdir()
    torch.save({"state_dict": {}}, tmp_path / "checkpoints" / "last.ckpt")
    assert resolve_ckpt_path(str(tmp_path), tmp_path).endswith("last.ckpt")
    # An empty file (an interrupted save) is refused, naming it (tests/test_faults.py).
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="last.ckpt is empty"):
        resolve_ckpt_path(str(tmp_path), tmp_path)


class KeepTestMetrics(pl.Callback):
    """Keeps the trainer's ``callback_metrics`` at the end of the test (class-level, read by
    the test)."""

    metrics: dict[str, float] = {}

    def on_test_end(self, trainer, pl_module) -> None:  # type: ignore[no-untyped-def]
        KeepTestMetrics.metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}


class CrashAtEpoch(pl.Callback):
    """Simulates a killed job: raises at the first training batch of ``epoch`` while
    ``armed`` (class-level: the resumed run restores the same callbacks from its record)."""

    armed = False

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # type: ignore[no-untyped-def]
        if CrashAtEpoch.armed and trainer.current_epoch == self.epoch:
            raise RuntimeError("simulated kill")


class CountTrainBatches(pl.Callback):
    """Counts the training batches a run executes (class-level, read by the test)."""

    count = 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # type: ignore[no-untyped-def]
        CountTrainBatches.count += 1


@pytest.mark.slow
def test_resume_after_kill_equals_uninterrupted(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> None:
    overrides = [
        *tiny_overrides,
        "trainer.max_epochs=2",
        "trainer.deterministic=true",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
    ]
    ref_tmp = tmp_path_factory.mktemp("uninterrupted")
    ref = compose("train", overrides, ref_tmp)
    train(ref)
    expected = read_metrics(Path(ref.paths.output_dir))

    tmp = tmp_path_factory.mktemp("killed")
    cfg = compose("train", overrides, tmp)
    with open_dict(cfg):
        cfg.callbacks.crash = {"_target_": "test_train.CrashAtEpoch", "epoch": 1}
        cfg.callbacks.count = {"_target_": "test_train.CountTrainBatches"}
    CrashAtEpoch.armed = True
    try:
        with pytest.raises(RuntimeError, match="simulated kill"):
            train(cfg)
    finally:
        CrashAtEpoch.armed = False
    run = Path(cfg.paths.output_dir)
    assert not (run / "metrics.json").exists()
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["epoch"] == 0

    # The resume restores the run's recorded config (its callbacks included); the test's own
    # callback classes are allowed because this job's config names them too (a run folder's
    # config may otherwise only name vimd / torch.optim / Lightning classes).
    resumed = compose("train", [*overrides, "ckpt_path=last"], tmp)
    with open_dict(resumed):
        resumed.callbacks.crash = {"_target_": "test_train.CrashAtEpoch", "epoch": 1}
        resumed.callbacks.count = {"_target_": "test_train.CountTrainBatches"}
    CountTrainBatches.count = 0
    train(resumed)
    assert CountTrainBatches.count == 2  # only epoch 1 ran: it resumed, not restarted
    got = read_metrics(run)
    final = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    ref_final = torch.load(
        Path(ref.paths.output_dir) / "checkpoints" / "last.ckpt", weights_only=True
    )
    assert final["global_step"] == ref_final["global_step"] == 4
    for k, v in ref_final["state_dict"].items():
        torch.testing.assert_close(final["state_dict"][k], v, msg=f"weight {k} differs")
    assert final["lr_schedulers"] == ref_final["lr_schedulers"]
    for method in methods(expected):
        for k, v in expected[method]["0"].items():
            assert got[method]["0"][k] == pytest.approx(v, rel=1e-6), (method, k)


@pytest.mark.slow
def test_multirun_over_every_ablation(tmp_path: Path) -> None:
    """`python train.py -m ablation='glob(*)'` (README): one job and run dir per ablation, in
    the sweep dir Hydra picks (no hydra.sweep.dir); vimd-report aggregates them."""
    cwd = cli_workdir(tmp_path)
    n_ablations = len(list((REPO / "conf" / "ablation").glob("*.yaml")))
    res = run_cli(cwd, "train.py", "-m", "ablation=glob(*)", *CLI_TINY, "debug=fdr", timeout=900)
    assert res.returncode == 0, res.stderr[-4000:]
    # debug=* runs are logged under logs/debug (task_name of conf/debug/default.yaml).
    (sweep,) = list((cwd / "logs" / "debug" / "multiruns").iterdir())
    # One run dir per job (numbered job folders below the sweep dir).
    runs = sorted(p.parent for p in sweep.rglob("metrics.json"))
    assert len(runs) == n_ablations == len(set(runs))
    names = {json.dumps(sorted(methods(read_metrics(r)) - {"scaffold"})) for r in runs}
    assert names == {json.dumps(["ga", "vimd"])}
    from vimd.workflow.report import write_report

    written = write_report(sweep, tables=("ablation",))
    rows = [
        line for line in written["ablation_md"].read_text().splitlines() if line.startswith("| ")
    ]
    baselines = [r for r in rows if r.startswith("| – |")]
    assert len(rows) == 1 + len(baselines) + n_ablations  # header, GA/scaffold, one per ablation
    full = next(r for r in rows if r.startswith("| full |"))
    assert full.rstrip().endswith("| ✓ | ✓ | ✓ | 1 |")
    lowres = next(r for r in rows if r.startswith("| lowres_l1 |"))
    assert lowres.rstrip().endswith("| ✗ | ✗ | ✗ | 1 |")


def test_last_checkpoint_follows_every_epoch(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> None:
    """With lr 0 the validation metric never improves after epoch 0, yet last.ckpt must hold
    the final epoch (so `ckpt_path=last` resumes from the latest state, not the best one)."""
    tmp = tmp_path_factory.mktemp("last_ckpt")
    overrides = [
        *tiny_overrides,
        "trainer.max_epochs=3",
        "optim.lr=0.0",
        "test=false",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
    ]
    cfg = compose("train", overrides, tmp)
    train(cfg)
    ckpt_dir = Path(cfg.paths.output_dir) / "checkpoints"
    last = torch.load(ckpt_dir / "last.ckpt", weights_only=True, map_location="cpu")
    assert last["epoch"] == 2 and last["global_step"] == 6
    (best,) = [p for p in ckpt_dir.glob("epoch_*.ckpt")]
    assert best.name.startswith("epoch_000")  # no later epoch improved on it


def test_ema_callbacks_checkpoint_holds_the_moving_average(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> None:
    """`callbacks=ema`: last.ckpt's state_dict (what eval.py loads) is the exponential moving
    average of the weights after each optimizer step from update_starting_at_step on, the raw
    weights are kept beside it, and a model loaded from it is the average."""
    from vimd.workflow.runs.model_loader import load_model

    tmp = tmp_path_factory.mktemp("ema")
    record = tmp / "steps.pt"
    decay, start = 0.6, 2
    overrides = [
        *tiny_overrides,
        "callbacks=ema",
        f"callbacks.weight_averaging.decay={decay}",
        f"callbacks.weight_averaging.update_starting_at_step={start}",
        "+callbacks.recorder._target_=helpers.recorder.WeightRecorder",
        f"+callbacks.recorder.path={record}",
        "trainer.max_epochs=3",
        "test=false",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
    ]
    cfg = compose("train", overrides, tmp)
    train(cfg)
    steps = torch.load(record, weights_only=True)["steps"]
    assert len(steps) == 6
    last_path = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
    last = torch.load(last_path, weights_only=True, map_location="cpu")
    # the average's first update (after step start + 1) copies the weights, then each step
    # blends in decay * average + (1 - decay) * weights
    trained = [k for k in steps[0] if not torch.equal(steps[0][k], steps[-1][k])]
    assert trained
    moved = 0.0
    for key in trained:
        expected = steps[start][key].clone()
        for w in steps[start + 1 :]:
            expected = decay * expected + (1.0 - decay) * w[key]
        torch.testing.assert_close(last["state_dict"][key], expected)
        torch.testing.assert_close(last["current_model_state"][key], steps[-1][key])
        moved = max(moved, float((expected - steps[-1][key]).abs().max()))
    assert moved > 1e-3  # the average is not the last iterate
    model, _ = load_model(last_path)
    loaded = model.state_dict()
    for key in trained:
        torch.testing.assert_close(loaded[key], last["state_dict"][key])
