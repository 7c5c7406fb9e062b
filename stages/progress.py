"""The stages' progress bar: opened once the stage knows how much of its work is left, so that a resumed run
starts at what earlier runs finished and its rate and time left count only this run's work.

On a terminal it is tqdm's bar. When stderr is not a terminal (a log file, CI, `nohup`), the same line is
written where a resumed run starts, once every LOG_EVERY_S seconds and at the end, each on a line of its own, instead of the carriage-return
frames a bar draws (which made a 50 KB log of one encode).
"""
from __future__ import annotations

import sys
import time

from tqdm import tqdm

LOG_EVERY_S = 30.0  # seconds between the lines of a progress log


class _Discard:
    """Where the bar draws when its line goes to a log instead."""

    def write(self, _text: str) -> None:
        pass

    def flush(self) -> None:
        pass


class Progress:
    def __init__(self, total: int, desc: str, unit: str, file=None, every_s: float = LOG_EVERY_S):
        self.total, self.desc, self.unit = total, desc, unit
        self.file = file if file is not None else sys.stderr
        self.log = not (hasattr(self.file, "isatty") and self.file.isatty())  # lines, not a bar
        self.every_s, self.logged = every_s, None
        self.bar: tqdm | None = None

    def plan(self, todo: int, total: int | None = None) -> None:
        """`todo` of the total are still to do (fewer than the total on --resume); `total` when it is known
        only now."""
        if total is not None:
            self.total = total
        self.bar = tqdm(total=self.total, initial=self.total - todo, desc=self.desc, unit=self.unit,
                        dynamic_ncols=not self.log, ncols=100 if self.log else None,
                        file=_Discard() if self.log else self.file)
        self.logged = time.monotonic()
        if self.log and self.bar.initial:  # a resumed run: where it starts
            self._line()

    def advance(self, n: int = 1, postfix: dict | None = None, to: int | None = None) -> None:
        """`n` more done (or, with `to`, that many done in all), showing `postfix` beside the bar."""
        if postfix is not None:  # ints as written: tqdm would print seed 1000000 as "1e+6"
            self.bar.set_postfix({k: str(v) if isinstance(v, int) else v for k, v in postfix.items()}, refresh=False)
        if to is None:
            self.bar.update(n)
        else:
            self.bar.n = to
            self.bar.refresh()
        if self.log and time.monotonic() - self.logged >= self.every_s and self.bar.n < self.total:
            self._line()

    def _line(self) -> None:
        print(str(self.bar), file=self.file, flush=True)
        self.logged = time.monotonic()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            if self.log and (self.bar.n > self.bar.initial or not self.bar.initial):  # where the run ended
                self._line()
            self.bar.close()
