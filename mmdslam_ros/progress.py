"""Progress reports that suit where the output goes: a bar on a terminal, lines elsewhere.

A tqdm bar redraws in place on a terminal, but written to a log file, CI or `ros2
launch` every redraw becomes a new line. `Progress` therefore draws the bar only when
the stream is a TTY, and otherwise writes one summary line every `period_s` seconds
plus one at the end. No ROS here.
"""
from __future__ import annotations

import sys
import time


def is_terminal(stream) -> bool:
    """Return whether `stream` is an interactive terminal."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):     # no isatty, or a closed stream
        return False


class Progress:
    """A progress report of `total` steps.

    Args:
        total: number of steps (None when unknown).
        desc: what is being done.
        unit: the unit of a step.
        enabled: False reports nothing at all.
        stream: where to write (default stderr, as tqdm).
        period_s: seconds between summary lines when the stream is not a terminal.
    """

    def __init__(self, total: int | None, desc: str, unit: str = 'it', enabled: bool = True,
                 stream=None, period_s: float = 5.0):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.period_s = float(period_s)
        self.n = 0
        self.postfix: dict = {}
        self._bar = None
        self._closed = not enabled
        self._t0 = self._last_line = time.monotonic()
        self.lines = 0                      # summary lines written (not on a terminal)
        if enabled and is_terminal(self.stream):
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream)

    @property
    def uses_bar(self) -> bool:
        """Return whether a tqdm bar is drawn (the stream is a terminal)."""
        return self._bar is not None

    def update(self, n: int, **postfix) -> None:
        """Set the number of steps done to `n` (and values shown beside it)."""
        if self._closed:
            return
        self.n = int(n)
        self.postfix = postfix
        if self._bar is not None:
            self._bar.n = self.n
            if postfix:
                self._bar.set_postfix(refresh=False, **postfix)
            self._bar.refresh()
        elif time.monotonic() - self._last_line >= self.period_s:
            self._write_line()

    def _write_line(self, final: bool = False) -> None:
        elapsed = time.monotonic() - self._t0
        rate = self.n / elapsed if elapsed > 0 else 0.0
        of = f'/{self.total}' if self.total is not None else ''
        extra = ''.join(f', {k} {v}' for k, v in self.postfix.items())
        end = ' (done)' if final else ''
        print(f'{self.desc}: {self.n}{of} {self.unit} in {elapsed:.1f} s '
              f'({rate:.1f} {self.unit}/s{extra}){end}', file=self.stream, flush=True)
        self._last_line = time.monotonic()
        self.lines += 1

    def close(self) -> None:
        """Finish: close the bar, or write the final summary line."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        else:
            self._write_line(final=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
