"""Parallel episode workers that survive native crashes (docs/design.md, "Data"; issue 2).

The simulator can die natively (seen here once: `malloc(): unsorted double linked list corrupted` after 18
episodes), taking everything its process held. So each worker is a separate process that runs one job at a
time and sends back the finished result; the parent watches every worker's process sentinel, and when one dies
it starts a new worker and re-queues that job. Results come back in completion order.

Workers die with their parent (Linux: PR_SET_PDEATHSIG). Without that, a parent killed alone (`kill`, `kill -9`
of the `dimwam` process, not its group) left its workers finishing their current episode, and a `--resume`
started meanwhile redid the same seed into the same bag directory: the two writers broke each other's bag.

A job handler is a module-level function `handler(job, cache) -> result`, where `cache` is a per-process dict
for expensive objects (environments, models) that survive between jobs.
"""
from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import sys
import traceback
from collections import deque
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable, Iterator

from pipeline.errors import DimwamError

MAX_ATTEMPTS = 3  # a job whose worker dies this many times is reported, not retried forever


def _resolve(handler: str) -> Callable:
    module, name = handler.split(":")
    return getattr(importlib.import_module(module), name)


def _die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux only; elsewhere a no-op)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _worker_main(conn, handler: str, env: dict, parent: int) -> None:
    _die_with_parent(parent)
    os.environ.update(env)
    fn, cache = _resolve(handler), {}
    while True:
        msg = conn.recv()
        if msg is None:
            return
        key, job = msg
        try:
            conn.send((key, "ok", fn(job, cache)))
        except DimwamError as err:
            conn.send((key, "user-error", str(err)))
        except Exception:  # noqa: BLE001 - sent to the parent, which stops the run with it
            conn.send((key, "error", traceback.format_exc()))


class _Worker:
    def __init__(self, ctx, handler: str, env: dict):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, handler, env, os.getpid()), daemon=True)
        self.proc.start()
        child.close()
        self.job: tuple[Any, Any] | None = None

    def stop(self):
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()


def run_jobs(handler: str, jobs: Iterable[tuple[Any, Any]], workers: int = 1,
             worker_env: dict | None = None) -> Iterator[tuple[Any, Any]]:
    """Run `(key, job)` pairs with `handler`; yield `(key, result)` as each finishes.

    `workers=0` runs in this process (no crash isolation; for debugging and fast tests), with its BLAS and OpenMP
    pools held to one thread per job as a worker's are: numpy's BLAS rounds differently with more threads (the
    expert's IK moved eef_pos by 1e-12 at the default 2 threads, measured), and a demonstration must be the same
    bit for bit however it was collected (`dimwam collect --repair` redoes an episode in another process).
    """
    jobs = deque(jobs)
    if workers <= 0:
        from threadpoolctl import threadpool_limits

        fn, cache = _resolve(handler), {}
        while jobs:
            key, job = jobs.popleft()
            with threadpool_limits(limits=1):
                result = fn(job, cache)
            yield key, result
        return
    ctx = mp.get_context("spawn")  # fork after EGL/OpenMP initialisation is unsafe
    env = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", **(worker_env or {})}  # one core per worker (notes)
    pool = [_Worker(ctx, handler, env) for _ in range(min(workers, len(jobs)))]
    attempts: dict[Any, int] = {}
    try:
        while jobs or any(w.job is not None for w in pool):
            for w in pool:
                if w.job is None and jobs:
                    w.job = jobs.popleft()
                    w.conn.send(w.job)
            ready = wait([w.conn for w in pool if w.job] + [w.proc.sentinel for w in pool if w.job])
            for i, w in enumerate(pool):
                if w.job is None:
                    continue
                if w.conn in ready and w.conn.poll():
                    try:
                        key, status, payload = w.conn.recv()
                    except (EOFError, OSError):
                        status = "died"
                    else:
                        w.job = None
                        if status == "ok":
                            yield key, payload
                            continue
                        if status == "user-error":
                            raise DimwamError(payload)
                        raise RuntimeError(f"worker failed on job {key!r}:\n{payload}")
                if w.job is not None and not w.proc.is_alive():
                    key = w.job[0]
                    attempts[key] = attempts.get(key, 0) + 1
                    if attempts[key] >= MAX_ATTEMPTS:
                        raise DimwamError(f"a worker died {MAX_ATTEMPTS} times on job {key!r} (exit code "
                                          f"{w.proc.exitcode}); committed episodes are kept, rerun with --resume")
                    jobs.appendleft(w.job)  # redo this job on a fresh worker
                    pool[i] = _Worker(ctx, handler, env)
    finally:
        for w in pool:
            w.stop()
