# StepLR stepped per epoch (the paper's recipe: halve every 8 epochs).
_target_: torch.optim.lr_scheduler.StepLR
_partial_: true
step_size: 8
gamma: 0.5
