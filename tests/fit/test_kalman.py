"""The likelihood against a second implementation (statsmodels' state-space model) and against
the noise-free convolution, through both filters: the C kernel (with its forward-mode gradient)
and the torch loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcoadapt.fit import ckalman
from torchcoadapt.fit.kalman import deterministic_loglik, filter_eager, kalman_loglik, kalman_predict, states


@pytest.fixture(autouse=True, params=["c", "torch"])
def filter_in(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Every test runs through the C filter (where a compiler is here) and the torch one."""
    if request.param == "torch":
        monkeypatch.setenv("TORCHCOADAPT_FIT_TORCH", "1")
    elif (why := ckalman.unavailable_reason()) is not None:
        pytest.skip(f"no C filter here: {why}")
    return str(request.param)


def _data(N: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    e = 10 * torch.rand(N, generator=g, dtype=torch.float64) - 2
    y = torch.cumsum(0.2 * torch.randn(N, generator=g, dtype=torch.float64), 0)
    return y, e


def _statsmodels_loglik(a, b, q, r, y, e, mask=None) -> float:
    pytest.importorskip("statsmodels")
    from statsmodels.tsa.statespace.mlemodel import MLEModel

    y = np.asarray(y, dtype=float).copy()
    if mask is not None:
        y[~np.asarray(mask)] = np.nan  # statsmodels skips missing observations
    k = len(a)
    model = MLEModel(y, k_states=k, initialization="known", initial_state=np.zeros(k),
                     initial_state_cov=np.zeros((k, k)))  # fmt: skip
    model["design"] = np.ones((1, k))
    model["obs_cov"] = np.array([[r]])
    model["transition"] = np.diag(a)
    model["selection"] = np.eye(k)
    model["state_cov"] = np.diag(q)
    # x[n+1] = A x[n] + c[n]: statsmodels' state intercept c[:, n] enters between n and n + 1
    model["state_intercept"] = np.outer(b, np.asarray(e, dtype=float))
    return float(model.ssm.loglike())


CASES = [
    ((0.92, 0.99), (0.10, 0.035), (0.3, 0.05), 4.0),  # McDougle-like two rates
    ((0.59, 0.992), (0.21, 0.02), (0.01, 0.001), 1.0),  # Smith 2006-like
    ((0.0, 0.95), (0.0, 0.2), (0.0, 0.5), 9.0),  # one rate (empty fast state)
    ((0.5, 1.0), (0.4, 0.01), (1.0, 0.0), 0.25),  # a slow state that never forgets, no slow noise
]


@pytest.mark.parametrize("a, b, q, r", CASES)
def test_kalman_equals_statsmodels(a, b, q, r) -> None:
    pytest.importorskip("statsmodels")
    y, e = _data(300, seed=len(str(a)))
    t = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    ours = float(kalman_loglik(t(a), t(b), t(q), torch.tensor([r], dtype=torch.float64), y, e)[0])
    theirs = _statsmodels_loglik(a, b, q, r, y.numpy(), e.numpy())
    assert abs(ours - theirs) < 1e-8, (ours, theirs)


def test_kalman_equals_statsmodels_with_missing_hand_directions() -> None:
    pytest.importorskip("statsmodels")
    y, e = _data(200, seed=3)
    mask = torch.ones(200, dtype=torch.bool)
    mask[[0, 5, 6, 7, 100, 199]] = False
    a, b, q, r = (0.9, 0.99), (0.1, 0.03), (0.2, 0.02), 2.0
    t = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    yy = torch.where(mask, y, torch.nan)
    ours = float(kalman_loglik(t(a), t(b), t(q), t(r), yy, e, mask)[0])
    theirs = _statsmodels_loglik(a, b, q, r, y.numpy(), e.numpy(), mask.numpy())
    assert abs(ours - theirs) < 1e-8, (ours, theirs)


def test_batch_rows_are_independent_and_match_one_at_a_time() -> None:
    """Every start and participant in one batch gives each row's own likelihood."""
    P, N = 3, 120
    data = [_data(N, seed=s) for s in range(P)]
    y = torch.stack([d[0] for d in data])
    e = torch.stack([d[1] for d in data])
    S = 2 * P  # two starts per participant: row i is participant i % P
    g = torch.Generator().manual_seed(1)
    a = torch.stack([0.5 + 0.4 * torch.rand(S, generator=g, dtype=torch.float64),
                     0.95 + 0.04 * torch.rand(S, generator=g, dtype=torch.float64)], 1)  # fmt: skip
    b = 0.01 + 0.2 * torch.rand(S, 2, generator=g, dtype=torch.float64)
    q = 0.1 * torch.rand(S, 2, generator=g, dtype=torch.float64)
    r = 0.5 + torch.rand(S, generator=g, dtype=torch.float64)
    batch = kalman_loglik(a, b, q, r, y, e)
    for i in range(S):
        one = kalman_loglik(a[i : i + 1], b[i : i + 1], q[i : i + 1], r[i : i + 1], y[i % P], e[i % P])
        assert abs(float(batch[i]) - float(one[0])) < 1e-10


def test_no_state_noise_convolution_equals_filter() -> None:
    y, e = _data(400, seed=7)
    a = torch.tensor([[0.9, 0.995], [0.0, 0.97]], dtype=torch.float64)
    b = torch.tensor([[0.15, 0.02], [0.0, 0.1]], dtype=torch.float64)
    r = torch.tensor([1.5, 3.0], dtype=torch.float64)
    k = kalman_loglik(a, b, torch.zeros(2, 2, dtype=torch.float64), r, y, e)
    d = deterministic_loglik(a, b, r, y, e)
    assert torch.allclose(k, d, rtol=0, atol=1e-9)


def test_states_follow_the_two_rate_equations_written_out() -> None:
    """An independent recursion of x_f, x_s written here from Smith et al.'s equations."""
    _, e = _data(250, seed=11)
    af, bf, as_, bs = 0.92, 0.1, 0.99, 0.035
    xf = xs = 0.0
    expected = []
    for n in range(250):
        expected.append(xf + xs)
        xf, xs = af * xf + bf * float(e[n]), as_ * xs + bs * float(e[n])
    got = states(torch.tensor([[af, as_]]), torch.tensor([[bf, bs]]), e[None])[0]
    assert torch.allclose(got, torch.tensor(expected, dtype=torch.float64), atol=1e-10)
    # and the filter's one-step predictions at q = 0 are the same states
    _, mean, var = kalman_predict(torch.tensor([[af, as_]]), torch.tensor([[bf, bs]]), torch.zeros(1, 2),
                                  torch.tensor([2.0]), e * 0, e)  # fmt: skip
    assert torch.allclose(mean[0], got, atol=1e-10)
    assert torch.allclose(var[0], torch.full_like(var[0], 2.0))


def test_the_gradient_equals_autograd_through_the_torch_loop(filter_in: str) -> None:
    """The C kernel's forward-mode derivatives against autograd through the torch filter."""
    P, N = 2, 150
    data = [_data(N, seed=20 + s) for s in range(P)]
    y, e = torch.stack([d[0] for d in data]), torch.stack([d[1] for d in data])
    mask = torch.ones(P, N, dtype=torch.bool)
    mask[0, [3, 4, 90]] = False
    g = torch.Generator().manual_seed(4)
    a = torch.tensor([[0.6, 0.97], [0.0, 0.99], [0.9, 1.0], [0.3, 0.8]], dtype=torch.float64)
    b = torch.tensor([[0.2, 0.05], [0.0, 0.1], [0.1, 0.02], [0.3, 0.2]], dtype=torch.float64)
    q = 0.2 * torch.rand(4, 2, generator=g, dtype=torch.float64)
    q[1, 0] = 0.0
    r = torch.tensor([1.0, 2.0, 0.5, 4.0], dtype=torch.float64)
    grads = []
    for run in (kalman_loglik, lambda *t: filter_eager(*t)[0]):
        leaves = [t.clone().requires_grad_(True) for t in (a, b, q, r)]
        ll = run(*leaves, y, e, mask)
        grads.append(torch.autograd.grad(ll.sum(), leaves))
    for ours, theirs in zip(*grads, strict=True):
        assert torch.allclose(ours, theirs, rtol=1e-9, atol=1e-9), (ours - theirs).abs().max()
