"""The trained refiner outside eager PyTorch: its ONNX graph, the runtimes that run it, int8.

* :mod:`~vimd.workflow.export.onnx_graph` -- ``model.net`` to ONNX with fixed iterations
  (:func:`~vimd.workflow.export.onnx_graph.export_onnx`) and the check against PyTorch;
* :mod:`~vimd.workflow.export.sessions` -- onnxruntime and OpenVINO sessions of a graph;
* :mod:`~vimd.workflow.export.int8` -- static int8 quantisation and its calibration frames;
* :mod:`~vimd.workflow.export.runtimes` -- where a refiner runs (``vimd-infer --runtime``,
  ``eval.runtime``): eager torch, bf16 autocast, or an exported graph with its cache;
* :mod:`~vimd.workflow.export.cli` -- ``vimd-export``.
"""
