"""A person in the loop: ``python -m torchcoadapt.play play.input=keyboard``.

A pygame window shows the ``env.screen`` x ``env.screen`` screen scaled to ``play.window_px``, the
object and the target. Each frame is one task step::

    raw_t                                    the input device, full deflection 1, y up   (2,)
    u_t = v_max raw_t / |raw_t|              intended command (full speed past the dead zone;
                                             play.full_speed=false: v_max min(|raw_t|, 1) raw_t / |raw_t|)
    x_t = R(gamma_bias) u_t                  the hidden twist; what the machine sees   (1, 1, 2)
    a_t ~ N(R(theta) x_t, Sigma)             the machine's action, the screen velocity (1, 1, 2)
    psi_k += grad_theta log pi(a_t | x_t)    the trial's score sum                      (1, 1, D)
    R_k   += gamma^t r_t                     the trial's discounted return              (1, 1)

A trial (one reach, ``P = N = 1``) ends when the object's centre is within the target or after
``env.max_steps`` steps. After every ``train.trials_per_update`` trials the configured estimator
turns the batch ``psi (1, N, D)``, ``R (1, N)`` into ``g`` and the configured optimiser steps
``theta <- theta + lr g``, exactly as in training; ``play.adapt=false`` logs ``g`` but keeps
``theta`` frozen (the control condition).

A session runs on a person's clock (``train.timeline=person``, conf/play.yaml): with
``play.input=auto`` the human model learns after every trial (``learn_trial``), as training on that
timeline simulates it. The policy's noise is the counter-based noise of training
(:mod:`torchcoadapt.model.noise`, two seed words per trial) and the model draws from the session's
generator, so that a session steered by a model and training on the person's timeline with
``train.population=1`` and the same seed follow the same trajectory (tests/test_timeline.py).
A human model with a person's timing (``human=person``: a reaction time, a ramp, hesitations;
:class:`~torchcoadapt.model.humans.HumanParams`) commands nothing before its reaction, as a
person does; the defaults of conf/play.yaml were chosen for such participants (docs/play.md).

Everything is recorded in ``session.jsonl`` (:mod:`torchcoadapt.records.session`) in the run directory,
with TensorBoard scalars and ``summary.json`` as in training. Keys: Escape ends the session,
``play.overlay_key`` (F1) toggles the experimenter's overlay, F12 saves a screenshot.

The modules: :mod:`.inputs` (where the command comes from), :mod:`.view` (what the window
shows), :mod:`.session` (the step loop, the records, the updates, the summary: :func:`play`, which
tests drive with posted events through ``on_frame``) and :mod:`.cli` (:func:`main`, the thin Hydra
entry point; ``__main__`` runs it).
"""

from torchcoadapt.play.cli import main
from torchcoadapt.play.inputs import (
    AutoInput,
    GamepadInput,
    InputSource,
    KeyboardInput,
    MouseInput,
    PlayError,
    command,
    make_source,
)
from torchcoadapt.play.session import Session, play
from torchcoadapt.play.view import BACKGROUND, OBJECT, OVERLAY, TARGET, TEXT, Frame, Screen, View

__all__ = [
    "BACKGROUND",
    "OBJECT",
    "OVERLAY",
    "TARGET",
    "TEXT",
    "AutoInput",
    "Frame",
    "GamepadInput",
    "InputSource",
    "KeyboardInput",
    "MouseInput",
    "PlayError",
    "Screen",
    "Session",
    "View",
    "command",
    "main",
    "make_source",
    "play",
]
