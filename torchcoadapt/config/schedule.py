"""Block protocols of motor-adaptation studies: ``schedule.blocks``, shared by train, play and the figures.

A schedule is a list of blocks, each a mapping::

    {updates: 150, bias_deg: 30}                    150 updates under a 30 degree rotation
    {updates: 20, clamp: true}                      error-clamp trials: the screen goes straight at the target
    {updates: 200, bias_deg: 0, drift: {kind: sinusoid, amplitude: 20, period: 100}}

- ``updates`` or ``trials``: the block's length (one of them, an integer >= 1), in its unit.
  Training counts ``updates`` in updates of ``train.trials_per_update = N`` trials, ``trials`` in
  trials; a person's session in ``play`` (and ``serve``) counts both in trials.

  On ``train.timeline=person`` (each pair's trials one after another) a block given in trials may
  end inside an update: each trial then runs under its own block's task and the human learns
  from it under that task, while the machine still steps once after every ``N`` trials, from all
  ``N`` of them (and not at all when any of them was an error-clamp trial). Such a straddling
  update is counted in the block of its first trial (``block_at``, ``params_at``, the per-block
  summaries), and its metrics describe its ``N`` trials under their own tasks. The training loop
  gives the learning step each trial's task (:meth:`Schedule.tasks_of_update`); a caller that
  does not refuses such a schedule (``straddle=False``). On ``train.timeline=batch`` the ``N``
  trials of an update run at once, under one task: there a block in trials must last a whole
  number of updates, and a drift given in trials is refused.
- Any of the distortion's keys of ``env`` (``distortion``, ``bias_deg``, ``gain``, ``mirror_deg``,
  ``shear``, ``matrix``) and ``clamp``: the block's task is ``env`` with these replaced. A key a
  block does not name keeps its ``env`` value (not the previous block's): a washout says
  ``bias_deg: 0``.
- ``clamp: true``: error-clamp trials (:meth:`~torchcoadapt.model.task.ReachTask.shown`): the
  human sees no error, and the machine does not learn from them (the learning step's
  ``adapt=False``).
- ``drift``: the block's value of one scalar key (``key``: ``bias_deg`` (default), ``mirror_deg``,
  ``shear``) changes at every step ``k = 0 .. L - 1`` of the block (an update, or a trial for a
  block given in trials), from the block's own value ``v0``::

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

from torchcoadapt.config.schema import Config, ConfigError, check_distortion, require_one_of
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
    """One block: its index, its first update (or trial), its length and its task.

    In a schedule of ``per_update > 1`` (training's, :func:`schedule_of`) ``start`` and ``length``
    count trials, and ``step`` is the trials of one of the block's own steps (``N`` for a block
    given in updates, 1 for one given in trials); otherwise they count the caller's own unit."""

    index: int
    start: int
    length: int
    params: TaskParams
    """The block's task: ``env`` with the block's keys replaced (before any drift)."""
    drift: Drift | None = None
    walk: tuple[float, ...] = ()
    """For a random walk: the cumulated steps ``z_1 + ... + z_k``, k = 0 .. L - 1."""
    step: int = 1
    """The trials (or the caller's units) of one of the block's steps: its unit."""
    unit: str = "updates"
    """The unit its length was given in: ``updates`` or ``trials``."""

    @property
    def end(self) -> int:
        return self.start + self.length

    def params_at(self, k: int) -> TaskParams:
        """The task at the block's ``k``-th update (``0 <= k < length``)."""
        d = self.drift
        if d is None:
            return self.params
        v0 = float(getattr(self.params, d.key))
        L = self.length // self.step  # the block's steps
        if d.kind == "ramp":
            v = v0 + (d.to - v0) * k / max(1, L - 1)
        elif d.kind == "sinusoid":
            v = v0 + d.amplitude * math.sin(2 * math.pi * k / d.period)
        else:
            v = v0 + d.sd * self.walk[k]
        if d.key == "bias_deg":
            v = min(180.0, max(-180.0, v))
        return replace(self.params, **{d.key: v})

    def describe(self, per_update: int = 1) -> dict[str, Any]:
        """What ``summary.json`` and ``session.jsonl`` record of the block: its ``start`` and ``end``
        in updates (of ``per_update`` trials; a fraction where it ends inside one), with
        ``start_trial`` and ``end_trial`` when they count trials (``per_update > 1``)."""

        def unit(trial: int) -> float | int:
            return trial // per_update if trial % per_update == 0 else trial / per_update

        out: dict[str, Any] = {"block": self.index, "start": unit(self.start), "end": unit(self.end)}
        if per_update > 1:
            out |= {"start_trial": self.start, "end_trial": self.end, "unit": self.unit}
        out |= task_record(self.params)
        if self.drift is not None:
            out["drift"] = dict(vars(self.drift))
        return out


