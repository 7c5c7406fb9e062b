"""Teacher-forced action error of checkpoints per segment, averaged over demonstrations (docs/results.md).

    python diagnostics/segment_errors.py data/observe_and_pick_up data/ckpt/s6000/observe_and_pick_up/{lingbot-va,dimwam} \
        [--episodes 3] [--segments 40]

The streaming policy observes each demonstration's real frames and executed actions one segment at a time
(pipeline/teacher_forced.py) and predicts the next chunk; printed per checkpoint is the largest joint error (rad) of
that chunk against the demonstration's, per segment 1..segments-1, averaged over the episodes. It tells where
along an episode a model departs from the demonstrations (e.g. during a hold) without closed-loop drift.
"""
from __future__ import annotations

import numpy as np


def main():
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    args = parser(episodes=3, segments=40).parse_args()
    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        J = model.cfg.backbone.actions_per_segment
        rows = []
        for ep in eps:
            rows.append([np.abs(act[0].numpy()[:, :7] - ep.actions[k * J:(k + 1) * J].numpy()[:, :7]).max()
                         for k, _, act in decisions(model, ep, args.segments, **predict_args(args))])
        n = min(map(len, rows))
        err = np.mean([r[:n] for r in rows], axis=0)
        print(f"{ck} (step {step}), mean of {len(rows)} episodes, max joint error (rad) per segment 1..{n - 1}:")
        print("  " + " ".join(f"{k}:{e:.2f}" for k, e in enumerate(err) if k >= 1))


if __name__ == "__main__":
    main()
