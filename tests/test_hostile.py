"""Hostile use: a user's data is never lost, and every bad input is refused in one line.

Each test names the kind of misuse it covers. The entry points run in this process (``main()``
under a patched ``sys.argv``, as the play tests do) so that no second interpreter is started;
kills run in a forked child. Every test asserts the exit code, that no traceback was printed,
and that no existing file changed or went missing (``train.log`` may only grow).
"""

from __future__ import annotations

import errno
import json
import logging
import math
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import compose_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from session_files import write_session

from torchcoadapt import analyze as analyze_app
from torchcoadapt.config.schema import (
    AdaptiveHumanConfig,
    ConfigError,
    EstimatorConfig,
    NoisyHumanConfig,
    PGHumanConfig,
    to_config,
)
from torchcoadapt.engines import native
from torchcoadapt.records import rundir
from torchcoadapt.records.session import SessionError, SessionWarning, read_session
from torchcoadapt.run import checkpoint as ck
from torchcoadapt.train import train

TINY = ("debug=smoke", "env.max_steps=12", "log.figure_every=0", "log.tensorboard=false")


# --- helpers -----------------------------------------------------------------------------------


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> contents), links as their target."""
    out: dict[str, bytes] = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = os.readlink(p).encode()
        elif p.is_file():
            out[str(p.relative_to(root))] = p.read_bytes()
    return out


def assert_kept(before: dict[str, bytes], after: dict[str, bytes]) -> None:
    """Nothing of ``before`` is lost or changed; a ``train.log`` may only have grown."""
    for name, data in before.items():
        assert name in after, f"{name} was removed"
        if name.endswith(".log"):
            assert after[name].startswith(data), f"{name} was rewritten"
        else:
            assert after[name] == data, f"{name} was changed"


def cli(module: Any, *args: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run ``module.main()`` as ``python -m <module> <args>`` would, in this process."""
    saved_argv = sys.argv
    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    sys.argv = [module.__name__, *args]
    code: Any = 0
    try:
        try:
            result = module.main()
            code = result if isinstance(result, int) else 0
        except SystemExit as err:
            code = err.code if isinstance(err.code, int) else (0 if err.code is None else 1)
    finally:
        sys.argv = saved_argv
        for handler in root.handlers:  # Hydra configured logging for its run: put it back
            if handler not in saved[0]:
                handler.close()
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
    out = capsys.readouterr()
    text = out.out + out.err
    assert "Traceback" not in text, text
    return code, text


@pytest.fixture(scope="module")
def train_app() -> Any:
    from torchcoadapt import train as app

    return app


@pytest.fixture
def finished(tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]) -> Path:
    """A finished CLI run (3 updates, a checkpoint, its .hydra records) under tmp_path/runs/."""
    run_dir = tmp_path / "runs" / "r0"
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}", capsys=capsys)
    assert code == 0, text
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()
    (tmp_path / "runs" / "sibling").mkdir()
    (tmp_path / "runs" / "sibling" / "data.txt").write_text("another run's data")
    return run_dir


# --- 1. a refused resume deletes nothing ----------------------------------------------------------


