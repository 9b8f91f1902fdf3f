# python -m torchcoadapt.serve: an online study; each participant's browser plays the task of play,
# each participant's machine learns on the server with the learning step of train and play.
# The groups mean what they mean in play (env.*, policy.*, estimator.*, optim.*, schedule.blocks,
# experiment=); every key of serve is documented in torchcoadapt/serve/config.py and docs/serve.md.
defaults:
  - serve_config
  - env: paper
  - human: ideal
  - policy: rotation
  - estimator: gpomdp
  - optim: sgd
  - _self_
  - debug: null  # debug=smoke: 3 updates of 4 trials per participant
  - override hydra/help: serve

# The learning defaults are play's (conf/play.yaml: the estimator, its gamma, N, the learning rate),
# chosen on simulated participants with a person's timing (docs/play.md, "Play's defaults"); a
# study's participant is such a person. Hydra cannot compose play.yaml into this file (its schema
# and hydra/help are play's), so they are written again here, and tests/serve/test_cli.py checks
# that they equal play's composed values.
estimator:
  gamma: 0.3

optim:
  lr: 0.12

train:
  trials_per_update: 20
  updates: 20  # serve.trials=null: 20 x 20 = 400 trials per participant, play.trials
  timeline: person  # a person learns after every trial; the machine after every trials_per_update

play:
  input: mouse  # a person's browser (auto: simulated participants send a model's commands)
  adapt: true
  step_hz: 20.0

serve:
  study: study
  host: 127.0.0.1
  port: 8000

hydra:
  run:
    dir: outputs/serve/${serve.study}
  output_subdir: null
  job:
    chdir: false
  callbacks:
    run_dir:  # claim and lock the study's folder before Hydra writes (torchcoadapt.records.rundir)
      _target_: torchcoadapt.records.rundir.ClaimRunDir
