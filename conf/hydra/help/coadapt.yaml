# python -m torchcoadapt.coadapt --help (the values shown are the composed config's, overrides included)
app_name: torchcoadapt.coadapt
template: |-
  python -m torchcoadapt.coadapt [key=value ...]

  The co-adaptation map: every (machine lr, human rate) cell with map.learners pairs of a learning
  human and the machine, all batched in one population. Writes map.json into a directory of its own,
  outputs/coadapt/${train.timeline}/map_${human.name}/<date>/<time>/ (a map already there is never
  overwritten), and the map's figure coadapt_map_${human.name}*.png into map.figures_dir (debug=smoke:
  into the map's directory). python -m torchcoadapt.coadapt_figures draws the latest full maps again.

  Main keys (current value):
    human=${oc.select:hydra.runtime.choices.human,${human.name}}   adaptive_single (the rate is its B) or pg (the rate is its lr)
    map.machine_lr=${map.machine_lr}
    map.human_rate=${map.human_rate}
    map.learners=${map.learners}  map.divergence_deg=${map.divergence_deg}  map.compensated=${map.compensated}
    map.figures_dir=${map.figures_dir}  (docs/figures redraws the committed figures; '': none)
    train.updates=${train.updates}  train.trials_per_update=${train.trials_per_update}  env.bias_deg=${env.bias_deg}
    debug=smoke    a tiny map (3 updates of 4 trials)
  The whole config: --cfg job; the results: docs/coadaptation.md.

  Examples:
    python -m torchcoadapt.coadapt
    python -m torchcoadapt.coadapt human=pg map.human_rate=[0.01,0.05,0.2] map.learners=4

  A bad key or value is refused in one line (exit 2). Hydra's own flags: --hydra-help.
