"""torchcoadapt/records/session.py: a session is read typed, schema-checked, streamed and once;
each refusal is one line naming the file, the line or field and what was expected."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from session_files import write_session

from torchcoadapt.records import session as session_module
from torchcoadapt.records.session import MAX_STEPS, SessionError, SessionWarning, read_session


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _rewrite(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


def _edit(path: Path, fn: Callable[[list[dict[str, Any]]], list[Any]]) -> Path:
    records = [json.loads(line) for line in _lines(path)]
    return _rewrite(path, [r if isinstance(r, str) else json.dumps(r) for r in fn(records)])


def _set_env(key: str, value: Any) -> Callable[[list[dict[str, Any]]], list[Any]]:
    def fn(rs: list[dict[str, Any]]) -> list[Any]:
        rs[0]["config"]["env"][key] = value
        return rs

    return fn


def _first_trial(key: str, value: Any) -> Callable[[list[dict[str, Any]]], list[Any]]:
    def fn(rs: list[dict[str, Any]]) -> list[Any]:
        next(r for r in rs if r.get("type") == "trial")[key] = value
        return rs

    return fn


def _config(key: str, value: Any) -> Callable[[list[dict[str, Any]]], list[Any]]:
    def fn(rs: list[dict[str, Any]]) -> list[Any]:
        rs[0]["config"][key] = value
        return rs

    return fn


REFUSED = {
    "deep nesting": lambda rs: [rs[0], "[" * 200_000 + "]" * 200_000, *rs[1:]],
    "5000-digit integer": lambda rs: [rs[0], '{"type": "update", "update": ' + "9" * 5000 + "}", *rs[1:]],
    "NaN literal": lambda rs: [rs[0], json.dumps(rs[1]).replace('"reward": 0.5', '"reward": NaN'), *rs[2:]],
    "Infinity literal": lambda rs: [
        rs[0],
        json.dumps(rs[1]).replace('"reward": 0.5', '"reward": Infinity'),
        *rs[2:],
    ],
    "v_max 0": _set_env("v_max", 0),
    "v_max -1": _set_env("v_max", -1),
    "v_max fast": _set_env("v_max", "fast"),
    "v_max null": _set_env("v_max", None),
    "max_steps 2000000": _set_env("max_steps", 2_000_000),
    "version 0": lambda rs: [{**rs[0], "version": 0}, *rs[1:]],
    "version -5": lambda rs: [{**rs[0], "version": -5}, *rs[1:]],
    "duplicate trial": lambda rs: rs[:5] + [r for r in rs[1:5] if r["type"] in ("step", "trial")] + rs[5:],
    # the adversarial pass's tracebacks:
    'block "x"': _first_trial("block", "x"),
    "block null": _first_trial("block", None),
    "block [1]": _first_trial("block", [1]),
    'config.play "x"': _config("play", "x"),
    "config [1]": lambda rs: [{**rs[0], "config": [1]}, *rs[1:]],
    "distortion 3": _first_trial("distortion", 3),
    "distortion.bias_deg x": _first_trial("distortion", {"distortion": "rotation", "bias_deg": "x"}),
    "distortion.drift 1": _first_trial("distortion", {"drift": 1}),
    "play.adapt 2": _config("play", {"adapt": 2}),
    "meta [1]": lambda rs: [{**rs[0], "meta": [1]}, *rs[1:]],
}


@pytest.mark.parametrize("damage", sorted(REFUSED))
def test_a_malformed_session_is_refused_in_one_line(session: Path, damage: str) -> None:
    _edit(session, REFUSED[damage])
    with pytest.raises(SessionError) as err:
        read_session(session)
    assert "\n" not in str(err.value) and str(session) in str(err.value)


def _u_huge(rs: list[dict[str, Any]]) -> list[Any]:
    rs[1]["u"] = [1e308, 1e308]
    return rs


def _zero_steps(rs: list[dict[str, Any]]) -> list[Any]:
    first = next(r for r in rs if r.get("type") == "trial")
    zero = {**first, "trial": 99, "steps": 0}
    return [*rs[:-1], zero, rs[-1]]


def _start_at_target(rs: list[dict[str, Any]]) -> list[Any]:
    first = next(r for r in rs if r.get("type") == "trial")
    first["start"] = list(first["target"])
    return rs


@pytest.mark.parametrize(
    ("damage", "kept"),
    [(_u_huge, 2), (_zero_steps, 3), (_start_at_target, 2)],
    ids=["u=1e308", "steps=0", "start=target"],
)
def test_a_malformed_trial_is_skipped_with_a_warning(session: Path, damage: Callable, kept: int) -> None:
    _edit(session, damage)
    with pytest.warns(SessionWarning, match="skipped a malformed trial"):
        s = read_session(session)
    assert len(s.trials) == kept
    assert all(bool(torch.isfinite(tr.u).all()) and tr.steps > 0 for tr in s.trials)
    assert all(not torch.equal(tr.start, tr.target) for tr in s.trials)


def test_a_session_is_read_once_while_unchanged(session: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The config check and the run shared nothing: a session was read three times."""
    reads = []
    real = session_module._read_session
    monkeypatch.setattr(session_module, "_read_session", lambda p: reads.append(p) or real(p))
    a, b = read_session(session), read_session(session)
    assert len(reads) == 1 and a.trials == b.trials and a.trials is not b.trials
    _edit(session, lambda rs: rs[:-1])  # the file changed: read again
    os.utime(session, ns=(1, 1))
    read_session(session)
    assert len(reads) == 2


