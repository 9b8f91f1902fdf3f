"""The learning humans: update equations, fixed points, noise, per-learner independence, configs."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.config.schema import AdaptiveHumanConfig, ConfigError, to_config
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning.factory import make_human, make_task
from torchcoadapt.model.estimators import reinforce
from torchcoadapt.model.human_models import AdaptiveHuman, NoisyHuman, PGHuman
from torchcoadapt.model.humans import IdealHuman, Observation, Outcome
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams, signed_angle
from torchcoadapt.train import train

BIAS = 10.0


pytestmark = pytest.mark.usefixtures("one_thread")


def f64(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def outcome_from_errors(e_deg: torch.Tensor, ret: torch.Tensor | None = None) -> Outcome:
    """An Outcome whose trials showed the errors ``e_deg`` (P, N) = target - first motion, degrees."""
    e = torch.deg2rad(e_deg.double())
    return Outcome(
        ret=torch.zeros_like(e) if ret is None else ret,
        steps=torch.ones_like(e, dtype=torch.int64),
        first_error_rad=-e,
    )


def obs(P: int, N: int, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    pos, target = torch.rand(2, P, N, 2, generator=g, dtype=torch.float64) * 70
    return Observation(pos=pos, target=target, live=torch.ones(P, N, dtype=torch.bool))


# --- update equations against a plain re-implementation -------------------------------------------


@pytest.mark.parametrize("mapping", ["mean", "sequential"])
@pytest.mark.parametrize("clip", [None, 6.0])
def test_adaptive_update_matches_plain_loop(mapping: str, clip: float | None) -> None:
    P, N, n_updates = 3, 5, 4
    af, bf = f64(0.92, 0.8, 0.5), f64(0.1, 0.2, 0.3)
    as_, bs = f64(0.99, 0.95, 0.9), f64(0.035, 0.05, 0.1)
    human = AdaptiveHuman(
        P, a_fast=af, b_fast=bf, a_slow=as_, b_slow=bs, error_clip_deg=clip, trial_mapping=mapping
    )
    g = torch.Generator().manual_seed(1)
    errors = torch.randn(n_updates, P, N, generator=g, dtype=torch.float64) * 8  # degrees
    xf = [0.0] * P
    xs = [0.0] * P
    for u in range(n_updates):
        human.learn(outcome_from_errors(errors[u]))
        for p in range(P):
            es = [float(v) for v in errors[u, p]]
            if clip is not None:
                es = [max(-clip, min(clip, v)) for v in es]
            if mapping == "mean":
                es = [sum(es) / N]
            for e in es:  # one model trial per error, in order
                xf[p] = float(af[p]) * xf[p] + float(bf[p]) * e
                xs[p] = float(as_[p]) * xs[p] + float(bs[p]) * e
        expected = torch.tensor([a + b for a, b in zip(xf, xs, strict=True)], dtype=torch.float64)
        torch.testing.assert_close(human.compensation_deg, expected, rtol=1e-10, atol=1e-10)


def test_single_rate_is_the_slow_state_alone() -> None:
    human = AdaptiveHuman(1, a_slow=0.99, b_slow=0.15, single_rate=True)
    x = 0.0
    for e in (10.0, 7.0, -3.0, 5.0):
        human.learn(outcome_from_errors(torch.tensor([[e, e]])))
        x = 0.99 * x + 0.15 * e
    assert float(human.x_fast) == 0.0
    assert float(human.compensation_deg) == pytest.approx(x, abs=1e-10)


def test_trials_that_never_moved_are_not_errors() -> None:
    human = AdaptiveHuman(1, a_fast=0.0, b_fast=0.0, a_slow=1.0, b_slow=0.5)
    out = outcome_from_errors(torch.tensor([[4.0, 100.0]]))
    out.steps[0, 1] = 0  # began inside its target: first_error is meaningless
    human.learn(out)
    assert float(human.compensation_deg) == pytest.approx(2.0)


def test_pg_update_matches_plain_reinforce() -> None:
    P, N = 2, 6
    human = PGHuman(P, sigma_deg=f64(2.0, 4.0), lr=f64(0.1, 0.3), decay=0.05)
    human.phi.fill_(0.02)
    g = torch.Generator().manual_seed(3)
    human.begin(N, g)
    eps = human._explore.clone()  # (P, N)
    ret = torch.randn(P, N, generator=g, dtype=torch.float64)
    human.learn(
        Outcome(ret=ret, steps=torch.ones(P, N, dtype=torch.int64), first_error_rad=torch.zeros(P, N))
    )
    for p in range(P):
        s = math.radians([2.0, 4.0][p])
        psi = [float(x) / s**2 for x in eps[p]]
        R = [float(x) for x in ret[p]]
        b = sum(q * q * r for q, r in zip(psi, R, strict=True)) / sum(q * q for q in psi)
        grad = sum(q * (r - b) for q, r in zip(psi, R, strict=True)) / N
        expected = (1 - 0.05) * 0.02 + [0.1, 0.3][p] * grad
        assert float(human.phi[p]) == pytest.approx(expected, rel=1e-10)
    # and it is Table 1's estimator
    psi = (eps / torch.deg2rad(torch.tensor([2.0, 4.0], dtype=torch.float64))[:, None] ** 2)[..., None]
    assert reinforce(psi, ret).grad.shape == (P, 1)


# --- fixed points and forgetting ------------------------------------------------------------------


def test_human_alone_reaches_the_analytic_fixed_point_on_the_plain_loop() -> None:
    human = AdaptiveHuman(2, a_fast=0.92, b_fast=0.10, a_slow=0.99, b_slow=f64(0.035, 0.1))
    for _ in range(3000):
        e = BIAS - human.compensation_deg  # (P,) machine at 0
        human.learn(outcome_from_errors(e[:, None].expand(2, 4)))
    ss = human.steady_state_deg(BIAS)
    S = 0.10 / 0.08 + 0.035 / 0.01
    assert float(ss[0]) == pytest.approx(BIAS * S / (1 + S))
    assert float(ss[0]) == pytest.approx(8.26, abs=0.01)  # the notes' "plateau near 8.3 deg"
    torch.testing.assert_close(human.compensation_deg, ss, rtol=0, atol=1e-6)


def test_forgetting_without_error_is_geometric() -> None:
    human = AdaptiveHuman(2, a_slow=f64(0.99, 0.9), b_slow=0.1, x0_deg=8.0, single_rate=True)
    for n in range(1, 51):
        human.learn(outcome_from_errors(torch.zeros(2, 3)))
        expected = 8.0 * torch.tensor([0.99, 0.9], dtype=torch.float64) ** n
        torch.testing.assert_close(human.compensation_deg, expected, rtol=1e-12, atol=1e-12)


def test_human_alone_on_the_task_settles_at_its_fixed_point(make_cfg, tmp_path) -> None:
    """The real loop (task, noise, machine frozen at 0) ends within 0.5 deg of r S / (1 + S).

    A faster human than the default keeps the test short: S = 0.3 / 0.5 + 0.2 / 0.2 = 1.6,
    fixed point 6.154 deg, slowest eigenvalue 0.72. Noise: without motor noise the error a trial
    shows has the machine's action noise, SD ~5.7 deg, so ~1.4 deg for the mean of 16 trials and
    ~1 deg per learner in the state; the tail mean over 16 learners x 15 updates has an SE of
    about 0.12 deg: the 0.5 deg tolerance is ~4 SE.
    """
    cfg = make_cfg(
        "human=adaptive",
        "human.a_fast=0.5",
        "human.b_fast=0.3",
        "human.a_slow=0.8",
        "human.b_slow=0.2",
        "human.planning_deg=0",
        "human.execution_deg=0",
        "optim.lr=0",
        "train.updates=30",
        "train.trials_per_update=16",
        "train.population=16",
        "log.tensorboard=false",
        "log.figure_every=0",
    )
    summary = train(cfg, tmp_path)
    tail = sum(summary["curves"]["human/compensation_deg"][-15:]) / 15
    assert tail == pytest.approx(BIAS * 1.6 / 2.6, abs=0.5)
    assert summary["tail"]["machine/compensation_deg"] == 0.0


def test_pg_human_alone_learns_to_compensate(make_cfg, tmp_path) -> None:
    cfg = make_cfg(
        "human=pg",
        "human.lr=0.25",
        "optim.lr=0",
        "train.updates=15",
        "train.trials_per_update=16",
        # 64 learners: with 8 the learners' mean end point spread by 1.3 to 1.6 deg over seeds, and
        # 6 of 28 seeds fell outside the 1.5 deg below; with 64, 10 seeds gave 8.6 to 10.8 deg.
        "train.population=64",
        "log.tensorboard=false",
        "log.figure_every=0",
    )
    summary = train(cfg, tmp_path)
    curve = summary["curves"]["human/compensation_deg"]  # as each update's trials met it
    assert curve[0] == 0.0 and curve[1] > 0.5  # learns in the right direction from the first update
    assert sum(curve[-5:]) / 5 == pytest.approx(BIAS, abs=1.5)
    assert summary["theta_deg"] == 0.0


# --- the sign convention and the noise ------------------------------------------------------------


def test_a_human_compensating_the_whole_twist_moves_straight_at_the_target() -> None:
    """c_h = bias with theta = 0 undoes the twist: the first motion's mean error is ~0 (in SE)."""
    P, N = 4, 512
    task = ReachTask(TaskParams(bias_deg=BIAS))
    human = AdaptiveHuman(P, x0_deg=BIAS, planning_deg=0.0, execution_deg=0.0)
    policy = RotationPolicy(population=P)
    batch = rollout(task, human, policy, N, 0.5, torch.Generator().manual_seed(0))
    err = torch.rad2deg(batch.first_error_rad[batch.steps > 0])
    se = float(err.std()) / math.sqrt(err.numel())
    assert abs(float(err.mean())) < 4 * se
    # without the human's compensation the error is -bias
    human0 = AdaptiveHuman(P, planning_deg=0.0, execution_deg=0.0)
    batch0 = rollout(task, human0, policy, N, 0.5, torch.Generator().manual_seed(0))
    assert float(torch.rad2deg(batch0.first_error_rad[batch0.steps > 0]).mean()) == pytest.approx(
        -BIAS, abs=4 * se
    )


