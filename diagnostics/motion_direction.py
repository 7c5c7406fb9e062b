"""Does a checkpoint move towards *this* episode's object, or like the average demonstration?

    python diagnostics/motion_direction.py data/pbb data/ckpt/pbb-policy/lingbot-va [more ckpts] [--episodes 12]

Teacher-forced on the first --segments decisions of each demonstration (the reach of put_back_block), the
policy's predicted motion (last action of its chunk minus the latest executed action; at decision 0, the chunk's
last action) and the demonstration's own are taken; from both, their mean over the episodes at that decision is
subtracted, leaving the episode-specific part (which mat the hand is going to). Printed per decision: the mean
cosine between the predicted and the demonstrated episode-specific motion. 1: it steers like the
demonstration; 0: its motion carries nothing of the episode beyond the average (the baseline; by construction).
Decision 0 sees only the first frame: there the cameras alone decide.
"""
from __future__ import annotations

import numpy as np


def main():
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    args = parser(episodes=12, segments=10).parse_args()

    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        J = model.cfg.backbone.actions_per_segment
        pred, true = {}, {}
        for e in eps:
            for k, _, a in decisions(model, e, args.segments, **predict_args(args)):
                last = e.actions[k * J - 1, :7].numpy() if k else np.zeros(7, dtype=np.float32)
                pred.setdefault(k, []).append(a[0].numpy()[-1, :7] - last)
                true.setdefault(k, []).append(e.actions[(k + 1) * J - 1, :7].numpy() - last)
        cos = []
        for k in sorted(pred):
            p, t = np.array(pred[k]), np.array(true[k])
            p, t = p - p.mean(0), t - t.mean(0)
            cos.append(np.mean([(x @ y) / (np.linalg.norm(x) * np.linalg.norm(y) + 1e-9) for x, y in zip(p, t)]))
        print(f"{ck} (step {step}), {len(eps)} episodes: episode-specific motion cosine per decision "
              + " ".join(f"{c:.2f}" for c in cos))
        print(f"ratio {ck}: decision 0 (first frame only) {cos[0]:.2f}, mean of decisions 0-{len(cos) - 1} "
              f"{np.mean(cos):.2f} (0: the average demonstration's motion)")


if __name__ == "__main__":
    main()
