# @package _global_
# The demo run (`make demo`): the embedded synthetic world with the sizing of
# conf/experiment/synthetic.yaml. Same as `python train.py` with no arguments.
defaults:
  - synthetic
  - override /data: synthetic
