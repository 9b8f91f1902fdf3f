"""Fixtures of the hostile suite: run an app's ``main()`` in this process as its command line
would, snapshot a tree and check that nothing in it was lost or changed, a finished run, a small
session, and caps on memory and time for what a case runs."""

from __future__ import annotations

import contextlib
import logging
import os
import resource
import signal
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from session_files import write_session

TINY = ("debug=smoke", "env.max_steps=12", "log.figure_every=0", "log.tensorboard=false")
"""A training run of a second or less: 3 updates of smoke size, no figures, no TensorBoard."""


class Snapshot(dict[str, bytes]):
    """A tree's files (relative path -> contents). Comparing an older snapshot with a newer one
    that lost or changed a file counts as data lost (:data:`COUNTS`), whatever the test does next."""

    made = 0

    def __init__(self) -> None:
        super().__init__()
        Snapshot.made += 1
        self.serial = Snapshot.made

    def __eq__(self, other: object) -> bool:
        same = dict.__eq__(self, other)
        if same is False and isinstance(other, Snapshot):
            older, newer = (self, other) if self.serial < other.serial else (other, self)
            if any(newer.get(name) != data for name, data in older.items()):
                count("data_lost")
        return same

    __hash__ = None  # type: ignore[assignment]


def _snapshot(root: Path) -> Snapshot:
    out = Snapshot()
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = os.readlink(p).encode()
        elif p.is_file():
            out[str(p.relative_to(root))] = p.read_bytes()
        elif p.is_dir():
            out[str(p.relative_to(root)) + "/"] = b""
    return out


def _assert_kept(before: Snapshot, after: Snapshot) -> None:
    for name, data in before.items():
        kept = name in after and (
            after[name].startswith(data) if name.endswith(".log") else after[name] == data
        )
        if not kept:
            count("data_lost")
        assert name in after, f"{name} was removed"
        if name.endswith(".log"):
            assert after[name].startswith(data), f"{name} was rewritten"
        else:
            assert after[name] == data, f"{name} was changed"


# --- the counts of the hostile suite: inputs tried, tracebacks, hangs, memory blowups, data lost ---

KINDS = {
    "inputs": "inputs tried",
    "tracebacks": "tracebacks",
    "hangs": "hangs",
    "blowups": "memory blowups",
    "data_lost": "data lost",
}
"""What the suite's closing line counts (``pytest tests/hostile`` prints it after the tests)."""
COUNTS: dict[str, int] = {}
"""The running test's counts: ``commands`` (an app's command line run by :func:`cli` outside a
Hypothesis example), ``examples`` (Hypothesis examples), and the failures of :data:`KINDS`."""
TOTALS: dict[str, int] = dict.fromkeys(KINDS, 0)
"""The session's totals (summed from every test's report, so that they add up under xdist too)."""
_IN_EXAMPLE: list[bool] = [False]


def count(kind: str) -> None:
    """One more ``kind`` in the running test (``commands`` inside a Hypothesis example are the example)."""
    if kind == "commands" and _IN_EXAMPLE[0]:
        return
    COUNTS[kind] = COUNTS.get(kind, 0) + 1


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    """Count the inputs a test tries: each Hypothesis example, each command line, else the test's one case."""
    COUNTS.clear()
    given = getattr(getattr(item, "obj", None), "hypothesis", None)
    inner = getattr(given, "inner_test", None)
    if inner is not None:

        def example(*args: Any, **kwargs: Any) -> Any:
            count("examples")
            _IN_EXAMPLE[0] = True
            try:
                return inner(*args, **kwargs)
            finally:
                _IN_EXAMPLE[0] = False

        given.inner_test = example
    try:
        return (yield)
    finally:
        if inner is not None:
            given.inner_test = inner


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[pytest.TestReport]:
    """The call's counts join its report (``user_properties`` travel from xdist's workers): an
    exception that escaped the test unasserted (not an assertion, a hang or a blowup, which are
    counted where they happen) is a traceback a user would have seen."""
    report = yield
    if call.when == "call":
        counts = dict(COUNTS)
        counts["inputs"] = max(1, counts.pop("commands", 0) + counts.pop("examples", 0))
        err = call.excinfo.value if call.excinfo is not None else None
        escaped = (
            report.failed
            and err is not None
            and not isinstance(err, AssertionError | TimeoutError | MemoryError)
        )
        if escaped and not any(counts.get(k) for k in ("tracebacks", "hangs", "blowups")):
            counts["tracebacks"] = counts.get("tracebacks", 0) + 1
        report.user_properties.append(("hostile_counts", {k: counts.get(k, 0) for k in KINDS}))
        COUNTS.clear()
    return report


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    for name, value in report.user_properties:
        if name == "hostile_counts" and report.when == "call":
            for kind in KINDS:
                TOTALS[kind] += int(value.get(kind, 0))


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if TOTALS["inputs"]:
        terminalreporter.write_line(
            "hostile suite: " + ", ".join(f"{TOTALS[k]} {what}" for k, what in KINDS.items())
        )