def test_noisy_human_without_noise_is_the_ideal_human() -> None:
    o = obs(3, 7)
    u0 = IdealHuman(3)(o, torch.Generator())
    human = NoisyHuman(3, planning_deg=0.0, execution_deg=0.0)
    g = torch.Generator().manual_seed(0)
    human.begin(7, g)
    torch.testing.assert_close(human(o, g), u0)
    assert torch.equal(g.get_state(), torch.Generator().manual_seed(0).get_state())  # drew nothing


def test_noise_sds_are_what_the_config_says() -> None:
    """Planning noise is one draw per trial, execution noise one per step; SDs within 5 SE."""
    P, N = 2, 4000
    o = obs(P, N)
    direction = o.target - o.pos
    human = NoisyHuman(P, planning_deg=torch.tensor([1.0, 2.0]), execution_deg=torch.tensor([3.0, 0.5]))
    g = torch.Generator().manual_seed(5)
    human.begin(N, g)
    a1 = torch.rad2deg(signed_angle(human(o, g), direction))  # (P, N)
    a2 = torch.rad2deg(signed_angle(human(o, g), direction))
    plan_sd = torch.tensor([1.0, 2.0], dtype=torch.float64)
    exec_sd = torch.tensor([3.0, 0.5], dtype=torch.float64)
    total = (plan_sd**2 + exec_sd**2).sqrt()
    # the SE of an SD estimate is about SD / sqrt(2 N)
    torch.testing.assert_close(a1.std(1), total, atol=float(5 * total.max() / math.sqrt(2 * N)), rtol=0)
    diff_sd = (a1 - a2).std(1) / math.sqrt(2)  # steps share the plan: only execution noise differs
    torch.testing.assert_close(diff_sd, exec_sd, atol=float(5 * exec_sd.max() / math.sqrt(2 * N)), rtol=0)


