"""The memory choice alone: at a demonstration's decision, which option does a checkpoint steer to? (issue 7)

    python diagnostics/decision_choice.py data/rearrange_blocks data/rb-heldout \
        data/ckpt/s6000/rearrange_blocks/{lingbot-va,dimwam} [--episodes 40] [--segments 1]

`dimwam replay`'s choice accuracy counts only the rollouts whose motor skill reached the decision, and those
rollouts have drifted from the demonstrations by then. This measures the decision without either: each
demonstration of HELDOUT (collected from seeds no checkpoint trained on) is streamed teacher-forced
(pipeline/teacher_forced.py) through its real frames and executed actions up to its decision (the episode's
`decision_step`, when the expert sets off for the option its memory variable names; the task's evidence has left
the model's window by then, `dimwam audit`), and at that decision (and the next --segments - 1) the policy's
predicted motion is taken: per decision, the last action of its chunk minus the latest executed action, 7
joints. Keep --segments at 1 where the expert sets off at once (rearrange_blocks, put_back_block): the frames
after the decision show the demonstration's own arm heading for the answer, which any model can follow.

The reference is the REF demonstrations (the training set, so the scored episodes never shape it): per value of
the memory variable, the mean demonstrated motion at the decision. Two measures, a markdown row per checkpoint:
- the choice: the value whose reference motion is the nearest to the predicted motion; right answers, accuracy
  with its 95% Wilson interval, chance (here: the share of HELDOUT's commonest value, what a model that always
  steers the same way scores) and right answers per value (such a model gets all of one value and none of the
  others);
- AUC: whether the predicted motion carries the value at all, whatever its bias: per pair of values (a, b), the
  probability that an episode of value b projects further along the reference direction c_b - c_a than one of
  value a (0.5: nothing; 1: always), averaged over the pairs, with a 95% bootstrap interval over the episodes;
- shift: how far apart the values' mean predicted motions lie along the same directions, as a fraction of the
  reference's own distance (0: no difference; 1: as far apart as the demonstrations), with the same interval.
  Read the AUC beside it: every episode is predicted with the same noise draws, so where the episodes differ
  only by what lies outside the window, a minute difference in the predictions (information reaching past the
  window through the KV cache; docs/design.md, "Model") ranks them perfectly.
Where two values send the expert the same way at the decision, score them as one answer with --same (repeatable):
press_button's decision (after the first press: confirm on green, or press red again) splits count 1 from
counts 2 and 3, so `--same 2,3` (one answer, named 2).
The first row scores HELDOUT's own demonstrated motion the same way (the ceiling: how well the reference
separates the options at all). A model without memory cannot know the answer at the decision; one whose memory
holds it does better than chance and than AUC 0.5.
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


def merge_values(pairs, same: list[str]):
    """The (Episode, info) pairs with each --same group's values ("2,3") replaced by the group's first value."""
    to = {}
    for group in same:
        vals = [int(v) for v in group.split(",")]
        to.update({v: vals[0] for v in vals})
    return [(e, dict(i, value=to.get(int(i["value"]), int(i["value"])))) for e, i in pairs]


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


def auc(xs: np.ndarray, truth: np.ndarray, centres: dict) -> float:
    """Mean over the pairs of values a < b (both in truth) of P(score of a value-b episode > score of a value-a
    one) + P(tie) / 2, the score being the projection of the motion on centres[b] - centres[a]."""
    out = []
    for a in centres:
        for b in centres:
            if a < b and (truth == a).any() and (truth == b).any():
                s = xs @ (centres[b] - centres[a])
                sb, sa = s[truth == b][:, None], s[truth == a][None, :]
                out.append(float((sb > sa).mean() + 0.5 * (sb == sa).mean()))
    return float(np.mean(out)) if out else float("nan")


def shift(xs: np.ndarray, truth: np.ndarray, centres: dict) -> float:
    """Mean over the pairs of values a < b of how far the value-b episodes' mean motion lies from the value-a
    ones' along centres[b] - centres[a], as a fraction of that distance (1: as far apart as the demonstrations'
    means; 0: no difference). The size of the effect, where `auc` says only whether there is one."""
    out = []
    for a in centres:
        for b in centres:
            if a < b and (truth == a).any() and (truth == b).any():
                u = centres[b] - centres[a]
                s = xs @ u / float(u @ u)
                out.append(float(s[truth == b].mean() - s[truth == a].mean()))
    return float(np.mean(out)) if out else float("nan")


def interval(stat, xs, truth, centres, draws: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% bootstrap interval of stat(xs, truth, centres) (`auc`, `shift`), the episodes resampled within each
    value."""
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(truth == v) for v in np.unique(truth)]
    stats = []
    for _ in range(draws):
        idx = np.concatenate([rng.choice(g, len(g)) for g in groups])
        stats.append(stat(xs[idx], truth[idx], centres))
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def main():
    import torch

    from pipeline.results import wilson
    from pipeline.training import load_model
    from pipeline.teacher_forced import decisions

    ap = argparse.ArgumentParser()
    ap.add_argument("ref", help="reference demonstrations (the checkpoints' training set)")
    ap.add_argument("heldout", help="demonstrations to score, from seeds the checkpoints did not train on")
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--episodes", type=int, default=None, help="score the first N of HELDOUT (default: all)")
    ap.add_argument("--segments", type=int, default=1, help="decisions from the decision step on")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="as `dimwam replay --noise-scale`")
    ap.add_argument("--draws", type=int, default=1, help="a row per checkpoint and noise draw 0..N-1 (each draw the "
                    "same for every episode): whether the choice follows the draw")
    ap.add_argument("--same", action="append", default=[], metavar="A,B",
                    help="values the expert answers alike at the decision, scored as one (e.g. press_button: 2,3)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    S = args.segments

    rows, loaded = [], {}
    for ck in args.ckpts:
        model, _, run, step = load_model(Path(ck))
        n = run.frame_subsample[next(iter(run.frame_subsample))]
        J = model.cfg.backbone.actions_per_segment
        if (n, J) not in loaded:
            ref = merge_values(demonstrations(args.ref, None, n), args.same)
            held = merge_values(demonstrations(args.heldout, args.episodes, n), args.same)
            overlap = {e.seed for e, _ in ref} & {e.seed for e, _ in held}
            if overlap:
                raise SystemExit(f"{args.heldout} shares seeds {sorted(overlap)[:3]} with {args.ref}: collect the "
                                 "held-out demonstrations from other seeds (`dimwam collect --seed`)")
            c = centres(ref, J, S)
            counts = [sum(int(i["value"]) == v for _, i in held) for v in c]
            chance = 100.0 * max(counts) / len(held)  # what always answering the commonest value scores
            xs = [decision_motion(e.actions.numpy(), int(i["decision_step"]), J, S) for e, i in held]
            rows.append(("demonstrations (ceiling)", "-", held, xs, c, chance))
            loaded[(n, J)] = held, c, chance
        held, c, chance = loaded[(n, J)]
        for draw in range(args.draws):
            xs = []
            for e, i in held:
                d = int(i["decision_step"]) // J
                ends = {k: a[0, -1].numpy() for k, _, a in decisions(model, e, d + S, start=d, seed=draw,
                                                                      noise_scale=args.noise_scale)}
                if len(ends) < S:
                    raise SystemExit(f"seed {e.seed}: the episode ends {S - len(ends)} segments after its decision; "
                                     "lower --segments")
                xs.append(decision_motion(e.actions.numpy(), int(i["decision_step"]), J, S, ends))
            rows.append((ck if args.draws == 1 else f"{ck} (draw {draw})", step, held, xs, c, chance))

    print("| Source | Step | Episodes | Right | Accuracy % [95% CI] | Chance % | Right, by value | AUC [95% CI] "
          "| Shift [95% CI] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for src, step, held, xs, c, chance in rows:
        truth = np.array([int(i["value"]) for _, i in held])
        said = np.array([nearest(x, c) for x in xs])
        n, k = len(truth), int((said == truth).sum())
        lo, hi = wilson(k, n)
        by = " · ".join(f"{v}: {int(((said == v) & (truth == v)).sum())}/{int((truth == v).sum())}" for v in np.unique(truth))
        x = np.array(xs)
        a, (alo, ahi) = auc(x, truth, c), interval(auc, x, truth, c)
        sh, (slo, shi) = shift(x, truth, c), interval(shift, x, truth, c)
        print(f"| {src} | {step} | {n} | {k} | {100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {chance:.1f} | {by} "
              f"| {a:.2f} [{alo:.2f}, {ahi:.2f}] | {sh:.3g} [{slo:.3g}, {shi:.3g}] |")


if __name__ == "__main__":
    main()
