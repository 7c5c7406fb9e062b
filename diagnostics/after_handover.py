"""What a policy does first after the handover, on a task with buttons and blocks (docs/results.md, issue 23).

    python diagnostics/after_handover.py data/eval/motor-sb-ho-dimwam/bags/dimwam@handover-decision [DIR...]

`dimwam replay --handover` scores the choice by the task's verdict, so on swap_blocks a rollout that went for the
button and came down too shallow to register a press counts as wrong, like one that moved a block again. This
reads each handover bag's /tf from the handover step (its /task/event) on and says which came first:

- button: the hand over a button's cap (x, y within its press radius, as the task's press detector) and lower
  than RELEASE_HEIGHT above it;
- block: a block moved more than MOVED (x, y, z) from where it stood at the handover.

Per rollout also whether a press registered after the handover, and the hand's lowest height over a button
against the press threshold (cap top + PRESS_DEPTH): a positive margin is a press that stopped short. Printed: a
markdown row per directory, with the counts of session 23's table, then the margins of the presses that stopped
short. Buttons are read from the task env reset to the bag's seed; bags of tasks without a button are skipped.
"""
from __future__ import annotations

import argparse
from itertools import islice
from pathlib import Path

import numpy as np

from reach import poses

MOVED = 0.02  # m: a block displaced this far since the handover was moved


def buttons(env, seed: int) -> dict[str, tuple[np.ndarray, float]]:
    """{button: (cap-top centre xyz, press radius)} of a task env reset to `seed` (a variant may move them)."""
    env.reset_episode(seed)
    return {n: env.button_zone(n) for n in env.fixtures if n.startswith("button")}


def first_move(bag: Path, envs: dict) -> dict | None:
    """The first act after the handover of one bag; None when the bag has no handover or its task no button.
    `envs` caches one task env per task (the caller closes them)."""
    from pipeline.bag import BagReader
    from pipeline.tasks import make_task

    meta = BagReader(bag).metadata
    steps = [t for t, e in meta.get("events", []) if e == "handover"]
    if not steps:
        return None
    if meta["task"] not in envs:
        envs[meta["task"]] = make_task(meta["task"])
    env = envs[meta["task"]]
    zones = buttons(env, meta["seed"])
    return first_act(bag, steps[0], zones, tuple(env.blocks), meta) if zones else None


def first_act(bag: Path, h: int, zones: dict, blocks: tuple[str, ...], meta: dict | None = None) -> dict:
    """From control step `h` of a bag on: {first: button | block | neither, pressed, margin (m), seed}. `blocks`:
    the task's blocks (their /tf child frames, `env.blocks`); `meta`: the bag's metadata, if already read."""
    from pipeline.bag import BagReader
    from pipeline.tasks.base import PRESS_DEPTH, RELEASE_HEIGHT

    meta = BagReader(bag).metadata if meta is None else meta
    p, _ = poses(bag, ("eef",) + blocks)
    eef = p["eef"][h:]
    moved = np.full(len(eef), False)
    for b in blocks:
        moved |= np.linalg.norm(p[b][h:] - p[b][h], axis=1) > MOVED
    over, lowest = np.full(len(eef), False), np.inf
    for centre, radius in zones.values():
        inside = np.linalg.norm(eef[:, :2] - centre[:2], axis=1) < radius
        over |= inside & (eef[:, 2] < centre[2] + RELEASE_HEIGHT)
        if inside.any():
            lowest = min(lowest, float((eef[inside, 2] - (centre[2] + PRESS_DEPTH)).min()))
    at_button = int(np.argmax(over)) if over.any() else None
    at_block = int(np.argmax(moved)) if moved.any() else None
    first = ("neither" if at_button is None and at_block is None else
             "button" if at_block is None or (at_button is not None and at_button < at_block) else "block")
    pressed = any(e.startswith("press:") and t >= h for t, e in meta["events"])
    return {"first": first, "pressed": pressed, "margin": lowest, "seed": meta["seed"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="directories holding handover bags (`dimwam replay "
                                                       "--handover ... --out OUT`: OUT/bags/MODEL@handover-POINT)")
    ap.add_argument("--first", type=int, default=50, help="bags per directory, in name order")
    args = ap.parse_args()
    from pipeline.bag import find_bags

    envs: dict = {}
    print("| bags | n | button first, pressed | button first, no press | block first (pressed later) | neither |")
    print("|---|---|---|---|---|---|")
    short = {}
    for root in args.dirs:
        rows = list(islice((r for r in (first_move(b, envs) for b in sorted(find_bags(root))) if r is not None),
                           args.first))
        count = lambda first, pressed=None: sum(r["first"] == first and (pressed is None or r["pressed"] == pressed)  # noqa: E731
                                                for r in rows)
        print(f"| {root} | {len(rows)} | {count('button', True)} | {count('button', False)} | {count('block')} "
              f"({count('block', True)}) | {count('neither')} |")
        short[root] = sorted(r["margin"] for r in rows if not r["pressed"] and np.isfinite(r["margin"]))
    for env in envs.values():
        env.close()
    for root, m in short.items():
        if m:
            print(f"{root}: {len(m)} came over a button and registered no press; lowest hand height above the press "
                  f"threshold {1000 * m[0]:.1f} to {1000 * m[-1]:.1f} mm")


if __name__ == "__main__":
    main()
