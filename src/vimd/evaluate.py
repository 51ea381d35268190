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
import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from vimd.logging_utils import markdown_table
from vimd.uncertainty import (
    UncertaintyEvaluator,
    plot_calibration,
    plot_sparsification,
)

log = logging.getLogger(__name__)

METRIC_KEYS: tuple[str, ...] = ("mae", "rmse", "absrel", "imae", "irmse", "iabsrel")
UNCERTAINTY_KEYS: tuple[str, ...] = ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse", "ece")
# One unit per quantity in every file and table: depth errors (and the areas under their
# sparsification curves) in mm, inverse-depth errors in 1/km (the paper's units); "" = none.
METRIC_UNITS: dict[str, str] = {
    "mae": "mm",
    "rmse": "mm",
    "absrel": "",
    "imae": "1/km",
    "irmse": "1/km",
    "iabsrel": "",
    "ause_mae": "mm",
    "ause_rmse": "mm",
    "aurg_mae": "mm",
    "aurg_rmse": "mm",
    "ece": "",
    "n_images": "",
}
# The parameter-free baselines every table compares the model with, in column order.
BASELINES: tuple[str, ...] = ("ga", "scaffold")
BASELINE_LABELS = {"ga": "GA", "scaffold": "scaffold"}
# Entries of metrics.json that are not methods.
UNITS_KEY = "units"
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
        out[k] = int(round(v)) if k.startswith("n_") else v
    return out


def methods_of(results: Mapping[str, Any]) -> list[str]:
    """The method entries of a results dict / metrics.json (without ``units``)."""
    return [m for m in results if m != UNITS_KEY]


