"""Benchmark of DHEM maintenance (dimwam/memory.py `write_events`, Algorithm 1), issue 3.

1. Write time per segment at the paper's memory size (B, K, N, D) = (8, 8, 12, 256), batched against the
   loop-over-banks reference of dimwam/memory_reference.py, Algorithm 1 line by line, that tests/test_memory.py
   checks `write_events` against (target: at least 20x faster on 2 cores), in float32 (the model's dtype) and
   float64 (the dtype of the equivalence tests); and, for scale, at B = 64, where the tensor passes
   (cat, norms, dot products, gather) rather than the ~100 small ops dominate.
2. Time and bytes per write at trajectory length 10 vs 1,000 segments, float32 (target: flat within 10%:
   memory cost is O(KN), independent of trajectory length).

Writes run under no_grad, the rollout setting. Each timing is taken on two clocks, wall and this process's
CPU time, interleaved in rounds, best round reported (interference only ever adds time). Ratios come from
CPU time: on an idle machine it equals wall time with one thread, and on a shared one it leaves out the
waits for a core, which made wall-clock ratios swing by 30% between runs here (load average 11 on 2
cores); the wall-clock speed-up is printed beside it. One intra-op thread by default: at the paper's size no
tensor exceeds about 1.5 MB, where a second thread gains little, and waiting for a descheduled OpenMP thread made
a write 8x slower (18.0 ms vs 2.2 ms wall at load average 12); `--threads 2` to compare.

    python bench/memory.py [--threads N]
"""

import argparse
import time

import torch

from dimwam.memory import Branch, MemoryState, write_events
from dimwam.memory_reference import event_stream, reference_update, to_banks  # the reference the tests trust

K, N, D = 8, 12, 256
ROUNDS = 7


def steady_state(B, dtype):
    """A memory past its initialisation duplicates, so that merges and discards are what timed writes do."""
    state = MemoryState.empty(B, K, N, D, dtype=dtype)
    with torch.no_grad():
        for i, c in enumerate(event_stream(B, K, D, 3 * N, seed=1).to(dtype)):
            state, branch = write_events(state, c, i, return_branch=True)
    return state, torch.bincount(branch.flatten(), minlength=len(Branch))


def clocks():
    return torch.tensor([time.perf_counter(), time.process_time()], dtype=torch.float64)  # (wall, CPU) seconds


def batched_writes(state, stream, t0):
    """(wall, CPU) seconds per write of `stream` (T, B, K, D), each into the state the previous one returned."""
    start = clocks()
    for i, c in enumerate(stream):
        state = write_events(state, c, t0 + i)
    return (clocks() - start) / len(stream)


def reference_writes(banks, stream, t0):
    """The same with the loop reference, its banks held as Python lists between writes (no conversion timed)."""
    B = len(banks)
    start = clocks()
    for i, c in enumerate(stream):
        for b in range(B):
            for k in range(K):
                banks[b][k], _ = reference_update(banks[b][k], c[b, k], float(t0 + i), float(N - 1))
    return (clocks() - start) / len(stream)


def speed(B, dtype, batched_per_round=30, reference_per_round=2):
    """Best-round (wall, CPU) seconds per write, batched and loop reference, from the same steady state."""
    state, counts = steady_state(B, dtype)
    banks = to_banks(state)
    fast, slow = [], []
    with torch.no_grad():
        for r in range(ROUNDS):  # interleaved, so that both see the same machine load
            t0 = 3 * N + r * 100
            fast.append(batched_writes(state, event_stream(B, K, D, batched_per_round, seed=10 + r).to(dtype), t0))
            slow.append(reference_writes(banks, event_stream(B, K, D, reference_per_round, seed=20 + r).to(dtype), t0))
    return torch.stack(fast).amin(0), torch.stack(slow).amin(0), counts


def trajectory_round(length, stream):
    """(wall, CPU) seconds per float32 write and max state bytes, writing `stream` (T, B, K, D) as T // length
    episodes."""
    seconds, nbytes = torch.zeros(2, dtype=torch.float64), 0
    for e in range(len(stream) // length):
        state = MemoryState.empty(*stream.shape[1:3], N, D)
        start = clocks()
        for i in range(length):
            state = write_events(state, stream[e * length + i], i)
            nbytes = max(nbytes, state.nbytes())
        seconds += clocks() - start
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
        print(f"{name}: write per segment, batched {fast[1] * 1e6:6.0f} us CPU ({fast[0] * 1e6:.0f} wall), "
              f"loop reference {slow[1] * 1e3:6.2f} ms CPU ({slow[0] * 1e3:.2f} wall)   [{mix}]")
        target = "(target >= 20x)" if B == 8 else "(for scale)"
        ratios[f"speed-up batched vs loop reference, {name}:"] = \
            f"{slow[1] / fast[1]:6.1f}x   (wall clock {slow[0] / fast[0]:.1f}x) {target}"

    short, long_ = [], []
    with torch.no_grad():
        for r in range(ROUNDS):  # the same 1,000 candidates as 100 ten-segment episodes and as one episode
            stream = event_stream(8, K, D, 1000, seed=100 + r).float()
            short.append(trajectory_round(10, stream))
            long_.append(trajectory_round(1000, stream))
    t_short, b_short = torch.stack([s[0] for s in short]).amin(0), max(s[1] for s in short)
    t_long, b_long = torch.stack([s[0] for s in long_]).amin(0), max(s[1] for s in long_)
    for name, t, b in (("   10", t_short, b_short), ("1,000", t_long, b_long)):
        print(f"B=8 float32: trajectory of {name} segments: {t[1] * 1e6:6.0f} us CPU ({t[0] * 1e6:.0f} wall) "
              f"per write, memory state {b:,} bytes")
    ratios["time per write, 1,000 vs 10 segments:"] = \
        f"{t_long[1] / t_short[1]:6.3f}    (wall clock {t_long[0] / t_short[0]:.3f}) (target 1 +- 0.1)"
    ratios["bytes per write, 1,000 vs 10 segments:"] = f"{b_long / b_short:6.3f}    (target 1 +- 0.1)"

    for what, value in ratios.items():
        print(f"ratio  {what:<50} {value}")


if __name__ == "__main__":
    main()
