"""The loop reference of DHEM maintenance: the paper's Algorithm 1 transcribed line by line, one bank at a time.

`reference_update` updates one bank for one segment on Python lists, following Algorithm 1's lines in order
(line 3: the new event; lines 4-7: the initial fill; lines 8-11 and 12-16: initialisation duplicates; lines
17-21: the first invalid middle slot; lines 22-23: eq:eligible_adjacent_pairs and eq:selected_merge_pair;
lines 24-27: eq:adaptive_write_threshold; lines 28-32: eq:mass_merge, compaction, moving e_N, writing e_new).
It is deliberately simple and slow, and it is kept as the reference that the vectorised
`dimwam.memory.write_events` is tested against (tests/test_memory.py: bank by bank, on every return path) and
timed against (bench/memory.py). It follows the design choices listed in dimwam/memory.py (0-indexed slots,
mass 1 per written event, the earliest pair wins ties, equality discards). Nothing in the model uses it.

`to_banks` / `from_banks` convert a batched `MemoryState` to and from the reference's nested lists [B][K] of
`Event`s; `reference_write_banks` applies `reference_update` to every bank of a batch; `event_stream` draws the
random candidate streams the two are compared on.
"""

import math
from dataclasses import dataclass

import torch

from dimwam.memory import Branch, MemoryState


@dataclass(frozen=True)
class Event:
    m: torch.Tensor  # (D,) token
    t: float  # timestamp
    alpha: float  # accumulated mass
    v: bool  # validity


def reference_rho(a: Event, b: Event, tau: float) -> float:
    """eq:merge_priority / eq:new_event_redundancy for two events."""
    cos = float(torch.dot(a.m, b.m)) / max(float(torch.linalg.norm(a.m) * torch.linalg.norm(b.m)), 1e-8)
    return (1 + cos) / 2 * math.exp(-abs(a.t - b.t) / tau)


def reference_update(bank: list, u: torch.Tensor, i: float, tau: float):
    """One bank, one segment: Algorithm 1 line by line. bank[0] anchor, bank[-1] latest, bank[1:-1] middle."""
    N = len(bank)
    new = Event(u, float(i), 1.0, True)  # line 3
    if not bank[0].v:  # lines 4-7: fill all slots, slot 1 is the anchor
        return [new] * N, Branch.INIT
    anchor, middle, latest = bank[0], list(bank[1:-1]), bank[-1]
    if latest.t == anchor.t:  # lines 8-11: the latest slot is an initialisation duplicate
        return [anchor] + middle + [new], Branch.REPLACE_LATEST
    for r, e in enumerate(middle):  # lines 12-16: a middle initialisation duplicate
        if e.v and e.t == anchor.t:
            del middle[r]
            return [anchor] + middle + [latest, new], Branch.EVICT_DUPLICATE
    for r, e in enumerate(middle):  # lines 17-21: the first invalid middle slot
        if not e.v:
            middle[r] = latest
            return [anchor] + middle + [new], Branch.FILL_INVALID
    best, s_best = -math.inf, None  # lines 22-23: eq:eligible_adjacent_pairs, eq:selected_merge_pair
    for s in range(len(middle) - 1):
        if middle[s].v and middle[s + 1].v:
            rho = reference_rho(middle[s], middle[s + 1], tau)
            if rho > best:  # strict: the earliest pair wins ties
                best, s_best = rho, s
    if reference_rho(latest, new, tau) >= best:  # lines 24-27: eq:adaptive_write_threshold
        return list(bank), Branch.DISCARD
    p, q = middle[s_best], middle[s_best + 1]  # lines 28-32: eq:mass_merge, compact, move e_N, write e_new
    a = p.alpha + q.alpha
    merged = Event((p.alpha * p.m + q.alpha * q.m) / a, (p.alpha * p.t + q.alpha * q.t) / a, a, True)
    middle[s_best:s_best + 2] = [merged]
    return [anchor] + middle + [latest, new], Branch.MERGE


def to_banks(state: MemoryState) -> list:
    B, K, N, _ = state.tokens.shape
    return [[[Event(state.tokens[b, k, n], float(state.time[b, k, n]), float(state.mass[b, k, n]),
                    bool(state.valid[b, k, n])) for n in range(N)] for k in range(K)] for b in range(B)]


def from_banks(banks: list) -> MemoryState:
    return MemoryState(
        torch.stack([torch.stack([torch.stack([e.m for e in bank]) for bank in row]) for row in banks]),
        torch.tensor([[[e.t for e in bank] for bank in row] for row in banks], dtype=torch.float64),
        torch.tensor([[[e.alpha for e in bank] for bank in row] for row in banks], dtype=torch.float64),
        torch.tensor([[[e.v for e in bank] for bank in row] for row in banks]),
    )


def reference_write_banks(banks: list, candidates, t, tau: float):
    """Loop over episodes and banks, updating the nested lists `banks` [B][K] in place; (B, K) branch codes."""
    B, K = len(banks), len(banks[0])
    t = torch.as_tensor(t, dtype=torch.float64).expand(B)
    branches = torch.zeros(B, K, dtype=torch.long)
    for b in range(B):
        for k in range(K):
            banks[b][k], branches[b, k] = reference_update(banks[b][k], candidates[b, k], float(t[b]), tau)
    return branches


def event_stream(B, K, D, T, seed, repeat=0.4):
    """Random candidates (T, B, K, D): with probability `repeat` a small step from the previous candidate
    (redundant, so discards happen), else a fresh draw (novel, so merges happen)."""
    g = torch.Generator().manual_seed(seed)
    out = [torch.randn(B, K, D, generator=g, dtype=torch.float64)]
    for _ in range(T - 1):
        fresh = torch.randn(B, K, D, generator=g, dtype=torch.float64)
        near = out[-1] + 0.05 * torch.randn(B, K, D, generator=g, dtype=torch.float64)
        out.append(torch.where(torch.rand(B, K, 1, generator=g) < repeat, near, fresh))
    return torch.stack(out)