def test_signal_dependent_noise_scales_the_speed() -> None:
    P, N = 1, 20000
    human = NoisyHuman(P, planning_deg=0.0, execution_deg=0.0, signal_dependent=0.2)
    g = torch.Generator().manual_seed(0)
    human.begin(N, g)
    speed = torch.linalg.vector_norm(human(obs(P, N), g), dim=-1)
    assert float(speed.mean()) == pytest.approx(1.0, abs=5 * 0.2 / math.sqrt(N))
    assert float(speed.std()) == pytest.approx(0.2, abs=5 * 0.2 / math.sqrt(2 * N))


# --- independence of learners ---------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["mean", "sequential", "pg"])
def test_one_learners_errors_never_move_another(kind: str) -> None:
    def make() -> AdaptiveHuman | PGHuman:
        if kind == "pg":
            return PGHuman(3, lr=0.1)
        return AdaptiveHuman(3, trial_mapping=kind)

    errors = torch.tensor([[1.0, 2.0], [3.0, -4.0], [5.0, 6.0]])
    ret = torch.tensor([[1.0, 0.5], [0.2, 0.9], [1.5, 0.1]], dtype=torch.float64)
    a, b = make(), make()
    for h in (a, b):
        h.begin(2, torch.Generator().manual_seed(0))
    a.learn(outcome_from_errors(errors, ret))
    errors2, ret2 = errors.clone(), ret.clone()
    errors2[1] = torch.tensor([40.0, -30.0])
    ret2[1] = torch.tensor([-2.0, 7.0])
    b.learn(outcome_from_errors(errors2, ret2))
    assert a.compensation_deg[0] == b.compensation_deg[0]
    assert a.compensation_deg[2] == b.compensation_deg[2]
    assert a.compensation_deg[1] != b.compensation_deg[1]


