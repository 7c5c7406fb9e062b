"""The measures of diagnostics/ that docs/results.md quotes, checked on real demonstrations (the session's
`collected`), and the ladder table builder (diagnostics/ladder.py) and script (docs/ladder.sh)."""
from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pipeline.bag import BagReader, find_bags

from conftest import ROOT

# diagnostics/ holds scripts (run as `python diagnostics/x.py`), not a package; choice.py and hold_drift.py import
# their sibling reach.py by its module name, as a script does
sys.path.insert(0, str(ROOT / "diagnostics"))

import after_handover  # noqa: E402  (diagnostics/after_handover.py)
import choice  # noqa: E402
import decision_choice  # noqa: E402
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
    """diagnostics/reach.py on a put_back_block demonstration: the hand reaches the block and the block is lifted."""
    eef, block, act = reach.trace(_bag(collected, "put_back_block"), "block")
    assert eef.shape == block.shape and eef.shape[1] == 3 and act.shape[1] == 8
    m = reach.measures(eef, block, act)
    assert m["min_dist"] < 0.04 and m["lift"] >= 0.05 and m["close_step"] > 0


def test_after_handover_reads_the_experts_press_and_its_first_move(collected):
    """diagnostics/after_handover.py on a swap_blocks demonstration: from its decision on, the expert goes to the
    button and presses past the threshold; from step 0 its first act is moving a block. A bag without a handover
    is skipped."""
    from pipeline.tasks import make_task

    bag = _bag(collected, "swap_blocks")
    meta = BagReader(bag).metadata
    env = make_task("swap_blocks")
    try:
        zones = after_handover.buttons(env, meta["seed"])
        assert list(zones) == ["button"]
        at_decision = after_handover.first_act(bag, meta["decision_step"], zones, tuple(env.blocks))
        assert at_decision["first"] == "button" and at_decision["pressed"] and at_decision["margin"] < -0.005
        assert after_handover.first_act(bag, 0, zones, tuple(env.blocks))["first"] == "block"
        assert after_handover.first_move(bag, {"swap_blocks": env}) is None
    finally:
        env.close()


def _decision_episode(value: int, J: int = 4, frames: int = 12, decision: int = 16):
    """(episode, info): the arm holds still until the decision, then joint 0 moves up for value 0, down for 1."""
    a = np.zeros((frames * J, 8), np.float32)
    t = np.arange(decision, frames * J)
    a[t, 0] = (1 if value == 0 else -1) * 0.01 * (t - decision + 1)
    return SimpleNamespace(actions=torch.from_numpy(a), seed=value), {"value": value, "decision_step": decision}


def test_decision_choice_scores_where_a_chunk_heads():
    """diagnostics/decision_choice.py: demonstrations are scored as their own value; a predicted chunk heading the
    other way is scored as the other value; a policy that stays put moves by nothing."""
    J, S = 4, 3
    ref = [_decision_episode(v) for v in (0, 1, 0, 1)]
    c = decision_choice.centres(ref, J, S)
    assert set(c) == {0, 1} and not np.allclose(c[0], c[1])
    for e, i in (_decision_episode(0), _decision_episode(1)):
        assert decision_choice.nearest(decision_choice.decision_motion(e.actions.numpy(), 16, J, S), c) == i["value"]
    e, _ = _decision_episode(1)
    d = 16 // J
    other = _decision_episode(0)[0].actions.numpy()
    heads_up = {k: other[(k + 1) * J - 1] for k in range(d, d + S)}
    assert decision_choice.nearest(decision_choice.decision_motion(e.actions.numpy(), 16, J, S, heads_up), c) == 0
    still = {k: e.actions[k * J - 1].numpy() for k in range(d, d + S)}
    assert np.allclose(decision_choice.decision_motion(e.actions.numpy(), 16, J, S, still), 0)


