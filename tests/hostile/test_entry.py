"""torchcoadapt/records/entry.py: no traceback reaches a user. A known failure is one line and
exit 2, an unexpected exception one line naming the log that holds its traceback and exit 1,
Ctrl-C at any time (even during ``import torch``) one line and exit 130."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from torchcoadapt.config.schema import ConfigError
from torchcoadapt.records.entry import INTERRUPTED, KNOWN, UNEXPECTED, run_app


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_a_known_failure_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    def main() -> None:
        raise ConfigError("train.updates=0 is not allowed: train.updates must be an integer >= 1")

    assert run_app("train", main) == KNOWN
    err = capsys.readouterr().err
    assert _lines(err) == ["error: train.updates=0 is not allowed: train.updates must be an integer >= 1"]


def test_an_os_error_names_its_file(capsys: pytest.CaptureFixture[str]) -> None:
    def main() -> None:
        raise PermissionError(13, "Permission denied", "/x/out.png")

    assert run_app("plots", main) == KNOWN
    assert _lines(capsys.readouterr().err) == [
        "error: [Errno 13] Permission denied: '/x/out.png' (/x/out.png)"
    ]


def test_an_unexpected_exception_names_the_log_of_its_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCHCOADAPT_LOG_DIR", str(tmp_path))

    def main() -> None:
        {}["missing"]  # a bug

    assert run_app("figures", main) == UNEXPECTED
    (line,) = _lines(capsys.readouterr().err)
    assert line.startswith(
        "error: unexpected KeyError in torchcoadapt.figures: 'missing' (the traceback is in "
    )
    (log,) = tmp_path.glob("torchcoadapt-figures-*.log")
    assert str(log) in line and "Traceback (most recent call last)" in log.read_text()


def test_ctrl_c_in_main_and_an_apps_own_exit(capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted() -> None:
        raise KeyboardInterrupt

    assert run_app("train", interrupted) == INTERRUPTED
    assert _lines(capsys.readouterr().err) == ["interrupted (Ctrl-C): torchcoadapt.train stopped"]
    assert run_app("train", lambda: sys.exit(3)) == 3
    assert run_app("train", lambda: 0) == 0


@pytest.mark.parametrize(
    ("body", "code", "says"),
    [
        ("raise KeyboardInterrupt", INTERRUPTED, "interrupted (Ctrl-C)"),
        ("import torch; import os, signal; os.kill(os.getpid(), signal.SIGINT); import time; time.sleep(5)",
         INTERRUPTED, "interrupted (Ctrl-C)"),
        ("raise RuntimeError('a bug')", UNEXPECTED, "error: unexpected RuntimeError"),
    ],
    ids=["during-imports", "signal", "bug-at-import"],
)  # fmt: skip
def test_the_hook_ends_a_program_in_one_line_whenever_it_fails(
    tmp_path: Path, body: str, code: int, says: str
) -> None:
    """Ctrl-C during ``import torch`` was a traceback: the hook is installed before the app's
    imports (the package's ``__init__`` installs it for ``python -m torchcoadapt...``)."""
    module = tmp_path / "fake_app.py"
    module.write_text(body + "\n")
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        from torchcoadapt.records.entry import install_hook
        install_hook()
        import fake_app
        """
    )
    env = {"TORCHCOADAPT_LOG_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr and _lines(proc.stderr)[-1].startswith(says), proc.stderr
    assert len(_lines(proc.stderr)) == 1, proc.stderr
