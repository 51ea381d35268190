"""The current Hydra job's command-line overrides and group choices, and the config-dict helpers
that compare a checkpoint's config with the composed one."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, ListConfig, OmegaConf


def plain(node: Any) -> Any:
    """A config node (or value) as resolved plain containers."""
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}} -> {"a.b": 1}``; lists are leaves."""
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out |= flatten(v, f"{prefix}{k}.")
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: d}


def task_overrides() -> list[str]:
    """The command-line overrides of the current Hydra job (``[]`` outside Hydra)."""
    if not HydraConfig.initialized():
        return []
    return [str(o) for o in HydraConfig.get().overrides.task]


def hydra_choices() -> dict[str, Any]:
    """Group -> option of the current Hydra job (``{}`` outside Hydra)."""
    if not HydraConfig.initialized():
        return {}
    return dict(HydraConfig.get().runtime.choices)


def parse_overrides(overrides: Sequence[str]) -> list[tuple[str, str, str]]:
    """``["model.x=1", "~a.b", "ablation=no_gru"]`` -> ``[(op, key, value), ...]`` with ``op`` in
    ``set | add | force | delete`` (the ``+``/``++``/``~`` prefixes) and the raw value text."""
    out = []
    for o in overrides:
        op = "set"
        if o.startswith("++"):
            op, o = "force", o[2:]
        elif o.startswith("+"):
            op, o = "add", o[1:]
        elif o.startswith("~"):
            op, o = "delete", o[1:]
        key, _, value = o.partition("=")
        key = key.split("@", 1)[0]  # group@package
        out.append((op, key, value))
    return out


def is_group(key: str, choices: Mapping[str, Any]) -> bool:
    return key in choices or "/" in key


def _group_option_file(group: str, option: str) -> Path | None:
    """The YAML file of ``group=option`` in the job's primary config source."""
    roots: list[Path] = []
    if HydraConfig.initialized():
        for src in HydraConfig.get().runtime.config_sources:
            if src.schema == "file":
                roots.append(Path(src.path))
    roots.append(Path(__file__).resolve().parents[4] / "conf")
    for root in roots:
        p = root / group / f"{option}.yaml"
        if p.is_file():
            return p
    return None


def keys_set_by(group: str, option: str) -> list[str]:
    """Dotted ``model.*`` keys (without ``model.``) a model-affecting group option sets."""
    path = _group_option_file(group, option)
    if path is None:
        return []
    node = OmegaConf.load(path)
    model = node.get("model") if isinstance(node, DictConfig) else None
    if not isinstance(model, DictConfig):
        return []
    return [k for k in flatten(OmegaConf.to_container(model, resolve=False)) if k != "defaults"]
