"""The runs of a sweep: every ``metrics.json`` below a folder, with its Hydra records.

``metrics.json`` maps ``method -> reduction % -> metric -> value`` (plus the ``units`` it
declares); :func:`load_metrics` validates it, :func:`find_runs` reads every run of a sweep.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vimd.results import BASELINES, METRIC_KEYS
from vimd.results import METRIC_UNITS as RESULT_UNITS

# The metrics every reduction of a metrics.json must report (the tables' default columns).
TABLE_METRICS: tuple[str, ...] = ("rmse", "mae", "irmse", "imae")
# The units metrics.json declares for the depth metrics (vimd.results.METRIC_UNITS).
METRIC_UNITS = {k: RESULT_UNITS[k] for k in METRIC_KEYS}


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

    Symlinked folders are followed (a sweep may be a folder of links to runs), but each real
    folder and each real ``metrics.json`` is read once, under the first path that reaches it
    (:func:`metrics_files`): a link loop or a second link to a run adds no run.

    A run whose ``metrics.json`` or Hydra records cannot be read (an empty file left by a job
    that died on a full disk, a hand-edited YAML) is skipped, not fatal to the whole sweep:
    ``return_skipped=True`` also returns ``[(metrics.json path, reason), ...]``.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep dir {root} does not exist or is not a directory")
    runs = []
    skipped: list[tuple[Path, str]] = []
    for mpath in metrics_files(root):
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


def metrics_files(root: Path) -> list[Path]:
    """Every ``metrics.json`` below ``root``, sorted, each real file once.

    The folders below ``root`` come first, then those reached through symlinked folders (so a
    run is named by its own path where it has one); the second walk enters each real folder
    once (its resolved path), so a link loop ends. W&B/Hydra internals and earlier reports
    are skipped, judged by the path relative to ``root`` (so a sweep inside a hidden folder
    such as ~/.cache still works).
    """
    seen_files: set[str] = set()
    found: list[Path] = []
    for follow_links in (False, True):
        seen_dirs: set[str] = set()
        for dirpath, dirnames, filenames in os.walk(root, followlinks=follow_links):
            here = Path(dirpath)
            real = os.path.realpath(here)
            rel_parts = here.relative_to(root).parts
            if real in seen_dirs or any(
                p.startswith(".") or p in ("wandb", "report") for p in rel_parts
            ):
                dirnames.clear()
                continue
            seen_dirs.add(real)
            dirnames.sort()  # the first path to reach a folder is the same on every run
            real_file = os.path.realpath(here / "metrics.json")
            if "metrics.json" in filenames and real_file not in seen_files:
                seen_files.add(real_file)
                found.append(here / "metrics.json")
    return sorted(found)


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


def reduction_key(red: str) -> float:
    """Sort key of a ``metrics.json`` reduction (``"0"``, ``"50"``, ...; non-numbers last)."""
    try:
        return float(red)
    except ValueError:
        return float("inf")
