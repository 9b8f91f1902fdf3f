"""torchcoadapt/records/documents.py: summary.json, map.json and the benchmark's JSON read typed,
bounded and checked; each refusal one line naming the file and the field. What the writers write
their readers read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchcoadapt.records import documents
from torchcoadapt.records.documents import DocumentError, read_bench, read_map, read_summary

MAP = {
    "human": "pg",
    "machine_lr": [0.1, 0.2],
    "human_rate": [0.01],
    "cells": [
        [{"tail_residual_deg": 1.0, "diverged": False}],
        [{"tail_residual_deg": None, "diverged": True}],
    ],
    "loop_gain_G": 2.0,
    "compensated": 0.9,
    "boundary_curve": {"human_rate": [0.01, 0.02], "machine_lr": [0.5, None]},
}


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training run's summary.json."""
    from torchcoadapt.config.compose import compose_training
    from torchcoadapt.train import train

    from .conftest import TINY

    run_dir = tmp_path_factory.mktemp("run") / "run"
    train(compose_training(TINY), run_dir)
    return run_dir / "summary.json"


def test_a_runs_own_summary_and_map_are_read(summary: Path, tmp_path: Path) -> None:
    doc = read_summary(summary, require=("population",), curves=("theta_deg_mean",))
    assert doc["updates"] == len(doc["curves"]["theta_deg_mean"])
    path = tmp_path / "map.json"
    path.write_text(json.dumps(MAP))
    assert read_map(path)["loop_gain_G"] == 2.0


BAD_SUMMARIES = {
    "not JSON": "{",
    "NaN": '{"updates": NaN}',
    "a list": "[1]",
    "curves a string": '{"curves": "x"}',
    "a curve of strings": '{"curves": {"theta_deg_mean": ["x"]}}',
    "curve length": '{"updates": 2, "curves": {"theta_deg_mean": [1.0]}}',
    "block past the run": '{"updates": 1, "blocks": [{"start": 0, "end": 9}]}',
    "updates -1": '{"updates": -1}',
    "deep": "[" * 100 + "]" * 100,
}


@pytest.mark.parametrize("damage", sorted(BAD_SUMMARIES))
def test_an_invalid_summary_is_refused_in_one_line(tmp_path: Path, damage: str) -> None:
    """protocols and coadapt_figures on an invalid summary.json or map.json were tracebacks."""
    path = tmp_path / "summary.json"
    path.write_text(BAD_SUMMARIES[damage])
    with pytest.raises(DocumentError) as err:
        read_summary(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (lambda m: m.__setitem__("cells", [[{}]]), "cells should be 2 rows"),
        (lambda m: m.__setitem__("machine_lr", [0.0, 1.0]), "should be positive"),
        (lambda m: m["cells"][0][0].__setitem__("diverged", "no"), r"cells\[0\]\[0\].diverged"),
        (lambda m: m.__setitem__("loop_gain_G", None), "loop_gain_G should be a finite number"),
        (lambda m: m["boundary_curve"].__setitem__("machine_lr", [1.0]), "differ in length"),
        (lambda m: m.pop("human"), "has no 'human'"),
    ],
    ids=["cells", "lr 0", "diverged", "G null", "boundary", "no human"],
)
def test_an_invalid_map_is_refused_in_one_line(tmp_path: Path, edit: Any, says: str) -> None:
    m = json.loads(json.dumps(MAP))
    edit(m)
    path = tmp_path / "map.json"
    path.write_text(json.dumps(m))
    with pytest.raises(DocumentError, match=says):
        read_map(path)


def test_a_document_past_its_size_is_refused_unread(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "summary.json"
    with open(path, "wb") as f:
        f.write(b"{}")
        f.truncate(documents.MAX_BYTES + 1)  # sparse
    with pytest.raises(DocumentError, match="more than a run summary"):
        read_summary(path)


def test_a_bench_document_is_checked(tmp_path: Path) -> None:
    path = tmp_path / "bench.json"
    good = {"command": "c", "environment": {}, "results": [{"batch": 2, "dtype": "float64", "method": "m",
                                                            "trial_steps_per_s": 1.0}]}  # fmt: skip
    path.write_text(json.dumps(good))
    assert read_bench(path)["results"][0]["batch"] == 2
    path.write_text(json.dumps({**good, "results": [{"batch": "2"}]}))
    with pytest.raises(DocumentError, match=r"results\[0\].batch should be an integer"):
        read_bench(path)


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.floats(allow_nan=False)
    | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    reader=st.sampled_from(["summary", "map", "bench"]),
    key=st.sampled_from(["updates", "curves", "blocks", "final", "cells", "machine_lr", "human_rate", "human",
                         "loop_gain_G", "boundary_curve", "results", "command", "environment", "train"]),
    value=JSON,
)  # fmt: skip
def test_any_json_input_is_read_or_refused_in_one_line(
    tmp_path_factory: pytest.TempPathFactory, reader: str, key: str, value: Any, capped: Any
) -> None:
    base = {"summary": {"updates": 1, "curves": {"t": [1.0]}}, "map": MAP, "bench": {"command": "c",
            "environment": {}, "results": []}}[reader]  # fmt: skip
    doc = {**json.loads(json.dumps(base)), key: value}
    path = tmp_path_factory.mktemp("d") / "doc.json"
    path.write_text(json.dumps(doc))
    read = {"summary": read_summary, "map": read_map, "bench": read_bench}[reader]
    with capped(20):
        try:
            out = read(path)
        except DocumentError as err:
            assert "\n" not in str(err) and str(path) in str(err)
            return
    check = {"summary": documents.check_summary, "map": documents.check_map}.get(reader)
    if check is not None:
        check(out, str(path))  # what the reader returns passes the check a writer calls
