"""Checkpoints: everything a run needs to continue, written atomically, read back safely.

A run directory holds one checkpoint, ``checkpoint.pt``, rewritten every
``train.checkpoint_every`` updates, at the end, and when a signal stops the run. The file is a
one-line text header followed by a ``torch.save`` archive::

    torchcoadapt-checkpoint 1 update=20 size=4711 sha256=<64 hex digits>\\n
    <size bytes: torch.save(payload)>

The header says what the file is (``head -1 checkpoint.pt``) and lets a reader refuse a foreign,
truncated or corrupt file before it touches the archive; the archive is read with
``torch.load(weights_only=True)``, which restores tensors, numbers, strings and containers only:
a checkpoint can never run code.

Writing goes to a temporary file in the same directory, flushed and fsynced, then
``os.replace``d over the old checkpoint, so a crash mid-write leaves the previous one intact.

What the payload holds (all that the next update depends on): the update index (updates
completed, also the next TensorBoard step), the policy's and the human's ``state_dict`` (a learning
human keeps its state in buffers), the optimiser's ``state_dict``, the run's ``torch.Generator``
state and the global torch CPU RNG state, the per-update histories ``summary.json`` is built from,
the live trial-steps and training seconds so far, the engines that ran (engine -> updates), the
last update's scalars (the HParams entry's metrics, written at the run's end: also when a run
killed after its last checkpoint is resumed there), and the validated config as JSON.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.utils.serialization.config  # torch.save imports it on its first use, in a run's clock
from torch import Tensor, nn

from torchcoadapt.config.schema import Config
from torchcoadapt.records.durable import CheckpointError, write_encoded
from torchcoadapt.records.rundir import CHECKPOINT_FILE

FORMAT = "torchcoadapt-checkpoint"
VERSION = 1
FILENAME = CHECKPOINT_FILE
MAX_HEADER = 512
"""Bytes read when looking for the header line; a longer first line is not a checkpoint."""
MAX_BODY_SHARE = 0.5
"""The largest checkpoint read: this share of the machine's memory (a larger one is refused from its
header, before a byte of its body is read)."""
RESUMABLE_KEYS = ("resume", "train.updates", "train.checkpoint_every", "log.progress")
"""Config keys that may differ between a checkpoint and the run resuming it; any other is refused."""
SPLIT_TAGS = (
    "human/compensation_deg",
    "machine/compensation_deg",
    "task/residual_deg",
    "task/direction_error_deg",
    "task/steps",
    "task/path_efficiency",
)
"""Scalars kept per update in ``summary.json`` (``curves``; ``final``: last update; ``tail``: last 10 %)."""

HISTORIES = ("theta_deg", "grad", *SPLIT_TAGS)
"""Per-update histories every run keeps, each a list of CPU tensors: (P,) for theta and the
gradient, (1,) population means for the split tags."""


@dataclass
class RunState:
    """Where a run stands between updates: what :class:`Checkpointer` saves besides the modules."""

    update: int = 0
    """Updates completed: the index of the next update and the next TensorBoard step."""
    history: dict[str, list[Tensor]] = field(default_factory=lambda: {k: [] for k in HISTORIES})
    """Per-update values, tag -> one (P,) CPU tensor per completed update."""
    trial_steps: int = 0
    """Live trial-steps simulated so far."""
    trials: int = 0
    """Trials simulated so far, summed over learners (more than updates x N when until-converged)."""
    train_s: float = 0.0
    """Seconds spent in the update loop so far, over every session of the run."""
    engines: dict[str, int] = field(default_factory=dict)
    """The engines that ran the updates so far: engine -> updates it ran (``summary.json``'s engines)."""
    last: dict[str, float] = field(default_factory=dict)
    """The scalars of the last update completed (its ``task/success`` and ``task/return`` are the
    HParams entry's)."""


def config_dict(cfg: Config) -> dict[str, Any]:
    """The config as plain JSON data (enums by value), the form stored in and compared with a checkpoint."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def config_diff(saved: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(key, saved value, current value)`` for every dotted key whose value differs."""
    out: list[tuple[str, Any, Any]] = []
    for key in sorted(set(saved) | set(now)):
        a, b = saved.get(key, "<absent>"), now.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append((f"{prefix}{key}", a, b))
    return out


def write_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` to ``path`` atomically: temporary file, flush, fsync, ``os.replace``."""
    write_encoded(path, encode_checkpoint(payload))


def encode_checkpoint(payload: dict[str, Any]) -> bytes:
    """The file's bytes for ``payload``: its header line, then ``torch.save(payload)``."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    header = (
        f"{FORMAT} {VERSION} update={int(payload['update'])} size={len(body)} "
        f"sha256={hashlib.sha256(body).hexdigest()}\n"
    ).encode()
    return header + body


def _parse_header(path: Path, line: bytes) -> dict[str, str]:
    foreign = CheckpointError(
        f"{path} is not a torchcoadapt checkpoint (its first line is not "
        f"'{FORMAT} <version> update=.. size=.. sha256=..')"
    )
    if not line.endswith(b"\n") or not line.startswith(FORMAT.encode() + b" "):
        raise foreign
    try:
        words = line.decode("ascii").split()
        fields = dict(w.split("=", 1) for w in words[2:])
        version = int(words[1])
    except (UnicodeDecodeError, ValueError, IndexError):
        raise foreign from None
    if version != VERSION:
        raise CheckpointError(
            f"{path} is a checkpoint of format version {version}; this torchcoadapt reads version {VERSION}"
        )
    if not {"update", "size", "sha256"} <= set(fields) or not fields["size"].isdigit():
        raise foreign
    return fields


def _memory_bytes() -> int:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover (no sysconf: no cap but the header's)
        return 1 << 62


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """The payload of a checkpoint file, after checking its header, length and sha256.

    The header line is read first (at most :data:`MAX_HEADER` bytes) and checked against the
    file's size before any of the body is read; a body larger than :data:`MAX_BODY_SHARE` of the
    machine's memory is refused from its header. Then the payload is checked field by field
    (:func:`check_payload`): a correct hash over a wrong payload is refused too.

    Raises :class:`CheckpointError` (one line naming the file and the field) for a missing,
    foreign, truncated, oversized or corrupt file, for one holding anything but tensors, numbers,
    strings and containers (``weights_only=True``), and for a payload of the wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with open(path, "rb") as f:
            line = f.readline(MAX_HEADER)
            fields = _parse_header(path, line)
            size = int(fields["size"])
            total = os.fstat(f.fileno()).st_size
            after = total - len(line)
            if after < size:
                raise CheckpointError(f"{path} is truncated: {after} of {size} bytes after the header")
            if after > size:
                raise CheckpointError(f"{path} is corrupt: {after - size} bytes follow its {size}-byte body")
            if size > MAX_BODY_SHARE * _memory_bytes():
                raise CheckpointError(
                    f"{path} says its body is {size} bytes, more than {MAX_BODY_SHARE:.0%} of this "
                    "machine's memory; it is not read"
                )
            body = f.read(size)
    except OSError as err:
        raise CheckpointError(f"{path} cannot be read ({err.strerror or err})") from None
    if len(body) != size or hashlib.sha256(body).hexdigest() != fields["sha256"]:
        raise CheckpointError(f"{path} is corrupt: its contents do not match the sha256 in its header")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        lines = [ln.strip() for ln in str(err).splitlines() if "Unsupported global" in ln]
        why = lines[0] if lines else type(err).__name__
        raise CheckpointError(f"{path} holds objects that a safe load refuses ({why})") from None
    except (RuntimeError, zipfile.BadZipFile, EOFError, ValueError, TypeError) as err:
        why = " ".join(str(err).split())[:200]
        raise CheckpointError(f"{path} is corrupt: torch.load failed ({why})") from None
    check_payload(path, payload)
    if payload["update"] != int(fields["update"]):
        raise CheckpointError(f"{path} is corrupt: its header and its contents name different updates")
    return payload


_REQUIRED = ("format", "version", "config", "update", "policy", "human", "optimizer", "generator")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_payload(path: Path | str, payload: Any) -> None:
    """Refuse, in one line naming the field and what it must be, a payload that a run could not
    continue from: the keys of :data:`_REQUIRED`, ``update`` a count, ``config`` a JSON object,
    the modules' and optimiser's states mappings, the generator's state a byte tensor, each history
    of :data:`HISTORIES` a float tensor of ``update`` rows, ``trial_steps`` and ``trials`` counts,
    ``train_s`` finite seconds, ``engines`` engine names -> counts of at most ``update`` updates in
    all, ``last`` tag names -> numbers (both optional: absent in checkpoints of earlier versions).
    :meth:`Checkpointer.encode` checks what it writes the same way."""

    def bad(key: str, want: str, value: Any) -> CheckpointError:
        shown = type(value).__name__ if isinstance(value, Tensor | dict | list) else repr(value)[:60]
        return CheckpointError(f"{path} is corrupt: its {key} must be {want}, not {shown}")

    if not isinstance(payload, dict) or payload.get("format") != FORMAT or not set(_REQUIRED) <= set(payload):
        missing = sorted(set(_REQUIRED) - set(payload)) if isinstance(payload, dict) else list(_REQUIRED)
        raise CheckpointError(f"{path} is not a torchcoadapt checkpoint (missing: {', '.join(missing)})")
    update = payload["update"]
    if not _is_int(update) or update < 0:
        raise bad("update", "a count of updates (an integer >= 0)", update)
    config = payload["config"]
    try:
        parsed = json.loads(config) if isinstance(config, str) else None
    except ValueError:
        parsed = None
    if not isinstance(parsed, dict):
        raise bad("config", "the run's config as a JSON object", config)
    for key in ("policy", "human", "optimizer"):
        if not isinstance(payload[key], dict):
            raise bad(key, "a state dict (a mapping)", payload[key])
    for key in ("generator", "torch_rng"):
        value = payload.get(key, torch.empty(0, dtype=torch.uint8))
        if not isinstance(value, Tensor) or value.dtype != torch.uint8 or value.dim() != 1:
            raise bad(key, "a generator's state (a 1-d uint8 tensor)", value)
    history = payload.get("history", {})
    if not isinstance(history, dict) or set(history) != set(HISTORIES):
        raise bad("history", f"a mapping of {', '.join(HISTORIES)}", history)
    for key, h in history.items():
        if not isinstance(h, Tensor) or not h.is_floating_point() or h.shape[:1] != (update,):
            raise bad(f"history {key}", f"a float tensor of {update} rows (one an update)", h)
    for key in ("trial_steps", "trials"):
        value = payload.get(key, 0)
        if not _is_int(value) or value < 0:
            raise bad(key, "a count (an integer >= 0)", value)
    train_s = payload.get("train_s", 0.0)
    if isinstance(train_s, bool) or not isinstance(train_s, int | float) or not 0 <= train_s < math.inf:
        raise bad("train_s", "seconds (a finite number >= 0)", train_s)
    engines = payload.get("engines", {})
    if (
        not isinstance(engines, dict)
        or not all(isinstance(k, str) and _is_int(v) and v >= 0 for k, v in engines.items())
        or sum(engines.values()) > update
    ):
        raise bad(
            "engines", f"a mapping of engine names to counts of updates, {update} at most in all", engines
        )
    last = payload.get("last", {})
    if not isinstance(last, dict) or not all(
        isinstance(k, str) and isinstance(v, float | int) and not isinstance(v, bool) for k, v in last.items()
    ):
        raise bad("last", "a mapping of the last update's tags to numbers", last)


class Checkpointer:
    """Saves and restores a run's :class:`RunState` and modules in ``<run_dir>/checkpoint.pt``."""

    def __init__(self, run_dir: Path, cfg: Config) -> None:
        self.run_dir = run_dir
        self.path = run_dir / FILENAME
        self.cfg = cfg
        self.config_json = json.dumps(config_dict(cfg))  # the run's config, as every checkpoint stores it
        self.every = cfg.train.checkpoint_every
        self.last_update: int | None = None
        """The update index of the last checkpoint written or read in this process."""

    def due(self, update: int) -> bool:
        """Whether a checkpoint is due after ``update`` completed updates."""
        return self.every > 0 and update % self.every == 0 and update != self.last_update

    def describe_last(self) -> str:
        """The last good checkpoint in words, for messages."""
        if self.last_update is None:
            when = f"after update {self.every}" if self.every else "at the end"
            return f"none yet (the first is written {when})"
        return f"{self.path} (after {self.last_update} updates)"

    def refuse_existing(self) -> None:
        """A new run must not overwrite another run's checkpoint."""
        if self.path.exists():
            raise CheckpointError(
                f"{self.run_dir} already holds a checkpoint ({self.path.name}); pass "
                f"resume={self.run_dir} to continue that run, or choose another hydra.run.dir"
            )

    def encode(
        self,
        state: RunState,
        policy: nn.Module,
        human: nn.Module,
        optimizer: torch.optim.Optimizer,
        generator: torch.Generator,
    ) -> bytes:
        """The checkpoint's bytes of the run as it is now (a snapshot: the run may go on while
        :meth:`write` puts them on disk)."""
        payload = {
            "format": FORMAT,
            "version": VERSION,
            "torch_version": str(torch.__version__),
            "config": self.config_json,
            "update": state.update,
            "tensorboard_step": state.update,  # the next step logged; purge_step on resume
            "policy": policy.state_dict(),
            "human": human.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "history": {k: torch.stack(v) if v else torch.empty(0) for k, v in state.history.items()},
            "trial_steps": state.trial_steps,
            "trials": state.trials,
            "train_s": state.train_s,
            "engines": dict(state.engines),
            "last": {k: float(v) for k, v in state.last.items()},
        }
        check_payload(self.path, payload)  # never write what read_checkpoint refuses
        return encode_checkpoint(payload)

    def restore(
        self,
        resume: Path,
        policy: nn.Module,
        human: nn.Module,
        optimizer: torch.optim.Optimizer,
        generator: torch.Generator,
    ) -> RunState:
        """Load ``<resume>/checkpoint.pt`` into the modules, after checking file and config.

        Raises :class:`CheckpointError` (the run's files untouched) for a missing, damaged or
        foreign file, a config that differs outside :data:`RESUMABLE_KEYS`, or a checkpoint past
        ``train.updates``.
        """
        if resume.resolve() != self.run_dir.resolve():
            raise CheckpointError(f"a resumed run writes into its own directory {resume}, not {self.run_dir}")
        if not resume.is_dir():
            raise CheckpointError(f"resume={resume}: no such run directory")
        path = resume / FILENAME
        if not path.exists():
            raise CheckpointError(
                f"resume={resume}: the directory holds no {FILENAME} (the run stopped before its first "
                f"checkpoint, train.checkpoint_every={self.every}); start it afresh"
            )
        payload = read_checkpoint(path)
        try:
            saved = json.loads(payload["config"])
        except (TypeError, ValueError):
            raise CheckpointError(f"{path} is corrupt: its config is not JSON") from None
        diff = [d for d in config_diff(saved, config_dict(self.cfg)) if d[0] not in RESUMABLE_KEYS]
        if diff:
            lines = "; ".join(f"{k}: {a!r} in the checkpoint, {b!r} now" for k, a, b in diff)
            raise CheckpointError(
                f"{path} was written with another config ({lines}). Only "
                f"{', '.join(RESUMABLE_KEYS)} may change on resume; the command line adds to the "
                f"run's own overrides (from .hydra/overrides.yaml where the run has one)."
            )
        update = int(payload["update"])
        if update > self.cfg.train.updates:
            raise CheckpointError(
                f"{path} is after {update} updates, past train.updates={self.cfg.train.updates}; "
                f"pass train.updates={update} or more"
            )
        history = payload["history"]  # its keys and rows were checked by read_checkpoint
        try:  # every shape was fixed by the config checked above; a failure here is a damaged file
            policy.load_state_dict(payload["policy"])
            human.load_state_dict(payload["human"])
            optimizer.load_state_dict(payload["optimizer"])
            generator.set_state(payload["generator"])
            if "torch_rng" in payload:
                torch.set_rng_state(payload["torch_rng"])
        except (RuntimeError, KeyError, ValueError, TypeError, AttributeError, IndexError) as err:
            why = " ".join(str(err).split())[:300]
            raise CheckpointError(f"{path} does not fit this run ({type(err).__name__}: {why})") from None
        self.last_update = update
        return RunState(
            update=update,
            history={k: list(h.unbind(0)) for k, h in history.items()},
            trial_steps=int(payload.get("trial_steps", 0)),
            trials=int(payload.get("trials", 0)),
            train_s=float(payload.get("train_s", 0.0)),
            engines=dict(payload.get("engines", {})),
            last={k: float(v) for k, v in payload.get("last", {}).items()},
        )
