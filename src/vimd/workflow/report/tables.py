"""The paper's table layouts of a sweep's runs: ablations (Tab. IV) and reductions (Tab. II)."""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vimd.files import atomic_write_text
from vimd.results import BASELINES
from vimd.workflow.report.sweep import TABLE_METRICS, Run, reduction_key, select

METRIC_LABELS = {
    "mae": "MAE",
    "rmse": "RMSE",
    "absrel": "AbsRel",
    "imae": "iMAE",
    "irmse": "iRMSE",
    "iabsrel": "iAbsRel",
}
METHOD_LABELS = {"ga": "GA", "scaffold": "scaffold", "sml": "SML", "vimd": "Ours"}
# Where each ablation switch of Tab. IV lives in a run's resolved config: the first path that
# exists wins. `--switch NAME=dotted.path` adds or replaces one.
DEFAULT_SWITCHES: dict[str, tuple[str, ...]] = {
    # conf/ablation/*.yaml set model.loss.supervision (full | low), model.iterations (0 = no
    # GRU refinement) and model.uncertainty; the ablation.* keys are for hand-made configs.
    "Full-res": ("model.loss.supervision", "ablation.full_res"),
    "GRU": ("model.iterations", "ablation.gru"),
    "Uncert.": ("model.uncertainty", "ablation.uncertainty"),
}
LOSS_PATHS: tuple[str, ...] = ("model.loss.kind", "ablation.loss")
CHECK, CROSS, UNKNOWN = "✓", "✗", "?"


def _switch_mark(value: Any) -> str:
    if isinstance(value, bool):
        return CHECK if value else CROSS
    if isinstance(value, (int, float)):
        return CHECK if value else CROSS
    if isinstance(value, str):
        low = value.lower()
        if low in ("true", "yes", "on", "1", "full"):
            return CHECK
        if low in ("false", "no", "off", "0", "none", "null", "", "low"):
            return CROSS
    return UNKNOWN


def _loss_name(config: dict[str, Any]) -> str:
    for p in LOSS_PATHS:
        found, v = select(config, p)
        if not found or v is None:
            continue
        if isinstance(v, dict):
            target = v.get("_target_")
            if not target:
                continue
            v = str(target).rsplit(".", 1)[-1]
        return str(v)
    return ""


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def _finite(values: dict[str, float], metrics: Sequence[str]) -> bool:
    return all(math.isfinite(float(values.get(k, "nan"))) for k in metrics)


def _averaged_runs(
    runs: Sequence[Run],
    method: str,
    reduction: str,
    metrics: Sequence[str],
    label: str,
    notes: list[str],
) -> tuple[list[Run], str]:
    """The runs a row averages, and its Runs cell: ``"2"``, or ``"1 of 2 (NaN dropped)"``.

    A run with any non-finite (NaN/inf) metric of the table is left out of every mean of the
    row, not only of that metric's, so the count says what each mean is of; the run is named
    in ``notes``, and so is a row left out because no run is left.
    """
    kept = [r for r in runs if _finite(r.metrics[method][reduction], metrics)]
    for r in runs:
        if r not in kept:
            notes.append(f"{label}: run {r.path} has non-finite (NaN/inf) metrics, not averaged")
    if not kept:
        notes.append(f"{label}: no run with finite metrics, row left out")
    cell = str(len(runs)) if len(kept) == len(runs) else f"{len(kept)} of {len(runs)} (NaN dropped)"
    return kept, cell


def _fmt(mean: float, std: float | None = None, digits: int = 2) -> str:
    if not math.isfinite(mean):
        return "–"
    s = f"{mean:.{digits}f}"
    if std is not None and std > 0:
        s += f" ± {std:.{digits}f}"
    return s


def method_label(method: str) -> str:
    """``vimd`` -> ``Ours``; ``vimd[iters=0]`` -> ``Ours (iters=0)``."""
    return column_label(method)


@dataclass
class Table:
    """A table as header + rows of strings, plus the numbers behind it for plots, and notes
    (runs left out of a mean) that the CLI prints."""

    header: list[str]
    rows: list[list[str]]
    numbers: dict[str, dict[str, float]] = field(default_factory=dict)
    title: str = ""
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        lines = [f"### {self.title}", ""] if self.title else []
        lines.append("| " + " | ".join(self.header) + " |")
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"

    def write_csv(self, path: Path) -> None:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        w.writerows([[c.replace("**", "") for c in r] for r in self.rows])
        atomic_write_text(path, buf.getvalue())