def test_decision_choice_auc_sees_information_a_biased_choice_hides():
    """A policy biased towards value 1 chooses 1 every time, yet its motion still ranks the episodes by value
    (AUC 1); a policy whose motion does not depend on the value has AUC 0.5; the AUC of reversed motion is 0."""
    c = {0: np.array([-1.0, 0.0]), 1: np.array([1.0, 0.0])}
    truth = np.array([0, 0, 0, 1, 1, 1])
    biased = np.array([[0.2, 0.0]] * 3 + [[0.6, 0.0]] * 3)
    assert [decision_choice.nearest(x, c) for x in biased] == [1] * 6
    assert decision_choice.auc(biased, truth, c) == 1.0
    lo, hi = decision_choice.interval(decision_choice.auc, biased, truth, c, draws=200)
    assert lo == hi == 1.0
    assert decision_choice.auc(np.ones((6, 2)), truth, c) == 0.5
    assert decision_choice.auc(-biased, truth, c) == 0.0


def test_decision_choice_same_scores_values_answered_alike_as_one():
    """--same 2,3: press_button's counts 2 and 3 both press red again at the first decision, so they are one
    answer (named 2); other values, and the episodes, are left as they were."""
    pairs = [(SimpleNamespace(seed=s), {"value": v, "decision_step": 8}) for s, v in enumerate((1, 2, 3, 3))]
    merged = decision_choice.merge_values(pairs, ["2,3"])
    assert [i["value"] for _, i in merged] == [1, 2, 2, 2]
    assert [e.seed for e, _ in merged] == [0, 1, 2, 3] and [i["value"] for _, i in pairs] == [1, 2, 3, 3]
    assert decision_choice.merge_values(pairs, []) == pairs


def test_decision_choice_shift_measures_the_size_that_auc_ignores():
    """Predictions a hair apart rank perfectly (AUC 1) but shift by almost nothing; the demonstrations' own
    centres shift by exactly 1; reversed motion by -1."""
    c = {0: np.array([-1.0, 0.0]), 1: np.array([1.0, 0.0])}
    truth = np.array([0, 0, 1, 1])
    hair = np.array([[0.5, 0.0], [0.5, 0.0], [0.5 + 1e-5, 0.0], [0.5 + 1e-5, 0.0]])
    assert decision_choice.auc(hair, truth, c) == 1.0
    assert decision_choice.shift(hair, truth, c) == pytest.approx(1e-5 / 2)
    exact = np.array([c[0], c[0], c[1], c[1]])
    assert decision_choice.shift(exact, truth, c) == pytest.approx(1.0)
    assert decision_choice.shift(-exact, truth, c) == pytest.approx(-1.0)
    lo, hi = decision_choice.interval(decision_choice.shift, exact, truth, c, draws=100)
    assert lo == pytest.approx(1.0) and hi == pytest.approx(1.0)


def test_ladder_table_counts_stages_per_rung_from_the_ladders_files(tmp_path):
    """diagnostics/ladder.py: stage counts from rollouts.jsonl, the chunk-error ratio and training time from the files
    docs/ladder.sh writes; a replay-only rung (-n0) shows its parent's training; unmeasured rungs are left out."""
    import json

    import ladder  # diagnostics/ladder.py

    rec = dict(tmc="M(1)", success=False, n_stages=3, n_steps=700)
    rows = [dict(rec, model="bc", task="put_back_block", seed=1_000_000 + i, stages_done=s) for i, s in enumerate([2, 2, 1])]
    rows += [dict(rec, model="bc-flow-j4-n0", task="put_back_block", seed=1_000_000, stages_done=0),
             dict(rec, model="bc", task="swap_blocks", seed=1_000_000, stages_done=1, n_stages=4)]
    (tmp_path / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "chunk_error_put_back_block_bc.txt").write_text(
        "ratio bc: model error / hold-last-action error = 0.20 (< 1: better than standing still)\n")
    for rung, minutes in (("bc", 17), ("bc-flow-j4", 16)):
        (tmp_path / f"train_put_back_block_{rung}.json").write_text(json.dumps(
            {"steps": 3000, "train_s": minutes * 60, "command": f"dimwam train {rung}"}))
    lines = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]]
             for ln in ladder.table(tmp_path).splitlines()[2:]}
    assert set(lines) == {"bc", "bc-flow-j4-n0"}
    assert lines["bc"][2:7] == ["3/3", "2/3", "1/1", "0.20", "—"]
    assert "17 min (put_back_block)" in lines["bc"][7] and lines["bc"][8] == "`dimwam train bc`"
    assert lines["bc-flow-j4-n0"][0] == "bc-flow-j4" and lines["bc-flow-j4-n0"][2:4] == ["0/1", "0/1"]
    assert "16 min" in lines["bc-flow-j4-n0"][7]
    # handover rollouts get their own columns and never count in the full-task stage columns
    hand = dict(rec, model="bc", task="put_back_block", handover="decision", handover_step=300, stages_done=3)
    rows += [dict(hand, seed=1_000_000, choice=2, value=2, success=True),
             dict(hand, seed=1_000_001, choice=1, value=3, success=False, stages_done=2)]
    (tmp_path / "rollouts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = ladder.table(tmp_path)
    assert "handover: right mat" in text.splitlines()[0]
    lines = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in text.splitlines()[2:]}
    assert lines["bc"][2:9] == ["3/3", "2/3", "1/1", "0.20", "—", "1/2", "1/2"]
    assert lines["bc-flow-j4-n0"][7:9] == ["—", "—"]


