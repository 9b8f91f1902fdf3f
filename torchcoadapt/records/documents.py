"""Typed, bounded readers of the JSON files the apps leave: ``summary.json`` (a training run or a
session), ``map.json`` (a co-adaptation map) and the benchmark's JSON.

Each reader reads the file once, at most :data:`MAX_BYTES`, as strict JSON (``NaN`` and
``Infinity`` are not JSON), and checks the keys its readers use against a small schema: their
types, that numbers are finite, and the sizes of lists that must agree. A failure is a
:class:`DocumentError` of one line naming the file, the field and what was expected::

    runs/r0/summary.json: curves.theta_deg_mean[3] should be a finite number, got "x"

The writers of these files (``write_json_atomic`` with ``allow_nan=False``) never write a
non-finite number; :func:`check_summary` and :func:`check_map` are what a writer may call on its
document before writing it, so that no writer writes what its own reader refuses.

A schema is a nested value: ``"num"`` (a finite number), ``"num?"`` (one or ``null``), ``"int"``
(an integer >= 0), ``"str"``, ``"bool"``, ``"any"``; ``("list", item)``; ``("map", value)`` (an
object of any keys); a ``dict`` of keys to schemas (a key ending in ``?`` may be absent).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

MAX_BYTES = 256 << 20
"""The largest document read (a map of 10^4 cells over 10^3 updates is some 100 MB)."""
MAX_DEPTH = 64
"""The deepest nesting read."""


class DocumentError(ValueError):
    """A JSON document that cannot be used; the message names the file, the field and why."""


Schema = Any

_WANT = {
    "num": "a finite number",
    "num?": "a finite number or null",
    "int": "an integer >= 0",
    "str": "a string",
    "bool": "true or false",
}


def _shown(value: Any) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _scalar_ok(value: Any, kind: str) -> bool:
    if kind in ("num", "num?"):
        if value is None:
            return kind == "num?"
        return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if kind == "int":
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    if kind == "str":
        return isinstance(value, str)
    if kind == "bool":
        return isinstance(value, bool)
    return kind == "any"


def check(value: Any, schema: Schema, where: str, field: str = "") -> None:
    """Raise :class:`DocumentError` where ``value`` does not follow ``schema`` (see the module)."""
    name = field or "the document"
    if isinstance(schema, str):
        if not _scalar_ok(value, schema):
            raise DocumentError(f"{where}: {name} should be {_WANT.get(schema, schema)}, got {_shown(value)}")
    elif isinstance(schema, tuple) and schema[0] == "list":
        if not isinstance(value, list):
            raise DocumentError(f"{where}: {name} should be a list, got {_shown(value)}")
        for i, item in enumerate(value):
            check(item, schema[1], where, f"{field}[{i}]")
    elif isinstance(schema, tuple) and schema[0] == "map":
        if not isinstance(value, dict):
            raise DocumentError(f"{where}: {name} should be an object, got {_shown(value)}")
        for key, item in value.items():
            check(item, schema[1], where, f"{field}.{key}" if field else key)
    elif isinstance(schema, dict):
        if not isinstance(value, dict):
            raise DocumentError(f"{where}: {name} should be an object, got {_shown(value)}")
        for key, sub in schema.items():
            optional, key = key.endswith("?"), key.rstrip("?")
            if key not in value:
                if optional:
                    continue
                raise DocumentError(f"{where}: {name} has no {key!r}")
            check(value[key], sub, where, f"{field}.{key}" if field else key)
    else:  # pragma: no cover (a schema of this module)
        raise TypeError(f"not a schema: {schema!r}")


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def read_json(path: Path | str, *, what: str = "JSON document") -> Any:
    """The JSON value of ``path``: at most :data:`MAX_BYTES`, strict, nested at most :data:`MAX_DEPTH`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > MAX_BYTES:
                raise DocumentError(f"{path}: {size} bytes, more than a {what} may be ({MAX_BYTES} at most)")
            data = f.read(MAX_BYTES + 1)
    except FileNotFoundError:
        raise DocumentError(f"{path}: no such file (a {what} was expected)") from None
    except IsADirectoryError:
        raise DocumentError(f"{path} is a directory, not a {what}") from None
    except OSError as err:
        raise DocumentError(f"{path}: cannot be read ({err.strerror or err})") from None
    if len(data) > MAX_BYTES:
        raise DocumentError(f"{path}: more than a {what} may be ({MAX_BYTES} bytes at most)")
    try:
        value = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except RecursionError:
        raise DocumentError(f"{path}: not a {what} (nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as err:
        raise DocumentError(f"{path}: not a {what} (not JSON: {' '.join(str(err).split())[:120]})") from None
    if _depth(value) > MAX_DEPTH:
        raise DocumentError(f"{path}: not a {what} (nested deeper than {MAX_DEPTH})")
    return value


def _depth(value: Any) -> int:
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict | list):
            deepest = max(deepest, d)
            if deepest > MAX_DEPTH:
                return deepest
            stack.extend((c, d + 1) for c in (v.values() if isinstance(v, dict) else v))
    return deepest


# ------------------------------------------------------------------------ summary.json

SUMMARY: Schema = {
    "updates?": "int",
    "theta_deg?": "num",
    "theta_deg_tail?": "num",
    "optimum_deg?": "num",
    "theta_deg_per_learner?": ("list", "num"),
    "curves?": ("map", ("list", "num")),
    "final?": ("map", "num?"),
    "tail?": ("map", "num?"),
    "blocks?": ("list", ("map", "any")),
    "interrupted?": "bool",
    "engine?": ("any"),
}
"""What readers of a training run's ``summary.json`` use (a session's shares the names it has)."""


