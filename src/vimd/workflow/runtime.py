"""The plumbing every vimd job shares, below ``train``, ``evaluate``, ``inference`` and
``export``: Hydra configs outside ``@hydra.main``, config groups, devices, W&B runs, console
noise and the command-line entry points' error handling.

* :func:`compose_config` -- the one way to compose ``conf/<name>.yaml`` outside ``@hydra.main``
  (tests, notebooks, ``vimd-prepare cache-depth``, the parameter-free models of
  :func:`vimd.workflow.runs.model_loader.load_model`); :func:`ensure_hydra_config` installs its
  ``hydra`` node.
* :func:`instantiate_group`, :func:`to_device`, :func:`finish_wandb`, :func:`quiet_third_party`.
* :func:`run_cli` and :func:`user_errors`: ``train.py`` and ``eval.py`` print a user error as
  one line instead of a traceback; :class:`OptionError` is the error of a bad ``key=value``,
  :class:`WritableRunDir` the refusal of a run folder that cannot be created.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.utils import instantiate
from lightning.pytorch.loggers import Logger, WandbLogger
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from vimd.data.io import DatasetError
from vimd.files import WriteError
from vimd.workflow.runs.errors import RunConfigError

log = logging.getLogger(__name__)


def find_conf_dir() -> Path:
    """The repository's ``conf/`` (``$VIMD_CONF_DIR`` overrides, for an installed package)."""
    env = os.environ.get("VIMD_CONF_DIR")
    candidates = [Path(env)] if env else []
    candidates += [Path(__file__).resolve().parents[3] / "conf", Path.cwd() / "conf"]
    for c in candidates:
        if (c / "train.yaml").is_file():
            return c
    raise FileNotFoundError(
        f"cannot find conf/train.yaml (looked in {[str(c) for c in candidates]}); "
        "set VIMD_CONF_DIR to the vimd config folder"
    )


