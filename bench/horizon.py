"""Training step time with an action horizon of 4 segments against 1 (dimwam/wam.py, "Action horizon").

    OMP_NUM_THREADS=1 python bench/horizon.py [--steps 5]

The two configurations take turns step by step (bench/train.py's `train_speeds`, synthetic 100-frame episodes),
so that a shared machine's load falls on both alike; medians of CPU-seconds per step with one thread. Two
models: the ladder's wam-act-x0 (no memory, the actions' loss alone, batch 8; docs/ladder.sh), whose rung
wam-act-x0-h4 sets H = 4, E = 2, and the default preset's DiM-WAM (8 x 12 memory, video loss, batch 4).
"""
import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from train import _train_setup, train_speeds  # noqa: E402 (bench/train.py)

from dimwam.config import get_preset, override  # noqa: E402

RUNG = ["model.objective.lambda_video=0", "model.objective.skip_video_prob=1",
        "model.objective.action_history_dropout=1", "model.objective.noisy_history_p=0",
        "model.objective.kv_dropout=0", "model.flow.action_prediction=sample"]  # wam-act-x0's model options
HORIZON = ["model.backbone.action_horizon=4", "model.flow.execute_segments=2"]
CASES = {"wam-act-x0 (default/lingbot-va, actions only), batch 8": (("default", "lingbot-va"), RUNG, 8),
         "default DiM-WAM 8x12 (video loss), batch 4": (("default", None), [], 4)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name, ((preset, variant), sets, batch) in CASES.items():
        p = get_preset(preset, variant=variant)
        (_, w1, _, c1), (_, w4, _, c4) = train_speeds(
            [_train_setup(override(p, s), batch, 100) for s in (sets, sets + HORIZON)], args.steps)
        print(f"{name}: H=1 {c1:.2f} CPU-s/step ({w1:.2f} s), H=4 {c4:.2f} CPU-s/step ({w4:.2f} s); "
              f"H=4 / H=1 = {c4 / c1:.2f} (CPU-s), {w4 / w1:.2f} (wall); medians of {args.steps} steps", flush=True)


if __name__ == "__main__":
    main()
