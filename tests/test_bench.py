"""The measures of bench/ that docs/results.md quotes, checked on real demonstrations (the session's `collected`)."""
from __future__ import annotations

import sys

import numpy as np

from pipeline.bag import BagReader, find_bags

from conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))

import choice  # noqa: E402  (bench/choice.py)
import hold_drift  # noqa: E402
import reach  # noqa: E402


def _bag(collected, task):
    return next(b for b in find_bags(collected / "bags") if BagReader(b).metadata["task"] == task)


def test_choice_finds_the_demonstrations_pick(collected):
    bag = _bag(collected, "observe_and_pick_up")
    meta = BagReader(bag).metadata
    got = choice.attempt(bag)
    assert got["target"] == meta["variant"]["target_slot"] and got["choice"] == got["target"]
    assert not got["moved_early"]
    # the expert waits at its ready pose until the decision, then comes down after it
    assert meta["decision_step"] <= got["left_step"] < got["down_step"] < meta["n_steps"]
    p, act = reach.poses(bag, ("eef", f"cand{got['choice']}"))
    closed = int(np.flatnonzero(act[:, 7] > 0)[0])  # the expert closes its gripper on the block it came down at
    assert np.linalg.norm(p["eef"][closed, :2] - p[f"cand{got['choice']}"][closed, :2]) < choice.NEAR
    assert choice.attempt(_bag(collected, "put_back_block")) is None  # other tasks' bags are skipped


def test_hold_drift_of_a_demonstration_and_of_a_motion(collected):
    """The expert holds still while the target is shown (0 cm); after the cue it sets off (the distance grows)."""
    bag = _bag(collected, "observe_and_pick_up")
    assert max(hold_drift.drift(bag, hold_drift.STEPS)) < 0.01
    left = choice.attempt(bag)["left_step"]
    far = hold_drift.drift(bag, (left - 40, left + 10))
    assert far[1] > far[0] + 100 * choice.LEFT / 2


def test_reach_measures_a_demonstration(collected):
    """bench/reach.py on a put_back_block demonstration: the hand reaches the block and the block is lifted."""
    eef, block, act = reach.trace(_bag(collected, "put_back_block"), "block")
    assert eef.shape == block.shape and eef.shape[1] == 3 and act.shape[1] == 8
    m = reach.measures(eef, block, act)
    assert m["min_dist"] < 0.04 and m["lift"] >= 0.05 and m["close_step"] > 0
