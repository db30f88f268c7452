# No callbacks at all (no checkpoints, default progress bar).
