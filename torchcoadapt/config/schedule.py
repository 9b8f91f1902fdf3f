"""Block protocols of motor-adaptation studies: ``schedule.blocks``, shared by train, play and the figures.

A schedule is a list of blocks, each a mapping::

    {updates: 150, bias_deg: 30}                    150 updates under a 30 degree rotation
    {updates: 20, clamp: true}                      error-clamp trials: the screen goes straight at the target
    {updates: 200, bias_deg: 0, drift: {kind: sinusoid, amplitude: 20, period: 100}}

- ``updates``: the block's length (required, an integer >= 1); ``trials`` is a synonym. Training
  counts it in updates, a person's session in ``play`` in trials.
- Any of the distortion's keys of ``env`` (``distortion``, ``bias_deg``, ``gain``, ``mirror_deg``,
  ``shear``, ``matrix``) and ``clamp``: the block's task is ``env`` with these replaced. A key a
  block does not name keeps its ``env`` value (not the previous block's): a washout says
  ``bias_deg: 0``.
- ``clamp: true``: error-clamp trials (:meth:`~torchcoadapt.model.task.ReachTask.shown`): the
  human sees no error, and the machine does not learn from them (the learning step's
  ``adapt=False``).
- ``drift``: the block's value of one scalar key (``key``: ``bias_deg`` (default), ``mirror_deg``,
  ``shear``) changes at every update ``k = 0 .. L - 1`` of the block, from the block's own value
  ``v0``::

      ramp       v_k = v0 + (to - v0) k / (L - 1)
      sinusoid   v_k = v0 + amplitude sin(2 pi k / period)
      walk       v_k = v0 + sd (z_1 + ... + z_k),  z ~ N(0, 1) from the run's seed and the block's index

  (``bias_deg`` is kept in [-180, 180]).

The run's length is the blocks' total; a ``train.updates`` given on the command line that
disagrees is refused. Bad blocks are refused with one line naming the block and the key.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch

from torchcoadapt.config.schema import Config, ConfigError, check_distortion
from torchcoadapt.model.distortion import DISTORTION_KEYS
from torchcoadapt.model.task import TaskParams

BLOCK_KEYS = ("updates", "trials", "distortion", *DISTORTION_KEYS, "clamp", "drift")
"""The keys a block may have."""
DRIFT_KINDS = ("ramp", "sinusoid", "walk")
DRIFT_KEYS = ("bias_deg", "mirror_deg", "shear")
"""The scalar keys a drift may move."""
DRIFT_FIELDS = ("kind", "key", "to", "amplitude", "period", "sd")


@dataclass(frozen=True)
class Drift:
    """A block's continuous change of one key (module docstring)."""

    kind: str
    key: str = "bias_deg"
    to: float = 0.0
    amplitude: float = 0.0
    period: float = 100.0
    sd: float = 1.0


@dataclass(frozen=True)
class Block:
    """One block: its index, its first update (or trial), its length and its task."""

    index: int
    start: int
    length: int
    params: TaskParams
    """The block's task: ``env`` with the block's keys replaced (before any drift)."""
    drift: Drift | None = None
    walk: tuple[float, ...] = ()
    """For a random walk: the cumulated steps ``z_1 + ... + z_k``, k = 0 .. L - 1."""

    @property
    def end(self) -> int:
        return self.start + self.length

    def params_at(self, k: int) -> TaskParams:
        """The task at the block's ``k``-th update (``0 <= k < length``)."""
        d = self.drift
        if d is None:
            return self.params
        v0 = float(getattr(self.params, d.key))
        if d.kind == "ramp":
            v = v0 + (d.to - v0) * k / max(1, self.length - 1)
        elif d.kind == "sinusoid":
            v = v0 + d.amplitude * math.sin(2 * math.pi * k / d.period)
        else:
            v = v0 + d.sd * self.walk[k]
        if d.key == "bias_deg":
            v = min(180.0, max(-180.0, v))
        return replace(self.params, **{d.key: v})

    def describe(self) -> dict[str, Any]:
        """What ``summary.json`` and ``session.jsonl`` record of the block."""
        out: dict[str, Any] = {"block": self.index, "start": self.start, "end": self.end}
        out |= task_record(self.params)
        if self.drift is not None:
            out["drift"] = dict(vars(self.drift))
        return out


