# python -m torchcoadapt.play: a person steers, the machine adapts online.
# The groups mean what they mean in training (env.bias_deg, policy.*, estimator.*, optim.lr);
# of train only trials_per_update and timeline are used; human steers only with play.input=auto.
# Every key of play is documented in torchcoadapt/config/schema.py (PlayConfig) and docs/play.md.
# The learning defaults below (estimator, its gamma, N, the learning rate, the session's length)
# were chosen on 100 simulated participants with a person's timing (human=person) playing this
# session: docs/play.md, "Play's defaults", reproduced by python benchmarks/participants.py.
# Every front end that puts a person in the loop takes them from here.
defaults:
  - play_config
  - env: paper
  - human: ideal
  - policy: rotation
  - estimator: gpomdp
  - optim: sgd
  - _self_
  - debug: null  # debug=smoke: updates of 4 trials
  - override hydra/help: play

estimator:
  gamma: 0.3  # the first steps after the reaction carry the signal (docs/play.md)

optim:
  lr: 0.12

train:
  trials_per_update: 20
  timeline: person  # a person learns after every trial; the machine after every trials_per_update

play:
  input: keyboard
  adapt: true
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
