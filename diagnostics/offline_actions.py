"""Teacher-forced action error of checkpoints against the trivial "hold the last action" policy.

    python diagnostics/offline_actions.py data/pbb data/ckpt/pbb-dimwam data/ckpt/pbb-lingbot-va [--episodes 3]

For each checkpoint, the streaming policy observes a training episode's real latent frames and executed actions
one segment at a time (as in closed loop, but never off the demonstration) and predicts the next chunk; the
error is the largest joint error (rad) of the chunk against the demonstration. The baseline holds the last
executed action for the whole chunk. A ratio near 1 means the model has not learned the motion beyond
"stay where you are" — the diagnostic docs/results.md uses for the closed-loop failures.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def main():
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    args = parser(episodes=3, segments=60).parse_args()

    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        J = model.cfg.backbone.actions_per_segment
        errs, hold = [], []
        for e in eps:
            for k, _, a in decisions(model, e, args.segments, **predict_args(args)):
                true = e.actions[k * J:(k + 1) * J].numpy()
                errs.append(np.abs(a[0, :J].numpy() - true)[:, :7].max())  # the first J (BC: of its chunk)
                hold.append(np.abs(true - e.actions[max(0, k * J - 1)].numpy())[:, :7].max())
        print(f"{ck} (step {step}): chunk max joint error {np.mean(errs):.3f} rad (median {np.median(errs):.3f}); "
              f"hold-last-action {np.mean(hold):.3f} rad")
        print(f"ratio {Path(ck).name}: model error / hold-last-action error = {np.mean(errs) / np.mean(hold):.2f} "
              "(< 1: better than standing still)")


if __name__ == "__main__":
    main()
