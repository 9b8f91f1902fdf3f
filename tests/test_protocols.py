"""Distortions, the linear machine, and block schedules (clamps, drift) of motor-adaptation protocols."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch.autograd import gradcheck

import torchcoadapt.engines.native as native
from tests.conftest import run_cli
from torchcoadapt.config.schedule import parse_blocks, schedule_of
from torchcoadapt.config.schema import ConfigError, to_config
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.engines.generic import generic_rollout
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.distortion import (
    DISTORTIONS,
    direction_error_deg,
    distortion_matrix,
    linear_optimum,
    rotation_matrix,
    rotation_optimum_of,
)
from torchcoadapt.model.human_models import AdaptiveHuman
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import LinearPolicy, linear_score, rotation_angle_deg
from torchcoadapt.model.scores import per_trial_scores
from torchcoadapt.model.task import ReachTask, TaskParams
from torchcoadapt.plots import plot_theta
from torchcoadapt.train import train

pytestmark = pytest.mark.usefixtures("one_thread")

EVERY = TaskParams(gain=[2.0, 0.5], mirror_deg=30.0, shear=0.6, matrix=[0.3, 1.0, -1.2, 0.4])


@pytest.mark.parametrize("name", DISTORTIONS)
def test_each_distortions_linear_optimum_undoes_it(name: str) -> None:
    D = distortion_matrix(TaskParams(**{**vars(EVERY), "distortion": name}))
    M = linear_optimum(D)
    assert float(torch.linalg.matrix_norm(M)) == pytest.approx(math.sqrt(2), rel=1e-12)  # the gain rule
    none = torch.zeros(1, dtype=torch.float64)
    assert float(direction_error_deg(D, M[None], none)) < 1e-9
    assert float(direction_error_deg(D, torch.eye(2, dtype=torch.float64)[None], none)) > 5  # it distorts


def test_the_rotation_machines_optimum_per_distortion() -> None:
    none = torch.zeros(1, dtype=torch.float64)
    p = TaskParams(bias_deg=25.0)
    assert rotation_optimum_of(p) == -25.0
    R = rotation_matrix(torch.deg2rad(torch.tensor([-25.0], dtype=torch.float64)))
    assert float(direction_error_deg(distortion_matrix(p), R, none)) < 1e-9
    assert rotation_optimum_of(TaskParams(distortion="gain", gain=[2.0, 0.5])) == 0.0
    # No rotation undoes a mirror: every theta leaves a mean error of 90 degrees.
    mirror = distortion_matrix(TaskParams(distortion="mirror"))
    thetas = torch.linspace(-180, 180, 37, dtype=torch.float64)
    err = direction_error_deg(mirror, rotation_matrix(torch.deg2rad(thetas)), torch.zeros(37))
    assert torch.allclose(err, torch.full_like(err, 90.0), atol=1e-9)
    assert distortion_matrix(TaskParams(distortion="mirror")).flatten().tolist() == pytest.approx(
        [-1, 0, 0, 1]
    )


def test_the_humans_compensation_counts_in_the_direction_error() -> None:
    D = distortion_matrix(TaskParams(bias_deg=10.0))
    I = torch.eye(2, dtype=torch.float64)[None].expand(2, 2, 2)  # noqa: E741
    err = direction_error_deg(D, I, torch.tensor([0.0, 10.0]))  # a human re-aiming by +10 undoes it
    assert err.tolist() == pytest.approx([10.0, 0.0], abs=1e-9)


def test_the_direction_error_is_the_mean_angle_direction_by_direction() -> None:
    """The error's one product with a fixed basis is the angle between each intended direction
    and its screen motion, taken one direction at a time from the two vectors' own angles."""
    g = torch.Generator().manual_seed(3)
    D = torch.randn(2, 2, generator=g, dtype=torch.float64)
    M = torch.randn(4, 2, 2, generator=g, dtype=torch.float64)
    human = 30 * torch.randn(4, generator=g, dtype=torch.float64)
    K = 12
    expected = []
    for p in range(4):
        total = 0.0
        for k in range(K):
            gk, c = 2 * math.pi * k / K, math.radians(float(human[p]))
            s = (M[p] @ D @ torch.tensor([math.cos(gk + c), math.sin(gk + c)], dtype=torch.float64)).tolist()
            diff = math.atan2(s[1], s[0]) - gk  # the screen motion's angle minus the intended one
            total += abs(math.remainder(diff, 2 * math.pi))  # wrapped into [-pi, pi]
        expected.append(math.degrees(total / K))
    got = direction_error_deg(D, M, human, directions=K)
    assert got.tolist() == pytest.approx(expected, abs=1e-10)


