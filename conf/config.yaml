# The paper's experiment (section V). Every key is documented in torchcoadapt/config/schema.py and the README.
defaults:
  - base_config
  - env: paper
  - human: ideal
  - policy: rotation
  - estimator: reinforce
  - optim: sgd
  - _self_
  - experiment: null
  - debug: null  # after the experiment, so that debug=smoke shrinks an experiment too
  - override hydra/help: train

hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}}
  output_subdir: ${tca.hydra_subdir:${oc.select:resume,null},${now:%Y-%m-%d_%H-%M-%S},${oc.select:hydra.runtime.output_dir,null}}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        # A sweep's job directories are named by what they compute, not by how far it goes: the keys
        # a resume may change (torchcoadapt.run.checkpoint.RESUMABLE_KEYS) are left out, so that
        # `-m resume=auto ... train.updates=<more>` continues each job in its own directory.
        exclude_keys: [resume, train.updates, train.checkpoint_every, log.progress]
  callbacks:
    run_dir:  # claim and lock the run directory before Hydra writes (torchcoadapt.records.rundir)
      _target_: torchcoadapt.records.rundir.ClaimRunDir
