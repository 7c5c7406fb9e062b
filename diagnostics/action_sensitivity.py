"""Which input do a checkpoint's actions follow: the camera frames or the executed-action history?

    python diagnostics/action_sensitivity.py data/pbb data/ckpt/put_back_block/dimwam [more ckpts] [--pairs 4]

For pairs of demonstrations (A, B) whose memory variable differs (put_back_block: the block starts on another
mat, so the reach goes elsewhere), the streaming policy is run teacher-forced on A's first --segments segments
three times: as recorded; with B's latent frames in place of A's (A's action history kept); and with B's action
history in place of A's (A's frames kept). Printed per checkpoint, as fractions of the distance between A's and
B's own action chunks (mean absolute joint difference, rad):
- frames: how far swapping the frames moves the predicted chunk (1: as far as the demonstrations differ);
- history: how far swapping the action history moves it.
A policy that reaches for what it sees has a frames fraction near 1 in the reach; one that only continues its
own motion (the "copycat" failure of behaviour cloning with action history) has frames near 0 and history near 1.
The same numbers for a model that ignores both are 0, 0. Because swapping the frames keeps A's arm position, the
frames' effect is also printed against the gap between the demonstrations' motions (each chunk minus the latest
executed action): a policy that steers by the cameras moves its actions about that much.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np


def main():
    from pipeline.dataset import open_stores
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    ap = parser(episodes=24, segments=12, segments_help="first segments: the reach of put_back_block")
    ap.add_argument("--pairs", type=int, default=4, help="pairs, taken in order from the first --episodes")
    args = ap.parse_args()

    value_of = {i["seed"]: i.get("value") for st in open_stores([args.data]) for i in st.infos()}

    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        J = model.cfg.backbone.actions_per_segment
        values = [value_of[e.seed] for e in eps]
        pairs, used = [], set()
        for i in range(len(eps)):
            for j in range(i + 1, len(eps)):
                if i not in used and j not in used and values[i] != values[j]:
                    pairs.append((i, j))
                    used |= {i, j}
                    break
        pairs = pairs[:args.pairs]
        moved = {"frames": [], "history": []}
        demo_gap, motion_gap = [], []
        for i, j in pairs:
            a, b = eps[i], eps[j]
            n = min(args.segments, a.latents.shape[0] - 1, b.latents.shape[0] - 1)

            def run(lat_src, act_src):
                mixed = replace(a, latents=lat_src.latents[:n + 1], actions=act_src.actions)
                return [act[0].numpy()[:, :7] for _, _, act in decisions(model, mixed, n, **predict_args(args))]

            base, fr, hi = run(a, a), run(b, a), run(a, b)
            for k in range(n):
                gap = np.abs(a.actions[k * J:(k + 1) * J, :7].numpy() - b.actions[k * J:(k + 1) * J, :7].numpy()).mean()
                demo_gap.append(gap)
                if k > 0:  # motion: the chunk relative to the latest executed action
                    da = a.actions[k * J:(k + 1) * J, :7].numpy() - a.actions[k * J - 1, :7].numpy()
                    db = b.actions[k * J:(k + 1) * J, :7].numpy() - b.actions[k * J - 1, :7].numpy()
                    motion_gap.append(np.abs(da - db).mean())
                moved["frames"].append(np.abs(fr[k] - base[k]).mean())
                moved["history"].append(np.abs(hi[k] - base[k]).mean())
        g = np.mean(demo_gap)
        print(f"{ck} (step {step}): {len(pairs)} pairs x {args.segments} segments; demonstrations differ by "
              f"{g:.3f} rad per joint")
        how = " without action history" if args.no_action_history else ""
        print(f"ratio {Path(ck).name}{how}: swapped frames move the actions {np.mean(moved['frames']) / g:.2f}, "
              f"swapped action history {np.mean(moved['history']) / g:.2f} (fractions of the demonstrations' gap)",
              flush=True)
        print(f"  the demonstrations' motions (chunk minus latest action) differ by {np.mean(motion_gap):.3f} rad; "
              f"swapped frames move the actions {np.mean(moved['frames']) / np.mean(motion_gap):.2f} of that")


if __name__ == "__main__":
    main()
