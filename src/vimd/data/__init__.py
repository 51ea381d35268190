"""Datasets, LightningDataModules and dataset preparation.

Modules:

* :mod:`vimd.data.sample`       the one sample schema (``Sample``, ``Batch``) and
  ``collate_samples``
* :mod:`vimd.data.io`           validated readers/writers of every on-disk format
  (``DatasetError``, the one depth-PNG encoder ``encode_depth_png``)
* :mod:`vimd.data.calibrations` the datasets' published camera calibrations
* :mod:`vimd.data.frame`        ``Frame``: the index record every dataset format produces
* :mod:`vimd.data.references`   which frames are targets and which their references
* :mod:`vimd.data.views`        the loading stages: read -> crop/resize -> reduce -> augment ->
  to-sample
* :mod:`vimd.data.transforms`   resizing/cropping with consistent K, sparse reduction,
  augmentations
* :mod:`vimd.data.dataset`      ``MultiViewDataset``: indexed sequences -> samples
* :mod:`vimd.data.splits`       validation carved from the training sequences
* :mod:`vimd.data.datamodule`   the shared ``VimdDataModule`` (``set_reduction``,
  ``set_pose_noise``)
* :mod:`vimd.data.void`       ``VoidDataModule`` (VOID release) and ``SyntheticDataModule``
* :mod:`vimd.data.tartanair`  ``TartanAirDataModule`` and the TartanAir preparation
* :mod:`vimd.data.ar_table`   ``ARTableDataModule`` (ROS1 bags via rosbags, cached extraction)
* :mod:`vimd.data.openvins`   import of OpenVINS trajectories and sparse depth
* :mod:`vimd.data.indexers`   the inputs of ``vimd-infer`` (VOID folder, TartanAir trajectory, bag)
* :mod:`vimd.data.prepare`    the dataset commands of ``vimd-prepare``
                              (:mod:`vimd.workflow.prepare_cli`)

The DataModules are exported lazily (``from vimd.data import VoidDataModule``) so importing
:mod:`vimd.data.sample` does not pull in Lightning.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "Sample": "vimd.data.sample",
    "Batch": "vimd.data.sample",
    "collate_samples": "vimd.data.sample",
    "DatasetError": "vimd.data.io",
    "Frame": "vimd.data.frame",
    "MultiViewDataset": "vimd.data.dataset",
    "VimdDataModule": "vimd.data.datamodule",
    "VoidDataModule": "vimd.data.void",
    "SyntheticDataModule": "vimd.data.void",
    "TartanAirDataModule": "vimd.data.tartanair",
    "ARTableDataModule": "vimd.data.ar_table",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vimd.data' has no attribute {name!r}")
