# Force the CPU (laptops, CI).
defaults:
  - default

accelerator: cpu
devices: 1
