"""How the trials of one update are simulated.

:mod:`~torchcoadapt.engines.result` (the :class:`Rollout` result and its one assembly) sits below
every engine; :mod:`~torchcoadapt.engines.generic` (per-step autograd, any human and policy),
:mod:`~torchcoadapt.engines.fused` (fused blocks of steps in torch, eager or compiled) and
:mod:`~torchcoadapt.engines.native` (a C kernel, ``native_src/``) sit above it; the chooser
:func:`torchcoadapt.engines.chooser.rollout` sits on top.
"""
