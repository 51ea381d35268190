"""No code from a run folder: the classes a config read from a run folder or a checkpoint may
name, the trust switches and weight files it may not set, and the upgrade of the classes that
moved since it was written.

A run folder's YAML (and the config inside a checkpoint) is data from wherever the folder came
from: before anything of it is instantiated, :func:`check_targets` allows only classes defined
in ``vimd``, ``torch.optim`` and the named ``torch.nn`` blocks of :data:`TORCH_NN_BLOCKS` (a
resume also Lightning's callbacks, loggers and ``Trainer``, and any target of the job's own
composed config). Its arguments are data too, but some of them decide what is loaded:
:func:`check_trusted_keys` refuses a config read back whose ``allow_pickle`` (a full unpickle)
or weight path (``checkpoint``, ``weights_path``, ...) differs from the user's own config.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from hydra.utils import get_object
from omegaconf import DictConfig, ListConfig, OmegaConf

from vimd.models.refiner_upgrade import is_flat_refiner_config, upgrade_flat_refiner_config
from vimd.workflow.runs.errors import UnsafeConfigError

log = logging.getLogger(__name__)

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
# Classes of modules that split into packages (old class path -> new), applied after
# MOVED_MODULES: ``conf/trainer/default.yaml`` named ``vimd.workflow.runs.AtomicCheckpointIO``.
MOVED_CLASSES: dict[str, str] = {
    "vimd.workflow.runs.AtomicCheckpointIO": (
        "vimd.workflow.runs.checkpoint_files.AtomicCheckpointIO"
    ),
    "vimd.workflow.runs.ConfigInCheckpoint": (
        "vimd.workflow.runs.checkpoint_config.ConfigInCheckpoint"
    ),
    "vimd.workflow.export.RefinerExport": "vimd.workflow.export.onnx_graph.RefinerExport",
    "vimd.workflow.export.OpenVinoSession": "vimd.workflow.export.sessions.OpenVinoSession",
    "vimd.workflow.export.AutocastRefiner": "vimd.workflow.export.runtimes.AutocastRefiner",
    "vimd.workflow.export.OnnxRefiner": "vimd.workflow.export.runtimes.OnnxRefiner",
}


def moved_target(target: str) -> str:
    """The current path of a ``_target_`` written before its module or class moved
    (:data:`MOVED_MODULES`, then :data:`MOVED_CLASSES`); ``target`` itself when none did."""
    module, _, name = target.rpartition(".")
    if module in MOVED_MODULES:
        target = f"{MOVED_MODULES[module]}.{name}"
    return MOVED_CLASSES.get(target, target)


def upgrade_moved_targets(cfg: DictConfig, where: str) -> DictConfig:
    """``cfg`` with every ``_target_`` of a moved module or class (:func:`moved_target`) renamed
    to its new path and every flat refiner config nested (:func:`vimd.models.refiner_upgrade.
    upgrade_flat_refiner_config`), logged once naming ``where``; the same object when none
    moved."""

    moved: list[str] = []

    def rewrite(node: Any) -> Any:
        if isinstance(node, Mapping):
            out = {k: rewrite(v) for k, v in node.items()}
            target = out.get("_target_")
            if isinstance(target, str):
                new = moved_target(target)
                if new != target:
                    out["_target_"] = new
                    moved.append(f"{target} -> {new}")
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
    ``torch.nn`` block). The name alone is not trusted:
    ``vimd.workflow.runs.checkpoint_files.torch.load`` starts with ``vimd.`` but is
    ``torch.load``, so the object is located and its own module checked. Functions are refused
    (``vimd.files.atomic_write_text`` would write any file)."""
    if target in TORCH_NN_BLOCKS:
        return True
    if not _in_modules(_module_of(target), modules):
        return False
    try:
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
            "blocks of vimd.workflow.runs.config_safety.TORCH_NN_BLOCKS. If you trust this file, "
            "rebuild the "
            "model from the package's conf/ with explicit options instead"
        )


