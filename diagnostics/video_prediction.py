"""How well checkpoints imagine the next frame, against copying the last real one (docs/results.md).

    python diagnostics/video_prediction.py data/pbb data/ckpt/put_back_block/lingbot-va [more ckpts] [--episodes 2]

For each checkpoint, the streaming policy observes a training episode's real latent frames and executed actions
one segment at a time (as in closed loop, never off the demonstration) and imagines the next frame with its
default Euler steps (`StreamingPolicy.predict`); the error is the mean squared error of that latent frame against
the real next one. Two baselines from the same frames: "copy-last" (the next frame equals the current one) and
"episode mean" (the episode's mean latent, what a model that ignores the observation can at best do). In
LingBot-VA's scheme the noisy actions read the imagined frame, so a model whose frame is worse than copy-last
acts on a picture of the wrong scene. Ratio < 1: better than copying the last frame. A sample is scored, not
a mean: even a perfect model pays the spread of the next frame twice (sample and truth), so read a ratio a little
above 1 as "not clearly worse" and a ratio near episode-mean / copy-last as "ignores what it sees".
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def main():
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    args = parser(episodes=2, segments=40, segments_help="decisions per episode, from its first frame").parse_args()

    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        pred, copy, mean = [], [], []
        for e in eps:
            avg = e.latents.mean(0)
            for k, lat, _ in decisions(model, e, args.segments, **predict_args(args)):
                true = e.latents[k + 1]
                pred.append(((lat[0] - true) ** 2).mean().item())
                copy.append(((e.latents[k] - true) ** 2).mean().item())
                mean.append(((avg - true) ** 2).mean().item())
        print(f"{ck} (step {step}): next-frame latent MSE {np.mean(pred):.3f}; copy-last {np.mean(copy):.3f}; "
              f"episode mean {np.mean(mean):.3f} ({len(pred)} frames of {len(eps)} episodes)")
        print(f"ratio {Path(ck).name}: imagined / copy-last MSE = {np.mean(pred) / np.mean(copy):.2f} "
              "(< 1: better than copying the last frame)")


if __name__ == "__main__":
    main()
