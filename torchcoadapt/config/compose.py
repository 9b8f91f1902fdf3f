"""One way for every app to refuse a bad command line: one line on stderr, exit status 2.

Hydra reports a typo in a key, a wrong type or an unknown group option in several lines, with
exit status 1, and advises ``+key=value`` for a typo (which the schema then refuses). Every app
therefore checks its overrides *before* Hydra runs: :func:`compose_checked` composes the config
with Hydra's compose API, turns any refusal into one line that names the key, what is allowed and
the closest valid key, and then runs the app's own range checks. The Hydra apps stack
:func:`checked` on their ``@hydra.main``; the ``key=value`` apps call :func:`compose_checked`;
the argparse apps use :class:`ArgumentParser`, whose errors are one line too.
"""

from __future__ import annotations

import argparse
import functools
import gc
import itertools
import re
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from torchcoadapt import conf_dir
from torchcoadapt.config.schema import Config, ConfigError, did_you_mean, register, to_config, unknown_key

Check = Callable[[DictConfig], Any]
"""An app's own validation of a composed config (raises :class:`ConfigError`)."""

_TYPES = {"Integer": "an integer", "Float": "a number", "Boolean": "true or false", "String": "a string"}


def plural(n: int, noun: str) -> str:
    """``1 update``, ``2 updates``: a count in a message."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def fail(message: str) -> NoReturn:
    """Print ``error: <message>`` as one line on stderr and exit with status 2."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    sys.exit(2)


def group_options() -> dict[str, list[str]]:
    """The config groups of ``conf/`` (not Hydra's own) -> their options."""
    return {
        d.name: sorted(p.stem for p in d.glob("*.yaml"))
        for d in sorted(conf_dir().iterdir())
        if d.is_dir() and d.name != "hydra"
    }


def _keys(node: DictConfig, prefix: str = "") -> Iterator[str]:
    """Every dotted key of ``node``, inner nodes included (``train``, ``train.updates``, ...)."""
    for key in node:
        full = f"{prefix}{key}"
        yield full
        child = node._get_node(key)
        if isinstance(child, DictConfig) and not child._is_missing() and not child._is_none():
            yield from _keys(child, full + ".")


def _compose(config_name: str, overrides: Sequence[str]) -> DictConfig:
    """The app's config through Hydra's compose API (no ``hydra`` node), also while Hydra runs."""
    register()
    hydra = GlobalHydra.instance()
    outer = hydra.hydra if hydra.is_initialized() else None  # inside @hydra.main: set aside
    hydra.clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return compose(config_name=config_name, overrides=list(overrides))
    finally:
        if outer is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(outer)


def known_keys(config_name: str, overrides: Sequence[Override] = ()) -> list[str]:
    """The keys a command line may set: the config's keys (with the groups chosen in ``overrides``
    that exist) and the group names."""
    groups = group_options()
    chosen = [
        o.input_line
        for o in overrides
        if o.key_or_group in groups and not o.is_sweep_override() and o.value() in groups[o.key_or_group]
    ]
    return list(_known_keys(config_name, tuple(chosen)))


@functools.lru_cache(maxsize=8)
def _known_keys(config_name: str, chosen: tuple[str, ...]) -> tuple[str, ...]:
    groups = group_options()
    for attempt in (list(chosen), []):
        try:
            cfg = _compose(config_name, attempt)
            break
        except (HydraException, OmegaConfBaseException, ValueError):
            continue
    else:
        return tuple(sorted(groups))
    return tuple(sorted({k for k in _keys(cfg) if k != "hydra" and not k.startswith("hydra.")} | set(groups)))


def _allowed_type(cause: BaseException | None) -> str:
    """What a value must be, from OmegaConf's validation error."""
    text = str(cause or "")
    if m := re.search(r"could not be converted to (\w+)", text):
        return _TYPES.get(m.group(1), m.group(1))
    if "is not a valid bool" in text:
        return "true or false"
    if choices := _choices(cause):
        return f"one of {', '.join(choices)}"
    return text.splitlines()[0] if text else "a value of the schema's type"


