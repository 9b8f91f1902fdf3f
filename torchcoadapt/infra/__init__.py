"""The run infrastructure: typed configs, checkpoints, signal and non-finite guards, logs, sessions."""
