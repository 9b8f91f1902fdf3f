"""torchcoadapt: human-machine co-adaptation with policy gradients, in PyTorch.

A person steers an object to targets on a 70 x 70 screen with a joystick whose axes are
twisted by ``env.bias_deg``. The machine sits between the joystick and the screen and learns,
by episodic REINFORCE with the optimal baseline, the rotation ``theta`` that undoes the twist.

Shape vocabulary, used in every comment and assertion of the package:

- ``P``: independent learners (a population: seeds, sweep cells), always the leading dim;
- ``N``: trials (reaches) per learner and update;
- ``T``: steps of a trial;
- ``D``: parameter elements per learner (1 for the rotation policy: ``theta``);
- ``2``: screen (or joystick) x and y.

Angles are radians inside the code and degrees in configs, logs and ``summary.json``.
"""

import importlib
import time
from pathlib import Path
from typing import Any

STARTED = time.perf_counter()
"""When the package was first imported: ``wall_s`` in ``summary.json`` counts from here."""

__version__ = "0.1.0"

# A program (python -m torchcoadapt.<app>) ends in one line whatever stops it, Ctrl-C during
# ``import torch`` included (torchcoadapt.records.entry; light: no torch).
from torchcoadapt.records import entry as _entry  # noqa: E402

if _entry.is_program():
    _entry.install_hook()


def conf_dir() -> Path:
    """The ``conf/`` directory: shipped inside the wheel, or beside the package in a checkout."""
    for candidate in (Path(__file__).parent / "conf", Path(__file__).parent.parent / "conf"):
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError("torchcoadapt's conf/ directory is missing from the installation")


# The public API: the names a researcher uses, stable across internal moves. Loaded on first use
# (PEP 562), so that ``import torchcoadapt`` stays light: the run's writer process imports the
# package without torch.
_EXPORTS = {
    # the model
    "ReachTask": "torchcoadapt.model.task",
    "TaskParams": "torchcoadapt.model.task",
    "distortion_matrix": "torchcoadapt.model.distortion",
    "rotation_matrix": "torchcoadapt.model.distortion",
    "linear_optimum": "torchcoadapt.model.distortion",
    "direction_error_deg": "torchcoadapt.model.distortion",
    "RotationPolicy": "torchcoadapt.model.policy",
    "LinearPolicy": "torchcoadapt.model.policy",
    "Human": "torchcoadapt.model.humans",
    "IdealHuman": "torchcoadapt.model.humans",
    "Outcome": "torchcoadapt.model.humans",
    "NoisyHuman": "torchcoadapt.model.human_models",
    "AdaptiveHuman": "torchcoadapt.model.human_models",
    "PGHuman": "torchcoadapt.model.human_models",
    "ReplayHuman": "torchcoadapt.model.replay",
    "reinforce": "torchcoadapt.model.estimators",
    "gpomdp": "torchcoadapt.model.estimators",
    "enac": "torchcoadapt.model.estimators",
    "Estimate": "torchcoadapt.model.estimators",
    # the learning step and what it trains
    "learning_step": "torchcoadapt.learning.step",
    "Learners": "torchcoadapt.learning.step",
    "make_learners": "torchcoadapt.learning.factory",
    # the configuration
    "Config": "torchcoadapt.config.schema",
    "compose": "torchcoadapt.config.compose",
    # a whole run
    "rollout": "torchcoadapt.engines.chooser",
}
__all__ = [*_EXPORTS, "train", "conf_dir"]


def __getattr__(name: str) -> Any:
    if name == "train":  # the training module is callable: torchcoadapt.train(cfg) -> summary
        return importlib.import_module("torchcoadapt.train")
    if name in _EXPORTS:
        value = getattr(
            importlib.import_module(_EXPORTS[name]), "compose_training" if name == "compose" else name
        )
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcoadapt' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