@pytest.fixture
def snapshot() -> Callable[[Path], Snapshot]:
    """``snapshot(root)``: every file and directory under ``root`` (relative path -> contents;
    a link as its target, a directory as ``name/``)."""
    return _snapshot


@pytest.fixture
def assert_kept() -> Callable[[Snapshot, Snapshot], None]:
    """``assert_kept(before, after)``: nothing of ``before`` is lost or changed (a ``.log`` may grow)."""
    return _assert_kept


def _run_main(module: Any, args: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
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
    count("commands")
    if "Traceback" in text:
        count("tracebacks")
    assert "Traceback" not in text, text
    return code, text


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str]]:
    """``cli(module, *args)``: ``module.main()`` run as ``python -m <module> <args>`` would, in this
    process; ``(exit status, stdout + stderr)``, asserting that no traceback was printed."""

    def run(module: Any, *args: str) -> tuple[int, str]:
        return _run_main(module, args, capsys)

    return run


def refused_in_one_line(code: int, text: str) -> None:
    """Exit 2, and one line of error (Hydra's own log lines aside)."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower()]
    assert code == 2, text
    assert len(errors) == 1, text


@pytest.fixture
def one_line() -> Callable[[int, str], None]:
    """``one_line(code, text)``: the command was refused with exit 2 and exactly one error line."""
    return refused_in_one_line


@pytest.fixture(scope="module")
def train_app() -> Any:
    from torchcoadapt import train as app

    return app


@pytest.fixture
def finished(tmp_path: Path, train_app: Any, cli: Callable[..., tuple[int, str]]) -> Path:
    """A finished CLI run (3 updates, a checkpoint, its .hydra records) under tmp_path/runs/."""
    run_dir = tmp_path / "runs" / "r0"
    code, text = cli(train_app, *TINY, f"hydra.run.dir={run_dir}")
    assert code == 0, text
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()
    (tmp_path / "runs" / "sibling").mkdir()
    (tmp_path / "runs" / "sibling" / "data.txt").write_text("another run's data")
    return run_dir


@pytest.fixture
def session(tmp_path: Path) -> Path:
    """A small session: three trials of 3, 2 and 4 steps."""
    return write_session(tmp_path / "session.jsonl", [[5.0, 3.0, 1.0], [2.0, 0.0], [1.0, 1.0, 1.0, 1.0]])


MEMORY_CAP = 3 << 30
"""The address space a capped case may use (torch's import alone maps about 1 GiB)."""


@contextlib.contextmanager
def _capped(seconds: float, memory: int = MEMORY_CAP) -> Iterator[None]:
    old_as = resource.getrlimit(resource.RLIMIT_AS)
    used = _address_space()
    limit = used + memory if used else memory
    if old_as[1] != resource.RLIM_INFINITY:
        limit = min(limit, old_as[1])
    resource.setrlimit(resource.RLIMIT_AS, (limit, old_as[1]))

    def alarm(signum: int, frame: Any) -> None:
        raise TimeoutError(f"a hostile case ran past its {seconds:g} s")

    old_alarm = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except TimeoutError:
        count("hangs")
        raise
    except MemoryError:
        count("blowups")
        raise
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_alarm)
        resource.setrlimit(resource.RLIMIT_AS, old_as)


