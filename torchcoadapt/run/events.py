"""A TensorBoard event file written synchronously, in the format TensorBoard reads.

``torch.utils.tensorboard.SummaryWriter`` hands every event to a writer thread through a queue; on
a small machine each hand-off costs milliseconds of GIL switching (about 4 ms an event measured
here, a third of a small run's training time), and the writer flushes only every two minutes.
This writer appends each event to a buffered file itself and flushes when told to: the run's
writer process (:mod:`torchcoadapt.run.writer`) does whenever it is idle and before every
checkpoint, so the events on disk always reach at least the last checkpoint.

Each record is TFRecord-framed: ``length (uint64) | masked crc32c(length) | data | masked
crc32c(data)``. The checksums come from ``google-crc32c`` (C); tensorboard's own fallback is pure
Python (20 ms for a 50 kB image). The events this module makes itself (the file's version, a
purge, scalars, an image) are encoded here field by field, byte for byte what protobuf writes
(tests/test_hparams.py, tests/test_writer.py), so that the run's writer process
(:mod:`torchcoadapt.run.writer`) imports no protobuf; other summaries come serialised
(:meth:`EventFile.summary`).
"""

from __future__ import annotations

import functools
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

from google_crc32c import value as _crc32c  # (its own pure-Python fallback where its C one is missing)

from torchcoadapt.run.pictures import png_bytes, trajectory_picture


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C: ``((crc >> 15) | (crc << 17)) + 0xa282ead8`` (mod 2^32)."""
    crc = _crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


class EventFile:
    """One ``events.out.tfevents.*`` file in ``log_dir``.

    ``purge_step``: on resume, TensorBoard hides the events of earlier files at steps >= it (the
    steps the resumed run writes again), as ``SummaryWriter(purge_step=...)`` does.
    """

    def __init__(self, log_dir: Path, purge_step: int | None = None, pid: int | None = None) -> None:
        """``pid``: the process named in the file's name (the training's, also when another
        process writes the file for it); this one's by default."""
        log_dir.mkdir(parents=True, exist_ok=True)
        pid = os.getpid() if pid is None else pid
        stem = f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{pid}"
        for n in range(1000):  # a resume in the same process and second: the next number, never the same file
            self.path = log_dir / f"{stem}.{n}"
            try:
                self._file = open(self.path, "xb")  # noqa: SIM115 (held for the run's life, closed by close())
                break
            except FileExistsError:
                continue
        else:
            raise FileExistsError(f"{log_dir} holds 1000 event files named {stem}.*")
        self._event(b"\x1a" + _length_delimited(b"brain.Event:2"))  # file_version (3)
        if purge_step is not None:  # session_log (7): SessionLog(status=START)
            self._event(b"\x3a\x02\x08\x01", purge_step)
        self.flush()

    def _record(self, data: bytes) -> None:
        header = struct.pack("<Q", len(data))
        crcs = struct.pack("<I", masked_crc32c(header)), struct.pack("<I", masked_crc32c(data))
        record = header + crcs[0] + data + crcs[1]
        self._file.write(record)

    def _event(self, fields: bytes, step: int = 0, wall_time: float | None = None) -> None:
        """``Event(wall_time (1), step (2), <fields>)``: proto3 leaves out a step of 0."""
        wall = time.time() if wall_time is None else wall_time
        step_field = b"\x10" + _varint(step) if step else b""
        self._record(b"\x09" + struct.pack("<d", wall) + step_field + fields)

    def summary(self, summary: Any, step: int, wall_time: float | None = None) -> None:
        """Append ``summary`` (a ``Summary`` message, or its serialised bytes) as the event of ``step``."""
        data = summary if isinstance(summary, bytes) else summary.SerializeToString()
        self._event(b"\x2a" + _length_delimited(data), step, wall_time)  # summary (5)

    def scalars(self, values: dict[str, float], step: int, wall_time: float | None = None) -> None:
        """Append the event of ``step`` whose summary holds one ``simple_value`` per tag: the bytes
        ``Event(wall_time, step, summary=Summary(value=[Value(tag, simple_value), ...]))`` serialises
        to, encoded here from each tag's cached prefix (a run's 40 tags a step took protobuf 0.1 ms)."""
        self.summary(b"".join(_scalar_value(tag, value) for tag, value in values.items()), step, wall_time)

    def image(
        self, tag: str, png: bytes, height: int, width: int, step: int, wall_time: float | None = None
    ) -> None:
        """Append a PNG picture as the event of ``step``: ``Summary(value=[Value(tag, image=Image(
        height, width, colorspace=3, encoded_image_string=png))])`` (TensorBoard shows it in RGB)."""
        image = b"".join(
            (b"\x08", _varint(height), b"\x10", _varint(width), b"\x18\x03", b"\x22", _length_delimited(png))
        )
        value = b"\x0a" + _length_delimited(tag.encode()) + b"\x22" + _length_delimited(image)
        self.summary(b"\x0a" + _length_delimited(value), step, wall_time)

    def trajectories(
        self,
        tag: str,
        paths: Any,
        targets: Any,
        screen: float,
        title: str,
        step: int,
        wall_time: float | None = None,
    ) -> None:
        """Append the picture of a few trials' ``paths`` (T + 1, K, 2) and ``targets`` (K, 2), drawn
        here (:func:`~torchcoadapt.run.pictures.trajectory_picture`), as the event of ``step``."""
        picture = trajectory_picture(paths, targets, screen, title)
        self.image(tag, png_bytes(picture), picture.height, picture.width, step, wall_time)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def _length_delimited(data: bytes) -> bytes:
    """A length-delimited field's value: its length as a varint, then ``data``."""
    return _varint(len(data)) + data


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
