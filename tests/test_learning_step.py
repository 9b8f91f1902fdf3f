"""The one learning step under every app: each app runs each estimator, with and without
until-converged; every engine gives G(PO)MDP the same per-step sums; the engine that ran is recorded."""

from __future__ import annotations

import json
import logging
import math

import pytest
import torch
from conftest import compose_config
from hydra import compose, initialize_config_dir

from torchcoadapt import conf_dir
from torchcoadapt.bench import torch_updater
from torchcoadapt.coadapt import run_map
from torchcoadapt.config.schema import CoadaptConfig, to_config
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.engines.native import available as native_available
from torchcoadapt.learning import estimate, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.estimators import gpomdp, reinforce
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams
from torchcoadapt.studies.curves import learning_curves
from torchcoadapt.train import train

ESTIMATORS = ("reinforce", "gpomdp", "enac")
CONVERGED = ("estimator.until_converged=true", "estimator.max_trials=16")  # chunks of 4, at most 4


def _overrides(name: str, until: bool) -> list[str]:
    return ["debug=smoke", f"estimator={name}", "env.max_steps=30", *(CONVERGED if until else ())]


def _moved(theta: torch.Tensor) -> bool:
    return bool(torch.isfinite(theta).all()) and bool((theta != 0).all())


APPS = ("train", "curves", "coadapt", "play", "peers", "bench")


@pytest.mark.parametrize("until", [False, True], ids=["fixed", "until_converged"])
@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("app", APPS)
def test_every_app_runs_every_estimator(app: str, name: str, until: bool, tmp_path, one_thread) -> None:
    """A few updates of each app through the shared learning step: theta moves, stays finite, and
    until-converged uses at least two chunks of trials per learner."""
    overrides = _overrides(name, until)
    cfg = to_config(compose_config([*overrides, "log.tensorboard=false", "log.figure_every=0"]))
    N = cfg.train.trials_per_update
    if app == "train":
        summary = train(cfg, tmp_path)
        assert (
            summary["updates"] == cfg.train.updates and summary["engine"] == "native"
        ) or not native_available()
        assert all(math.isfinite(t) and t != 0 for t in summary["theta_deg_per_learner"])
        per_learner = summary["trials"] / cfg.train.population / cfg.train.updates
        assert per_learner >= (2 * N if until else N) and (until or per_learner == N)
    elif app == "curves":
        curves = learning_curves(cfg)
        assert _moved(curves.theta_deg[-1])
        assert bool((curves.trials >= (2 * N if until else N)).all())
    elif app == "coadapt":
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            composed = compose(
                config_name="coadapt",
                overrides=[
                    "debug=smoke",
                    f"estimator={name}",
                    "env.max_steps=30",
                    "map.machine_lr=[0.1]",
                    "map.human_rate=[0.1]",
                    "map.learners=2",
                    "map.gain_trials=64",
                    "map.figures_dir=",
                    *(CONVERGED if until else ()),
                ],
            )
        out = run_map(to_config(composed, CoadaptConfig))  # type: ignore[arg-type]
        assert math.isfinite(out["curves"]["machine_deg"][-1][0][0])
        assert out["curves"]["machine_deg"][-1][0][0] != 0
    elif app == "play":
        pytest.importorskip("pygame")
        from session_files import play_cfg

        from torchcoadapt.play import play

        extra = ["estimator.max_trials=4"] if until else []
        summary = play(
            play_cfg(
                "play.input=auto",
                f"estimator={name}",
                *(["estimator.until_converged=true"] if until else []),
                *extra,
            ),
            tmp_path,
        )
        # 4 trials, 2 per chunk: two updates, or one of two chunks when until converged
        assert summary["updates"] == (1 if until else 2)
        assert math.isfinite(summary["theta_deg"]) and summary["theta_deg"] != 0
    elif app == "peers":
        from torchcoadapt import peers

        ev = peers.Evaluator.draw(cfg, K=16, observe_positions=False)
        result = peers.run_reinforce(cfg, seed=0, cap=400, tol=0.0, ev=ev)
        assert result.env_steps >= 400 and math.isfinite(result.final_error_deg)
    else:  # bench: the benchmark times the package's step for every estimator
        update = torch_updater(2, 4, "float64", "native", "cpu", estimator=name)
        update.learners.cfg.estimator.until_converged = until
        update.learners.cfg.estimator.max_trials = 16
        assert update() > 0 and _moved(update.policy.theta.detach())


