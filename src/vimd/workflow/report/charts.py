"""Bar charts of the report's tables: one panel per unit, so mm and 1/km never share an axis."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from vimd.files import atomic_write_bytes
from vimd.workflow.report.sweep import METRIC_UNITS
from vimd.workflow.report.tables import METRIC_LABELS


def split_by_unit(series: dict[str, list[float]]) -> dict[str, dict[str, list[float]]]:
    """``{"MAE [mm]": v, "iMAE [1/km]": w}`` -> ``{"mm": {"MAE [mm]": v}, "1/km": {...}}``: the
    panels of a bar chart, one axis per unit."""
    by_unit: dict[str, dict[str, list[float]]] = {}
    for name, vals in series.items():
        unit = name.rsplit(" [", 1)[1].rstrip("]") if name.endswith("]") else ""
        by_unit.setdefault(unit, {})[name] = vals
    return by_unit


def bar_chart(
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


def series_name(k: str) -> str:
    """The chart series of metric ``k`` with its unit: ``"mae"`` -> ``"MAE [mm]"``."""
    unit = METRIC_UNITS.get(k, "")
    return f"{METRIC_LABELS[k]} [{unit}]" if unit else METRIC_LABELS[k]