def test_linear_scores_match_the_closed_form_and_gradcheck() -> None:
    g = torch.Generator().manual_seed(0)
    P, N = 3, 5
    pol = LinearPolicy(m0=[0.8, 0.3, -0.2, 1.1], sigma=(0.1, 0.2), population=P, gain="free")
    x = torch.randn(P, N, 2, generator=g, dtype=torch.float64)
    a = pol.sample(x, torch.randn(P, N, 2, generator=g, dtype=torch.float64))
    auto = per_trial_scores(pol, x, a)  # (P, N, 4)
    closed = linear_score(a, x, pol.M.detach()[:, None], pol.sigma)
    assert torch.allclose(auto, closed, rtol=1e-12, atol=1e-12)
    M = pol.M.detach().clone().requires_grad_(True)
    assert gradcheck(lambda m: pol.log_prob(a, x, m), (M,))


def test_the_nearest_rotation_of_a_rotation_is_its_angle() -> None:
    R = rotation_matrix(torch.tensor([-30.0, 10.0, 170.0], dtype=torch.float64).deg2rad())
    angle = rotation_angle_deg(R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1])
    assert angle.tolist() == pytest.approx([-30.0, 10.0, 170.0], abs=1e-9)


ENGINES = ["eager"] + (["native"] if native.available() else [])


@pytest.mark.parametrize("engine", ENGINES)
def test_the_linear_policy_runs_every_engine_like_the_generic_loop(engine: str) -> None:
    """Under a shear, the fast engines' scores, returns and G(PO)MDP sums equal the per-step loop's."""
    task = ReachTask(TaskParams(distortion="shear", shear=0.4))
    out = {}
    for name in ("generic", engine):
        pol = LinearPolicy(m0=[0.9, 0.2, -0.3, 1.1], population=3, gain="free")
        res = rollout(
            task, IdealHuman(3), pol, 6, 0.5, torch.Generator().manual_seed(3), engine=name, step_sums=True
        )
        assert res.engine == name
        out[name] = res
    ref, got = out["generic"], out[engine]
    assert torch.allclose(got.psi, ref.psi, rtol=1e-10, atol=1e-10)
    assert torch.allclose(got.ret, ref.ret, rtol=1e-10, atol=1e-12)
    for f in ("rho", "c_rho", "c2_rho", "c2"):
        a, b = getattr(got.step_sums, f), getattr(ref.step_sums, f)
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-10 * float(b.abs().max())), f


def test_the_gain_rule_keeps_the_norm_and_free_gain_grows(make_cfg) -> None:
    """fixed: |M|_F = sqrt 2 after every step; free: the cosine reward pushes the gain up (a larger
    mean makes the same noise a smaller angle), so |M|_F grows many times over on every learner."""
    norms = {}
    for gain in ("fixed", "free"):
        cfg = to_config(make_cfg("policy=linear", f"policy.gain={gain}", "env.bias_deg=0", "optim.lr=1.0"))
        learners = make_learners(cfg, population=8, seed=1)
        for _ in range(30):
            learning_step(learners)
        norms[gain] = torch.linalg.matrix_norm(learners.policy.M.detach())
    assert torch.allclose(norms["fixed"], torch.full((8,), math.sqrt(2), dtype=torch.float64), rtol=1e-12)
    assert bool((norms["free"] > math.sqrt(2) * 10).all()), norms["free"]  # seed 1: 69 to 147 times


def test_the_linear_machine_learns_a_mirror_the_rotation_cannot(make_cfg, tmp_path) -> None:
    errors = {}
    for pol in ("linear", "rotation"):
        cfg = make_cfg(
            f"policy={pol}", "env.distortion=mirror", "train.updates=60", "train.trials_per_update=50",
            "train.population=8", "log.tensorboard=false", "log.figure_every=0",
        )  # fmt: skip
        errors[pol] = train(cfg, tmp_path / pol)["tail"]["task/direction_error_deg"]
    assert errors["linear"] < 5.0
    assert errors["rotation"] == pytest.approx(90.0, abs=1e-6)


