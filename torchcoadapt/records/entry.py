"""An app's entry point that never shows a user a traceback.

Every ``python -m torchcoadapt.<app>`` ends in one of four ways:

- it succeeds (exit 0, or the status its ``main`` returns);
- a known failure (a bad value, a file that cannot be used: a :class:`ValueError` subclass defined
  in this package, such as ``ConfigError``, ``RunDirError``, ``SessionError`` or
  ``CheckpointError``, or an ``OSError`` such as a full disk) prints ``error: <one line>`` on
  stderr, exit 2;
- an unexpected exception prints one line naming a log file that holds its traceback, exit 1;
- Ctrl-C at any time, even while ``import torch`` runs, prints one line, exit 130.

Use::

    if __name__ == "__main__":
        sys.exit(run_app("plots", main))

The part "at any time" needs a hook installed before the app's heavy imports:
:func:`install_hook` (the package's ``__init__`` calls it when the program is
``python -m torchcoadapt...``) makes the interpreter's handler of an uncaught exception behave
as above. This module imports nothing of the package's heavy parts (no torch).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

INTERRUPTED = 130
"""The exit status after Ctrl-C (128 + SIGINT), as a shell reports it."""
KNOWN = 2
"""The exit status of a known failure (a bad value or file)."""
UNEXPECTED = 1
"""The exit status of an unexpected exception (its traceback is in a log file)."""
BROKEN_PIPE = 141
"""The exit status when the output's reader went away (128 + SIGPIPE, as a shell reports it)."""


def _say(line: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()
    try:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    except (OSError, ValueError):  # stderr closed: the exit status says it
        pass


def one_line(err: BaseException) -> str:
    """The error's message on one line (its type's name where it has none)."""
    text = " ".join(str(err).split())
    return text or type(err).__name__


def is_known(err: BaseException, known: Sequence[type[BaseException]] = ()) -> bool:
    """Whether ``err`` is a known failure: one of ``known``, an ``OSError``, or a ``ValueError``
    subclass defined in this package (whose message is written for a user)."""
    if isinstance(err, (tuple(known), OSError)):
        return True
    return isinstance(err, ValueError) and type(err).__module__.split(".")[0] == "torchcoadapt"


def log_dir() -> Path:
    """Where tracebacks go: ``$TORCHCOADAPT_LOG_DIR``, else the system's temporary directory."""
    return Path(os.environ.get("TORCHCOADAPT_LOG_DIR") or tempfile.gettempdir())


def write_traceback(app: str, err: BaseException, tb: TracebackType | None = None) -> Path | None:
    """Write ``err``'s traceback to a new log file; its path (None where none could be written)."""
    text = "".join(traceback.format_exception(type(err), err, tb or err.__traceback__))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    try:
        directory = log_dir()
        directory.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f"torchcoadapt-{app}-{stamp}-", suffix=".log", dir=directory)
        with os.fdopen(fd, "w") as f:
            f.write(f"python -m torchcoadapt.{app} {' '.join(sys.argv[1:])}\n\n{text}")
        return Path(name)
    except OSError:
        return None


def unexpected_line(app: str, err: BaseException, tb: TracebackType | None = None) -> str:
    path = write_traceback(app, err, tb)
    where = f"the traceback is in {path}" if path else "no log file could be written"
    return f"error: unexpected {type(err).__name__} in torchcoadapt.{app}: {one_line(err)[:200]} ({where})"


def run_app(app: str, main: Callable[[], Any], *, known: Sequence[type[BaseException]] = ()) -> int:
    """Run ``main()`` and return the exit status (see the module docstring); ``SystemExit`` passes
    through (an app's own ``fail``), its code returned."""
    try:
        result = main()
    except SystemExit as err:
        code = err.code
        return code if isinstance(code, int) else (0 if code is None else KNOWN)
    except KeyboardInterrupt:
        _say(f"interrupted (Ctrl-C): torchcoadapt.{app} stopped")
        return INTERRUPTED
    except BrokenPipeError:  # the reader went away (| head): nothing to tell it
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return BROKEN_PIPE
    except BaseException as err:
        if is_known(err, known):
            where = f" ({err.filename})" if isinstance(err, OSError) and err.filename else ""
            _say(f"error: {one_line(err)}{where}")
            return KNOWN
        _say(unexpected_line(app, err))
        return UNEXPECTED
    return result if isinstance(result, int) and not isinstance(result, bool) else 0


def _hook(kind: type[BaseException], err: BaseException, tb: TracebackType | None) -> None:
    """``sys.excepthook`` of a program: one line, then the exit status (see the module docstring)."""
    app = _app_name()
    if issubclass(kind, KeyboardInterrupt):
        _say(f"interrupted (Ctrl-C): torchcoadapt.{app} stopped")
        os._exit(INTERRUPTED)
    if is_known(err):
        _say(f"error: {one_line(err)}")
        os._exit(KNOWN)
    _say(unexpected_line(app, err, tb))
    os._exit(UNEXPECTED)


def _app_name() -> str:
    argv = list(getattr(sys, "orig_argv", []))
    if "-m" in argv[:-1]:
        module = argv[argv.index("-m") + 1]
        return module.removeprefix("torchcoadapt.") or module
    return Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else "app"


def is_program() -> bool:
    """Whether this interpreter runs ``python -m torchcoadapt...`` (not a notebook or a test)."""
    argv = list(getattr(sys, "orig_argv", []))
    return "-m" in argv[:-1] and argv[argv.index("-m") + 1].split(".")[0] == "torchcoadapt"


def install_hook() -> None:
    """Make an uncaught exception, Ctrl-C included, end the program in one line (see above)."""
    sys.excepthook = _hook
