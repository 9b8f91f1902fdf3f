"""torchcoadapt/run/checkpoint.py: every kill resumes bit for bit; a checkpoint is read header
first, bounded by the machine's memory, and checked field by field; a correct hash over a bad
payload is refused in one line and leaves nothing behind."""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
import random
import shutil
import signal
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from session_files import write_session

from torchcoadapt.config.compose import compose_training
from torchcoadapt.records.durable import CheckpointError
from torchcoadapt.run import checkpoint as ck
from torchcoadapt.train import train

from .conftest import TINY

Cli = Callable[..., tuple[int, str]]


def _train_child(overrides: tuple[str, ...], run_dir: str) -> None:
    torch.set_num_threads(1)  # the forked child must not use the parent's thread pool
    try:
        train(compose_training(overrides), run_dir)
    finally:
        os._exit(0)


def kill_and_resume(overrides: tuple[str, ...], tmp_path: Path, rng: random.Random) -> tuple[Path, Path]:
    """A run killed with SIGKILL at a random point after a checkpoint, then resumed in this
    process to a few updates past it, and the same run never interrupted."""
    run_dir, ref_dir = tmp_path / "killed", tmp_path / "reference"
    ctx = multiprocessing.get_context("fork")
    child = ctx.Process(
        target=_train_child,
        args=((*overrides, "train.updates=100000", "train.checkpoint_every=2"), str(run_dir)),
    )
    child.start()
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / ck.FILENAME).exists():
            assert child.is_alive() and time.monotonic() < deadline, (
                "the run ended before its first checkpoint"
            )
            time.sleep(0.005)
        time.sleep(rng.uniform(0, 0.15))  # anywhere: between checkpoints or inside a checkpoint write
    finally:
        os.kill(child.pid, signal.SIGKILL)  # type: ignore[arg-type]
        child.join(30)
    assert child.exitcode == -signal.SIGKILL
    deadline = time.monotonic() + 10  # its writer may still be putting the last checkpoint on disk
    while time.monotonic() < deadline:
        try:
            saved = int(ck.read_checkpoint(run_dir / ck.FILENAME)["update"])
            break
        except CheckpointError:
            time.sleep(0.05)
    total = saved + 3
    train(compose_training((*overrides, f"train.updates={total}", "train.checkpoint_every=2",
                            f"resume={run_dir}")), run_dir)  # fmt: skip
    train(compose_training((*overrides, f"train.updates={total}", "train.checkpoint_every=2")), ref_dir)
    return run_dir, ref_dir


def assert_same_run(a: Path, b: Path) -> None:
    pa, pb = ck.read_checkpoint(a / ck.FILENAME), ck.read_checkpoint(b / ck.FILENAME)
    assert pa["policy"]["theta"].dtype == torch.float64
    assert torch.equal(pa["policy"]["theta"], pb["policy"]["theta"])  # bit for bit
    assert pa["human"].keys() == pb["human"].keys()
    for key in pa["human"]:
        assert torch.equal(pa["human"][key], pb["human"][key]), key
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    for key in ("theta_deg_per_learner", "curves", "trial_steps", "trials", "updates"):
        assert sa[key] == sb[key], key


KILL_CASES = [  # every human (replay below) and every estimator
    ("human=ideal",),
    ("human=noisy", "estimator=gpomdp"),
    ("human=adaptive", "estimator=enac"),
    ("human=adaptive_single",),
    ("human=pg", "estimator.baseline=mean"),
]


@pytest.mark.parametrize("case", KILL_CASES, ids=["-".join(c) for c in KILL_CASES])
def test_sigkill_then_resume_is_bit_for_bit(case: tuple[str, ...], tmp_path: Path, one_thread: None) -> None:
    overrides = (*TINY, *case, "train.engine=generic")
    killed, ref = kill_and_resume(overrides, tmp_path, random.Random(zlib.crc32("-".join(case).encode())))
    assert_same_run(killed, ref)
    assert not list(killed.glob(".checkpoint.pt.*.tmp"))  # a write the kill cut short is cleaned up


@pytest.fixture
def noisy_session(tmp_path: Path) -> Path:
    """A recorded person whose trials differ: aim errors drawn around a drifting mean."""
    rng = random.Random(7)
    aims = [[rng.gauss(8 - k, 15) for _ in range(rng.randint(2, 9))] for k in range(23)]
    return write_session(tmp_path / "rec" / "session.jsonl", aims, speed=0.9)


def test_replay_sigkill_then_resume_is_bit_for_bit(
    noisy_session: Path, tmp_path: Path, one_thread: None
) -> None:
    overrides = (*TINY, "human=replay", f"human.path={noisy_session}", "train.trials_per_update=5")
    for cycle in range(2):
        cycle_dir = tmp_path / f"cycle{cycle}"
        cycle_dir.mkdir()
        killed, ref = kill_and_resume(overrides, cycle_dir, random.Random(cycle))
        assert_same_run(killed, ref)
        payload = ck.read_checkpoint(killed / ck.FILENAME)
        assert int(payload["human"]["replayed"]) == 5 * int(payload["update"])


def test_stale_temporaries_are_removed_at_the_next_save(tmp_path: Path) -> None:
    path = tmp_path / ck.FILENAME
    ck.write_checkpoint(path, {"update": 1})
    stale = [tmp_path / ".checkpoint.pt.abc123.tmp", tmp_path / ".checkpoint.pt.zz.tmp"]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    other = tmp_path / "notes.tmp"
    other.write_text("the user's")
    ck.write_checkpoint(path, {"update": 2})
    assert not any(p.exists() for p in stale) and other.read_text() == "the user's"
    assert path.read_bytes().split(b"\n", 1)[0].split()[2] == b"update=2"