def test_blocks_switch_at_the_right_update_and_the_clamp_freezes_the_machine(make_cfg, tmp_path) -> None:
    blocks = "[{updates:3,bias_deg:30},{updates:2,clamp:true},{updates:3,bias_deg:0,drift:{kind:ramp,to:20}}]"
    cfg = make_cfg(
        f"schedule.blocks={blocks}", "schedule.max_block=null", "optim.lr=0.5", "log.tensorboard=false"
    )
    s = train(cfg, tmp_path / "run")
    assert s["updates"] == 8  # the blocks' total, not debug=smoke's 3 updates
    assert s["curves"]["schedule/block"] == [0, 0, 0, 1, 1, 2, 2, 2]
    assert s["curves"]["schedule/bias_deg"] == pytest.approx([30, 30, 30, 10, 10, 0, 10, 20])
    assert [(b["start"], b["end"], b["clamp"]) for b in s["blocks"]] == [
        (0, 3, False),
        (3, 5, True),
        (5, 8, False),
    ]
    theta = s["curves"]["theta_deg_mean"]  # the machine each update's trials met: before its step
    assert theta[3] != theta[2]  # update 2 stepped
    assert theta[5] == theta[4] == theta[3]  # no machine step from the clamped updates 3 and 4
    assert theta[6] != theta[5]  # update 5 stepped again
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["blocks"] == s["blocks"] and "task/direction_error_deg" in on_disk["tail"]
    assert plot_theta(on_disk, tmp_path / "theta.png").stat().st_size > 0  # the blocks shaded


def test_debug_smoke_cuts_a_protocols_blocks(make_cfg) -> None:
    full = schedule_of(to_config(make_cfg("experiment=abc_human", smoke=False)), None)
    smoke = schedule_of(to_config(make_cfg("experiment=abc_human")), None)
    # in trials (Smith et al. 2006), 5 to an update
    assert full.total == 95 and [b.length for b in full.blocks] == [20, 200, 5, 150, 100]
    # smoke: 4 trials an update, every block cut to 2 whole updates (B's 5 trials rounded up to 8)
    assert smoke.total == 10 and [b.length for b in smoke.blocks] == [8, 8, 8, 8, 8]
    assert [b.params.clamp for b in smoke.blocks] == [b.params.clamp for b in full.blocks]


def test_drifts_follow_their_formulas_and_a_walk_its_seed() -> None:
    env = TaskParams(bias_deg=5.0)
    sched = parse_blocks(
        [
            {"updates": 5, "drift": {"kind": "ramp", "to": 25}},
            {"updates": 8, "bias_deg": 0, "drift": {"kind": "sinusoid", "amplitude": 10, "period": 4}},
            {"trials": 6, "drift": {"kind": "walk", "sd": 2, "key": "shear"}},
        ],
        env,
        seed=7,
    )
    assert [sched.params_at(k).bias_deg for k in range(5)] == pytest.approx([5, 10, 15, 20, 25])
    assert [sched.params_at(5 + k).bias_deg for k in range(4)] == pytest.approx([0, 10, 0, -10], abs=1e-12)
    walk = [sched.params_at(13 + k).shear for k in range(6)]
    again = parse_blocks(
        [{"updates": 5}, {"updates": 8}, {"trials": 6, "drift": {"kind": "walk", "sd": 2, "key": "shear"}}],
        env,
        seed=7,
    )
    assert walk[0] == 0.0 and walk == [again.params_at(13 + k).shear for k in range(6)]
    other = parse_blocks(
        [{"updates": 5}, {"updates": 8}, {"trials": 6, "drift": {"kind": "walk", "sd": 2, "key": "shear"}}],
        env,
        seed=8,
    )
    assert walk != [other.params_at(13 + k).shear for k in range(6)]
    assert sched.block_at(12).index == 1 and sched.block_at(13).index == 2 and sched.total == 19


def test_an_error_clamp_shows_the_human_no_error() -> None:
    """Under a 30 deg twist with the machine at 0, the clamp sends the object straight at the target:
    the two-rate human sees zero error and does not adapt (its state only decays)."""
    task = ReachTask(TaskParams(bias_deg=30.0, clamp=True)).double()
    human = AdaptiveHuman(4, x0_deg=5.0).double()
    pol = LinearPolicy(population=4)
    res = generic_rollout(task, human, pol, 10, 0.5, torch.Generator().manual_seed(0))
    live = res.steps > 0
    assert bool(live.any()) and float(res.first_error_rad[live].abs().max()) < 1e-12
    before = human.compensation_deg.clone()
    human.learn(res.outcome())
    assert torch.allclose(human.compensation_deg, before * 0.99, rtol=1e-12)  # e = 0: only A_s x_s is left
    task.configure(TaskParams(bias_deg=30.0))  # unclamped: the twist shows
    res = generic_rollout(task, human, pol, 10, 0.5, torch.Generator().manual_seed(0))
    assert float(res.first_error_rad[res.steps > 0].abs().mean()) > math.radians(15)


