"""Benchmark of DHEM maintenance (dimwam/memory.py `write_events`, Algorithm 1), issue 3.

1. Write time per segment at the paper's memory size (B, K, N, D) = (8, 8, 12, 256), batched against the
   loop-over-banks reference of tests/test_memory.py (target: at least 20x faster on 2 cores).
2. Time and bytes per write at trajectory length 10 vs 1,000 segments (target: flat within 10%, memory cost
   is O(KN), independent of trajectory length).

Both run in float64 (the reference's dtype) under no_grad, the rollout setting. Measurements are interleaved
in rounds and the median round is reported, because absolute times drift on shared machines; only the
ratios, printed last, are meant to be compared across runs.

    python bench/memory.py
"""

import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_memory import event_stream, reference_update, to_banks  # noqa: E402  the reference the tests trust

from dimwam.memory import Branch, MemoryState, write_events  # noqa: E402

B, K, N, D = 8, 8, 12, 256
ROUNDS = 5


def batched_writes(state, stream, t0):
    """Seconds per write of `stream` (T, B, K, D) into `state`, and the final state."""
    start = time.perf_counter()
    for i, c in enumerate(stream):
        state = write_events(state, c, t0 + i)
    return (time.perf_counter() - start) / len(stream), state


def reference_writes(banks, stream, t0):
    """The same with the reference, banks held as Python lists between writes (no conversion timed)."""
    tau = float(N - 1)
    start = time.perf_counter()
    for i, c in enumerate(stream):
        for b in range(B):
            for k in range(K):
                banks[b][k], _ = reference_update(banks[b][k], c[b, k], float(t0 + i), tau)
    return (time.perf_counter() - start) / len(stream), banks


def trajectories(length, total, seed):
    """Seconds per write and max state bytes over `total` writes made as total // length fresh episodes."""
    per_write, nbytes = [], 0
    for e in range(total // length):
        stream = event_stream(B, K, D, length, seed=seed + e)
        state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
        start = time.perf_counter()
        for i in range(length):
            state = write_events(state, stream[i], i)
            nbytes = max(nbytes, state.nbytes())
        per_write.append((time.perf_counter() - start) / length)
    return sum(per_write) / len(per_write), nbytes


def main():
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, (B, K, N, D) = {(B, K, N, D)}, float64")

    # steady state: past the initialisation duplicates, so merges and discards are what the timed writes do
    warm = event_stream(B, K, D, 3 * N, seed=1)
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    with torch.no_grad():
        for i, c in enumerate(warm):
            state, branch = write_events(state, c, i, return_branch=True)
    banks = to_banks(state)
    counts = torch.bincount(branch.flatten(), minlength=len(Branch))
    print("branches at the last warm-up write:", {b.name: int(counts[b]) for b in Branch if counts[b]})

    fast, slow = [], []
    with torch.no_grad():
        for r in range(ROUNDS):
            t0 = 3 * N + r * 1000
            fast.append(batched_writes(state, event_stream(B, K, D, 200, seed=10 + r), t0)[0])
            slow.append(reference_writes(banks, event_stream(B, K, D, 4, seed=20 + r), t0)[0])
    fast, slow = statistics.median(fast), statistics.median(slow)
    print(f"write per segment: batched {fast * 1e6:8.1f} us   loop reference {slow * 1e3:8.2f} ms")

    short, long_ = [], []
    with torch.no_grad():
        for r in range(ROUNDS):
            short.append(trajectories(10, 1000, seed=100 * r))
            long_.append(trajectories(1000, 1000, seed=100 * r + 50))
    t_short, b_short = statistics.median(s[0] for s in short), max(s[1] for s in short)
    t_long, b_long = statistics.median(s[0] for s in long_), max(s[1] for s in long_)
    print(f"trajectory    10 segments: {t_short * 1e6:8.1f} us/write, state {b_short:,} bytes")
    print(f"trajectory 1,000 segments: {t_long * 1e6:8.1f} us/write, state {b_long:,} bytes")

    print(f"ratio  speed-up batched vs loop reference:      {slow / fast:6.1f}x   (target >= 20x)")
    print(f"ratio  time per write, 1,000 vs 10 segments:    {t_long / t_short:6.3f}    (target within 1 +- 0.1)")
    print(f"ratio  bytes per write, 1,000 vs 10 segments:   {b_long / b_short:6.3f}    (target within 1 +- 0.1)")


if __name__ == "__main__":
    main()