def test_ladder_script_refuses_an_unknown_rung_before_running_anything(tmp_path):
    import subprocess

    proc = subprocess.run(["bash", str(ROOT / "docs" / "ladder.sh"), "put_back_block", "bc", "wam-typo"],
                          capture_output=True, text=True, env={"PATH": "/usr/bin:/bin", "LOGS": str(tmp_path / "logs"),
                                                               "OUT": str(tmp_path / "out")})
    assert proc.returncode == 2 and "unknown rung 'wam-typo'" in proc.stderr
    assert not (tmp_path / "logs").exists() and not (tmp_path / "out").exists()  # nothing trained or written
    proc = subprocess.run(["bash", str(ROOT / "docs" / "ladder.sh")], capture_output=True, text=True)
    assert proc.returncode != 0 and "usage: docs/ladder.sh TASK" in proc.stderr


def test_evidence_swap_pairs_share_the_layout_and_differ_in_the_memory_value():
    """diagnostics/evidence_swap.py: B differs from A in the memory value; where the variant records a layout
    (observe_and_pick_up's candidate order) B has A's; each demonstration is used once."""
    import evidence_swap

    infos = [{"value": 0, "variant": {"slot_colours": [0, 1, 2]}},
             {"value": 1, "variant": {"slot_colours": [2, 1, 0]}},
             {"value": 0, "variant": {"slot_colours": [2, 1, 0]}},
             {"value": 2, "variant": {"slot_colours": [0, 1, 2]}},
             {"value": 1},  # a task without a layout: any other value
             {"value": 1}]
    assert evidence_swap.pairs_of(infos, 10) == [(0, 3), (1, 2)]
    assert evidence_swap.pairs_of([{"value": 0}, {"value": 0}, {"value": 1}], 10) == [(0, 2)]
    assert evidence_swap.pairs_of(infos, 1) == [(0, 3)]


def _trace(meta, steps, time, mass, valid=None):
    from pipeline.analysis import MemoryTrace

    time, mass = np.asarray(time, float), np.asarray(mass, float)
    return MemoryTrace(meta=meta, steps=np.asarray(steps), time=time, mass=mass,
                       valid=np.ones(time.shape, bool) if valid is None else np.asarray(valid), tokens=None)


def test_memory_time_unit_is_the_segment_not_the_decision():
    """With an action horizon the policy decides every E segments: the memory's timestamps stay in segments
    (actions_per_segment control steps), which older bags imply by frame_stride x the task's input-frame stride."""
    z = np.zeros((3, 1, 2))
    t = _trace({"actions_per_segment": 4}, [0, 8, 16], z, z)
    assert (t.J, t.decision_steps) == (4, 8)
    old = _trace({"env_config": {"frame_stride": 4}, "tmc": "M(n)"}, [0, 16, 32], z, z)
    assert (old.J, old.decision_steps) == (8, 16)


