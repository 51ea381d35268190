"""Run directories and checkpoints: what a run records, and the one way a checkpoint becomes a
model again.

**The checkpoint's own config.** Every checkpoint ``train.py`` writes carries the run's resolved
config under :data:`RUN_CONFIG_KEY` (plain containers, so it loads with ``weights_only=True``);
older checkpoints fall back to the run dir's ``config_resolved.yaml``. :func:`load_model` is the
loader of ``eval.py``, ``vimd-infer``, :func:`vimd.predict` and ``vimd-export``: the
checkpoint's ``model`` node, then only the model keys the user gave on the command line
(``model.net.working_hw=[...]``, ``model=...``, ``model/backbone=...``, ``ablation=...``). A
warning lists every key where the composed config and the checkpoint differ.

**Run records.** ``train.py`` and ``eval.py`` write ``.hydra/{config,hydra,overrides}.yaml``
and ``config_resolved.yaml`` themselves (``hydra.output_subdir: null``), after the job has
been validated: a resume typed without the original overrides restores the run's own config
(:func:`restore_run_config`) and never rewrites a record before its checkpoint has been shown to
fit. Every start of a run appends its overrides to ``.hydra/overrides_history.yaml``. A run that
fails before it wrote a checkpoint or metrics is removed again (:func:`remove_failed_run`).

All files are written through a temporary file and a rename (:func:`atomic_write_text`).
"""

from __future__ import annotations

import logging
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, ListConfig, OmegaConf

from vimd.files import atomic_write_text

log = logging.getLogger(__name__)

RUN_CONFIG_KEY = "vimd_config"
HISTORY_FILE = "overrides_history.yaml"
# Files a fresh Hydra job dir may hold before the job did anything (its log file).
_JOB_LOG_SUFFIX = ".log"


class RunConfigError(ValueError):
    """A run's config, record or checkpoint does not allow the requested job."""


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# Overrides
# ---------------------------------------------------------------------------------------------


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


def _is_group(key: str, choices: Mapping[str, Any]) -> bool:
    return key in choices or "/" in key


def _group_option_file(group: str, option: str) -> Path | None:
    """The YAML file of ``group=option`` in the job's primary config source."""
    roots: list[Path] = []
    if HydraConfig.initialized():
        for src in HydraConfig.get().runtime.config_sources:
            if src.schema == "file":
                roots.append(Path(src.path))
    roots.append(Path(__file__).resolve().parents[2] / "conf")
    for root in roots:
        p = root / group / f"{option}.yaml"
        if p.is_file():
            return p
    return None


def _keys_set_by(group: str, option: str) -> list[str]:
    """Dotted ``model.*`` keys (without ``model.``) a model-affecting group option sets."""
    path = _group_option_file(group, option)
    if path is None:
        return []
    node = OmegaConf.load(path)
    model = node.get("model") if isinstance(node, DictConfig) else None
    if not isinstance(model, DictConfig):
        return []
    return [k for k in flatten(OmegaConf.to_container(model, resolve=False)) if k != "defaults"]


# ---------------------------------------------------------------------------------------------
# The checkpoint's config
# ---------------------------------------------------------------------------------------------


