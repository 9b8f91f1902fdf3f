"""``python -m torchcoadapt.fit``: a run's fit.json, and bad input refused in one line (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.conftest import run_cli
from tests.fit.conftest import ONE_RATE, TWO_RATE, simulated, write_session
from torchcoadapt.fit.app import main
from torchcoadapt.fit.simulate import made_up


def _refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    code = main(list(argv))
    captured = capsys.readouterr()
    assert code == 2, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err
    return lines[0]


def test_fit_json_of_a_simulated_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "s" / "session.jsonl", TWO_RATE)
    code = main([f"session={session}", "starts=4", "bootstrap=20", "seed=1"])
    out = capsys.readouterr().out
    assert code == 0
    result = json.loads((tmp_path / "s" / "fit" / "fit.json").read_text())
    assert set(result["models"]) == {"one_rate", "two_rate"}
    for entry in result["models"].values():
        assert {"params", "ci95", "loglik", "aic", "bic", "n_trials"} <= set(entry)
        assert set(entry["ci95"]) == set(entry["params"])
        assert entry["n_trials"] == 320
        assert entry["aic"] == pytest.approx(2 * entry["k"] - 2 * entry["loglik"])
        for low, high in entry["ci95"].values():
            assert low <= high
    two = result["models"]["two_rate"]["params"]
    assert {"a_fast", "b_fast", "a_slow", "b_slow", "execution_deg"} <= set(two)
    assert result["chosen"] == "two_rate"
    assert result["recommendation"]["optim_lr"] is None or result["recommendation"]["optim_lr"] > 0
    assert "optim_lr" in result["recommendation"]
    for name in ("fit.png", "residuals.png", "recommendation.png", "summary.txt"):
        assert (tmp_path / "s" / "fit" / name).is_file()
    assert "chosen: two_rate" in out
    # the true values inside the Wald intervals of a 320-trial A-B-clamp session
    ci = result["models"]["two_rate"]["ci95"]
    inside = [
        ci[k][0] <= TWO_RATE[k] <= ci[k][1] for k in ("a_fast", "b_fast", "a_slow", "b_slow", "execution_deg")
    ]
    assert sum(inside) >= 4, ci


def test_a_second_fit_replaces_its_own_files_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "session.jsonl", ONE_RATE)
    out = tmp_path / "out"
    args = [f"session={session}", f"out={out}", "starts=2", "bootstrap=0", "recommend=false", "figures=false"]
    assert main(args) == 0
    first = (out / "fit.json").read_text()
    assert main(args) == 0
    assert json.loads(first)["models"] == json.loads((out / "fit.json").read_text())["models"]
    said = capsys.readouterr().out
    assert "recommendation: not asked (recommend=false)" in said  # not "no rate on the grid met ..."
    assert "no rate on the grid" not in said and "optim.lr=" not in said


def test_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for key in ("session", "out", "models", "starts", "bootstrap", "seed", "state_noise"):
        assert key in text


def test_refuses_a_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "no such file" in _refused(capsys, f"session={tmp_path / 'nope.jsonl'}")


def test_refuses_another_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    foreign = tmp_path / "other.jsonl"
    foreign.write_text('{"format": "something.else", "version": 1}\n')
    assert "not a torchcoadapt session" in _refused(capsys, f"session={foreign}")
    csv = tmp_path / "data.csv"
    csv.write_text("trial,angle\n1,2\n")
    _refused(capsys, f"session={csv}")


def test_refuses_too_few_trials(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "session.jsonl", TWO_RATE, blocks=[(5, 0.0, False), (15, 30.0, False)])
    assert "too few trials" in _refused(capsys, f"session={session}")


def test_refuses_no_perturbation(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "session.jsonl", TWO_RATE, blocks=[(100, 0.0, False)])
    assert "no perturbation" in _refused(capsys, f"session={session}")


def test_refuses_only_clamps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "session.jsonl", TWO_RATE, blocks=[(100, 30.0, True)])
    assert "error clamp" in _refused(capsys, f"session={session}")


def test_refuses_non_finite_values(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A trial whose numbers are not finite is dropped by the session reader with a warning; a
    session with too few trials left is refused."""
    protocol = made_up([(10, 0.0, False), (30, 30.0, False)])
    y = torch.zeros(40, dtype=torch.float64)
    e = torch.full((40,), 5.0, dtype=torch.float64)
    path = write_session(tmp_path / "session.jsonl", protocol, y, e)
    lines = path.read_text().splitlines()
    bad = [i for i, line in enumerate(lines) if '"type": "step"' in line][3:]
    for i in bad:
        lines[i] = lines[i].replace('"reward": 0.0', '"reward": NaN')
    path.write_text("\n".join(lines) + "\n")
    _refused(capsys, f"session={path}")


def test_refuses_a_foreign_output_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = simulated(tmp_path / "run" / "session.jsonl", TWO_RATE)
    (tmp_path / "run" / "summary.json").write_text("{}")
    # out= the play run's own folder (it holds its session and summary): refused before any work,
    # naming the app whose run it is (the run-directory contract), and left as it was
    assert "holds a play run" in _refused(capsys, f"session={session}", f"out={tmp_path / 'run'}")
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["session.jsonl", "summary.json"]
    # a user's folder that no app wrote: refused unless empty, and left without a marker
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("x")
    assert "not empty" in _refused(capsys, f"session={session}", f"out={tmp_path / 'notes'}")
    assert [p.name for p in (tmp_path / "notes").iterdir()] == ["todo.txt"]
    (tmp_path / "file").write_text("x")
    assert "is a file" in _refused(capsys, f"session={session}", f"out={tmp_path / 'file'}")


@pytest.mark.parametrize(
    "arg",
    [
        "starts=0",
        "bootstrap=-1",
        "models=three_rate",
        "state_noise=maybe",
        "sesion=x",
        "level_deg=nan",
        "oops",
    ],
)
def test_refuses_bad_keys(arg: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, f"session={tmp_path / 'x.jsonl'}", arg)


def test_the_command_a_user_runs(tmp_path: Path) -> None:
    session = simulated(tmp_path / "session.jsonl", ONE_RATE)
    done = run_cli("torchcoadapt.fit", f"session={session}", "starts=2", "bootstrap=0", "recommend=false")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "fit" / "fit.json").is_file()
    bad = run_cli("torchcoadapt.fit", f"session={tmp_path / 'missing.jsonl'}")
    assert bad.returncode == 2
    assert bad.stderr.strip().startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1


def test_a_folder_of_participants_like_an_online_export(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``serve export`` writes ``<out>/<participant>/session.jsonl``: every one is fitted, in one batch."""
    export = tmp_path / "export"
    simulated(export / "p1" / "session.jsonl", TWO_RATE, seed=1)
    simulated(export / "p2" / "session.jsonl", TWO_RATE, seed=2)
    assert main([f"session={export}", "starts=4", "bootstrap=5", "recommend=false", "figures=false"]) == 0
    result = json.loads((export / "fit" / "fit.json").read_text())
    assert result["participants"] == 2 and len(result["per_participant"]) == 2
    assert result["models"]["two_rate"]["n_trials"] == 640
    each = [p["models"]["two_rate"]["params"]["b_fast"] for p in result["per_participant"]]
    assert result["models"]["two_rate"]["params"]["b_fast"] == pytest.approx(sum(each) / 2)
    capsys.readouterr()
