"""`evaluate(cfg)`: the evaluation job behind ``python eval.py`` (the paper's protocol).

``python eval.py ckpt_path=<run>/checkpoints/last.ckpt data=void`` (or ``model=ga`` without a
checkpoint) tests the test split at every requested setting and writes, in the run dir:

* ``metrics.json`` -- ``{method: {reduction %: {mae, rmse, absrel, imae, irmse, iabsrel,
  n_images[, ause_mae, ause_rmse, aurg_mae, aurg_rmse, ece]}}}``; method ``ga`` and the model's
  name, with a suffix for non-default test settings: ``vimd[iters=0]``,
  ``vimd[pose_noise=0.05m/2.5deg]``;
* ``metrics.md`` / ``metrics.csv`` -- the same as tables;
* ``uncertainty.json``, ``sparsification.png``, ``calibration.png`` -- uncertainty quality of
  models with a log-variance head (at the first reduction level, no pose noise).

Options (the ``eval`` node; each a list to sweep inside one job):
``eval.reduction=[0,10,50,80]`` (Tab. II), ``eval.pose_noise=[[0,0],[0.05,2.5]]``
(translation m, rotation deg), ``eval.iters=[0,3]`` (Tab. III), ``eval.uncertainty=true``.
"""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf

from vimd.logging_utils import format_metrics_table, markdown_table
from vimd.uncertainty import (
    UncertaintyEvaluator,
    plot_calibration,
    plot_sparsification,
)

log = logging.getLogger(__name__)

METRIC_KEYS: tuple[str, ...] = ("mae", "rmse", "absrel", "imae", "irmse", "iabsrel")
# Units of vimd.metrics: depth errors in mm, inverse-depth errors in 1/km (the paper's).
METRIC_UNITS = {"mae": "mm", "rmse": "mm", "imae": "1/km", "irmse": "1/km"}
Results = dict[str, dict[str, dict[str, Any]]]


def reduction_key(reduction: float) -> str:
    """``10.0 -> "10"``, ``12.5 -> "12.5"``: the metrics.json key of a reduction level."""
    r = float(reduction)
    return str(int(r)) if r.is_integer() else str(r)


def clean_metrics(vals: Mapping[str, Any]) -> dict[str, Any]:
    """Plain floats, ``n_images`` as int (the module's values may be tensors or floats)."""
    out: dict[str, Any] = {}
    for k, v in vals.items():
        v = float(v.item() if isinstance(v, torch.Tensor) else v)
        out[k] = int(round(v)) if k in ("n_images", "n_empty") else v
    return out


