"""A run's trajectory pictures and their PNG bytes, drawn with Pillow alone.

Neither torch nor numpy is imported here: the run's writer process (:mod:`torchcoadapt.run.writer`)
draws the pictures, and it starts in some 50 ms because it imports nothing else. The paths come as
nested sequences (``tolist()`` of a tensor, or a tensor itself: anything with ``tolist``).
"""

from __future__ import annotations

import functools
import struct
import zlib
from collections.abc import Sequence
from typing import Any

import PIL.ImageFile  # noqa: F401  (Image.tobytes imports it on its first use: 1.5 ms of a picture)
from PIL import Image

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
"""The trajectories' colours (matplotlib's first six), one per trial."""


def png_bytes(picture: Image.Image) -> bytes:
    """A palette (``P``) or RGB picture as PNG bytes, written here (8 bits, no interlace, filter 0
    on every row, zlib level 1, which releases the GIL while it compresses) rather than by
    Pillow's PNG plugin, whose import and first image cost a run 25 ms."""
    if picture.mode not in ("P", "RGB"):
        picture = picture.convert("RGB")
    width, height = picture.size
    stride = width * (1 if picture.mode == "P" else 3)
    pixels = picture.tobytes()
    # each row: its filter byte (0), then its pixels
    rows = b"".join(b"\x00" + pixels[y * stride : (y + 1) * stride] for y in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    colour = 3 if picture.mode == "P" else 2  # indexed, or truecolour
    parts = [b"\x89PNG\r\n\x1a\n", chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0))]
    if picture.mode == "P":
        parts.append(chunk(b"PLTE", bytes(picture.getpalette() or [0, 0, 0])))
    parts += [chunk(b"IDAT", zlib.compress(rows, 1)), chunk(b"IEND", b"")]
    return b"".join(parts)


SIZE = 300
"""The pictures' width (and the frame's height with its title), pixels."""
FONT_PX = 20
"""The text's size in pixels: readable at 100 % zoom where TensorBoard shows the picture smallest,
its Time Series card, which scales a picture to 215 pixels high (these 330 to two thirds: 13-pixel
text); its Images tab shows it whole up to some 320 pixels wide."""


@functools.cache
def _font() -> Any:
    """Pillow's own FreeType font (no font file needed) at :data:`FONT_PX`, loaded once: a palette
    image draws it without antialiasing, which keeps the picture's dozen colours."""
    from PIL import ImageFont

    return ImageFont.load_default(size=FONT_PX)


def _layout(screen: float, size: int) -> tuple[int, int, int, float]:
    """The pictures' title band, margin, frame side (pixels) and pixels per screen unit."""
    top, margin = FONT_PX + 12, 8
    side = size - top - margin
    return top, margin, side, side / screen


LEGEND_PX = FONT_PX + 10
"""The legend's band under the frame."""


@functools.lru_cache(maxsize=4)
def trajectory_background(screen: float, size: int = SIZE) -> Any:
    """What every :func:`trajectory_picture` shares, drawn once: the screen's frame and the legend
    under it (a dot is a start, a ring a target of radius 1, a line the path moved)."""
    from PIL import ImageDraw

    top, margin, side, _ = _layout(screen, size)
    img = Image.new("P", (size, size + LEGEND_PX), "white")
    draw = ImageDraw.Draw(img)
    draw.font = _font()
    draw.rectangle([(margin, top), (margin + side, top + side)], outline=(120, 120, 120))
    y, mid = size + 4, size + 4 + FONT_PX // 2 + 1  # the text's top, the symbols' centre line
    x = margin
    draw.ellipse([x, mid - 3, x + 6, mid + 3], fill=(60, 60, 60))
    x += 10
    draw.text((x, y), "start", fill="black")
    x += int(draw.textlength("start")) + 14
    draw.ellipse([x, mid - 5, x + 10, mid + 5], outline=(60, 60, 60), width=2)
    x += 14
    draw.text((x, y), "target", fill="black")
    x += int(draw.textlength("target")) + 14
    draw.line([(x, mid), (x + 20, mid)], fill=(60, 60, 60), width=2)
    draw.text((x + 24, y), "path of a trial", fill="black")
    return img


def _nested(values: Any) -> Sequence[Any]:
    """Nested lists of floats: a tensor's or an array's ``tolist()``, or the sequence itself."""
    return values.tolist() if hasattr(values, "tolist") else values


def trajectory_picture(paths: Any, targets: Any, screen: float, title: str, size: int = SIZE) -> Any:
    """A picture of a few trials (a Pillow image): ``paths`` (T + 1, K, 2), ``targets`` (K, 2).

    Each trial's path in its colour, a dot where it started, a ring of the target's radius 1 where
    its target was, on :func:`trajectory_background` (the screen's frame, a legend), and a title.
    Drawn with Pillow (a dependency of matplotlib) in a few milliseconds: matplotlib would cost the
    run a second to import and a tenth of a second a figure. A palette image (its dozen colours):
    its PNG is encoded in a fifth of the time of an RGB one, at half the size.
    """
    from PIL import ImageDraw

    top, margin, side, scale = _layout(screen, size)
    img = trajectory_background(screen, size).copy()
    draw = ImageDraw.Draw(img)
    draw.font = _font()

    def px(x: float, y: float) -> tuple[float, float]:  # screen units -> pixels (y up)
        return margin + x * scale, top + side - y * scale

    steps, ends = _nested(paths), _nested(targets)  # (T + 1, K, 2), (K, 2)
    r_target = max(2.0, 1.0 * scale)
    for k, (tx, ty) in enumerate(px(float(x), float(y)) for x, y in ends):
        colour = COLOURS[k % len(COLOURS)]
        points = [px(float(step[k][0]), float(step[k][1])) for step in steps]
        draw.line(points, fill=colour, width=2)
        sx, sy = points[0]
        draw.ellipse([sx - 3, sy - 3, sx + 3, sy + 3], fill=colour)
        draw.ellipse([tx - r_target, ty - r_target, tx + r_target, ty + r_target], outline=colour, width=2)
    draw.text((margin, 5), title, fill="black")
    return img