def _choices(cause: BaseException | None) -> list[str]:
    """The allowed values of an enum key, from OmegaConf's refusal of another (none: not an enum's)."""
    m = re.search(r"expected one of \[([^\]]*)\]", str(cause or ""))
    return [c.strip() for c in m.group(1).split(",") if c.strip()] if m else []


def explain(err: BaseException, config_name: str, overrides: Sequence[Override]) -> str:
    """One line for a refused composition: the key, what is allowed, the closest valid key."""
    text = str(err)
    by_key = {o.key_or_group: o for o in overrides}
    if m := re.search(r"Could not find '([^']+)'", text):
        group, _, option = m.group(1).rpartition("/")
        options = group_options().get(group)
        if options:
            return (
                f"{group}={option} is not allowed: {group} must be one of {', '.join(options)}"
                + did_you_mean(option, options)
            )
    if m := re.search(r"Could not (?:override|delete) '([^']+)'", text):
        return unknown_key(m.group(1), known_keys(config_name, overrides))
    if m := re.search(r"An item is already at '([^']+)'", text):
        key = m.group(1)
        value = by_key[key].input_line.partition("=")[2] if key in by_key else "..."
        return f"+{key} is not allowed: {key} is already a key, so set it without the +: {key}={value}"
    if m := re.search(r"Error merging override (\S+)", text):
        key, _, value = m.group(1).lstrip("~+").partition("=")
        close = did_you_mean(value, _choices(err.__cause__))  # an enum's closest value, for a typo
        return f"{key}={value!r} is not allowed: {key} must be {_allowed_type(err.__cause__)}{close}"
    first = " ".join(text.split()).split(" Config search path")[0]
    return first.split(" See https://")[0]


def _variants(overrides: Sequence[Override]) -> Iterator[list[str]]:
    """The override lists to check: every sweep at its first value, then each of its other values."""
    values = [list(o.sweep_string_iterator()) if o.is_sweep_override() else [None] for o in overrides]

    def line(i: int, v: str | None) -> str:
        o = overrides[i]
        return o.input_line if v is None else f"{o.get_key_element()}={v}"

    base = [line(i, vs[0]) for i, vs in enumerate(values)]
    yield base
    for i, vs in enumerate(values):
        for v in vs[1:]:
            yield [*base[:i], line(i, v), *base[i + 1 :]]


def parse_overrides(args: Sequence[str]) -> list[Override]:
    """Hydra's parse of ``key=value`` arguments (raises :class:`ConfigError` in one line)."""
    try:
        return OverridesParser.create().parse_overrides(list(args))
    except (HydraException, ValueError) as err:
        bad = next((a for a in args if "=" not in a or a.startswith("=")), None)
        if bad is not None:
            key = bad.partition("=")[0].lstrip("+~")
            hint = f", e.g. {key}=<value>" if key else ""
            raise ConfigError(f"{bad!r} is not allowed: an argument is key=value{hint}") from None
        raise ConfigError(" ".join(str(err).split()).split(" See https://")[0]) from None


MAX_CHECKS = 16
"""The most compositions a sweep's check runs (about 0.1 s each)."""
MAX_KEY = 255
"""The longest key a command line may name (the longest config key is a few dozen characters)."""


def refuse_unsafe_overrides(overrides: Sequence[str]) -> None:
    """Refuse, in one line (:class:`ConfigError`), a key longer than :data:`MAX_KEY` and a value
    holding an OmegaConf interpolation (``${...}``: ``${oc.env:HOME}`` would read the
    environment, ``${a}`` another key): a value on the command line is the value itself."""
    for arg in overrides:
        key, _, value = str(arg).partition("=")
        if len(key) > MAX_KEY:
            raise ConfigError(
                f"a key of {len(key)} characters ({key[:40]}...) is not allowed: keys are at most {MAX_KEY}"
            )
        if "${" in value:
            raise ConfigError(
                f"{key}={value[:60]!r} is not allowed: interpolations (${{...}}) are not read from the "
                "command line; give the value itself"
            )