def check_finite(results: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> None:
    """Raise if any metric is NaN/inf: a table must never silently hold a NaN."""
    bad = [
        f"{m}/{r}/{k}={v}"
        for m, per_red in results.items()
        for r, vals in per_red.items()
        for k, v in vals.items()
        if isinstance(v, float) and not torch.isfinite(torch.tensor(v))
    ]
    if bad:
        raise FloatingPointError(f"non-finite metrics: {', '.join(bad)}")


def write_metrics_files(results: Results, output_dir: str | Path) -> dict[str, Path]:
    """Write ``metrics.json``, ``metrics.md`` and ``metrics.csv`` into ``output_dir``."""
    check_finite(results)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(results, indent=2, sort_keys=False) + "\n")
    header, rows = format_metrics_table(results, METRIC_KEYS)
    (out / "metrics.md").write_text(markdown_table(header, rows))
    with (out / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return {k: out / f"metrics.{k}" for k in ("json", "md", "csv")}


def print_results(results: Results, title: str = "test metrics") -> None:
    """Print one rich table per reduction level: a row per metric, a column per method, and
    the model's relative change against GA (negative = better)."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=120)
    reductions: list[str] = []
    for per_red in results.values():
        reductions += [r for r in per_red if r not in reductions]
    for red in reductions:
        methods = [m for m in results if red in results[m]]
        console.print(f"[bold]{title}[/bold] | sparse point reduction {red} %")
        table = Table()
        table.add_column("metric")
        table.add_column("unit")
        for m in methods:
            table.add_column(m, justify="right")
        others = [m for m in methods if m != "ga"]
        if "ga" in methods and others:
            table.add_column(f"{others[0]} vs GA", justify="right")
        for k in METRIC_KEYS:
            cells = [
                f"{float(results[m][red][k]):.4f}" if k in results[m][red] else "-" for m in methods
            ]
            if "ga" in methods and others:
                ga, mo = results["ga"][red].get(k), results[others[0]][red].get(k)
                cells.append(f"{100.0 * (mo - ga) / ga:+.1f} %" if ga and mo is not None else "-")
            table.add_row(k, METRIC_UNITS.get(k, ""), *cells)
        n_images = [str(results[m][red].get("n_images", "-")) for m in methods]
        table.add_row("n_images", "", *n_images)
        console.print(table)


def load_checkpoint_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
    """Load a Lightning checkpoint's ``state_dict`` into ``model`` with ``weights_only=True``.

    Returns the checkpoint (for its epoch/global_step). Raises with the file name when the
    file is not a Lightning checkpoint or its weights do not fit the model.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors name no file; add it
        raise RuntimeError(f"cannot load checkpoint {p} with weights_only=True: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise KeyError(f"{p} is not a Lightning checkpoint (no 'state_dict' key)")
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        raise RuntimeError(f"checkpoint {p} does not fit the configured model: {e}") from e
    return ckpt


def _as_list(value: Any, default: list[Any]) -> list[Any]:
    if value is None:
        return default
    if isinstance(value, (ListConfig, list, tuple)):
        return list(OmegaConf.to_container(value) if isinstance(value, ListConfig) else value)
    return [value]


def parse_pose_noise(value: Any) -> list[tuple[float, float]]:
    """``[[t_m, r_deg], ...]``, ``[t_m, r_deg]`` or ``t_m`` (rotation 0) -> list of pairs."""
    items = _as_list(value, [[0.0, 0.0]])
    if len(items) == 2 and all(isinstance(x, (int, float)) for x in items):
        items = [items]  # a single [t, r] pair
    out = []
    for it in items:
        pair = [float(it), 0.0] if isinstance(it, (int, float)) else [float(x) for x in it]
        if len(pair) != 2 or pair[0] < 0 or pair[1] < 0:
            raise ValueError(
                f"eval.pose_noise entries must be [translation_m, rotation_deg] >= 0, got {it!r}"
            )
        out.append((pair[0], pair[1]))
    return out


def method_key(method: str, iters: int | None, noise: tuple[float, float]) -> str:
    """The metrics.json name of a method at a test setting (suffixes for non-defaults)."""
    tags = []
    if iters is not None:
        tags.append(f"iters={iters}")
    if noise != (0.0, 0.0):
        tags.append(f"pose_noise={noise[0]:g}m/{noise[1]:g}deg")
    return f"{method}[{','.join(tags)}]" if tags else method


def _device_for(cfg: DictConfig) -> torch.device:
    accel = str(cfg.trainer.get("accelerator", "auto"))
    if accel in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


@torch.no_grad()
def uncertainty_quality(
    model: L.LightningModule,
    dataloader: Any,
    device: torch.device,
    max_batches: int | None = None,
    num_steps: int = 20,
) -> UncertaintyEvaluator | None:
    """Sparsification and calibration of the model's final log-variance on a test loader.

    Uses the module's loss definition: Laplace ``b = exp(log_var) + eps`` (scale of the depth
    error), Gaussian ``s = sqrt(exp(log_var) + eps)``. Returns ``None`` for models without an
    uncertainty head.
    """
    loss = getattr(model, "loss", None)
    kind = str(getattr(loss, "kind", "laplace"))
    eps = float(getattr(loss, "eps", 1e-3))
    distribution = "gaussian" if kind == "gaussian" else "laplace"
    evaluator = UncertaintyEvaluator(num_steps=num_steps, distribution=distribution)
    model.eval().to(device)
    lo = float(getattr(model, "eval_min_depth", 0.2))
    hi = float(getattr(model, "eval_max_depth", 5.0))
    for i, batch in enumerate(dataloader):
        if max_batches is not None and i >= max_batches:
            break
        batch = _to_device(batch, device)
        out = model.forward_batch(batch)
        log_var = out.prediction.final_log_var
        if log_var is None:
            return None
        var = torch.exp(log_var.float()) + eps
        scale = var.sqrt() if distribution == "gaussian" else var
        gt = batch["gt_depth"]
        valid = batch["gt_valid"].bool() & (gt > lo) & (gt < hi)
        pred = 1.0 / out.prediction.final_inv_depth
        evaluator.update(pred, gt, valid, scale)
    return evaluator if evaluator.n_images > 0 else None


def run_evaluation(
    cfg: DictConfig,
    model: L.LightningModule,
    datamodule: L.LightningDataModule,
    trainer: L.Trainer,
) -> tuple[Results, dict[str, Any] | None]:
    """Test at every (iters, pose noise, reduction) of ``cfg.eval``; returns the results and
    the uncertainty summary (``None`` without a log-variance head or with it switched off)."""
    ev = cfg.get("eval") or {}
    base_red = float(getattr(datamodule, "reduction", 0.0))
    reductions = [float(r) for r in _as_list(ev.get("reduction"), [base_red])]
    noises = parse_pose_noise(ev.get("pose_noise"))
    iters_list = _as_list(ev.get("iters"), [None])
    default_iters = getattr(model, "iterations", None)
    method = str(getattr(model, "method_name", "model"))
    results: Results = {}
    for iters in iters_list:
        it = None if iters is None else int(iters)
        model.iterations = default_iters if it is None else it
        for noise in noises:
            datamodule.set_pose_noise(*noise)
            for red in reductions:
                datamodule.set_reduction(red)
                log.info(
                    "testing %s: iters=%s pose_noise=%s reduction=%s%%", method, it, noise, red
                )
                trainer.test(model, datamodule=datamodule, verbose=False)
                for m, vals in model.test_results().items():
                    # GA uses neither iterations nor poses: one entry per reduction.
                    key = "ga" if m == "ga" else method_key(m, it, noise)
                    results.setdefault(key, {})[reduction_key(red)] = clean_metrics(vals)
    unc_summary = None
    if ev.get("uncertainty", True) and method != "ga" and getattr(model, "uncertainty", True):
        # At the first setting of every list: the entry the summary is attached to.
        it0 = None if iters_list[0] is None else int(iters_list[0])
        model.iterations = default_iters if it0 is None else it0
        datamodule.set_pose_noise(*noises[0])
        datamodule.set_reduction(reductions[0])
        limit = cfg.trainer.get("limit_test_batches")
        max_batches = int(limit) if isinstance(limit, int) and limit > 0 else None
        evaluator = uncertainty_quality(
            model, datamodule.test_dataloader(), _device_for(cfg), max_batches
        )
        if evaluator is not None:
            unc_summary = evaluator.compute()
            entry = results[method_key(method, it0, noises[0])][reduction_key(reductions[0])]
            entry.update(
                {
                    k: unc_summary[k]
                    for k in ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse", "ece")
                }
            )
    model.iterations = default_iters
    datamodule.set_pose_noise(0.0, 0.0)
    datamodule.set_reduction(base_red)
    return results, unc_summary


def write_uncertainty_files(summary: Mapping[str, Any], output_dir: str | Path) -> list[Path]:
    """``uncertainty.json`` + ``sparsification.png`` + ``calibration.png``."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "uncertainty.json").write_text(json.dumps(summary, indent=2) + "\n")
    cal = summary["calibration"]
    return [
        out / "uncertainty.json",
        plot_sparsification(summary["curves"], out / "sparsification.png", "mae"),
        plot_calibration(cal["expected"], cal["observed"], out / "calibration.png"),
    ]


def evaluate(cfg: DictConfig) -> Results:
    """Evaluate ``cfg.ckpt_path`` (or the parameter-free ``ga``) on the test split."""
    from vimd.train import ensure_hydra_config, instantiate_group, resolve_ckpt_path

    ensure_hydra_config(cfg)
    output_dir = Path(cfg.paths.output_dir)
    if cfg.get("seed") is not None:
        L.seed_everything(int(cfg.seed), workers=True)
    datamodule: L.LightningDataModule = instantiate(cfg.data)
    model: L.LightningModule = instantiate(cfg.model)
    method = str(getattr(model, "method_name", "model"))
    ckpt = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir)
    trainable = any(p.requires_grad for p in model.parameters())
    if ckpt is not None:
        meta = load_checkpoint_weights(model, ckpt)
        log.info("loaded %s (epoch %s, step %s)", ckpt, meta.get("epoch"), meta.get("global_step"))
    elif trainable and method != "ga":
        raise ValueError(
            f"eval.py with model={method} needs ckpt_path=<file.ckpt | run dir>; only model=ga "
            "evaluates without a checkpoint"
        )
    callbacks = instantiate_group(cfg.get("callbacks"), "callback")
    loggers = instantiate_group(cfg.get("logger"), "logger")
    trainer: L.Trainer = instantiate(
        cfg.trainer,
        callbacks=callbacks,
        logger=loggers if loggers else False,
        enable_checkpointing=False,
    )
    try:
        results, unc = run_evaluation(cfg, model, datamodule, trainer)
        if trainer.is_global_zero:
            write_metrics_files(results, output_dir)
            if unc is not None:
                write_uncertainty_files(unc, output_dir)
            print_results(results, title=f"eval: {method} ({ckpt or 'no checkpoint'})")
    finally:
        from vimd.train import finish_wandb

        finish_wandb(loggers)
    return results
