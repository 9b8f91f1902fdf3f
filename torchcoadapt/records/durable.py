"""Writing a file so that a crash never leaves half of it: :func:`write_atomic`, the one atomic write
of the package (checkpoints, summaries, figures, JSON records).

Nothing here imports torch: the run's writer process (:mod:`torchcoadapt.run.writer`) puts the
checkpoints that the training encodes (:mod:`torchcoadapt.run.checkpoint`) on disk.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO


class CheckpointError(ValueError):
    """A checkpoint that cannot be written or resumed from; the message says which file and why."""


def _fsync_dir(path: Path) -> None:
    """Make a rename in ``path`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(
    path: Path | str, content: bytes | Callable[[IO[bytes]], object], *, clean: bool = False
) -> None:
    """Write ``content`` (bytes, or a function that writes into a binary file) to ``path`` through a
    temporary file beside it, ``fsync`` and ``os.replace``: ``path`` is either its old self or whole.

    ``clean`` first removes what a killed earlier write left (:func:`remove_stale_temporaries`).
    Raises the ``OSError`` of a failed write, after removing the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if clean:
        remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(content, bytes | bytearray | memoryview):
                f.write(content)
            else:
                content(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a run's files are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def write_encoded(path: Path, data: bytes, *, clean: bool = True) -> None:
    """Write a checkpoint's bytes (:func:`~torchcoadapt.run.checkpoint.encode_checkpoint`) to
    ``path`` atomically (:func:`write_atomic`); a failure is a :class:`CheckpointError` that says
    whether the previous checkpoint is kept. ``clean``: the run's writer process looks once for a
    killed write's temporaries, at its first write."""
    try:
        write_atomic(path, data, clean=clean)
    except OSError as err:  # a full disk, a read-only directory: the previous checkpoint stays
        raise CheckpointError(_cannot_write(path, err)) from None


def _cannot_write(path: Path, err: OSError) -> str:
    kept = "the previous checkpoint is kept" if path.exists() else "no checkpoint was written"
    return f"cannot write {path} ({err.strerror or err}); {kept}, and the run stops here"


def remove_stale_temporaries(path: Path) -> None:
    """Remove ``.<name>.*.tmp`` files that a killed write left beside ``path``.

    A checkpoint is written by the one process that holds the run directory's lock
    (:mod:`torchcoadapt.records.rundir`), so such a file found before a write belongs to an
    earlier process that was killed mid-write.
    """
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        if tmp.is_file() and not tmp.is_symlink():
            tmp.unlink(missing_ok=True)
