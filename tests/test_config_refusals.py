"""A choice key given a value it does not allow is refused in one line that lists what it allows
and the closest of them; a key only another policy reads is refused, not ignored."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any

import pytest

from torchcoadapt import bench, train
from torchcoadapt.config.compose import compose_training
from torchcoadapt.config.schedule import schedule_of
from torchcoadapt.config.schema import ConfigError, PolicyName
from torchcoadapt.play import cli as play


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str]]:
    """``cli(module, *args)``: ``module.main()`` as ``python -m <module> <args>`` runs it, in this
    process: (exit status, stdout + stderr)."""

    def run(module: Any, *args: str) -> tuple[int, str]:
        saved_argv, root = sys.argv, logging.getLogger()
        saved = (root.handlers[:], root.level)
        sys.argv = [module.__name__, *args]
        code: Any = 0
        try:
            module.main()
        except SystemExit as err:
            code = err.code
        finally:
            sys.argv = saved_argv
            for handler in root.handlers:  # Hydra configured logging for its run: put it back
                if handler not in saved[0]:
                    handler.close()
            root.handlers[:] = saved[0]
            root.setLevel(saved[1])
        out = capsys.readouterr()
        return code, out.out + out.err

    return run


ENGINES = "eager, compiled, native, generic"

TYPOS = {  # app, arguments, the refusal
    "engine": (
        train,
        ["train.engine=natve"],
        f"train.engine must be one of {ENGINES} (did you mean native?)",
    ),
    "timeline": (train, ["train.timeline=persn"], "must be one of batch, person (did you mean person?)"),
    "estimator": (train, ["estimator.name=gpomdb"], "one of reinforce, gpomdp, enac (did you mean gpomdp?)"),
    "estimator group": (
        train,
        ["estimator=reinfrce"],
        "one of enac, gpomdp, reinforce (did you mean reinforce?)",
    ),
    "baseline": (train, ["estimator.baseline=optimul"], "one of optimal, mean, none (did you mean optimal?)"),
    "dtype": (train, ["dtype=float46"], "dtype must be one of float64, float32 (did you mean float64?)"),
    "policy": (train, ["policy.name=rotaton"], "one of rotation, linear (did you mean rotation?)"),
    "gain": (train, ["policy=linear", "policy.gain=fre"], "one of fixed, free (did you mean free?)"),
    "human group": (train, ["human=idael"], "(did you mean ideal?)"),
    "human name": (
        train,
        ["human.name=idael"],
        "human.name must be one of ideal, noisy, adaptive, pg, replay",
    ),
    "trial mapping": (
        train,
        ["human=adaptive", "human.trial_mapping=sequental"],
        "human.trial_mapping must be one of mean, sequential (did you mean sequential?)",
    ),
    "distortion": (
        train,
        ["env.distortion=rotaton"],
        "env.distortion must be one of rotation, gain, mirror, shear, matrix (did you mean rotation?)",
    ),
    "device": (train, ["device=cpuu"], "(did you mean cpu?)"),
    "play input": (play, ["play.input=mous"], "one of keyboard, mouse, gamepad, auto (did you mean mouse?)"),
    "argparse choices": (bench, ["--engines", "natve"], "invalid choice: 'natve' (choose from"),
}


@pytest.mark.parametrize("case", list(TYPOS))
def test_a_choice_typo_is_refused_with_the_allowed_values_and_the_closest(
    cli: Callable[..., tuple[int, str]], case: str
) -> None:
    app, args, want = TYPOS[case]
    code, text = cli(app, *args)
    errors = [line for line in text.splitlines() if line.startswith("error: ")]
    assert code == 2, text
    assert len(errors) == 1 and want in errors[0], text
    assert "did you mean" in errors[0] and "Traceback" not in text


def test_a_value_close_to_no_choice_gets_the_list_alone(cli: Callable[..., tuple[int, str]]) -> None:
    code, text = cli(train, "train.engine=xyzzy")
    assert code == 2
    assert f"error: train.engine='xyzzy' is not allowed: train.engine must be one of {ENGINES}\n" in text


def test_a_drift_kind_typo_gets_the_closest_kind() -> None:
    cfg = compose_training(
        ["+schedule.blocks=[{updates: 2, drift: {kind: sinusiod, amplitude: 5, period: 4}}]"]
    )
    with pytest.raises(ConfigError) as refused:
        schedule_of(cfg)
    assert str(refused.value) == (
        "schedule.blocks[0].drift.kind='sinusiod' is not allowed: schedule.blocks[0].drift.kind must be one "
        "of ramp, sinusoid, walk (did you mean sinusoid?)"
    )


@pytest.mark.parametrize(
    ("args", "want"),
    [
        (
            ["policy.m0=[1,0,0,1]"],
            "error: policy.m0=[1.0, 0.0, 0.0, 1.0] is not allowed with policy=rotation: only the linear "
            "policy (policy=linear) reads policy.m0; the rotation policy starts at policy.theta0_deg",
        ),
        (
            ["policy.gain=free"],
            "error: policy.gain=free is not allowed with policy=rotation: only the linear policy "
            "(policy=linear) reads policy.gain",
        ),
    ],
    ids=["m0", "gain"],
)
def test_a_linear_policy_key_is_refused_with_the_rotation_policy(
    cli: Callable[..., tuple[int, str]], args: list[str], want: str
) -> None:
    code, text = cli(train, *args)
    assert code == 2 and want in text, text


def test_the_linear_policy_takes_its_own_keys_and_the_rotation_policy_its_defaults() -> None:
    linear = compose_training(["policy=linear", "policy.m0=[0.9,0.1,-0.1,0.9]", "policy.gain=free"])
    assert linear.policy.name == PolicyName.linear and linear.policy.m0 == [0.9, 0.1, -0.1, 0.9]
    rotation = compose_training(["policy.theta0_deg=5"])
    assert rotation.policy.m0 is None and rotation.policy.theta0_deg == 5
