"""How far the hand has moved from its start in the first control steps of observe_and_pick_up (docs/results.md).

    python diagnostics/hold_drift.py data/eval/suite-6000/bags/lingbot-va data/eval/suite-6000/bags/dimwam [--first 12]

While the target is shown (the first CUE_STEPS steps) the demonstrations hold still, and the task fails a
rollout that moves more than STILL_TOL. Printed, as a markdown table row per directory: the median and the
largest distance (cm) of the hand from its first pose at steps 4, 8, 12, 16 and the cue's last step; a small
steady offset is an imprecise hold, a growing one a motion.
"""
from __future__ import annotations

import argparse
from itertools import islice
from pathlib import Path

import numpy as np

from reach import poses

STEPS = (4, 8, 12, 16)


def drift(bag: Path, steps: tuple[int, ...]) -> list[float]:
    """Distance (cm) of the hand from its first pose at each of `steps`."""
    eef = poses(bag, ("eef",))[0]["eef"]
    return [100 * float(np.linalg.norm(eef[t] - eef[0])) for t in steps]


def main():
    from pipeline.bag import find_bags
    from pipeline.tasks.observe_and_pick_up import CUE_STEPS, STILL_TOL

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="directories holding observe_and_pick_up bags")
    ap.add_argument("--first", type=int, default=12, help="bags per directory, in name order")
    a = ap.parse_args()
    steps = STEPS + (CUE_STEPS - 1,)
    head = " | ".join(f"step {t}" for t in steps)
    print(f"distance (cm) of the hand from its first pose, median (largest); the task's tolerance while the target "
          f"is shown (steps 0-{CUE_STEPS - 1}): {100 * STILL_TOL:.0f} cm\n")
    print(f"| bags | n | {head} |\n|---|---|" + "---|" * len(steps))
    for d in a.dirs:
        # bags are named <task>_<seed> (pipeline.collect.bag_name): no metadata read to pick the task's
        bags = islice((b for b in sorted(find_bags(d)) if b.name.startswith("observe_and_pick_up_")), a.first)
        r = np.array([drift(b, steps) for b in bags])
        if not len(r):
            raise SystemExit(f"error: no observe_and_pick_up bags in {d}")
        cells = " | ".join(f"{m:.2f} ({x:.2f})" for m, x in zip(np.median(r, 0), r.max(0)))
        print(f"| {d} | {len(r)} | {cells} |")


if __name__ == "__main__":
    main()
