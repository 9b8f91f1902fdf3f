"""The public API: the names the package exports, and docs/api.md's notebook example as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import torchcoadapt

DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"


def test_the_issue_s_names_import_from_the_package() -> None:
    from torchcoadapt import (  # noqa: F401
        AdaptiveHuman,
        LinearPolicy,
        ReachTask,
        RotationPolicy,
        enac,
        gpomdp,
        learning_step,
        reinforce,
        train,
    )

    assert callable(train) and callable(learning_step)


@pytest.mark.parametrize("name", torchcoadapt.__all__)
def test_every_exported_name_resolves(name: str) -> None:
    assert getattr(torchcoadapt, name) is not None


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'ReachTsk'"):
        torchcoadapt.ReachTsk  # noqa: B018


def test_train_returns_the_summary_it_writes(tmp_path: Path) -> None:
    import json

    summary = torchcoadapt.train(["human=ideal", "debug=smoke"], tmp_path / "run")
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["updates"] == on_disk["updates"] and summary["theta_deg"] == on_disk["theta_deg"]


def test_the_docs_notebook_example_runs_as_written(capsys) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 1
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 16  # "a 15-line notebook example"
    exec(compile(code, str(DOC), "exec"), {})
    out = capsys.readouterr().out
    assert "theta after 30 updates" in out and "REINFORCE's g" in out