def ablation_table(
    runs: Sequence[Run],
    reduction: str = "0",
    metrics: Sequence[str] = TABLE_METRICS,
    switches: dict[str, tuple[str, ...]] | None = None,
) -> Table:
    """Tab. IV: one row per (ablation, method), mean ± std over seeds, with ✓/✗ switches."""
    switches = DEFAULT_SWITCHES if switches is None else switches
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        for m in r.model_methods:
            if reduction in r.metrics[m]:
                groups[(r.ablation, m)].append(r)
    if not groups:
        raise ValueError(f"no run reports a model (non-GA) method at reduction {reduction!r}")
    base_vals: dict[str, dict[str, float]] = {}
    base_runs: dict[str, str] = {}
    notes: list[str] = []
    for b in BASELINES:
        rs = [r for r in runs if reduction in r.metrics.get(b, {})]
        if rs:
            rs, base_runs[b] = _averaged_runs(rs, b, reduction, metrics, METHOD_LABELS[b], notes)
        if rs:
            base_vals[b] = {
                k: _mean_std([float(r.metrics[b][reduction][k]) for r in rs])[0] for k in metrics
            }
    header = ["Ablation", "Method", "Loss"] + [METRIC_LABELS[k] for k in metrics]
    header += [f"{METRIC_LABELS[k]} vs {METHOD_LABELS[b]}" for k in metrics for b in base_vals]
    header += list(switches) + ["Runs"]
    rows: list[list[str]] = []
    numbers: dict[str, dict[str, float]] = {}
    n_ratio = len(metrics) * len(base_vals)
    for b, vals in base_vals.items():
        row = ["–", METHOD_LABELS[b], ""] + [_fmt(vals[k]) for k in metrics]
        rows.append(row + ["–"] * (n_ratio + len(switches)) + [base_runs[b]])
    one_method = len({m for _, m in groups}) == 1
    for (abl, method), group in sorted(groups.items()):
        rs, runs_cell = _averaged_runs(group, method, reduction, metrics, f"{abl} {method}", notes)
        if not rs:
            continue
        row = [abl, method_label(method), _loss_name(rs[0].config)]
        # Bar-chart group name: the ablation, plus the method when a sweep mixes methods.
        key = abl if one_method else f"{abl} {method_label(method)}"
        numbers[key] = {}
        for k in metrics:
            mean, std = _mean_std([float(r.metrics[method][reduction][k]) for r in rs])
            row.append(_fmt(mean, std))
            numbers[key][k] = mean
        row += [_change(numbers[key][k], base_vals[b][k]) for k in metrics for b in base_vals]
        for paths in switches.values():
            marks = set()
            for r in rs:
                mark = UNKNOWN
                for p in paths:
                    found, v = select(r.config, p)
                    if found:
                        mark = _switch_mark(v)
                        break
                marks.add(mark)
            row.append(marks.pop() if len(marks) == 1 else UNKNOWN)
        row.append(runs_cell)
        rows.append(row)
    if not numbers:
        raise ValueError(
            f"no run reports finite model metrics at reduction {reduction!r}: " + "; ".join(notes)
        )
    return Table(header, rows, numbers, f"Ablations (reduction {reduction} %)", notes)


def column_label(method: str, ablation: str | None = None) -> str:
    """``("vimd", "no_gru")`` -> ``Ours (no_gru)``; ``("vimd[iters=0]",)`` -> ``Ours (iters=0)``."""
    base, _, variant = method.partition("[")
    tags = [t for t in (ablation, variant.rstrip("]")) if t]
    label = METHOD_LABELS.get(base, base)
    return f"{label} ({', '.join(tags)})" if tags else label


def _change(model: float, base: float) -> str:
    if not (math.isfinite(model) and math.isfinite(base)) or base == 0:
        return "–"
    return f"{100.0 * (model - base) / base:+.1f} %"


def reduction_table(runs: Sequence[Run], metrics: Sequence[str] = TABLE_METRICS) -> Table:
    """Tab. II: one row per reduction %; per metric one column per method (GA, scaffold, SML,
    then the models; a model trained with several ablations gets one labelled column per
    ablation), then every model's change against GA and scaffold. Best value in bold.

    As in :func:`ablation_table`, a run with a non-finite metric at a reduction is left out of
    that cell's every metric (named in the notes); a column or a row left without a finite
    value is left out.
    """
    abls: dict[str, set[str]] = defaultdict(set)
    for r in runs:
        for m in r.model_methods:
            abls[m].add(r.ablation)
    values: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    columns: list[str] = []
    labels: dict[str, str] = {}
    notes: list[str] = []
    listed: set[str] = set()
    for r in runs:
        for m, per_red in r.metrics.items():
            split = m not in BASELINES and len(abls[m]) > 1
            col = f"{m}|{r.ablation}" if split else m
            labels.setdefault(col, column_label(m, r.ablation if split else None))
            for red, vals in per_red.items():
                listed.add(red)
                if not _finite(vals, metrics):
                    notes.append(
                        f"reduction {red} % {labels[col]}: run {r.path} has non-finite (NaN/inf) "
                        "metrics, not averaged"
                    )
                    continue
                if col not in columns:
                    columns.append(col)
                for k in metrics:
                    values[(red, col, k)].append(float(vals[k]))
    reductions = {red for red, _, _ in values}
    notes += [
        f"{labels[c]}: no run with finite metrics, column left out"
        for c in labels
        if c not in columns
    ]
    notes += [
        f"reduction {red} %: no run with finite metrics, row left out"
        for red in sorted(listed - reductions, key=reduction_key)
    ]
    # GA, scaffold, SML, then the rest in order of appearance (the paper's column order).
    order = {"ga": 0, "scaffold": 1, "sml": 2}
    seen = {c: i for i, c in enumerate(columns)}
    columns.sort(key=lambda c: (order.get(c.partition("[")[0].partition("|")[0], 3), seen[c]))
    base = [c for c in columns if c in BASELINES]
    models = [c for c in columns if c not in BASELINES]
    header = ["Reduction %"]
    for k in metrics:
        header += [f"{METRIC_LABELS[k]} {labels[c]}" for c in columns]
        header += [f"{METRIC_LABELS[k]} {labels[m]} vs {labels[b]}" for m in models for b in base]
    rows, numbers = [], {}
    for red in sorted(reductions, key=reduction_key):
        row = [red]
        for k in metrics:
            means = {c: _mean_std(values.get((red, c, k), []))[0] for c in columns}
            finite = [v for v in means.values() if math.isfinite(v)]
            best = min(finite) if finite else None
            for c in columns:
                cell = _fmt(means[c])
                if best is not None and len(finite) > 1 and means[c] == best:
                    cell = f"**{cell}**"
                row.append(cell)
                numbers.setdefault(f"{k}/{labels[c]}", {})[red] = means[c]
            row += [_change(means[m], means[b]) for m in models for b in base]
        rows.append(row)
    return Table(header, rows, numbers, title="Sparse point reduction", notes=notes)
