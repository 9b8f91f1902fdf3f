"""Two learners at once: the derived stability boundary, the map runner, experiments, forgetting."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from tests.conftest import run_cli
from torchcoadapt import conf_dir
from torchcoadapt.coadapt import gather_maps, run_map
from torchcoadapt.config.schema import CoadaptConfig, ConfigError, to_config
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.theory import boundary_machine_lr, loop_gain, stability_margin
from torchcoadapt.train import train

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))


pytestmark = pytest.mark.usefixtures("one_thread")


def loop_matrix(retention: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """The linearised loop z' = (diag(D) - v 1^T) z, written out directly."""
    return np.diag(retention) - np.outer(gain, np.ones_like(gain))


def test_stability_margin_matches_the_eigenvalues() -> None:
    """margin < 1 exactly when every eigenvalue of the loop matrix is inside the unit circle."""
    rng = np.random.default_rng(0)
    agree = 0
    for _ in range(400):
        n = int(rng.integers(2, 4))
        D = rng.uniform(0.0, 1.0, n)
        v = rng.uniform(0.0, 1.5, n)
        eig = np.linalg.eigvals(loop_matrix(D, v))
        assert np.abs(eig.imag).max() < 1e-9  # the secular equation has only real roots
        rho = max(abs(eig))
        margin = float(stability_margin(torch.tensor(D), torch.tensor(v)))
        if abs(margin - 1) > 1e-6:
            assert (margin < 1) == (rho < 1), (D, v, margin, rho)
            agree += 1
    assert agree > 300


def test_boundary_has_an_eigenvalue_at_minus_one() -> None:
    G, A = 2.0, 0.99
    rates = torch.tensor([0.01, 0.1, 0.5, 1.0, 1.5], dtype=torch.float64)
    alpha = boundary_machine_lr(rates, "adaptive", G, a=A)
    for B, lr in zip(rates.tolist(), alpha.tolist(), strict=True):
        M = loop_matrix(np.array([A, 1.0]), np.array([B, lr * G]))
        assert min(np.linalg.eigvals(M).real) == pytest.approx(-1.0, abs=1e-9)
    # the notes' rule of thumb: B + alpha G of about 2
    assert float(rates[2] + alpha[2] * G) == pytest.approx(2.0, abs=0.02)
    # past the human's own limit B = 1 + A there is no stable machine rate
    assert math.isnan(float(boundary_machine_lr(torch.tensor([2.5]), "adaptive", G, a=A)[0]))


def small_map(make_cfg, *overrides: str) -> CoadaptConfig:
    """The map config ``python -m torchcoadapt.coadapt <overrides>`` would see, shrunk."""
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(
            config_name="coadapt",
            overrides=[
                "map.learners=2",
                "map.gain_trials=256",
                "train.trials_per_update=8",
                "map.figures_dir=",
                *overrides,
            ],
        )
    config = to_config(cfg, CoadaptConfig)
    assert isinstance(config, CoadaptConfig)
    return config


def test_a_pair_beyond_the_boundary_diverges_and_is_reported(make_cfg, tmp_path) -> None:
    """Inside the boundary the residual shrinks; beyond it the cell is flagged with a message and
    null metrics, and map.json holds no NaN (it is written with allow_nan=False)."""
    cfg = small_map(
        make_cfg,
        "map.machine_lr=[0.1,1.6]",
        "map.human_rate=[0.6]",
        "train.updates=12",
        "train.trials_per_update=16",
    )
    # margins with G ~ 2: 0.6/1.99 + 0.1 = 0.40 (stable), 0.6/1.99 + 1.6 = 1.90 (unstable, the
    # machine alone overshoots by a factor |1 - 3.2| a update). The stable cell's noise: ~1.4 deg
    # a update from the machine's estimate of 16 trials, ~1 deg from the human's error.
    out = run_map(cfg)
    stable, unstable = out["cells"][0][0], out["cells"][1][0]
    assert not stable["diverged"] and stable["abs_residual_deg"] < 5.0
    assert unstable["diverged"] and unstable["diverged_fraction"] == 1.0
    assert unstable["residual_deg"] is None and unstable["human_share"] is None
    assert any("machine lr 1.6" in m and "diverged" in m for m in out["messages"])
    assert out["boundary_machine_lr"][0] == pytest.approx((1 - 0.6 / 1.99) / out["loop_gain_G"] * 2)
    # the boundary's G is the machine's at the map's own N (16 trials an update), and map.json says so
    assert out["loop_gain_of"] == {"N": 16, "trials": 256, "estimator": "reinforce", "baseline": "optimal"}
    assert out["loop_gain_G"] == loop_gain(trials=256, N=16, seed=cfg.seed)[0]
    assert out["loop_gain_G"] != loop_gain(trials=256, seed=cfg.seed)[0]  # not the one-estimate G
    for curve in out["curves"].values():
        assert np.isfinite(np.array(curve)).all()
    write_json_atomic(tmp_path / "map.json", out)  # raises on NaN
    json.loads((tmp_path / "map.json").read_text())


