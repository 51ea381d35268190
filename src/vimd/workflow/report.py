"""`vimd-report <sweep dir>`: aggregate the runs of a sweep into the paper's table layouts.

A run is any folder below the sweep dir holding a ``metrics.json`` (written by ``train.py`` /
``eval.py``) next to Hydra's ``.hydra/`` folder (``overrides.yaml``, ``config.yaml``,
``hydra.yaml``). ``metrics.json`` maps ``method -> reduction % -> metric -> value``.

Two layouts:

* **ablation** (the paper's Tab. IV): one row per ablation (the ``ablation=`` choice), the
  model's metrics at 0 % reduction averaged over seeds, and the switches Full-res / GRU /
  Uncert. as ✓/✗ read from each run's resolved config.
* **reduction** (Tab. II): one row per sparse-point reduction level, and for each metric one
  column per method (GA, SML, Ours), averaged over the runs that report it.

Each layout is written as Markdown and CSV, with a bar chart PNG, into ``--out`` (default:
``<sweep dir>/report``), and the Markdown is printed.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vimd.files import atomic_write_bytes, atomic_write_text
from vimd.results import BASELINES, METRIC_KEYS
from vimd.results import METRIC_UNITS as RESULT_UNITS

TABLE_METRICS: tuple[str, ...] = ("rmse", "mae", "irmse", "imae")
METRIC_LABELS = {
    "mae": "MAE",
    "rmse": "RMSE",
    "absrel": "AbsRel",
    "imae": "iMAE",
    "irmse": "iRMSE",
    "iabsrel": "iAbsRel",
}
# The units metrics.json declares for the depth metrics (vimd.results.METRIC_UNITS).
METRIC_UNITS = {k: RESULT_UNITS[k] for k in METRIC_KEYS}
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


@dataclass
class Run:
    """One finished job of a sweep."""

    path: Path
    metrics: dict[str, dict[str, dict[str, float]]]
    overrides: list[str] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    choices: dict[str, str] = field(default_factory=dict)

    @property
    def ablation(self) -> str:
        """The ``ablation=`` choice (from overrides, else Hydra's recorded choices)."""
        ov = self.override_dict()
        value = ov.get("ablation", self.choices.get("ablation"))
        return "default" if value in (None, "", "None", "null") else str(value)

    @property
    def seed(self) -> Any:
        return self.override_dict().get("seed", self.config.get("seed"))

    def override_dict(self) -> dict[str, str]:
        out = {}
        for o in self.overrides:
            if "=" in o:
                k, v = o.split("=", 1)
                out[k.lstrip("+~")] = v
        return out

    @property
    def model_methods(self) -> list[str]:
        """Methods of this run other than the baselines (GA, scaffold) every run reports."""
        return [m for m in self.metrics if m not in BASELINES]


def _load_yaml(path: Path) -> Any:
    try:
        with path.open() as f:
            return yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ValueError(f"cannot parse YAML file {path}: {e}") from e


def load_metrics(path: Path) -> dict[str, dict[str, dict[str, float]]]:
    """Read and validate a ``metrics.json``: ``{method: {reduction: {metric: value}}}``."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object of methods, got {type(data)}")
    units = data.pop("units", {})
    if not isinstance(units, dict):
        raise ValueError(f"{path}: 'units' must map metric names to units, got {units!r}")
    for k, u in units.items():
        if k in METRIC_UNITS and u != METRIC_UNITS[k]:
            raise ValueError(f"{path}: {k} is in {u!r}, expected {METRIC_UNITS[k]!r}")
    if not data:
        raise ValueError(f"{path}: no method entries")
    for method, per_red in data.items():
        if not isinstance(per_red, dict):
            raise ValueError(f"{path}: method {method!r} must map reductions to metrics")
        for red, m in per_red.items():
            if not isinstance(m, dict):
                raise ValueError(f"{path}: {method!r}/{red!r} must be an object of metrics")
            missing = [k for k in TABLE_METRICS if k not in m]
            if missing:
                raise ValueError(f"{path}: {method!r}/{red!r} lacks metrics {missing}")
    return data


def find_runs(
    sweep_dir: str | Path, return_skipped: bool = False
) -> list[Run] | tuple[list[Run], list[tuple[Path, str]]]:
    """Every run below ``sweep_dir`` (sorted by path), with its Hydra metadata when present.

    A run whose ``metrics.json`` or Hydra records cannot be read (an empty file left by a job
    that died on a full disk, a hand-edited YAML) is skipped, not fatal to the whole sweep:
    ``return_skipped=True`` also returns ``[(metrics.json path, reason), ...]``.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep dir {root} does not exist or is not a directory")
    runs = []
    skipped: list[tuple[Path, str]] = []
    for mpath in sorted(root.rglob("metrics.json")):
        # Skip W&B/Hydra internals and earlier reports (relative to the sweep dir, so a sweep
        # inside a hidden folder such as ~/.cache still works).
        rel_parts = mpath.relative_to(root).parts[:-1]
        if any(part.startswith(".") or part in ("wandb", "report") for part in rel_parts):
            continue
        try:
            runs.append(_read_run(mpath))
        except (ValueError, OSError, AttributeError, UnicodeDecodeError) as e:
            skipped.append((mpath, str(e)))
    if not runs:
        if skipped:
            raise ValueError(
                f"no readable run below {root}; skipped: "
                + "; ".join(f"{p}: {why}" for p, why in skipped)
            )
        raise FileNotFoundError(
            f"no metrics.json below {root}: is it a sweep dir of finished runs?"
        )
    return (runs, skipped) if return_skipped else runs


def _read_run(mpath: Path) -> Run:
    """One run from its ``metrics.json`` and the ``.hydra/`` records next to it."""
    run_dir = mpath.parent
    hydra_dir = run_dir / ".hydra"
    overrides = (
        _load_yaml(hydra_dir / "overrides.yaml") or []
        if (hydra_dir / "overrides.yaml").is_file()
        else []
    )
    config = (
        _load_yaml(hydra_dir / "config.yaml") or {} if (hydra_dir / "config.yaml").is_file() else {}
    )
    choices: dict[str, str] = {}
    if (hydra_dir / "hydra.yaml").is_file():
        hy = _load_yaml(hydra_dir / "hydra.yaml") or {}
        choices = dict(((hy.get("hydra") or {}).get("runtime") or {}).get("choices") or {})
    return Run(
        path=run_dir,
        metrics=load_metrics(mpath),
        overrides=[str(o) for o in overrides],
        config=config if isinstance(config, dict) else {},
        choices={k: str(v) for k, v in choices.items()},
    )


def select(config: dict[str, Any], dotted: str) -> tuple[bool, Any]:
    """``(found, value)`` of a dotted key in a nested dict."""
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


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


def _runs_cell(
    runs: Sequence[Run],
    method: str,
    reduction: str,
    metrics: Sequence[str],
    label: str,
    notes: list[str],
) -> str:
    """``"2"``, or ``"1 of 2 (NaN dropped)"`` when a run's metric is NaN/inf and so left out
    of its mean (the run is then named in ``notes``): the count says what was averaged."""
    dropped = [
        r
        for r in runs
        if any(
            not math.isfinite(float(r.metrics[method][reduction].get(k, "nan"))) for k in metrics
        )
    ]
    if not dropped:
        return str(len(runs))
    for r in dropped:
        notes.append(f"{label}: run {r.path} has non-finite (NaN/inf) metrics, not averaged")
    return f"{len(runs) - len(dropped)} of {len(runs)} (NaN dropped)"


def _fmt(mean: float, std: float | None = None, digits: int = 2) -> str:
    if not math.isfinite(mean):
        return "–"
    s = f"{mean:.{digits}f}"
    if std is not None and std > 0:
        s += f" ± {std:.{digits}f}"
    return s


def _reduction_key(red: str) -> float:
    try:
        return float(red)
    except ValueError:
        return float("inf")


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
            base_runs[b] = _runs_cell(rs, b, reduction, metrics, METHOD_LABELS[b], notes)
            base_vals[b] = {
                k: _mean_std([float(r.metrics[b][reduction].get(k, "nan")) for r in rs])[0]
                for k in metrics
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
    for (abl, method), rs in sorted(groups.items()):
        row = [abl, method_label(method), _loss_name(rs[0].config)]
        # Bar-chart group name: the ablation, plus the method when a sweep mixes methods.
        key = abl if one_method else f"{abl} {method_label(method)}"
        numbers[key] = {}
        for k in metrics:
            mean, std = _mean_std([float(r.metrics[method][reduction].get(k, "nan")) for r in rs])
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
        row.append(_runs_cell(rs, method, reduction, metrics, f"{abl} {method}", notes))
        rows.append(row)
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
    ablation), then every model's change against GA and scaffold. Best value in bold."""
    abls: dict[str, set[str]] = defaultdict(set)
    for r in runs:
        for m in r.model_methods:
            abls[m].add(r.ablation)
    values: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    columns: list[str] = []
    labels: dict[str, str] = {}
    reductions: set[str] = set()
    for r in runs:
        for m, per_red in r.metrics.items():
            split = m not in BASELINES and len(abls[m]) > 1
            col = f"{m}|{r.ablation}" if split else m
            if col not in columns:
                columns.append(col)
                labels[col] = column_label(m, r.ablation if split else None)
            for red, vals in per_red.items():
                reductions.add(red)
                for k in metrics:
                    values[(red, col, k)].append(float(vals.get(k, "nan")))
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
    for red in sorted(reductions, key=_reduction_key):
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
    return Table(header, rows, numbers, title="Sparse point reduction")


def split_by_unit(series: dict[str, list[float]]) -> dict[str, dict[str, list[float]]]:
    """``{"MAE [mm]": v, "iMAE [1/km]": w}`` -> ``{"mm": {"MAE [mm]": v}, "1/km": {...}}``: the
    panels of a bar chart, one axis per unit."""
    by_unit: dict[str, dict[str, list[float]]] = {}
    for name, vals in series.items():
        unit = name.rsplit(" [", 1)[1].rstrip("]") if name.endswith("]") else ""
        by_unit.setdefault(unit, {})[name] = vals
    return by_unit


def _bar_chart(
    groups: list[str], series: dict[str, list[float]], path: Path, title: str, ylabel: str
) -> Path:
    """Grouped bars, one panel per unit: ``series`` names end in `` [unit]`` (``MAE [mm]``);
    series of different units never share an axis."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    by_unit = split_by_unit(series)
    n_panels = max(len(by_unit), 1)
    fig, axes = plt.subplots(
        1, n_panels, figsize=(n_panels * max(4.5, 1.1 * len(groups) + 2), 3.8), dpi=100
    )
    axes = np.atleast_1d(axes)
    x = np.arange(len(groups))
    for ax, (unit, panel) in zip(axes, by_unit.items(), strict=False):
        n = max(len(panel), 1)
        width = 0.8 / n
        for i, (name, vals) in enumerate(panel.items()):
            ax.bar(x + (i - (n - 1) / 2) * width, np.nan_to_num(vals, nan=0.0), width, label=name)
        ax.set_xticks(x, groups, rotation=20 if len(groups) > 4 else 0)
        ax.set_ylabel(f"{ylabel} [{unit}]" if unit else ylabel)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _series_name(k: str) -> str:
    unit = METRIC_UNITS.get(k, "")
    return f"{METRIC_LABELS[k]} [{unit}]" if unit else METRIC_LABELS[k]


def write_report(
    sweep_dir: str | Path,
    out_dir: str | Path | None = None,
    tables: Sequence[str] = ("ablation", "reduction"),
    metrics: Sequence[str] = TABLE_METRICS,
    switches: dict[str, tuple[str, ...]] | None = None,
) -> dict[str, Path]:
    """Aggregate ``sweep_dir`` and write the tables (.md, .csv) and bar charts (.png).

    Returns a map of artefact name -> path (``ablation_md``, ``ablation_csv``, ``ablation_png``,
    the same for ``reduction``, and ``runs_csv`` listing every run found).
    """
    for k in metrics:
        if k not in METRIC_KEYS:
            raise ValueError(f"unknown metric {k!r}; expected one of {METRIC_KEYS}")
    runs, skipped = find_runs(sweep_dir, return_skipped=True)
    for mpath, why in skipped:
        print(f"vimd-report: skipping the unreadable run {mpath.parent}: {why}", file=sys.stderr)
    out = Path(out_dir) if out_dir is not None else Path(sweep_dir) / "report"
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["run", "ablation", "seed", "method", "reduction", *METRIC_KEYS, "n_images"])
    for r in runs:
        for m, per_red in r.metrics.items():
            for red, vals in sorted(per_red.items(), key=lambda kv: _reduction_key(kv[0])):
                w.writerow(
                    [str(r.path), r.ablation, r.seed, m, red]
                    + [vals.get(k, "") for k in METRIC_KEYS]
                    + [vals.get("n_images", "")]
                )
    atomic_write_text(out / "runs.csv", buf.getvalue())
    written["runs_csv"] = out / "runs.csv"

    if "ablation" in tables:
        try:
            t = ablation_table(runs, metrics=metrics, switches=switches)
        except ValueError as e:
            print(f"vimd-report: skipping the ablation table: {e}", file=sys.stderr)
        else:
            for note in t.notes:
                print(f"vimd-report: {note}", file=sys.stderr)
            atomic_write_text(out / "table_ablation.md", t.markdown())
            t.write_csv(out / "table_ablation.csv")
            groups = list(t.numbers)
            series = {_series_name(k): [t.numbers[g][k] for g in groups] for k in metrics}
            _bar_chart(groups, series, out / "table_ablation.png", "Ablations", "error")
            written |= {
                "ablation_md": out / "table_ablation.md",
                "ablation_csv": out / "table_ablation.csv",
                "ablation_png": out / "table_ablation.png",
            }
    if "reduction" in tables:
        t = reduction_table(runs, metrics=metrics)
        atomic_write_text(out / "table_reduction.md", t.markdown())
        t.write_csv(out / "table_reduction.csv")
        reds = sorted({red for v in t.numbers.values() for red in v}, key=_reduction_key)
        # One chart of the first metric (RMSE by default): a bar per method per reduction.
        k0 = metrics[0]
        series = {
            name.split("/", 1)[1]: [vals.get(red, float("nan")) for red in reds]
            for name, vals in t.numbers.items()
            if name.startswith(f"{k0}/")
        }
        _bar_chart(
            [f"{r} %" for r in reds],
            {
                f"{name} [{METRIC_UNITS[k0]}]" if METRIC_UNITS[k0] else name: v
                for name, v in series.items()
            },
            out / "table_reduction.png",
            f"{METRIC_LABELS[k0]} vs sparse point reduction",
            METRIC_LABELS[k0],
        )
        written |= {
            "reduction_md": out / "table_reduction.md",
            "reduction_csv": out / "table_reduction.csv",
            "reduction_png": out / "table_reduction.png",
        }
    return written


def _parse_switches(items: Sequence[str]) -> dict[str, tuple[str, ...]]:
    switches = dict(DEFAULT_SWITCHES)
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--switch expects NAME=dotted.config.path, got {item!r}")
        name, path = item.split("=", 1)
        switches[name] = tuple(p for p in path.split(",") if p)
    return switches


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point of ``vimd-report``."""
    p = argparse.ArgumentParser(
        prog="vimd-report",
        description="Aggregate a sweep of vimd runs (each with metrics.json) into the paper's "
        "table layouts (Tab. IV ablations, Tab. II reductions) as Markdown, CSV and PNG.",
    )
    p.add_argument("sweep_dir", type=Path, help="a multirun dir, e.g. logs/train/multiruns/<date>")
    p.add_argument("--out", type=Path, default=None, help="output dir (default <sweep>/report)")
    p.add_argument(
        "--table",
        choices=["ablation", "reduction", "all"],
        default="all",
        help="which layout(s) to write",
    )
    p.add_argument(
        "--metrics",
        nargs="+",
        default=list(TABLE_METRICS),
        help=f"metric columns, from {list(METRIC_KEYS)}",
    )
    p.add_argument(
        "--switch",
        action="append",
        default=[],
        metavar="NAME=PATH[,PATH]",
        help="an ablation switch column and the config key(s) it reads, e.g. GRU=model.net.iters",
    )
    args = p.parse_args(argv)
    tables = ("ablation", "reduction") if args.table == "all" else (args.table,)
    try:
        written = write_report(
            args.sweep_dir, args.out, tables, args.metrics, _parse_switches(args.switch)
        )
    except (FileNotFoundError, ValueError) as e:
        print(f"vimd-report: {e}", file=sys.stderr)
        return 2
    for key in ("ablation_md", "reduction_md"):
        if key in written:
            print(written[key].read_text())
    print("written:", ", ".join(str(p) for p in written.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
