# Lightning Trainer: the paper's schedule (25 epochs, every batch). The demo world
# (data=synthetic, the default of `python train.py` = `make demo`) shortens it in its own config.
# trainer=cpu|gpu|ddp pin the accelerator.
# Every key is a Trainer argument; override any of them: `trainer.max_epochs=25`.
_target_: lightning.pytorch.trainer.Trainer

default_root_dir: ${paths.output_dir}
accelerator: auto
# auto | ddp | ddp_spawn | ... (trainer=ddp sets ddp for multi-GPU)
strategy: auto
devices: 1
num_nodes: 1
precision: 32-true
min_epochs: 1
max_epochs: 25
# Optimizer steps cap (-1: none); with max_epochs/max_time whichever comes first ends training
# (equal-step comparisons of the accuracy benchmark use it).
max_steps: -1
# Wall-clock cap "DD:HH:MM:SS" (null: none); training stops there and keeps its checkpoints.
max_time: null
# null: all batches; an int or fraction limits each epoch (tests use 1-2 batches).
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
val_check_interval: null
check_val_every_n_epoch: 1
num_sanity_val_steps: 2
log_every_n_steps: 50
gradient_clip_val: null
accumulate_grad_batches: 1
# true: bitwise-reproducible kernels (slower); `ckpt_path=last` resume tests rely on it.
deterministic: false
benchmark: false
fast_dev_run: false
enable_model_summary: true
# Checkpoints are written to <path>.tmp in their own folder, synced and renamed over <path>
# (a crash or a full disk keeps the previous last.ckpt, on any filesystem), with a checksum of
# the weights that every load verifies.
plugins:
  - _target_: vimd.workflow.runs.checkpoint_files.AtomicCheckpointIO