def check_finite(results: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> None:
    """Raise if any metric is NaN/inf: a table must never silently hold a NaN."""
    bad = [
        f"{m}/{r}/{k}={v}"
        for m in methods_of(results)
        for r, vals in results[m].items()
        for k, v in vals.items()
        if isinstance(v, float) and not torch.isfinite(torch.tensor(v))
    ]
    if bad:
        raise FloatingPointError(f"non-finite metrics: {', '.join(bad)}")


def split_methods(methods: Sequence[str]) -> tuple[list[str], list[str]]:
    """``(baselines in BASELINES order, the other methods in their order)``."""
    base = [b for b in BASELINES if b in methods]
    return base, [m for m in methods if m not in BASELINES]


def _change(model: Any, base: Any) -> float | None:
    """Relative change of ``model`` against ``base`` in % (negative = lower = better)."""
    if model is None or base is None or not base:
        return None
    return 100.0 * (float(model) - float(base)) / float(base)


def comparison_table(
    results: Mapping[str, Mapping[str, Mapping[str, Any]]],
    reduction: str,
    numbers: bool = False,
) -> tuple[list[str], list[list[Any]]]:
    """One reduction level as ``(header, rows)``: a row per metric (the six metrics, then the
    uncertainty scalars where a method has them, then ``n_images``), a column per method
    (baselines first), then every model's change against every baseline in %.

    Generic over the methods present (``ga``, ``scaffold``, ``vimd``, ``vimd[iters=0]``, ...).
    ``numbers=True`` gives raw floats (CSV); otherwise formatted strings.
    """
    methods = [m for m in methods_of(results) if reduction in results[m]]
    base, models = split_methods(methods)
    order = base + models
    header = ["metric", "unit", *order]
    header += [f"{m} vs {BASELINE_LABELS[b]}" for m in models for b in base]
    keys = list(METRIC_KEYS) + [
        k for k in UNCERTAINTY_KEYS if any(k in results[m][reduction] for m in order)
    ]
    rows: list[list[Any]] = []
    for k in keys:
        vals = [results[m][reduction].get(k) for m in order]
        changes = [
            _change(results[m][reduction].get(k), results[b][reduction].get(k))
            for m in models
            for b in base
        ]
        if numbers:
            cells = ["" if v is None else float(v) for v in vals]
            cells += ["" if c is None else c for c in changes]
        else:
            cells = ["-" if v is None else f"{float(v):.4f}" for v in vals]
            cells += ["-" if c is None else f"{c:+.1f} %" for c in changes]
        rows.append([k, METRIC_UNITS.get(k, ""), *cells])
    n = [results[m][reduction].get("n_images") for m in order]
    rows.append(
        ["n_images", "", *[("" if v is None else v) for v in n]] + [""] * len(base) * len(models)
    )
    return header, rows


def reductions_of(results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Every reduction level of the results, in order of appearance."""
    out: list[str] = []
    for m in methods_of(results):
        out += [r for r in results[m] if r not in out]
    return out


def write_metrics_files(results: Results, output_dir: str | Path) -> dict[str, Path]:
    """Write ``metrics.json`` (with a ``units`` entry), ``metrics.md`` and ``metrics.csv``
    (each reduction level: baselines and models side by side, and the models' change against
    every baseline) into ``output_dir``, each through a temporary file and a rename."""
    from vimd.files import atomic_write_text

    check_finite(results)
    out = Path(output_dir)
    data: dict[str, Any] = {UNITS_KEY: dict(METRIC_UNITS)}
    data |= {m: results[m] for m in methods_of(results)}
    atomic_write_text(out / "metrics.json", json.dumps(data, indent=2) + "\n")
    md: list[str] = []
    buf = io.StringIO()
    w = csv.writer(buf)
    for i, red in enumerate(reductions_of(results)):
        header, rows = comparison_table(results, red)
        md += [f"### sparse point reduction {red} %", "", markdown_table(header, rows)]
        h, raw = comparison_table(results, red, numbers=True)
        if i == 0:
            w.writerow(["reduction %", *h])
        w.writerows([[red, *r] for r in raw])
    atomic_write_text(out / "metrics.md", "\n".join(md))
    atomic_write_text(out / "metrics.csv", buf.getvalue())
    return {k: out / f"metrics.{k}" for k in ("json", "md", "csv")}


def print_results(results: Results, title: str = "test metrics") -> None:
    """Print one rich table per reduction level: a row per metric, a column per method
    (baselines first) and every model's relative change against every baseline (negative =
    better). Method names are escaped: ``vimd[iters=0]`` is no rich markup."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    for red in reductions_of(results):
        header, rows = comparison_table(results, red)
        # Wide enough for every column (several settings make many): rich would squash them.
        console = Console(width=max(120, sum(max(len(h), 9) + 3 for h in header) + 1))
        console.print(f"[bold]{escape(title)}[/bold] | sparse point reduction {red} %")
        table = Table()
        for i, name in enumerate(header):
            table.add_column(escape(name), justify="left" if i < 2 else "right")
        for r in rows:
            table.add_row(*[escape(str(c)) for c in r])
        console.print(table)


def load_checkpoint_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
    """Load a Lightning checkpoint's ``state_dict`` into ``model`` (``weights_only=True``):
    see :func:`vimd.runs.load_weights`."""
    from vimd.runs import load_weights

    return load_weights(model, path)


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
        try:
            pair = [float(it), 0.0] if isinstance(it, (int, float)) else [float(x) for x in it]
        except (TypeError, ValueError):
            pair = []
        if len(pair) != 2 or pair[0] < 0 or pair[1] < 0:
            raise ValueError(
                f"eval.pose_noise entries must be [translation_m, rotation_deg] >= 0, got {it!r}"
            )
        out.append((pair[0], pair[1]))
    return out


def parse_reductions(value: Any, default: float) -> list[float]:
    """``eval.reduction`` as percentages in ``[0, 100)``: 100 % leaves GA no point at all (the
    fit would silently fall back to the identity), so it is refused with the key named; a level
    that leaves a frame fewer than 3 points fails on that frame (vimd.data.base)."""
    out = []
    for r in _as_list(value, [default]):
        try:
            pct = float(r)
        except (TypeError, ValueError):
            raise ValueError(f"eval.reduction: {r!r} is not a number (percent)") from None
        if not 0.0 <= pct < 100.0:
            raise ValueError(
                f"eval.reduction: {pct:g} % is outside [0, 100): removing every sparse point "
                "leaves GA nothing to fit; use levels such as [0,10,50,80]"
            )
        out.append(pct)
    return out


def parse_iters(value: Any) -> list[int | None]:
    """``eval.iters`` as non-negative ints (``null``: the model's own), naming the key."""
    out: list[int | None] = []
    for it in _as_list(value, [None]):
        if it is None:
            out.append(None)
            continue
        try:
            if isinstance(it, bool) or float(it) != int(float(it)) or int(float(it)) < 0:
                raise ValueError
        except (TypeError, ValueError, OverflowError):
            raise ValueError(
                f"eval.iters: {it!r} is not a whole number >= 0 (refinement iterations)"
            ) from None
        out.append(int(float(it)))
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
    reductions = parse_reductions(ev.get("reduction"), base_red)
    noises = parse_pose_noise(ev.get("pose_noise"))
    iters_list = parse_iters(ev.get("iters"))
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
                    # The baselines (GA, scaffold) use neither iterations nor poses: one entry
                    # per reduction.
                    key = m if m in BASELINES else method_key(m, it, noise)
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
            unc_summary = uncertainty_in_mm(evaluator.compute())
            entry = results[method_key(method, it0, noises[0])][reduction_key(reductions[0])]
            entry.update({k: unc_summary[k] for k in UNCERTAINTY_KEYS})
    model.iterations = default_iters
    datamodule.set_pose_noise(0.0, 0.0)
    datamodule.set_reduction(base_red)
    return results, unc_summary


def uncertainty_in_mm(summary: Mapping[str, Any]) -> dict[str, Any]:
    """:meth:`UncertaintyEvaluator.compute` (errors in m) with the AUSE/AURG scalars and the
    MAE/RMSE sparsification curves in mm, like the depth metrics, and a ``units`` entry."""
    out = dict(summary)
    for k in ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse"):
        out[k] = 1000.0 * float(summary[k])
    out["curves"] = {
        k: (v if k == "fractions" else [round(1000.0 * float(x), 4) for x in v])
        for k, v in summary["curves"].items()
    }
    out[UNITS_KEY] = {
        **{k: "mm" for k in ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse")},
        "curves": "mm (fractions: of the valid pixels)",
    }
    return out


def write_uncertainty_files(summary: Mapping[str, Any], output_dir: str | Path) -> list[Path]:
    """``uncertainty.json`` + ``sparsification.png`` + ``calibration.png`` (``summary`` from
    :func:`uncertainty_in_mm`)."""
    from vimd.files import atomic_write_text

    out = Path(output_dir)
    cal = summary["calibration"]
    return [
        atomic_write_text(out / "uncertainty.json", json.dumps(summary, indent=2) + "\n"),
        plot_sparsification(summary["curves"], out / "sparsification.png", "mae", unit="mm"),
        plot_calibration(cal["expected"], cal["observed"], out / "calibration.png"),
    ]


def evaluate(cfg: DictConfig) -> Results:
    """Evaluate ``cfg.ckpt_path`` (or the parameter-free ``ga``) on the test split.

    A checkpoint's model is rebuilt from the checkpoint's own config plus only the model keys
    given on the command line (:func:`vimd.runs.load_model`); the composed ``model`` node is
    used for ``model=ga`` without a checkpoint.
    """
    from vimd.logging_utils import quiet_third_party
    from vimd.runs import is_fresh, load_model, remove_failed_run, task_overrides, write_records
    from vimd.train import ensure_hydra_config, instantiate_group, resolve_ckpt_path

    ensure_hydra_config(cfg)
    quiet_third_party()
    output_dir = Path(cfg.paths.output_dir)
    fresh = is_fresh(output_dir)
    loggers: list[Any] = []
    try:
        if cfg.get("seed") is not None:
            L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        datamodule: L.LightningDataModule = instantiate(cfg.data)
        ckpt = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir)
        if ckpt is not None:
            model, model_cfg = load_model(
                ckpt, composed=cfg, overrides=task_overrides(), who="eval.py"
            )
            with open_dict(cfg):
                cfg.model = model_cfg  # the record shows the model that was evaluated
            log.info("loaded %s", ckpt)
        else:
            model = instantiate(cfg.model)
        method = str(getattr(model, "method_name", "model"))
        trainable = any(p.requires_grad for p in model.parameters())
        if ckpt is None and trainable and method != "ga":
            raise ValueError(
                f"eval.py with model={method} needs ckpt_path=<file.ckpt | run dir>; only "
                "model=ga evaluates without a checkpoint"
            )
        write_records(cfg, output_dir, extra={"ckpt_path": ckpt})
        callbacks = instantiate_group(cfg.get("callbacks"), "callback")
        loggers = instantiate_group(cfg.get("logger"), "logger")
        trainer: L.Trainer = instantiate(
            cfg.trainer,
            callbacks=callbacks,
            logger=loggers if loggers else False,
            enable_checkpointing=False,
        )
        results, unc = run_evaluation(cfg, model, datamodule, trainer)
        if trainer.is_global_zero:
            # Shown first: a failed write (a full disk) must not lose the numbers.
            print_results(results, title=f"eval: {method} ({ckpt or 'no checkpoint'})")
            written = list(write_metrics_files(results, output_dir).values())
            if unc is not None:
                written += write_uncertainty_files(unc, output_dir)
            print(f"eval.py: wrote {', '.join(p.name for p in written)} to {output_dir}")
    except BaseException:
        from vimd.train import finish_wandb

        finish_wandb(loggers, exit_code=1)
        loggers = []
        if fresh:
            remove_failed_run(output_dir)
        raise
    finally:
        from vimd.train import finish_wandb

        finish_wandb(loggers)
    return results
