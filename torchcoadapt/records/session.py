"""The ``session.jsonl`` format: what a person did, step by step, in ``python -m torchcoadapt.play``.

One JSON object per line (UTF-8, ``\\n``-terminated):

``header`` (line 1)
    ``{"format": "torchcoadapt.records.session", "version": 1, "created": ISO time, "torchcoadapt": version,
    "config": {the full resolved config}, "meta": {...}}``.
``step`` (one per task step)
    ``{"type": "step", "trial": k, "t": t, "time": s, "raw": [2], "u": [2], "x": [2], "a": [2],
    "pos": [2], "next_pos": [2], "target": [2], "reward": r_t}``: seconds since the session began,
    the raw input (device frame, y up, full deflection 1), the intended command ``u`` (scaled to
    ``v_max``), the twisted joystick ``x = R(gamma_bias) u`` the machine saw, its action ``a``, the
    object before and after the step, the target and the reward.
``trial`` (after the steps of trial k)
    ``{"type": "trial", "trial": k, "steps": T, "reached": bool, "return": R_k, "reach_s": s,
    "theta_deg": theta during the trial, "start": [2], "target": [2], "block": the schedule's block,
    "distortion": {"distortion", "bias_deg", "gain", "mirror_deg", "shear", "matrix", "clamp"}}``
    (the trial's task; ``block`` and ``distortion`` are absent from older sessions).
``update`` (after the trial that completed a batch)
    ``{"type": "update", "update": j, "after_trial": k, "applied": bool, "grad": [D],
    "baseline": [D], "theta_deg_before": deg, "theta_deg": deg}`` (``applied`` false with
    ``play.adapt=false``: the estimate is logged, the machine stays frozen).
``end`` (last line of a session that ended normally)
    ``{"type": "end", "reason": "completed" | "escape" | "closed" | "error", "trials": n}``.

The writer keeps a trial's lines in memory and appends them, with the trial line, in one write
that is flushed and synced when the trial ends: a crash loses at most the trial in progress. The
reader streams the file; it skips a truncated last line, the steps of an unfinished trial and a
malformed trial (:func:`read_session` says which) with a warning, and refuses a foreign or
corrupt file with a :class:`SessionError` that says where and why.
"""

from __future__ import annotations

import array
import dataclasses
import datetime
import json
import math
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, BinaryIO

import torch
from torch import Tensor

from torchcoadapt import __version__

FORMAT = "torchcoadapt.records.session"
VERSION = 1


