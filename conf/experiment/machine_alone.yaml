# @package _global_
# The machine learns alone: the paper's run (ideal human, lr 0.1, 100 trials per update).
# python -m torchcoadapt.train experiment=machine_alone
defaults:
  - override /human: ideal

train:
  timeline: batch  # the ideal human does not learn: the clock changes only the order of the draws
  updates: 100
  trials_per_update: 100
  population: 32
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/machine_alone/${now:%Y-%m-%d}/${now:%H-%M-%S}}