@pytest.mark.parametrize("subdir", ["outside", ".", ".."])
def test_a_refused_resume_removes_no_directory(
    finished: Path, tmp_path: Path, subdir: str, train_app: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("the user's")
    before = snapshot(tmp_path)
    target = str(outside) if subdir == "outside" else subdir
    code, text = cli(
        train_app, f"resume={finished}", f"hydra.output_subdir={target}", "train.updates=2", capsys=capsys
    )
    assert code == 2 and "past train.updates=2" in text
    assert_kept(before, snapshot(tmp_path))


# --- 2. replay (and every human and estimator) resumes bit for bit after SIGKILL -------------------


def _train_child(overrides: tuple[str, ...], run_dir: str) -> None:
    torch.set_num_threads(1)  # the forked child must not use the parent's thread pool
    try:
        train(to_config(compose_config(overrides)), run_dir)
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
    saved = int(ck.read_checkpoint(run_dir / ck.FILENAME)["update"])
    total = saved + 3
    train(to_config(compose_config((*overrides, f"train.updates={total}", "train.checkpoint_every=2",
                                    f"resume={run_dir}"))), run_dir)  # fmt: skip
    train(
        to_config(compose_config((*overrides, f"train.updates={total}", "train.checkpoint_every=2"))), ref_dir
    )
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


@pytest.fixture
def noisy_session(tmp_path: Path) -> Path:
    """A recorded person whose trials differ: aim errors drawn around a drifting mean."""
    rng = random.Random(7)
    aims = [[rng.gauss(8 - k, 15) for _ in range(rng.randint(2, 9))] for k in range(23)]
    return write_session(tmp_path / "rec" / "session.jsonl", aims, speed=0.9)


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


def test_replay_sigkill_then_resume_is_bit_for_bit(
    noisy_session: Path, tmp_path: Path, one_thread: None
) -> None:
    overrides = (*TINY, "human=replay", f"human.path={noisy_session}", "train.trials_per_update=5")
    for cycle in range(2):
        cycle_dir = tmp_path / f"cycle{cycle}"
        cycle_dir.mkdir()
        killed, ref = kill_and_resume(overrides, cycle_dir, random.Random(cycle))
        assert_same_run(killed, ref)
        # The recording goes on where the kill left it: 5 trials per update, every learner.
        payload = ck.read_checkpoint(killed / ck.FILENAME)
        assert int(payload["human"]["replayed"]) == 5 * int(payload["update"])


def test_replay_position_is_in_the_state_dict(noisy_session: Path) -> None:
    from torchcoadapt.learning.factory import make_learners

    cfg = to_config(compose_config((*TINY, "human=replay", f"human.path={noisy_session}")))
    human = make_learners(cfg).human
    g = torch.Generator().manual_seed(0)
    human.begin(4, g)
    human.begin(4, g)
    state = human.state_dict()
    fresh = make_learners(cfg).human
    fresh.load_state_dict(state)
    assert fresh.replayed == 8 and torch.equal(fresh._index, human._index)
    bad = {**state, "replayed": torch.tensor(-1)}
    with pytest.raises(RuntimeError, match="impossible"):
        fresh.load_state_dict(bad)


# --- 3. one run, one directory ---------------------------------------------------------------------


def _cli_child(train_app: Any, args: list[str], start: float) -> None:
    torch.set_num_threads(1)
    code = 1
    try:
        time.sleep(max(0.0, start - time.time()))  # both children start together
        sys.argv = [train_app.__name__, *args]
        train_app.main()
        code = 0
    except SystemExit as err:
        code = err.code if isinstance(err.code, int) else 1
    finally:
        os._exit(code)


def test_runs_started_in_the_same_second_get_their_own_directories(
    tmp_path: Path, train_app: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two processes (forked: the CLI's main in each), one run-directory name made from the time.
    monkeypatch.chdir(tmp_path)
    ctx = multiprocessing.get_context("fork")
    start = time.time() + 0.3
    args = [*TINY, "hydra.run.dir=outputs/same/${now:%Y}"]
    children = [ctx.Process(target=_cli_child, args=(train_app, [*args, f"seed={s}"], start)) for s in (1, 2)]
    for c in children:
        c.start()
    for c in children:
        c.join(120)
        if c.exitcode is None:
            c.kill()
    assert [c.exitcode for c in children] == [0, 0]
    dirs = sorted((tmp_path / "outputs" / "same").iterdir())
    assert len(dirs) == 2
    seeds = sorted(json.loads((d / "summary.json").read_text())["seed"] for d in dirs)
    assert seeds == [1, 2]
    for d in dirs:  # each directory's records name its own run
        seed = json.loads((d / "summary.json").read_text())["seed"]
        assert f"seed={seed}" in (d / ".hydra" / "overrides.yaml").read_text()


def test_claim_makes_a_default_name_unique(tmp_path: Path) -> None:
    a = rundir.claim(tmp_path / "t", resume=False, unique=True)
    b = rundir.claim(tmp_path / "t", resume=False, unique=True)
    try:
        assert a != b and a.is_dir() and b.is_dir()
    finally:
        rundir.release(a)
        rundir.release(b)


def test_a_second_writer_to_a_live_run_is_refused(
    finished: Path, tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    holder = subprocess.Popen(  # another process holding the run, as a live run does
        [sys.executable, "-c", "import fcntl,os,sys,time; fd=os.open(sys.argv[1],os.O_RDONLY); "
         "fcntl.flock(fd,fcntl.LOCK_EX); print('held',flush=True); time.sleep(60)", str(finished)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        before = snapshot(tmp_path)
        code, text = cli(train_app, f"resume={finished}", "train.updates=5", capsys=capsys)
        assert code == 2 and "in use by another running process" in text
        assert snapshot(tmp_path) == before
    finally:
        holder.kill()
        holder.wait()


# --- 4. a refused new run leaves .hydra as it was ---------------------------------------------------


def test_a_refused_new_run_keeps_the_runs_records(
    finished: Path, tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(tmp_path)
    code, text = cli(train_app, *TINY, "seed=5", f"hydra.run.dir={finished}", capsys=capsys)
    assert code == 2 and f"pass resume={finished}" in text
    assert_kept(before, snapshot(tmp_path))
    assert not list((finished / ".hydra").glob(".pending-*"))
    # ... so that resume= still rebuilds the run's config from its own overrides.
    code, text = cli(train_app, f"resume={finished}", "train.updates=4", capsys=capsys)
    assert code == 0, text
    assert len(list((finished / ".hydra").glob("resume-*"))) == 1


# --- 5. range checks --------------------------------------------------------------------------------

HUMAN_KEYS = {
    "noisy": ["planning_deg", "execution_deg", "signal_dependent"],
    "adaptive": ["a_fast", "b_fast", "a_slow", "b_slow", "error_clip_deg", "x0_deg"],
    "pg": ["sigma_deg", "lr", "decay", "phi0_deg"],
}
ESTIMATOR_KEYS = ["gamma", "tol"]


SCHEMAS = {"noisy": NoisyHumanConfig, "adaptive": AdaptiveHumanConfig, "pg": PGHumanConfig}


@pytest.mark.parametrize(
    "override",
    [
        "human=noisy human.planning_deg=inf",
        "human=noisy human.signal_dependent=inf",
        "human=adaptive human.b_fast=inf",
        "human=adaptive human.x0_deg=1e9",
        "human=pg human.sigma_deg=inf",
        "human=pg human.lr=inf",
        "human=pg human.phi0_deg=-inf",
        "estimator.tol=nan",
        "estimator.max_trials=1000000000000",
    ],
)
def test_a_non_finite_or_absurd_value_on_the_command_line_is_refused(override: str) -> None:
    with pytest.raises(ConfigError, match="is not allowed"):
        to_config(compose_config(["debug=smoke", *override.split()]))


@pytest.mark.parametrize(
    ("schema", "key", "value"),
    [
        (schema, k, v)
        for schema, keys in [*HUMAN_KEYS.items(), ("estimator", ESTIMATOR_KEYS)]
        for k in keys
        for v in (math.nan, math.inf, -math.inf, 1e308)
        if not (k == "tol" and v == 1e308)  # a huge finite tol is legal: two chunks, then stop
    ],
)
def test_every_human_and_estimator_key_refuses_non_finite_values(schema: str, key: str, value: float) -> None:
    make = EstimatorConfig if schema == "estimator" else SCHEMAS[schema]
    with pytest.raises(ConfigError, match=f"{schema if schema == 'estimator' else 'human'}.{key}="):
        make(**{key: value})


@settings(max_examples=300, deadline=None)
@given(
    human=st.sampled_from(sorted(HUMAN_KEYS)),
    values=st.dictionaries(
        st.sampled_from(sorted({k for keys in HUMAN_KEYS.values() for k in keys})),
        st.floats(allow_nan=True, allow_infinity=True),
    ),
    est=st.dictionaries(st.sampled_from(ESTIMATOR_KEYS), st.floats(allow_nan=True, allow_infinity=True)),
)
def test_any_config_is_accepted_in_range_or_refused_in_one_line(
    human: str, values: dict[str, float], est: dict[str, float]
) -> None:
    values = {k: v for k, v in values.items() if k in HUMAN_KEYS[human] or k in HUMAN_KEYS["noisy"]}
    try:
        h, e = SCHEMAS[human](**values), EstimatorConfig(**est)
    except ConfigError as err:
        assert "\n" not in str(err) and "is not allowed" in str(err)
        return
    for v in [*(getattr(h, k) for k in values), e.gamma]:
        assert v is None or (math.isfinite(v) and abs(v) <= 1e6)  # whatever is accepted is finite and sane
    assert math.isfinite(e.tol) and e.tol >= 0


def test_a_population_that_cannot_fit_in_memory_is_refused_before_any_work() -> None:
    with pytest.raises(ConfigError, match=r"needs about .* GiB, more than this machine's"):
        to_config(compose_config(["train.population=100000", "train.trials_per_update=100000"]))


def _until_converged_child(run_dir: str) -> None:
    torch.set_num_threads(1)
    try:
        overrides = (
            *TINY,
            "estimator.until_converged=true",
            "estimator.max_trials=10000000",
            "estimator.tol=0",
        )
        train(to_config(compose_config(overrides)), run_dir)
    finally:
        os._exit(0)


def test_sigterm_ends_an_until_converged_update_within_seconds(tmp_path: Path, one_thread: None) -> None:
    ctx = multiprocessing.get_context("fork")
    child = ctx.Process(target=_until_converged_child, args=(str(tmp_path / "run"),))
    child.start()
    time.sleep(1.5)  # inside the first update: 10 million trials would take hours
    t0 = time.monotonic()
    os.kill(child.pid, signal.SIGTERM)  # type: ignore[arg-type]
    child.join(20)
    if child.exitcode is None:  # it did not stop: do not leave it running
        child.kill()
        child.join()
    assert child.exitcode == 0 and time.monotonic() - t0 < 10
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] and summary["signal"] == "SIGTERM" and summary["updates"] == 1


# --- 6. session files -------------------------------------------------------------------------------


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _rewrite(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return write_session(tmp_path / "session.jsonl", [[5.0, 3.0, 1.0], [2.0, 0.0], [1.0, 1.0, 1.0, 1.0]])


def _edit(path: Path, fn: Callable[[list[dict[str, Any]]], list[Any]]) -> Path:
    records = [json.loads(line) for line in _lines(path)]
    return _rewrite(path, [r if isinstance(r, str) else json.dumps(r) for r in fn(records)])


def _set_env(key: str, value: Any) -> Callable[[list[dict[str, Any]]], list[Any]]:
    def fn(rs: list[dict[str, Any]]) -> list[Any]:
        rs[0]["config"]["env"][key] = value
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
    "version 0": lambda rs: [{**rs[0], "version": 0}, *rs[1:]],
    "version -5": lambda rs: [{**rs[0], "version": -5}, *rs[1:]],
    "duplicate trial": lambda rs: rs[:5] + [r for r in rs[1:5] if r["type"] in ("step", "trial")] + rs[5:],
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


@pytest.mark.parametrize(("damage", "kept"), [(_u_huge, 2), (_zero_steps, 3)], ids=["u=1e308", "steps=0"])
def test_a_malformed_trial_is_skipped_with_a_warning(session: Path, damage: Callable, kept: int) -> None:
    _edit(session, damage)
    with pytest.warns(SessionWarning, match="skipped a malformed trial"):
        s = read_session(session)
    assert len(s.trials) == kept
    assert all(bool(torch.isfinite(tr.u).all()) and tr.steps > 0 for tr in s.trials)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    line=st.integers(0, 12),
    key=st.sampled_from(["u", "pos", "reward", "trial", "t", "steps", "version", "v_max", "type", "start"]),
    value=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**30), 10**30),
        st.none(),
        st.text(max_size=3),
        st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3),
    ),
)
def test_any_damaged_session_is_read_finite_or_refused(
    tmp_path_factory: pytest.TempPathFactory, line: int, key: str, value: Any
) -> None:
    path = write_session(tmp_path_factory.mktemp("s") / "session.jsonl", [[5.0, 3.0], [2.0, 0.0, 1.0]])
    records = [json.loads(x) for x in _lines(path)]
    target = records[line % len(records)]
    (target["config"]["env"] if key == "v_max" and "config" in target else target)[key] = value
    _rewrite(path, [json.dumps(r) for r in records])  # json.dumps writes NaN / Infinity literals
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SessionWarning)
            s = read_session(path)
    except SessionError as err:
        assert "\n" not in str(err)
        return
    for tr in s.trials:
        for t in (tr.u, tr.pos, tr.reward, tr.start, tr.target):
            assert bool(torch.isfinite(t).all())
        assert tr.steps == len(tr.u) > 0
    assert len({tr.index for tr in s.trials}) == len(s.trials)


def test_the_reader_streams_a_large_session(tmp_path: Path) -> None:
    """A 12 MB session: the reader never holds the file's text (its peak is measured in a child)."""
    small = write_session(tmp_path / "one.jsonl", [[3.0] * 100])
    header, *trial, end = _lines(small)
    path = tmp_path / "big.jsonl"
    with open(path, "w") as f:
        f.write(header + "\n")
        for k in range(300):  # the same trial again and again, under new indices
            f.write("".join(line.replace('"trial": 0', f'"trial": {k}') + "\n" for line in trial))
        f.write(end + "\n")
    size = path.stat().st_size
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child reads, and reports its growth of peak memory
        try:
            import resource

            base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            n = len(read_session(path).trials)
            os.write(w, f"{n} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base}".encode())
        finally:
            os._exit(0)
    os.close(w)
    said = os.read(r, 64).split()
    os.waitpid(pid, 0)
    assert len(said) == 2, "the reader failed in the child"
    n, grown_kb = map(int, said)
    assert n == 300 and size > 1e7
    # It keeps the trials' numbers (about 0.7 to 1.4 times the file's size, here and at 47 MB; up
    # to 3.5 times in a long pytest process, whose heap the child inherits); a reader that holds the
    # text and every record grew by about 9 times.
    assert grown_kb * 1024 < 5 * size


# --- 7. one line, never a traceback ---------------------------------------------------------------


def test_resume_of_a_file_a_loop_or_a_mistyped_path_creates_nothing(
    finished: Path, tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    before = snapshot(tmp_path)
    for resume, says in [
        (finished / ck.FILENAME, f"is a file, not a run directory; pass resume={finished}"),
        (tmp_path / "loop1", "cannot be opened as a run directory"),
        (tmp_path / "a" / "b" / "c", "no such run directory (nothing was created"),
    ]:
        code, text = cli(train_app, f"resume={resume}", capsys=capsys)
        assert code == 2 and says in text, text
        assert len([ln for ln in text.splitlines() if ln.strip()]) == 1
    assert snapshot(tmp_path) == before and not (tmp_path / "a").exists()


def test_output_subdir_null_runs(tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, "hydra.output_subdir=null", f"hydra.run.dir={run_dir}", capsys=capsys)
    assert code == 0, text
    assert (run_dir / "summary.json").is_file() and not (run_dir / ".hydra").exists()
    code, text = cli(
        train_app, *TINY, f"resume={run_dir}", "train.updates=4", "hydra.output_subdir=null", capsys=capsys
    )
    assert code == 0, text
    before = snapshot(tmp_path)
    code, text = cli(
        train_app, *TINY, f"resume={run_dir}", "train.updates=2", "hydra.output_subdir=null", capsys=capsys
    )
    assert code == 2 and "past train.updates=2" in text  # refused in one line, nothing removed
    assert_kept(before, snapshot(tmp_path))


def test_bad_yaml_in_the_runs_overrides_is_refused(
    finished: Path, tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    for bad in ["- [unclosed\n", "{a: 1}\n", "- 3\n"]:
        (finished / ".hydra" / "overrides.yaml").write_text(bad)
        before = snapshot(tmp_path)
        code, text = cli(train_app, f"resume={finished}", "train.updates=5", capsys=capsys)
        assert code == 2 and "is not a YAML list of overrides" in text
        assert_kept(before, snapshot(tmp_path))


@pytest.mark.parametrize("errno_name", ["ENOSPC", "EROFS"])
def test_a_full_disk_or_read_only_directory_stops_in_one_line(
    tmp_path: Path,
    train_app: Any,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    errno_name: str,
) -> None:
    """The run's writer process (torchcoadapt/run/writer.py) cannot replace the checkpoint: the
    failure is made in that process, by a ``sitecustomize`` it imports as it starts."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        textwrap.dedent(
            f"""
            import errno, os
            real = os.replace
            def failing(src, dst, **kwargs):
                if str(dst).endswith({ck.FILENAME!r}):
                    code = errno.{errno_name}
                    raise OSError(code, os.strerror(code), str(dst))
                real(src, dst, **kwargs)
            os.replace = failing
            """
        )
    )
    monkeypatch.setenv("PYTHONPATH", str(hook))
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}", capsys=capsys)
    assert code == 2 and f"cannot write {run_dir / ck.FILENAME}" in text
    assert os.strerror(getattr(errno, errno_name)) in text
    assert not list(run_dir.glob(".checkpoint.pt.*.tmp"))
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()  # an accepted run keeps its records


def test_ctrl_c_before_the_first_update(
    tmp_path: Path, train_app: Any, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(cfg: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(train_app, "make_learners", interrupted)
    run_dir = tmp_path / "run"
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}", capsys=capsys)
    assert code == 130 and "interrupted before the first checkpoint" in text
    assert not run_dir.exists()  # nothing to resume: the directory this command made is gone


def test_play_into_a_directory_that_holds_a_session(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("pygame")
    from torchcoadapt import play as play_app

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    run_dir = tmp_path / "play"
    write_session(run_dir / "session.jsonl", [[1.0, 2.0]])
    (run_dir / ".hydra").mkdir()
    (run_dir / ".hydra" / "overrides.yaml").write_text("- play.trials=4\n")
    before = snapshot(tmp_path)
    code, text = cli(play_app, "play.input=auto", f"hydra.run.dir={run_dir}", capsys=capsys)
    assert code == 2 and "already holds a session" in text
    assert_kept(before, snapshot(tmp_path))
    assert not list((run_dir / ".hydra").glob(".pending-*"))


def test_analyze_into_a_file_is_refused(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = session.parent / "not-a-dir"
    out.write_text("the user's")
    code, text = cli(analyze_app, f"session={session}", f"out={out}", capsys=capsys)
    assert code == 2 and "is a file; out must be a directory" in text
    assert out.read_text() == "the user's"


# --- 8. stale temporary files, the kernel cache -------------------------------------------------------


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


def test_a_kernel_cache_others_can_write_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    monkeypatch.setenv("TORCHCOADAPT_CACHE", str(cache))
    assert native.kernel_dir() == cache
    os.chmod(cache, 0o777)  # a shared, world-writable cache
    private = native.kernel_dir()
    assert private != cache and native._trusted(private) and (os.stat(private).st_mode & 0o077) == 0
    so = tmp_path / "k.so"
    so.write_bytes(b"")
    os.chmod(so, 0o664)
    assert not native._trusted(so)
    os.chmod(so, 0o755)
    assert native._trusted(so)
    (tmp_path / "link.so").symlink_to(so)
    assert not native._trusted(tmp_path / "link.so")