def compose_config(
    config_name: str = "train",
    overrides: Sequence[str] = (),
    *,
    conf_dir: str | Path | None = None,
    job_name: str = "app",
    run_dir: str | Path | None = None,
    cwd: str | Path | None = None,
) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra ``overrides`` as ``python train.py``
    would, with Hydra's own node (``return_hydra_config=True``).

    Args:
        conf_dir: the config folder (``None``: :func:`find_conf_dir`).
        job_name: ``hydra.job.name`` (Hydra's default ``app``).
        run_dir: fills ``hydra.runtime.output_dir`` (``${hydra:runtime.output_dir}``, the run
            dir) and sets ``hydra.job.num = 0``, which only a Hydra app would do.
        cwd: fills ``hydra.runtime.cwd``.

    Install the result with :func:`ensure_hydra_config` before resolving ``${hydra:...}``.
    """
    GlobalHydra.instance().clear()
    with initialize_config_dir(
        config_dir=str(conf_dir if conf_dir is not None else find_conf_dir()),
        version_base="1.3",
        job_name=job_name,
    ):
        cfg = compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)
    if run_dir is not None or cwd is not None:
        with open_dict(cfg):
            if cwd is not None:
                cfg.hydra.runtime.cwd = str(cwd)
            if run_dir is not None:
                cfg.hydra.runtime.output_dir = str(run_dir)
                cfg.hydra.job.num = 0
    return cfg


def ensure_hydra_config(cfg: DictConfig) -> None:
    """Make ``${hydra:...}`` interpolations resolvable when ``cfg`` was composed outside
    ``@hydra.main`` (the compose API of tests and notebooks).

    A config that carries its own ``hydra`` node always installs it, even when an earlier job
    of the same process left one behind: the run records, the resume checks and the
    interpolations must all describe this job.
    """
    if "hydra" in cfg:
        HydraConfig.instance().set_config(cfg)


def instantiate_group(node: DictConfig | None, what: str) -> list[Any]:
    """Instantiate every ``_target_`` entry of a config group node (callbacks, loggers)."""
    if not node:
        return []
    if not isinstance(node, DictConfig):
        raise TypeError(f"{what} config must be a mapping of name -> config, got {type(node)}")
    out = []
    for name, conf in node.items():
        if isinstance(conf, DictConfig) and "_target_" in conf:
            log.info("Instantiating %s <%s> (%s)", what, conf._target_, name)
            out.append(instantiate(conf))
    return out


def to_device(batch: Any, device: torch.device) -> Any:
    """A collated batch with every tensor (in nested dicts too) on ``device``."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    return batch


def finish_wandb(loggers: list[Logger], exit_code: int | None = None) -> None:
    """Close the W&B run so the next multirun job starts its own (``exit_code=1``: failed)."""
    if any(isinstance(lg, WandbLogger) for lg in loggers):
        import wandb

        wandb.finish(exit_code=exit_code)


class _DropMessages:
    """A logging filter dropping records whose message starts with one of ``prefixes``."""

    def __init__(self, prefixes: Sequence[str]) -> None:
        self.prefixes = tuple(prefixes)

    def filter(self, record: Any) -> bool:
        return not str(record.getMessage()).lstrip().startswith(self.prefixes)


_QUIET = {"done": False}


def quiet_third_party() -> None:
    """Silence what every run printed and no user acts on: Lightning's litlogger/litmodels
    tips, the ``LeafSpec`` deprecation warning of Lightning's pytree helper, ONNX tracer
    warnings. Our own messages and real warnings stay. Idempotent."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    if _QUIET["done"]:
        return
    _QUIET["done"] = True
    tips = _DropMessages(["💡 Tip:"])
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(tips)


class OptionError(ValueError):
    """An option of the job (a ``key=value`` of the command line or the config) it cannot run
    with; the message is ``<key>=<value>: <what to do>``, checked before any frame is computed
    where the option allows it."""

    def __init__(self, key: str, value: Any, advice: str) -> None:
        super().__init__(f"{key}={option_text(value)}: {advice}")
        self.key = key
        self.value = value


def option_text(value: Any) -> str:
    """``value`` as a user types it on the command line (``[[0.1]]``, ``100``, ``abc``)."""
    if isinstance(value, ListConfig | DictConfig):
        value = OmegaConf.to_container(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list | tuple):
        return "[" + ",".join(option_text(v) for v in value) + "]"
    return str(value)


def check_seed(value: Any) -> int | None:
    """``seed`` as an int in numpy's range ``[0, 2**32 - 1]`` (``None``: unseeded)."""
    if value is None:
        return None
    try:
        if isinstance(value, bool) or float(value) != int(float(value)):
            raise ValueError
        seed = int(float(value))
    except (TypeError, ValueError, OverflowError):
        seed = -1
    if not 0 <= seed <= 2**32 - 1:
        raise OptionError(
            "seed", value, "expected a whole number in [0, 4294967295], or null (unseeded)"
        )
    return seed


# (node, low key, high key) of the depth ranges (m) whose low end must be below the high end.
_DEPTH_RANGES = (
    ("data", "gt_min_depth", "gt_max_depth"),
    ("data", "sparse_min_depth", "sparse_max_depth"),
    ("model", "eval_min_depth", "eval_max_depth"),
    ("model", "sparse_min_depth", "sparse_max_depth"),
    ("model", "min_depth", "max_depth"),
)


def check_depth_ranges(cfg: DictConfig) -> None:
    """Every depth range of ``data`` and ``model`` non-empty, before anything is built: an
    inverted ground-truth range leaves no pixel to evaluate (every metric NaN)."""
    for node_key, lo_key, hi_key in _DEPTH_RANGES:
        node = cfg.get(node_key)
        if not isinstance(node, DictConfig):
            continue
        lo, hi = node.get(lo_key), node.get(hi_key)
        if not isinstance(lo, int | float) or not isinstance(hi, int | float):
            continue
        if not 0 <= lo < hi:
            raise OptionError(
                f"{node_key}.{lo_key}",
                lo,
                f"the range must satisfy 0 <= {node_key}.{lo_key} < {node_key}.{hi_key}="
                f"{option_text(hi)} (metres); an empty range leaves no pixel to use",
            )


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors whose message says all a user needs: printed alone, without a traceback."""
    return (DatasetError, RunConfigError, OptionError, FileNotFoundError, WriteError)


def one_line(message: str) -> str:
    """``message`` on one line: a library's multi-line text (torch's list of mismatched
    weights) joined with ``; ``, so the error stays the last and only line a user reads."""
    return "; ".join(part.strip() for part in str(message).splitlines() if part.strip())


class WritableRunDir(Callback):
    """Hydra callback (``conf/hydra/default.yaml``): a run or sweep folder that cannot be
    created (a read-only or full log folder) is refused in one line with exit status 2,
    before Hydra's own ``mkdir`` fails with a traceback, outside any job's error handling."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._create(config, "hydra.run.dir")

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._create(config, "hydra.sweep.dir")

    @staticmethod
    def _create(config: DictConfig, key: str) -> None:
        folder = Path(str(OmegaConf.select(config, key)))
        try:
            folder.mkdir(parents=True, exist_ok=True)  # as Hydra does next, so nothing new
            if not os.access(folder, os.W_OK):  # an existing folder on a read-only disk
                raise PermissionError(errno.EACCES, "not writable")
        except OSError as err:
            prog = Path(sys.argv[0]).name or "vimd"
            print(
                f"{prog}: error: {key}={folder}: cannot create the run folder "
                f"({err.strerror or err}): give a writable folder with {key}=<dir> or "
                "paths.log_dir=<dir>",
                file=sys.stderr,
            )
            raise SystemExit(2) from None


def run_cli(job: Callable[[DictConfig], Any], cfg: DictConfig, prog: str) -> Any:
    """Run ``job(cfg)``; a user error (a bad option, missing dataset, bad resume, missing file,
    full disk) prints one line ``<prog>: error: <message>`` and exits with status 2 instead
    of a traceback."""
    try:
        return job(cfg)
    except user_errors() as e:
        # A WriteError's own text names the file; str() would add "[Errno 28]" and the path.
        text = e.strerror if isinstance(e, WriteError) and e.strerror else str(e)
        print(f"{prog}: error: {one_line(text)}", file=sys.stderr)
        raise SystemExit(2) from None
