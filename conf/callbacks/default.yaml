# Checkpoints (best by the validation metric + last, for `ckpt_path=last`), learning rate,
# progress bar and the image panels of the dashboard.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  # "/" in metric names would create folders, so the file name carries epoch and step only.
  filename: "epoch_{epoch:03d}-step_{step:06d}"
  auto_insert_metric_name: false
  monitor: val/model/imae
  mode: min
  save_top_k: 1
  # last.ckpt comes from `last_checkpoint` below: Lightning's save_last on this callback only
  # refreshes last.ckpt in epochs whose metric improved, which would make `ckpt_path=last`
  # resume from the best epoch instead of the latest.
  save_last: false
  # Saved at the end of the training epoch (after its validation): a resumed run then starts
  # the next epoch instead of re-entering the finished one (exact resume).
  save_on_train_epoch_end: true
  verbose: false
# checkpoints/last.ckpt after every training epoch, whatever the validation metric did.
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  save_last: false
  save_on_train_epoch_end: true
  enable_version_counter: false
  verbose: false
# Global RNG states in every checkpoint: `ckpt_path=last` continues the same shuffle/augmentation.
rng_state:
  _target_: vimd.workflow.callbacks.RNGStateCheckpoint
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
rich_progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
  leave: false
image_logger:
  _target_: vimd.workflow.callbacks.DepthImageLogger
  # Training panels every N optimizer steps (0: never): the first max_images of the batch.
  every_n_steps: 50
  # val/panels once per validation: one row from each of N batches spread over the set (0: none).
  val_batches: 4
  max_images: 4
  # Width of every tile (px); panels carry column titles and colour bars with ranges and units.
  tile_width: 192
  # Shared depth range of all depth panels (m): the model's metric range; the error map's (+-m).
  depth_range: ['${model.eval_min_depth}', '${model.eval_max_depth}']
  error_range: 0.5
  cmap: turbo
  # PNG copies of the panels (null: only the loggers get them).
  save_dir: ${paths.output_dir}/images
