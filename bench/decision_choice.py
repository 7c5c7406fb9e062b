"""The memory choice alone: at a demonstration's decision, which option does a checkpoint steer to? (issue 7)

    python bench/decision_choice.py data/rearrange_blocks data/rb-heldout \
        data/ckpt/s6000/rearrange_blocks/{lingbot-va,dimwam} [--episodes 40] [--segments 6]

`dimwam replay`'s choice accuracy counts only the rollouts whose motor skill reached the decision, and those
rollouts have drifted from the demonstrations by then. This measures the decision without either: each
demonstration of HELDOUT (collected from seeds no checkpoint trained on) is streamed teacher-forced
(bench/teacher_forced.py) through its real frames and executed actions up to its decision (the episode's
`decision_step`, when the expert sets off for the option its memory variable names; the task's evidence has left
the model's window by then, `dimwam audit`), and at that decision and the next --segments - 1 the policy's
predicted motion is taken (per decision, the last action of its chunk minus the latest executed action, 7
joints). The predicted choice is the value of the memory variable whose mean demonstrated motion over those
decisions, in the REF demonstrations (the training set, so the scored episodes never shape the reference), is
the nearest to it. Printed, a markdown row per checkpoint: episodes, right, accuracy with its 95% Wilson
interval, and chance (here: the share of HELDOUT's commonest value, what a model that always steers the same way
scores); the first row classifies HELDOUT's own demonstrated motion the same way (the ceiling: how
well the reference separates the options at all). A model without memory cannot know the answer here; one whose
memory holds it steers to the right option more often than chance.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def demonstrations(data: str, n: int | None, frame_subsample: int):
    """[(Episode, its info)] of the successful demonstrations of data (the first n), at the given frame stride."""
    from pipeline.dataset import load_episodes, open_stores

    stores = open_stores([data])
    eps = load_episodes(stores, frame_subsample=lambda tmc: frame_subsample)
    infos = {int(i["seed"]): i for s in stores for i in s.infos() if i["success"]}
    pairs = [(e, infos[e.seed]) for e in eps]
    missing = [i["seed"] for _, i in pairs if i.get("decision_step") is None or i.get("value") is None]
    if missing:
        raise SystemExit(f"{data}: episodes without a decision_step or memory value (seeds {missing[:3]}...): "
                         "this task has no single discrete decision to score")
    return pairs[:n]


def decision_motion(actions: np.ndarray, decision_step: int, J: int, S: int, ends: dict | None = None) -> np.ndarray:
    """The motion of the S chunks from the decision on, concatenated (S x 7): per chunk k, its last action (the
    demonstration's own, or ends[k] (A,), a policy's prediction) minus the action executed before the chunk."""
    d = decision_step // J
    out = []
    for k in range(d, d + S):
        end = actions[(k + 1) * J - 1] if ends is None else ends[k]
        out.append(end[:7] - (actions[k * J - 1, :7] if k else np.zeros(7, dtype=np.float32)))
    return np.concatenate(out)


def centres(pairs, J: int, S: int) -> dict:
    """Per value of the memory variable, the mean demonstrated decision motion of the (Episode, info) pairs."""
    by_value = {}
    for e, i in pairs:
        by_value.setdefault(int(i["value"]), []).append(decision_motion(e.actions.numpy(), int(i["decision_step"]), J, S))
    return {v: np.mean(m, 0) for v, m in sorted(by_value.items())}


def nearest(x, centres: dict) -> int:
    """The memory value whose reference motion is the nearest to x."""
    return min(centres, key=lambda v: float(np.linalg.norm(x - centres[v])))


def main():
    import torch

    from pipeline.results import wilson
    from pipeline.training import load_model
    from teacher_forced import decisions

    ap = argparse.ArgumentParser()
    ap.add_argument("ref", help="reference demonstrations (the checkpoints' training set)")
    ap.add_argument("heldout", help="demonstrations to score, from seeds the checkpoints did not train on")
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--episodes", type=int, default=None, help="score the first N of HELDOUT (default: all)")
    ap.add_argument("--segments", type=int, default=6, help="decisions from the decision step on")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="as `dimwam replay --noise-scale`")
    args = ap.parse_args()
    torch.set_num_threads(1)
    S = args.segments

    rows, loaded = [], {}
    for ck in args.ckpts:
        model, _, run, step = load_model(Path(ck))
        n = run.frame_subsample[next(iter(run.frame_subsample))]
        J = model.cfg.backbone.actions_per_segment
        if (n, J) not in loaded:
            ref = demonstrations(args.ref, None, n)
            held = demonstrations(args.heldout, args.episodes, n)
            overlap = {e.seed for e, _ in ref} & {e.seed for e, _ in held}
            if overlap:
                raise SystemExit(f"{args.heldout} shares seeds {sorted(overlap)[:3]} with {args.ref}: collect the "
                                 "held-out demonstrations from other seeds (`dimwam collect --seed`)")
            c = centres(ref, J, S)
            counts = [sum(int(i["value"]) == v for _, i in held) for v in c]
            chance = 100.0 * max(counts) / len(held)  # what always answering the commonest value scores
            right = sum(nearest(decision_motion(e.actions.numpy(), int(i["decision_step"]), J, S), c) == int(i["value"])
                        for e, i in held)
            rows.append(("demonstrations (ceiling)", "-", len(held), right, chance))
            loaded[(n, J)] = held, c, chance
        held, c, chance = loaded[(n, J)]
        right = 0
        for e, i in held:
            d = int(i["decision_step"]) // J
            ends = {k: a[0, -1].numpy() for k, _, a in decisions(model, e, d + S, start=d, noise_scale=args.noise_scale)}
            if len(ends) < S:
                raise SystemExit(f"seed {e.seed}: the episode ends {S - len(ends)} segments after its decision; "
                                 "lower --segments")
            x = decision_motion(e.actions.numpy(), int(i["decision_step"]), J, S, ends)
            right += nearest(x, c) == int(i["value"])
        rows.append((ck, step, len(held), right, chance))

    print("| Source | Step | Episodes | Right | Accuracy % [95% CI] | Chance % |")
    print("|---|---|---|---|---|---|")
    for src, step, n, k, chance in rows:
        lo, hi = wilson(k, n)
        print(f"| {src} | {step} | {n} | {k} | {100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {chance:.1f} |")


if __name__ == "__main__":
    main()
