"""The interactive session, headless: synthetic keyboard, mouse and gamepad events drive real trials."""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys

import pytest
import torch
from conftest import ROOT
from session_files import play_cfg

from torchcoadapt.config.schema import ConfigError, to_play_config
from torchcoadapt.model.estimators import reinforce
from torchcoadapt.model.policy import paper_score
from torchcoadapt.records.session import read_session


@pytest.fixture
def pg(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    return pytest.importorskip("pygame")


def table1_cfg(*overrides: str):
    """play's shrunk config with the paper's estimator and rate (Table 1: REINFORCE, gamma 0.5, lr 0.1), whose
    updates _check_updates recomputes from the recorded steps."""
    return play_cfg("estimator=reinforce", "estimator.gamma=0.5", "optim.lr=0.1", *overrides)


def _direction(frame) -> tuple[float, float]:
    d = frame.target - frame.pos
    n = float(torch.linalg.vector_norm(d))
    return float(d[0]) / n, float(d[1]) / n


def _check_motion(session, sigma: float = 0.1) -> None:
    """Every step: x is the twisted command, a is the policy's sample around R(theta) x, the object
    moved by a; every trial ended on reaching its target."""
    b = math.radians(session.env["bias_deg"])
    for tr in session.trials:
        th = math.radians(tr.theta_deg)
        for t in range(tr.steps):
            (ux, uy), (xx, xy) = tr.u[t].tolist(), tr.x[t].tolist()
            assert (xx, xy) == pytest.approx(
                (math.cos(b) * ux + math.sin(b) * uy, -math.sin(b) * ux + math.cos(b) * uy)
            )
            mu = (math.cos(th) * xx + math.sin(th) * xy, -math.sin(th) * xx + math.cos(th) * xy)
            assert max(abs(tr.a[t, 0] - mu[0]), abs(tr.a[t, 1] - mu[1])) < 6 * sigma  # 6 standard deviations
            assert tr.pos[t + 1].tolist() == pytest.approx((tr.pos[t] + tr.a[t]).clamp(0.5, 19.5).tolist())
        dist = torch.linalg.vector_norm(tr.pos - tr.target, dim=-1)  # (T + 1,)
        assert tr.reached and dist[-1] <= 1.0 and bool((dist[:-1] > 1.0).all())


def _return(tr, gamma: float) -> torch.Tensor:
    """sum over the steps with a command of gamma^n r_t, n the commanded steps before t."""
    commanded = (tr.x != 0).any(-1)  # (T,)
    n = torch.cumsum(commanded.long(), 0) - commanded.long()  # (T,)
    return (tr.reward * gamma ** n.double() * commanded).sum()


def _check_updates(session, n: int, gamma: float = 0.5, applied: bool = True) -> None:
    """An update after every n trials, its g recomputed from the recorded steps as Table 1 says."""
    trials, updates = session.trials, session.updates
    assert [u["after_trial"] for u in updates] == list(range(n - 1, len(trials), n))
    for j, up in enumerate(updates):
        batch = trials[j * n : (j + 1) * n]
        assert {tr.theta_deg for tr in batch} == {up["theta_deg_before"]}  # theta is fixed within a batch
        f64 = torch.float64
        psi = torch.stack(
            [
                paper_score(tr.a, tr.x, torch.tensor(math.radians(tr.theta_deg), dtype=f64), (0.1, 0.1)).sum()
                for tr in batch
            ]
        )  # (N,)
        # The return counts the steps with a command: a step with x = 0 adds nothing and does not
        # advance the discount (n: the commanded steps before it).
        ret = torch.stack([_return(tr, gamma) for tr in batch])  # (N,)
        g = reinforce(psi.reshape(1, n, 1), ret.reshape(1, n)).grad  # (1, 1)
        assert up["grad"] == pytest.approx(g[0].tolist(), rel=1e-9)
        assert up["applied"] is applied
        after = up["theta_deg"] - up["theta_deg_before"]
        assert after == (pytest.approx(math.degrees(0.1 * g[0, 0].item())) if applied else 0.0)
        if (j + 1) * n < len(trials):
            assert trials[(j + 1) * n].theta_deg == up["theta_deg"]


def test_keyboard_session_moves_reaches_updates_and_records(pg, tmp_path):
    from torchcoadapt.play import play

    keys8 = [{pg.K_RIGHT}, {pg.K_RIGHT, pg.K_UP}, {pg.K_UP}, {pg.K_LEFT, pg.K_UP}, {pg.K_LEFT},
             {pg.K_LEFT, pg.K_DOWN}, {pg.K_DOWN}, {pg.K_RIGHT, pg.K_DOWN}]  # fmt: skip
    held: set[int] = set()
    started = []

    def steer(frame):
        nonlocal held
        if frame.phase == "instructions" and not started:
            pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_SPACE))
            started.append(True)
        if frame.phase != "trial":
            return
        dx, dy = _direction(frame)
        want = keys8[round(math.atan2(dy, dx) / (math.pi / 4)) % 8]
        for key in held - want:
            pg.event.post(pg.event.Event(pg.KEYUP, key=key))
        for key in want - held:
            pg.event.post(pg.event.Event(pg.KEYDOWN, key=key))
        held = set(want)

    summary = play(table1_cfg("play.input=keyboard", "play.instructions=true"), tmp_path, on_frame=steer)
    s = read_session(tmp_path / "session.jsonl")
    assert (
        started
        and summary["trials"] == 4
        and summary["reason"] == "completed"
        and s.end["reason"] == "completed"
    )
    for tr in s.trials:  # the held keys: one of 8 directions, at full speed
        d = tr.target[None] - tr.pos[:-1]  # (T, 2)
        k = torch.round(torch.atan2(d[:, 1], d[:, 0]) / (math.pi / 4)) * (math.pi / 4)
        expected = torch.stack([torch.cos(k), torch.sin(k)], -1)
        assert torch.allclose(tr.raw, expected, atol=1e-12) and torch.allclose(tr.u, expected, atol=1e-12)
    _check_motion(s)
    _check_updates(s, 2)
    assert summary["updates"] == 2 and summary["theta_deg"] == s.updates[-1]["theta_deg"] != 0.0
    assert (tmp_path / "summary.json").is_file()


