"""The training fast path's noisy-query attention (`SelfAttention._partitioned`, dimwam/backbone.py): its softmax
written out over [all clean keys | own noisy | own memory], against the implementation before it (kept here as the
baseline), which copied the clean keys and values once per segment into a (B S, H, Lc + n + M, E) block for one
`scaled_dot_product_attention`. The same attention (the losses are printed side by side); the ratio is the time of
the loss's forward and backward pass (`WorldActionModel.loss`; no optimiser step, so both see the same weights),
interleaved, medians, at the default preset with and without memory.

    OMP_NUM_THREADS=1 python bench/partition.py [--steps 5] [--batch 8] [--frames 150]
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from train import _train_setup  # noqa: E402

from dimwam.backbone import SelfAttention  # noqa: E402
from dimwam.config import get_preset, with_memory  # noqa: E402


def copied_keys(self, q, k, v, lay, memory):
    """The baseline: per segment, the clean keys/values expanded and concatenated with its own noisy and memory."""
    B, H, L, E = q.shape
    S, n = lay.noisy.shape
    kc, vc = k[:, :, lay.clean], v[:, :, lay.clean]
    out_c = F.scaled_dot_product_attention(q[:, :, lay.clean], kc, vc, attn_mask=lay.mask_clean[:, None])
    group = lambda t: t[:, :, lay.noisy].permute(0, 2, 1, 3, 4)  # noqa: E731 (B, H, L, E) -> (B, S, H, n, E)
    qn = group(q).reshape(B * S, H, n, E)
    keys = [kc[:, None].expand(B, S, H, -1, E), group(k)]
    vals = [vc[:, None].expand(B, S, H, -1, E), group(v)]
    if memory is not None:
        keys.append(memory[0].transpose(1, 2))
        vals.append(memory[1].transpose(1, 2))
    kn = torch.cat(keys, 3).reshape(B * S, H, -1, E)
    vn = torch.cat(vals, 3).reshape(B * S, H, -1, E)
    mask = lay.mask_noisy.expand(B, -1, -1, -1).reshape(B * S, 1, n, -1)
    out_n = F.scaled_dot_product_attention(qn, kn, vn, attn_mask=mask)
    out_n = out_n.reshape(B, S, H, n, E).permute(0, 2, 1, 3, 4).reshape(B, H, S * n, E)
    out = q.new_zeros(B, H, L, E).index_copy(2, lay.clean, out_c).index_copy(2, lay.noisy.flatten(), out_n)
    return self.to_out(out.transpose(1, 2).flatten(2))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--frames", type=int, default=150, help="frames per synthetic episode (memory written from 0)")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}; default preset, batch {args.batch}, {args.frames} frames")
    impls = {"copied keys (before)": copied_keys, "written-out softmax": SelfAttention._partitioned}
    for label, preset in (("DiM-WAM 8x12", get_preset("default")), ("no memory", with_memory(get_preset("default"), "none"))):
        m, b, opt, _, _ = _train_setup(preset, args.batch, args.frames)
        with torch.no_grad():  # adaLN-Zero starts every block's gates at 0: give them weight, so that the
            for p in m.parameters():  # attention reaches the loss and the printed losses compare the two paths
                if not p.any():
                    p.normal_(0, 0.05)
        times, losses = {k: [] for k in impls}, {}
        for i in range(args.steps + 1):
            for name, fn in impls.items():
                SelfAttention._partitioned = fn
                t = time.perf_counter()
                loss, _ = m.loss(b, generator=torch.Generator().manual_seed(i))
                opt.zero_grad()
                loss.backward()
                if i:  # the first round warms up; no optimiser step, so both see the same weights
                    times[name].append(time.perf_counter() - t)
                losses.setdefault(i, []).append(loss.item())
        SelfAttention._partitioned = impls["written-out softmax"]
        gap = max(abs(a - c) for a, c in losses.values())
        base, new = (statistics.median(times[k]) for k in impls)
        print(f"{label}: copied keys {base:.2f} s/step, written-out softmax {new:.2f} s/step: {base / new:.2f}x "
              f"(largest loss difference {gap:.1e})")


if __name__ == "__main__":
    main()
