"""Run records: what ``train.py`` and ``eval.py`` write into a run folder, a resume's config, and
the clean-up of a run that failed.

Both jobs write ``.hydra/{config,hydra,overrides}.yaml`` and ``config_resolved.yaml``
themselves (``hydra.output_subdir: null``), after the job has been validated: a resume typed
without the original overrides restores the run's own config (:func:`restore_run_config`) and
never rewrites a record before its checkpoint has been shown to fit. Every start of a run
appends its overrides to ``.hydra/overrides_history.yaml``. A run folder is relocatable: a
resume re-points every path of the restored config below the recorded run dir at the one it is
started in (:func:`relocated`). A run that fails before it wrote a checkpoint or metrics is
removed again (:func:`remove_failed_run`).
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from vimd.files import atomic_write_text
from vimd.workflow.runs.config_safety import (
    TRAINING_MODULES,
    check_targets,
    check_trusted_keys,
    config_targets,
    upgrade_moved_targets,
)
from vimd.workflow.runs.errors import RunConfigError
from vimd.workflow.runs.overrides import (
    hydra_choices,
    is_group,
    parse_overrides,
    plain,
    task_overrides,
)

log = logging.getLogger(__name__)

HISTORY_FILE = "overrides_history.yaml"
# Files a fresh Hydra job dir may hold before the job did anything (its log file).
_JOB_LOG_SUFFIX = ".log"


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
    restored = relocated(upgrade_moved_targets(OmegaConf.load(path), str(path)), output_dir)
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
        if is_group(key, choices):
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
    # Trust switches and weight files only as this command's own config names them.
    check_trusted_keys(restored, str(path), cfg)
    return restored


def relocated(restored: DictConfig, output_dir: Path) -> DictConfig:
    """``restored`` with every path below the run dir it was recorded in (its
    ``paths.output_dir``) re-pointed at ``output_dir``: a copied or moved run writes only into
    itself, never into the folder it was copied from."""
    old = OmegaConf.select(restored, "paths.output_dir", throw_on_resolution_failure=False)
    new_dir = str(output_dir.absolute())
    if not isinstance(old, str) or old.startswith("${") or Path(old).absolute() == Path(new_dir):
        return restored
    old_dir = old.rstrip("/")

    def repoint(node: Any) -> Any:
        if isinstance(node, Mapping):
            return {k: repoint(v) for k, v in node.items()}
        if isinstance(node, list):
            return [repoint(v) for v in node]
        if isinstance(node, str) and (node == old_dir or node.startswith(old_dir + "/")):
            return new_dir + node[len(old_dir) :]
        return node

    moved = repoint(OmegaConf.to_container(restored, resolve=False))
    log.info("resume: the run recorded in %s continues in %s", old_dir, new_dir)
    return OmegaConf.create(moved)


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