def test_both_learning_shrinks_the_residual(make_cfg, tmp_path) -> None:
    cfg = make_cfg(
        "experiment=both_adaptive",
        "train.updates=15",
        "train.trials_per_update=16",
        "train.population=8",
        "log.tensorboard=false",
        f"hydra.run.dir={tmp_path}",
    )
    summary = train(cfg, tmp_path)
    curves = summary["curves"]
    # as the trials met them: the first update's trials met the machine at theta = 0 (its first
    # step comes after them), while on the person's clock the human learned from trial to trial
    assert curves["machine/compensation_deg"][0] == 0.0
    assert curves["task/residual_deg"][0] < 10.0
    assert abs(summary["tail"]["task/residual_deg"]) < 2.0  # from 10 deg; SE ~0.3 deg here
    assert summary["tail"]["human/compensation_deg"] > 0.5  # both took a share
    assert summary["tail"]["machine/compensation_deg"] > 0.5
    for tag in ("human/compensation_deg", "machine/compensation_deg", "task/residual_deg", "task/steps"):
        assert len(curves[tag]) == 15 and tag in summary["final"]
    s = summary
    total = s["final"]["human/compensation_deg"] + s["final"]["machine/compensation_deg"]
    # exact per learner; the population's circular means add up to within the spread's second order
    assert total + s["final"]["task/residual_deg"] == pytest.approx(10.0, abs=0.01)


def test_machine_forgetting_is_geometric(make_cfg, tmp_path) -> None:
    cfg = make_cfg(
        "optim.lr=0",
        "optim.decay=0.1",
        "policy.theta0_deg=-10",
        "train.updates=4",
        "log.tensorboard=false",
    )
    summary = train(cfg, tmp_path)
    expected = [-10 * 0.9**n for n in range(4)]  # the machine each update's trials met: before its step
    assert summary["curves"]["theta_deg_mean"] == pytest.approx(expected, rel=1e-9)
    assert summary["theta_deg_after"] == pytest.approx(-10 * 0.9**4, rel=1e-9)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes(make_cfg, name: str) -> None:
    cfg = to_config(make_cfg(f"experiment={name}", smoke=False))
    assert cfg.train.updates >= 100  # the experiment's own sizes
    assert to_config(make_cfg(f"experiment={name}")).train.updates == 3  # debug=smoke shrinks it
    if name == "human_alone":
        assert cfg.optim.lr == 0 and cfg.human.name == "adaptive"
    if name == "machine_alone":
        assert cfg.human.name == "ideal" and cfg.optim.lr == 0.1


def test_the_map_config_composes_and_refuses_other_humans(make_cfg) -> None:
    cfg = small_map(make_cfg)
    assert len(cfg.map.machine_lr) >= 6 and len(cfg.map.human_rate) >= 6
    assert cfg.human.name == "adaptive" and cfg.human.rates == "one"
    assert small_map(make_cfg, "human=pg").human.name == "pg"
    for bad in ("human=ideal", "human=adaptive"):
        with pytest.raises(ConfigError, match="adaptive_single"):
            small_map(make_cfg, bad)
    with pytest.raises(ConfigError, match=r"map\.learners"):
        small_map(make_cfg, "map.learners=0")