ENGINES = ("generic", "eager", "compiled", "native")


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
@pytest.mark.parametrize("dtype", [torch.float64])
def test_every_engine_keeps_the_generic_loops_step_sums(dtype: torch.dtype) -> None:
    """G(PO)MDP's per-step sums (and so its estimate) from every engine agree with the generic
    per-step autograd loop to 1e-10 of each field's scale, on trials that end at different steps."""
    out = {}
    for engine in ENGINES:
        if engine == "native" and not native_available():
            continue
        task = ReachTask(TaskParams(screen=20.0, max_steps=40)).to(dtype=dtype)
        policy = RotationPolicy(theta0_deg=-4.0, population=3).to(dtype=dtype)
        out[engine] = rollout(
            task,
            IdealHuman(3),
            policy,
            24,
            0.6,
            torch.Generator().manual_seed(3),
            step_sums=True,
            engine=engine,
        )
        assert out[engine].engine == engine
    ref = out["generic"]
    assert ref.step_sums is not None and ref.steps.unique().numel() > 1
    for engine, batch in out.items():
        assert batch.step_sums is not None
        for field in ("rho", "c_rho", "c2_rho", "c2", "c"):
            got, want = getattr(batch.step_sums, field), getattr(ref.step_sums, field)
            scale = float(want.abs().max())
            assert float((got - want).abs().max()) <= 1e-10 * scale, (engine, field)
        for kind in ("optimal", "mean", "none"):
            torch.testing.assert_close(
                gpomdp(batch.step_sums, kind).grad, gpomdp(ref.step_sums, kind).grad, rtol=1e-10, atol=1e-12
            )


def test_enac_steps_along_the_natural_gradient_at_the_vanilla_scale() -> None:
    """eNAC's step is (tr F / D) w; with D = 1 it is within a few standard errors of REINFORCE's g."""
    cfg = to_config(compose_config(["estimator=enac", "train.trials_per_update=4096", "train.population=1"]))
    learners = make_learners(cfg)
    batch = learners.simulate()
    est = estimate(cfg.estimator, batch)
    fisher = batch.psi.square().sum(-1).mean(1, keepdim=True)  # (P, 1): tr F / D for D = 1
    torch.testing.assert_close(est.direction, fisher * est.grad)
    vanilla = reinforce(batch.psi, batch.ret).grad  # (1, 1)
    terms = batch.psi[0, :, 0] * (batch.ret[0] - batch.ret[0].mean())  # per-trial terms of g
    se = float(terms.std()) / math.sqrt(terms.numel())
    assert abs(float(est.direction[0, 0] - vanilla[0, 0])) < 4 * se  # 4 standard errors


def test_a_run_records_its_engine_and_says_why_it_fell_back(tmp_path, caplog) -> None:
    """summary.json names the engine; a human the fast engines do not write out runs generic, and
    the run says so once."""
    cfg = to_config(
        compose_config(["debug=smoke", "human=adaptive", "log.tensorboard=false", "log.figure_every=0"])
    )
    with caplog.at_level(logging.WARNING, logger="torchcoadapt.engines"):
        summary = train(cfg, tmp_path)
    assert summary["engine"] == "generic" and summary["engines"] == {"generic": cfg.train.updates}
    assert json.loads((tmp_path / "summary.json").read_text())["engine"] == "generic"
    assert any("runs on the generic engine" in r.getMessage() for r in caplog.records)


def test_a_person_plays_the_chunks_of_an_until_converged_update() -> None:
    """Given trials one chunk at a time, the step waits (None) until the rule is met, then steps."""
    cfg = to_config(
        compose_config(
            ["debug=smoke", "estimator.until_converged=true", "estimator.max_trials=12", "estimator.tol=0"]
        )
    )
    learners = make_learners(cfg)
    before = learners.policy.theta.detach().clone()
    results = [learning_step(learners, trials=learners.simulate()) for _ in range(3)]
    assert results[:2] == [None, None]  # tol 0: every chunk up to the cap of 12 / 4 = 3
    assert results[2] is not None and bool((results[2].trials == 12).all())
    assert bool((learners.policy.theta.detach() != before).all())
