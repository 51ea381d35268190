# The default callbacks and an exponential moving average of the weights
# (lightning.pytorch.callbacks.EMAWeightAveraging): `python train.py callbacks=ema`.
# Validation, the checkpoints' state_dict (what eval.py, vimd-infer and the exporters load)
# and the model after training are the averaged weights; each checkpoint also keeps the raw
# ones (current_model_state), so `ckpt_path=last` resumes both exactly. An average over the
# last part of the trajectory lands in a flatter region of the loss than its last iterate,
# which is what usually carries over to data a network did not train on (SWA / SWAD).
# Measured on the accuracy benchmark's recipe (two seeds): 3 it iMAE +1.9 / 0.0 / +3.8 %
# (large / ood_prior / ood_noise) against the last iterate: under the cosine schedule the
# average of steps 400-1000 is pulled back by weights not yet as good as the last ones
# (docs/notes/accuracy_benchmark_2026-12-24.md, section 6). An option, off by default.
defaults:
  - default
  - _self_

weight_averaging:
  _target_: lightning.pytorch.callbacks.EMAWeightAveraging
  # Weight of the average per step: 0.998 spans ~500 steps, the second half of the accuracy
  # benchmark's 1,000-step recipe.
  decay: 0.998
  # Steps before it the average waits (the first update copies the weights): the early, fast
  # part of training is not averaged in.
  update_starting_at_step: 400
