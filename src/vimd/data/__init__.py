"""Datasets: the on-disk formats, their readers and indexers, samples and the shared DataModule.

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
* :mod:`vimd.data.void`         the VOID layout indexed (release and synthetic world)
* :mod:`vimd.data.tartanair`    TartanAir trajectories and their prepared output indexed
* :mod:`vimd.data.ar_table`     AR Table bags: frames extracted and matched, the cache indexed
* :mod:`vimd.data.bags`         ROS1 bags opened and their messages decoded (rosbags)
* :mod:`vimd.data.openvins`     import of OpenVINS trajectories and sparse depth

The dataset DataModules, and the preparation that combines these readers with the synthetic
world and the VIO, live one layer up in :mod:`vimd.preparation`. The names below are exported
lazily (``from vimd.data import VimdDataModule``) so importing :mod:`vimd.data.sample` does
not pull in Lightning.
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
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vimd.data' has no attribute {name!r}")
