"""The server's vectorised replay (:func:`~torchcoadapt.serve.trial.replay`) is the stepped one
(:func:`~torchcoadapt.serve.trial.simulate`, the page's loop) bit for bit, and the batch's
rollout (:func:`~torchcoadapt.serve.trial.batch_rollout`) is the trials' own rollouts side by side.

The rollouts are checked against a reference written here from the equations: per trial, every
step's score of the Gaussian policy ``(a_t - M x_t) / sigma^2`` times ``dM/dtheta x_t`` summed,
G(PO)MDP's sums over the steps, the return as the trial's discounted rewards.
"""

from __future__ import annotations

import math
import random

import pytest

from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.serve.trial import (
    Issued,
    batch_rollout,
    gaussian_pair,
    gaussian_pairs,
    replay,
    simulate,
    uniform_pair,
    uniform_pairs,
)


def _issued(rng: random.Random, *, clamp: bool, direct: bool, full_speed: bool, edge: bool) -> Issued:
    theta = rng.uniform(-0.5, 0.5)
    b = math.radians(rng.uniform(-40, 40))
    screen = 20.0
    start = (rng.uniform(0.5, 19.5), rng.uniform(0.5, 19.5))
    if edge:  # next to a wall, aiming past it: the edge stops some steps
        start = (0.6, rng.uniform(0.5, 19.5))
    return Issued(
        index=0,
        start=start,
        target=(rng.uniform(1, 19), rng.uniform(1, 19)),
        seeds=(rng.randrange(2**32), rng.randrange(2**32)),
        M=(math.cos(theta), math.sin(theta), -math.sin(theta), math.cos(theta)),
        D=(math.cos(b), math.sin(b), -math.sin(b), math.cos(b)),
        sigma=(rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3)),
        clamp=clamp,
        block=0,
        theta_deg=math.degrees(theta),
        env={
            "screen": screen, "object_radius": 0.5, "target_radius": 1.0, "v_max": 1.0, "dt": 0.9,
            "max_steps": 80,
        },
        control={"deadzone": 0.15, "full_speed": full_speed, "step_hz": 20.0, "direct": direct},
    )  # fmt: skip


def _raws(rng: random.Random, issued: Issued, edge: bool) -> list[tuple[float, float]]:
    """Deflections that end the trial: mostly towards the target, some in the dead zone or
    (``edge``) into the wall, stepped by the page's loop until it ends."""
    from torchcoadapt.serve.trial import Stepper

    s = Stepper(issued, 0.5)
    while not s.sim.done:
        dx, dy = issued.target[0] - s.pos[0], issued.target[1] - s.pos[1]
        n = math.hypot(dx, dy)
        kind = rng.random()
        if kind < 0.1:
            raw = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1))  # in the dead zone
        elif kind < 0.15:
            raw = (0.0, 0.0)
        elif edge and s.t < 5:
            raw = (-0.9, rng.uniform(-0.3, 0.3))  # into the left wall
        else:
            g = rng.uniform(0.3, 1.0)
            raw = (g * dx / n + rng.gauss(0, 0.2), g * dy / n + rng.gauss(0, 0.2))
            m = math.hypot(*raw)
            raw = (raw[0] / m, raw[1] / m) if m > 1 else raw
        s.step(raw)
    return s.sim.raw


@pytest.mark.parametrize("direct", [False, True])
@pytest.mark.parametrize("full_speed", [True, False])
def test_the_vectorised_replay_is_the_stepped_one_bit_for_bit(direct, full_speed, monkeypatch) -> None:
    import torchcoadapt.serve.trial as trial

    stepped = []  # the trials the replay hands to the stepped loop (a clamp, the screen's edge)
    monkeypatch.setattr(trial, "simulate", lambda i, r, g: stepped.append(i) or simulate(i, r, g))
    rng = random.Random(11 + 2 * direct + full_speed)
    checked = 0
    for j in range(60):
        edge = j % 5 == 0
        issued = _issued(rng, clamp=j % 7 == 3, direct=direct, full_speed=full_speed, edge=edge)
        raws = _raws(rng, issued, edge)
        want, have = simulate(issued, raws, 0.7), replay(issued, raws, 0.7)
        assert have == want  # every list of the dataclass, exactly
        checked += len(raws)
    assert checked > 1000
    clamps = sum(i.clamp for i in stepped)
    # every clamp trial stepped; of the 51 others, those the edge stopped (12-17 with these seeds),
    # the rest (most) vectorised
    assert clamps == 9 and 5 <= len(stepped) - clamps <= 20


