# The co-adaptation map: machine learning rate x human rate, every cell batched in one population.
# python -m torchcoadapt.coadapt                (single-rate adaptive human: the rate is its B)
# python -m torchcoadapt.coadapt human=pg map.human_rate=[...]   (pg human: the rate is its lr)
defaults:
  - coadapt_config
  - env: paper
  - human: adaptive_single
  - policy: rotation
  - estimator: reinforce
  - optim: sgd
  - _self_

train:
  timeline: batch  # train.timeline=person: the human learns after every trial (a person's clock)
  updates: 300
  trials_per_update: 20
map:
  machine_lr: [0.01, 0.03, 0.1, 0.3, 0.6, 0.9, 1.2]
  human_rate: [0.01, 0.03, 0.1, 0.3, 0.6, 1.2, 1.8]
  learners: 8
  divergence_deg: 45.0
  compensated: 0.9
  gain_trials: 16384
  figures_dir: ""  # none; map.figures_dir=docs/figures writes the figure there
  runs_dir: outputs/coadapt/${train.timeline}

hydra:
  run:
    dir: outputs/coadapt/${train.timeline}/map_${human.name}
  job:
    chdir: false
