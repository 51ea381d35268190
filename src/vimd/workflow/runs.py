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

**Checkpoint safety.** :class:`AtomicCheckpointIO` (the trainer's ``plugins`` in
``conf/trainer/default.yaml``) writes every checkpoint to ``<path>.tmp`` in its own folder,
syncs it and renames it over ``<path>``, so an interrupted save keeps the previous
``last.ckpt``; it stores a SHA-256 of the state dict under :data:`CHECKSUM_KEY`.
:func:`read_checkpoint` (every load in vimd) refuses an empty, truncated or foreign file, a
checksum mismatch and non-finite weights with a :class:`CheckpointError` naming the file and
the newest good checkpoint next to it.

**No code from a run folder.** A run folder's YAML (and the config inside a checkpoint) is data
from wherever the folder came from: before anything of it is instantiated,
:func:`check_targets` allows only classes defined in ``vimd``, ``torch.optim`` and the named
``torch.nn`` blocks of :data:`TORCH_NN_BLOCKS` (a resume also Lightning's callbacks, loggers and
``Trainer``, and any target of the job's own composed config).
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import sys
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, ListConfig, OmegaConf

from vimd.files import atomic_open, atomic_write_text
from vimd.models.refiner_upgrade import is_flat_refiner_config, upgrade_flat_refiner_config

log = logging.getLogger(__name__)

RUN_CONFIG_KEY = "vimd_config"
HISTORY_FILE = "overrides_history.yaml"
# Files a fresh Hydra job dir may hold before the job did anything (its log file).
_JOB_LOG_SUFFIX = ".log"


class RunConfigError(ValueError):
    """A run's config, record or checkpoint does not allow the requested job."""


class CheckpointError(RunConfigError):
    """A checkpoint file is empty, truncated, corrupted or not a vimd checkpoint; the message
    names the file and what to do (never torch's advice to unpickle it)."""


class UnsafeConfigError(RunConfigError):
    """A config read from a run folder or checkpoint names a ``_target_`` outside the
    allow-list (:func:`check_targets`)."""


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
    roots.append(Path(__file__).resolve().parents[3] / "conf")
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
# Checkpoint files: atomic writes, checksums, clear errors
# ---------------------------------------------------------------------------------------------

CHECKSUM_KEY = "vimd_state_dict_sha256"
CHECKPOINT_SUFFIX = ".ckpt"


def state_dict_checksum(state_dict: Mapping[str, Any]) -> str:
    """SHA-256 over every entry's name, dtype, shape and raw bytes (sorted by name).

    Stored in each checkpoint so that flipped bits (a bad disk, a broken copy) are found on
    load instead of silently changing predictions.
    """
    h = hashlib.sha256()
    for key in sorted(state_dict):
        value = state_dict[key]
        h.update(key.encode())
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


def checkpoint_problem(path: str | Path) -> str | None:
    """``None`` for a file that looks like a complete ``torch.save`` archive, else what is
    wrong with it (cheap: the size and the zip's central directory at its end)."""
    p = Path(path)
    if not p.is_file():
        return "does not exist"
    try:
        size = p.stat().st_size
        if size == 0:
            return "is empty (0 bytes): a save was interrupted or the disk was full"
        if not zipfile.is_zipfile(p):
            return (
                f"is not a complete PyTorch checkpoint ({size} bytes, no zip archive directory "
                "at its end): truncated by an interrupted save or a full disk, or not a "
                "checkpoint at all"
            )
    except OSError as err:
        return f"cannot be read ({err.strerror or err})"
    return None


def newest_good_checkpoint(folder: str | Path, exclude: str | Path | None = None) -> Path | None:
    """The most recently written ``*.ckpt`` in ``folder`` without a :func:`checkpoint_problem`."""
    d = Path(folder)
    if not d.is_dir():
        return None
    skip = Path(exclude).resolve() if exclude is not None else None
    found = [
        p
        for p in d.glob(f"*{CHECKPOINT_SUFFIX}")
        if p.resolve() != skip and checkpoint_problem(p) is None
    ]
    return max(found, key=lambda p: p.stat().st_mtime, default=None)


def _advice(path: Path) -> str:
    good = newest_good_checkpoint(path.parent, exclude=path)
    if good is not None:
        return f"; the newest good checkpoint next to it is {good} (use ckpt_path={good})"
    return "; no other complete checkpoint is in that folder: retrain, or restore it from a copy"


def _checkpoint_error(path: Path, what: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path} {what}{_advice(path)}")


def read_checkpoint(
    path: str | Path,
    map_location: Any = "cpu",
    *,
    verify: bool = True,
    mmap: bool = False,
) -> dict[str, Any]:
    """``torch.load(weights_only=True)`` of a Lightning checkpoint, with checks that name the
    file: empty/truncated/foreign files, no ``state_dict``, a checksum that does not match
    (:data:`CHECKSUM_KEY`, written by :class:`AtomicCheckpointIO`) and non-finite weights.

    Raises:
        CheckpointError: never with torch's "re-run with weights_only=False" advice: a file
            that needs a full unpickle is not a checkpoint vimd wrote.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    problem = checkpoint_problem(p)
    if problem is not None:
        raise _checkpoint_error(p, problem)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # noqa: BLE001 - torch raises many types; the message matters
        kind = type(err).__name__
        raise _checkpoint_error(
            p,
            f"cannot be read as a vimd checkpoint ({kind}: it is corrupted, or holds objects "
            "other than tensors and plain containers, which vimd never loads)",
        ) from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{p} is not a Lightning checkpoint (no 'state_dict' key)")
    if verify:
        verify_state_dict(ckpt, p)
    return ckpt


def verify_state_dict(ckpt: Mapping[str, Any], path: str | Path) -> None:
    """Refuse a checkpoint whose stored checksum differs from its state dict, or whose
    floating-point weights hold NaN/inf (a diverged run must not be evaluated silently)."""
    p = Path(path)
    sd = ckpt["state_dict"]
    stored = ckpt.get(CHECKSUM_KEY)
    if stored is not None and stored != state_dict_checksum(sd):
        raise _checkpoint_error(
            p,
            "is corrupted: its weights do not match the checksum stored when it was written "
            f"({CHECKSUM_KEY})",
        )
    bad = [
        k
        for k, v in sd.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()
    ]
    if bad:
        shown = ", ".join(bad[:5]) + (f" (+{len(bad) - 5} more)" if len(bad) > 5 else "")
        raise _checkpoint_error(p, f"holds non-finite (NaN/inf) weights in {shown}")


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, made crash-safe and self-checking.

    ``save_checkpoint`` streams ``torch.save`` into ``<path>.tmp`` in the checkpoint's own
    folder, fsyncs it and ``os.replace``-s it over ``<path>``: the previous ``last.ckpt``
    survives a SIGKILL or a full disk whatever filesystem the run dir is on (Lightning's own
    writer stages the file in ``$TMPDIR`` and moves it, which across filesystems is a copy that
    truncates the old file first). It adds :data:`CHECKSUM_KEY`; ``load_checkpoint`` (resume,
    ``trainer.test(ckpt_path=...)``) goes through :func:`read_checkpoint`.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        target = Path(path)
        checkpoint[CHECKSUM_KEY] = state_dict_checksum(checkpoint.get("state_dict", {}))
        with atomic_open(target, tmp_path=target.with_name(target.name + ".tmp")) as f:
            torch.save(checkpoint, f)

    def load_checkpoint(
        self, path: Any, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # weights_only=False is never honoured: a checkpoint that needs it is not ours.
        return read_checkpoint(path, map_location="cpu" if map_location is None else map_location)


# ---------------------------------------------------------------------------------------------
# Allowed targets of configs read from run folders and checkpoints
# ---------------------------------------------------------------------------------------------

# torch.nn building blocks a model config may name (none of the shipped configs does).
TORCH_NN_BLOCKS: frozenset[str] = frozenset(
    f"torch.nn.{name}"
    for name in (
        "Identity",
        "ReLU",
        "LeakyReLU",
        "GELU",
        "SiLU",
        "Sigmoid",
        "Tanh",
        "Softplus",
        "Dropout",
        "BatchNorm2d",
        "GroupNorm",
        "InstanceNorm2d",
        "LayerNorm",
        "Conv2d",
        "Linear",
    )
)
# The modules that moved into vimd.ops and vimd.workflow (see MOVED_MODULES).
OPS_MODULES = ("geometry", "alignment", "scaffold", "metrics", "uncertainty")
WORKFLOW_MODULES = (
    "visualisation",
    "callbacks",
    "loggers",
    "runs",
    "runtime",
    "streaming",
    "export",
    "cache_depth",
    "report",
    "train",
    "evaluate",
    "inference",
    "prepare_cli",
)
# Modules whose classes a model config may name.
MODEL_MODULES: tuple[str, ...] = ("vimd", "torch.optim")
# A resumed training run also rebuilds its trainer, callbacks and loggers.
TRAINING_MODULES: tuple[str, ...] = (
    *MODEL_MODULES,
    "lightning.pytorch.callbacks",
    "lightning.pytorch.loggers",
    "lightning.pytorch.trainer",
)


def config_targets(node: Any, prefix: str = "") -> list[tuple[str, str]]:
    """Every ``(dotted key, target)`` of a config (``_target_`` at any depth, in lists too)."""
    if isinstance(node, (DictConfig, ListConfig)):
        node = OmegaConf.to_container(node, resolve=False)
    out: list[tuple[str, str]] = []
    if isinstance(node, Mapping):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if k == "_target_":
                out.append((key, str(v)))
            else:
                out += config_targets(v, key + ".")
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            out += config_targets(v, f"{prefix[:-1]}[{i}].")
    return out


# Modules that moved (old name -> new): the configs stored in earlier runs' folders and
# checkpoints name their classes by the old path, which no longer imports.
MOVED_MODULES: dict[str, str] = {
    "vimd.lightning": "vimd.models.depth_module",
    "vimd.depth_module": "vimd.models.depth_module",
    **{f"vimd.{m}": f"vimd.ops.{m}" for m in OPS_MODULES},
    **{f"vimd.{m}": f"vimd.workflow.{m}" for m in WORKFLOW_MODULES},
    # The dataset DataModules moved above data, synthetic and vio (vimd.preparation).
    **{f"vimd.data.{m}": f"vimd.preparation.{m}" for m in ("void", "tartanair", "ar_table")},
}


def upgrade_moved_targets(cfg: DictConfig, where: str) -> DictConfig:
    """``cfg`` with every ``_target_`` in a moved module (:data:`MOVED_MODULES`) renamed to
    its new module and every flat refiner config nested (:func:`vimd.models.refiner_upgrade.
    upgrade_flat_refiner_config`), logged once naming ``where``; the same object when none
    moved."""

    moved: list[str] = []

    def rewrite(node: Any) -> Any:
        if isinstance(node, Mapping):
            out = {k: rewrite(v) for k, v in node.items()}
            target = out.get("_target_")
            if isinstance(target, str):
                module, _, name = target.rpartition(".")
                if module in MOVED_MODULES:
                    out["_target_"] = f"{MOVED_MODULES[module]}.{name}"
                    moved.append(f"{target} -> {out['_target_']}")
            if is_flat_refiner_config(out):  # the refiner's flat keys of 3b1dba3 -> its parts
                out = upgrade_flat_refiner_config(out)
                moved.append("flat refiner keys -> model.net.{widths,inputs,init,cost,layout}")
            return out
        if isinstance(node, list):
            return [rewrite(v) for v in node]
        return node

    upgraded = rewrite(OmegaConf.to_container(cfg, resolve=False))
    if not moved:
        return cfg
    log.info("%s: moved classes and keys renamed: %s", where, ", ".join(sorted(set(moved))))
    return OmegaConf.create(upgraded)


def _module_of(target: str) -> str:
    return target.rsplit(".", 1)[0] if "." in target else ""


def _in_modules(name: str, modules: Sequence[str]) -> bool:
    return any(name == m or name.startswith(m + ".") for m in modules)


def target_allowed(target: str, modules: Sequence[str] = MODEL_MODULES) -> bool:
    """Whether ``target`` names a class *defined* in one of ``modules`` (or a named
    ``torch.nn`` block). The name alone is not trusted: ``vimd.workflow.runs.torch.load``
    starts with ``vimd.`` but is ``torch.load``, so the object is located and its own module
    checked. Functions are refused (``vimd.files.atomic_write_text`` would write any file)."""
    if target in TORCH_NN_BLOCKS:
        return True
    if not _in_modules(_module_of(target), modules):
        return False
    try:
        from hydra.utils import get_object

        obj = get_object(target)
    except Exception:  # noqa: BLE001 - an unknown target is refused, not imported further
        return False
    return isinstance(obj, type) and _in_modules(str(getattr(obj, "__module__", "")), modules)


def check_targets(
    cfg: Any,
    where: str,
    modules: Sequence[str] = MODEL_MODULES,
    also_allowed: Sequence[str] = (),
    prefix: str = "",
) -> None:
    """Refuse a config from ``where`` (a run folder's YAML, a checkpoint) that names a
    ``_target_`` outside the allow-list, before anything of it is instantiated.

    Args:
        cfg: the config (node) about to be instantiated.
        where: the file it came from, for the message.
        modules: packages whose classes are allowed (:data:`MODEL_MODULES`,
            :data:`TRAINING_MODULES`).
        also_allowed: exact targets allowed besides (those of the job's own composed config).
        prefix: the dotted key of ``cfg`` in its file (``model.``), for the message.

    Raises:
        UnsafeConfigError: naming the key and the target.
    """
    extra = set(also_allowed)
    for key, target in config_targets(cfg, prefix):
        if target in extra or target_allowed(target, modules):
            continue
        raise UnsafeConfigError(
            f"{where}: refusing to instantiate {key}={target!r}: configs read from a run "
            f"folder or checkpoint may only name classes of {', '.join(modules)} or the torch.nn "
            "blocks of vimd.workflow.runs.TORCH_NN_BLOCKS. If you trust this file, rebuild the "
            "model from the package's conf/ with explicit options instead"
        )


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
    # Only the config is read here: the weights are verified when they are loaded.
    data = read_checkpoint(p, verify=False, mmap=True)
    stored = data.get(RUN_CONFIG_KEY)
    if isinstance(stored, dict) and isinstance(stored.get("config"), dict):
        where = f"{p} ({RUN_CONFIG_KEY})"
        return upgrade_moved_targets(OmegaConf.create(stored["config"]), where), where
    path = find_run_config(p)
    return upgrade_moved_targets(OmegaConf.load(path), str(path)), str(path)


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
    file is not a complete Lightning checkpoint, its checksum or finiteness check fails
    (:func:`read_checkpoint`) or its weights do not fit the model.
    """
    p = Path(path)
    ckpt = read_checkpoint(p)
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
        stored, where = upgrade_moved_targets(OmegaConf.load(config), str(config)), str(config)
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
    # The stored config comes from the checkpoint or its run folder: never run its code.
    check_targets(model_cfg, where, MODEL_MODULES, prefix="model.")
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
    restored = upgrade_moved_targets(OmegaConf.load(path), str(path))
    # The run folder's config is rebuilt wholesale (data, model, trainer, callbacks): only
    # allowed classes, plus whatever this job's own composed config names.
    own = [t for _, t in config_targets(cfg)]
    check_targets(restored, str(path), TRAINING_MODULES, also_allowed=own)
    rec_choices = recorded_choices(output_dir)
    # This job's own Hydra node when the config carries it (compose API, tests): the global
    # HydraConfig may still describe an earlier job of the same process.
    job = cfg.get("hydra") if isinstance(cfg, DictConfig) else None
    if job is not None and job.get("runtime") is not None and job.get("overrides") is not None:
        choices = dict(OmegaConf.to_container(job.runtime.choices, resolve=False) or {})
        task = [str(o) for o in job.overrides.task]
    else:
        choices, task = hydra_choices(), task_overrides()
    for op, key, _value in parse_overrides(task):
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
    from vimd.files import WriteError

    return (DatasetError, RunConfigError, FileNotFoundError, WriteError)


def run_cli(job: Callable[[DictConfig], Any], cfg: DictConfig, prog: str) -> Any:
    """Run ``job(cfg)``; a user error (missing dataset, bad resume, missing file) prints one
    line ``<prog>: <message>`` and exits with status 2 instead of a traceback."""
    try:
        return job(cfg)
    except user_errors() as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
