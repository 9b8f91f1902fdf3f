"""What the window shows: screen units to pixels (:class:`View`), the frame a test sees
(:class:`Frame`), and the drawing of a session (:class:`Screen`): the object, the target, the
input's aid, the trial counter, the experimenter's overlay and the text screens.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import Tensor

log = logging.getLogger("torchcoadapt.play")

BACKGROUND = (18, 18, 26)
OBJECT = (235, 235, 235)
TARGET = (225, 70, 60)
TEXT = (150, 150, 165)
OVERLAY = (200, 200, 120)


@dataclass
class View:
    """Screen units to window pixels: x right, y up on the screen; pixel rows grow downwards."""

    screen: float
    window_px: int

    @property
    def scale(self) -> float:
        return self.window_px / self.screen

    def to_px(self, xy: Tensor | tuple[float, float]) -> tuple[int, int]:
        x, y = float(xy[0]), float(xy[1])
        return (round(x * self.scale), round(self.window_px - y * self.scale))


@dataclass
class Frame:
    """What ``on_frame`` sees before each frame's events are read (tests post events from it)."""

    phase: str  # "instructions", "trial", "pause" or "summary"
    trial: int  # 0-based index of the trial in progress (or next)
    t: int  # step within the trial
    pos: Tensor  # (2,) object centre
    target: Tensor  # (2,) target centre
    view: View
    theta_deg: float


def _wrap(font: Any, line: str, width: int) -> list[str]:
    """Split ``line`` at spaces into pieces no wider than ``width`` pixels (a long word stays whole)."""
    out, current = [], ""
    for word in line.split(" "):
        trial = f"{current} {word}" if current else word
        if current and font.size(trial)[0] > width:
            out.append(current)
            current = word
        else:
            current = trial
    return [*out, current]


def _text(surface: Any, font: Any, lines: list[str], topleft: tuple[int, int], colour: Any = TEXT) -> None:
    x, y = topleft
    width = surface.get_width() - x - 8
    for line in lines:
        for piece in _wrap(font, line, width):
            surface.blit(font.render(piece, True, colour), (x, y))
            y += font.get_linesize()


class Screen:
    """The window of a session: its surface, fonts and clock, and what is drawn on it."""

    def __init__(self, pygame: Any, screen: float, window_px: int) -> None:
        self.pg = pygame
        self.view = View(screen, window_px)
        self.surface = pygame.display.set_mode((window_px, window_px))
        pygame.display.set_caption("torchcoadapt")
        self.font = pygame.font.Font(None, max(18, window_px // 28))
        self.big = pygame.font.Font(None, max(24, window_px // 18))
        self.clock = pygame.time.Clock()

    def save(self, path: Path) -> None:
        """The window as a PNG at ``path``."""
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pg.image.save(self.surface, str(path))
        log.info("screenshot: %s", path)

    def draw(
        self,
        pos: Tensor,
        target: Tensor | None,
        radii: tuple[float, float],
        counter: str,
        overlay: list[str] | None,
        aid: Any = None,
    ) -> None:
        """One frame: the target at ``target`` (None: none shown) and the object at ``pos`` (2,),
        of ``radii`` (object, target) in screen units; the ``counter`` top left, the ``overlay``
        lines top right (None: off); ``aid(surface, pygame)`` draws the input's aid."""
        pg, s, v = self.pg, self.surface, self.view
        s.fill(BACKGROUND)
        if target is not None:
            pg.draw.circle(s, TARGET, v.to_px(target), max(3, round(radii[1] * v.scale)))
        pg.draw.circle(s, OBJECT, v.to_px(pos), max(3, round(radii[0] * v.scale)))
        if aid is not None:
            aid(s, pg)
        _text(s, self.font, [counter], (8, 6))
        if overlay is not None:
            _text(s, self.font, overlay, (v.window_px // 2, 6), OVERLAY)
        pg.display.flip()

    def text_screen(self, title: str, lines: list[str]) -> None:
        """A screen of text: ``title`` large, then ``lines``."""
        self.surface.fill(BACKGROUND)
        _text(self.surface, self.big, [title], (30, 30), OBJECT)
        _text(self.surface, self.font, lines, (30, 30 + 2 * self.big.get_linesize()))
        self.pg.display.flip()
