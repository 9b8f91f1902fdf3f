"""The command line: one-line refusals with exit status 2, and debug=smoke serving a page."""

from __future__ import annotations

import signal
import subprocess
import sys

import httpx
import pytest

from .conftest import ROOT


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "torchcoadapt.serve", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args, says",
    [
        (("serve.prt=3",), "unknown key serve.prt (did you mean serve.port?)"),
        (("serve.port=-3",), "serve.port=-3 is not allowed"),
        (("serve.study=../x",), "serve.study"),
        (("play.input=keyboard",), "play.input"),
        (("export", "dri=x"), "unknown key dri (did you mean dir?)"),
        (("export",), "export needs dir="),
        (("export", "dir=/nonexistent/study"), "holds no study"),
    ],
)
def test_a_bad_command_line_is_one_line_and_exit_2(args, says, tmp_path) -> None:
    result = _run(*args, f"hydra.run.dir={tmp_path / 'x'}") if args[0] != "export" else _run(*args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert says in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "x" / "study.sqlite").exists()


def test_debug_smoke_serves_a_page(start_server, tmp_path) -> None:
    server = start_server(tmp_path / "smoke", "debug=smoke")
    assert any(line.startswith("participant URL: http://127.0.0.1:") for line in server.lines)
    with httpx.Client(base_url=server.url, timeout=30) as c:
        page = c.get("/")
        assert page.status_code == 200 and "/static/app.js" in page.text
        assert (
            "httponly" in page.headers["set-cookie"].lower()
            and "samesite=strict" in page.headers["set-cookie"].lower()
        )
        state = c.get("/api/state", headers={"X-Tab": "t"}).json()
        assert state["trials"] == 12 and state["next"]["index"] == 0  # debug=smoke: 3 updates of 4
        assert c.get("/static/noise.js").status_code == 200
    code, out = server.stop(signal.SIGTERM)
    assert code == 0 and "stopped" in out