def plain(obj: Any) -> Any:
    """A dataclass as JSON-ready dicts, lists and scalars (enums by their value)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    return obj


class SessionError(ValueError):
    """A file that is not a readable session; the message names the file, the line and the reason."""


class SessionWarning(UserWarning):
    """Something skipped while reading a session (a truncated last line, an unfinished trial)."""


def _vec(v: Any) -> list[float]:
    return [float(c) for c in (v.tolist() if isinstance(v, Tensor) else v)]


class SessionWriter:
    """Append-only writer of ``session.jsonl``; it refuses to overwrite an existing file."""

    def __init__(self, path: Path | str, config: dict[str, Any], meta: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        header = {
            "format": FORMAT,
            "version": VERSION,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "torchcoadapt": __version__,
            "config": config,
            "meta": meta or {},
        }
        _check_header(header, f"{self.path}, line 1")  # never write a header its reader refuses
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "x", encoding="utf-8")  # noqa: SIM115 (held open for the session)
        self._pending: list[str] = []
        self.trials = 0
        self._write([header])

    def _write(self, records: list[dict[str, Any]]) -> None:
        text = "".join(json.dumps(r, allow_nan=False) + "\n" for r in records)
        self._file.write(text)
        self._file.flush()
        os.fsync(self._file.fileno())

    def step(
        self,
        trial: int,
        t: int,
        time: float,
        raw: Any,
        u: Any,
        x: Any,
        a: Any,
        pos: Any,
        next_pos: Any,
        target: Any,
        reward: float,
    ) -> None:
        """Keep one step of the trial in progress (written when the trial ends)."""
        record = {
            "type": "step",
            "trial": trial,
            "t": t,
            "time": round(float(time), 6),
            "raw": _vec(raw),
            "u": _vec(u),
            "x": _vec(x),
            "a": _vec(a),
            "pos": _vec(pos),
            "next_pos": _vec(next_pos),
            "target": _vec(target),
            "reward": float(reward),
        }
        self._pending.append(json.dumps(record, allow_nan=False) + "\n")

    def end_trial(self, trial: int, **fields: Any) -> None:
        """Append the trial's steps and its ``trial`` line, then flush and sync."""
        record = {"type": "trial", "trial": trial, **fields}
        self._file.write("".join(self._pending) + json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self._pending = []
        self.trials += 1

    def discard_trial(self) -> None:
        """Forget the steps of an unfinished trial (the session ended in the middle of it)."""
        self._pending = []

    def update(self, **fields: Any) -> None:
        self._write([{"type": "update", **fields}])

    def close(self, reason: str) -> None:
        """Write the ``end`` line and close; the steps of an unfinished trial are not written."""
        if self._file.closed:
            return
        self._pending = []
        self._write([{"type": "end", "reason": reason, "trials": self.trials}])
        self._file.close()


@dataclass
class Trial:
    """One completed reach, as recorded."""

    index: int
    steps: int
    reached: bool
    ret: float
    reach_s: float
    theta_deg: float
    start: Tensor  # (2,)
    target: Tensor  # (2,)
    time: Tensor  # (T,) seconds since the session began
    raw: Tensor  # (T, 2) raw input, device frame
    u: Tensor  # (T, 2) intended command
    x: Tensor  # (T, 2) twisted joystick, the machine's state
    a: Tensor  # (T, 2) machine action
    pos: Tensor  # (T + 1, 2) object centre before each step, and after the last
    reward: Tensor  # (T,)
    block: int = 0
    """The schedule's block the trial was played in (0 without a schedule)."""
    distortion: dict[str, Any] | None = None
    """The trial's task: distortion, its keys and clamp (None in sessions recorded before them)."""


class Updates(Sequence[dict[str, Any]]):
    """A session's update lines, kept as columns (a few dozen bytes a line, not a parsed record
    each): ``updates[j]`` is the j-th line's record, made when it is asked for, with the fields of
    the format (``update``, ``after_trial``, ``applied``, ``grad``, ``theta_deg``, and ``baseline``
    and ``theta_deg_before`` where the line has them); other keys are not kept. Read-only."""

    def __init__(self) -> None:
        self._ints = array.array("q")  # update, after_trial of each line
        self._applied = bytearray()
        self._has = bytearray()  # bit 0: a baseline, bit 1: a theta_deg_before
        self._theta = array.array("d")  # theta_deg, theta_deg_before (0 where absent) of each line
        self._numbers = array.array("d")  # each line's grad, then its baseline
        self._ends = array.array("q", [0])  # where each line's grad, then its baseline, ends

    def _add(self, record: dict[str, Any]) -> None:
        """Keep an update line (its fields checked by the reader)."""
        baseline, before = record.get("baseline"), record.get("theta_deg_before")
        self._ints.extend((record["update"], record["after_trial"]))
        self._applied.append(record["applied"])
        self._has.append((baseline is not None) | (before is not None) << 1)
        self._theta.extend((float(record["theta_deg"]), 0.0 if before is None else float(before)))
        self._numbers.extend(float(g) for g in record["grad"])
        self._ends.append(len(self._numbers))
        self._numbers.extend(float(b) for b in baseline or ())
        self._ends.append(len(self._numbers))

    def __len__(self) -> int:
        return len(self._applied)

    def _record(self, j: int) -> dict[str, Any]:
        start, mid, end = self._ends[2 * j], self._ends[2 * j + 1], self._ends[2 * j + 2]
        record: dict[str, Any] = {
            "type": "update",
            "update": self._ints[2 * j],
            "after_trial": self._ints[2 * j + 1],
            "applied": bool(self._applied[j]),
            "grad": self._numbers[start:mid].tolist(),
        }
        if self._has[j] & 1:
            record["baseline"] = self._numbers[mid:end].tolist()
        if self._has[j] & 2:
            record["theta_deg_before"] = self._theta[2 * j + 1]
        record["theta_deg"] = self._theta[2 * j]
        return record

    def __getitem__(self, j: int | slice) -> Any:  # a record, or a list of them for a slice
        if isinstance(j, slice):
            return [self._record(i) for i in range(*j.indices(len(self)))]
        if not -len(self) <= j < len(self):
            raise IndexError("update index out of range")
        return self._record(j % len(self))

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (self._record(j) for j in range(len(self)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or len(other) != len(self):
            return False
        return all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Updates({len(self)} lines)"


@dataclass
class Session:
    """A session read back: its header, completed trials and updates."""

    path: Path
    header: dict[str, Any]
    trials: list[Trial]
    updates: Updates
    end: dict[str, Any] | None  # None: the session did not end normally (crash, kill)
    warnings: list[str] = field(default_factory=list)

    @property
    def config(self) -> dict[str, Any]:
        return self.header["config"]

    @property
    def env(self) -> dict[str, Any]:
        return self.header["config"]["env"]


_STEP_KEYS = {
    "trial": int,
    "t": int,
    "time": float,
    "raw": list,
    "u": list,
    "x": list,
    "a": list,
    "pos": list,
    "next_pos": list,
    "target": list,
    "reward": float,
}
_TRIAL_KEYS = {
    "trial": int,
    "steps": int,
    "reached": bool,
    "return": float,
    "reach_s": float,
    "theta_deg": float,
    "start": list,
    "target": list,
}
_UPDATE_KEYS = {"update": int, "after_trial": int, "applied": bool, "grad": list, "theta_deg": float}
_UPDATE_OPTIONAL = {"baseline": list, "theta_deg_before": float}
_END_KEYS = {"reason": str, "trials": int}
_ENV_KEYS = ("bias_deg", "screen", "target_radius", "object_radius", "v_max", "dt", "max_steps")


MAX_STEPS = 1_000_000
"""Most steps a recorded trial may have (``env.max_steps`` is capped at it where sessions are written)."""
MAX_BLOCK = 1_000_000
"""Largest schedule block index a trial may name."""
MAX_LINE = 1 << 20
"""Longest line read (bytes): a step line is a few hundred bytes, the header a few kilobytes."""
MAX_MAGNITUDE = 1e6
"""Largest magnitude of any recorded number (positions, commands, rewards, times, angles)."""
MAX_COMMAND = 10.0
"""Largest recorded command ``|u|``, in units of the header's ``v_max`` (the stick's full
deflection is 1, or sqrt 2 on a square gate)."""


class _SkipTrialError(ValueError):
    """A malformed trial: its lines are skipped with a warning, the rest of the file is read."""


def _number(value: Any, where: str, what: str) -> float:
    """A finite JSON number of magnitude <= MAX_MAGNITUDE (bools, NaN, inf and huge ints refused)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _SkipTrialError(f"{where}: {what} should be a number, got {value!r}")
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:
        raise _SkipTrialError(f"{where}: {what}={value} is out of range (|x| <= {MAX_MAGNITUDE:g})")
    if not math.isfinite(value) or abs(value) > MAX_MAGNITUDE:
        raise _SkipTrialError(f"{where}: {what}={value!r} is out of range (finite, |x| <= {MAX_MAGNITUDE:g})")
    return float(value)


def _check_keys(record: dict[str, Any], keys: dict[str, type], where: str) -> None:
    for key, kind in keys.items():
        if key not in record:
            raise SessionError(f"{where}: a {record['type']} record without {key!r}")
        value = record[key]
        ok = (
            isinstance(value, int | float) and not isinstance(value, bool)
            if kind is float
            else isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
        )
        if not ok:
            raise SessionError(f"{where}: {record['type']}.{key} should be {kind.__name__}, got {value!r}")
        if kind is list and (
            (key not in ("grad", "baseline") and len(value) != 2)
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value)
        ):
            size = "numbers" if key in ("grad", "baseline") else "2 numbers"
            raise SessionError(f"{where}: {record['type']}.{key} should hold {size}, got {value!r}")
        if kind is int and abs(value) > 2**53:
            raise SessionError(f"{where}: {record['type']}.{key}={value} is out of range (|x| <= 2**53)")
        for i, c in enumerate(value if kind is list else [value] if kind is float else []):
            try:
                _number(c, where, f"{record['type']}.{key}" + (f"[{i}]" if kind is list else ""))
            except _SkipTrialError as err:
                if record["type"] in ("step", "trial"):
                    raise
                raise SessionError(str(err)) from None


_ENV_RULES: dict[str, tuple[str, Any]] = {
    "bias_deg": ("a number in [-180, 180]", lambda v: -180 <= v <= 180),
    "screen": (f"a number in (0, {MAX_MAGNITUDE:g}]", lambda v: 0 < v <= MAX_MAGNITUDE),
    "target_radius": (f"a number in (0, {MAX_MAGNITUDE:g}]", lambda v: 0 < v <= MAX_MAGNITUDE),
    "object_radius": (f"a number in (0, {MAX_MAGNITUDE:g}]", lambda v: 0 < v <= MAX_MAGNITUDE),
    "v_max": (f"a number in (0, {MAX_MAGNITUDE:g}]", lambda v: 0 < v <= MAX_MAGNITUDE),
    "dt": (f"a number in (0, {MAX_MAGNITUDE:g}]", lambda v: 0 < v <= MAX_MAGNITUDE),
    "max_steps": (
        f"an integer in [1, {MAX_STEPS}]",
        lambda v: isinstance(v, int) and 1 <= v <= MAX_STEPS,
    ),
}


def _shown(value: Any) -> str:
    """A value in a message: short (a long string or a big container is cut)."""
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_task(record: dict[str, Any], where: str) -> None:
    """A trial's optional ``block`` (an index) and ``distortion`` (its task, JSON of a few keys)."""
    k = record["trial"]
    block = record.get("block", 0)
    if not isinstance(block, int) or isinstance(block, bool) or not 0 <= block <= MAX_BLOCK:
        raise SessionError(
            f"{where}: trial.block should be an integer in [0, {MAX_BLOCK}], got {_shown(block)}"
        )
    task = record.get("distortion")
    if task is None:
        return
    if not isinstance(task, dict) or len(task) > 32:
        raise SessionError(
            f"{where}: trial.distortion should be a JSON object of the task's keys, got {_shown(task)}"
        )
    for key, value in task.items():
        _check_plain(value, f"{where}: trial {k}'s distortion.{key}", depth=2)
    for key, kind, want in (("distortion", str, "a name"), ("clamp", bool, "true or false")):
        if key in task and not isinstance(task[key], kind):
            raise SessionError(f"{where}: trial.distortion.{key} should be {want}, got {_shown(task[key])}")
    if "bias_deg" in task and (
        isinstance(task["bias_deg"], bool) or not isinstance(task["bias_deg"], int | float)
    ):
        raise SessionError(
            f"{where}: trial.distortion.bias_deg should be a number, got {_shown(task['bias_deg'])}"
        )
    drift = task.get("drift")
    if drift is not None and not (
        isinstance(drift, dict) and isinstance(drift.get("kind"), str) and isinstance(drift.get("key"), str)
    ):
        raise SessionError(
            f"{where}: trial.distortion.drift should name its kind and key, got {_shown(drift)}"
        )


def _check_plain(value: Any, where: str, depth: int) -> None:
    """A small JSON value: finite numbers in range, short strings, shallow short containers."""
    if value is None or isinstance(value, bool):
        return
    if isinstance(value, int | float):
        try:
            _number(value, where, "the value")
        except _SkipTrialError as err:
            raise SessionError(str(err)) from None
    elif isinstance(value, str):
        if len(value) > 256:
            raise SessionError(f"{where}: a string of {len(value)} characters (at most 256)")
    elif isinstance(value, list | dict) and depth > 0 and len(value) <= 64:
        for v in value.values() if isinstance(value, dict) else value:
            _check_plain(v, where, depth - 1)
    else:
        raise SessionError(f"{where}: should be a number, a name or a short list, got {_shown(value)}")


def _check_header(header: Any, where: str) -> dict[str, Any]:
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise SessionError(
            f"{where}: not a torchcoadapt session file (its first line is not a header with "
            f'"format": "{FORMAT}")'
        )
    version = header.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise SessionError(f"{where}: the header has no integer format version")
    if version > VERSION:
        raise SessionError(f"{where}: format version {version} is newer than this reader's ({VERSION})")
    if version < 1:
        raise SessionError(f"{where}: format version {version} does not exist (versions 1 to {VERSION})")
    config = header.get("config")
    if not isinstance(config, dict):
        raise SessionError(f"{where}: the header's config should be a JSON object, got {_shown(config)}")
    for section in ("env", "play", "train", "human", "policy", "schedule"):
        if section in config and not isinstance(config[section], dict):
            raise SessionError(
                f"{where}: the header's config.{section} should be a JSON object, "
                f"got {_shown(config[section])}"
            )
    if "meta" in header and not isinstance(header["meta"], dict):
        raise SessionError(
            f"{where}: the header's meta should be a JSON object, got {_shown(header['meta'])}"
        )
    play = config.get("play", {})
    if "adapt" in play and not isinstance(play["adapt"], bool):
        raise SessionError(
            f"{where}: the header's config.play.adapt should be true or false, got {_shown(play['adapt'])}"
        )
    env = config.get("env")
    if not isinstance(env, dict) or any(k not in env for k in _ENV_KEYS):
        raise SessionError(f"{where}: the header's config lacks env ({', '.join(_ENV_KEYS)})")
    for key, (allowed, ok) in _ENV_RULES.items():
        value = env[key]
        number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not number or not ok(value):
            raise SessionError(
                f"{where}: the header's env.{key}={value!r} is not allowed: it must be {allowed}"
            )
    return header


_COLUMNS = ("time", "raw", "u", "x", "a", "next_pos", "reward")


class _Steps:
    """The step lines of the trial in progress, kept as columns of float64 (8 bytes a number,
    not a parsed record each): a session's memory is its trials' numbers."""

    def __init__(self) -> None:
        self.trial: int | None = None
        self.n = 0
        self.wrong: tuple[int, int] | None = None  # the first (trial, t) out of place
        self.max_u = 0.0
        self.cols = {c: array.array("d") for c in _COLUMNS}

    def __bool__(self) -> bool:
        return self.n > 0

    def __len__(self) -> int:
        return self.n

    def add(self, s: dict[str, Any]) -> None:
        if self.n == 0:
            self.trial = s["trial"]
        if self.wrong is None and (s["trial"] != self.trial or s["t"] != self.n):
            self.wrong = (s["trial"], s["t"])
        for c in _COLUMNS:
            v = s[c]
            if isinstance(v, list):
                self.cols[c].extend(float(x) for x in v)
            else:
                self.cols[c].append(float(v))
        self.max_u = max(self.max_u, math.hypot(*s["u"]))
        self.n += 1

    def column(self, c: str, width: int) -> Tensor:
        data = self.cols[c]
        t = (
            torch.frombuffer(data, dtype=torch.float64).clone()
            if len(data)
            else torch.zeros(0, dtype=torch.float64)
        )
        return t.reshape(self.n, width) if width > 1 else t


def _trial(record: dict[str, Any], steps: _Steps, where: str, v_max: float, target_radius: float) -> Trial:
    k = record["trial"]
    if len(steps) != record["steps"] or (steps and (steps.trial != k or steps.wrong is not None)):
        wrong = (
            f"; the first out of place is trial {steps.wrong[0]}, step {steps.wrong[1]}"
            if steps.wrong
            else ""
        )
        raise SessionError(
            f"{where}: trial {k} says {record['steps']} steps, but the {len(steps)} step lines before "
            f"it are not its steps 0..{record['steps'] - 1}{wrong}"
        )
    if not steps:
        raise _SkipTrialError(f"{where}: trial {k} has no step (it started inside its target)")
    if record["start"] == record["target"]:
        raise _SkipTrialError(f"{where}: trial {k} starts at its target (no direction to reach in)")
    if steps.max_u > MAX_COMMAND * v_max:
        raise _SkipTrialError(f"{where}: trial {k}: |u| is above {MAX_COMMAND:g} x v_max")
    start = torch.tensor(record["start"], dtype=torch.float64)
    pos = torch.cat([start[None], steps.column("next_pos", 2)])  # (T + 1, 2)
    return Trial(
        index=k,
        steps=record["steps"],
        reached=record["reached"],
        ret=float(record["return"]),
        reach_s=float(record["reach_s"]),
        theta_deg=float(record["theta_deg"]),
        start=start,
        target=torch.tensor(record["target"], dtype=torch.float64),
        time=steps.column("time", 1),
        raw=steps.column("raw", 2),
        u=steps.column("u", 2),
        x=steps.column("x", 2),
        a=steps.column("a", 2),
        pos=pos,
        reward=steps.column("reward", 1),
        block=int(record.get("block", 0)),
        distortion=record.get("distortion"),
    )


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _lines(f: BinaryIO) -> Iterator[tuple[bytes, bool]]:
    """The file's lines without their newline, each with whether it ended with one; at most
    :data:`MAX_LINE` bytes are held at a time."""
    while True:
        raw = f.readline(MAX_LINE + 1)
        if not raw:
            return
        if len(raw) > MAX_LINE and not raw.endswith(b"\n"):
            yield raw, False  # too long: reported by the caller
            while raw and not raw.endswith(b"\n"):  # skip the rest of the line
                raw = f.readline(MAX_LINE + 1)
            continue
        yield (raw[:-1], True) if raw.endswith(b"\n") else (raw, False)


def read_session(path: Path | str) -> Session:
    """Read and check a ``session.jsonl``, streaming it line by line (memory grows with the
    numbers of the trials and updates kept, held as columns, not with the file's text).

    Skipped with a :class:`SessionWarning`: a truncated last line (no newline, not JSON: the
    writer was killed mid-write), the steps of an unfinished trial, and a malformed trial (a
    number that is not finite or is out of range, a trial without a step, a command far beyond
    ``v_max``). Refused with a :class:`SessionError` naming the line: a foreign file, a bad header
    (format, version, ``env``), a line that is not JSON (NaN and Infinity are not JSON, nor are
    nesting too deep or a line over :data:`MAX_LINE` bytes), a record of the wrong shape, and a
    trial index that repeats or goes back, a trial of more than :data:`MAX_STEPS` steps.

    Each file is read once: the last session read is kept, and returned again (its warnings
    warned again) while the file is unchanged (same inode, size and modification time), so that
    a config check and the run that follows share one reading.
    """
    global _LAST
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        st = None
    if st is None or not path.is_file():
        raise SessionError(f"{path}: no such file")
    key = (os.path.abspath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
    if _LAST is not None and _LAST[0] == key:
        session = _LAST[1]
    else:
        _LAST = None  # the previous one is not held while this one is read
        session = _read_session(path)
        _LAST = (key, session)
    for note in session.warnings:
        warnings.warn(note, SessionWarning, stacklevel=2)
    return dataclasses.replace(session, trials=list(session.trials))  # its Updates are read-only


_LAST: tuple[tuple[Any, ...], Session] | None = None
"""The last session read, with the identity of its file (:func:`read_session`)."""


def _read_session(path: Path) -> Session:
    notes: list[str] = []
    trials: list[Trial] = []
    updates = Updates()
    end: dict[str, Any] | None = None
    pending = _Steps()
    header: dict[str, Any] | None = None
    last_trial = -1  # the last trial index read
    skipping: Any = None  # the index of a malformed trial whose lines are being skipped
    try:
        f = open(path, "rb")  # noqa: SIM115 (closed below)
    except OSError as err:
        raise SessionError(f"{path}: cannot be read ({err.strerror})") from None
    with f:
        lines = _lines(f)
        nxt = next(lines, None)
        i = 0
        while nxt is not None:
            (raw, complete), nxt = nxt, next(lines, None)
            i += 1
            where = f"{path}, line {i}"
            if i == 1 and not raw.strip() and nxt is None:
                break
            try:
                if len(raw) > MAX_LINE:
                    raise ValueError(f"the line is longer than {MAX_LINE} bytes")
                record = json.loads(raw.decode("utf-8"), parse_constant=_refuse_constant)
            except (UnicodeDecodeError, ValueError, RecursionError) as err:
                why = "nested too deeply" if isinstance(err, RecursionError) else str(err)[:200]
                if i == 1:
                    raise SessionError(
                        f"{where}: not a torchcoadapt session file (not JSON: {why})"
                    ) from None
                if nxt is None and not complete:
                    notes.append(f"{path}: skipped a truncated last line (line {i})")
                    continue
                raise SessionError(f"{where}: corrupt session file, not JSON ({why})") from None
            if i == 1:
                header = _check_header(record, where)
                v_max = float(header["config"]["env"]["v_max"])
                radius = float(header["config"]["env"]["target_radius"])
                continue
            if not isinstance(record, dict) or "type" not in record:
                raise SessionError(f"{where}: corrupt session file, a record without a type")
            if end is not None:
                raise SessionError(f"{where}: corrupt session file, a record after the end line")
            kind = record["type"]
            if skipping is not None and kind in ("step", "trial") and record.get("trial") == skipping:
                if kind == "trial":  # the end of the malformed trial
                    last_trial, skipping = max(last_trial, skipping), None
                continue
            try:
                if kind in ("step", "trial"):
                    _check_keys(record, _STEP_KEYS if kind == "step" else _TRIAL_KEYS, where)
                    if kind == "trial":
                        _check_task(record, where)
                        if record["steps"] > MAX_STEPS:
                            raise SessionError(
                                f"{where}: trial.steps={record['steps']} is out of range "
                                f"(at most {MAX_STEPS})"
                            )
                    if record["trial"] <= last_trial:
                        raise SessionError(
                            f"{where}: trial {record['trial']} comes after trial {last_trial} "
                            "(a repeated or out-of-order trial index)"
                        )
                if kind == "step":
                    if len(pending) >= MAX_STEPS:
                        raise SessionError(
                            f"{where}: trial {record['trial']} has more than {MAX_STEPS} steps"
                        )
                    pending.add(record)
                elif kind == "trial":
                    last_trial = record["trial"]
                    steps, pending = pending, _Steps()
                    trials.append(_trial(record, steps, where, v_max, radius))
                elif kind == "update":
                    _check_keys(record, _UPDATE_KEYS, where)
                    given = {k: record[k] for k in _UPDATE_OPTIONAL if k in record}
                    _check_keys({"type": kind, **given}, {k: _UPDATE_OPTIONAL[k] for k in given}, where)
                    updates._add(record)
                elif kind == "end":
                    _check_keys(record, _END_KEYS, where)
                    end = record
                else:
                    raise SessionError(f"{where}: corrupt session file, unknown record type {kind!r}")
            except _SkipTrialError as err:
                notes.append(f"skipped a malformed trial: {err}")
                pending = _Steps()
                if kind == "step":
                    skipping = record["trial"]  # its other lines are skipped too
                else:
                    last_trial = max(last_trial, record["trial"])
    if header is None:
        raise SessionError(f"{path}: empty file, not a torchcoadapt session")
    if pending:
        notes.append(f"{path}: skipped {len(pending)} steps of unfinished trial {pending.trial}")
    return Session(path=path, header=header, trials=trials, updates=updates, end=end, warnings=notes)
