"""The model: the task, the humans, the machine's policy, its noise, the scores and the estimators.

Plain ``nn.Module``\\ s and functions of tensors; nothing here knows about configs, runs or engines.
"""
