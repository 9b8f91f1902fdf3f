"""One run, one directory: claim it before Hydra writes, lock it for the run's life, and undo only
what this command made.

:class:`ClaimRunDir` is a Hydra callback (``hydra.callbacks`` in ``conf/config.yaml`` and
``conf/play.yaml``). Before Hydra creates the run directory or writes a record it

- checks ``resume=<dir>``: it must be an existing directory (a mistyped path, a file or a symlink
  loop is refused in one line, exit 2, and nothing is created);
- for a new run under the default name ``outputs/<date>/<time>``, creates the directory with an
  exclusive ``mkdir``: a second run started in the same second gets ``<time>-1``, then ``-2``...;
- takes an exclusive ``flock`` on the directory, held until the process ends: a second process
  writing to a live run directory (two resumes of one run, a new run pointed at it) is refused.

Hydra writes its records (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``) into
``.hydra/.pending-<time>-<pid>/`` (the ``tca.hydra_subdir`` resolver). :func:`commit_records`
moves them to ``.hydra/`` (a new run) or ``.hydra/resume-<time>/`` (a resumption) once the run
was accepted; :func:`undo` removes them, and the directory itself only where this command created
it, when a run is refused. A directory or record that came from the user is never removed.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

try:
    import fcntl
except ImportError:  # pragma: no cover (no flock: runs are not locked)
    fcntl = None  # type: ignore[assignment]

RECORDS = ".hydra"
PENDING = ".pending-"
"""Prefix of the folder under ``.hydra/`` that Hydra writes a command's records into."""


class RunDirError(ValueError):
    """A run directory that cannot be used; the message names it and says what to do."""


@dataclass
class Claim:
    """A run directory this process holds."""

    path: Path
    created: bool
    """This command created the directory: :func:`undo` may remove it whole."""
    records_existed: bool
    """``.hydra/`` was there before this command."""
    fd: int | None
    """The open descriptor that holds the lock (closed when the process ends)."""


_CLAIMS: dict[Path, Claim] = {}


RESUME_AUTO = "auto"
"""``resume=auto``: continue from the run directory's own checkpoint if there is one."""
CHECKPOINT_FILE = "checkpoint.pt"
"""The checkpoint's name in a run directory (:mod:`torchcoadapt.run.checkpoint`)."""


def resume_dir(resume: str | None, run_dir: Path | str) -> Path | None:
    """The directory a run continues from: ``resume``, or for ``resume=auto`` ``run_dir`` when it
    holds a checkpoint; ``None`` for a new run. (A directory named ``auto`` is ``resume=./auto``.)"""
    if resume is None:
        return None
    if resume == RESUME_AUTO:
        return Path(run_dir) if (Path(run_dir) / CHECKPOINT_FILE).exists() else None
    return Path(resume)


def resumes(resume: str | None, run_dir: str | None) -> bool:
    """Whether a run continues; before Hydra knows the run directory (``--cfg``), only ``resume=<dir>``."""
    return resume_dir(resume, run_dir) is not None if run_dir else resume not in (None, RESUME_AUTO)


def pending_subdir(resume: Any, stamp: str, run_dir: Any = None) -> str:
    """Where Hydra writes this command's records, relative to the run directory (the
    ``tca.hydra_subdir`` resolver): ``.hydra/.pending-[resume-]<stamp>-<pid>``, ``resume-`` for a
    run that continues (``resume=<dir>``, or ``resume=auto`` where the directory holds a checkpoint)."""
    again = resumes(None if resume is None else str(resume), None if run_dir is None else str(run_dir))
    return f"{RECORDS}/{PENDING}{'resume-' if again else ''}{stamp}-{os.getpid()}"


def _is_ours(subdir: Any) -> bool:
    """Whether ``hydra.output_subdir`` is this process's pending folder (not a user's path)."""
    return (
        isinstance(subdir, str)
        and re.fullmatch(rf"{re.escape(RECORDS)}/{re.escape(PENDING)}[0-9A-Za-z_:.-]+-{os.getpid()}", subdir)
        is not None
    )


def check_resume(resume: str) -> Path:
    """The directory of ``resume=<dir>``; :class:`RunDirError` for a missing path, a file, a loop."""
    path = Path(resume)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise RunDirError(
            f"resume={resume}: no such run directory (nothing was created; pass the directory of "
            "an earlier run, e.g. resume=outputs/<date>/<time>)"
        ) from None
    except (OSError, RuntimeError) as err:  # a symlink loop, a name too long, no permission
        why = getattr(err, "strerror", None) or str(err)
        raise RunDirError(f"resume={resume}: cannot be opened as a run directory ({why})") from None
    if not stat.S_ISDIR(st.st_mode):
        hint = f"; pass resume={path.parent}" if path.name.endswith(".pt") else ""
        raise RunDirError(f"resume={resume} is a file, not a run directory{hint}")
    return path


