"""One writer per output directory: collection and evaluation hold an exclusive lock on OUT while they write.

Two processes appending to one store or one rollouts.jsonl (say, a second `dimwam replay` started before the
first was done) would delete each other's half-written bags and interleave records. The lock is an `flock` on
OUT/.dimwam.lock, released by the kernel when the process dies, so a crash never leaves a stale lock behind.
"""
from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import DimwamError

LOCK_NAME = ".dimwam.lock"


@contextmanager
def exclusive(out: Path):
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        f = open(out / LOCK_NAME, "w")
    except OSError as err:
        raise DimwamError(f"cannot write to {out} ({err.strerror}); choose a writable --out") from None
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DimwamError(f"another dimwam process is writing to {out}; wait for it to finish or use another --out") from None
        yield
    finally:
        f.close()
