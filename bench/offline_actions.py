"""Teacher-forced action error of checkpoints against the trivial "hold the last action" policy.

    python bench/offline_actions.py data/pbb data/ckpt/pbb-dimwam data/ckpt/pbb-lingbot-va [--episodes 3]

For each checkpoint, the streaming policy observes a training episode's real latent frames and executed actions
one segment at a time (as in closed loop, but never off the demonstration) and predicts the next chunk; the
error is the largest joint error (rad) of the chunk against the demonstration. The baseline holds the last
executed action for the whole chunk. A ratio near 1 means the model has not learned the motion beyond
"stay where you are" — the diagnostic docs/results.md uses for the closed-loop failures.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--segments", type=int, default=60)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from pipeline.dataset import load_episodes, open_stores
    from pipeline.training import load_model

    for ck in args.ckpts:
        model, preset, run, step = load_model(Path(ck))
        n = run.frame_subsample[next(iter(run.frame_subsample))]
        eps = load_episodes(open_stores([args.data]), frame_subsample=lambda tmc: n)[:args.episodes]
        J = model.cfg.backbone.actions_per_segment
        errs, hold = [], []
        for e in eps:
            pol, g = model.stream(e.instruction, 1), torch.Generator().manual_seed(0)
            for k in range(min(e.latents.shape[0] - 1, args.segments)):
                pol.observe(e.latents[k][None], None if k == 0 else e.actions[(k - 1) * J:k * J][None])
                _, a, _ = pol.predict(generator=g)
                true = e.actions[k * J:(k + 1) * J].numpy()
                errs.append(np.abs(a[0].numpy() - true)[:, :7].max())
                hold.append(np.abs(true - e.actions[max(0, k * J - 1)].numpy())[:, :7].max())
        print(f"{ck} (step {step}): chunk max joint error {np.mean(errs):.3f} rad (median {np.median(errs):.3f}); "
              f"hold-last-action {np.mean(hold):.3f} rad")
        print(f"ratio {Path(ck).name}: model error / hold-last-action error = {np.mean(errs) / np.mean(hold):.2f} "
              "(< 1: better than standing still)")


if __name__ == "__main__":
    main()
