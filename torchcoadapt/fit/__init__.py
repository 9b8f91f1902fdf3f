"""Fit a person: ``python -m torchcoadapt.fit session=<session.jsonl>``.

Identifies the recorded person's learning rule (one- and two-rate state-space models with state
and execution noise, maximum likelihood through a batched Kalman filter in torch), its
uncertainty (Wald intervals, a parametric bootstrap through the project's simulator) and the
model the evidence prefers, then recommends the machine learning rate that co-adapts best with
that person. See docs/fit.md.
"""
