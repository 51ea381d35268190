# Force the CPU (laptops, CI); everything else as conf/trainer/default.yaml.
defaults:
  - default

accelerator: cpu
devices: 1