ANY_VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**30), 10**30),
    st.none(),
    st.booleans(),
    st.text(max_size=3),
    st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(), st.none()), max_size=3),
    st.dictionaries(
        st.sampled_from(["distortion", "bias_deg", "clamp", "drift", "x"]), st.integers(), max_size=3
    ),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    line=st.integers(0, 12),
    key=st.sampled_from(
        [
            "u",
            "pos",
            "reward",
            "trial",
            "t",
            "steps",
            "version",
            "v_max",
            "type",
            "start",
            "target",
            "block",
            "distortion",
            "config",
            "play",
            "meta",
            "reached",
            "theta_deg",
            "grad",
            "after_trial",
        ]
    ),
    value=ANY_VALUE,
)
def test_any_damaged_session_is_read_finite_or_refused(
    tmp_path_factory: pytest.TempPathFactory, line: int, key: str, value: Any, capped: Any
) -> None:
    path = write_session(tmp_path_factory.mktemp("s") / "session.jsonl", [[5.0, 3.0], [2.0, 0.0, 1.0]])
    records = [json.loads(x) for x in _lines(path)]
    target = records[line % len(records)]
    if key in ("v_max", "play") and "config" in target:
        (target["config"]["env"] if key == "v_max" else target["config"])[key] = value
    else:
        target[key] = value
    _rewrite(path, [json.dumps(r) for r in records])  # json.dumps writes NaN / Infinity literals
    try:
        with capped(20), warnings.catch_warnings():
            warnings.simplefilter("ignore", SessionWarning)
            s = read_session(path)
    except SessionError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return
    for tr in s.trials:
        for t in (tr.u, tr.pos, tr.reward, tr.start, tr.target):
            assert bool(torch.isfinite(t).all())
        assert tr.steps == len(tr.u) > 0
        assert isinstance(tr.block, int) and (tr.distortion is None or isinstance(tr.distortion, dict))
    assert len({tr.index for tr in s.trials}) == len(s.trials)
    assert isinstance(s.config.get("play", {}), dict)


def test_the_reader_streams_a_long_trial(tmp_path: Path) -> None:
    """One trial of 5000 steps (2 MB): a 301 MB session of step lines cost 1.75 GB, each step a
    parsed record held until its trial ended; the steps are now kept as columns of float64 as they
    are read. Measured with tracemalloc (the Python heap, where the records were kept): 0.26 times
    the file's size here, against 5.1 times for the reader that held the records."""
    import tracemalloc

    path = write_session(tmp_path / "long.jsonl", [[3.0] * 5000])
    size = path.stat().st_size
    tracemalloc.start()
    try:
        n = len(read_session(path).trials[0].u)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert n == 5000 and size > 1.5e6
    assert peak < 0.5 * size, (peak, size)


def test_a_trial_longer_than_the_cap_is_refused(session: Path) -> None:
    _edit(session, _first_trial("steps", MAX_STEPS + 1))
    with pytest.raises(SessionError, match=f"trial.steps={MAX_STEPS + 1} is out of range"):
        read_session(session)
