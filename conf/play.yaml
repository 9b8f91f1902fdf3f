# python -m torchcoadapt.play: a person steers, the machine adapts online.
# The groups mean what they mean in training (env.bias_deg, policy.*, estimator.*, optim.lr);
# of train only trials_per_update and timeline are used; human steers only with play.input=auto.
# Every key of play is documented in torchcoadapt/config/schema.py (PlayConfig) and docs/play.md.
defaults:
  - play_config
  - env: paper
  - human: ideal
  - policy: rotation
  - estimator: reinforce
  - optim: sgd
  - _self_
  - debug: null  # debug=smoke: updates of 4 trials
  - override hydra/help: play

train:
  trials_per_update: 10
  timeline: person  # a person learns after every trial; the machine after every trials_per_update

play:
  input: keyboard
  adapt: true
  trials: 150
  step_hz: 20.0
  window_px: 700
  overlay: false
  overlay_key: f1

hydra:
  run:
    dir: outputs/play/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: ${tca.hydra_subdir:null,${now:%Y-%m-%d_%H-%M-%S}}
  sweep:
    dir: outputs/play/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
  callbacks:
    run_dir:  # claim and lock the run directory before Hydra writes (torchcoadapt.records.rundir)
      _target_: torchcoadapt.records.rundir.ClaimRunDir
