"""The run infrastructure: the run's lifetime, per-update metrics, checkpoints, logs, the writer
process, signal and non-finite guards."""