def test_map_chunks_gather_into_the_whole_map(make_cfg, tmp_path) -> None:
    """A map split into chunks of rows (jobs on a cluster) gathers into one map.json in row order;
    each chunk is exactly the map of its own rows drawn with seed + chunk."""
    rows = ("map.machine_lr=[0.1,0.3,1.6]", "map.human_rate=[0.3,0.6]", "train.updates=6")
    sweep = tmp_path / "sweep"
    chunks = [run_map(small_map(make_cfg, *rows, "map.chunks=2", f"map.chunk={c}")) for c in (0, 1)]
    for c, chunk in enumerate(chunks):
        write_json_atomic(sweep / f"{c}_map.chunk={c},map.chunks=2" / "map.json", chunk)
    assert [chunk["chunk"]["rows"] for chunk in chunks] == [[0, 2], [1]]
    alone = run_map(small_map(make_cfg, "map.machine_lr=[0.3]", *rows[1:], "seed=1"))  # chunk 1's row
    assert chunks[1]["cells"] == alone["cells"] and chunks[1]["curves"] == alone["curves"]

    whole = gather_maps(sweep)
    assert whole["machine_lr"] == [0.1, 0.3, 1.6] and "chunk" not in whole
    assert whole["cells"] == [chunks[0]["cells"][0], chunks[1]["cells"][0], chunks[0]["cells"][1]]
    assert [row[1] for row in whole["curves"]["human_deg"][-1]] == [
        chunks[0]["curves"]["human_deg"][-1][0][1],
        chunks[1]["curves"]["human_deg"][-1][0][1],
        chunks[0]["curves"]["human_deg"][-1][1][1],
    ]
    assert whole["messages"] and all(m.startswith("machine lr 1.6") for m in whole["messages"])
    assert whole["loop_gain_G"] == chunks[0]["loop_gain_G"] == chunks[1]["loop_gain_G"]

    (sweep / "1_map.chunk=1,map.chunks=2" / "map.json").unlink()
    with pytest.raises(ConfigError, match=r"chunks \[0\] found; a map of 2 chunks needs 0 .. 1"):
        gather_maps(sweep)
    other = run_map(small_map(make_cfg, *rows[:2], "train.updates=5", "map.chunks=2", "map.chunk=1"))
    write_json_atomic(sweep / "1_other" / "map.json", other)
    with pytest.raises(ConfigError, match=r"different maps \(.*updates"):
        gather_maps(sweep)
    with pytest.raises(ConfigError, match=r"map\.chunk=2 is not allowed"):
        small_map(make_cfg, "map.chunks=2", "map.chunk=2")


def test_map_cli_writes_the_map_and_its_figure(tmp_path) -> None:
    res = run_cli(
        "torchcoadapt.coadapt",
        "map.machine_lr=[0.2,1.6]",
        "map.human_rate=[0.3]",
        "map.learners=2",
        "map.gain_trials=256",
        "train.updates=6",
        "train.trials_per_update=8",
        f"map.figures_dir={tmp_path / 'figs'}",
        f"map.runs_dir={tmp_path / 'none'}",
        f"hydra.run.dir={tmp_path / 'run'}",
    )
    assert res.returncode == 0, res.stderr
    assert re.search(r"[12] of 4 pairs diverged .* in 1 of 2 cells", res.stderr + res.stdout)
    m = json.loads((tmp_path / "run" / "map.json").read_text())
    assert m["cells"][1][0]["diverged"] and not m["cells"][0][0]["diverged"]
    assert (tmp_path / "figs" / "coadapt_run.png").stat().st_size > 0  # named after the run dir


@pytest.mark.parametrize("name", ["human_alone", "both_adaptive", "forgetting_machine", "both_pg"])
def test_fixed_point_is_where_the_linear_loop_settles(make_cfg, name: str) -> None:
    """fixed_point() against iterating z' = M z + v r for each experiment's own rates."""
    from torchcoadapt.studies.theory import fixed_point, loop_states

    cfg = to_config(make_cfg(f"experiment={name}"))
    states = loop_states(cfg, 2.0)
    D = np.array([d for _, d, _ in states])
    v = np.array([g for _, _, g in states])
    z = np.zeros(len(states))
    for _ in range(20000):
        e = 10.0 - z.sum()
        z = D * z + v * e
    who = [w for w, _, _ in states]
    fp = fixed_point(states, 10.0)
    human = sum(x for w, x in zip(who, z, strict=True) if w == "human")
    assert fp["human"] == pytest.approx(human, abs=1e-6)
    assert fp["residual"] == pytest.approx(10.0 - z.sum(), abs=1e-6)
    if name == "forgetting_machine":  # who compensates: gain over forgetting on each side
        assert 0 < fp["human"] < fp["machine"] and fp["residual"] > 0