def compose_checked(
    config_name: str, overrides: Sequence[str], check: Check | None = None, *, sweeps: bool = False
) -> Any:
    """The app's validated config for ``overrides`` (``check(cfg)``, or the composed ``cfg``).

    Raises :class:`ConfigError` with one line for every refusal: an unknown key (with or without
    ``+``), a wrong type, an unknown group option, a value out of range. With ``sweeps`` (Hydra's
    ``-m``), each value of a sweep is checked (up to :data:`MAX_CHECKS` compositions; a job of a
    longer sweep still refuses a bad value itself); the first combination's result is returned.
    """
    refuse_unsafe_overrides(overrides)
    parsed = parse_overrides(overrides)
    if any(o.is_sweep_override() for o in parsed) and not sweeps:
        bad = next(o for o in parsed if o.is_sweep_override())
        raise ConfigError(f"{bad.input_line!r} is a sweep: sweeps need -m (--multirun)")
    result = None
    for i, variant in enumerate(itertools.islice(_variants(parsed), MAX_CHECKS)):
        try:
            cfg = _compose(config_name, variant)
        except (HydraException, OmegaConfBaseException, ValueError) as err:
            raise ConfigError(explain(err, config_name, parsed)) from None
        checked_cfg = check(cfg) if check is not None else cfg
        if i == 0:
            result = checked_cfg
    return result


_SKIP = (
    "hydra_help",
    "version",
    "shell_completion",
    "info",
    "experimental_rerun",
    "config_dir",
    "config_path",
)
"""Hydra flags after which the command line is left to Hydra (its own output, or configs elsewhere)."""


