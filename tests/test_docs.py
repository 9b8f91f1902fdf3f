"""The docs say what a user will see: quoted refusals are the commands' real output, and every link
stays inside the repository (or is a public URL)."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
LINK = re.compile(r"(?<!\!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _quoted_refusals() -> list[tuple[str, str, str]]:
    """(page, command, the output the page quotes) for each ``$ python -m torchcoadapt...`` line of a
    ``text`` block whose quoted output is a refusal (``error: ...``: cheap to rerun)."""
    found = []
    for page in PAGES:
        for block in re.findall(r"```text\n(.*?)```", page.read_text(), re.S):
            lines = block.splitlines()
            for i, line in enumerate(lines):
                quoted = lines[i + 1] if i + 1 < len(lines) else ""
                if line.startswith("$ python -m torchcoadapt.") and quoted.startswith("error: "):
                    found.append((page.relative_to(ROOT).as_posix(), line[2:], quoted))
    return found


REFUSALS = _quoted_refusals()


def test_the_docs_quote_refusals() -> None:
    assert len(REFUSALS) >= 3  # README.md and docs/configuration.md quote the three kinds


@pytest.mark.parametrize(("page", "command", "quoted"), REFUSALS, ids=[f"{p}: {c}" for p, c, _ in REFUSALS])
def test_a_quoted_refusal_is_what_the_command_prints(page: str, command: str, quoted: str) -> None:
    args = shlex.split(command)
    assert args[:2] == ["python", "-m"]
    proc = subprocess.run(
        [sys.executable, *args[1:]],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.returncode == 2, proc.stderr
    assert (proc.stdout + proc.stderr).strip() == quoted, f"{page} quotes an outdated line"


def test_no_link_leaves_the_repository() -> None:
    """Every relative link of README.md and docs/ names a file of the repository; the others are
    public URLs (no link reaches outside the clone, e.g. a ../ beside it)."""
    broken = []
    for page in PAGES:
        for groups in LINK.findall(page.read_text()):
            target = next(g for g in groups if g)
            if re.match(r"(https?|mailto):", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not path.is_relative_to(ROOT) or not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert broken == []
