"""Simulated participants (the project's humans as HTTP clients) reach training's θ.

A study's participant ``i`` is seeded ``seed + i``; its simulated human plays each issued trial at
the page's controls and learns after every trial. ``train.timeline=person`` with one pair and the
same seed simulates the same trials: the server draws from its generator in training's order
(start and target, the human's noise seeds, the policy's noise seeds, trial by trial) and a trial
that starts inside its target is issued too, as training simulates it.

Not bit for bit: the server steps the task on Python floats and scores a trial's steps in one
autograd call; training's kernel sums per step in C with the C library's log/sin/cos. Those differ
in the last bits, hence the tolerance 1e-9 deg, as play's own test against training
(tests/test_timeline.py).
"""

from __future__ import annotations

import os

import pytest

from torchcoadapt.config.schema import to_config
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.learning.step import learning_step
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.serve.sim import SimParticipant

from .conftest import client_of, join, play_all, study_cfg

N, U = 5, 4


def _trained(cfg, seed: int) -> tuple[list[float], list[float]]:
    """theta and the human's compensation after each update: training's person's clock, one pair."""
    train_cfg = to_config(cfg)
    learners = make_learners(train_cfg, population=1, seed=seed)
    thetas, humans = [], []
    for _ in range(U):
        learning_step(learners)
        thetas.append(float(machine_angle_deg(learners.policy)[0]))
        humans.append(float(learners.human.compensation_deg[0]))
    return thetas, humans


@pytest.mark.parametrize(
    "human",
    ["human=ideal", "human=adaptive", "human=noisy", "human=pg", "human=person"],
)
def test_simulated_participants_reach_trainings_theta(make_study, human) -> None:
    over = (human, "play.input=auto", f"train.trials_per_update={N}", f"serve.trials={N * U}", "seed=3")
    study = make_study(*over, "train.engine=generic")
    cfg = study.cfg
    assert cfg.train.timeline == "person"
    for i in range(2):  # participant i is seeded seed + i
        client = client_of(study)
        join(client, f"p{i}")
        sim = SimParticipant(cfg)
        thetas, humans = [], []
        st = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
        while st["next"] is not None:
            st_before = st
            st = play_all(client, sim, limit=N)
            assert st["trial"] == st_before["trial"] + N
            thetas.append(study.learner(f"p{i}").theta_deg)
            humans.append(sim.compensation_deg)
        want_theta, want_human = _trained(study_cfg(*over, "train.engine=generic"), cfg.seed + i)
        assert thetas == pytest.approx(want_theta, abs=1e-9)
        assert humans == pytest.approx(want_human, abs=1e-9)
        assert abs(want_theta[-1] - cfg.policy.theta0_deg) > 1e-3  # the machine did move
    if human == "human=adaptive":
        assert abs(humans[-1]) > 0.5  # the model learnt trial by trial
    if human == "human=person":  # a person's timing: a reaction with no command, some hesitations
        rows = [t for i in range(2) for t in study.store.trials_of(f"p{i}") if t.steps > 5]
        assert rows and all(r.raw[:5] == [[0.0, 0.0]] * 5 for r in rows)
        assert 1 <= sum(r.issued["human_pause_at"] >= 0 for r in rows) < len(rows)


def test_the_native_kernels_training_agrees_too(make_study) -> None:
    """Training's default engine on a person's clock (the C kernel) gives the same θ."""
    over = (
        "human=adaptive",
        "play.input=auto",
        f"train.trials_per_update={N}",
        f"serve.trials={N * U}",
        "seed=5",
    )
    study = make_study(*over)
    client = client_of(study)
    join(client, "a")
    sim = SimParticipant(study.cfg)
    play_all(client, sim)
    want, _ = _trained(study_cfg(*over), study.cfg.seed)
    assert study.learner("a").theta_deg == pytest.approx(want[-1], abs=1e-9)


def test_train_itself_on_the_person_timeline(make_study, tmp_path) -> None:
    """The same, against ``torchcoadapt.train.train`` (what ``python -m torchcoadapt.train
    train.timeline=person train.population=1`` runs): the θ each update's trials met, and after."""
    from hydra import compose, initialize_config_dir

    from torchcoadapt import conf_dir
    from torchcoadapt.train import train

    from .conftest import ROOT  # noqa: F401

    same = (
        "human=adaptive",
        f"train.trials_per_update={N}",
        "seed=7",
        "estimator=gpomdp",
        "estimator.gamma=0.3",
        "optim.lr=0.12",
    )  # serve's learning defaults, given to train
    study = make_study(*same, "play.input=auto", f"serve.trials={N * U}")
    client = client_of(study)
    join(client, "t")
    sim = SimParticipant(study.cfg)
    thetas = []
    for _ in range(U):
        play_all(client, sim, limit=N)
        thetas.append(study.learner("t").theta_deg)
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        tcfg = compose(
            config_name="config",
            overrides=[
                "log.tensorboard=false", "log.progress=false", *same, "train.timeline=person",
                "train.population=1", f"train.updates={U}",
            ],
        )  # fmt: skip
    trained = train(to_config(tcfg), tmp_path / "train")
    # train's curve is theta as each update's trials met it; theta_deg_after, after the last step
    met = [study.cfg.policy.theta0_deg, *thetas[:-1]]
    assert met == pytest.approx(trained["curves"]["theta_deg_mean"], abs=1e-9)
    assert thetas[-1] == pytest.approx(trained["theta_deg_after"], abs=1e-9)


@pytest.mark.parametrize("human", ["adaptive", "person"])
def test_the_learning_step_elsewhere_is_the_same(make_study, tmp_path, human) -> None:
    """``serve.learn_on=process`` (the learner process) and ``thread`` run the same step as the
    event loop: the same θ, the same stored learner states byte for byte, and the process's
    updates did run in another process."""
    over = (f"human={human}", "play.input=auto", f"train.trials_per_update={N}", f"serve.trials={N * U}")
    thetas, states = {}, {}
    for where in ("loop", "thread", "process"):
        study = make_study(*over, f"serve.learn_on={where}", folder=tmp_path / where)
        assert study.cfg.serve.learn_on == where
        client = client_of(study)
        join(client, "a")
        play_all(client, SimParticipant(study.cfg))
        thetas[where] = study.learner("a").theta_deg
        states[where] = study.store.last_update("a").state
        if where == "process":
            assert study.process is not None and study.process.jobs == U
            assert study.process.pid_of(0) not in (None, os.getpid())  # participant a is number 0
        else:
            assert study.process is None
    assert thetas["loop"] == thetas["thread"] == thetas["process"]
    assert states["loop"] == states["thread"] == states["process"]
    assert abs(thetas["loop"] - study.cfg.policy.theta0_deg) > 1e-3  # the machine did move