def test_the_replay_refuses_what_the_stepped_one_refuses() -> None:
    rng = random.Random(3)
    issued = _issued(rng, clamp=False, direct=True, full_speed=True, edge=False)
    raws = _raws(rng, issued, False)
    with pytest.raises(ValueError, match="has ended"):
        replay(issued, [*raws, (0.5, 0.5)], 0.5)  # a step after the end
    with pytest.raises(ValueError, match="neither reached"):
        replay(issued, raws[:-1], 0.5)  # short of the end


def test_the_noise_vectorised_is_the_generators_bit_for_bit() -> None:
    for s_a, s_b in [(0, 0), (1, 2**32 - 1), (123456789, 987654321), (2**32 - 1, 2**31)]:
        u1, u2 = uniform_pairs(s_a, s_b, 300)
        g1, g2 = gaussian_pairs(s_a, s_b, 300)
        assert list(zip(g1.tolist(), g2.tolist(), strict=True)) == [
            gaussian_pair(s_a, s_b, t) for t in range(300)
        ]
        assert list(zip(u1.tolist(), u2.tolist(), strict=True)) == [
            uniform_pair(s_a, s_b, t) for t in range(300)
        ]


def _reference(policy: RotationPolicy, trials, T: int) -> dict[str, list[float]]:
    """psi, the return and G(PO)MDP's sums per trial, from the equations (float64 loops)."""
    theta = float(policy.theta.detach()[0])
    s1, s2 = (float(v) for v in policy.sigma)
    c, s = math.cos(theta), math.sin(theta)
    # M = [[c, s], [-s, c]] (RotationPolicy.matrix_entries); dM/dtheta = [[-s, c], [-c, -s]]
    psi, rho, c_rho, c2 = [], [0.0] * T, [0.0] * T, [0.0] * T
    for _, sim in trials:
        cum, total = 0.0, 0.0
        for t in range(T):
            if t < sim.steps:
                (x1, x2), (a1, a2) = sim.x[t], sim.a[t]
                e1, e2 = a1 - (c * x1 + s * x2), a2 - (-s * x1 + c * x2)
                cum += e1 / s1**2 * (-s * x1 + c * x2) + e2 / s2**2 * (-c * x1 - s * x2)
                r = sim.reward[t] * sim.discount[t]
                total += r
            else:
                r = 0.0
            rho[t] += r
            c_rho[t] += cum * r
            c2[t] += cum * cum
        psi.append(cum)
    return {"psi": psi, "rho": rho, "c_rho": c_rho, "c2": c2}


def test_the_batchs_rollout_is_its_trials_from_the_equations() -> None:
    rng = random.Random(8)
    policy = RotationPolicy(theta0_deg=7.0, sigma=(0.15, 0.2))
    th = float(policy.theta.detach()[0])
    trials = []
    for j in range(12):
        issued = _issued(rng, clamp=j == 4, direct=False, full_speed=True, edge=j == 6)
        sig = tuple(float(v) for v in policy.sigma)
        issued.M = (math.cos(th), math.sin(th), -math.sin(th), math.cos(th))
        issued.sigma = sig  # type: ignore[assignment]
        raws = _raws(rng, issued, j == 6)
        trials.append((issued, replay(issued, raws, 0.3)))
    T = 80
    roll = batch_rollout(policy, trials, 0.3, True, T)
    ref = _reference(policy, trials, T)
    assert roll.psi.shape == (1, 12, 1) and roll.steps.tolist() == [[sim.steps for _, sim in trials]]
    assert roll.psi[0, :, 0].tolist() == pytest.approx(ref["psi"], rel=1e-12, abs=1e-12)
    assert roll.ret[0].tolist() == pytest.approx([sim.ret for _, sim in trials], abs=0)
    ss = roll.step_sums
    assert ss.n == 12
    assert ss.rho[0].tolist() == pytest.approx(ref["rho"], rel=1e-12, abs=1e-12)
    assert ss.c_rho[0, :, 0].tolist() == pytest.approx(ref["c_rho"], rel=1e-10, abs=1e-12)
    assert ss.c2[0, :, 0].tolist() == pytest.approx(ref["c2"], rel=1e-10, abs=1e-12)
