"""Training step time with the predicted chunk packed G actions per token against one per action
(`model.backbone.actions_per_token`; dimwam/backbone.py, docs/design.md "Action horizon").

    OMP_NUM_THREADS=1 python bench/action_tokens.py [--steps 5] [--per-token 4]

At the ladder's wam-act-x0-h4 recipe (H = 4, E = 2: 16 noisy actions per segment, batch 8; docs/ladder.sh), without
and with DiM-WAM's 8 x 12 memory: G = 1 and G = --per-token take turns step by step (bench/train.py's
`train_speeds`, synthetic 100-frame episodes), so that a shared machine's load falls on both alike; medians of
CPU-seconds per step, one thread, and the ratio G = 1 / G.
"""
import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from horizon import HORIZON, RUNG  # noqa: E402 (bench/horizon.py: wam-act-x0's model options, H = 4, E = 2)
from train import _train_setup, train_speeds  # noqa: E402 (bench/train.py)

from dimwam.config import get_preset, override  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--per-token", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name, variant in (("wam-act-x0-h4 (no memory)", "lingbot-va"), ("the same with DiM-WAM 8x12", None)):
        base = override(get_preset("default", variant=variant), RUNG + HORIZON)
        packed = override(base, [f"model.backbone.actions_per_token={args.per_token}"])
        (_, w1, _, c1), (_, wg, _, cg) = train_speeds([_train_setup(p, 8, 100) for p in (base, packed)], args.steps)
        print(f"{name}: G=1 {c1:.2f} CPU-s/step ({w1:.2f} s), G={args.per_token} {cg:.2f} CPU-s/step ({wg:.2f} s); "
              f"G=1 / G={args.per_token} = {c1 / cg:.2f} (CPU-s), {w1 / wg:.2f} (wall); medians of {args.steps} steps",
              flush=True)


if __name__ == "__main__":
    main()
