"""scripts/check_doc_numbers.py: the numbers of docs/ and README.md rerun by their commands.

The full rerun is slow-marked (about 30 s on 2 cores); the checks of the checker run one cheap
command (the task's draws, about 2 s)."""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location(
        "check_doc_numbers", ROOT / "scripts" / "check_doc_numbers.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["check_doc_numbers"] = module
    spec.loader.exec_module(module)
    return module


def test_the_checked_numbers_cover_the_four_docs() -> None:
    cd = _script()
    docs = {n.doc for n in cd.NUMBERS}
    assert {"docs/protocols.md", "docs/coadaptation.md", "docs/paper.md", "README.md"} <= docs
    assert len(cd.NUMBERS) >= 10
    for n in cd.NUMBERS:  # every number and its command are where the entry says, in its doc
        assert cd.where_missing(n) is None, cd.where_missing(n)


def test_a_number_that_differs_is_named_with_its_rerun(tmp_path: Path) -> None:
    """The check can fail: a doc that says 300 steps where the task has 200."""
    cd = _script()
    task = next(n for n in cd.NUMBERS if n.command.name == "task" and n.quoted == "200")
    doc = tmp_path / "doc.md"
    doc.write_text(f"A trial ends after `env.max_steps = 300` steps.\n\n{task.command.shown}\n")
    wrong = dataclasses.replace(task, doc=str(doc), snippet="after `env.max_steps = 300` steps", quoted="300")
    bad = cd.check([wrong], str(tmp_path), log=lambda line: None)
    assert len(bad) == 1 and str(doc) in bad[0] and "300" in bad[0] and "rerun gives 200" in bad[0]
    moved = cd.check(
        [dataclasses.replace(wrong, snippet="no such text")], str(tmp_path), log=lambda line: None
    )
    assert len(moved) == 1 and "no longer in the doc" in moved[0]


@pytest.mark.slow
def test_every_checked_number_agrees_with_its_rerun() -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "check_doc_numbers.py")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr + done.stdout[-2000:]
    assert "numbers agree" in done.stdout