def test_memory_evidence_counts_the_evidence_events_at_the_decision():
    """diagnostics/memory_evidence.py: at the first decision at or after decision_step, the events before the
    evidence interval's end (in segments), their share of each bank's mass, and where each bank's top mass is."""
    import memory_evidence

    meta = {"actions_per_segment": 4, "decision_step": 14, "evidence": [0, 20]}  # evidence: segments [0, 5)
    steps = [0, 8, 16]
    time = np.zeros((3, 2, 3))
    mass = np.ones((3, 2, 3))
    time[2] = [[1, 4.5, 9], [6, 7, 8]]  # bank 0: two evidence events (4.5 < 5), bank 1 none
    mass[2] = [[5, 1, 2], [1, 1, 2]]
    valid = np.ones((3, 2, 3), bool)
    valid[2, 0, 1] = False  # an invalid slot does not count
    m = memory_evidence.at_decision(_trace(meta, steps, time, mass, valid))
    assert m["step"] == 16 and m["events"] == [1, 0] and m["banks"] == 2
    assert m["share"] == pytest.approx((5 / 7 + 0) / 2) and m["top_in_evidence"] == 1


def test_memory_probe_reads_each_step_and_finds_a_planted_variable(one_thread):
    """diagnostics/memory_probe.py on a debug model: the three feature vectors have the shapes of their steps, the
    memory step takes only the evidence interval's slots, and the probe reads a variable planted in the features
    (and not one that is absent)."""
    import memory_probe
    from dimwam.config import get_preset
    from dimwam.wam import WorldActionModel
    from pipeline.dataset import Episode

    cfg = get_preset("debug").model
    torch.manual_seed(0)
    model = WorldActionModel(cfg).eval()
    c, K, D = cfg.backbone, cfg.memory.banks, cfg.memory.dim
    J, F = c.actions_per_segment, 12
    ep = Episode(latents=torch.randn(F, c.cameras, c.latent_channels, c.latent_size, c.latent_size),
                 actions=torch.randn(F * J, c.action_dim), action_mask=torch.ones(F * J, dtype=torch.bool),
                 instruction="pick it", task="t", tmc="M(1)", seed=0)
    info = {"decision_step": 8 * J, "evidence": [0, 3 * J]}
    feat, cand, held = memory_probe.features(model, ep, info, frame=1)
    Lv = model.event_features(ep.latents[:1][None]).shape[2]
    assert feat.shape == (Lv * D,) and cand.shape == (K * D,) and held.shape == (K * D,)
    # with the early slots pushed out of the evidence interval, the memory step has nothing to average
    late = {"decision_step": 8 * J, "evidence": [0, 1]}
    with pytest.raises(SystemExit, match="not inside the evidence interval"):
        memory_probe.features(model, ep, late, frame=1)
    assert np.all(memory_probe.features(model, ep, late, frame=0)[2] != 0)  # frame 0's events: timestamps 0 < 1
    rng = np.random.default_rng(0)
    values = np.arange(60) % 3
    noise = rng.normal(size=(60, 40))
    planted = noise + 3 * np.eye(3)[values] @ rng.normal(size=(3, 40))
    assert memory_probe.probe(planted, values) == 1.0
    assert memory_probe.probe(noise, values) < 0.6
    # the writer's weights: one distribution over the frame's tokens per bank
    att = memory_probe.writer_attention(model, feat.reshape(1, Lv, D))[0]
    assert att.shape == (K, Lv) and np.allclose(att.sum(1), 1, atol=1e-5) and (att >= 0).all()
    # by part: a variable planted in one token is read there and not in the others; the top token is the heaviest
    E, d = 60, 40
    rows, proj = [], rng.normal(size=(3, d))
    for e in range(E):
        tok = rng.normal(size=(Lv, d))
        tok[2] += 3 * np.eye(3)[values[e]] @ proj
        rows.append([tok.ravel(), rng.normal(size=K * d)])
    weights = np.tile(np.eye(Lv)[np.arange(K) % Lv] * 0.9 + 0.1 / Lv, (E, 1, 1))  # bank k weighs token k % Lv
    part = memory_probe.by_part(rows, weights, values)
    assert part["token"][2] == 1.0 and max(part["token"][:2] + part["token"][3:]) < 0.6
    assert max(part["bank"]) < 0.6 and part["top_token"] == [k % Lv for k in range(K)]
