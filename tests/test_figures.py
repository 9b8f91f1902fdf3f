"""The figure and study commands end to end at a reduced size, their refusals, and their statistics."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import run_cli

from torchcoadapt import estimator_study, figures
from torchcoadapt.studies.curves import Curves

PNG = b"\x89PNG\r\n\x1a\n"


def test_figures_command_writes_every_figure(tmp_path) -> None:
    out = tmp_path / "figs"
    res = run_cli(
        "torchcoadapt.figures", "fig=all", "debug=smoke", "gammas=0,0.9", "sigmas=0.1", f"out={out}"
    )
    assert res.returncode == 0, res.stderr
    for k in (4, 5, 6, 7):
        assert (out / f"fig{k}.png").read_bytes().startswith(PNG)
    data = json.loads((out / "figures.json").read_text())
    assert list(data["fig4"]) == ["0", "0.9"] and list(data["fig5"]) == ["0.1"]
    theta = data["fig6_7"]["theta_deg"]
    assert len(theta["mean"]) == 3 + 1  # debug=smoke: 3 updates, plus the start
    assert all(lo <= m <= hi for lo, m, hi in zip(theta["p025"], theta["mean"], theta["p975"], strict=True))
    assert not list(out.glob(".*")), "a temporary file was left behind"


def test_study_command_end_to_end(tmp_path, capsys) -> None:
    out = tmp_path / "study"
    args = [
        "debug=smoke",
        "env.max_steps=20",
        "repeats=3",
        "estimators=reinforce,gpomdp,enac",
        "baselines=optimal",
    ]
    args.append(f"out={out}")
    assert estimator_study.main(args) == 0
    data = json.loads((out / "study.json").read_text())
    assert [f["theta_deg"] for f in data["fixed"]] == [0.0, -10.0]
    assert [r["estimator"] for r in data["converge"]["rows"]] == ["reinforce", "gpomdp", "enac"]
    assert data["converge"]["rows"][2]["lr"] > 100 * data["converge"]["rows"][0]["lr"]  # eNAC's lr x F_bar
    assert (out / "estimators.png").read_bytes().startswith(PNG)
    assert "| gpomdp | optimal |" in (out / "study.md").read_text()


@pytest.mark.parametrize(
    ("module", "arg", "message"),
    [
        (figures, "fig=8", "fig must be a comma list of 4, 5, 6, 7, all"),
        (figures, "figg=6", "unknown key figg (did you mean fig?)"),
        (figures, "--figg=6", "(did you mean --fig?)"),
        (figures, "gammas=0,2", "gammas must be"),
        (figures, "train.population=0", "train.population must be"),
        (figures, "train.updatez=3", "did you mean train.updates?"),
        (figures, "no_such_key=1", "unknown key no_such_key"),
        (figures, "fig", "'fig' is not allowed here"),
        (estimator_study, "estimators=ppo", "estimators must be"),
        (estimator_study, "part=some", "part must be a comma list of all, fixed, converge"),
        (estimator_study, "repeats=1", "repeats must be"),
        (estimator_study, "repeat=8", "(did you mean repeats?)"),
    ],
)
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, capsys, module, arg, message) -> None:
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        module.main([arg, "debug=smoke", f"out={out}"])
    (line,) = capsys.readouterr().err.splitlines()
    assert stop.value.code == 2 and line.startswith("error: ") and message in line, line
    assert not out.exists()


@pytest.mark.parametrize("module", [figures, estimator_study])
def test_the_help_page_is_plain_text_with_the_defaults_and_examples(module, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        module.main(["--help"])
    out = capsys.readouterr().out
    assert stop.value.code == 0 and "(default: " in out and "train.population=" in out
    assert out.split("examples:")[1].count(f"python -m torchcoadapt.{module.__name__.split('.')[-1]}") == 2
    assert not any(markup in out for markup in (":data:", ":func:", ":class:", "``"))


def test_band_is_the_mean_its_interval_and_the_learners_percentiles() -> None:
    x = torch.arange(1, 201, dtype=torch.float64).reshape(1, 200)  # one update, 200 learners 1..200
    b = figures.band(x)
    assert b["mean"] == [100.5]
    se = float(x.std()) / 200**0.5
    assert b["mean_hi"][0] - b["mean"][0] == pytest.approx(1.96 * se)
    assert b["p025"][0] == pytest.approx(5.975) and b["p975"][0] == pytest.approx(195.025)


def test_stays_within_counts_trials_until_theta_settles_for_good() -> None:
    theta = torch.tensor(
        [
            [0.0, 0.0, 0.0],
            [-9.0, -9.8, -9.0],
            [-9.9, -10.2, -10.3],
            [-10.1, -9.0, -10.1],
            [-10.0, -10.1, -10.0],
        ]
    )  # (U + 1 = 5, P = 3)
    trials = torch.tensor([[10, 10, 10], [20, 20, 20], [30, 30, 30], [40, 40, 40]])  # (U, P)
    c = Curves(theta_deg=theta, residual_deg=theta + 10, grad=torch.zeros(4, 3), trials=trials)
    used = c.stays_within(-10.0, 0.5)
    # learner 0 enters for good after update 2 (10 + 20); learner 1 leaves again at update 3;
    # learner 2 is inside from update 2 on.
    assert used.tolist() == [30.0, 100.0, 30.0]
    assert c.stays_within(-10.0, 0.5, min_stay=2).tolist() == [30.0, torch.inf, 30.0]
    theta[-1, 1] = -11.0  # now outside at the end
    assert torch.isinf(Curves(theta, theta + 10, torch.zeros(4, 3), trials).stays_within(-10.0, 0.5)[1])


def test_a_diverged_tail_is_said_not_printed() -> None:
    row = {"tail_rms_deg": 939777.6, "diverged_learners": 2, "tail_rms_deg_of_the_rest": None}
    assert estimator_study.tail_error(row, population=2) == "diverged"
    row = {"tail_rms_deg": 706.6, "diverged_learners": 1, "tail_rms_deg_of_the_rest": 3.951}
    assert estimator_study.tail_error(row, population=2) == "3.95 (1 of 2 diverged)"
    row = {"tail_rms_deg": 8.234, "diverged_learners": 0, "tail_rms_deg_of_the_rest": 8.234}
    assert estimator_study.tail_error(row, population=2) == "8.23"
