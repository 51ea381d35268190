# No callbacks (evaluation): no checkpoints are written.
