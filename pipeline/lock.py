"""One writer per output directory: collection, training and evaluation hold an exclusive lock on OUT while they write.

Two processes appending to one store or one rollouts.jsonl (say, a second `dimwam replay` started before the
first was done) would delete each other's half-written bags and interleave records. The lock is an `flock` on
OUT/.dimwam.lock (a checkpoint's lies beside it), released by the kernel when the process dies, so a crash never
leaves a stale lock behind.
"""
from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import DimwamError

LOCK_NAME = ".dimwam.lock"


@contextmanager
def exclusive(out: Path, lock: Path | None = None):
    """Hold the lock on writing to `out` (a one-line error if another process holds it). `lock`: the lock file,
    default OUT/.dimwam.lock; a directory that is replaced as a whole by rename (a checkpoint) is locked through
    a file beside it instead, which outlives the replacement."""
    out = Path(out)
    lock = Path(lock) if lock is not None else out / LOCK_NAME
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        f = open(lock, "w")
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
