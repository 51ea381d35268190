"""Run folders and checkpoints: what a run records, what of it may be trusted, and the one way a
checkpoint becomes a model again.

* :mod:`~vimd.workflow.runs.errors` -- the errors a user acts on (a bad resume, a broken
  checkpoint, an unsafe config);
* :mod:`~vimd.workflow.runs.checkpoint_files` -- atomic checkpoint writes, checksums,
  :func:`~vimd.workflow.runs.checkpoint_files.read_checkpoint` (every load in vimd) and the
  newest good checkpoint of a folder;
* :mod:`~vimd.workflow.runs.config_safety` -- the ``_target_`` allow-list of configs read from
  run folders and checkpoints, the trust switches and weight files they may not set, and the
  upgrade of classes that moved;
* :mod:`~vimd.workflow.runs.overrides` -- the current Hydra job's overrides and choices;
* :mod:`~vimd.workflow.runs.checkpoint_config` -- the config a checkpoint carries and the model
  config it is rebuilt with;
* :mod:`~vimd.workflow.runs.records` -- ``config_resolved.yaml`` and ``.hydra/`` of a run,
  resume and clean-up;
* :mod:`~vimd.workflow.runs.model_loader` -- :func:`~vimd.workflow.runs.model_loader.load_model`.

All files are written through a temporary file and a rename (:mod:`vimd.files`).
"""
