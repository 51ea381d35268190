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

Modules: :mod:`~vimd.workflow.report.sweep` reads the runs, :mod:`~vimd.workflow.report.tables`
builds the layouts, :mod:`~vimd.workflow.report.charts` draws them; this one writes the report
(:func:`write_report`) and is the ``vimd-report`` command (:func:`main`).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections.abc import Sequence
from pathlib import Path

from vimd.files import atomic_write_text
from vimd.results import METRIC_KEYS
from vimd.workflow.report.charts import bar_chart, series_name
from vimd.workflow.report.sweep import (
    METRIC_UNITS,
    TABLE_METRICS,
    Run,
    find_runs,
    reduction_key,
)
from vimd.workflow.report.tables import (
    DEFAULT_SWITCHES,
    METRIC_LABELS,
    ablation_table,
    reduction_table,
)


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
    written = {"runs_csv": _write_runs_csv(runs, out / "runs.csv")}
    if "ablation" in tables:
        written |= _write_ablation(runs, out, metrics, switches)
    if "reduction" in tables:
        written |= _write_reduction(runs, out, metrics)
    return written


def _write_runs_csv(runs: Sequence[Run], path: Path) -> Path:
    """Every metric of every run, one row per (run, method, reduction)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["run", "ablation", "seed", "method", "reduction", *METRIC_KEYS, "n_images"])
    for r in runs:
        for m, per_red in r.metrics.items():
            for red, vals in sorted(per_red.items(), key=lambda kv: reduction_key(kv[0])):
                w.writerow(
                    [str(r.path), r.ablation, r.seed, m, red]
                    + [vals.get(k, "") for k in METRIC_KEYS]
                    + [vals.get("n_images", "")]
                )
    atomic_write_text(path, buf.getvalue())
    return path


def _write_ablation(
    runs: Sequence[Run],
    out: Path,
    metrics: Sequence[str],
    switches: dict[str, tuple[str, ...]] | None,
) -> dict[str, Path]:
    """The ablation table (.md, .csv) and its chart, or nothing (with a message) when no run
    reports a model."""
    try:
        t = ablation_table(runs, metrics=metrics, switches=switches)
    except ValueError as e:
        print(f"vimd-report: skipping the ablation table: {e}", file=sys.stderr)
        return {}
    for note in t.notes:
        print(f"vimd-report: {note}", file=sys.stderr)
    atomic_write_text(out / "table_ablation.md", t.markdown())
    t.write_csv(out / "table_ablation.csv")
    groups = list(t.numbers)
    series = {series_name(k): [t.numbers[g][k] for g in groups] for k in metrics}
    bar_chart(groups, series, out / "table_ablation.png", "Ablations", "error")
    return {
        "ablation_md": out / "table_ablation.md",
        "ablation_csv": out / "table_ablation.csv",
        "ablation_png": out / "table_ablation.png",
    }


def _write_reduction(runs: Sequence[Run], out: Path, metrics: Sequence[str]) -> dict[str, Path]:
    """The reduction table (.md, .csv) and a chart of its first metric."""
    t = reduction_table(runs, metrics=metrics)
    for note in t.notes:
        print(f"vimd-report: {note}", file=sys.stderr)
    atomic_write_text(out / "table_reduction.md", t.markdown())
    t.write_csv(out / "table_reduction.csv")
    reds = sorted({red for v in t.numbers.values() for red in v}, key=reduction_key)
    # One chart of the first metric (RMSE by default): a bar per method per reduction.
    k0 = metrics[0]
    series = {
        name.split("/", 1)[1]: [vals.get(red, float("nan")) for red in reds]
        for name, vals in t.numbers.items()
        if name.startswith(f"{k0}/")
    }
    bar_chart(
        [f"{r} %" for r in reds],
        {
            f"{name} [{METRIC_UNITS[k0]}]" if METRIC_UNITS[k0] else name: v
            for name, v in series.items()
        },
        out / "table_reduction.png",
        f"{METRIC_LABELS[k0]} vs sparse point reduction",
        METRIC_LABELS[k0],
    )
    return {
        "reduction_md": out / "table_reduction.md",
        "reduction_csv": out / "table_reduction.csv",
        "reduction_png": out / "table_reduction.png",
    }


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
