"""Preparation: what combines the datasets with the synthetic world and the VIO.

This package sits above :mod:`vimd.data`, :mod:`vimd.synthetic` and :mod:`vimd.vio` (which never
import one another upwards) and holds the DataModules whose ``prepare_data`` does that work:

* :mod:`vimd.preparation.void`       ``VoidDataModule`` (VOID release, optionally our VIO run
  on it) and ``SyntheticDataModule`` (the synthetic world generated in VOID layout)
* :mod:`vimd.preparation.tartanair`  ``prepare_trajectory`` (simulated IMU, tracked sparse
  depth, VIO poses) and ``TartanAirDataModule``
* :mod:`vimd.preparation.ar_table`   ``extract_sequence`` (a bag into a cache folder, with
  sparse depth and VIO poses) and ``ARTableDataModule``
* :mod:`vimd.preparation.indexers`   the inputs of ``vimd-infer`` (VOID folder, TartanAir
  trajectory, bag)
* :mod:`vimd.preparation.commands`   the dataset commands of ``vimd-prepare``
  (:mod:`vimd.workflow.prepare_cli`)
"""
