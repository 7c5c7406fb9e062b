"""Benchmark of DHEM maintenance (dimwam/memory.py `write_events`, Algorithm 1), issue 3.

1. Write time per segment at the paper's memory size (B, K, N, D) = (8, 8, 12, 256), batched against the
   loop-over-banks reference of tests/test_memory.py (target: at least 20x faster on 2 cores), in float32
   (the model's dtype) and float64 (the dtype of the equivalence tests); and, for scale, at B = 64.
2. Time and bytes per write at trajectory length 10 vs 1,000 segments, float32 (target: flat within 10%:
   memory cost is O(KN), independent of trajectory length).

Writes run under no_grad, the rollout setting. Timings are wall clock, interleaved in rounds, best round
reported (interference only ever adds time); absolute times drift on shared machines, so only the ratios,
printed last, are meant to be compared across runs. One intra-op thread by default: no tensor here exceeds
about 1.5 MB, where a second thread gains little, and on a shared 2-core machine waiting for a descheduled
OpenMP thread made a write 8x slower (18.0 ms vs 2.2 ms at load average 12); `--threads 2` to compare.

    python bench/memory.py [--threads N]
"""

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_memory import event_stream, reference_update, to_banks  # noqa: E402  the reference the tests trust

from dimwam.memory import Branch, MemoryState, write_events  # noqa: E402

K, N, D = 8, 12, 256
ROUNDS = 7


def steady_state(B, dtype):
    """A memory past its initialisation duplicates, so that merges and discards are what timed writes do."""
    state = MemoryState.empty(B, K, N, D, dtype=dtype)
    with torch.no_grad():
        for i, c in enumerate(event_stream(B, K, D, 3 * N, seed=1).to(dtype)):
            state, branch = write_events(state, c, i, return_branch=True)
    return state, torch.bincount(branch.flatten(), minlength=len(Branch))


def batched_writes(state, stream, t0):
    """Seconds per write of `stream` (T, B, K, D), each into the state the previous one returned."""
    start = time.perf_counter()
    for i, c in enumerate(stream):
        state = write_events(state, c, t0 + i)
    return (time.perf_counter() - start) / len(stream)


def reference_writes(banks, stream, t0):
    """The same with the loop reference, its banks held as Python lists between writes (no conversion timed)."""
    B = len(banks)
    start = time.perf_counter()
    for i, c in enumerate(stream):
        for b in range(B):
            for k in range(K):
                banks[b][k], _ = reference_update(banks[b][k], c[b, k], float(t0 + i), float(N - 1))
    return (time.perf_counter() - start) / len(stream)


def speed(B, dtype, batched_per_round=30, reference_per_round=2):
    """Best-round seconds per write, batched and loop reference, from the same steady-state memory."""
    state, counts = steady_state(B, dtype)
    banks = to_banks(state)
    fast, slow = [], []
    with torch.no_grad():
        for r in range(ROUNDS):  # interleaved, so that both see the same machine load
            t0 = 3 * N + r * 100
            fast.append(batched_writes(state, event_stream(B, K, D, batched_per_round, seed=10 + r).to(dtype), t0))
            slow.append(reference_writes(banks, event_stream(B, K, D, reference_per_round, seed=20 + r).to(dtype), t0))
    return min(fast), min(slow), counts


def trajectory_round(length, stream):
    """Seconds per float32 write and max state bytes, writing `stream` (T, B, K, D) as T // length episodes."""
    seconds, nbytes = 0.0, 0
    for e in range(len(stream) // length):
        state = MemoryState.empty(*stream.shape[1:3], N, D)
        start = time.perf_counter()
        for i in range(length):
            state = write_events(state, stream[e * length + i], i)
            nbytes = max(nbytes, state.nbytes())
        seconds += time.perf_counter() - start
    return seconds / len(stream), nbytes


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, see above)")
    torch.set_num_threads(parser.parse_args().threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} intra-op thread(s), (K, N, D) = {(K, N, D)}")

    ratios = {}
    for B, dtype in ((8, torch.float32), (8, torch.float64), (64, torch.float32)):
        fast, slow, counts = speed(B, dtype)
        name = f"B={B} {str(dtype).removeprefix('torch.')}"
        mix = ", ".join(f"{b.name} {int(counts[b])}" for b in Branch if counts[b])
        print(f"{name}: write per segment, batched {fast * 1e6:8.1f} us, loop reference {slow * 1e3:7.2f} ms "
              f"(warm-up's last write: {mix})")
        target = "   (target >= 20x)" if B == 8 else "   (for scale: batched cost grows slower than B K)"
        ratios[f"speed-up batched vs loop reference, {name}:"] = f"{slow / fast:6.1f}x{target}"

    short, long_ = [], []
    with torch.no_grad():
        for r in range(ROUNDS):  # the same 1,000 candidates as 100 ten-segment episodes and as one episode
            stream = event_stream(8, K, D, 1000, seed=100 + r).float()
            short.append(trajectory_round(10, stream))
            long_.append(trajectory_round(1000, stream))
    (t_short, b_short), (t_long, b_long) = min(short), min(long_)
    print(f"B=8 float32: trajectory    10 segments {t_short * 1e6:8.1f} us/write, memory state {b_short:,} bytes")
    print(f"B=8 float32: trajectory 1,000 segments {t_long * 1e6:8.1f} us/write, memory state {b_long:,} bytes")
    ratios["time per write, 1,000 vs 10 segments:"] = f"{t_long / t_short:6.3f}    (target 1 +- 0.1)"
    ratios["bytes per write, 1,000 vs 10 segments:"] = f"{b_long / b_short:6.3f}    (target 1 +- 0.1)"

    for what, value in ratios.items():
        print(f"ratio  {what:<50} {value}")


if __name__ == "__main__":
    main()
