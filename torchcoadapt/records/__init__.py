"""The files a run leaves: the run directory's claim, play's session format, atomic writes.

Light on purpose (no torch): the run's writer process imports :mod:`~torchcoadapt.records.durable`.
"""
