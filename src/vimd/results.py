"""Results of a test: the metric keys and units, ``metrics.json`` / ``.md`` / ``.csv``, the
uncertainty files and the console tables that ``train.py``, ``eval.py`` and ``vimd-report`` share.

``metrics.json`` maps ``method -> reduction % -> metric -> value`` plus a ``units`` entry
(:data:`METRIC_UNITS`). The keys are :data:`METRIC_KEYS` (the six depth metrics that
:mod:`vimd.ops.metrics` computes) and, for models with a log-variance head,
:data:`UNCERTAINTY_KEYS`.
Tables put the parameter-free baselines (:data:`BASELINES`) first and every model's change
against each.

Light on purpose (no torch at import): ``vimd-report`` reads results without the model stack.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vimd.files import atomic_write_text

__all__ = [
    "BASELINES",
    "BASELINE_LABELS",
    "METRIC_KEYS",
    "METRIC_UNITS",
    "UNCERTAINTY_KEYS",
    "UNITS_KEY",
    "Results",
    "check_finite",
    "clean_metrics",
    "comparison_table",
    "markdown_table",
    "methods_of",
    "print_results",
    "reduction_key",
    "reductions_of",
    "split_methods",
    "uncertainty_in_mm",
    "write_metrics_files",
    "write_uncertainty_files",
]

# The depth metrics of the paper's protocol, in table order (definitions: vimd.ops.metrics).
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
    import torch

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
    import torch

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


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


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
    from vimd.ops.uncertainty import plot_calibration, plot_sparsification

    out = Path(output_dir)
    cal = summary["calibration"]
    return [
        atomic_write_text(out / "uncertainty.json", json.dumps(summary, indent=2) + "\n"),
        plot_sparsification(summary["curves"], out / "sparsification.png", "mae", unit="mm"),
        plot_calibration(cal["expected"], cal["observed"], out / "calibration.png"),
    ]