@dataclass(frozen=True)
class Schedule:
    """The blocks of a run; with no blocks, one block of ``env`` as it is.

    ``per_update``: the trials of one update when the blocks count trials (training's schedule,
    :func:`schedule_of`); 1 when they count the caller's own unit (a person's session: trials).
    ``k`` of :meth:`block_at`, :meth:`params_at` and :attr:`total` always counts updates (or the
    caller's unit); the trial-by-trial view is :meth:`trial_params`, :meth:`tasks_of_update`."""

    blocks: tuple[Block, ...]
    given: bool = False
    """Whether the config gave blocks (else the one block is ``env`` for the whole run)."""
    per_update: int = 1

    @property
    def total(self) -> int:
        """The run's length: updates (the last one may end after the blocks' last trial)."""
        return -(-self.blocks[-1].end // self.per_update)

    @property
    def total_trials(self) -> int:
        """The blocks' trials in all (with ``per_update`` 1: the caller's units)."""
        return self.blocks[-1].end

    def _block_of(self, t: int) -> Block:
        for block in self.blocks:
            if t < block.end:
                return block
        return self.blocks[-1]

    def block_at(self, k: int) -> Block:
        """The block of update (or trial) ``k``: of its first trial; past the end, the last block."""
        return self._block_of(k * self.per_update)

    def trial_params(self, t: int) -> TaskParams:
        """The task of trial ``t`` (with ``per_update`` 1: of the caller's unit ``t``)."""
        block = self._block_of(t)
        return block.params_at(min((t - block.start) // block.step, block.length // block.step - 1))

    def params_at(self, k: int) -> TaskParams:
        """The task of update (or trial) ``k``: that of its first trial."""
        return self.trial_params(k * self.per_update)

    def tasks_of_update(self, k: int) -> tuple[TaskParams, ...]:
        """The task of each of update ``k``'s ``per_update`` trials, in order."""
        return tuple(self.trial_params(k * self.per_update + j) for j in range(self.per_update))

    def straddles(self, k: int) -> bool:
        """Whether the trials of update ``k`` do not all have one task (a boundary or a drift step
        inside it)."""
        tasks = self.tasks_of_update(k)
        return any(t != tasks[0] for t in tasks)

    def describe(self) -> list[dict[str, Any]]:
        return [b.describe(self.per_update) for b in self.blocks]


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
    require_one_of(f"{where}.kind", kind, DRIFT_KINDS)
    require_one_of(f"{where}.key", key, DRIFT_KEYS)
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
    raw: Sequence[Any], env: TaskParams, seed: int = 0, max_block: int | None = None, per_update: int = 1
) -> Schedule:
    """The :class:`Schedule` of ``schedule.blocks`` over the task ``env`` (raises :class:`ConfigError`);
    ``max_block`` cuts every block to at most that many updates (a block in trials: to that many
    whole updates of ``per_update`` trials, rounded up, so that a smoke run of a protocol never
    has a boundary inside an update); ``per_update > 1``: the blocks count trials, an update
    ``per_update`` of them (a block in updates lasts ``per_update`` times its length)."""
    if not raw:
        block = Block(index=0, start=0, length=per_update, params=env, step=per_update)
        return Schedule((block,), per_update=per_update)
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
            raise ConfigError(f"{where} must give its length once: updates or trials")
        length = item[lengths[0]]
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ConfigError(
                f"{where}.{lengths[0]}={length!r} is not allowed: a block's length must be an integer >= 1"
            )
        if max_block is not None and lengths[0] == "trials":  # whole updates, at most max_block of them
            length = min(-(-length // per_update), max_block) * per_update
        elif max_block is not None:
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
        step = per_update if lengths[0] == "updates" else 1
        blocks.append(
            Block(
                index=i, start=start, length=length * step, params=params, drift=drift, walk=walk,
                step=step, unit=lengths[0],
            )
        )  # fmt: skip
        start += length * step
    return Schedule(tuple(blocks), given=True, per_update=per_update)


_SESSION: Any = object()


def schedule_of(
    cfg: Config,
    cli_updates: int | None = _SESSION,
    *,
    per_update: int | None = None,
    straddle: bool = False,
) -> Schedule:
    """The run's schedule; with blocks, a ``train.updates`` given on the command line
    (``cli_updates``) must equal their total, or the run is refused.

    Training passes ``cli_updates`` (None when the command line gives none): its schedule counts
    trials, ``train.trials_per_update`` to an update (``per_update``), so that a block may be given
    in ``trials``. A person's session (``play``, ``serve``) passes nothing: its blocks count its
    trials, whichever key gives them. ``straddle``: the caller gives each trial its own task
    (:meth:`Schedule.tasks_of_update`), so a block boundary or a drift step may fall inside an
    update on ``train.timeline=person``; without it such a schedule is refused."""
    training = cli_updates is not _SESSION
    if not training:
        cli_updates = None
    N = per_update if per_update is not None else (cfg.train.trials_per_update if training else 1)
    env = TaskParams(**{f: getattr(cfg.env, f) for f in TaskParams.__dataclass_fields__})
    schedule = parse_blocks(list(cfg.schedule.blocks), env, cfg.seed, cfg.schedule.max_block, N)
    if schedule.given and N > 1:
        _refuse_straddles(schedule, str(getattr(cfg.train.timeline, "value", cfg.train.timeline)), straddle)
    if schedule.given and cli_updates is not None and cli_updates != schedule.total:
        raise ConfigError(
            f"train.updates={cli_updates} is not allowed: schedule.blocks last {schedule.total} updates"
            " in all, and that total is the run's length (leave train.updates out or make it equal)"
        )
    return schedule


def _refuse_straddles(schedule: Schedule, timeline: str, straddle: bool) -> None:
    """Refuse what the clock cannot run: on batch, a block in trials that ends inside an update or
    drifts every trial; on person, the same unless the caller gives each trial its task."""
    N = schedule.per_update
    for b in schedule.blocks:
        where = f"schedule.blocks[{b.index}]"
        drifts = b.drift is not None and b.step % N != 0
        ends = b.end % N != 0 and b is not schedule.blocks[-1]
        if not (drifts or ends):
            continue
        what = (
            f"{where} drifts every trial"
            if drifts
            else f"{where} ends at trial {b.end}, inside update {b.end // N}"
        )
        if timeline == "batch":
            raise ConfigError(
                f"{what}: not allowed on train.timeline=batch, where the {N} trials of an update"
                f" (train.trials_per_update) run at once under one task; give it in updates, make"
                f" its length a multiple of {N} trials, or use train.timeline=person"
            )
        if not straddle:
            raise ConfigError(
                f"{what}: not allowed here, this program runs an update's {N} trials under one"
                f" task; make its length a multiple of {N} trials (train.trials_per_update)"
            )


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
