# The paper's experiment (section V). Every key is documented in torchcoadapt/config.py and the README.
defaults:
  - base_config
  - env: paper
  - human: ideal
  - policy: rotation
  - estimator: reinforce
  - optim: sgd
  - debug: null
  - _self_
  - experiment: null

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
