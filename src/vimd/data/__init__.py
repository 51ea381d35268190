"""Datasets, LightningDataModules and dataset preparation.

Modules:

* :mod:`vimd.data.sample`     the one sample schema (``Sample``) and ``collate_samples``
* :mod:`vimd.data.io`         validated readers/writers of every on-disk format (``DatasetError``)
* :mod:`vimd.data.transforms` resizing/cropping with consistent K, sparse reduction, augmentations
* :mod:`vimd.data.base`       ``Frame``, ``MultiViewDataset`` (references, loading) and the
  shared ``VimdDataModule`` (``set_reduction``, ``set_pose_noise``)
* :mod:`vimd.data.void`       ``VoidDataModule`` (VOID release) and ``SyntheticDataModule``
* :mod:`vimd.data.tartanair`  ``TartanAirDataModule`` and the TartanAir preparation
* :mod:`vimd.data.ar_table`   ``ARTableDataModule`` (ROS1 bags via rosbags, cached extraction)
* :mod:`vimd.data.openvins`   import of OpenVINS trajectories and sparse depth
* :mod:`vimd.data.indexers`   the inputs of ``vimd-infer`` (VOID folder, TartanAir trajectory, bag)
* :mod:`vimd.data.prepare`    the dataset commands of ``vimd-prepare`` (:mod:`vimd.prepare_cli`)

The DataModules are exported lazily (``from vimd.data import VoidDataModule``) so importing
:mod:`vimd.data.sample` does not pull in Lightning.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "Sample": "vimd.data.sample",
    "collate_samples": "vimd.data.sample",
    "DatasetError": "vimd.data.io",
    "Frame": "vimd.data.base",
    "MultiViewDataset": "vimd.data.base",
    "VimdDataModule": "vimd.data.base",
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
