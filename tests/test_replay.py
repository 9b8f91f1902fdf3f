"""The replay human: a recorded person's commands, open-loop, as ``human=replay``."""

from __future__ import annotations

import math

import pytest
import torch
from session_files import write_session

from torchcoadapt.config.schema import ConfigError, to_config
from torchcoadapt.model.humans import Observation
from torchcoadapt.model.replay import ReplayHuman
from torchcoadapt.records.session import read_session
from torchcoadapt.train import train


def _obs(pos, target):
    pos = torch.tensor(pos, dtype=torch.float64).reshape(1, -1, 2)
    target = torch.tensor(target, dtype=torch.float64).reshape(1, -1, 2)
    return Observation(pos=pos, target=target, live=torch.ones(pos.shape[:2], dtype=torch.bool))


def _angle_deg(v):
    return math.degrees(math.atan2(float(v[1]), float(v[0])))


def test_relative_replay_applies_the_recorded_aim_error_to_the_new_target(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[10.0, 20.0], [-30.0]], speed=0.5, v_max=2.0)
    human = ReplayHuman(read_session(path), population=1, v_max=1.0)
    g = torch.Generator().manual_seed(0)
    human.begin(2, g)
    # New trials: trial 0 aims at a target straight up, trial 1 at one to the left.
    obs = _obs([[0.0, 0.0], [5.0, 5.0]], [[0.0, 10.0], [0.0, 5.0]])
    u = human(obs, g)  # (1, 2, 2)
    assert _angle_deg(u[0, 0]) == pytest.approx(90 + 10)
    assert _angle_deg(u[0, 1]) == pytest.approx(180 - 30)
    # speed is the recorded fraction of the recording's v_max, times this v_max
    assert torch.linalg.vector_norm(u, dim=-1)[0].tolist() == pytest.approx([0.5, 0.5])
    u = human(obs, g)  # step 1: trial 1's recording has ended, its last step is held
    assert _angle_deg(u[0, 0]) == pytest.approx(90 + 20)
    assert _angle_deg(u[0, 1]) == pytest.approx(180 - 30)
    assert human.compensation_deg.tolist() == pytest.approx([(10 - 30) / 2])


def test_replay_cycles_through_the_recorded_trials_and_absolute_mode_keeps_vectors(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0], [90.0], [180.0]])
    human = ReplayHuman(read_session(path), population=2, v_max=1.0, mode="absolute")
    g = torch.Generator().manual_seed(0)
    human.begin(2, g)
    obs = _obs([[0.0, 0.0]] * 2, [[0.0, -10.0]] * 2)  # the new target does not matter
    first = human(obs, g).expand(2, 2, 2)
    human.begin(2, g)
    second = human(_obs([[0.0, 0.0]] * 2, [[0.0, -10.0]] * 2), g)
    # recorded trial 0 aims +x at (20, 10) from (10, 10); trial k turns by 90 k degrees
    angles = [_angle_deg(v) for v in (first[0, 0], first[0, 1], second[0, 0], second[0, 1])]
    assert angles == pytest.approx([0.0, 90.0, 180.0, 0.0])  # trials 0, 1, 2, then 0 again
    assert second.shape == (2, 2, 2) and torch.equal(second[0], second[1])  # every learner the same


def test_replaying_the_ideal_human_trains_like_the_ideal_human(make_cfg, tmp_path):
    """A recording of the ideal human (aim error 0, full speed) replays as the ideal human itself."""
    path = write_session(tmp_path / "ideal.jsonl", [[0.0] * 3] * 4)
    small = ("log.tensorboard=false", "log.figure_every=0", "train.population=2", "env.screen=20")
    ideal = train(make_cfg(*small), tmp_path / "ideal")
    replay = train(make_cfg("human=replay", f"human.path={path}", *small), tmp_path / "replay")
    assert replay["theta_deg_per_learner"] == pytest.approx(ideal["theta_deg_per_learner"], abs=1e-9)
    assert ideal["theta_deg"] != 0.0


def test_replay_option_composes_and_refuses_bad_paths(make_cfg, tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0]])
    cfg = to_config(make_cfg("human=replay", f"human.path={path}", "human.mode=absolute"))
    assert cfg.human.name == "replay" and cfg.human.mode == "absolute"
    with pytest.raises(ConfigError, match=r"human.path='' is not allowed: human.path must be the path"):
        to_config(make_cfg("human=replay"))
    foreign = tmp_path / "foreign.jsonl"
    foreign.write_text('{"hello": 1}\n')
    with pytest.raises(ConfigError, match="not a torchcoadapt session file"):
        to_config(make_cfg("human=replay", f"human.path={foreign}"))
    with pytest.raises(ConfigError, match="no such file"):
        to_config(make_cfg("human=replay", f"human.path={tmp_path / 'missing.jsonl'}"))
