"""The README's workflow commands as a user types them, in a fresh working directory: a Hydra
sweep, evaluation of a checkpoint without repeating its overrides, a resume typed without the
original overrides, and the one-line error of a missing dataset.

Each command is run as written in the README (``python train.py -m ablation=full,no_gru``,
``python eval.py ckpt_path=<run>``, ``python train.py ckpt_path=last hydra.run.dir=<run>``),
followed only by the size overrides of the tiny synthetic world where a run trains.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from helpers.workflow import CLI_TINY, cli_workdir, methods, only_run_dir, run_cli

METRICS = ("mae", "rmse", "absrel", "imae", "irmse", "iabsrel")


_OUTPUT: dict[str, str] = {}


@pytest.fixture(scope="module")
def no_gru_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """``python train.py ablation=no_gru`` (tiny, default logger: offline W&B):
    ``(working dir, run dir)``."""
    cwd = cli_workdir(tmp_path_factory.mktemp("cli_no_gru"))
    res = run_cli(cwd, "train.py", "ablation=no_gru", *CLI_TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    _OUTPUT["train"] = res.stdout + res.stderr
    return cwd, only_run_dir(cwd / "logs" / "train" / "runs")


def test_a_training_run_prints_our_table_and_no_third_party_noise(
    no_gru_run: tuple[Path, Path],
) -> None:
    """No litlogger tip, no LeafSpec deprecation, no W&B anonymous-setting warning and one
    metrics table (ours: GA | scaffold | model with the ratios), then where it wrote it."""
    _, run = no_gru_run
    out = _OUTPUT["train"]
    for noise in ("litlogger", "Tip:", "LeafSpec", "anonymous setting", "Test metric"):
        assert noise not in out, noise
    assert out.count("┃ metric") == 1
    header = next(line for line in out.splitlines() if "┃ metric" in line)
    cols = [c.strip() for c in header.strip("┃").split("┃")]
    assert cols[:3] == ["metric", "unit", "ga"] and "vimd vs GA" in cols
    assert f"train.py: wrote metrics.json, metrics.md, metrics.csv to {run}" in out


def _read(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


@pytest.mark.slow
def test_readme_multirun_sweep_runs_as_written(tmp_path: Path) -> None:
    """`python train.py -m ablation=full,no_gru` with no hydra.sweep.dir (it failed with
    `HydraConfig was not set (full_key: hydra.sweep.dir)`), then `vimd-report` on the sweep
    labels one column per ablation."""
    cwd = cli_workdir(tmp_path)
    res = run_cli(cwd, "train.py", "-m", "ablation=full,no_gru", *CLI_TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "HydraConfig was not set" not in res.stderr
    (sweep,) = list((cwd / "logs" / "train" / "multiruns").iterdir())
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in jobs] == ["0", "1"]
    for job, ablation in zip(jobs, ("full", "no_gru"), strict=True):
        assert f"ablation={ablation}" in yaml.safe_load((job / ".hydra" / "overrides.yaml").open())
        assert {"ga", "vimd"} <= methods(_read(job))
    # The no_gru job really ran without refinement iterations.
    no_gru = yaml.safe_load((jobs[1] / "config_resolved.yaml").open())
    assert no_gru["model"]["iterations"] == 0
    assert _read(jobs[0])["vimd"]["0"]["mae"] != _read(jobs[1])["vimd"]["0"]["mae"]

    from vimd.workflow.report import main as report_main

    assert report_main([str(sweep), "--table", "reduction"]) == 0
    md = (sweep / "report" / "table_reduction.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Reduction"))
    # One labelled column per ablation, not one "Ours" pooling both.
    assert "MAE Ours (full)" in header and "MAE Ours (no_gru)" in header
    row = next(line for line in md.splitlines() if line.startswith("| 0 |"))
    cols = [c.strip().strip("*") for c in header.strip("|").split("|")]
    cells = [c.strip().strip("*") for c in row.strip("|").split("|")]
    got = dict(zip(cols, cells, strict=True))
    for job, ablation in zip(jobs, ("full", "no_gru"), strict=True):
        assert float(got[f"MAE Ours ({ablation})"]) == pytest.approx(
            _read(job)["vimd"]["0"]["mae"], abs=0.006
        )


def test_eval_builds_the_model_from_the_checkpoint(no_gru_run: tuple[Path, Path]) -> None:
    """`python eval.py ckpt_path=<no_gru run>` without `ablation=no_gru` (it failed with a list
    of missing keys) reproduces the run's own test, at the run's working size; a warning lists
    the keys where the composed config differs; a key given on the command line wins."""
    cwd, run = no_gru_run
    res = run_cli(cwd, "eval.py", f"ckpt_path={run}", *CLI_TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout + res.stderr
    ev = only_run_dir(cwd / "logs" / "eval" / "runs")
    assert "eval.py: wrote metrics.json, metrics.md, metrics.csv" in out and str(ev) in out
    assert "model.iterations: checkpoint 0, composed 3 -> checkpoint" in out
    # The demo sizing of the training run (128x160), not eval's composed default: the issue's
    # case (a demo checkpoint evaluated at 288x384).
    assert "model.net.working_hw: checkpoint [128, 160], composed [288, 384] -> checkpoint" in out
    trained, got = _read(run), _read(ev)
    for k in METRICS:
        assert got["vimd"]["0"][k] == pytest.approx(trained["vimd"]["0"][k], rel=1e-5), k
    record = yaml.safe_load((ev / "config_resolved.yaml").open())
    assert record["model"]["iterations"] == 0
    assert record["model"]["net"]["working_hw"] == [128, 160]
    # The console table shows AUSE/ECE of the Laplace head (mm like MAE) next to the metrics.
    assert "ause_mae" in out and "ece" in out
    assert got["units"]["ause_mae"] == got["units"]["mae"] == "mm"

    res = run_cli(cwd, "eval.py", f"ckpt_path={run}", "model.net.working_hw=[32,48]", *CLI_TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "model.net.working_hw: checkpoint [128, 160], composed [32, 48] -> command line" in (
        res.stdout + res.stderr
    )
    newest = max((cwd / "logs" / "eval" / "runs").iterdir())
    record = yaml.safe_load((newest / "config_resolved.yaml").open())
    assert record["model"]["net"]["working_hw"] == [32, 48]


@pytest.mark.slow
def test_resume_typed_without_overrides_keeps_the_record(tmp_path: Path) -> None:
    """`python train.py ckpt_path=last hydra.run.dir=<no_gru run>` restores the run's config
    (it failed and had overwritten .hydra/ with the defaults); the record is untouched, the
    resume is appended to the history; a conflicting group option is refused before any file
    changes."""
    cwd = cli_workdir(tmp_path)
    res = run_cli(cwd, "train.py", "ablation=no_gru", *CLI_TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    run = only_run_dir(cwd / "logs" / "train" / "runs")
    record = {
        p: (run / p).read_bytes()
        for p in (".hydra/overrides.yaml", ".hydra/hydra.yaml", "config_resolved.yaml")
    }
    res = run_cli(cwd, "train.py", "ckpt_path=last", f"hydra.run.dir={run}", "ablation=full")
    assert res.returncode == 2
    assert "trained with ablation=no_gru" in res.stderr and "Traceback" not in res.stderr
    assert all((run / p).read_bytes() == b for p, b in record.items())

    # The README's resume command, as written; it continues for one more epoch.
    res = run_cli(cwd, "train.py", "ckpt_path=last", f"hydra.run.dir={run}", "trainer.max_epochs=2")
    assert res.returncode == 0, res.stderr[-3000:]
    for p in (".hydra/overrides.yaml", ".hydra/hydra.yaml"):
        assert (run / p).read_bytes() == record[p], p
    resolved = yaml.safe_load((run / "config_resolved.yaml").open())
    assert resolved["model"]["iterations"] == 0 and resolved["trainer"]["max_epochs"] == 2
    assert resolved["data"]["generation"]["height"] == 48  # the run's own data, not the default
    history = yaml.safe_load((run / ".hydra" / "overrides_history.yaml").open())
    assert [h["resumed"] for h in history] == [False, True]
    assert "ablation=no_gru" in history[0]["overrides"]
    assert history[1]["overrides"] == ["ckpt_path=last", "trainer.max_epochs=2"]
    import torch

    last = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
    assert last["epoch"] == 1 and last["global_step"] == 4
    # vimd-report still labels the run by its own ablation.
    from vimd.workflow.report import find_runs

    assert [r.ablation for r in find_runs(run)] == ["no_gru"]


def test_missing_dataset_is_one_message_and_leaves_nothing(tmp_path: Path) -> None:
    """`python train.py data=void` without the dataset: our message alone (no traceback, no
    W&B banner), exit status 2, and no run directory or W&B run left behind."""
    cwd = cli_workdir(tmp_path)
    res = run_cli(cwd, "train.py", "data=void")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert lines[-1].startswith("train.py: error: ") and "VOID root does not exist" in lines[-1]
    # No traceback and no W&B banner (the run was never opened); Lightning's two device lines
    # are all that precedes our message.
    assert "Traceback" not in res.stderr and "wandb:" not in res.stderr + res.stdout
    assert len(lines) <= 3, res.stderr
    runs = cwd / "logs" / "train" / "runs"
    assert not runs.exists() or not list(runs.iterdir())
