"""Fixtures of the online-study tests: a study's config as the CLI composes it, a study on a
temporary folder, a TestClient on it, simulated participants, a server started as a process."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from hydra import compose, initialize_config_dir

from torchcoadapt import conf_dir
from torchcoadapt.serve.config import StudyConfig, register_serve, to_study_config

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

from torchcoadapt.serve.app import Study, build_app
from torchcoadapt.serve.sim import SimParticipant, issued_from

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("TCA_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
PG_URL_ENV = "TCA_TEST_POSTGRES_URL"
"""The environment variable with a PostgreSQL URL for the storage tests (scripts/postgres-local.sh)."""

register_serve()

BASE = ("log.tensorboard=false", "log.progress=false", "serve.learner_processes=1")


def study_cfg(*overrides: str) -> StudyConfig:
    """The validated config ``python -m torchcoadapt.serve <overrides>`` would run."""
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        return to_study_config(compose(config_name="serve", overrides=[*BASE, *overrides]))


def client_of(study: Study) -> TestClient:
    return TestClient(build_app(study), base_url="http://127.0.0.1", raise_server_exceptions=False)


@pytest.fixture
def make_study(tmp_path: Path) -> Iterator[Callable[..., Study]]:
    made: list[Study] = []

    def make(*overrides: str, folder: Path | None = None, database: str | None = None) -> Study:
        study = Study(study_cfg(*overrides), folder or tmp_path / f"study{len(made)}", database)
        made.append(study)
        return study

    yield make
    for s in made:
        s.close()


def join(client: TestClient, pid: str | None = None) -> None:
    r = client.get("/" if pid is None else f"/?participant={pid}")
    assert r.status_code == 200, r.text


def play_all(client: TestClient, sim: SimParticipant, limit: int | None = None) -> dict[str, Any]:
    """Play the participant's trials by ``sim`` (``limit`` of them at most); the last answer."""
    st = client.get("/api/state", headers={"X-Tab": sim.tab}).json()
    page, nxt, last = st["page"], st["next"], st
    n = 0
    while nxt is not None and (limit is None or n < limit):
        body = sim.play(issued_from(nxt, page))
        r = client.post("/api/trial", json=body, headers={"X-Tab": sim.tab})
        assert r.status_code == 200, r.text
        last = r.json()
        nxt = last["next"]
        n += 1
    return last


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``python -m torchcoadapt.serve`` as a child process, on a free loopback port."""

    def __init__(self, folder: Path, overrides: Sequence[str]) -> None:
        self.port = free_port()
        self.folder = folder
        args = [
            sys.executable, "-m", "torchcoadapt.serve", *BASE, f"hydra.run.dir={folder}",
            f"serve.port={self.port}", "hydra/job_logging=disabled", "hydra/hydra_logging=disabled",
            *overrides,
        ]  # fmt: skip
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.lines: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()  # type: ignore[union-attr]
            if not line:
                break
            self.lines.append(line)
            if line.startswith("operator URL:"):
                self.operator_url = line.split(": ", 1)[1].strip()
                return
        self.proc.kill()
        raise RuntimeError("the server did not start: " + "".join(self.lines)[-2000:])

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self, sig: int) -> tuple[int, str]:
        self.proc.send_signal(sig)
        out, _ = self.proc.communicate(timeout=60)
        return self.proc.returncode, "".join(self.lines) + (out or "")


def descendants(pid: int) -> set[int]:
    """The processes below ``pid`` (children, theirs, ...): a server's learner process."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def wait_gone(pids: set[int], seconds: float = 15.0) -> set[int]:
    """Wait until none of ``pids`` runs (zombies count as gone); those still there."""
    deadline = time.monotonic() + seconds
    while True:
        alive = set()
        for pid in pids:
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state != "Z":
                alive.add(pid)
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.05)


@pytest.fixture
def start_server() -> Iterator[Callable[..., Server]]:
    servers: list[Server] = []

    def start(folder: Path, *overrides: str) -> Server:
        s = Server(folder, overrides)
        servers.append(s)
        return s

    yield start
    for s in servers:
        if s.proc.poll() is None:
            s.proc.kill()
            s.proc.wait(timeout=30)


def chromium_missing() -> str | None:
    """Why the browser tests cannot run here (None: they can)."""
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed"
    if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
        return f"no Chromium at {CHROMIUM} (scripts/browser-deps.sh installs Debian's chromium)"
    return None
