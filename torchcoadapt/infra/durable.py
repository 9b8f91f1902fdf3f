"""Writing a file so that a crash never leaves half of it: a checkpoint's bytes, atomically.

Nothing here imports torch: the run's writer process (:mod:`torchcoadapt.infra.writer`) puts the
checkpoints that the training encodes (:mod:`torchcoadapt.infra.checkpoint`) on disk.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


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


def write_encoded(path: Path, data: bytes, *, clean: bool = True) -> None:
    """Write a checkpoint's bytes (:func:`~torchcoadapt.infra.checkpoint.encode_checkpoint`) to
    ``path`` atomically; ``clean`` first removes what a killed earlier write left
    (:func:`remove_stale_temporaries`): the run's writer process looks once, at its first write."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if clean:
            remove_stale_temporaries(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise CheckpointError(_cannot_write(path, err)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as err:  # a full disk, a read-only directory: the previous checkpoint stays
        Path(tmp).unlink(missing_ok=True)
        raise CheckpointError(_cannot_write(path, err)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _cannot_write(path: Path, err: OSError) -> str:
    kept = "the previous checkpoint is kept" if path.exists() else "no checkpoint was written"
    return f"cannot write {path} ({err.strerror or err}); {kept}, and the run stops here"


def remove_stale_temporaries(path: Path) -> None:
    """Remove ``.<name>.*.tmp`` files that a killed write left beside ``path``.

    A checkpoint is written by the one process that holds the run directory's lock
    (:mod:`torchcoadapt.infra.rundir`), so such a file found before a write belongs to an
    earlier process that was killed mid-write.
    """
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        if tmp.is_file() and not tmp.is_symlink():
            tmp.unlink(missing_ok=True)