# --- configs --------------------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["ideal", "noisy", "adaptive", "adaptive_single", "pg"])
def test_every_human_option_composes_and_builds(make_cfg, option: str) -> None:
    cfg = to_config(make_cfg(f"human={option}"))
    human = make_human(cfg.human, 3, cfg.env.v_max)
    assert human.compensation_deg.shape == (3,)
    if option == "adaptive_single":
        assert cfg.human.rates == "one" and float(human.a_fast.abs().sum()) == 0.0


def test_adaptive_defaults_are_the_notes_values(make_cfg) -> None:
    h = to_config(make_cfg("human=adaptive")).human
    assert isinstance(h, AdaptiveHumanConfig)
    assert (h.a_fast, h.b_fast, h.a_slow, h.b_slow) == (0.92, 0.10, 0.99, 0.035)
    assert (h.planning_deg, h.execution_deg) == (1.0, 3.0)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("human.a_fast=1.5", "human.a_fast"),
        ("human.b_slow=-0.1", "human.b_slow"),
        ("human.error_clip_deg=0", "human.error_clip_deg"),
        ("human.execution_deg=-1", "human.execution_deg"),
    ],
)
def test_bad_adaptive_values_are_refused(make_cfg, override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        to_config(make_cfg("human=adaptive", override))


def test_bad_pg_and_decay_values_are_refused(make_cfg) -> None:
    with pytest.raises(ConfigError, match=r"human\.sigma_deg"):
        to_config(make_cfg("human=pg", "human.sigma_deg=0"))
    with pytest.raises(ConfigError, match=r"optim\.decay"):
        to_config(make_cfg("optim.decay=-0.1"))


def test_make_human_moves_with_the_task(make_cfg) -> None:
    cfg = to_config(make_cfg("human=adaptive", "dtype=float32"))
    human = make_human(cfg.human, 2, 1.0).to(dtype=torch.float32)
    task = make_task(cfg.env).to(dtype=torch.float32)
    batch = rollout(
        task, human, RotationPolicy(population=2).to(dtype=torch.float32), 3, 0.5, torch.Generator()
    )
    human.learn(batch.outcome())
    assert human.x_slow.dtype == torch.float32


# --- each constant once: the parameters' dataclasses ----------------------------------------------


def test_every_human_yaml_lists_only_what_differs_from_its_schemas_defaults() -> None:
    """conf/human/*.yaml start from the schema, i.e. from the parameters' dataclass: a value
    written there that equals the dataclass's default is a second copy of that constant."""
    import dataclasses

    import yaml

    from torchcoadapt import conf_dir
    from torchcoadapt.config.schema import SCHEMAS

    schemas = {name: cls for group, name, cls in SCHEMAS if group == "human"}
    files = sorted((conf_dir() / "human").glob("*.yaml"))
    assert {f.stem for f in files} >= {
        "ideal",
        "noisy",
        "adaptive",
        "adaptive_single",
        "pg",
        "replay",
        "person",
    }
    for path in files:
        doc = yaml.safe_load(path.read_text())
        (default,) = doc.pop("defaults")
        schema = schemas[default.split("/")[-1].split("@")[0]]
        values = {f.name: f.default for f in dataclasses.fields(schema)}
        assert doc.pop("name") == values["name"] == schema.name, path
        for key, value in doc.items():
            current = getattr(values[key], "value", values[key])
            assert value != current, f"{path.name}: {key}={value} repeats the default of {schema.__name__}"


def test_a_human_built_from_its_config_has_its_dataclass_defaults(make_cfg) -> None:
    from torchcoadapt.model.human_models import AdaptiveHumanParams, PGHumanParams

    human = make_human(to_config(make_cfg("human=adaptive")).human, 2, 1.0)
    a = AdaptiveHumanParams()
    for name in ("a_fast", "b_fast", "a_slow", "b_slow"):
        assert human.get_buffer(name).tolist() == [getattr(a, name)] * 2
    pg = make_human(to_config(make_cfg("human=pg")).human, 1, 1.0)
    assert pg.lr.tolist() == [PGHumanParams().lr] and pg.planning_sd.tolist() == [0.0]
    single = make_human(to_config(make_cfg("human=adaptive_single")).human, 1, 1.0)
    assert single.a_fast.tolist() == [0.0] and single.b_slow.tolist() == [0.15]
    overridden = make_human(to_config(make_cfg("human=adaptive")).human, 2, 1.0, b_slow=f64(0.1, 0.2))
    assert overridden.b_slow.tolist() == [0.1, 0.2]  # a per-learner value on top of the config


def test_the_kernels_human_table_is_derived_in_the_c_kernels_order() -> None:
    """native.HUMAN_FIELDS comes from the dataclasses; its order must be the H_* enum of rollout.c."""
    import re
    from pathlib import Path

    from torchcoadapt.engines.native import HUMAN_FIELDS

    source = (Path(__file__).parents[1] / "torchcoadapt/engines/native_src/rollout.c").read_text()
    enum = re.search(r"enum \{ (H_AF[^}]*)HUM_ \}", source, re.S)
    assert enum is not None
    names = [n.strip() for n in enum.group(1).split(",") if n.strip()]
    c_names = {
        "H_AF": "a_fast", "H_BF": "b_fast", "H_AS": "a_slow", "H_BS": "b_slow", "H_CLIP": "error_clip",
        "H_PLAN": "planning_sd", "H_EXEC": "execution_sd", "H_SIGNAL": "signal_k", "H_SIGMA": "sigma",
        "H_LR": "lr", "H_DECAY": "decay", "H_RATE": "baseline_rate", "H_XF": "x_fast", "H_XS": "x_slow",
        "H_PHI": "phi", "H_BASE": "ret_baseline", "H_SEEN": "baseline_seen",
    }  # fmt: skip
    assert tuple(c_names[n] for n in names) == HUMAN_FIELDS
