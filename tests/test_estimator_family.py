"""The estimator family: G(PO)MDP and eNAC against plain loops of their formulas, their means
against the true gradient, the baselines' variances, the until-converged rule and the configs."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.config.schema import ConfigError, to_config
from torchcoadapt.model.estimators import (
    BASELINES,
    Estimate,
    StepSums,
    enac,
    enac_reference,
    gpomdp,
    gpomdp_reference,
    reinforce,
    standard_error,
    until_converged,
)
from torchcoadapt.train import train

# ---------------------------------------------------------------- formulas against plain loops


def _random_episodes(P: int = 3, N: int = 7, T: int = 6, D: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    score = torch.randn(P, N, T, D, generator=g, dtype=torch.float64)  # (P, N, T, D)
    r = torch.rand(P, N, T, generator=g, dtype=torch.float64) * 2 - 1  # (P, N, T)
    length = torch.randint(1, T + 1, (P, N), generator=g)  # (P, N)
    live = torch.arange(T)[None, None] < length[..., None]  # (P, N, T)
    return score, r, live


def _gpomdp_loop(score, r, live, gamma, kind):
    """G(PO)MDP written out element by element (Peters & Schaal 2008, eq. 13-14)."""
    P, N, T, D = score.shape
    g = torch.zeros(P, D, dtype=score.dtype)
    for p in range(P):
        for h in range(D):
            c = [
                [sum(score[p, k, j, h] * live[p, k, j] for j in range(t + 1)) for t in range(T)]
                for k in range(N)
            ]
            rt = [[gamma**t * r[p, k, t] * live[p, k, t] for t in range(T)] for k in range(N)]
            for t in range(T):
                if kind == "optimal":
                    num = sum(c[k][t] ** 2 * rt[k][t] for k in range(N))
                    den = sum(c[k][t] ** 2 for k in range(N))
                    b = num / den if den > 0 else 0.0
                elif kind == "mean":
                    b = sum(rt[k][t] for k in range(N)) / N
                else:
                    b = 0.0
                g[p, h] += sum(c[k][t] * (rt[k][t] - b) for k in range(N)) / N
    return g


@pytest.mark.parametrize("kind", BASELINES)
def test_gpomdp_reference_and_step_sums_match_a_plain_loop(kind: str) -> None:
    score, r, live = _random_episodes()
    gamma = 0.7
    loop = _gpomdp_loop(score, r, live, gamma, kind)
    ref = gpomdp_reference(score, r, gamma, kind, live=live)
    torch.testing.assert_close(ref.grad, loop, rtol=1e-10, atol=1e-12)
    # The engines' form: sums over trials per step, padded past the last step (ended trials hold c).
    for T in (score.shape[2], score.shape[2] + 5):
        est = gpomdp(StepSums.of(score, r, gamma, live, T=T), kind)
        torch.testing.assert_close(est.grad, loop, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(est.baseline, ref.baseline, rtol=1e-10, atol=1e-12)


def test_step_sums_of_disjoint_trials_add_up() -> None:
    """A person's trials, summed one at a time, give the batch's sums (and so its estimate)."""
    score, r, live = _random_episodes(N=5)
    whole = StepSums.of(score, r, 0.6, live, T=9)
    parts = [
        StepSums.of(score[:, k : k + 1], r[:, k : k + 1], 0.6, live[:, k : k + 1], T=9) for k in range(5)
    ]
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    assert total.n == whole.n == 5
    for kind in BASELINES:
        torch.testing.assert_close(gpomdp(total, kind).grad, gpomdp(whole, kind).grad, rtol=1e-12, atol=1e-12)


def test_gpomdp_with_one_step_is_reinforce() -> None:
    score, r, _ = _random_episodes(T=1)
    for kind in BASELINES:
        torch.testing.assert_close(
            gpomdp_reference(score, r, 0.5, kind).grad, reinforce(score[:, :, 0], r[:, :, 0], kind).grad
        )


def test_enac_matches_peters_table_and_least_squares() -> None:
    score, r, live = _random_episodes(N=12, D=3)
    psi = (score * live[..., None]).sum(2)  # (P, N, D)
    ret = (r * live * 0.5 ** torch.arange(r.shape[2])).sum(2) + 1.0  # (P, N)
    ours, ref = enac(psi, ret, "optimal"), enac_reference(psi, ret)
    torch.testing.assert_close(ours.grad, ref.grad, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(ours.baseline, ref.baseline, rtol=1e-8, atol=1e-10)
    # the same numbers as the least-squares fit R ~ psi^T w + J
    phi = torch.cat([psi, torch.ones_like(psi[..., :1])], -1)
    sol = torch.linalg.lstsq(phi, ret[..., None]).solution[..., 0]  # (P, D + 1)
    torch.testing.assert_close(ours.grad, sol[:, :-1], rtol=1e-8, atol=1e-10)
    # fixed baselines: w = F^-1 <psi (R - b)>
    for kind, b in (("mean", ret.mean(1)), ("none", torch.zeros(ret.shape[0], dtype=ret.dtype))):
        for p in range(psi.shape[0]):
            F = psi[p].T @ psi[p] / psi.shape[1]
            v = (psi[p] * (ret[p] - b[p])[:, None]).mean(0)
            torch.testing.assert_close(enac(psi, ret, kind).grad[p], torch.linalg.solve(F, v))


def test_degenerate_inputs_give_zero_not_nan() -> None:
    psi = torch.zeros(2, 5, 1, dtype=torch.float64)
    ret = torch.ones(2, 5, dtype=torch.float64)
    for kind in BASELINES:
        assert torch.equal(enac(psi, ret, kind).grad, torch.zeros(2, 1, dtype=torch.float64))
        est = gpomdp_reference(torch.zeros(2, 5, 4, 1, dtype=torch.float64), torch.ones(2, 5, 4), 0.5, kind)
        assert torch.isfinite(est.grad).all() and torch.isfinite(est.baseline).all()


# ---------------------------------------------------------------- means and variances


def _bandit(P: int, N: int, T: int, theta: torch.Tensor, seed: int, offset: float = 3.0):
    """A T-step Gaussian bandit with known gradient: a_t ~ N(theta, s^2 I) (D = 2),
    r_t = offset - |a_t - c|^2, trials ending after a random length (independent of actions).

    J = sum_t gamma^t P(live_t) (offset - |theta - c|^2 - 2 s^2), so
    grad J = -2 (theta - c) sum_t gamma^t P(live_t); the Fisher matrix of a trial is E[L] / s^2 I.
    """
    s, c = 0.5, torch.tensor([1.0, -0.5], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    a = theta + s * torch.randn(P, N, T, 2, generator=g, dtype=torch.float64)  # (P, N, T, 2)
    length = torch.randint(T // 2, T + 1, (P, N), generator=g)  # (P, N), uniform in [T/2, T]
    live = torch.arange(T)[None, None] < length[..., None]  # (P, N, T)
    score = (a - theta) / s**2 * live[..., None]  # (P, N, T, 2)
    r = (offset - (a - c).square().sum(-1)) * live  # (P, N, T)
    p_live = torch.tensor([((torch.arange(T // 2, T + 1) > t).double().mean()) for t in range(T)])  # (T,)
    mean_len = float(p_live.sum())
    return score, r, live, s, c, p_live, mean_len


GAMMA = 0.8


def _estimates(score, r, live, kind):
    T = score.shape[2]
    psi = score.sum(2)  # (P, N, D)
    ret = (r * GAMMA ** torch.arange(T, dtype=r.dtype)).sum(2)  # (P, N)
    return {
        "reinforce": reinforce(psi, ret, kind).grad,
        "gpomdp": gpomdp_reference(score, r, GAMMA, kind, live=live).grad,
        "enac": enac(psi, ret, kind).grad,
    }


@pytest.mark.parametrize("kind", BASELINES)
def test_each_estimator_mean_is_the_true_gradient(kind: str) -> None:
    """Mean over 40 independent learners of N = 1000 trials, within 4 standard errors per element.

    A baseline estimated from the same trials (optimal, mean) and eNAC's ratio of averages are
    consistent, with a bias of order 1/N (about -3 % at N = 100 here, see docs/estimators.md);
    at N = 1000 it is well below the 4 standard errors allowed. eNAC's target is the natural
    gradient F^-1 grad J.
    """
    theta = torch.tensor([0.3, 0.2], dtype=torch.float64)
    P, N, T = 40, 1000, 6
    score, r, live, s, c, p_live, mean_len = _bandit(P, N, T, theta, seed=11)
    true = -2 * (theta - c) * float((GAMMA ** torch.arange(T) * p_live).sum())  # (D,)
    targets = {"reinforce": true, "gpomdp": true, "enac": true * s**2 / mean_len}
    for name, g in _estimates(score, r, live, kind).items():
        se = g.std(0) / math.sqrt(P)  # (D,)
        z = (g.mean(0) - targets[name]) / se
        assert z.abs().max() < 4, f"{name}/{kind}: mean {g.mean(0)} vs {targets[name]} ({z} SE)"


def test_optimal_baseline_variance_below_mean_below_none() -> None:
    """Variances across 400 learners of N = 100 trials; their own standard error is about
    var sqrt(2 / 400) = 7 %, and every gap asserted is wider.

    Theory: the variance of ``<psi (R - b)>`` is a quadratic in ``b`` with its minimum at the
    optimal ``b``, so optimal <= mean for REINFORCE and G(PO)MDP (shown where the two baselines
    differ: near the bandit's optimum, where large scores come with low rewards). No such theorem
    holds for eNAC's regression constant, which minimises the fit's residual, not the variance of
    ``w``. The mean baseline beats none where the returns sit far from 0 (offset 3), for all three.
    """
    c = torch.tensor([1.0, -0.5], dtype=torch.float64)
    score, r, live, *_ = _bandit(400, 100, 1, c + 0.1, seed=12)
    var = {kind: {n: g.var(0) for n, g in _estimates(score, r, live, kind).items()} for kind in BASELINES}
    for name in ("reinforce", "gpomdp"):
        assert (var["optimal"][name] < var["mean"][name] / 1.5).all(), (name, var)
    score, r, live, *_ = _bandit(400, 100, 6, torch.tensor([0.3, 0.2], dtype=torch.float64), seed=12)
    var = {kind: {n: g.var(0) for n, g in _estimates(score, r, live, kind).items()} for kind in BASELINES}
    for name in ("reinforce", "gpomdp", "enac"):
        assert (var["mean"][name] < var["none"][name] / 2).all(), (name, var)
    # G(PO)MDP weighs each reward only by the scores before it: less variance than REINFORCE.
    assert (var["optimal"]["gpomdp"] < 0.9 * var["optimal"]["reinforce"]).all(), var


# ---------------------------------------------------------------- until converged


def _noisy_draws(P: int, D: int, spread: torch.Tensor, seed: int):
    g = torch.Generator().manual_seed(seed)

    def draw() -> Estimate:
        noise = torch.randn(P, D, generator=g, dtype=torch.float64) * spread[:, None]
        return Estimate(grad=1.0 + noise, baseline=torch.zeros(P, D, dtype=torch.float64))

    return draw


def test_until_converged_stops_when_met_and_never_exceeds_the_cap() -> None:
    P, D, chunk, cap, tol = 6, 2, 10, 300, 0.05
    spread = torch.tensor([0.01, 0.05, 0.1, 0.2, 0.5, 3.0], dtype=torch.float64)  # (P,)
    calls: list[Estimate] = []
    draw = _noisy_draws(P, D, spread, seed=3)

    def counting_draw() -> Estimate:
        calls.append(draw())
        return calls[-1]

    est, trials = until_converged(counting_draw, chunk, tol, cap)
    assert (trials <= cap).all() and (trials % chunk == 0).all() and (trials >= 2 * chunk).all()
    chunks = torch.stack([e.grad for e in calls])  # (J, P, D)
    count = trials // chunk
    se = standard_error(chunks, count)  # (P, D)
    met = (se <= tol).all(-1)
    assert (met | (trials == cap)).all(), "stopped before the criterion or the cap"
    for p in range(P):  # ... and at the first chunk where it was met
        n = int(count[p])
        if n > 2:
            se_before = standard_error(chunks[: n - 1, p : p + 1], torch.tensor([n - 1]))
            assert (se_before > tol).any()
        torch.testing.assert_close(est.grad[p], chunks[:n, p].mean(0))
    assert (
        trials[0] == 2 * chunk and trials[-1] == cap
    )  # the quiet learner stops first, the noisy one is capped
    assert len(calls) == cap // chunk


def test_until_converged_tol_zero_runs_to_the_cap_and_huge_tol_stops_at_two_chunks() -> None:
    spread = torch.ones(3, dtype=torch.float64)
    _, trials = until_converged(_noisy_draws(3, 1, spread, 0), 7, 0.0, 50)
    assert (trials == 49).all()
    _, trials = until_converged(_noisy_draws(3, 1, spread, 0), 7, 1e9, 50)
    assert (trials == 14).all()


def test_train_counts_the_trials_of_until_converged(make_cfg, tmp_path) -> None:
    cfg = make_cfg(
        "estimator.until_converged=true",
        "estimator.tol=0",
        "estimator.max_trials=12",
        "log.tensorboard=false",
    )
    s = train(cfg, tmp_path / "cap")
    assert s["trials"] == 3 * 12 * 2  # updates x cap x learners (tol 0 always runs to the cap)
    s = train(
        make_cfg("estimator.until_converged=true", "estimator.tol=1e9", "log.tensorboard=false"),
        tmp_path / "loose",
    )
    assert s["trials"] == 3 * 8 * 2  # two chunks of 4


# ---------------------------------------------------------------- configs


@pytest.mark.parametrize("name", ["reinforce", "gpomdp", "enac"])
@pytest.mark.parametrize("kind", BASELINES)
def test_estimator_options_compose(make_cfg, name: str, kind: str) -> None:
    est = to_config(make_cfg(f"estimator={name}", f"estimator.baseline={kind}")).estimator
    assert (est.name, est.baseline, est.until_converged) == (name, kind, False)


@pytest.mark.parametrize("name", ["gpomdp", "enac"])
def test_new_estimators_train_end_to_end(make_cfg, tmp_path, name: str) -> None:
    s = train(make_cfg(f"estimator={name}", "log.tensorboard=false"), tmp_path)
    assert math.isfinite(s["theta_deg"]) and s["theta_deg"] != 0.0 and s["trials"] == 3 * 4 * 2


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("estimator.tol=-1", "estimator.tol"),
        ("estimator.max_trials=1", "estimator.max_trials"),
        ("estimator.max_trials=5", "estimator.max_trials"),  # < 2 chunks of 4 with until_converged
    ],
)
def test_bad_until_converged_values_are_refused(make_cfg, override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        to_config(make_cfg("estimator.until_converged=true", override))


def test_gpomdp_step_sums_of_a_real_rollout_match_the_reference_on_its_recorded_steps() -> None:
    """The step sums the generic loop keeps against ``gpomdp_reference`` on the same steps,
    recorded by a hook: checks the masking of ended trials as the rollout really does it."""
    from torchcoadapt.engines.chooser import rollout
    from torchcoadapt.model.humans import IdealHuman
    from torchcoadapt.model.policy import RotationPolicy
    from torchcoadapt.model.task import ReachTask, TaskParams

    steps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def record(t: int, score: torch.Tensor, r: torch.Tensor, live: torch.Tensor) -> None:
        steps.append((score.clone(), r.clone(), live.clone()))

    P, N = 3, 16
    task = ReachTask(TaskParams(screen=20.0, max_steps=40))  # short trials, some end early
    policy = RotationPolicy(theta0_deg=5.0, population=P)
    for kind in BASELINES:
        steps.clear()
        batch = rollout(
            task,
            IdealHuman(P),
            policy,
            N,
            0.6,
            torch.Generator().manual_seed(4),
            step_hooks=[record],
            step_sums=True,
        )
        assert batch.step_sums is not None
        score = torch.stack([s for s, _, _ in steps], 2)  # (P, N, T, D)
        r = torch.stack([x for _, x, _ in steps], 2)  # (P, N, T)
        live = torch.stack([m for _, _, m in steps], 2)  # (P, N, T)
        assert batch.steps.unique().numel() > 1  # trials of different lengths
        ref = gpomdp_reference(score, r, 0.6, kind, live=live)
        torch.testing.assert_close(gpomdp(batch.step_sums, kind).grad, ref.grad)
        torch.testing.assert_close(score.sum(2), batch.psi)  # the same steps as the rollout's sums
