"""Which candidate a rollout's hand goes for on observe_and_pick_up, against the one shown (docs/results.md).

    python diagnostics/choice.py data/eval/suite-6000/bags/dimwam data/observe_and_pick_up/bags [--first 50]

`dimwam replay`'s choice is the colour of the first candidate *lifted*, so a rollout that goes for the right
block and then misses the grasp has no choice at all. This measures the attempt instead: the first step after
the cue is hidden at which the hand comes down to grasp height (below APPROACH_Z above the table) within
NEAR (x, y) of a candidate; that candidate is the attempted choice, right when it is the one of the shown
colour (the episode's `variant.target_slot`; chance 1/3). Printed, as a markdown table row per directory
(rollouts, or demonstrations from `dimwam collect` as the reference): how many rollouts attempted, how many of
those were right, when the hand first left its waiting pose and when it came down (control steps; the
demonstrations wait at a ready pose until the cue has left the model's window), and how many moved while the cue
was shown (an RMBench failure).
"""
from __future__ import annotations

import argparse
from itertools import islice
from pathlib import Path

import numpy as np

from reach import poses

APPROACH_Z = 0.06  # m above the table top: the hand is down at a candidate (blocks are 4 cm tall)
NEAR = 0.05  # m in (x, y) from a candidate's centre (the slots are 15 cm apart)
LEFT = 0.03  # m from the waiting pose: the hand has set off


def attempt(bag: Path) -> dict | None:
    """The attempt of one observe_and_pick_up bag; None for a bag of another task (a replay OUT holds several)."""
    from pipeline.bag import BagReader
    from pipeline.tasks.base import TABLE_TOP_Z
    from pipeline.tasks.observe_and_pick_up import CUE_STEPS, SLOTS, STILL_TOL

    meta = BagReader(bag).metadata
    if meta.get("task") != "observe_and_pick_up":
        return None
    frames = tuple(f"cand{i}" for i in range(len(SLOTS)))
    p, _ = poses(bag, ("eef",) + frames)
    eef = p["eef"]
    cands = np.stack([p[f][0, :2] for f in frames])  # resting (x, y) of each candidate
    out = {"target": meta["variant"]["target_slot"], "choice": None, "down_step": -1, "left_step": -1,
           "moved_early": bool(np.linalg.norm(eef[:CUE_STEPS] - eef[0], axis=1).max() > STILL_TOL)}
    wait = min(len(eef) - 1, CUE_STEPS + 40)  # by then the demonstrations are at their waiting pose
    away = np.flatnonzero(np.linalg.norm(eef[wait:] - eef[wait], axis=1) > LEFT)
    if away.size:
        out["left_step"] = int(wait + away[0])
    for t in range(CUE_STEPS, len(eef)):
        d = np.linalg.norm(cands - eef[t, :2], axis=1)
        if eef[t, 2] < TABLE_TOP_Z + APPROACH_Z and d.min() < NEAR:
            out["choice"], out["down_step"] = int(d.argmin()), t
            break
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="directories holding observe_and_pick_up bags")
    ap.add_argument("--first", type=int, default=50, help="bags per directory, in name order")
    args = ap.parse_args()
    from pipeline.bag import find_bags

    print("| bags | came down at a candidate | the shown one (of attempts; chance 0.33) | left the waiting pose, "
          "median step | came down, median step | moved while the target was shown |")
    print("|---|---|---|---|---|---|")
    for root in args.dirs:
        rows = list(islice((r for r in map(attempt, sorted(find_bags(root))) if r is not None), args.first))
        if not rows:
            print(f"| {root} | no observe_and_pick_up bags | | | | |")
            continue
        tried = [r for r in rows if r["choice"] is not None]
        right = sum(r["choice"] == r["target"] for r in tried)
        left = [r["left_step"] for r in rows if r["left_step"] >= 0]
        down = [r["down_step"] for r in tried]
        med = lambda v: f"{np.median(v):.0f}" if v else "—"  # noqa: E731
        print(f"| {root} | {len(tried)}/{len(rows)} | {right} ({right / max(1, len(tried)):.2f}) | {med(left)} "
              f"({len(left)} left) | {med(down)} | {sum(r['moved_early'] for r in rows)}/{len(rows)} |")


if __name__ == "__main__":
    main()
