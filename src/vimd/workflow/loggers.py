"""Lightning loggers as vimd's configs use them (``conf/logger/*.yaml``), minus their noise.

* :class:`WandbLogger` -- Lightning's, without the ``anonymous`` argument it always passes to
  ``wandb.init`` (W&B then warns on every run that the setting has no effect).
* :class:`CSVLogger` -- Lightning's, writing ``<run>/csv/version_<n>/train_log.csv`` instead of
  a second ``metrics.csv``: the run dir's ``metrics.csv`` is the test table of ``train.py`` /
  ``eval.py``.
"""

from __future__ import annotations

from typing import Any

from lightning.fabric.loggers.logger import rank_zero_experiment
from lightning.pytorch.loggers import CSVLogger as _CSVLogger
from lightning.pytorch.loggers import WandbLogger as _WandbLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter as _ExperimentWriter

TRAIN_LOG_NAME = "train_log.csv"


class WandbLogger(_WandbLogger):
    """``lightning.pytorch.loggers.WandbLogger`` without the ``anonymous`` setting."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._wandb_init.pop("anonymous", None)


class _TrainLogWriter(_ExperimentWriter):
    NAME_METRICS_FILE = TRAIN_LOG_NAME


class CSVLogger(_CSVLogger):
    """``lightning.pytorch.loggers.CSVLogger`` whose metrics file is ``train_log.csv``."""

    @property
    @rank_zero_experiment
    def experiment(self) -> _TrainLogWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _TrainLogWriter(log_dir=self.log_dir)
        return self._experiment