def _address_space() -> int:
    """This process's mapped bytes now (Linux), 0 where unknown."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0
    return pages * os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def capped() -> Callable[..., contextlib.AbstractContextManager[None]]:
    """``with capped(seconds):`` a block that may use :data:`MEMORY_CAP` more address space than
    this process holds now (``RLIMIT_AS``: a blowup raises MemoryError) and ``seconds`` of wall
    time (a hang raises TimeoutError)."""
    return _capped


# --- every app that writes, for the run-directory contract (tests/hostile/test_rundir.py) ---------


class WritingApp:
    """An app that writes a run directory: how to run it cheaply into ``out``, and an argument that
    makes it refuse its command line."""

    def __init__(
        self, name: str, module: str, args: Callable[[Path, Path], list[str]], bad: list[str]
    ) -> None:
        self.name, self._module, self.args, self.bad = name, module, args, bad

    def module(self) -> Any:
        import importlib

        return importlib.import_module(self._module)


def _session_for(tmp: Path) -> Path:
    path = tmp / "rec" / "session.jsonl"
    if not path.exists():
        write_session(path, [[5.0, 3.0, 1.0], [2.0, 0.0]])
    return path


WRITING_APPS = {
    "train": WritingApp(
        "train", "torchcoadapt.train", lambda t, o: [*TINY, f"hydra.run.dir={o}"], ["train.updates=0"]
    ),
    "play": WritingApp(
        "play",
        "torchcoadapt.play.cli",
        lambda t, o: ["play.input=auto", "play.trials=2", f"hydra.run.dir={o}"],
        ["play.trials=0"],
    ),
    "coadapt": WritingApp(
        "coadapt",
        "torchcoadapt.coadapt",
        lambda t, o: ["debug=smoke", f"hydra.run.dir={o}"],
        ["map.learners=0"],
    ),
    "analyze": WritingApp(
        "analyze",
        "torchcoadapt.analyze",
        lambda t, o: [f"session={_session_for(t)}", f"out={o}"],
        ["block=0"],
    ),
    "figures": WritingApp(
        "figures", "torchcoadapt.figures", lambda t, o: ["fig=6", "debug=smoke", f"out={o}"], ["sigmas=inf"]
    ),
    "estimator_study": WritingApp(
        "estimator_study",
        "torchcoadapt.estimator_study",
        lambda t, o: ["part=fixed", "repeats=2", "debug=smoke", f"out={o}"],
        ["repeats=1"],
    ),
    "peers": WritingApp(
        "peers",
        "torchcoadapt.peers",
        lambda t, o: [
            "--agents",
            "reinforce",
            "--seeds",
            "1",
            "--max-steps",
            "50",
            "--eval-states",
            "8",
            "--no-progress",
            "--out",
            str(o),
            "human=ideal",
            "train.trials_per_update=4",
        ],
        ["--seeds", "0"],
    ),
    "bench": WritingApp(  # bench writes one file: its directory is claimed
        "bench",
        "torchcoadapt.bench",
        lambda t, o: [
            "--quick",
            "--no-cuda",
            "--engines",
            "generic",
            "--train",
            "--out",
            str(o / "bench.json"),
        ],
        ["--trials", "1"],
    ),
    "fit": WritingApp(
        "fit", "torchcoadapt.fit.app", lambda t, o: [f"session={_session_for(t)}", f"out={o}"], ["starts=0"]
    ),
}
WRITING_APPS["serve"] = WritingApp(  # a study that stops by itself (serve.max_seconds)
    "serve",
    "torchcoadapt.serve.__main__",
    lambda t, o: ["debug=smoke", "serve.port=0", "serve.max_seconds=2", f"hydra.run.dir={o}"],
    ["serve.port=-3"],
)

PENDING: dict[str, str] = {}  # apps whose entry point does not claim its directory yet: the change each needs


@pytest.fixture(
    params=[
        *WRITING_APPS,
        *(
            pytest.param(n, marks=pytest.mark.xfail(run=False, reason=f"pending: {w}"))
            for n, w in PENDING.items()
        ),
    ]
)
def writing_app(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> WritingApp:
    """Each app that writes a directory (one test per app): the run-directory contract of
    :mod:`torchcoadapt.records.rundir` is tested once for every one of them."""
    if request.param == "play":
        pytest.importorskip("pygame")
        monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    _session_for(tmp_path)
    return WRITING_APPS[request.param]