# Keys that switch a loader to a full unpickle (arbitrary code): only the user's own command
# line or config may turn them on, never a file read back.
TRUST_SWITCHES: frozenset[str] = frozenset({"allow_pickle"})
# Keys that point a model constructor at a file it loads (conf/model and vimd.models): a file
# read back may only repeat what the user's own config names.
WEIGHT_PATH_KEYS: frozenset[str] = frozenset(
    {"checkpoint", "weights_path", "pretrained_path", "pretrained_encoder"}
)
# Positional arguments would pass a switch or a path without its name (SMLModel's
# ``allow_pickle``, DPTHybridBackbone's ``weights_path``); conf/ never uses them.
POSITIONAL_KEY = "_args_"
_ABSENT = object()


def trust_sensitive_keys(node: Any, prefix: str = "", under_model: bool = False) -> list[str]:
    """Dotted keys (lists as ``.<i>``) of every trust switch and ``_args_`` of a config, at any
    depth, and of every weight path below its ``model`` node (``prefix`` ``"model."`` counts as
    below)."""
    if isinstance(node, (DictConfig, ListConfig)):
        node = OmegaConf.to_container(node, resolve=False)
    under_model = under_model or prefix.startswith("model.")
    items: list[tuple[Any, Any]] = []
    if isinstance(node, Mapping):
        items = list(node.items())
    elif isinstance(node, (list, tuple)):
        items = list(enumerate(node))
    out: list[str] = []
    for k, v in items:
        key = f"{prefix}{k}"
        if k in TRUST_SWITCHES or k == POSITIONAL_KEY or (under_model and k in WEIGHT_PATH_KEYS):
            out.append(key)
        else:
            out += trust_sensitive_keys(v, key + ".", under_model)
    return out


def _value(cfg: Any, key: str) -> Any:
    """``key`` of ``cfg`` resolved (its raw value where it does not resolve), or ``_ABSENT``."""
    if cfg is None:
        return _ABSENT
    try:
        return OmegaConf.select(cfg, key, default=_ABSENT)
    except Exception:  # noqa: BLE001 - an interpolation that needs a Hydra job: compare the raw
        return OmegaConf.select(cfg, key, default=_ABSENT, throw_on_resolution_failure=False)


def _same(stored: Any, yours: Any) -> bool:
    if stored is _ABSENT:
        return True
    if isinstance(stored, (DictConfig, ListConfig)):
        stored = OmegaConf.to_container(stored, resolve=False)
    if isinstance(yours, (DictConfig, ListConfig)):
        yours = OmegaConf.to_container(yours, resolve=False)
    # A key the user's config does not have is off / no file.
    yours = None if yours is _ABSENT else yours
    if not stored and not yours:  # false, null, "" and 0 all mean off / no file
        return True
    return stored == yours


def check_trusted_keys(cfg: Any, where: str, yours: DictConfig | None, prefix: str = "") -> None:
    """Refuse a config from ``where`` (a checkpoint, a run folder) whose trust switch
    (:data:`TRUST_SWITCHES`) or weight path (:data:`WEIGHT_PATH_KEYS`) differs from what the
    user's own config names: those come only from the user's command line or config.

    Args:
        cfg: the config (node) read back, about to be instantiated.
        where: the file it came from, for the message.
        yours: the user's own config, rooted like ``prefix + key`` (the composed job config,
            or the ``--set`` dotlist); ``None``: every switch off, no weights file.
        prefix: the dotted key of ``cfg`` in its file (``model.``).

    Raises:
        UnsafeConfigError: one line naming the key, both values and what to do.
    """
    for key in trust_sensitive_keys(cfg, prefix):
        inner = key[len(prefix) :]
        stored, mine = _value(cfg, inner), _value(yours, key)
        if _same(stored, mine):
            continue
        mine = None if mine is _ABSENT else mine
        leaf = key.rsplit(".", 1)[-1]
        kind = {POSITIONAL_KEY: "positional arguments"}.get(
            leaf, "a trust switch" if leaf in TRUST_SWITCHES else "a weights file"
        )
        raise UnsafeConfigError(
            f"{where}: refusing {key}={stored!r} read back from this file: {key} is {kind}, "
            f"taken only from your own command line or config (yours: {mine!r}); give "
            f"{key}=<value> yourself if you trust it"
        )
