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

import time
from pathlib import Path

STARTED = time.perf_counter()
"""When the package was first imported: ``wall_s`` in ``summary.json`` counts from here."""

__version__ = "0.1.0"


def conf_dir() -> Path:
    """The ``conf/`` directory: shipped inside the wheel, or beside the package in a checkout."""
    for candidate in (Path(__file__).parent / "conf", Path(__file__).parent.parent / "conf"):
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError("torchcoadapt's conf/ directory is missing from the installation")
