# python -m torchcoadapt.train --help (the values shown are the composed config's, overrides included)
app_name: torchcoadapt.train
template: |-
  python -m torchcoadapt.train [key=value ...]

  Train the machine: P learners at once learn, by episodic REINFORCE with the optimal baseline,
  the rotation theta that undoes the joystick's twist (optimum: -env.bias_deg). Writes a run
  directory outputs/<date>/<time>/ (summary.json, TensorBoard events, checkpoint.pt, .hydra/).

  Groups (group=option):
    human=${human.name}        one of ${tca.options:human}
    estimator=${tca.show:${estimator.name}}  one of ${tca.options:estimator}
    experiment=...     one of ${tca.options:experiment}
    debug=smoke        a tiny run (3 updates, 4 trials, 2 learners)

  Main keys (current value):
    seed=${seed}  device=${device}  dtype=${tca.show:${dtype}}
    env.bias_deg=${env.bias_deg}  policy.theta0_deg=${policy.theta0_deg}  policy.sigma=${policy.sigma}
    estimator.gamma=${estimator.gamma}  estimator.baseline=${tca.show:${estimator.baseline}}  optim.lr=${optim.lr}
    train.updates=${train.updates}  train.trials_per_update=${train.trials_per_update}  train.population=${train.population}
    train.engine=${tca.show:${train.engine}}  log.tensorboard=${tca.show:${log.tensorboard}}  resume=<run dir>
  Every key, with its meaning: README.md (Configuration); the whole config: --cfg job.

  Examples:
    python -m torchcoadapt.train human=ideal
    python -m torchcoadapt.train estimator=gpomdp optim.lr=0.05 seed=1
    python -m torchcoadapt.train -m seed=0,1,2,3 train.population=1     # a sweep

  A bad key or value is refused in one line (exit 2). Hydra's own flags: --hydra-help.
