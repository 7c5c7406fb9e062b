"""How close closed-loop rollouts get to the first object, against the demonstrations (docs/results.md).

    python diagnostics/reach.py data/eval/suite/bags/dimwam data/pbb/bags [--first 10] [--object block] [--paths data/pbb/bags]

For every bag under each directory (rollouts from `dimwam replay`, or demonstrations from `dimwam collect`) it
reads /tf and /action and prints, per rollout: the smallest end-effector-to-object distance and when it
happened, the step the gripper was first commanded closed (action[7] > 0), how far the object was ever lifted,
the mean end-effector speed (m/step) over the first 40 steps, whether the hand has moved towards the object's
side of the table (y: the four put_back_block mats are two on each side) by step 40, and the mean largest joint-target change per
step (rad) over the same steps: how fast the commanded targets move, forwards or back and forth, against
how fast the hand actually travels. Then the means per directory. A policy that reaches and grasps like the demonstrations has a
smallest distance near 0 and a close step near theirs.

With --paths DEMOS (put_back_block): the demonstrations' mean hand path (x, y) per start mat is taken from the
bags under DEMOS, and each rollout's hand, at steps 4, 8, ..., 32, is assigned to the nearest of the four
paths; printed is the fraction of rollouts on the path of their own block's mat at each step (chance 1/4). It
tells a policy that picks the mat and then misses the grasp from one that heads for the wrong mat.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def poses(bag: Path, frames: tuple[str, ...]):
    """Positions (T, 3) per /tf child frame in `frames`, at the steps where all of them are known, and the
    actions (T', 8) from /action."""
    from pipeline.bag import BagReader, decode_array

    pos, act = {f: [] for f in frames}, []
    for topic, _, msg in BagReader(bag).messages(["/tf", "/action"]):
        if topic == "/action":
            act.append(decode_array(msg)[0])
            continue
        got = {tr.child_frame_id: tr.transform.translation for tr in msg.transforms}
        if all(f in got for f in frames):
            for f in frames:
                pos[f].append([got[f].x, got[f].y, got[f].z])
    return {f: np.array(v) for f, v in pos.items()}, np.array(act)


def trace(bag: Path, obj: str):
    p, act = poses(bag, ("eef", obj))
    return p["eef"], p[obj], act


def measures(eef, target, act) -> dict:
    n = min(len(eef), len(target))
    d = np.linalg.norm(eef[:n] - target[:n], axis=1)
    closed = np.flatnonzero(act[:, 7] > 0)
    k = min(40, n - 1)
    return {"min_dist": float(d.min()), "at_step": int(d.argmin()),
            "side": bool(np.sign(eef[k, 1] - eef[0, 1]) == np.sign(target[0, 1] - eef[0, 1])),
            "close_step": int(closed[0]) if closed.size else -1,
            "lift": float(target[:n, 2].max() - target[0, 2]),
            "speed": float(np.linalg.norm(np.diff(eef[:k + 1], axis=0), axis=1).mean()),
            "dq_target": float(np.abs(np.diff(act[:k + 1, :7], axis=0)).max(1).mean())}


PATH_STEPS = (4, 8, 12, 16, 20, 24, 28, 32)


def start_mat(target) -> int:
    from pipeline.tasks.put_back_block import MATS

    return int(np.argmin(np.linalg.norm(np.array(MATS) - target[0, :2], axis=1)))


def mat_paths(demos: Path, obj: str) -> dict[int, np.ndarray]:
    """The demonstrations' mean hand (x, y) at PATH_STEPS, per start mat."""
    from pipeline.bag import find_bags

    by_mat: dict[int, list] = {}
    for bag in sorted(find_bags(demos)):
        eef, target, _ = trace(bag, obj)
        by_mat.setdefault(start_mat(target), []).append(eef[list(PATH_STEPS), :2])
    return {m: np.mean(v, axis=0) for m, v in by_mat.items()}


def on_own_path(eef, target, paths: dict[int, np.ndarray]) -> np.ndarray:
    """Per PATH_STEPS step: is the hand nearest to its own block's mat path?"""
    mats = sorted(paths)
    nearest = [mats[int(np.argmin([np.linalg.norm(eef[s, :2] - paths[m][i]) for m in mats]))]
               for i, s in enumerate(PATH_STEPS)]
    return np.array(nearest) == start_mat(target)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="directories holding bags (directly under them)")
    ap.add_argument("--first", type=int, default=10, help="bags per directory, in name order")
    ap.add_argument("--object", default="block", help="the /tf child frame of the first object to reach")
    ap.add_argument("--paths", type=Path, help="put_back_block demonstrations' bags: report who is on its mat's path")
    args = ap.parse_args()
    paths = mat_paths(args.paths, args.object) if args.paths else None
    from pipeline.bag import find_bags

    cols = ("min_dist", "at_step", "close_step", "lift", "speed", "dq_target")
    print(f"{'bag':<40} " + " ".join(f"{c:>10}" for c in cols))
    for root in args.dirs:
        rows, own = [], []
        for bag in sorted(find_bags(root))[:args.first]:
            eef, target, act = trace(bag, args.object)
            m = measures(eef, target, act)
            rows.append(m)
            if paths:
                own.append(on_own_path(eef, target, paths))
            print(f"{str(bag.relative_to(root))[-40:]:<40} " + " ".join(f"{m[c]:>10.3f}" if isinstance(m[c], float)
                                                                     else f"{m[c]:>10d}" for c in cols))
        if rows:
            mean = {c: np.mean([r[c] for r in rows]) for c in cols}
            print(f"{'mean of ' + str(len(rows)) + ' in ' + str(root):<40} " + " ".join(f"{mean[c]:>10.3f}" for c in cols))
            near = sum(r["min_dist"] < 0.04 for r in rows)
            lifted = sum(r["lift"] >= 0.05 for r in rows)
            side = sum(r["side"] for r in rows)
            print(f"  {root}: hand within 4 cm of the object in {near}/{len(rows)}, object lifted >= 5 cm in "
                  f"{lifted}/{len(rows)}, hand moved to the object's side of the table (y) by step 40 in "
                  f"{side}/{len(rows)} (chance about half)")
            if paths:
                own = np.mean(own, axis=0)
                print(f"  {root}: on its block's mat path (of {len(paths)}) at steps "
                      + " ".join(f"{s}: {f:.2f}" for s, f in zip(PATH_STEPS, own)))
        print()


if __name__ == "__main__":
    main()
