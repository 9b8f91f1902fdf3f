"""Output paths checked before any work, sizes checked before they are allocated, and values that
cannot make a run refused in one line: figures, estimator_study, peers, bench, plots and the
Gymnasium env (torchcoadapt/gym.py). Each case of the adversarial pass that printed a traceback,
hung, blew up or wrote nonsense is a regression test here."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from torchcoadapt import bench, estimator_study, figures, plots
from torchcoadapt.config.schema import ConfigError
from torchcoadapt.records import rundir

Cli = Callable[..., tuple[int, str]]
HUGE = str(2**50)
"""A size of trials no machine holds (2^50 x 1 KiB)."""


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any app's work started (a refusal must come before it): the test fails."""

    def started(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the work started before the command was refused")

    monkeypatch.setattr(figures, "make_figures", started)
    monkeypatch.setattr(estimator_study, "run_study", started)
    monkeypatch.setattr(bench, "run", started)
    monkeypatch.setattr(plots, "plot_theta", started)
    pytest.importorskip("gymnasium")
    from torchcoadapt import peers

    monkeypatch.setattr(peers, "run_all", started)


# --- figures -------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigmas", ["inf", "nan", "-0.1", "0", "0.1,inf", "1e300"])
def test_figures_sigmas_that_cannot_make_a_policy_are_refused(
    sigmas: str, tmp_path: Path, cli: Cli, one_line: Any, no_work: None, capped: Any
) -> None:
    """``figures sigmas=inf`` was a traceback, after Fig. 4 had been run."""
    out = tmp_path / "figs"
    with capped(30):
        code, text = cli(figures, "fig=5", "debug=smoke", f"sigmas={sigmas}", f"out={out}")
    one_line(code, text)
    assert "sigmas" in text and "must be a comma list of numbers in [1e-06, 1e+06]" in text
    assert not out.exists()


@pytest.mark.parametrize("gammas", ["inf", "nan", "-0.5", "1.5"])
def test_figures_gammas_outside_0_1_are_refused(gammas: str, tmp_path: Path, cli: Cli, one_line: Any) -> None:
    out = tmp_path / "figs"
    code, text = cli(figures, "fig=4", "debug=smoke", f"gammas={gammas}", f"out={out}")
    one_line(code, text)
    assert "gammas" in text and not out.exists()


@pytest.mark.parametrize("app", [figures, estimator_study], ids=["figures", "estimator_study"])
def test_an_out_that_is_a_file_or_under_one_is_refused_before_any_work(
    app: Any, tmp_path: Path, cli: Cli, one_line: Any, snapshot: Any, no_work: None
) -> None:
    afile = tmp_path / "notes.txt"
    afile.write_text("the user's")
    before = snapshot(tmp_path)
    for out, says in [(afile, "is a file"), (afile / "sub", "cannot create")]:
        code, text = cli(app, "debug=smoke", f"out={out}")
        one_line(code, text)
        assert says in text, text
        assert snapshot(tmp_path) == before


def test_estimator_study_refuses_a_directory_that_holds_its_study(
    tmp_path: Path, cli: Cli, one_line: Any, snapshot: Any, no_work: None
) -> None:
    out = tmp_path / "study"
    out.mkdir()
    (out / rundir.MARKER).write_text("estimator_study\n")
    (out / "study.json").write_text('{"the": "first study"}\n')
    before = snapshot(tmp_path)
    code, text = cli(estimator_study, "part=fixed", "debug=smoke", f"out={out}")
    one_line(code, text)
    assert "already holds study.json" in text
    assert snapshot(tmp_path) == before


# --- bench ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "option",
    [
        ("--min-time", "inf"),
        ("--min-time", "nan"),
        ("--min-time", "-1"),
        ("--min-time", "1e300"),
        ("--train-timeout", "inf"),
        ("--train-timeout", "nan"),
        ("--train-timeout", "0"),
    ],
    ids=lambda o: " ".join(o),
)
def test_bench_times_that_never_end_are_refused(
    option: tuple[str, str], tmp_path: Path, cli: Cli, one_line: Any, capped: Any
) -> None:
    """``bench --min-time inf`` hung: a repeat that must last forever."""
    out = tmp_path / "b" / "bench.json"
    with capped(30):  # a hang raises TimeoutError
        code, text = cli(
            bench, "--sizes", "16", "--engines", "generic", "--train", *option, "--out", str(out)
        )
    one_line(code, text)
    assert f"{option[0]}=" in text and "is not allowed" in text and "seconds in" in text, text
    assert not out.parent.exists()


