"""Redraw a block of text in place on a terminal, or print it again on anything else.

Plain ANSI (cursor home, erase to end of line and of screen) rather than curses: the views are a
few lines that change in place, need no input, and must behave the same piped into a file
(``otsm-ctl watch | tee``), where each refresh is printed as a block of its own.
"""

from __future__ import annotations

import sys
from typing import TextIO

HIDE_CURSOR, SHOW_CURSOR = "\x1b[?25l", "\x1b[?25h"
HOME, CLEAR_EOL, CLEAR_EOS = "\x1b[H", "\x1b[K", "\x1b[J"


class Screen:
    """``draw(text)`` replaces what the previous call drew (tty) or appends a block (not a tty)."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out if out is not None else sys.stdout
        self.tty = self.out.isatty()
        self._drawn = False

    def draw(self, text: str) -> None:
        if self.tty:
            if not self._drawn:
                self.out.write(HIDE_CURSOR + HOME + CLEAR_EOS)
            lines = text.splitlines()
            self.out.write(HOME + "".join(ln + CLEAR_EOL + "\n" for ln in lines) + CLEAR_EOS)
        else:
            if self._drawn:
                self.out.write("\n")
            self.out.write(text.rstrip("\n") + "\n")
        self.out.flush()
        self._drawn = True

    def close(self) -> None:
        if self.tty and self._drawn:
            self.out.write(SHOW_CURSOR)
            self.out.flush()

    def __enter__(self) -> Screen:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