def test_mouse_is_a_virtual_joystick_from_where_the_button_went_down(pg, tmp_path):
    from torchcoadapt.play import play

    pressed = []

    def drag(frame):
        if frame.phase != "trial" or (frame.trial == 0 and frame.t == 0):
            return  # nothing pressed on the very first step
        if not pressed:
            pg.event.post(pg.event.Event(pg.MOUSEBUTTONDOWN, pos=(70, 70), button=1))
            pressed.append(True)
        dx, dy = _direction(frame)  # 1.5 full deflections: clipped to 1
        pg.event.post(pg.event.Event(pg.MOUSEMOTION, pos=(70 + round(120 * dx), 70 - round(120 * dy))))

    play(play_cfg("play.input=mouse", "play.mouse_radius_px=80", "play.trials=2"), tmp_path, on_frame=drag)
    s = read_session(tmp_path / "session.jsonl")
    assert s.trials[0].u[0].tolist() == [0.0, 0.0] and s.trials[0].raw[0].tolist() == [0.0, 0.0]
    for k, tr in enumerate(s.trials):
        first = 1 if k == 0 else 0
        d = tr.target[None] - tr.pos[first:-1]
        err = torch.rad2deg(torch.atan2(tr.raw[first:, 1], tr.raw[first:, 0]) - torch.atan2(d[:, 1], d[:, 0]))
        err = (err + 180) % 360 - 180
        assert err.abs().max() < 1.0  # pixel rounding of a 120 px offset
        assert torch.allclose(
            torch.linalg.vector_norm(tr.raw[first:], dim=-1), torch.ones(1, dtype=torch.float64)
        )
    _check_motion(s)