def check_summary(doc: Any, where: str) -> dict[str, Any]:
    """``doc`` if it is a summary (:data:`SUMMARY`; every curve of ``updates`` points where both are
    there), else :class:`DocumentError`."""
    check(doc, SUMMARY, where)
    updates = doc.get("updates")
    for tag, values in doc.get("curves", {}).items():
        if updates is not None and len(values) != updates:
            raise DocumentError(f"{where}: curves.{tag} has {len(values)} points for {updates} updates")
    for i, block in enumerate(doc.get("blocks", [])):
        for key in ("start", "end"):
            if key in block and not _scalar_ok(block[key], "int"):
                raise DocumentError(
                    f"{where}: blocks[{i}].{key} should be an integer >= 0, got {_shown(block[key])}"
                )
            if key in block and updates is not None and block[key] > updates:
                raise DocumentError(
                    f"{where}: blocks[{i}].{key}={block[key]} is past the run's {updates} updates"
                )
    return doc


def read_summary(
    path: Path | str,
    *,
    require: tuple[str, ...] = (),
    curves: tuple[str, ...] = (),
    finals: tuple[str, ...] = (),
) -> dict[str, Any]:
    """A run's ``summary.json``, checked (:func:`check_summary`); ``require``: keys it must hold,
    ``curves``: the curves it must hold, ``finals``: the values its ``final`` and ``tail`` must hold."""
    doc = check_summary(read_json(path, what="run summary (summary.json)"), str(path))
    missing = [k for k in require if k not in doc]
    missing += [f"curves.{t}" for t in curves if t not in doc.get("curves", {})]
    missing += [f"{part}.{t}" for part in ("final", "tail") for t in finals if t not in doc.get(part, {})]
    if missing:
        raise DocumentError(
            f"{path}: the summary has no {missing[0]!r} (a training run's summary was expected)"
        )
    return doc


# ------------------------------------------------------------------------ map.json

MAP: Schema = {
    "human": "str",
    "machine_lr": ("list", "num"),
    "human_rate": ("list", "num"),
    "cells": ("list", ("list", ("map", "any"))),
    "loop_gain_G": "num",
    "loop_gain_G_se?": "num",
    "compensated?": "num",
    "human_retention_A?": "num",
    "machine_decay?": "num",
    "learners_per_cell?": "int",
    "updates?": "int",
    "timeline?": "str",
    "messages?": ("list", "str"),
    "boundary_machine_lr?": ("list", "num?"),
    "boundary_curve?": {"human_rate": ("list", "num"), "machine_lr": ("list", "num?")},
    "curves?": ("map", ("list", ("list", ("list", "num?")))),
    "map_s?": "num",
}
"""What readers of ``map.json`` use."""


def check_map(doc: Any, where: str) -> dict[str, Any]:
    """``doc`` if it is a map (:data:`MAP`, a row of cells per machine lr and a cell per human rate,
    each cell's values numbers, null or true/false), else :class:`DocumentError`."""
    check(doc, MAP, where)
    rows, cols = len(doc["machine_lr"]), len(doc["human_rate"])
    if not rows or not cols:
        raise DocumentError(f"{where}: machine_lr and human_rate should each hold at least one value")
    if len(doc["cells"]) != rows or any(len(row) != cols for row in doc["cells"]):
        raise DocumentError(f"{where}: cells should be {rows} rows (machine_lr) of {cols} cells (human_rate)")
    for i, row in enumerate(doc["cells"]):
        for j, cell in enumerate(row):
            for key, value in cell.items():
                if not (isinstance(value, bool) or _scalar_ok(value, "num?")):
                    raise DocumentError(
                        f"{where}: cells[{i}][{j}].{key} should be a finite number, null or a boolean, "
                        f"got {_shown(value)}"
                    )
            if "diverged" in cell and not isinstance(cell["diverged"], bool):
                raise DocumentError(f"{where}: cells[{i}][{j}].diverged should be true or false")
    curve = doc.get("boundary_curve")
    if curve is not None and len(curve["human_rate"]) != len(curve["machine_lr"]):
        raise DocumentError(f"{where}: boundary_curve's human_rate and machine_lr differ in length")
    if any(r <= 0 for r in (*doc["machine_lr"], *doc["human_rate"])):
        raise DocumentError(
            f"{where}: machine_lr and human_rate should be positive (they are drawn on log axes)"
        )
    return doc


def read_map(path: Path | str) -> dict[str, Any]:
    """A co-adaptation ``map.json``, checked (:func:`check_map`)."""
    return check_map(read_json(path, what="co-adaptation map (map.json)"), str(path))


# ------------------------------------------------------------------------ the benchmark's JSON

BENCH: Schema = {
    "command": "str",
    "environment": ("map", "any"),
    "settings?": ("map", "any"),
    "results": (
        "list",
        {
            "batch": "int",
            "dtype": "str",
            "method": "str",
            "trial_steps_per_s": "num",
            "vs_numpy?": "num?",
            "vs_naive?": "num?",
        },
    ),
    "headline?": "any",
    "train?": ("list", {"command": "str", "wall_s": "num", "train_s": "num", "trial_steps_per_s?": "num"}),
}
"""What a reader of the benchmark's JSON may rely on: an object, its lists and objects as named."""


def read_bench(path: Path | str) -> dict[str, Any]:
    """The benchmark's JSON (``python -m torchcoadapt.bench --out``), checked against :data:`BENCH`."""
    doc = read_json(path, what="benchmark result")
    check(doc, BENCH, str(path))
    return doc