@dataclass(frozen=True)
class Schedule:
    """The blocks of a run; with no blocks, one block of ``env`` as it is."""

    blocks: tuple[Block, ...]
    given: bool = False
    """Whether the config gave blocks (else the one block is ``env`` for the whole run)."""

    @property
    def total(self) -> int:
        return self.blocks[-1].end

    def block_at(self, k: int) -> Block:
        """The block of update (or trial) ``k``; past the end, the last block."""
        for block in self.blocks:
            if k < block.end:
                return block
        return self.blocks[-1]

    def params_at(self, k: int) -> TaskParams:
        """The task of update (or trial) ``k``."""
        block = self.block_at(k)
        return block.params_at(min(k - block.start, block.length - 1))

    def describe(self) -> list[dict[str, Any]]:
        return [b.describe() for b in self.blocks]


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, (list, tuple)) else value


def task_record(p: TaskParams) -> dict[str, Any]:
    """The distortion of a task as plain values: ``distortion``, its keys and ``clamp``."""
    return {"distortion": p.distortion} | {
        key: _plain(getattr(p, key)) for key in (*DISTORTION_KEYS, "clamp")
    }


def _walk(seed: int, index: int, length: int) -> tuple[float, ...]:
    """``z_1 + ... + z_k`` for k = 0 .. length - 1, from a generator of the run's seed and the block."""
    g = torch.Generator().manual_seed((seed * 1_000_003 + index + 1) % 2**63)
    z = torch.randn(length, generator=g, dtype=torch.float64)
    z[0] = 0.0  # the walk starts at the block's own value
    return tuple(z.cumsum(0).tolist())


def _number(value: Any, where: str, allowed: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}={value!r} is not allowed: {where} must be {allowed}")
    return float(value)


def _drift(raw: Any, where: str) -> Drift:
    if not isinstance(raw, dict):
        raise ConfigError(
            f"{where}={raw!r} is not allowed: {where} must be a mapping, e.g. {{kind: ramp, to: 30}}"
        )
    unknown = sorted(set(raw) - set(DRIFT_FIELDS))
    if unknown:
        raise ConfigError(
            f"unknown key {where}.{unknown[0]}; allowed keys of a drift: {', '.join(DRIFT_FIELDS)}"
        )
    kind, key = raw.get("kind"), raw.get("key", "bias_deg")
    if kind not in DRIFT_KINDS:
        raise ConfigError(
            f"{where}.kind={kind!r} is not allowed: {where}.kind must be one of {', '.join(DRIFT_KINDS)}"
        )
    if key not in DRIFT_KEYS:
        raise ConfigError(
            f"{where}.key={key!r} is not allowed: {where}.key must be one of {', '.join(DRIFT_KEYS)}"
        )
    values = {
        f: _number(raw[f], f"{where}.{f}", "a finite number")
        for f in ("to", "amplitude", "period", "sd")
        if f in raw
    }
    if kind == "ramp" and "to" not in values:
        raise ConfigError(f"{where}.to is missing: a ramp needs the value it ends at")
    if values.get("period", 1.0) <= 0:
        raise ConfigError(f"{where}.period={values['period']!r} is not allowed: {where}.period must be > 0")
    if values.get("sd", 0.0) < 0:
        raise ConfigError(f"{where}.sd={values['sd']!r} is not allowed: {where}.sd must be >= 0")
    return Drift(kind=kind, key=key, **values)


def parse_blocks(
    raw: Sequence[Any], env: TaskParams, seed: int = 0, max_block: int | None = None
) -> Schedule:
    """The :class:`Schedule` of ``schedule.blocks`` over the task ``env`` (raises :class:`ConfigError`);
    ``max_block`` cuts every block to at most that length (a smoke run of a protocol)."""
    if not raw:
        block = Block(index=0, start=0, length=1, params=env)
        return Schedule((block,))
    blocks: list[Block] = []
    start = 0
    for i, item in enumerate(raw):
        where = f"schedule.blocks[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(
                f"{where}={item!r} is not allowed: a block must be a mapping,"
                " e.g. {updates: 100, bias_deg: 30}"
            )
        unknown = [k for k in item if k not in BLOCK_KEYS]
        if unknown:
            raise ConfigError(
                f"unknown key {where}.{unknown[0]}; allowed keys of a block: {', '.join(BLOCK_KEYS)}"
            )
        lengths = [k for k in ("updates", "trials") if k in item]
        if len(lengths) != 1:
            raise ConfigError(f"{where} must give its length as updates (or its synonym trials), once")
        length = item[lengths[0]]
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ConfigError(
                f"{where}.{lengths[0]}={length!r} is not allowed: a block's length must be an integer >= 1"
            )
        if max_block is not None:
            length = min(length, max_block)
        changes = {k: v for k, v in item.items() if k in (*DISTORTION_KEYS, "distortion", "clamp")}
        if "clamp" in changes and not isinstance(changes["clamp"], bool):
            raise ConfigError(
                f"{where}.clamp={changes['clamp']!r} is not allowed: {where}.clamp must be true or false"
            )
        for key in ("bias_deg", "mirror_deg", "shear"):
            if key in changes:
                changes[key] = _number(changes[key], f"{where}.{key}", "a finite number")
        for key in ("gain", "matrix"):
            if key in changes and not (
                isinstance(changes[key], (list, tuple))
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in changes[key])
            ):
                raise ConfigError(
                    f"{where}.{key}={changes[key]!r} is not allowed: {where}.{key} must be a list of numbers"
                )
        try:
            params = replace(env, **changes)
        except TypeError as err:  # pragma: no cover - the keys were checked above
            raise ConfigError(f"{where}: {err}") from None
        check_distortion(params, f"{where}.")
        drift = _drift(item["drift"], f"{where}.drift") if "drift" in item else None
        walk = _walk(seed, i, length) if drift is not None and drift.kind == "walk" else ()
        blocks.append(Block(index=i, start=start, length=length, params=params, drift=drift, walk=walk))
        start += length
    return Schedule(tuple(blocks), given=True)


