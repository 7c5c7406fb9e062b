"""The stages' progress bar: opened once the stage knows how much of its work is left, so that a resumed run
starts at what earlier runs finished and its rate and time left count only this run's work."""
from __future__ import annotations

from tqdm import tqdm


class Progress:
    def __init__(self, total: int, desc: str, unit: str):
        self.total, self.desc, self.unit = total, desc, unit
        self.bar: tqdm | None = None

    def plan(self, todo: int, total: int | None = None) -> None:
        """`todo` of the total are still to do (fewer than the total on --resume); `total` when it is known
        only now."""
        if total is not None:
            self.total = total
        self.bar = tqdm(total=self.total, initial=self.total - todo, desc=self.desc, unit=self.unit,
                        dynamic_ncols=True)

    def advance(self, n: int = 1, postfix: dict | None = None, to: int | None = None) -> None:
        """`n` more done (or, with `to`, that many done in all), showing `postfix` beside the bar."""
        if postfix is not None:  # ints as written: tqdm would print seed 1000000 as "1e+6"
            self.bar.set_postfix({k: str(v) if isinstance(v, int) else v for k, v in postfix.items()}, refresh=False)
        if to is None:
            self.bar.update(n)
        else:
            self.bar.n = to
            self.bar.refresh()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()
