"""A session's update lines are kept as columns: the records read back are the lines written, and
their memory is a fraction of the file's."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from session_files import ENV

from torchcoadapt.records.session import SessionError, SessionWriter, read_session


def write_updates(path: Path, records: list[dict[str, Any]]) -> Path:
    """A session of update lines alone: the writer's header and end line, the lines between them
    as its ``update`` writes them (without its sync after every line)."""
    SessionWriter(path, config={"env": ENV, "play": {"adapt": True}}).close("completed")
    header, end = path.read_text().splitlines()
    lines = [json.dumps({"type": "update", **r}, allow_nan=False) for r in records]
    path.write_text("\n".join([header, *lines, end]) + "\n")
    return path


def update(j: int, **fields: Any) -> dict[str, Any]:
    return {
        "update": j,
        "after_trial": 2 * j + 1,
        "applied": j % 3 != 0,
        "grad": [0.1 * j, -0.25],
        "baseline": [1.5, 2.5 + j],
        "theta_deg_before": -0.5 * j,
        "theta_deg": -0.5 * (j + 1),
        **fields,
    }


def test_the_update_records_read_back_are_the_lines_written(tmp_path: Path) -> None:
    records = [update(j) for j in range(5)]
    del records[2]["baseline"], records[3]["theta_deg_before"]  # optional: absent stays absent
    records[4]["grad"] = [3.0]  # a line of another size
    s = read_session(write_updates(tmp_path / "s.jsonl", records))
    want = [{"type": "update", **r} for r in records]
    assert len(s.updates) == 5 and list(s.updates) == want
    assert s.updates[-1] == want[-1] and s.updates[1:3] == want[1:3] and s.updates == want
    assert "baseline" not in s.updates[2] and "theta_deg_before" not in s.updates[3]
    assert all(type(u["applied"]) is bool and type(u["update"]) is int for u in s.updates)
    with pytest.raises(IndexError):
        s.updates[5]


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("baseline", "x", "update.baseline should be list"),
        ("baseline", [1.0, "x"], "update.baseline should hold numbers"),
        ("theta_deg_before", None, "update.theta_deg_before should be float"),
        ("theta_deg_before", 1e300, "out of range"),
    ],
)
def test_an_update_line_with_a_bad_optional_field_is_refused_naming_it(
    tmp_path: Path, field: str, value: Any, why: str
) -> None:
    path = write_updates(tmp_path / "s.jsonl", [update(0)])
    lines = path.read_text().splitlines()
    record = json.loads(lines[1]) | {field: value}
    path.write_text("\n".join([lines[0], json.dumps(record), *lines[2:]]) + "\n")
    with pytest.raises(SessionError, match=f"line 2: .*{why}"):
        read_session(path)


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_update_lines_cost_a_fraction_of_the_files_size(tmp_path: Path) -> None:
    """A 122 MB session of update lines cost 1.06 GB when each line was kept as its parsed record
    (6.7 times the file's size in resident memory, measured on 126 MB); kept as columns, under
    half of it. Here tracemalloc's peak (the Python heap, where the records were kept) over 20000
    lines of a 2-number gradient and baseline."""
    path = write_updates(tmp_path / "updates.jsonl", [update(j) for j in range(20_000)])
    size = path.stat().st_size
    tracemalloc.start()
    try:
        n = len(read_session(path).updates)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert n == 20_000 and size > 3e6
    assert peak < size, (peak, size)  # 0.47 times measured here; 6.7 times before