def schedule_of(cfg: Config, cli_updates: int | None = None) -> Schedule:
    """The run's schedule; with blocks, a ``train.updates`` given on the command line
    (``cli_updates``) must equal their total, or the run is refused."""
    env = TaskParams(**{f: getattr(cfg.env, f) for f in TaskParams.__dataclass_fields__})
    schedule = parse_blocks(list(cfg.schedule.blocks), env, cfg.seed, cfg.schedule.max_block)
    if schedule.given and cli_updates is not None and cli_updates != schedule.total:
        raise ConfigError(
            f"train.updates={cli_updates} is not allowed: schedule.blocks last {schedule.total} updates"
            " in all, and that total is the run's length (leave train.updates out or make it equal)"
        )
    return schedule


def run_length(cfg: Config, schedule: Schedule) -> int:
    """Updates of the run: the blocks' total, or ``train.updates`` without blocks."""
    return schedule.total if schedule.given else cfg.train.updates


def cli_updates(overrides: Sequence[str]) -> int | None:
    """The value of ``train.updates=...`` among command-line ``overrides``, if it is there."""
    for o in overrides:
        key, _, value = o.partition("=")
        if key.lstrip("+~") == "train.updates":
            try:
                return int(value)
            except ValueError:
                return None  # Hydra refuses a non-integer itself
    return None


def blocks_of_trials(blocks: Sequence[int], tasks: Sequence[dict[str, Any] | None]) -> list[dict[str, Any]]:
    """The blocks of a recorded session, from each trial's ``block`` and ``distortion`` (in order):
    ``describe()``-like entries with ``start`` and ``end`` counted in trials (none without a schedule)."""
    out: list[dict[str, Any]] = []
    for k, (index, task) in enumerate(zip(blocks, tasks, strict=True)):
        if out and out[-1]["block"] == index:
            out[-1]["end"] = k + 1
        else:
            out.append({"block": index, "start": k, "end": k + 1, **(task or {})})
    return out if len(out) > 1 or any(t is not None for t in tasks[:1]) else []


def block_label(block: dict[str, Any]) -> str:
    """A short name of a block (a ``describe()`` entry) for a figure: its clamp, drift or distortion."""
    if block.get("clamp"):
        return "clamp"
    if "drift" in block:
        return f"{block['drift']['kind']} {block['drift']['key']}"
    name = block.get("distortion", "rotation")
    if name == "rotation":
        return f"{float(block['bias_deg']):+g} deg"
    return str(name)


def shade_blocks(
    ax: Any, blocks: Sequence[dict[str, Any]], *, offset: float = 0.5, labels: bool = True
) -> None:
    """Shade the blocks (``describe()`` entries, or ``summary.json``'s ``blocks``) on a matplotlib axis
    whose x is the update (or trial) counted from 1: every other block grey, clamp blocks hatched,
    each labelled at the top."""
    for block in blocks:
        lo, hi = block["start"] + offset, block["end"] + offset
        if block.get("clamp"):
            ax.axvspan(lo, hi, facecolor="none", edgecolor="0.6", hatch="//", lw=0, zorder=0)
        elif block["block"] % 2:
            ax.axvspan(lo, hi, color="0.92", lw=0, zorder=0)
        if labels:
            ax.text(
                (lo + hi) / 2, 1.0, block_label(block), transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=7, color="0.35",
            )  # fmt: skip