def test_map_cli_refuses_a_human_it_cannot_map(tmp_path) -> None:
    res = run_cli("torchcoadapt.coadapt", "human=ideal", f"hydra.run.dir={tmp_path / 'run'}")
    assert res.returncode == 2
    assert "adaptive_single" in res.stderr + res.stdout
    assert not (tmp_path / "run").exists()  # nothing half-written


def test_the_loop_gain_is_taken_at_the_runs_own_N(make_cfg, monkeypatch) -> None:
    """loop_gain_of measures G with the run's N and baseline: Table 1's estimate, its optimal
    baseline from the same N trials, averaged over trials // N updates."""
    from torchcoadapt.studies import theory

    cfg = to_config(
        make_cfg("estimator=gpomdp", "train.trials_per_update=20", "estimator.baseline=mean", smoke=False)
    )
    seen: dict[str, object] = {}
    monkeypatch.setattr(theory, "loop_gain", lambda *a, **k: seen.update(k) or (2.0, 0.1))
    theory.loop_gain_of(cfg, trials=400)
    assert seen["N"] == 20 and seen["baseline"] == "mean" and seen["trials"] == 400
    assert seen["estimator"] == "gpomdp"


def test_the_loop_gain_at_N_is_the_mean_of_the_per_update_estimates() -> None:
    """With N given, G is minus the mean of the updates' g(+delta) - g(-delta) over 2 delta."""
    from torchcoadapt.engines.chooser import rollout
    from torchcoadapt.model.estimators import reinforce
    from torchcoadapt.model.humans import IdealHuman
    from torchcoadapt.model.policy import RotationPolicy
    from torchcoadapt.model.task import ReachTask, TaskParams
    from torchcoadapt.studies.theory import loop_gain

    G, se = loop_gain(trials=200, N=20, seed=4)
    g = []
    for sign in (1, -1):
        policy = RotationPolicy(-10.0 + 2.0 * sign, (0.1, 0.1), population=10)
        batch = rollout(
            ReachTask(TaskParams()), IdealHuman(10), policy, 20, 0.5, torch.Generator().manual_seed(4)
        )
        g.append(reinforce(batch.psi, batch.ret, "optimal").grad[:, 0])
    want = -float((g[0] - g[1]).mean()) / (2 * math.radians(2.0))
    assert abs(G - want) <= 1e-9 * abs(want)
    assert se > 0


def test_the_loop_gain_of_another_estimator_is_its_own_steps_slope() -> None:
    """estimator=gpomdp: G is minus the mean slope of G(PO)MDP's per-update direction, from the
    step sums of the same trials (and not Table 1's)."""
    from torchcoadapt.engines.chooser import rollout
    from torchcoadapt.model.estimators import gpomdp, reinforce
    from torchcoadapt.model.humans import IdealHuman
    from torchcoadapt.model.policy import RotationPolicy
    from torchcoadapt.model.task import ReachTask, TaskParams

    G, _ = loop_gain(trials=200, N=20, seed=4, estimator="gpomdp")
    g, r = [], []
    for sign in (1, -1):
        policy = RotationPolicy(-10.0 + 2.0 * sign, (0.1, 0.1), population=10)
        batch = rollout(
            ReachTask(TaskParams()),
            IdealHuman(10),
            policy,
            20,
            0.5,
            torch.Generator().manual_seed(4),
            step_sums=True,
        )
        g.append(gpomdp(batch.step_sums, "optimal").direction[:, 0])
        r.append(reinforce(batch.psi, batch.ret, "optimal").grad[:, 0])
    want = -float((g[0] - g[1]).mean()) / (2 * math.radians(2.0))
    table1 = -float((r[0] - r[1]).mean()) / (2 * math.radians(2.0))
    assert abs(G - want) <= 1e-9 * abs(want)
    assert abs(G - table1) > 1e-6  # another estimator, another G
