"""The analysis command on recorded sessions: PNGs and numbers, truncated and foreign files."""

from __future__ import annotations

import json
import math

import pytest
import torch
from session_files import play_cfg, write_session

from torchcoadapt.analyze import heading_error_deg, main, normalised_path
from torchcoadapt.records.session import read_session

FIGURES = ("theta.png", "reach_times.png", "paths.png")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A session played by the ideal human through the real program (headless), 12 trials."""
    pg = pytest.importorskip("pygame")
    del pg
    mp = pytest.MonkeyPatch()
    mp.setenv("SDL_VIDEODRIVER", "dummy")
    mp.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    from torchcoadapt.play import play

    run_dir = tmp_path_factory.mktemp("session")
    play(play_cfg("play.input=auto", "play.trials=12", "train.trials_per_update=3"), run_dir)
    mp.undo()
    return run_dir / "session.jsonl"


def test_analyze_writes_its_pngs_and_numbers(recorded, tmp_path, capsys):
    out = tmp_path / "figs"
    assert main([f"session={recorded}", f"out={out}", "block=4"]) == 0
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000
    numbers = json.loads((out / "analysis.json").read_text())
    session = read_session(recorded)
    assert numbers["trials"] == 12 and numbers["updates"] == 4 and numbers["block"] == 4
    assert numbers["theta_deg_first"] == 0.0 and numbers["theta_deg_last"] == session.trials[-1].theta_deg
    assert numbers["steps_first"] == pytest.approx(sum(tr.steps for tr in session.trials[:4]) / 4)
    assert numbers["ended"] == "completed" and numbers["success_rate"] == 1.0
    assert "12 trials, 4 updates" in capsys.readouterr().out


def test_analyze_reads_a_truncated_session_with_a_warning(recorded, tmp_path, capsys):
    cut = tmp_path / "session.jsonl"
    data = recorded.read_bytes()
    cut.write_bytes(data[: data.rindex(b'{"type": "trial"') + 25])  # killed while writing a trial
    assert main([f"session={cut}"]) == 0  # default out: analysis/ beside the session
    err = capsys.readouterr().err
    assert "truncated last line" in err and "unfinished trial 11" in err
    assert json.loads((tmp_path / "analysis" / "analysis.json").read_text())["trials"] == 11
    assert all((tmp_path / "analysis" / name).is_file() for name in FIGURES)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["session=FOREIGN"], "not a torchcoadapt session file"),
        (["session=MISSING"], "no such file"),
        ([], "session=<path> is required"),
        (["session=X", "bins=3"], "unrecognized arguments: bins=3"),
        (["sesion=X"], "did you mean session?"),
        (["session=X", "block=0"], "block must be an integer >= 1"),
        (["session=EMPTYDIR"], "is a directory without a session.jsonl"),
    ],
)
def test_analyze_refuses_bad_input_and_writes_nothing(tmp_path, capsys, args, message):
    foreign = tmp_path / "notes.jsonl"
    foreign.write_text('{"run": 1, "loss": 0.5}\n')
    (tmp_path / "empty").mkdir()
    args = [
        a.replace("FOREIGN", str(foreign))
        .replace("MISSING", str(tmp_path / "none.jsonl"))
        .replace("EMPTYDIR", str(tmp_path / "empty"))
        for a in args
    ]
    try:
        code = main([*args, f"out={tmp_path / 'out'}"])
    except SystemExit as stop:
        code = stop.code
    (line,) = capsys.readouterr().err.splitlines()
    assert code == 2 and line.startswith("error: ") and message in line, line
    assert not (tmp_path / "out").exists() and not (tmp_path / "analysis").exists()


def test_analyze_takes_the_play_runs_directory(recorded, tmp_path, capsys):
    out = tmp_path / "figs"
    assert main([str(recorded.parent), f"out={out}"]) == 0
    assert json.loads((out / "analysis.json").read_text())["session"] == str(recorded)
    assert main([f"--session={recorded.parent}", f"out={tmp_path / 'again'}"]) == 0


def test_heading_error_and_normalised_path(tmp_path):
    s = read_session(write_session(tmp_path / "s.jsonl", [[0.0] * 3, [-10.0] * 3, [25.0, 0.0]]))
    assert heading_error_deg(s.trials[0]) == pytest.approx(0.0, abs=1e-9)
    # aiming -10 deg off the target at every step curves the path, each step is still -10 off
    assert heading_error_deg(s.trials[1]) == pytest.approx(-10.0)
    assert heading_error_deg(s.trials[2]) == pytest.approx(25.0 / 2)  # 25 then 0
    assert heading_error_deg(s.trials[2], steps=1) == pytest.approx(25.0)
    q = normalised_path(s.trials[0])  # (T + 1, 2): straight along +x towards (1, 0)
    assert q[0].tolist() == [0.0, 0.0] and torch.allclose(q[:, 1], torch.zeros(4, dtype=torch.float64))
    assert q[-1, 0].item() == pytest.approx(3 / 10)
    assert math.isnan(heading_error_deg(s.trials[0], steps=0))


def test_analyze_reports_plays_final_theta_with_the_last_update(recorded, tmp_path, capsys):
    # 12 trials, an update every 3: the last update follows the last trial
    played = json.loads((recorded.parent / "summary.json").read_text())
    session = read_session(recorded)
    assert session.updates[-1]["after_trial"] == session.trials[-1].index
    assert main([f"session={recorded}", f"out={tmp_path}"]) == 0
    numbers = json.loads((tmp_path / "analysis.json").read_text())
    assert numbers["theta_deg_final"] == pytest.approx(played["theta_deg"], abs=1e-12)
    assert numbers["theta_deg_final"] != numbers["theta_deg_last"]  # the last update moved theta
    assert f"-> {played['theta_deg']:+.2f} deg" in capsys.readouterr().out


def test_without_an_update_after_the_last_trial_the_final_theta_is_the_last_trials(recorded, tmp_path):
    from torchcoadapt.analyze import final_theta_deg

    lines = recorded.read_text().splitlines(keepends=True)
    cut = tmp_path / "session.jsonl"  # the session as it was before its last update
    cut.write_text("".join(line for line in lines if '"after_trial": 11' not in line))
    session = read_session(cut)
    assert final_theta_deg(session) == session.trials[-1].theta_deg
