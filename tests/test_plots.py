"""The plotting commands: theta from update 0, whole-number ticks on trial and update axes."""

from __future__ import annotations

import json

import pytest

from torchcoadapt import analyze, plots


def _whole(values) -> bool:
    return all(float(v).is_integer() for v in values)


def test_theta_starts_at_theta0_on_update_0_with_whole_update_ticks(tmp_path) -> None:
    from tests.conftest import compose_config
    from torchcoadapt.train import train

    cfg = compose_config(["debug=smoke", "policy.theta0_deg=5", "log.tensorboard=false"])
    summary = train(cfg, tmp_path / "run")
    assert summary["theta0_deg"] == 5.0
    fig = plots.theta_figure(summary)
    ax = fig.axes[0]
    x, y = ax.lines[0].get_data()
    assert list(x) == [0, 1, 2, 3] and y[0] == 5.0 and y[-1] == pytest.approx(summary["theta_deg"])
    assert _whole(ax.get_xticks())  # 3 updates: matplotlib alone would tick 0.5, 1.5, ...
    assert plots.main([str(tmp_path / "run")]) == 0 and (tmp_path / "run" / "theta.png").is_file()


def test_a_summary_without_theta0_still_plots_from_update_1(tmp_path) -> None:
    summary = {"curves": {"theta_deg_mean": [-1.0, -2.0], "theta_deg_std": [0.1, 0.1]}}
    fig = plots.theta_figure({**summary, "population": 2, "optimum_deg": -10.0})
    assert list(fig.axes[0].lines[0].get_data()[0]) == [1, 2]


def test_analyze_ticks_trials_in_whole_numbers(tmp_path, monkeypatch) -> None:
    pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from session_files import play_cfg

    from torchcoadapt.play import play

    play(play_cfg("play.input=auto", "play.trials=3", "train.trials_per_update=2"), tmp_path)
    ticks = {}
    save = analyze.save_png

    def keep(fig, path, **kwargs):
        ticks[path.name] = fig.axes[-1].get_xticks() if path.name != "paths.png" else [0]
        save(fig, path, **kwargs)

    monkeypatch.setattr(analyze, "save_png", keep)
    analyze.analyze(tmp_path / "session.jsonl", tmp_path / "out")
    assert _whole(ticks["theta.png"]) and _whole(ticks["reach_times.png"])
    assert json.loads((tmp_path / "out" / "analysis.json").read_text())["trials"] == 3
