# vimd.models.schedules.WarmupCosineLR, stepped per optimiser step: decays from optim.lr to
# final_lr_ratio x optim.lr over trainer.max_steps (which must then be set).
_target_: vimd.models.schedules.WarmupCosineLR
_partial_: true
total_steps: ${trainer.max_steps}
warmup_steps: 0
final_lr_ratio: 0.05
