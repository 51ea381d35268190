# Lightning Trainer of `python train.py` = `make demo`: a short run that finishes on a 2-core
# CPU in minutes (2 epochs of 6 batches on the synthetic world, the full test split).
# trainer=cpu|gpu|ddp remove these limits and train for the paper's 25 epochs.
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
max_epochs: 2
# null: all batches; an int or fraction limits each epoch (tests use 1-2 batches).
limit_train_batches: 6
limit_val_batches: 2
limit_test_batches: null
val_check_interval: null
check_val_every_n_epoch: 1
num_sanity_val_steps: 0
log_every_n_steps: 5
gradient_clip_val: null
accumulate_grad_batches: 1
# true: bitwise-reproducible kernels (slower); `ckpt_path=last` resume tests rely on it.
deterministic: false
benchmark: false
fast_dev_run: false
enable_model_summary: true
