# python -m torchcoadapt.play --help (the values shown are the composed config's, overrides included)
app_name: torchcoadapt.play
template: |-
  python -m torchcoadapt.play [key=value ...]

  A person steers to targets with a twisted joystick (a pygame window) while the machine adapts
  theta online every train.trials_per_update trials, as in training. Escape ends the session.
  The defaults (estimator, N, learning rate, session length) were chosen on simulated
  participants with a person's timing (docs/play.md); any front end with a person in the loop
  uses them.
  Writes outputs/play/<date>/<time>/ (session.jsonl, summary.json, TensorBoard events);
  python -m torchcoadapt.analyze session=<that dir>/session.jsonl draws it.

  Main keys (current value):
    play.input=${tca.show:${play.input}}   one of keyboard, mouse, gamepad, auto (the human model steers)
    play.adapt=${tca.show:${play.adapt}}  play.trials=${play.trials}  play.step_hz=${play.step_hz} (0: unpaced)
    play.overlay=${tca.show:${play.overlay}}  play.overlay_key=${play.overlay_key}  play.window_px=${play.window_px}
    estimator=${tca.show:${estimator.name}}  train.trials_per_update=${train.trials_per_update}  optim.lr=${optim.lr}  env.bias_deg=${env.bias_deg}
    human=${human.name}   one of ${tca.options:human}
                 (steers with play.input=auto; person: a 240 ms reaction, a ramp, hesitations)
    human.reaction_ms=${human.reaction_ms}  no command for this long after a target appears
    debug=smoke    updates of 4 trials
  Every key: docs/play.md; the whole config: --cfg job.

  Examples:
    python -m torchcoadapt.play play.input=keyboard
    SDL_VIDEODRIVER=dummy python -m torchcoadapt.play play.input=auto play.step_hz=0 play.trials=20
    SDL_VIDEODRIVER=dummy python -m torchcoadapt.play play.input=auto human=person play.step_hz=0

  A bad key or value is refused in one line (exit 2). Hydra's own flags: --hydra-help.
