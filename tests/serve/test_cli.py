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
        (("serve.learn_on=threads",), "one of process, loop, thread (did you mean thread?)"),
        (("serve.learner_processes=0",), "serve.learner_processes=0 is not allowed"),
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


def test_a_study_learns_with_plays_defaults() -> None:
    """conf/serve.yaml writes play's learning defaults again (Hydra cannot compose play.yaml into it):
    the estimator, the optimiser, N and the person's clock as ``python -m torchcoadapt.play``
    composes them, and as many trials as a session of play."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchcoadapt import conf_dir
    from torchcoadapt.serve.config import register_serve
    from torchcoadapt.serve.learner import study_trials

    from .conftest import study_cfg

    register_serve()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        play = compose(config_name="play")
        serve = compose(config_name="serve")

    def value(cfg, key):
        v = OmegaConf.select(cfg, key)
        return OmegaConf.to_container(v) if OmegaConf.is_config(v) else v

    for key in ("estimator", "optim", "train.trials_per_update", "train.timeline"):
        assert value(serve, key) == value(play, key), key
    assert play.estimator.name == "gpomdp" and play.optim.lr == 0.12  # what docs/play.md chose
    assert study_trials(study_cfg()) == play.play.trials


def test_serve_max_seconds_ends_the_study_as_sigterm_does(tmp_path) -> None:
    result = _run("debug=smoke", "serve.port=0", "serve.max_seconds=1.5", f"hydra.run.dir={tmp_path / 's'}")
    assert result.returncode == 0, result.stderr
    assert "participant URL: http://127.0.0.1:" in result.stdout
    assert "stopped: every acknowledged trial is in the database" in result.stdout
    assert (tmp_path / "s" / "study.sqlite").is_file() and "Traceback" not in result.stderr
