"""The session.jsonl format: written trial by trial, read back, truncation and foreign files."""

from __future__ import annotations

import json

import pytest
from session_files import write_session

from torchcoadapt.records.session import (
    FORMAT,
    VERSION,
    SessionError,
    SessionWarning,
    SessionWriter,
    read_session,
)


def test_round_trip_keeps_every_step_and_record(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0, 5.0, 10.0], [20.0, 20.0], [-5.0]])
    s = read_session(path)
    assert s.header["format"] == FORMAT and s.header["version"] == VERSION
    assert s.env["bias_deg"] == 10.0
    assert [tr.steps for tr in s.trials] == [3, 2, 1]
    assert [tr.index for tr in s.trials] == [0, 1, 2]
    tr = s.trials[0]
    assert tr.u.shape == (3, 2) and tr.pos.shape == (4, 2) and tr.reward.shape == (3,)
    assert tr.pos[0].tolist() == [10.0, 10.0]  # the start, then each step's next_pos
    assert tr.pos[1].tolist() == pytest.approx([11.0, 10.0])  # aim 0 at (20, 10), speed 1
    assert len(s.updates) == 1 and s.updates[0]["after_trial"] == 1
    assert s.end == {"type": "end", "reason": "completed", "trials": 3}
    assert s.warnings == []


def test_writer_flushes_each_trial_and_keeps_unfinished_steps_out(tmp_path):
    path = tmp_path / "s.jsonl"
    env = {"bias_deg": 10, "screen": 70, "target_radius": 1, "object_radius": 0.5, "v_max": 1, "dt": 1}
    w = SessionWriter(path, config={"env": {**env, "max_steps": 200}})
    w.step(0, 0, 0.0, (1, 0), (1, 0), (1, 0), (1, 0), (5, 5), (6, 5), (9, 5), 1.0)
    assert len(path.read_text().splitlines()) == 1  # only the header: the step waits for its trial
    w.end_trial(
        0, steps=1, reached=False, reach_s=0.1, theta_deg=0.0, start=[5, 5], target=[9, 5], **{"return": 1}
    )
    assert [json.loads(line).get("type") for line in path.read_text().splitlines()] == [None, "step", "trial"]
    w.step(1, 0, 0.2, (1, 0), (1, 0), (1, 0), (1, 0), (5, 5), (6, 5), (9, 5), 1.0)
    w.close("escape")  # the unfinished trial 1 is not written
    types = [json.loads(line).get("type") for line in path.read_text().splitlines()]
    assert types == [None, "step", "trial", "end"]
    with pytest.raises(FileExistsError):
        SessionWriter(path, config={"env": {**env, "max_steps": 200}})


def test_truncated_last_line_is_skipped_with_a_warning(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0, 0.0], [0.0]], end=False)
    with path.open("a") as f:
        f.write('{"type": "step", "trial": 2, "t": 0, "ti')  # killed in the middle of a write
    with pytest.warns(SessionWarning, match="truncated last line"):
        s = read_session(path)
    assert [tr.steps for tr in s.trials] == [2, 1] and s.end is None


def test_steps_of_an_unfinished_trial_are_dropped_with_a_warning(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0]], end=False)
    lines = path.read_text().splitlines()
    step = json.loads(lines[1])
    with path.open("a") as f:
        f.write(json.dumps({**step, "trial": 1}) + "\n")
    with pytest.warns(SessionWarning, match="unfinished trial 1"):
        s = read_session(path)
    assert len(s.trials) == 1


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty file"),
        (b"name,value\n1,2\n", "not a torchcoadapt session"),
        (b'{"format": "something.else", "version": 1}\n', "not a torchcoadapt session"),
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not a torchcoadapt session"),
        (json.dumps({"format": FORMAT, "version": VERSION + 1}).encode() + b"\n", "newer than this reader"),
        (json.dumps({"format": FORMAT, "version": VERSION, "config": {}}).encode() + b"\n", "lacks env"),
    ],
)
def test_foreign_files_are_refused_clearly(tmp_path, content, message):
    path = tmp_path / "s.jsonl"
    path.write_bytes(content)
    with pytest.raises(SessionError, match=message):
        read_session(path)


def test_corrupt_files_are_refused_with_the_line(tmp_path):
    path = write_session(tmp_path / "s.jsonl", [[0.0, 0.0], [0.0]])
    lines = path.read_text().splitlines(keepends=True)
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join([*lines[:2], "{not json\n", *lines[2:]]))
    with pytest.raises(SessionError, match=r"line 3: corrupt session file, not JSON"):
        read_session(bad)
    step = json.loads(lines[1])
    del step["a"]
    bad.write_text("".join([lines[0], json.dumps(step) + "\n", *lines[2:]]))
    with pytest.raises(SessionError, match=r"line 2: a step record without 'a'"):
        read_session(bad)
    # A step count that does not match the step lines.
    bad.write_text("".join([lines[0], *lines[2:]]))
    with pytest.raises(SessionError, match=r"trial 0 says 2 steps"):
        read_session(bad)
    with pytest.raises(SessionError, match="no such file"):
        read_session(tmp_path / "missing.jsonl")
