"""A person's clock (train.timeline=person): the kernel against the one-trial loop, play against
training, the two-rate human's per-trial recursion and fixed point, exact resume."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import pytest
import torch
from cli_runs import FAST, checkpoint_update, start_cli, wait_for_checkpoint
from conftest import compose_config
from omegaconf import DictConfig
from session_files import play_cfg

from torchcoadapt.config.schema import to_config
from torchcoadapt.engines import native
from torchcoadapt.engines.timeline import person_rollout
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.human_models import AdaptiveHuman, NoisyHuman, PGHuman
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams
from torchcoadapt.play import play
from torchcoadapt.run import checkpoint as ck
from torchcoadapt.run.metrics import circular_mean_deg
from torchcoadapt.studies.theory import (
    boundary_machine_lr,
    fixed_point,
    loop_states,
    person_block,
    person_boundary_machine_lr,
    person_fixed_point,
)
from torchcoadapt.train import train

needs_kernel = pytest.mark.skipif(not native.available(), reason="no C compiler for the native kernel")

HUMANS = {
    "ideal": lambda P: IdealHuman(P),
    "noisy": lambda P: NoisyHuman(P, signal_dependent=0.1),
    "adaptive": lambda P: AdaptiveHuman(P, error_clip_deg=6.0),
    "adaptive_single": lambda P: AdaptiveHuman(P, single_rate=True, b_slow=0.15),
    "pg": lambda P: PGHuman(P, planning_deg=1.0, execution_deg=2.0),
}


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    """float64 agreement to 1e-10 relative (the engines' log/sin/cos differ in the last bits)."""
    torch.testing.assert_close(a.double(), b.double(), rtol=1e-10, atol=1e-10)


@needs_kernel
@pytest.mark.parametrize("name", list(HUMANS))
def test_person_kernel_is_the_one_trial_loop_in_float64(name: str) -> None:
    runs = {}
    for engine in ("native", "generic"):
        P, N = 3, 5
        human, policy = HUMANS[name](P), RotationPolicy(-3.0, population=P)
        g, task = torch.Generator().manual_seed(3), ReachTask(TaskParams(screen=25.0))  # short reaches
        batches = [
            person_rollout(task, human, policy, N, 0.5, g, engine=engine, step_sums=True, record=2)
            for _ in range(2)
        ]
        runs[engine] = batches, human.state_dict()
    (native_batches, native_state), (loop_batches, loop_state) = runs["native"], runs["generic"]
    assert native_batches[0].engine == "native" and loop_batches[0].engine == "generic"
    for a, b in zip(native_batches, loop_batches, strict=True):
        for field in ("psi", "ret", "reward", "steps", "first_error_rad", "path_efficiency", "paths"):
            _close(getattr(a, field), getattr(b, field))
        for field in ("rho", "c_rho", "c2_rho", "c2", "c"):
            _close(getattr(a.step_sums, field), getattr(b.step_sums, field))
    for key, value in loop_state.items():  # the human learned the same, trial by trial
        _close(native_state[key].double(), value.double())
    if name in ("adaptive", "pg"):  # and it did learn
        assert any(bool(v.abs().sum() > 0) for k, v in loop_state.items() if k in ("x_slow", "phi"))


@needs_kernel
@pytest.mark.parametrize(
    "overrides",
    [
        ("human=adaptive", "estimator=reinforce"),
        ("human=pg", "estimator=gpomdp"),
        ("human=adaptive_single", "estimator=enac"),
        ("human=noisy", "estimator.until_converged=true", "estimator.tol=0.5", "estimator.max_trials=8"),
    ],
)
def test_learning_step_on_the_person_clock_is_the_same_on_every_engine(make_cfg, overrides) -> None:
    thetas, humans = {}, {}
    for engine in ("native", "generic"):
        cfg = to_config(
            make_cfg(
                *overrides,
                "env.screen=25",
                "train.timeline=person",
                "train.trials_per_update=4",
                f"train.engine={engine}",
            )
        )
        learners = make_learners(cfg, population=3)
        for _ in range(2):
            learning_step(learners)
        thetas[engine] = learners.policy.theta.detach().clone()
        humans[engine] = learners.human.compensation_deg.clone()
    _close(thetas["native"], thetas["generic"])
    _close(humans["native"], humans["generic"])


@needs_kernel
def test_play_steered_by_the_model_follows_training_on_the_person_timeline(tmp_path, monkeypatch) -> None:
    """Same seed, same config: the session's theta and the human's compensation after every update are
    training's with one pair. Tolerance 1e-9 deg: play scores each step by autograd, the kernel from
    per-trial sums, and the kernel's log/sin/cos are the C library's (differences in the last bits)."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")

    N, U, seed = 4, 4, 2
    # The full screen: a trial that starts inside its target (which play draws again) is rare.
    # play's learning defaults (conf/play.yaml) are not training's: both get the same ones here
    same = ("human=adaptive", "env.screen=70", f"train.trials_per_update={N}", f"seed={seed}",
            "estimator=reinforce", "estimator.gamma=0.5", "optim.lr=0.1")  # fmt: skip
    session = play(play_cfg("play.input=auto", f"play.trials={N * U}", *same), tmp_path / "play")
    cfg = play_cfg(*same)
    assert cfg.train.timeline == "person"  # a session's clock
    trained = train(
        to_config(_train_cfg(*same, "train.timeline=person", "train.population=1", f"train.updates={U}")),
        tmp_path / "train",
    )
    theta_play = session["curves"]["theta_deg"][::N]  # as each update's trials met it, as training logs it
    assert session["theta_deg"] != theta_play[-1]  # the last update moved it too
    # the human as each trial met it (before learning from it); training logs its mean over each
    # update's N trials, on the circle
    met = torch.tensor(session["curves"]["human_deg"], dtype=torch.float64)[: N * U].reshape(U, N)
    human_play = circular_mean_deg(met, 1).tolist()
    assert theta_play == pytest.approx(trained["curves"]["theta_deg_mean"], abs=1e-9)
    assert human_play == pytest.approx(trained["curves"]["human/compensation_deg"], abs=1e-9)
    assert abs(human_play[-1]) > 1.0  # the model did learn, trial by trial


def _train_cfg(*overrides: str) -> DictConfig:
    return compose_config(["log.tensorboard=false", "log.progress=false", *overrides])


def _two_rate_recursion(cfg, trials: int) -> torch.Tensor:
    """The mean compensation (deg) after each trial: ``x' = A x + B (r - c)`` for both states."""
    h, r = cfg.human, cfg.env.bias_deg
    xf = xs = 0.0
    out = []
    for _ in range(trials):
        e = r - xf - xs  # E[e | c] = r - c: the noise is symmetric about the aim, the machine at 0
        xf, xs = h.a_fast * xf + h.b_fast * e, h.a_slow * xs + h.b_slow * e
        out.append(xf + xs)
    return torch.tensor(out, dtype=torch.float64)


@needs_kernel
def test_two_rate_human_alone_follows_its_per_trial_recursion_in_the_mean(make_cfg) -> None:
    """Mean over 256 pairs within 4 standard errors of the recursion after every update; the batch
    timeline's one step per update is far from it (the test can tell them apart)."""
    N, P, U = 5, 256, 12
    means = {}
    for timeline, updates in (("person", U), ("batch", 2)):
        cfg = to_config(
            make_cfg(
                "human=adaptive", "optim.lr=0", f"train.timeline={timeline}", f"train.trials_per_update={N}"
            )
        )
        learners = make_learners(cfg, population=P)
        rows = []
        for _ in range(updates):
            learning_step(learners)
            rows.append(learners.human.compensation_deg.clone())
        means[timeline] = torch.stack(rows)  # (U, P)
    want = _two_rate_recursion(cfg, N * U)[N - 1 :: N]  # (U,) after each update's N trials
    got = means["person"]
    se = got.std(1) / math.sqrt(P)  # (U,)
    assert bool(((got.mean(1) - want).abs() <= 4 * se).all()), (got.mean(1) - want) / se
    assert float(((means["batch"].mean(1) - want[:2]).abs() / se[:2]).max()) > 10


@needs_kernel
def test_fixed_point_on_the_person_timeline_is_the_analytic_one(make_cfg) -> None:
    """The human alone settles at r S / (1 + S) (8.26 deg for McDougle's rates): the tail mean of 64
    pairs within 4 standard errors (each pair's time average one sample)."""
    cfg = to_config(
        make_cfg("human=adaptive", "optim.lr=0", "train.timeline=person", "train.trials_per_update=10")
    )
    learners = make_learners(cfg, population=64)
    tail = []
    for u in range(30):
        learning_step(learners)
        if u >= 15:  # 150 trials in: the slow state's time constant is about 22 trials
            tail.append(learners.human.compensation_deg.clone())
    per_pair = torch.stack(tail).mean(0)  # (P,)
    analytic = fixed_point(loop_states(cfg, G=2.0), cfg.env.bias_deg)["human"]  # G plays no part: lr 0
    assert analytic == pytest.approx(float(learners.human.steady_state_deg(cfg.env.bias_deg)[0]))
    se = float(per_pair.std()) / math.sqrt(per_pair.numel())
    assert abs(float(per_pair.mean()) - analytic) <= 4 * se


def test_sigkill_then_resume_is_exact_on_the_person_timeline(make_cfg, tmp_path: Path) -> None:
    run_dir, ref_dir = tmp_path / "killed", tmp_path / "reference"
    extra = ("human=adaptive", "train.timeline=person")
    proc = start_cli(*FAST, *extra, "train.updates=100000", f"hydra.run.dir={run_dir}")
    wait_for_checkpoint(proc, run_dir, at_least=3)
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    saved = checkpoint_update(run_dir)
    assert saved is not None and saved % 3 == 0
    total = saved + 4
    resumed = start_cli(f"resume={run_dir}", f"train.updates={total}")
    reference = train(make_cfg(*FAST, *extra, f"train.updates={total}"), ref_dir)
    out = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, out
    state = ck.read_checkpoint(run_dir / ck.FILENAME)
    want = ck.read_checkpoint(ref_dir / ck.FILENAME)
    assert torch.equal(state["policy"]["theta"], want["policy"]["theta"])  # bit for bit
    for key in ("x_fast", "x_slow"):
        assert torch.equal(state["human"][key], want["human"][key])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["curves"] == reference["curves"]


def test_person_block_map_reduces_to_the_batch_loop_and_keeps_its_fixed_point() -> None:
    """N = 1 is the batch loop's M (boundary included); the single-rate closed form of the module
    docstring is the composed block map; the block map rests at fixed_point's shares."""
    G, rates = 2.06, torch.tensor([0.01, 0.1, 0.6, 1.8], dtype=torch.float64)
    torch.testing.assert_close(
        person_boundary_machine_lr(rates, G, 1), boundary_machine_lr(rates, "adaptive", G), rtol=1e-6, atol=0
    )
    A, B, N, kappa = 0.99, 0.15, 20, 3.0
    h = A - B
    beta, sigma = B / (1 - h), (1 - h**N) / (1 - h)
    closed = torch.tensor(
        [[h**N, -(1 - h**N) * beta], [-kappa * sigma / N, 1 - kappa + kappa * beta * (1 - sigma / N)]],
        dtype=torch.float64,
    )
    M, _ = person_block([("human", A, B), ("machine", 1.0, kappa)], N)
    torch.testing.assert_close(M, closed)
    states = [("human", 0.92, 0.10), ("human", 0.99, 0.035), ("machine", 0.99, 0.99 * 0.1 * G)]
    want = fixed_point(states, 10.0)
    got = person_fixed_point(states, 20, 10.0)
    for key in ("human", "machine", "residual"):
        assert got[key] == pytest.approx(want[key], abs=1e-9)
    # a fast human lets the machine take larger steps on a person's clock than on the batch clock
    assert float(person_boundary_machine_lr(rates, G, 20)[-1]) > 10 * float(
        boundary_machine_lr(rates, "adaptive", G)[-1]
    )