def test_gamepad_axes_give_a_proportional_command_past_the_dead_zone(pg, tmp_path):
    from torchcoadapt.play import GamepadInput, play

    def stick(frame):
        if frame.phase != "trial":
            return
        dx, dy = _direction(frame)
        deflection = 0.1 if (frame.trial == 0 and frame.t == 0) else 0.6  # 0.1: inside the dead zone
        pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=deflection * dx))
        pg.event.post(pg.event.Event(pg.JOYAXISMOTION, joy=0, instance_id=0, axis=1, value=-deflection * dy))

    cfg = table1_cfg("play.input=gamepad", "play.full_speed=false", "play.deadzone=0.15", "env.v_max=2.0")
    play(cfg, tmp_path, source=GamepadInput(pg, (0, 1)), on_frame=stick)
    s = read_session(tmp_path / "session.jsonl")
    first = s.trials[0]
    assert first.raw[0].norm().item() == pytest.approx(0.1) and first.u[0].tolist() == [0.0, 0.0]
    for k, tr in enumerate(s.trials):
        skip = 1 if k == 0 else 0
        d = tr.target[None] - tr.pos[skip:-1]
        expected = 2.0 * 0.6 * d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)  # v_max 0.6 (dx, dy)
        assert torch.allclose(tr.u[skip:], expected, atol=1e-9)
    _check_motion(s)
    _check_updates(s, 2)


def test_frozen_machine_logs_estimates_but_keeps_theta(pg, tmp_path):
    from torchcoadapt.play import play

    summary = play(table1_cfg("play.input=auto", "play.adapt=false", "policy.theta0_deg=3"), tmp_path)
    s = read_session(tmp_path / "session.jsonl")
    assert [tr.theta_deg for tr in s.trials] == pytest.approx([3.0] * 4)
    assert summary["theta_deg"] == pytest.approx(3.0)
    _check_updates(s, 2, applied=False)
    assert all(u["grad"][0] != 0.0 for u in s.updates)


def test_escape_ends_the_session_and_keeps_the_completed_trials(pg, tmp_path):
    from torchcoadapt.play import play

    def escape(frame):
        if frame.phase == "trial" and frame.trial == 1 and frame.t == 2:
            pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_ESCAPE))

    summary = play(play_cfg("play.input=auto"), tmp_path, on_frame=escape)
    s = read_session(tmp_path / "session.jsonl")
    assert summary["reason"] == "escape" and summary["interrupted"] and summary["trials"] == 1
    assert len(s.trials) == 1 and s.end == {"type": "end", "reason": "escape", "trials": 1}


def test_screenshot_shows_the_target_and_the_overlay_key_toggles_it_on(pg, tmp_path):
    from torchcoadapt.play import OVERLAY, TARGET, View, play

    shot = tmp_path / "docs" / "play.png"

    def toggle(frame):
        if frame.phase == "trial" and frame.trial == 0 and frame.t == 0:
            pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.K_o))

    cfg = play_cfg(
        "play.input=auto",
        "play.trials=2",
        f"play.screenshot={shot}",
        "play.screenshot_step=1",
        "play.overlay_key=o",
    )
    play(cfg, tmp_path, on_frame=toggle)
    image = pg.image.load(str(shot))
    s = read_session(tmp_path / "session.jsonl")
    target = View(20.0, 140).to_px(s.trials[-1].target)
    assert image.get_size() == (140, 140) and tuple(image.get_at(target))[:3] == TARGET
    overlay = {tuple(image.get_at((x, y)))[:3] for x in range(70, 140) for y in range(4, 24)}
    assert OVERLAY in overlay  # off by default, on after the key


