"""A TensorBoard event file written synchronously, in the format TensorBoard reads.

``torch.utils.tensorboard.SummaryWriter`` hands every event to a writer thread through a queue; on
a small machine each hand-off costs milliseconds of GIL switching (about 4 ms an event measured
here, a third of a small run's training time), and the writer flushes only every two minutes.
This writer appends each event to a buffered file itself and flushes when told to (the run does at
every checkpoint and at the end), so the events on disk always reach at least the last checkpoint.

Each record is TFRecord-framed: ``length (uint64) | masked crc32c(length) | data | masked
crc32c(data)``. The checksums come from ``google-crc32c`` (C); tensorboard's own fallback is pure
Python (20 ms for a 50 kB image).
"""

from __future__ import annotations

import functools
import os
import socket
import struct
import time
from pathlib import Path

from tensorboard.compat.proto.event_pb2 import Event, SessionLog
from tensorboard.compat.proto.summary_pb2 import Summary

try:
    from google_crc32c import value as _crc32c
except ImportError:  # pragma: no cover - the dependency is declared; tensorboard's slow one otherwise
    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import crc32c as _crc32c


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C: ``((crc >> 15) | (crc << 17)) + 0xa282ead8`` (mod 2^32)."""
    crc = _crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


class EventFile:
    """One ``events.out.tfevents.*`` file in ``log_dir``.

    ``purge_step``: on resume, TensorBoard hides the events of earlier files at steps >= it (the
    steps the resumed run writes again), as ``SummaryWriter(purge_step=...)`` does.
    """

    def __init__(self, log_dir: Path, purge_step: int | None = None) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}.0"
        self.path = log_dir / name
        self._file = open(self.path, "wb")  # noqa: SIM115 (held for the run's life, closed by close())
        self._write(Event(wall_time=time.time(), file_version="brain.Event:2"))
        if purge_step is not None:
            self._write(
                Event(wall_time=time.time(), step=purge_step, session_log=SessionLog(status=SessionLog.START))
            )
        self.flush()

    def _write(self, event: Event) -> None:
        self._record(event.SerializeToString())

    def _record(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        crcs = struct.pack("<I", masked_crc32c(header)), struct.pack("<I", masked_crc32c(data))
        record = header + crcs[0] + data + crcs[1]
        self._file.write(record)

    def summary(self, summary: Summary, step: int) -> None:
        """Append ``summary`` as the event of ``step``."""
        self._write(Event(wall_time=time.time(), step=step, summary=summary))

    def scalars(self, values: dict[str, float], step: int, wall_time: float | None = None) -> None:
        """Append the event of ``step`` whose summary holds one ``simple_value`` per tag: the bytes
        ``Event(wall_time, step, summary=Summary(value=[Value(tag, simple_value), ...]))`` serialises
        to, encoded here from each tag's cached prefix (a run's 40 tags a step took protobuf 0.1 ms)."""
        summary = b"".join(_scalar_value(tag, value) for tag, value in values.items())
        wall = time.time() if wall_time is None else wall_time
        step_field = b"\x10" + _varint(step) if step else b""  # proto3: a step of 0 is not written
        self._record(
            b"\x09" + struct.pack("<d", wall) + step_field + b"\x2a" + _varint(len(summary)) + summary
        )

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def _varint(n: int) -> bytes:
    """``n >= 0`` as a protobuf varint."""
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        if n:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


@functools.lru_cache(maxsize=4096)
def _value_prefix(tag: str) -> bytes:
    """A ``Summary.value`` entry (field 1 of ``Summary``, its length: the tag's and 5 bytes) up to
    its ``simple_value``'s 4 bytes: ``Value``'s field 1 (``tag``), then field 2's key (32-bit)."""
    name = tag.encode()
    field = b"\x0a" + _varint(len(name)) + name + b"\x15"
    return b"\x0a" + _varint(len(field) + 4) + field


def _scalar_value(tag: str, value: float) -> bytes:
    """One ``Summary.value`` entry holding ``simple_value``."""
    return _value_prefix(tag) + struct.pack("<f", value)