# --- read header first, bounded -------------------------------------------------------------------


def test_a_foreign_8_gb_file_is_refused_from_its_first_line(tmp_path: Path, capped: Any) -> None:
    """A foreign 8 GB checkpoint.pt was read whole before its header was checked (a sparse file
    here: no disk is used)."""
    path = tmp_path / ck.FILENAME
    with open(path, "wb") as f:
        f.write(b"PK\x03\x04 not a checkpoint\n")
        f.truncate(8 << 30)
    with (
        capped(10, memory=256 << 20),
        pytest.raises(CheckpointError, match="is not a torchcoadapt checkpoint"),
    ):
        ck.read_checkpoint(path)


def test_a_header_claiming_more_than_memory_is_refused_before_reading(
    tmp_path: Path, capped: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ck, "_memory_bytes", lambda: 1 << 20)  # a machine of 1 MiB
    path = tmp_path / ck.FILENAME
    size = 4 << 20  # the file as long as its header says (sparse)
    line = f"{ck.FORMAT} {ck.VERSION} update=1 size={size} sha256={'0' * 64}\n".encode()
    with open(path, "wb") as f:
        f.write(line)
        f.truncate(len(line) + size)
    with capped(10, memory=256 << 20), pytest.raises(CheckpointError, match="more than 50% of this machine"):
        ck.read_checkpoint(path)


# --- a correct hash over a bad payload --------------------------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished CLI run (its .hydra records included), made once for the module; each test copies it."""
    import logging
    import sys

    from torchcoadapt import train as app

    run_dir = tmp_path_factory.mktemp("good") / "run"
    root = logging.getLogger()
    saved = (sys.argv, root.handlers[:], root.level)
    sys.argv = [app.__name__, *TINY, f"hydra.run.dir={run_dir}"]
    try:
        app.main()
    finally:
        sys.argv = saved[0]
        for handler in root.handlers:
            if handler not in saved[1]:
                handler.close()
        root.handlers[:], _ = saved[1], root.setLevel(saved[2])
    return run_dir


@pytest.fixture(scope="module")
def good_payload(good_run: Path) -> dict[str, Any]:
    return ck.read_checkpoint(good_run / ck.FILENAME)


def _write_payload(path: Path, payload: dict[str, Any]) -> None:
    """``payload`` with a correct header and hash (what a hand-edited checkpoint looks like)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    update = payload.get("update") if isinstance(payload.get("update"), int) else 0
    head = f"{ck.FORMAT} {ck.VERSION} update={update}"
    path.write_bytes(f"{head} size={len(body)} sha256={hashlib.sha256(body).hexdigest()}\n".encode() + body)


BAD_PAYLOADS: dict[str, tuple[Callable[[dict[str, Any]], None], str]] = {
    "update=abc": (lambda p: p.__setitem__("update", "abc"), "its update must be a count"),
    "a list config": (
        lambda p: p.__setitem__("config", json.dumps([1, 2])),
        "its config must be the run's config",
    ),
    "int histories": (
        lambda p: p.__setitem__("history", {k: v.long() for k, v in p["history"].items()}),
        "must be a float tensor",
    ),
    'trial_steps="x"': (lambda p: p.__setitem__("trial_steps", "x"), "its trial_steps must be a count"),
    "train_s=[1]": (lambda p: p.__setitem__("train_s", [1]), "its train_s must be seconds"),
    "policy=3": (lambda p: p.__setitem__("policy", 3), "its policy must be a state dict"),
    "generator=float": (lambda p: p.__setitem__("generator", torch.zeros(3)), "generator's state"),
}


@pytest.mark.parametrize("damage", sorted(BAD_PAYLOADS))
def test_a_correct_hash_over_a_bad_payload_is_refused_and_leaves_nothing(
    damage: str,
    good_run: Path,
    good_payload: dict[str, Any],
    tmp_path: Path,
    train_app: Any,
    cli: Cli,
    snapshot: Any,
    assert_kept: Any,
    one_line: Any,
) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(good_run, run_dir)
    payload = {**good_payload, "history": dict(good_payload["history"])}
    edit, says = BAD_PAYLOADS[damage]
    edit(payload)
    _write_payload(run_dir / ck.FILENAME, payload)
    with pytest.raises(CheckpointError, match=says):
        ck.read_checkpoint(run_dir / ck.FILENAME)
    before = snapshot(tmp_path)
    code, text = cli(train_app, f"resume={run_dir}", "train.updates=5")
    one_line(code, text)
    assert says in text or "is corrupt" in text, text
    after = snapshot(tmp_path)
    assert_kept(before, after)  # train.log may grow by the refusal, nothing else changes
    assert sorted(after) == sorted(before)  # no .hydra/.pending-resume-* left behind
    assert not list((run_dir / ".hydra").glob(".pending-*"))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    key=st.sampled_from([*sorted(ck._REQUIRED), "history", "trial_steps", "trials", "train_s", "torch_rng"]),
    value=st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=4),
        st.lists(st.integers(), max_size=3),
        st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    ),
)
def test_any_payload_is_read_whole_or_refused_in_one_line(
    good_payload: dict[str, Any], tmp_path_factory: pytest.TempPathFactory, key: str, value: Any
) -> None:
    path = tmp_path_factory.mktemp("p") / ck.FILENAME
    payload = {**good_payload, key: value}
    _write_payload(path, payload)
    try:
        read = ck.read_checkpoint(path)
    except CheckpointError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return
    ck.check_payload(path, read)  # what is read passes its own check
    assert isinstance(read["update"], int) and read["update"] >= 0