@pytest.mark.parametrize(
    ("blocks", "match"),
    [
        ("[{updates:2,spin:1}]", r"unknown key schedule\.blocks\[0\]\.spin"),
        ("[{updates:2},{updates:-1}]", r"schedule\.blocks\[1\]\.updates=-1 is not allowed"),
        ("[{bias_deg:3}]", r"schedule\.blocks\[0\] must give its length"),
        ("[{updates:2,bias_deg:400}]", r"schedule\.blocks\[0\]\.bias_deg=400"),
        ("[{updates:2,drift:{kind:ramp}}]", r"drift\.to is missing"),
        ("[{updates:2,distortion:twirl}]", r"schedule\.blocks\[0\]\.distortion='twirl'"),
    ],
)
def test_bad_schedules_are_refused_naming_the_block(make_cfg, blocks: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        schedule_of(to_config(make_cfg(f"schedule.blocks={blocks}")))


def test_the_cli_refuses_a_disagreeing_length_in_one_line(tmp_path) -> None:
    run = tmp_path / "run"
    res = run_cli(
        "torchcoadapt.train", "debug=smoke", "schedule.blocks=[{updates:2},{updates:3,bias_deg:0}]",
        "schedule.max_block=null", "train.updates=4", f"hydra.run.dir={run}",
    )  # fmt: skip
    assert res.returncode == 2
    errors = [line for line in (res.stdout + res.stderr).splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "train.updates=4 is not allowed" in errors[0] and "5 updates" in errors[0]
    assert not run.exists()  # nothing half-written


def test_play_counts_blocks_in_trials_records_them_and_analyze_shades_them(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pytest.importorskip("pygame")
    from session_files import play_cfg

    from torchcoadapt.analyze import analyze, heading_error_deg
    from torchcoadapt.play import play
    from torchcoadapt.records.session import read_session

    blocks = "[{trials:2,bias_deg:0},{trials:1,bias_deg:30,clamp:true},{trials:1,bias_deg:30}]"
    summary = play(play_cfg("play.input=auto", f"schedule.blocks={blocks}"), tmp_path / "s")
    s = read_session(tmp_path / "s" / "session.jsonl")
    assert [tr.block for tr in s.trials] == [0, 0, 1, 2]
    assert [(tr.distortion["bias_deg"], tr.distortion["clamp"]) for tr in s.trials] == [
        (0.0, False), (0.0, False), (30.0, True), (30.0, False),
    ]  # fmt: skip
    clamped = s.trials[2]
    assert abs(heading_error_deg(clamped, clamped.steps)) < 1e-9  # straight at the target
    assert abs(heading_error_deg(s.trials[3], 1)) > 20  # the twist shows once unclamped
    assert [u["applied"] for u in s.updates] == [True, False]  # no machine step from clamped trials
    assert [b["start"] for b in summary["blocks"]] == [0, 2, 3]
    numbers = analyze(s, tmp_path / "a")
    assert [(b["start"], b["end"], b["clamp"]) for b in numbers["blocks"]] == [
        (0, 2, False),
        (2, 3, True),
        (3, 4, False),
    ]
    assert (tmp_path / "a" / "theta.png").stat().st_size > 0


def test_play_refuses_a_trial_count_that_disagrees_with_the_blocks(monkeypatch, tmp_path) -> None:
    pytest.importorskip("pygame")
    from session_files import play_cfg

    from torchcoadapt.play import play

    with pytest.raises(ConfigError, match=r"play\.trials=4 is not allowed: schedule\.blocks last 3 trials"):
        play(play_cfg("play.input=auto", "schedule.blocks=[{trials:3}]"), tmp_path / "s")


def test_a_scheduled_run_stopped_mid_block_resumes_to_the_same_result(
    make_cfg, tmp_path, monkeypatch
) -> None:
    """Stopped by SIGINT inside its second block (past train.updates, which a schedule overrides),
    a scheduled run resumes to exactly the run that never stopped."""
    import os
    import signal

    import torchcoadapt.train as train_module

    blocks = "[{updates:3,bias_deg:30},{updates:3,clamp:true},{updates:2,bias_deg:0,drift:{kind:walk,sd:5}}]"
    overrides = (
        f"schedule.blocks={blocks}",
        "schedule.max_block=null",
        "human=adaptive",
        "log.tensorboard=false",
    )
    reference = train(make_cfg(*overrides), tmp_path / "ref")
    real, calls = train_module.learning_step, []

    def interrupting(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:  # the second update of the clamp block; debug=smoke's train.updates is 3
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(train_module, "learning_step", interrupting)
    run = tmp_path / "run"
    stopped = train(make_cfg(*overrides), run)
    assert stopped["interrupted"] and stopped["updates"] == 5
    monkeypatch.setattr(train_module, "learning_step", real)
    resumed = train(make_cfg(*overrides, f"resume={run}"), run)
    for key in ("theta_deg_per_learner", "curves", "updates", "trials", "blocks"):
        assert resumed[key] == reference[key], key
