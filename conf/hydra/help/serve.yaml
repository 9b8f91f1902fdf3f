# python -m torchcoadapt.serve --help (the values shown are the composed config's, overrides included)
app_name: torchcoadapt.serve
template: |-
  python -m torchcoadapt.serve [key=value ...]
  python -m torchcoadapt.serve export dir=outputs/serve/<study> [out=<folder>] [database=<url>]

  An online study: each participant plays the task of play in a browser (pointer lock, a fixed step
  rate) while their own machine adapts theta on the server every train.trials_per_update trials,
  with the learning step of train and play. Prints the participant URL and the operator URL (with
  its token). Everything goes to outputs/serve/<serve.study>/ (study.sqlite, TensorBoard events per
  participant); export writes each participant's session.jsonl in play's format.

  Main keys (current value):
    serve.study=${serve.study}  serve.host=${serve.host}  serve.port=${serve.port} (0: any free port)
    serve.trials=${tca.show:${serve.trials}} (null: train.updates x train.trials_per_update)
    serve.max_participants=${serve.max_participants}  serve.database=${serve.database} (empty: SQLite)
    serve.completion_code=${serve.completion_code}  serve.completion_url=${serve.completion_url}
    train.trials_per_update=${train.trials_per_update}  env.bias_deg=${env.bias_deg}  optim.lr=${optim.lr}
    play.input=${tca.show:${play.input}} (mouse, or auto for simulated participants)  play.step_hz=${play.step_hz}
    debug=smoke    3 updates of 4 trials per participant
  Every key: docs/serve.md; the whole config: --cfg job.

  Examples:
    python -m torchcoadapt.serve serve.study=pilot
    python -m torchcoadapt.serve serve.study=pilot serve.completion_url='https://app.prolific.com/submissions/complete?cc={code}'
    python -m torchcoadapt.serve export dir=outputs/serve/pilot

  A bad key or value is refused in one line (exit 2). Hydra's own flags: --hydra-help.