def test_bench_sizes_that_cannot_fit_in_memory_are_refused(
    tmp_path: Path, cli: Cli, one_line: Any, capped: Any, no_work: None
) -> None:
    out = tmp_path / "bench.json"
    with capped(30):  # a blowup raises MemoryError
        code, text = cli(bench, "--sizes", "16", HUGE, "--train", "--out", str(out))
    one_line(code, text)
    assert f"--sizes {HUGE} needs about" in text and "make it smaller" in text
    assert not out.exists()


def test_bench_out_is_checked_before_any_work(
    tmp_path: Path, cli: Cli, one_line: Any, snapshot: Any, no_work: None
) -> None:
    """An --out that was a file (or a directory) was found only after the benchmark had run."""
    (tmp_path / "dir").mkdir()
    (tmp_path / "afile").write_text("the user's")
    train_run = tmp_path / "run"
    train_run.mkdir()
    (train_run / rundir.MARKER).write_text("train\n")
    before = snapshot(tmp_path)
    for out, says in [
        (tmp_path / "dir", "is a directory: --out must name the JSON file"),
        (tmp_path / "afile" / "bench.json", "is a file, not a directory"),
        (train_run / "bench.json", "holds a train run"),
    ]:
        code, text = cli(bench, "--quick", "--train", "--out", str(out))
        one_line(code, text)
        assert says in text, text
        assert snapshot(tmp_path) == before


# --- peers ---------------------------------------------------------------------------------------

PEERS = ("--agents", "reinforce", "--seeds", "1", "--max-steps", "50", "--no-progress", "human=ideal")


def test_peers_out_is_checked_before_any_work(
    tmp_path: Path, cli: Cli, one_line: Any, snapshot: Any, no_work: None
) -> None:
    from torchcoadapt import peers

    afile = tmp_path / "afile"
    afile.write_text("the user's")
    done = tmp_path / "done"
    done.mkdir()
    (done / rundir.MARKER).write_text("peers\n")
    (done / "results.json").write_text("{}\n")
    before = snapshot(tmp_path)
    for out, says in [
        (afile, "is a file, not a directory"),
        (afile / "sub", "cannot create"),
        (done, "already holds results.json of an earlier peers run"),
    ]:
        code, text = cli(peers, *PEERS, "--out", str(out))
        one_line(code, text)
        assert says in text, text
        assert snapshot(tmp_path) == before


def test_peers_eval_states_that_cannot_fit_in_memory_are_refused(
    tmp_path: Path, cli: Cli, one_line: Any, capped: Any, no_work: None
) -> None:
    from torchcoadapt import peers

    out = tmp_path / "peers"
    with capped(30):
        code, text = cli(peers, *PEERS, "--eval-states", HUGE, "--out", str(out))
    one_line(code, text)
    assert f"--eval-states={HUGE} needs about" in text and not out.exists()


# --- plots ---------------------------------------------------------------------------------------


def _summary(run: Path, **fields: Any) -> Path:
    run.mkdir(parents=True)
    curves = {"theta_deg_mean": [1.0, 2.0], "theta_deg_std": [0.1, 0.1]}
    doc = {"population": 2, "updates": 2, "optimum_deg": -10.0, "curves": curves, **fields}
    (run / "summary.json").write_text(json.dumps({k: v for k, v in doc.items() if v is not None}))
    return run


@pytest.mark.parametrize(
    "fields, says",
    [
        ({"optimum_deg": None}, "the summary has no 'optimum_deg'"),
        ({"theta0_deg": "x"}, "theta0_deg should be a finite number"),
        ({"theta0_deg": [1]}, "theta0_deg should be a finite number"),
    ],
)
def test_plots_a_summary_without_what_it_draws_is_refused(
    fields: dict[str, Any], says: str, tmp_path: Path, cli: Cli, one_line: Any
) -> None:
    """A summary without its optimum was a KeyError traceback."""
    run = _summary(tmp_path / "run", **fields)
    code, text = cli(plots, str(run))
    one_line(code, text)
    assert says in text and not (run / "theta.png").exists()