class ConfigInCheckpoint(pl.Callback):
    """Store the run's resolved config (and Hydra's group choices) in every checkpoint, under
    :data:`RUN_CONFIG_KEY`, as plain containers (``weights_only=True`` loads them)."""

    def __init__(self, config: Mapping[str, Any], choices: Mapping[str, Any] | None = None):
        super().__init__()
        self.config = dict(config)
        self.choices = {str(k): (None if v is None else str(v)) for k, v in (choices or {}).items()}

    def on_save_checkpoint(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        checkpoint[RUN_CONFIG_KEY] = {"config": self.config, "choices": self.choices}


def find_run_config(checkpoint: str | Path) -> Path:
    """The resolved config of the run a checkpoint belongs to (``<run>/checkpoints/x.ckpt``)."""
    ckpt = Path(checkpoint)
    for run in (ckpt.parent.parent, ckpt.parent):
        for name in ("config_resolved.yaml", ".hydra/config.yaml"):
            if (run / name).is_file():
                return run / name
    raise FileNotFoundError(
        f"{ckpt} carries no '{RUN_CONFIG_KEY}' and there is no config_resolved.yaml next to it "
        f"(looked in {ckpt.parent.parent} and {ckpt.parent}); pass the run's config "
        "(--config <run dir>/config_resolved.yaml)"
    )


def checkpoint_config(checkpoint: str | Path) -> tuple[DictConfig, str]:
    """``(config, where it came from)`` of a checkpoint: its embedded config, else its run's."""
    p = Path(checkpoint)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    try:
        data = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # pickle errors name no file; add it
        raise RuntimeError(f"cannot load checkpoint {p} with weights_only=True: {e}") from e
    stored = data.get(RUN_CONFIG_KEY) if isinstance(data, dict) else None
    if isinstance(stored, dict) and isinstance(stored.get("config"), dict):
        return OmegaConf.create(stored["config"]), f"{p} ({RUN_CONFIG_KEY})"
    path = find_run_config(p)
    return OmegaConf.load(path), str(path)


def _resolved_model(cfg: DictConfig, where: str) -> DictConfig:
    if "model" not in cfg or not isinstance(cfg.model, DictConfig):
        raise KeyError(f"config {where} has no 'model' node")
    return OmegaConf.create(plain(cfg.model))


_ABSENT = object()


def _fmt(v: Any) -> str:
    return "<absent>" if v is _ABSENT else repr(v)


def config_differences(composed: Mapping[str, Any], stored: Mapping[str, Any]) -> list[str]:
    """Dotted keys (sorted) whose values differ between two plain nested dicts."""
    a, b = flatten(composed), flatten(stored)
    return sorted(k for k in a.keys() | b.keys() if a.get(k, _ABSENT) != b.get(k, _ABSENT))


def model_config_for_checkpoint(
    stored: DictConfig,
    composed: DictConfig | None = None,
    overrides: Sequence[str] = (),
    where: str = "checkpoint",
    who: str = "vimd",
) -> DictConfig:
    """The ``model`` node to rebuild a checkpoint's model with.

    Args:
        stored: the checkpoint's (or its run's) config, with a ``model`` node.
        composed: the job's composed config (``eval.py``); ``None`` for the CLIs without one.
        overrides: with ``composed``, the job's Hydra overrides (only the model keys count:
            ``model.*``, ``model=``, ``model/...=``, ``ablation=``); without it, a dotlist of
            ``model.KEY=VALUE`` (``vimd-infer --set``).
        where, who: names for the messages.

    Returns:
        the checkpoint's model config with only the user's model keys replaced. Logs a warning
        listing every key where ``composed`` and the checkpoint differ, and which one is used.
    """
    model = _resolved_model(stored, where)
    user_keys: set[str] = set()
    if composed is None:
        for _op, key, _value in parse_overrides(overrides):
            if not key.startswith("model."):
                raise ValueError(f"{who}: override {key!r} is not a model key (model.KEY=VALUE)")
        if overrides:
            merged = OmegaConf.merge(
                OmegaConf.create({"model": plain(model)}), OmegaConf.from_dotlist(list(overrides))
            )
            model = OmegaConf.create(plain(merged.model))
        return model

    comp_model = _resolved_model(composed, "composed")
    choices = hydra_choices()
    for op, key, value in parse_overrides(overrides):
        if _is_group(key, choices):
            if key == "model":
                model = OmegaConf.create(plain(comp_model))
                user_keys |= set(flatten(plain(comp_model)))
            elif key.startswith("model/"):
                sub = key[len("model/") :].replace("/", ".")
                OmegaConf.update(model, sub, plain(OmegaConf.select(comp_model, sub)), merge=False)
                user_keys |= {f"{sub}.{k}" for k in flatten(plain(comp_model.get(sub)) or {})}
            elif key == "ablation" and value not in ("", "null"):
                for sub in _keys_set_by("ablation", value):
                    OmegaConf.update(
                        model, sub, plain(OmegaConf.select(comp_model, sub)), merge=False
                    )
                    user_keys.add(sub)
        elif key.startswith("model."):
            sub = key[len("model.") :]
            if op == "delete":
                parent, _, leaf = sub.rpartition(".")
                node = OmegaConf.select(model, parent) if parent else model
                if isinstance(node, DictConfig) and leaf in node:
                    node.pop(leaf)
            else:
                value_node = OmegaConf.select(comp_model, sub)
                OmegaConf.update(model, sub, plain(value_node), merge=False, force_add=True)
            user_keys.add(sub)
    diffs = config_differences(plain(comp_model), plain(_resolved_model(stored, where)))
    if diffs:
        a, b = flatten(plain(comp_model)), flatten(plain(_resolved_model(stored, where)))
        lines = []
        for k in diffs:
            given = any(k == u or k.startswith(u + ".") for u in user_keys)
            used = "command line" if given else "checkpoint"
            lines.append(
                f"  model.{k}: checkpoint {_fmt(b.get(k, _ABSENT))}, composed "
                f"{_fmt(a.get(k, _ABSENT))} -> {used}"
            )
        log.warning(
            "%s: the model config of %s differs from the composed config in %d key(s); the "
            "checkpoint's values are used unless given on the command line:\n%s",
            who,
            where,
            len(diffs),
            "\n".join(lines),
        )
    return model


def load_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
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
        msg = str(e)
        if len(msg) > 600:
            msg = msg[:600] + " ..."
        raise RuntimeError(f"checkpoint {p} does not fit the configured model: {msg}") from e
    return ckpt


def load_model(
    checkpoint: str | Path,
    *,
    config: str | Path | DictConfig | None = None,
    composed: DictConfig | None = None,
    overrides: Sequence[str] = (),
    who: str = "vimd",
) -> tuple[torch.nn.Module, DictConfig]:
    """Rebuild a checkpoint's ``DepthModule`` and load its weights.

    The model config is the checkpoint's (``config`` replaces it when given), then only the
    user's model keys (see :func:`model_config_for_checkpoint`). Returns ``(module, model
    config)``; the module is in eval mode.
    """
    from hydra.utils import instantiate

    if isinstance(config, DictConfig):
        stored, where = config, "the given config"
    elif config is not None:
        stored, where = OmegaConf.load(config), str(config)
        try:
            own, own_where = checkpoint_config(checkpoint)
        except FileNotFoundError:
            own = None
        if own is not None and "model" in own:
            diffs = config_differences(plain(stored.get("model", {})), plain(own.model))
            if diffs:
                log.warning(
                    "%s: %s differs from the config of %s in %d model key(s) (%s): using %s",
                    who,
                    where,
                    own_where,
                    len(diffs),
                    ", ".join(diffs),
                    where,
                )
    else:
        stored, where = checkpoint_config(checkpoint)
    model_cfg = model_config_for_checkpoint(stored, composed, overrides, where, who)
    module = instantiate(model_cfg)
    load_weights(module, checkpoint)
    return module.eval(), model_cfg


# ---------------------------------------------------------------------------------------------
# Run records
# ---------------------------------------------------------------------------------------------


def has_record(output_dir: Path) -> bool:
    """Whether ``output_dir`` already holds a run (its config record or a checkpoint)."""
    return (output_dir / ".hydra" / "config.yaml").is_file() or any(
        (output_dir / "checkpoints").glob("*.ckpt")
    )


def recorded_choices(output_dir: Path) -> dict[str, Any]:
    """Hydra's group choices recorded in ``<run>/.hydra/hydra.yaml`` (``{}`` if absent)."""
    path = output_dir / ".hydra" / "hydra.yaml"
    if not path.is_file():
        return {}
    hy = OmegaConf.load(path)
    node = OmegaConf.select(hy, "hydra.runtime.choices")
    return dict(plain(node) or {}) if node is not None else {}


def restore_run_config(cfg: DictConfig, output_dir: Path) -> DictConfig:
    """The config of the run in ``output_dir`` plus the key overrides of this command.

    For ``python train.py ckpt_path=last hydra.run.dir=<run>``: the composed ``cfg`` holds the
    defaults (e.g. ``ablation`` unset) where the run was trained otherwise; the run's own
    ``config_resolved.yaml`` is the truth. ``key=value`` overrides of the resume command apply
    on top (``trainer.max_epochs=30`` extends a run); a group option that differs from the one
    the run was trained with raises :class:`RunConfigError`.
    """
    path = output_dir / "config_resolved.yaml"
    if not path.is_file():
        path = output_dir / ".hydra" / "config.yaml"
    if not path.is_file():
        raise RunConfigError(
            f"resume: {output_dir} holds no config_resolved.yaml or .hydra/config.yaml; "
            "it is not a run dir of train.py"
        )
    restored = OmegaConf.load(path)
    rec_choices = recorded_choices(output_dir)
    choices = hydra_choices()
    for op, key, _value in parse_overrides(task_overrides()):
        if key.startswith("hydra.") or key.startswith("hydra/") or key == "ckpt_path":
            continue
        if _is_group(key, choices):
            now, then = choices.get(key), rec_choices.get(key)
            if key in rec_choices and str(now) != str(then):
                raise RunConfigError(
                    f"resume of {output_dir}: {key}={now} on the command line, but the run was "
                    f"trained with {key}={then} (see {output_dir / '.hydra' / 'hydra.yaml'}); "
                    f"drop {key}= to resume it"
                )
            continue
        if op == "delete":
            parent, _, leaf = key.rpartition(".")
            node = OmegaConf.select(restored, parent) if parent else restored
            if isinstance(node, DictConfig) and leaf in node:
                node.pop(leaf)
        else:
            OmegaConf.update(
                restored, key, plain(OmegaConf.select(cfg, key)), merge=False, force_add=True
            )
    restored.ckpt_path = cfg.get("ckpt_path")
    return restored


def write_records(
    cfg: DictConfig, output_dir: Path, resumed: bool = False, extra: Mapping[str, Any] | None = None
) -> list[Path]:
    """Write ``config_resolved.yaml`` and ``.hydra/{config,hydra,overrides}.yaml`` for a job and
    append its overrides to ``.hydra/overrides_history.yaml``.

    A resumed run keeps its ``overrides.yaml`` and ``hydra.yaml`` (what it was started with:
    ``vimd-report`` labels runs by them); its config files hold the config it now runs with.
    """
    hydra_dir = output_dir / ".hydra"
    container = plain(cfg)
    assert isinstance(container, dict)
    container.pop("hydra", None)
    written = [
        atomic_write_text(
            output_dir / "config_resolved.yaml", OmegaConf.to_yaml(OmegaConf.create(container))
        )
    ]
    task = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    task.pop("hydra", None)
    written.append(atomic_write_text(hydra_dir / "config.yaml", OmegaConf.to_yaml(task)))
    overrides = task_overrides()
    if not resumed or not (hydra_dir / "overrides.yaml").is_file():
        written.append(
            atomic_write_text(hydra_dir / "overrides.yaml", OmegaConf.to_yaml(overrides))
        )
        if HydraConfig.initialized():
            hy = OmegaConf.create({"hydra": HydraConfig.get()})
            written.append(atomic_write_text(hydra_dir / "hydra.yaml", OmegaConf.to_yaml(hy)))
    history_path = hydra_dir / HISTORY_FILE
    history = list(plain(OmegaConf.load(history_path)) or []) if history_path.is_file() else []
    entry: dict[str, Any] = {
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "resumed": resumed,
        "overrides": overrides,
    }
    entry |= dict(extra or {})
    history.append(entry)
    written.append(atomic_write_text(history_path, OmegaConf.to_yaml(OmegaConf.create(history))))
    return written


def remove_failed_run(output_dir: Path, keep: Sequence[str] = ("checkpoints", "metrics.json")):
    """Delete the run dir of a job that failed before it wrote anything of value (a checkpoint
    or metrics): no empty run dirs, no offline W&B runs of jobs that never ran."""
    if not output_dir.is_dir():
        return
    for name in keep:
        p = output_dir / name
        if p.is_file() or (p.is_dir() and any(p.iterdir())):
            return
    shutil.rmtree(output_dir, ignore_errors=True)
    log.info("removed the run dir %s of the failed job", output_dir)


def is_fresh(output_dir: Path) -> bool:
    """Whether ``output_dir`` is a new job dir (absent, or only Hydra's job log file in it)."""
    if not output_dir.is_dir():
        return True
    return all(p.is_file() and p.suffix == _JOB_LOG_SUFFIX for p in output_dir.iterdir())


# ---------------------------------------------------------------------------------------------
# Command-line entry points
# ---------------------------------------------------------------------------------------------


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors whose message says all a user needs: printed alone, without a traceback."""
    from vimd.data.io import DatasetError

    return (DatasetError, RunConfigError, FileNotFoundError)


def run_cli(job: Callable[[DictConfig], Any], cfg: DictConfig, prog: str) -> Any:
    """Run ``job(cfg)``; a user error (missing dataset, bad resume, missing file) prints one
    line ``<prog>: <message>`` and exits with status 2 instead of a traceback."""
    try:
        return job(cfg)
    except user_errors() as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
