"""Does a checkpoint's choice at the memory decision follow the evidence it saw long before?

    python diagnostics/evidence_swap.py data/suite/observe_and_pick_up CKPT [more ckpts] [--pairs 12]

For pairs of demonstrations (A, B) whose memory variable differs (observe_and_pick_up: the colour shown on the
display; where the tasks record it, B also has A's layout, e.g. the same candidate order), the streaming policy is
run teacher-forced on A twice: as recorded, and with B's latent frames in place of A's **only inside the evidence
interval** (the frames observed before a control step of `info["evidence"]`); every later frame and the whole
action history stay A's. At the decision (A's `decision_step`; --after N: and the next N segments), printed per
checkpoint, as fractions of the distance between A's and B's demonstrated chunks at their own decisions (mean
absolute joint difference, rad):
- moved: how far the swapped evidence moves the predicted chunk (0: the evidence is not used at the decision; a
  model without memory, whose window no longer holds the evidence frames, must give exactly 0);
- follows: in how many pairs the swapped prediction lies closer to B's demonstrated chunk than to A's, and the
  recorded one closer to A's (a model that reads the evidence has both near all pairs; at chance, half). Only
  over the pairs in which B has A's layout: where the layouts differ (the other tasks, whose memory variable is
  the layout), the arm's position alone separates the chunks, so the count is not printed.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np


def _variant(info: dict) -> dict:
    return dict(info.get("variant", {}))


def same_layout(a: dict, b: dict) -> bool:
    va = _variant(a)
    return "slot_colours" in va and _variant(b).get("slot_colours") == va["slot_colours"]


def pairs_of(infos: list[dict], n: int) -> list[tuple[int, int]]:
    """(A, B) index pairs with different memory values, each index used once; B shares A's layout where the
    variant records one that is not the memory variable (`slot_colours`), else any B with another value."""
    used, pairs = set(), []
    for i, a in enumerate(infos):
        if i in used:
            continue
        cands = [j for j, b in enumerate(infos) if j != i and j not in used and b.get("value") != a.get("value")]
        same = [j for j in cands if same_layout(a, infos[j])]
        pick = (same or cands)[:1]
        if pick:
            pairs.append((i, pick[0]))
            used |= {i, pick[0]}
        if len(pairs) == n:
            break
    return pairs


def main():
    from pipeline.dataset import open_stores
    from pipeline.teacher_forced import checkpoints_on, decisions, parser, predict_args

    ap = parser(episodes=120, segments=0, segments_help="unused: the decision and --after segments are predicted")
    ap.add_argument("--pairs", type=int, default=12, help="pairs, taken in order from the first --episodes")
    ap.add_argument("--after", type=int, default=0, help="also predict at this many segments after the decision's "
                    "(their frames are A's, and show where A's arm went: only the decision's own chunk is clean)")
    args = ap.parse_args()
    info_of = {i["seed"]: i for st in open_stores([args.data]) for i in st.infos()}

    for ck, model, step, eps in checkpoints_on(args.data, args.ckpts, args.episodes):
        J = model.cfg.backbone.actions_per_segment
        infos = [info_of[e.seed] for e in eps]
        pairs = pairs_of(infos, args.pairs)
        moved, gaps, follows, right, compared = [], [], 0, 0, 0
        for i, j in pairs:
            a, b, ia, ib = eps[i], eps[j], infos[i], infos[j]
            d_a, d_b = ia["decision_step"] // J, ib["decision_step"] // J
            ev = -(-int(ia["evidence"][1]) // J)  # frames k observed before a control step < evidence end
            n = min(d_a + args.after + 1, a.latents.shape[0] - 1)
            swapped = a.latents.clone()
            swapped[:ev] = b.latents[:ev]

            def run(lat):
                ep = replace(a, latents=lat[:n + 1])
                return {k: act[0].numpy()[:, :7] for k, _, act in decisions(model, ep, n, start=d_a, **predict_args(args))}

            orig, swap = run(a.latents), run(swapped)
            for k in orig:
                H = orig[k].shape[0]
                da = a.actions[k * J:k * J + H, :7].numpy()
                kb = d_b + (k - d_a)
                db = b.actions[kb * J:kb * J + H, :7].numpy()
                m = min(len(da), len(db))
                if m == 0:
                    continue
                gap = np.abs(da[:m] - db[:m]).mean()
                gaps.append(gap)
                moved.append(np.abs(swap[k][:m] - orig[k][:m]).mean())
                if not same_layout(ia, ib):
                    continue
                compared += 1
                follows += np.abs(swap[k][:m] - db[:m]).mean() < np.abs(swap[k][:m] - da[:m]).mean()
                right += np.abs(orig[k][:m] - da[:m]).mean() < np.abs(orig[k][:m] - db[:m]).mean()
        g = float(np.mean(gaps))
        print(f"{ck} (step {step}): {len(pairs)} pairs x {args.after + 1} decisions; the demonstrations' chunks differ "
              f"by {g:.3f} rad per joint")
        closer = (f"; recorded closer to A's in {right}/{compared}, swapped closer to B's in {follows}/{compared} "
                  f"(the decisions of the pairs with one layout)" if compared else
                  " (no pair shares a layout: which chunk is closer is not compared)")
        print(f"  moved {np.mean(moved) / g:.2f} of that by the swapped evidence{closer}", flush=True)


if __name__ == "__main__":
    main()