def test_plots_out_a_directory_is_refused_not_written_beside_it(
    tmp_path: Path, cli: Cli, one_line: Any, snapshot: Any, no_work: None
) -> None:
    """``plots --out <dir>`` wrote ``<dir>.png``: a directory (or a name that is no .png file) is
    refused; so is an --out under a file or in another app's run."""
    run = _summary(tmp_path / "run")
    (tmp_path / "figs").mkdir()
    (tmp_path / "afile").write_text("the user's")
    play = tmp_path / "play"
    play.mkdir()
    (play / rundir.MARKER).write_text("play\n")
    before = snapshot(tmp_path)
    for out, says in [
        (tmp_path / "figs", "must name a .png file (not a directory)"),
        (tmp_path / "new-folder", "must name a .png file (not a directory)"),
        (tmp_path / "afile" / "theta.png", "is a file, not a directory"),
        (play / "theta.png", "holds a play run"),
    ]:
        code, text = cli(plots, str(run), "--out", str(out))
        one_line(code, text)
        assert says in text, text
        assert snapshot(tmp_path) == before
        assert not Path(f"{out}.png").exists()


def test_plots_writes_inside_a_folder_it_is_given_a_file_of(tmp_path: Path, cli: Cli) -> None:
    run = _summary(tmp_path / "run")
    out = tmp_path / "figs" / "theta.png"
    code, text = cli(plots, str(run), "--out", str(out))
    assert code == 0, text
    assert out.read_bytes().startswith(b"\x89PNG") and sorted(p.name for p in out.parent.iterdir()) == [
        "theta.png"
    ]


# --- the Gymnasium env ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gym_cfg() -> Any:
    pytest.importorskip("gymnasium")
    from torchcoadapt.config.compose import compose_training

    return compose_training(["human=ideal"])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_gym_action_raises_a_clear_value_error(gym_cfg: Any, bad: float) -> None:
    """A NaN action returned a NaN observation with reward 0."""
    from torchcoadapt.gym import ReachEnv, ReachVectorEnv

    env = ReachEnv(cfg=gym_cfg)
    env.reset(seed=0)
    before = env.batch.state
    with pytest.raises(
        ValueError, match=r"action \[.*\] is not allowed: an action must be two finite numbers"
    ):
        env.step(np.array([bad, 0.0], np.float32))
    assert env.batch.state is before  # nothing was stepped
    obs, reward, *_ = env.step(np.array([0.1, 0.0], np.float32))  # the env goes on
    assert np.isfinite(obs).all() and np.isfinite(reward)
    envs = ReachVectorEnv(3, cfg=gym_cfg)
    envs.reset(seed=0)
    actions = np.zeros((3, 2), np.float32)
    actions[1, 1] = bad
    with pytest.raises(ValueError, match="must be two finite numbers"):
        envs.step(actions)


def test_gym_num_envs_that_cannot_fit_in_memory_are_refused(gym_cfg: Any, capped: Any) -> None:
    import gymnasium as gym

    from torchcoadapt.gym import ENV_ID, ReachVectorEnv

    with capped(30):  # a blowup raises MemoryError
        with pytest.raises(ConfigError, match=rf"num_envs={HUGE} needs about .* make it smaller"):
            ReachVectorEnv(int(HUGE), cfg=gym_cfg)
        with pytest.raises(ConfigError, match="needs about"):
            gym.make_vec(ENV_ID, num_envs=int(HUGE), cfg=gym_cfg)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
            ReachVectorEnv(bad, cfg=gym_cfg)  # type: ignore[arg-type]


def test_a_gym_screen_whose_starts_all_lie_inside_the_target_ends_in_one_error(
    gym_cfg: Any, capped: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """gym's ``_draw`` looped forever on such a screen; the schema refuses one, and the env bounds its
    redraws too (here every draw of the task is made to start inside its target)."""
    from torchcoadapt import gym as tca_gym

    env = tca_gym.ReachEnv(cfg=gym_cfg)
    reset = env.batch.task.reset

    def inside(P: int, N: int, generator: Any) -> Any:
        s = reset(P, N, generator)
        return type(s)(pos=s.target.clone(), target=s.target, done=s.done | True, steps=s.steps)

    monkeypatch.setattr(env.batch.task, "reset", inside)
    monkeypatch.setattr(tca_gym, "MAX_REDRAWS", 50)
    with capped(30), pytest.raises(ConfigError, match="50 draws left a start inside its target"):
        env.reset(seed=0)
