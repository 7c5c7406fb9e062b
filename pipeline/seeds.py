"""Seed ranges: training and evaluation seeds can never overlap, by construction (issue 2).

Demonstrations draw from [0, EVAL_SEED_BASE); closed-loop evaluation from [EVAL_SEED_BASE, ...). The collector
refuses seeds outside the training range and replay refuses seeds outside the evaluation range, so no command
line can make them meet. Seeds are sharded by rank (RANK/WORLD_SIZE, as torchrun and Slurm arrays set them),
so the same command runs on many machines with no code change (docs/design.md, "Scale").
"""
from __future__ import annotations

import os

from pipeline.errors import DimwamError

EVAL_SEED_BASE = 1_000_000


def rank_world() -> tuple[int, int]:
    """(rank, world size) from torchrun's RANK/WORLD_SIZE or a Slurm array's SLURM_ARRAY_TASK_ID/COUNT."""
    env = os.environ
    if "WORLD_SIZE" in env:
        rank, world = int(env.get("RANK", 0)), int(env["WORLD_SIZE"])
    elif "SLURM_ARRAY_TASK_COUNT" in env:
        rank = int(env["SLURM_ARRAY_TASK_ID"]) - int(env.get("SLURM_ARRAY_TASK_MIN", 0))
        world = int(env["SLURM_ARRAY_TASK_COUNT"])
    else:
        rank, world = 0, 1
    if not 0 <= rank < world:
        raise DimwamError(f"rank {rank} is outside world size {world}; check RANK/WORLD_SIZE")
    return rank, world


def train_seeds(n: int, start: int = 0, rank: int = 0, world: int = 1) -> list[int]:
    """This rank's share of the demonstration seeds start .. start+n-1."""
    if n <= 0:
        raise DimwamError(f"--episodes must be a positive number, got {n}")
    if start < 0 or start + n > EVAL_SEED_BASE:
        raise DimwamError(f"demonstration seeds must lie in [0, {EVAL_SEED_BASE}); {start}..{start + n - 1} does not "
                          "(seeds from there on are reserved for evaluation)")
    return [s for j, s in enumerate(range(start, start + n)) if j % world == rank]


def balanced_seeds(n: int, start: int, value_of, values: tuple, rank: int = 0, world: int = 1) -> list[int]:
    """This rank's share of n demonstration seeds, from `start` upward, chosen so that every value of the memory
    variable is the answer of n // len(values) or one more of them (`dimwam collect --balance`).

    A seed is taken while its value (`value_of(seed)`, read from the seed alone) has fewer seeds than its quota
    (n // k, one more for the first n % k values); each seed still fixes its whole episode, and the list depends
    only on (n, start), so `--resume` and every rank see the same one. Why: a model trained on a lopsided draw
    can score above chance by always choosing the commoner answer (docs/notebook.md, session 9).
    """
    train_seeds(n, start)  # the same checks on n and start
    k = len(values)
    quota = {v: n // k + (i < n % k) for i, v in enumerate(values)}
    counts = dict.fromkeys(values, 0)
    chosen, seed = [], start
    while len(chosen) < n:
        if seed >= EVAL_SEED_BASE:
            raise DimwamError(f"--balance ran out of demonstration seeds below {EVAL_SEED_BASE} from --seed {start}; "
                              "choose a smaller --seed")
        v = value_of(seed)
        if v not in counts:
            raise DimwamError(f"seed {seed} gives the memory value {v!r}, which is not one of {values}")
        if counts[v] < quota[v]:
            counts[v] += 1
            chosen.append(seed)
        seed += 1
    return [s for j, s in enumerate(chosen) if j % world == rank]


def eval_seeds(n: int, start: int = 0, rank: int = 0, world: int = 1) -> list[int]:
    """This rank's share of the evaluation seeds EVAL_SEED_BASE+start .. +n-1."""
    if n <= 0:
        raise DimwamError(f"--episodes must be a positive number, got {n}")
    if start < 0:
        raise DimwamError(f"--seed offsets evaluation seeds from {EVAL_SEED_BASE} and must be >= 0, got {start}")
    return [EVAL_SEED_BASE + s for j, s in enumerate(range(start, start + n)) if j % world == rank]


def is_eval_seed(seed: int) -> bool:
    return seed >= EVAL_SEED_BASE
