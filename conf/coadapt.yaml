# The co-adaptation map: machine learning rate x human rate, every cell batched in one population.
# python -m torchcoadapt.coadapt                (single-rate adaptive human: the rate is its B)
# python -m torchcoadapt.coadapt human=pg map.human_rate=[...]   (pg human: the rate is its lr)
# python -m torchcoadapt.coadapt -m hydra/launcher=slurm map.chunks=4 map.chunk=0,1,2,3   (rows as jobs)
# python -m torchcoadapt.coadapt map.gather=<the sweep's directory>                      (one map.json)
defaults:
  - coadapt_config
  - env: paper
  - human: adaptive_single
  - policy: rotation
  - estimator: reinforce
  - optim: sgd
  - _self_
  - debug: null  # debug=smoke: a tiny map
  - override hydra/help: coadapt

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
  figures_dir: outputs/coadapt/figures  # docs/figures redraws the committed ones; debug=smoke: the run's dir
  runs_dir: outputs/coadapt/${train.timeline}

hydra:
  run:  # every map a directory of its own; a map already there is never overwritten
    dir: outputs/coadapt/${train.timeline}/map_${human.name}/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:  # the chunks of a map split into jobs (map.chunks, map.chunk), gathered by map.gather=<dir>
    dir: outputs/coadapt/${train.timeline}/chunks_${human.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  # Hydra's records wait in .hydra/.pending-* until the map is accepted (torchcoadapt.records.rundir)
  output_subdir: ${tca.hydra_subdir:null,${now:%Y-%m-%d_%H-%M-%S},${oc.select:hydra.runtime.output_dir,null}}
  job:
    chdir: false
  callbacks:
    run_dir:  # claim and lock the run directory before Hydra writes
      _target_: torchcoadapt.records.rundir.ClaimRunDir