def hydra_arguments(argv: Sequence[str]) -> argparse.Namespace:
    """Hydra's command line read as Hydra reads it (its documented flags, then the overrides).

    The app's own parser of Hydra's flags: Hydra's is private API (``hydra._internal``).
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("overrides", nargs="*")
    parser.add_argument("--help", "-h", action="store_true")
    parser.add_argument("--hydra-help", action="store_true")
    parser.add_argument("--version", action="store_true")
    parser.add_argument("--cfg", "-c", choices=["job", "hydra", "all"])
    parser.add_argument("--resolve", action="store_true")
    parser.add_argument("--package", "-p")
    parser.add_argument("--run", "-r", action="store_true")
    parser.add_argument("--multirun", "-m", action="store_true")
    parser.add_argument("--shell-completion", "-sc", action="store_true")
    parser.add_argument("--config-path", "-cp")
    parser.add_argument("--config-name", "-cn")
    parser.add_argument("--config-dir", "-cd")
    parser.add_argument("--experimental-rerun")
    parser.add_argument("--info", "-i", nargs="?", const="all")
    args, _ = parser.parse_known_args(list(argv))
    return args


def checked(config_name: str, check: Check) -> Callable[[Callable[[], None]], Callable[[], None]]:
    """Stack above ``@hydra.main``: refuse a bad command line in one line (exit 2) before Hydra runs.

    The overrides are composed with Hydra's public compose API and checked
    (:func:`compose_checked`) before Hydra makes the run's directory; Hydra then composes the run's
    config itself. Hydra's own flags (``--hydra-help``, ``--info``, ...) pass through to Hydra;
    ``--help`` and ``--cfg`` are checked like a run.
    """

    def wrap(hydra_main: Callable[[], None]) -> Callable[[], None]:
        @functools.wraps(hydra_main)
        def main() -> None:
            args = hydra_arguments(sys.argv[1:])
            flags = any(getattr(args, flag, None) for flag in _SKIP)
            keep = [o for o in args.overrides if not o.lstrip("+~").startswith("hydra")]
            if not flags:
                try:
                    compose_checked(args.config_name or config_name, keep, check, sweeps=args.multirun)
                except ConfigError as err:
                    fail(str(err))
            hydra_main()

        return main

    return wrap


def freeze_imports() -> None:
    """Move every object alive now (the imported modules: torch's are some 10^6) to the garbage
    collector's permanent generation, so that neither the later collections nor the one at exit
    walk them again: the exit of a process that imported torch is 0.7 s shorter. Each app calls
    it as a program starts (``python -m torchcoadapt.<app>``), once its imports are done."""
    gc.freeze()


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults after each option's help (not a None default); the description and the examples as written."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(action.default, bool):
            return action.help
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """The one parser of the apps that are not Hydra apps (the apps that read files, and the
    studies that run the training config under their own options).

    Each option's default in ``--help``, ``examples`` after the options, a refusal in one line
    (``error: ...``, exit 2) that names the closest option, and ``key=value`` spellings of the
    options: ``out=DIR`` is ``--out DIR``, ``heading_steps=5`` is ``--heading-steps 5``.
    :meth:`parse_with_overrides` leaves every other ``key=value`` argument to the training config
    (``debug=smoke``, ``train.population=40``), refusing a key that is neither.
    """

    def __init__(self, *args: Any, examples: Sequence[str] = (), **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _Formatter)
        if examples:
            epilog = kwargs.get("epilog") or ""
            kwargs["epilog"] = (epilog + "\n\nexamples:\n" + "\n".join(f"  {e}" for e in examples)).strip()
        super().__init__(*args, **kwargs)

    def _own_keys(self) -> list[str]:
        """The options' names as ``key=value`` keys (``heading_steps``), help aside."""
        return [
            o[2:].replace("-", "_")
            for a in self._actions
            for o in a.option_strings
            if o.startswith("--") and o != "--help"
        ]

    def _spelled(self, arg: str) -> str:
        """``key=value`` of an option as ``--key=value``; anything else as it is."""
        key, sep, value = arg.partition("=")
        flag = "--" + key.replace("_", "-")
        if sep and not arg.startswith("-") and flag in self._option_string_actions and flag != "--help":
            return f"{flag}={value}"
        return arg

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        argv = [self._spelled(a) for a in (sys.argv[1:] if args is None else args)]
        return super().parse_known_args(argv, namespace)

    def parse_with_overrides(self, argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, list[str]]:
        """The options, and the ``key=value`` arguments left for the training config; refuses an
        unknown option, an argument that is not ``key=value``, and a key that is neither an option
        nor the training config's (with the closest of both)."""
        args, rest = self.parse_known_args(argv)
        for arg in rest:
            if arg.startswith("-"):
                self.error(f"unrecognized arguments: {arg}")
            if "=" not in arg or arg.startswith("="):
                self.error(f"{arg!r} is not allowed here: arguments are --option value or key=value")
        if rest:
            known = known_keys("config")
            top = {k.split(".")[0] for k in known}
            for arg in rest:
                key = arg.partition("=")[0].lstrip("+~")
                if key.split(".")[0] not in top and key.split(".")[0] != "hydra":
                    close = did_you_mean(key, [*self._own_keys(), *known])
                    fail(
                        f"unknown key {key}{close}; this command's own keys are"
                        f" {', '.join(self._own_keys())}, every other key is the training config's"
                        f" (python -m torchcoadapt.train --help)"
                    )
        return args, rest

    def error(self, message: str) -> NoReturn:
        if message.startswith("unrecognized arguments: "):  # the closest option for a typo
            options = [o for a in self._actions for o in a.option_strings]
            unknown = message.split(": ", 1)[1].split()
            message += "".join(
                did_you_mean(u.split("=")[0], options)
                if u.startswith("-")
                else did_you_mean(u.split("=")[0], self._own_keys())
                for u in unknown
            )
        if m := re.search(r"invalid choice: '([^']*)' \(choose from ([^)]*)\)", message):  # a choices= typo
            message += did_you_mean(m.group(1), re.findall(r"'([^']*)'", m.group(2)))
        fail(f"{message} (see {self.prog} --help)")


def wants_help(argv: Sequence[str]) -> bool:
    """Whether a ``key=value`` app was asked for its help page."""
    return any(a in ("-h", "--help", "help") for a in argv)


def help_page(doc: str, keys: dict[str, Any], examples: Sequence[str]) -> str:
    """A ``key=value`` app's help page: what it does (its docstring), its main keys with their
    defaults, and examples."""
    width = max(len(k) for k in keys) if keys else 0
    lines = [doc.strip(), "", "Main keys (default):"]
    lines += [f"  {k.ljust(width)}  {v}" for k, v in keys.items()]
    lines += ["", "Examples:", *(f"  {e}" for e in examples)]
    lines += ["", "A bad key or value is refused in one line (exit 2)."]
    return "\n".join(lines)


def config_defaults(cfg: Any, keys: Sequence[str]) -> dict[str, Any]:
    """``{dotted key: value}`` of a validated config, for a help page."""
    out = {}
    for key in keys:
        value = cfg
        for part in key.split("."):
            value = getattr(value, part)
        out[key] = value.value if hasattr(value, "value") and not isinstance(value, int | float) else value
    return out


# ---------------------------------------------------------------- the apps that take key=value arguments


class UsageError(ValueError):
    """A command-line argument that is not allowed; the message says what is."""


def parse_floats(key: str, value: str, ok: Callable[[float], bool], allowed: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in value.strip("[]").split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or not all(ok(v) for v in values):
        raise UsageError(f"{key}={value!r} is not allowed: {key} must be a comma list of numbers {allowed}")
    return values


def floats_option(key: str, ok: Callable[[float], bool], allowed: str) -> Callable[[str], tuple[float, ...]]:
    """An :class:`ArgumentParser` ``type=``: a comma list of numbers, each ``ok`` (``allowed`` says which)."""

    def parse(value: str) -> tuple[float, ...]:
        try:
            return parse_floats(key, value, ok, allowed)
        except UsageError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


def names_option(key: str, allowed: Sequence[str]) -> Callable[[str], tuple[str, ...]]:
    """An :class:`ArgumentParser` ``type=``: a comma list of names out of ``allowed``."""

    def parse(value: str) -> tuple[str, ...]:
        names = tuple(v for v in value.strip("[]").split(",") if v)
        if not names or any(n not in allowed for n in names):
            bad = next((n for n in names if n not in allowed), value)
            raise argparse.ArgumentTypeError(
                f"{key}={value!r} is not allowed: {key} must be a comma list of {', '.join(allowed)}"
                + did_you_mean(bad, allowed)
            )
        return names

    return parse


def int_option(key: str, least: int) -> Callable[[str], int]:
    """An :class:`ArgumentParser` ``type=``: an integer ``>= least``."""

    def parse(value: str) -> int:
        if not value.strip().isdigit() or int(value) < least:
            raise argparse.ArgumentTypeError(
                f"{key}={value!r} is not allowed: {key} must be an integer >= {least}"
            )
        return int(value)

    return parse


def directory_option(key: str) -> Callable[[str], Path]:
    """An :class:`ArgumentParser` ``type=``: a directory to write into (made if missing, not a file)."""

    def parse(value: str) -> Path:
        if not value:
            raise argparse.ArgumentTypeError(f"{key}='' is not allowed: {key} must name a directory")
        if Path(value).exists() and not Path(value).is_dir():
            raise argparse.ArgumentTypeError(f"{key}={value} is a file: {key} must be a directory")
        return Path(value)

    return parse


def compose_training(overrides: Sequence[str]) -> Config:
    """The validated config ``torchcoadapt.train <overrides>`` would run (raises ConfigError in one line)."""
    config = compose_checked("config", overrides, to_config)
    assert isinstance(config, Config)
    return config


def default_out(kind: str) -> Path:
    return Path("outputs") / kind / time.strftime("%Y-%m-%d") / time.strftime("%H-%M-%S")
