# @package _global_
# Entry config of `python eval.py ckpt_path=... data=...`.
defaults:
  - _self_
  - model: vimd
  - ablation: null
  - trainer: default
  - logger: none
  # data after model and trainer: a dataset may size both (the synthetic demo does).
  - data: synthetic
  - callbacks: none
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

task_name: eval
seed: 42
ckpt_path: null
tags: [eval]

# The test protocol. Every list entry is one test pass; metrics.json gets one entry per setting.
eval:
  # Percent of valid sparse points removed (paper Tab. II: [0, 10, 50, 80]); null = data.reduction.
  reduction: null
  # Reference-pose noise levels, [[translation_m, rotation_deg], ...].
  pose_noise: [[0.0, 0.0]]
  # Refinement iterations at test time (paper Tab. V: [0, 3]); null = the model's.
  iters: null
  # Where the refiner runs: torch, torch-bf16 (autocast), or its exported ONNX graph in
  # onnxruntime | openvino | openvino-bf16 | onnxruntime-int8 | openvino-int8 (what deployment
  # changes; GA and the scaffold stay in torch fp32).
  runtime: torch
  # The int8 runtimes (onnxruntime-int8 | openvino-int8: the graph statically quantized, Conv
  # weights per channel, activations uint8) measure their activation ranges on `frames` frames
  # spread over the data's `split` (train: frames the test split never sees; test: the
  # optimistic case) with `method` (minmax | entropy | percentile).
  calibration:
    split: train
    frames: 16
    method: minmax
  # Sparsification / AUSE and calibration of the log-variance head (models that have one).
  uncertainty: true