def lock(run_dir: Path, created: bool = False) -> Claim:
    """Hold ``run_dir`` for this process: :class:`RunDirError` if another process holds it."""
    key = Path(os.path.abspath(run_dir))
    if key in _CLAIMS:
        return _CLAIMS[key]
    records_existed = (key / RECORDS).exists()
    fd = None
    if fcntl is not None:
        try:
            fd = os.open(key, os.O_RDONLY)
        except OSError as err:
            raise RunDirError(f"{run_dir}: cannot be opened as a run directory ({err.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunDirError(
                f"{run_dir} is in use by another running process (a run or a resume of it); wait "
                "for it to end, or choose another directory"
            ) from None
    claim = Claim(key, created, records_existed, fd)
    _CLAIMS[key] = claim
    return claim


def claim(run_dir: Path, *, resume: bool, unique: bool) -> Path:
    """Create (``unique``: under a fresh name) and lock the run directory; return its path."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"hydra.run.dir={run_dir} is a file, not a directory; choose another directory")
    created = False
    if not resume:
        try:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create the run directory {run_dir} ({err.strerror})") from None
        base, n = run_dir, 0
        while True:
            try:
                run_dir.mkdir()
                created = True
                break
            except FileExistsError:
                if not unique:
                    break
                n += 1
                run_dir = base.with_name(f"{base.name}-{n}")
            except OSError as err:
                raise RunDirError(f"cannot create the run directory {run_dir} ({err.strerror})") from None
    lock(run_dir, created)
    return run_dir


def commit_records(run_dir: Path, subdir: Any) -> None:
    """Move this command's pending records to ``.hydra/`` (new run) or ``.hydra/resume-<stamp>/``."""
    if not _is_ours(subdir):
        return  # hydra.output_subdir was set by the user (or null): Hydra wrote where asked
    pending = run_dir / subdir
    if not pending.is_dir():
        return
    records = run_dir / RECORDS
    if subdir.startswith(f"{RECORDS}/{PENDING}resume-"):
        name = subdir.split(PENDING, 1)[1].rsplit("-", 1)[0]  # resume-<stamp>
        target, n = records / name, 0
        while target.exists():
            n += 1
            target = records / f"{name}-{n}"
        os.replace(pending, target)
        return
    for f in pending.iterdir():
        os.replace(f, records / f.name)
    pending.rmdir()


def undo(run_dir: Path, subdir: Any) -> None:
    """Remove what this command made in ``run_dir``: its pending records, and the directory
    itself where this command created it. Nothing that existed before is touched."""
    c = _CLAIMS.get(Path(os.path.abspath(run_dir)))
    if c is not None and c.created:
        release(run_dir)
        shutil.rmtree(c.path, ignore_errors=True)
        return
    if _is_ours(subdir):
        shutil.rmtree(run_dir / subdir, ignore_errors=True)
        records = run_dir / RECORDS
        if c is not None and not c.records_existed and records.is_dir() and not any(records.iterdir()):
            records.rmdir()


def release(run_dir: Path) -> None:
    """Give up this process's hold on ``run_dir`` (when the command ends)."""
    c = _CLAIMS.pop(Path(os.path.abspath(run_dir)), None)
    if c is not None and c.fd is not None:
        os.close(c.fd)


def _refuse(err: Exception) -> None:
    print(f"[torchcoadapt][ERROR] - {err}", file=sys.stderr)
    sys.exit(2)


class ClaimRunDir(Callback):
    """Hydra callback: check ``resume=``, claim and lock the run directory before Hydra writes."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            resume = OmegaConf.select(config, "resume", default=None)
            run_dir = Path(str(config.hydra.run.dir))
            if resume == RESUME_AUTO:  # continue where the directory holds a checkpoint, else a new run
                resume = str(run_dir) if resume_dir(RESUME_AUTO, run_dir) is not None else None
            if resume:
                check_resume(str(resume))
            # Only a name made from the time (the default) is made unique; a directory named on
            # the command line or by an experiment is used as named (a checkpoint there is refused).
            default = str(OmegaConf.to_container(config.hydra.run, resolve=False)["dir"])  # type: ignore[index]
            chosen = claim(run_dir, resume=bool(resume), unique="${now:" in default and not resume)
        except RunDirError as err:
            _refuse(err)
            return
        if chosen != run_dir:
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(chosen)