def test_play_config_composes_and_refuses_bad_values(pg, tmp_path):
    for name in ("keyboard", "mouse", "gamepad", "auto"):
        assert to_play_config(play_cfg(f"play.input={name}")).play.input == name
    cfg = to_play_config(play_cfg())
    assert cfg.train.trials_per_update == 2 and cfg.env.bias_deg == 10.0 and cfg.play.adapt
    with pytest.raises(
        ConfigError, match=r"play.trials=0 is not allowed: play.trials must be an integer >= 1"
    ):
        to_play_config(play_cfg("play.trials=0"))
    with pytest.raises(ConfigError, match=r"unknown key play\.colour"):
        to_play_config(play_cfg("+play.colour=red"))
    from torchcoadapt.play import PlayError, play

    with pytest.raises(ConfigError, match=r"play\.overlay_key='nokey' is not allowed"):
        play(play_cfg("play.overlay_key=nokey"), tmp_path / "a")
    with pytest.raises(PlayError, match="no gamepad"):
        play(play_cfg("play.input=gamepad"), tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


KILL_MID_TRIAL = """
import os, signal, sys
sys.path.insert(0, "tests")
from session_files import play_cfg
from torchcoadapt.config.schema import register
from torchcoadapt.play import play

register()

def kill(frame):
    if frame.phase == "trial" and frame.trial == 2 and frame.t == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # no handler, no flush, no end line

play(play_cfg("play.input=auto", "play.trials=10"), sys.argv[1], on_frame=kill)
"""


def test_a_session_killed_mid_trial_leaves_every_completed_trial(pg, tmp_path):
    """SIGKILL in the middle of the third trial: the two completed trials read back whole."""
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
    done = subprocess.run(
        [sys.executable, "-c", KILL_MID_TRIAL, str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        timeout=120,
    )
    assert done.returncode == -signal.SIGKILL, done.stderr.decode()
    s = read_session(tmp_path / "session.jsonl")
    assert [tr.index for tr in s.trials] == [0, 1] and s.end is None and s.warnings == []
    assert all(tr.steps == len(tr.u) > 0 and tr.reached for tr in s.trials)
    assert len(s.updates) == 1  # trials_per_update=2: the update after trial 1 was written too


def test_cli_refuses_a_missing_gamepad_and_leaves_no_run_dir(pg, tmp_path, monkeypatch, capsys):
    """The Hydra entry point itself (in-process: no second interpreter to start)."""
    from torchcoadapt.play import main

    run_dir = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["torchcoadapt.play", "play.input=gamepad", f"hydra.run.dir={run_dir}"])
    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    try:
        with pytest.raises(SystemExit) as exit_info:
            main()
    finally:  # Hydra configured logging for its run: put it back
        for handler in root.handlers:
            if handler not in saved[0]:
                handler.close()
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no gamepad" in err and len(err.strip().splitlines()) == 1
    assert not run_dir.exists()


def test_the_console_says_what_the_session_is_for_and_where_theta_ended(pg, tmp_path):
    from pathlib import Path

    from torchcoadapt.play.cli import closing_line, purpose

    cfg = to_play_config(play_cfg("play.input=auto", "human=person", "estimator=gpomdp"))
    line = purpose(cfg)
    assert line.startswith("play: 4 reaches by the human model human=noisy with a 10 deg twist")
    assert "the machine learns theta by gpomdp every 2 trials" in line
    frozen = to_play_config(play_cfg("play.input=keyboard", "play.adapt=false"))
    assert "a person (keyboard)" in purpose(frozen) and "frozen at theta=0 deg (the control" in purpose(
        frozen
    )
    summary = {"trials": 4, "reason": "completed", "updates": 2, "theta_deg": -9.25, "optimum_deg": -10.0}
    assert closing_line(cfg, summary, Path("run")) == (
        "4 trials (completed), 2 updates: the machine's theta -9.25 deg, 0.75 deg from the optimum -10.0; "
        "session: run/session.jsonl"
    )
