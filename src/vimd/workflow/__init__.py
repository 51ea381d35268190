"""How users run vimd, above the pipeline: training and evaluation jobs
(:mod:`~vimd.workflow.train`, :mod:`~vimd.workflow.evaluate`), inference on sequences
(:mod:`~vimd.workflow.inference`, :mod:`~vimd.workflow.streaming`), export and reports, run
folders and checkpoints (:mod:`~vimd.workflow.runs`, :mod:`~vimd.workflow.runtime`), Lightning
callbacks and loggers, pictures, and the ``vimd-prepare`` entry point. Nothing below this
package imports it (see ``tests/test_import_layers.py``)."""
